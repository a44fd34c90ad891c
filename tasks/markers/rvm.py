"""Relevance vector machine regression (thesis §3.5; Tipping 2001, multivariate as in
Agarwal & Triggs 2006): y = Xf · d(Xb, x).

The basis is the S descriptors Xb (U, S) chosen by k-means over the training descriptors
(for each centre, the nearest real descriptor) plus a bias; d is a Gaussian kernel
exp(-||x - xb||^2 / (2 w^2)) with w the median distance between basis descriptors times
`width`. The weights Xf (V, S + 1) get a zero-mean Gaussian prior with one precision
alpha_s per basis function *shared by all V outputs*, and the noise one precision beta,
maximising the marginal likelihood with Tipping & Faul's (2003) sequential algorithm
(`fit_weights`: one basis in, out or re-estimated per step, by rank-one updates); a basis
whose alpha goes to infinity leaves the model (its weights are zero), what stays are the
relevance vectors. With Sigma = (beta Phi^T Phi + diag(alpha))^-1 the weights are
Mu = beta Sigma Phi^T Y, and beta = V (n - sum gamma) / ||Y - Phi Mu||^2 with
gamma_s = 1 - alpha_s Sigma_ss. Targets are centred and scaled per output first.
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
    beta_every: int = Field(default=5, ge=1, description="re-estimate the noise precision every this many steps")
    iterations: int = Field(default=5000, ge=1, description="most add / re-estimate / delete steps")
    adds_per_step: int = Field(default=8, ge=1, description="basis functions a step may add at once (1: Tipping & Faul exactly)")
    tol: float = Field(
        default=1e-3, gt=0,
        description="stop when the best step gains less log marginal likelihood (x2) than this per training example",
    )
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


class _Model:
    """The sequential algorithm's state for active bases `k` (M,): Sigma (M, M), Mu (M, V),
    and for every basis S (B,), Q (B, V) (Tipping & Faul's "big" S_m, Q_m, own contribution
    included). `full()` computes them from the Gram matrices; add / delete / re-estimate
    change them by the rank-one updates of Tipping & Faul (2003, Appendix A) in O(B M + B V)
    instead of O(B M^2)."""

    def __init__(self, G: np.ndarray, pty: np.ndarray, alpha: np.ndarray, beta: float):
        self.G, self.pty, self.alpha, self.beta = G, pty, alpha, beta
        self.full()

    def full(self) -> None:
        from scipy.linalg import cho_factor, cho_solve

        G, b = self.G, self.beta
        self.k = np.flatnonzero(np.isfinite(self.alpha))
        k = self.k
        H = b * G[np.ix_(k, k)] + np.diag(self.alpha[k])
        try:
            self.sigma = cho_solve(cho_factor(H, lower=True, check_finite=False), np.eye(len(k)), check_finite=False)
        except np.linalg.LinAlgError:
            self.sigma = np.linalg.pinv(H)
        self.mu = b * self.sigma @ self.pty[k]
        Gk = G[:, k]
        self.S = b * np.diag(G) - b * b * np.einsum("ij,ij->i", Gk @ self.sigma, Gk)
        self.Q = b * self.pty - b * Gk @ self.mu

    def position(self, i: int) -> int:
        return int(np.searchsorted(self.k, i))

    def reestimate(self, i: int, new_alpha: float) -> None:
        if new_alpha == self.alpha[i]:
            return
        j = self.position(i)
        sj = self.sigma[:, j].copy()
        denom = sj[j] + 1.0 / (new_alpha - self.alpha[i])
        if not sj[j] > 0 or denom == 0:  # rounding has drifted the state: start afresh
            self.alpha[i] = new_alpha
            return self.full()
        kappa = 1.0 / denom
        mj = self.mu[j].copy()
        self.sigma -= kappa * np.outer(sj, sj)
        self.mu -= kappa * np.outer(sj, mj)
        e = self.beta * (self.G[:, self.k] @ sj)
        self.S += kappa * e * e
        self.Q += kappa * np.outer(e, mj)
        self.alpha[i] = new_alpha

    def add(self, i: int, new_alpha: float) -> None:
        b = self.beta
        if not new_alpha + self.S[i] > 0:
            self.alpha[i] = new_alpha
            return self.full()
        s_ii = 1.0 / (new_alpha + self.S[i])
        mu_i = s_ii * self.Q[i]
        c = b * self.G[self.k, i]
        t = self.sigma @ c
        e = b * self.G[:, i] - b * (self.G[:, self.k] @ t)
        j = self.position(i)
        M = len(self.k)
        sigma = np.empty((M + 1, M + 1))
        rest = np.r_[0:j, j + 1 : M + 1]
        sigma[np.ix_(rest, rest)] = self.sigma + s_ii * np.outer(t, t)
        sigma[j, rest] = sigma[rest, j] = -s_ii * t
        sigma[j, j] = s_ii
        mu = np.empty((M + 1, self.mu.shape[1]))
        mu[rest] = self.mu - np.outer(t, mu_i)
        mu[j] = mu_i
        self.sigma, self.mu = sigma, mu
        self.S -= s_ii * e * e
        self.Q -= np.outer(e, mu_i)
        self.k = np.insert(self.k, j, i)
        self.alpha[i] = new_alpha

    def delete(self, i: int) -> None:
        j = self.position(i)
        sj = self.sigma[:, j].copy()
        if not sj[j] > 0:
            self.alpha[i] = np.inf
            return self.full()
        mj = self.mu[j].copy()
        e = self.beta * (self.G[:, self.k] @ sj)
        self.S += e * e / sj[j]
        self.Q += np.outer(e, mj) / sj[j]
        sigma = self.sigma - np.outer(sj, sj) / sj[j]
        mu = self.mu - np.outer(sj, mj) / sj[j]
        keep = np.r_[0:j, j + 1 : len(self.k)]
        self.sigma, self.mu = sigma[np.ix_(keep, keep)], mu[keep]
        self.k = self.k[keep]
        self.alpha[i] = np.inf


def fit_weights(phi: np.ndarray, y: np.ndarray, params: RvmParams) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, int]:
    """Sparse Bayesian fit on design `phi` (n, B) and targets `y` (n, V): (weights (B, V) with
    pruned rows zero, alpha (B,) (inf: pruned), beta, kept (B,) bool, iterations).

    Tipping & Faul's (2003) sequential algorithm, for V outputs sharing each alpha: every
    step computes each basis' sparsity s and quality q (its own contribution removed), whose
    marginal likelihood is best at alpha = V s^2 / (q.q - V s), or at infinity when
    q.q <= V s; it takes the one add, re-estimate or delete that gains the most (an add may
    take the next `adds_per_step - 1` best additions with it, each re-checked against the
    model the ones before it made) and applies it as a rank-one update (`_Model`). Beta is
    re-estimated every `beta_every` steps, and always before stopping: it stops when no step
    gains more than `tol` per training example and no deletion gains at all. The last
    column of `phi` (the bias) starts in the model and stays."""
    n, B = phi.shape
    V = y.shape[1]
    G, pty, yy = phi.T @ phi, phi.T @ y, float((y**2).sum())
    dg = np.diag(G).copy()
    beta = 1.0 / max(1e-6, 0.1 * float(y.var()))
    alpha = np.full(B, np.inf)
    S0, Q0 = beta * dg[-1], beta * pty[-1]
    alpha[-1] = max(1e-6, V * S0**2 / max((Q0**2).sum() - V * S0, 1e-12))
    st = _Model(G, pty, alpha, beta)
    excluded = np.zeros(B, bool)
    tol = params.tol * n  # a relative tolerance: the log likelihood grows with the examples
    it, last_beta, stale = 0, 0, False
    for it in range(1, params.iterations + 1):
        if stale or it - last_beta >= params.beta_every or it == 1:
            last_beta, stale = it, False
            k = st.k
            gamma = 1 - alpha[k] * np.diag(st.sigma)
            resid = yy - 2 * float((st.mu * pty[k]).sum()) + float((st.mu * (G[np.ix_(k, k)] @ st.mu)).sum())
            st.beta = V * max(n - float(gamma.sum()), 1e-6) / max(resid, 1e-30 * yy)
            st.full()
        act = np.isfinite(alpha)
        S, Q = st.S, st.Q
        s_i, q_i = S.copy(), Q.copy()
        a = alpha[act]
        f = a / np.maximum(a - S[act], 1e-12)
        s_i[act], q_i[act] = f * S[act], f[:, None] * Q[act]
        bad = ~(s_i > 1e-9 * st.beta * dg)
        s_i[bad] = 1.0
        qq = (q_i**2).sum(axis=1)
        theta = np.where(bad, -1.0, qq - V * s_i)
        best = np.full(B, np.inf)
        pos = theta > 0
        best[pos] = V * s_i[pos] ** 2 / theta[pos]
        gain = np.full(B, -np.inf)
        add = ~act & pos & ~excluded
        gain[add] = _ell(best[add], s_i[add], qq[add], V)
        re = act & pos
        gain[re] = _ell(best[re], s_i[re], qq[re], V) - _ell(alpha[re], s_i[re], qq[re], V)
        de = act & ~pos
        de[-1] = False
        gain[de] = np.where(bad[de], 1e300, -_ell(alpha[de], s_i[de], qq[de], V))
        i = int(np.argmax(gain))
        if de.any() and gain[i] < tol:
            # deletions first, however small their gain (SparseBayes' "priority deletion"):
            # a basis the others explain costs prediction time and adds nothing
            j = np.flatnonzero(de)[int(np.argmax(gain[de]))]
            if gain[j] > 0:
                i = int(j)
        if not np.isfinite(gain[i]) or gain[i] < tol and not (de[i] and gain[i] > 0):
            if last_beta == it:
                break  # converged for the noise level just estimated
            stale = True  # the model changed since beta was estimated: estimate it, then look again
            continue
        if re[i]:
            st.reestimate(i, best[i])
            continue
        if de[i]:
            if bad[i]:
                excluded[i] = True
            st.delete(i)
            continue
        st.add(i, best[i])
        if params.adds_per_step > 1:
            more = np.flatnonzero(add & (gain > tol))
            for m in more[np.argsort(-gain[more])][1 : params.adds_per_step]:
                s_m, qq_m = st.S[m], float((st.Q[m] ** 2).sum())  # refreshed by the adds before it
                if s_m > 1e-9 * st.beta * dg[m] and qq_m > V * s_m:
                    st.add(int(m), V * s_m**2 / (qq_m - V * s_m))
    st.full()
    mu = np.zeros((B, V))
    mu[st.k] = st.mu
    return mu, alpha, st.beta, np.isfinite(alpha), it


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
