"""Statistical surface albedo from the colour samples of a whole sequence (thesis §5.2.2-5.2.3).

1. Every valid sample's brightness V is divided by the vertex's ambient-occlusion ratio in
   that frame (§5.2.1), in linear RGB.
2. k-means of the samples' hue, as the point (cos 2πh, sin 2πh), into kH = 20 clusters.
3. Inside each hue cluster, k-means of (S, V) into kSV = 3 shades: kH·kSV albedo candidates,
   each the (circular-mean hue, S, V) of its samples.
4. Each vertex takes the candidate most of its samples fell into (shadows and highlights
   that pass over a vertex are outvoted).
5. Vertices never sampled take the label of their nearest already-labelled mesh neighbour,
   grown region by region until the mesh is covered; a part of the mesh that no labelled
   vertex connects to (a separate shell) takes its nearest labelled vertex in space.

The k-means centres are fitted on a seeded subset of the samples (`fit_samples`), then every
sample is assigned to its nearest centre: deterministic and fast on millions of samples.
The output is quantised (HSV to 1/4096) so that unchanged inputs give identical bytes.

Beyond the thesis, `refine_albedo` then alternates with the per-frame light solves
(tasks/light/illum.py) in rounds of least squares: the statistical albedo keeps the colour of
the light that falls on a surface most often, which under coloured lights from different
sides is not the surface's own.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from pydantic import Field
from scipy.cluster.vq import kmeans2, vq
from scipy.spatial import cKDTree

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.light.sample import ColorSamples, MeshTopology, PosedSurface
from tasks.render.color import hsv_to_rgb, rgb_to_hsv

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Albedo:
    """Per-vertex albedo of the body's V vertices.

    rgb (V, 3) float32 linear albedo (up to one global scale: see §5.2.4); hsv (V, 3) float32
    the same in HSV, H a fraction of a turn; label (V,) int16 the candidate it took (index into
    centres); seen (V,) bool the vertex had samples (else hole-filled); votes (V,) int32 its
    samples; centres (K, 3) float32 HSV of the kH·kSV candidates (unused ones included);
    frames: the frames whose samples were used; samples: how many."""

    rgb: np.ndarray
    hsv: np.ndarray
    label: np.ndarray
    seen: np.ndarray
    votes: np.ndarray
    centres: np.ndarray
    frames: list[int]
    samples: int


class AlbedoParams(TaskParams):
    k_hue: int = Field(default=20, ge=1, description="thesis §5.2.2: hue clusters kH")
    k_sv: int = Field(default=3, ge=1, description="thesis §5.2.2: saturation/value clusters kSV per hue cluster")
    ao_normalise: bool = Field(default=True, description="thesis §5.2.1: divide V by the vertex's ambient-occlusion ratio")
    ao_min: float = Field(default=0.25, gt=0, le=1, description="ambient-occlusion ratios below this count as this (no division blow-up)")
    fit_samples: int = Field(default=200_000, ge=1000, description="samples the k-means centres are fitted on (seeded subset)")
    iterations: int = Field(default=30, ge=1, description="k-means iterations")
    seed: int = 0


def _kmeans(x: np.ndarray, k: int, params: AlbedoParams, rng: np.random.Generator) -> np.ndarray:
    """Centres (k', d) of `x` (N, d), k' <= k (fewer when x has fewer distinct points)."""
    fit = x if len(x) <= params.fit_samples else x[rng.choice(len(x), params.fit_samples, replace=False)]
    k = max(1, min(k, len(np.unique(np.round(fit, 5), axis=0))))
    if k == 1:
        return fit.mean(0, keepdims=True)
    centres, labels = kmeans2(fit.astype(np.float64), k, iter=params.iterations, minit="++", seed=rng, missing="raise")
    used = np.unique(labels)
    return centres[used]


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """(E, 2) int64 unique undirected edges of a triangle mesh."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    e.sort(axis=1)
    return np.unique(e, axis=0)


def grow_labels(label: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Fill label -1 vertices (§5.2.3): each unlabelled vertex next to labelled ones takes the
    label of the closest such neighbour, repeated until nothing changes; what remains (mesh
    parts no labelled vertex reaches) takes the nearest labelled vertex in space."""
    out = label.copy()
    if (out >= 0).all():
        return out
    if not (out >= 0).any():
        raise InputError("grow_labels: no vertex is labelled, nothing to grow from")
    e = mesh_edges(faces)
    both = np.concatenate([e, e[:, ::-1]])  # directed: (to fill, neighbour)
    length = np.linalg.norm(vertices[both[:, 0]] - vertices[both[:, 1]], axis=1)
    while True:
        cand = (out[both[:, 0]] < 0) & (out[both[:, 1]] >= 0)
        if not cand.any():
            break
        a, b, d = both[cand, 0], both[cand, 1], length[cand]
        order = np.lexsort((b, d, a))  # per vertex to fill: nearest neighbour first (ties: lowest index)
        a, b = a[order], b[order]
        first = np.r_[True, a[1:] != a[:-1]]
        out[a[first]] = out[b[first]]
    rest = out < 0
    if rest.any():
        have = np.nonzero(~rest)[0]
        _, j = cKDTree(vertices[have]).query(vertices[rest])
        out[rest] = out[have[j]]
    return out


@task(version=2, libraries=("scipy",))
def estimate_albedo(samples: list[ColorSamples], topology: MeshTopology, reference: PosedSurface,
                    params: AlbedoParams) -> Albedo:
    """Albedo of every vertex from the samples of all frames; `reference` (a posed body of the
    sequence) gives the mesh distances the hole filling grows along."""
    if not samples:
        raise InputError("estimate_albedo needs the colour samples of at least one frame, got none")
    V = len(reference.vertices)
    frames = [int(s.frame) for s in samples]
    for s in samples:
        if s.rgb.shape != (V, 3) or s.valid.shape != (V,) or s.ao.shape != (V,):
            raise InputError(f"colour samples of frame {s.frame}: expected rgb ({V}, 3), valid and ao ({V},) for the "
                             f"reference body's {V} vertices, got {s.rgb.shape}, {s.valid.shape}, {s.ao.shape}")
    keep = [s.valid for s in samples]
    vert = np.concatenate([np.nonzero(k)[0] for k in keep])
    if vert.size == 0:
        raise InputError(f"estimate_albedo: no frame has a valid colour sample (frames used: {_ranges(frames)}); "
                         "is the body visible and inside the actor's mask?")
    rgb = np.concatenate([s.rgb[k] for s, k in zip(samples, keep)]).astype(np.float32)
    if params.ao_normalise:
        ao = np.concatenate([s.ao[k] for s, k in zip(samples, keep)])
        rgb = rgb / np.maximum(ao, params.ao_min)[:, None]
    hsv = rgb_to_hsv(rgb)
    rng = np.random.default_rng(params.seed)
    # stage 1: hue on the unit circle
    ang = 2 * np.pi * hsv[:, 0].astype(np.float64)
    circ = np.stack([np.cos(ang), np.sin(ang)], 1)
    hue_centres = _kmeans(circ, params.k_hue, params, rng)
    hue_label, _ = vq(circ, hue_centres)
    # stage 2: (S, V) inside each hue cluster
    centres, label = [], np.empty(len(hsv), np.int64)
    for j in range(len(hue_centres)):
        sel = np.nonzero(hue_label == j)[0]
        h = float(np.arctan2(circ[sel, 1].mean(), circ[sel, 0].mean()) / (2 * np.pi)) % 1.0
        sv = hsv[sel, 1:].astype(np.float64)
        sv_centres = _kmeans(sv, params.k_sv, params, rng)
        sub, _ = vq(sv, sv_centres)
        label[sel] = len(centres) + sub
        centres += [(h, c[0], c[1]) for c in sv_centres]
    centres = np.asarray(centres, np.float64)
    K = len(centres)
    # stage 3: per-vertex majority vote
    votes = np.bincount(vert * K + label, minlength=V * K).reshape(V, K)
    count = votes.sum(1)
    seen = count > 0
    vlabel = np.where(seen, votes.argmax(1), -1)
    vlabel = grow_labels(vlabel, reference.vertices.astype(np.float64), topology.faces)
    q = 4096.0
    centres = (np.round(centres * q) / q).astype(np.float32)
    centres[:, 0] %= 1.0
    out_hsv = centres[vlabel]
    log.info("albedo: %d samples of %d frames, %d/%d vertices seen, %d candidates, %d used",
             len(hsv), len(frames), int(seen.sum()), V, K, len(np.unique(vlabel)))
    return Albedo(rgb=hsv_to_rgb(out_hsv), hsv=out_hsv, label=vlabel.astype(np.int16), seen=seen, votes=count.astype(np.int32),
                  centres=centres, frames=frames, samples=int(len(hsv)))


class RefineParams(TaskParams):
    relaxation: float = Field(default=1.5, gt=0, lt=2, description=(
        "over-relaxation of each round's step toward the least-squares albedo (1: plain alternating least squares). "
        "On 30 of yoga's true-body frames, 8 rounds at 1.7 left a white-balanced saturation error of 3.1 %, 10 plain "
        "rounds 4.1 %; 2.0 stalled at 6.7 %; 1.5 on 100 frames: 3.4 % after 8 rounds"))
    floor: float = Field(default=1e-4, gt=0, description="no channel of the refined albedo goes below this (linear)")
    white: Literal["light", "albedo"] = Field(default="albedo", description=(
        "how the one scale per colour channel that the frames cannot fix is set in the rounds (a white balance): "
        "'light', the light falling on the seen surface, averaged over the frames, is white (grey-world on the "
        "illumination, as a camera's white balance leaves footage); 'albedo', the statistical albedo's colour balance "
        "is kept (it carries the colour of the light that falls on a surface most often). Both keep the statistical "
        "albedo's brightness. On yoga's true body (warm key, cool fill) 'albedo' gives hue 1.3 %, saturation 7.5 %; "
        "'light' hue 2.2 %, saturation 4.9 %. `balance_albedo` can set it once more after the rounds"))


class PatchParams(TaskParams):
    max_sat: float = Field(default=0.35, gt=0, lt=1, description=(
        "a class is pale enough to be taken for white or grey when its median albedo's saturation (1 - min / max of "
        "the linear channels) is at most this. Under yoga's warm key its white shoes read 0.22, its skin 0.5 and more"))
    min_frac: float = Field(default=0.01, gt=0, lt=1, description=(
        "the pale classes must cover at least this fraction of the seen vertices together"))
    min_bright: float = Field(default=0.3, ge=0, lt=1, description=(
        "a pale class must reach this fraction of the 95th percentile of the albedo's brightest channel (dark greys' "
        "chroma is mostly noise)"))


@task(version=1)
def refine_albedo(samples: list[ColorSamples], shading: list[np.ndarray], previous: Albedo, initial: Albedo,
                  topology: MeshTopology, reference: PosedSurface, params: RefineParams) -> Albedo:
    """One round of alternating least squares between the albedo and the lights (beyond the
    thesis, whose albedo is its statistical estimate alone).

    With every frame's shading s_fv (V, 3) under the lights just solved with `previous`, the
    albedo that best explains the samples b_fv = rho_v * s_fv over all frames is, channel by
    channel, rho_v = sum_f b_fv s_fv / sum_f s_fv^2; the round moves `previous` toward it by
    `relaxation`. Alternating this with the per-frame light solves lowers the same squared
    error (every round if the steps were plain and the light solves exact least squares;
    the over-relaxed steps and the lights' pruning can let it rise a little in a round), and separates a surface's colour from the colour of the
    light on it, which the statistical vote cannot where coloured lights shine from
    different sides.

    Images fix the albedo only up to one scale per channel: an albedo k_c rho and lights
    x / k_c render the same frames (a white balance). With `white` = 'light' the scales are
    set so that the light on the seen surface, averaged over every valid sample, is white:
    the shading's channel means, corrected for how the round moved each channel of the albedo,
    set the channels' ratios; with 'albedo' the refined albedo keeps the colour balance of
    `initial` (the statistical estimate: the thesis' own assumption), its median ratio to
    `initial` over the seen vertices 1 in every channel. Either way its brightness is
    `initial`'s (the geometric mean of those three median ratios is 1). Vertices without a sample take the median albedo of the
    seen vertices of their statistical class (`initial`'s label: its hole filling gave the
    unseen ones theirs); a class seen nowhere takes its nearest seen mesh neighbours'. label
    and centres stay those of `initial`. Quantised to 1/65536 so that unchanged inputs give identical bytes."""
    if not samples or len(shading) != len(samples):
        raise InputError(f"refine_albedo: one shading per frame of samples is needed, got {len(samples)} frames of samples "
                         f"and {len(shading)} shadings")
    V = len(reference.vertices)
    for a, name in ((previous, "previous"), (initial, "initial")):
        if a.rgb.shape != (V, 3):
            raise InputError(f"refine_albedo: the {name} albedo covers {a.rgb.shape[0]} vertices, the reference body has {V}")
    num = np.zeros((V, 3))
    den = np.zeros((V, 3))
    count = np.zeros(V, np.int64)
    light = np.zeros(3)  # the shading summed over the valid samples: the light's colour on the surface
    for s, sh in zip(samples, shading):
        if s.rgb.shape != (V, 3) or s.valid.shape != (V,) or np.shape(sh) != (V, 3):
            raise InputError(f"refine_albedo, frame {s.frame}: expected samples rgb ({V}, 3), valid ({V},) and shading ({V}, 3), "
                             f"got {s.rgb.shape}, {s.valid.shape}, {np.shape(sh)}")
        k = s.valid & (np.min(sh, axis=1) > 0)
        b, w = s.rgb[k].astype(np.float64), np.asarray(sh)[k].astype(np.float64)
        num[k] += b * w
        den[k] += w * w
        light += w.sum(axis=0)
        count[k] += 1
    seen = count > 0
    if not seen.any():
        raise InputError(f"refine_albedo: no frame has a valid sample with nonzero shading (frames used: "
                         f"{_ranges([int(s.frame) for s in samples])})")
    prev = previous.rgb.astype(np.float64)
    rho = prev.copy()
    rho[seen] = prev[seen] + params.relaxation * (num[seen] / den[seen] - prev[seen])
    rho = np.maximum(rho, params.floor)
    # the gauge: the initial albedo's brightness, and its colour balance or white light
    ref = np.maximum(initial.rgb[seen].astype(np.float64), params.floor)
    g = np.median(rho[seen] / ref, axis=0)
    if params.white == "light":
        # the lights solved with this albedo will be those of `previous` divided by how far the round
        # moved each channel (m) and by the scale set here (a): their mean on the surface light / (m a)
        m = np.median(rho[seen] / np.maximum(prev[seen], params.floor), axis=0)
        colour = np.maximum(light, 1e-12) / m
        a = colour / np.exp(np.log(colour).mean()) / np.exp(np.log(g).mean())
        rho *= a[None]
    else:
        rho /= g[None]
    rho = _fill_unseen(rho, seen, initial.label, reference, topology)
    rgb = (np.round(np.maximum(rho, params.floor) * 65536.0) / 65536.0).astype(np.float32)
    log.info("albedo refined on %d frames: %d/%d vertices seen", len(samples), int(seen.sum()), V)
    return Albedo(rgb=rgb, hsv=rgb_to_hsv(rgb).astype(np.float32), label=initial.label, seen=seen, votes=count.astype(np.int32),
                  centres=initial.centres, frames=[int(s.frame) for s in samples], samples=int(count.sum()))


def white_patch(rho: np.ndarray, seen: np.ndarray, label: np.ndarray, params: PatchParams) -> np.ndarray:
    """(3,) per-channel scales, geometric mean 1, that make the palest classes of the albedo grey
    (white-patch retinex, Land & McCann 1971, on the actor: white or grey clothing reflects
    the light's own colour), or ones where no class is pale enough.

    rho (V, 3) linear albedo; seen (V,) bool; label (V,) its statistical classes. A class is
    pale when its seen vertices' median colour c_k has a saturation 1 - min/max of at most
    params.max_sat and is not dark (its largest channel at least params.min_bright of the
    95th percentile of the seen albedo's: a dark class's chroma is mostly noise). The pale
    classes, together at least params.min_frac of the seen vertices, give the mean c of
    their c_k weighted by their sizes (medians: a few stray vertices move no class), and the
    scales are gm(c) / c_c. Where the actor wears nothing pale, the colour balance stays the
    statistical albedo's (a brightly coloured class balanced to grey would tint everything
    else)."""
    ones = np.ones(3)
    lab, col = label[seen], rho[seen]
    if lab.size == 0:
        return ones
    bright = params.min_bright * float(np.percentile(col.max(axis=1), 95))
    total, weight = np.zeros(3), 0
    for k in np.unique(lab):
        members = lab == k
        c = np.median(col[members], axis=0)
        if c.max() <= 0 or c.max() < bright or 1.0 - c.min() / c.max() > params.max_sat:
            continue
        total += c * members.sum()
        weight += int(members.sum())
    if weight < params.min_frac * lab.size or total.min() <= 0:
        return ones
    c = total / weight
    return np.exp(np.log(c).mean()) / c


@task(version=1)
def balance_albedo(albedo: Albedo, params: PatchParams) -> Albedo:
    """The albedo white-balanced so that its palest classes are grey (`white_patch`), once,
    after the refinement rounds: the lights solved with it then carry the colour of the
    light, as the actor's white clothing shows it. (A first version set the balance in every
    round, from the mean of the pale classes' vertices rather than their medians: on yoga the
    pale classes' colours swung from round to round and the hue error reached 13 %.) Where
    the actor wears nothing pale the albedo comes back as it is. Quantised like
    `refine_albedo`'s."""
    k = white_patch(albedo.rgb.astype(np.float64), albedo.seen, albedo.label, params)
    if np.array_equal(k, np.ones(3)):
        return albedo
    rgb = (np.round(np.maximum(albedo.rgb * k[None], 0.0) * 65536.0) / 65536.0).astype(np.float32)
    log.info("albedo white-balanced on its palest classes: channel scales %s", np.round(k, 4).tolist())
    return replace(albedo, rgb=rgb, hsv=rgb_to_hsv(rgb).astype(np.float32))


def _fill_unseen(rho: np.ndarray, seen: np.ndarray, label: np.ndarray, reference: PosedSurface,
                 topology: MeshTopology) -> np.ndarray:
    """rho (V, 3) with every unseen vertex given the median of the seen vertices of its label,
    or where its label has none, its nearest seen mesh neighbour's value."""
    out = rho.copy()
    done = seen.copy()
    for lab in np.unique(label[~seen]):
        members = label == lab
        have = members & seen
        if have.any():
            out[members & ~seen] = np.median(rho[have], axis=0)
            done |= members
    if not done.all():
        source = grow_labels(np.where(done, np.arange(len(rho)), -1), reference.vertices.astype(np.float64), topology.faces)
        out = out[source]
    return out


def _ranges(frames: list[int]) -> str:
    """'0-4, 7, 9-10' of sorted frame numbers."""
    f = sorted(set(frames))
    out, i = [], 0
    while i < len(f):
        j = i
        while j + 1 < len(f) and f[j + 1] == f[j] + 1:
            j += 1
        out.append(str(f[i]) if i == j else f"{f[i]}-{f[j]}")
        i = j + 1
    return ", ".join(out)

