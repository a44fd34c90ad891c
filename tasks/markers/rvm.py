"""Relevance vector machine regression (thesis §3.5; Tipping 2001, multivariate as in
Agarwal & Triggs 2006): y = Xf · d(Xb, x).

The basis is the S descriptors Xb (U, S) chosen by k-means over the training descriptors
(for each centre, the nearest real descriptor) plus a bias; d is a Gaussian kernel
exp(-||x - xb||^2 / (2 w^2)) with w the median distance between basis descriptors times
`width`. The weights Xf (V, S + 1) get a zero-mean Gaussian prior with one precision
alpha_s per basis function *shared by all V outputs*, and the noise one precision beta,
maximising the marginal likelihood with Tipping & Faul's sequential algorithm (see
`fit_weights`); a basis whose alpha goes to infinity leaves the model (its weights are
zero), what stays are the relevance vectors. With Sigma = (beta Phi^T Phi + diag(alpha))^-1
the weights are Mu = beta Sigma Phi^T Y, and beta = V (n - sum gamma) / ||Y - Phi Mu||^2
with gamma_s = 1 - alpha_s Sigma_ss. Targets are centred and scaled per output first.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task


class RvmParams(TaskParams):
    basis: int = Field(default=512, ge=2, description="S, basis descriptors picked by k-means (thesis: 512, 768, 1024, 1500)")
    width: float = Field(default=0.5, gt=0, description="kernel width in median basis distances")
    iterations: int = Field(default=5000, ge=1, description="most add / re-estimate / delete steps")
    adds_per_step: int = Field(default=8, ge=1, description="basis functions a step may add at once (1: Tipping & Faul exactly)")
    tol: float = Field(default=1e-3, gt=0, description="stop when the best step gains less log marginal likelihood (nats, x2) than this")
    seed: int = 0


@dataclass(frozen=True)
class RvmModel:
    """`basis` (R, U) float32 the relevance descriptors kept (rows of Xb^T); `weights`
    (R + 1, V) float32 (Xf^T, last row the bias); `width` the kernel width; `y_mean`,
    `y_scale` (V,) the target normalisation; `alpha` (R + 1,) precisions; `beta` noise
    precision; `candidates` S, the basis size before pruning; `iterations` run."""

    basis: np.ndarray
    weights: np.ndarray
    width: float
    y_mean: np.ndarray
    y_scale: np.ndarray
    alpha: np.ndarray
    beta: float
    candidates: int
    iterations: int


def kernel(x: np.ndarray, basis: np.ndarray, width: float) -> np.ndarray:
    """(n, R + 1) design matrix: Gaussian kernel to each basis descriptor, then a bias column."""
    d2 = (x**2).sum(1)[:, None] - 2 * x @ basis.T + (basis**2).sum(1)[None]
    return np.concatenate([np.exp(-np.maximum(d2, 0) / (2 * width**2)), np.ones((len(x), 1))], axis=1)


def pick_basis(x: np.ndarray, s: int, seed: int) -> np.ndarray:
    """Indices of `s` training rows: for each of s k-means centres, the nearest descriptor."""
    if s >= len(x):
        return np.arange(len(x))
    from tasks.markers.descriptors import kmeans

    centres, _ = kmeans(x, s, seed, iters=10)
    d2 = (centres**2).sum(1)[:, None] - 2 * centres @ x.T + (x**2).sum(1)[None]
    return np.unique(np.argmin(d2, axis=1))


def _ell(alpha: np.ndarray, s: np.ndarray, qq: np.ndarray, V: int) -> np.ndarray:
    """A basis' part of the log marginal likelihood (x2) at precision alpha, given its
    sparsity s and summed squared quality qq over the V outputs (0 at alpha = inf)."""
    return V * np.log(alpha / (alpha + s)) + qq / (alpha + s)


def fit_weights(phi: np.ndarray, y: np.ndarray, params: RvmParams) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, int]:
    """Sparse Bayesian fit on design `phi` (n, B) and targets `y` (n, V): (weights (B, V) with
    pruned rows zero, alpha (B,) (inf: pruned), beta, kept (B,) bool, iterations).

    Tipping & Faul's (2003) sequential algorithm, for V outputs sharing each alpha: every
    step computes each basis' sparsity s and quality q (its own contribution removed), whose
    marginal likelihood is best at alpha = V s^2 / (q.q - V s), or at infinity when
    q.q <= V s; it takes the one add, re-estimate or delete that gains the most, and
    re-estimates beta. The last column of `phi` (the bias) starts in the model."""
    n, B = phi.shape
    V = y.shape[1]
    ptp, pty = phi.T @ phi, phi.T @ y
    dg = np.diag(ptp).copy()
    beta = 1.0 / max(1e-6, 0.1 * float(y.var()))
    alpha = np.full(B, np.inf)
    S0, Q0 = beta * dg[-1], beta * pty[-1]
    alpha[-1] = max(1e-6, V * S0**2 / max((Q0**2).sum() - V * S0, 1e-12))
    mu = np.zeros((B, V))
    excluded = np.zeros(B, bool)
    it = 0
    for it in range(1, params.iterations + 1):
        k = np.flatnonzero(np.isfinite(alpha))
        H = beta * ptp[np.ix_(k, k)] + np.diag(alpha[k])
        sigma = np.linalg.inv(H)
        m = beta * sigma @ pty[k]
        if it % 5 == 1:  # beta every few steps (each change moves every s and q)
            resid = float(((y - phi[:, k] @ m) ** 2).sum())
            gamma = 1 - alpha[k] * np.diag(sigma)
            beta = V * max(n - gamma.sum(), 1e-6) / max(resid, 1e-30)
            H = beta * ptp[np.ix_(k, k)] + np.diag(alpha[k])
            sigma = np.linalg.inv(H)
            m = beta * sigma @ pty[k]
        pk = ptp[:, k]
        ps = pk @ sigma
        S = beta * dg - beta**2 * np.einsum("ij,ij->i", ps, pk)
        Q = beta * pty - beta**2 * ps @ pty[k]
        act = np.isfinite(alpha)
        s_i, q_i = S.copy(), Q.copy()
        a = alpha[act]
        f = a / np.maximum(a - S[act], 1e-12)
        s_i[act], q_i[act] = f * S[act], f[:, None] * Q[act]
        # s > 0 in exact arithmetic; a basis whose s rounds to ~0 or below is numerically
        # explained by the others already (wide kernels are nearly collinear): keep it out
        bad = ~(s_i > 1e-9 * beta * dg)
        s_i[bad] = 1.0
        qq = (q_i**2).sum(axis=1)
        theta = np.where(bad, -1.0, qq - V * s_i)
        best = np.full(B, np.inf)
        best[theta > 0] = V * s_i[theta > 0] ** 2 / theta[theta > 0]
        gain = np.full(B, -np.inf)
        add = ~act & (theta > 0) & ~excluded
        gain[add] = _ell(best[add], s_i[add], qq[add], V)
        re = act & (theta > 0)
        gain[re] = _ell(best[re], s_i[re], qq[re], V) - _ell(alpha[re], s_i[re], qq[re], V)
        de = act & (theta <= 0)
        de[-1] = False  # the bias stays
        gain[de] = np.where(bad[de], 1e300, -_ell(alpha[de], s_i[de], qq[de], V))
        i = int(np.argmax(gain))
        mu[:] = 0
        mu[k] = m
        if not np.isfinite(gain[i]) or gain[i] < params.tol:
            break
        if re[i]:
            # re-estimation is safe in parallel (it moves no basis in or out): all at once
            alpha[re] = best[re]
            continue
        if act[i] and bad[i]:
            excluded[i] = True  # numerically redundant: never re-added (it would cycle)
        alpha[i] = best[i] if theta[i] > 0 else np.inf
        if add[i] and params.adds_per_step > 1:
            # the next best additions too (their gains were computed against the same model:
            # an approximation that later re-estimates and deletions correct)
            more = np.flatnonzero(add & (gain > params.tol))
            more = more[np.argsort(-gain[more])][1 : params.adds_per_step]
            alpha[more] = best[more]
    k = np.flatnonzero(np.isfinite(alpha))
    H = beta * ptp[np.ix_(k, k)] + np.diag(alpha[k])
    mu[:] = 0
    mu[k] = np.linalg.solve(H, beta * pty[k])
    return mu, alpha, beta, np.isfinite(alpha), it


@task(version=1)
def train_rvm(descriptors: np.ndarray, targets: np.ndarray, params: RvmParams) -> RvmModel:
    """Fit y = Xf · d(Xb, x) on training `descriptors` (n, U) and `targets` (n, V)."""
    if descriptors.ndim != 2 or targets.ndim != 2 or len(descriptors) != len(targets):
        raise InputError(f"descriptors (n, U) and targets (n, V) must have the same n, got {descriptors.shape} and {targets.shape}")
    if len(descriptors) < 3:
        raise InputError(f"training needs at least 3 examples, got {len(descriptors)}")
    x = descriptors.astype(np.float64)
    y_mean = targets.mean(axis=0)
    y_scale = np.maximum(targets.std(axis=0), 1e-6)
    y = (targets - y_mean) / y_scale
    idx = pick_basis(x, params.basis, params.seed)
    basis = x[idx]
    d = np.sqrt(np.maximum((basis**2).sum(1)[:, None] - 2 * basis @ basis.T + (basis**2).sum(1)[None], 0))
    med = float(np.median(d[np.triu_indices(len(basis), 1)])) if len(basis) > 1 else 1.0
    width = params.width * (med if med > 0 else 1.0)
    phi = kernel(x, basis, width)
    mu, alpha, beta, keep, it = fit_weights(phi, y, params)
    rel = keep[:-1]
    return RvmModel(
        basis=basis[rel].astype(np.float32), weights=mu[keep].astype(np.float32), width=width,
        y_mean=y_mean.astype(np.float32), y_scale=y_scale.astype(np.float32), alpha=alpha[keep].astype(np.float32),
        beta=float(beta), candidates=len(basis), iterations=it,
    )


def predict(model: RvmModel, descriptors: np.ndarray) -> np.ndarray:
    """(n, V) float32 targets for (n, U) descriptors: a kernel evaluation and one product."""
    x = np.atleast_2d(descriptors).astype(np.float32)
    if x.shape[1] != model.basis.shape[1]:
        raise InputError(f"descriptors have U = {x.shape[1]} values, the model was trained on U = {model.basis.shape[1]}")
    phi = kernel(x, model.basis, model.width).astype(np.float32)
    return (phi @ model.weights) * model.y_scale + model.y_mean
