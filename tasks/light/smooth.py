"""Temporal filtering of the per-frame lights (thesis §5.3: "temporal filtering of the N light
source colors removes high frequency fluctuations of the illumination intensity").

One task per frame, `smooth_lights`, over the raw lights of the frames around it. It lives
apart from the light solve (tasks/light/illum.py) so that tuning the filter re-runs the filter
alone, not the shadow rays and the least-squares rounds before it.

Each neighbour's active lights are carried to this frame's body centre (each at its own
direction and distance from its frame's centre: the candidates' cap follows the camera and
the body, and a light placed off the grid, tasks/light/place.py, sits nearer or farther than
the candidates) with Gaussian weights. Neighbouring frames put one light on neighbouring
candidates (the solve is sparse, the light between two candidates goes to either), so the
pool holds a cluster of small lights for every real one. They are merged, not pruned: every
group of lights within `merge_deg` of a brighter one becomes one light at the group's mean
direction and distance, shedding the group's light on the body, and it takes the slot of
this frame's candidate nearest its direction. Pruning them, as a first version did, dropped
a weak fill light the solve had split into pieces, and the shadow side went dark: on
dynamic_light (true body) the relit body was at 26.0 dB with 14.5 lights per frame; merged at
20 degrees, 27.5 dB with 6.8 lights. A light's brightness, here and in the merging, is the
luminance it sheds on the body's centre (intensity / distance^2).
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.light.illum import LUMA, Lights, grouped


class SmoothParams(TaskParams):
    frame: int = Field(ge=0)
    fps: float = Field(default=25.0, gt=0, description="the sequence's frame rate")
    sigma_s: float = Field(default=0.06, gt=0, description="Gaussian std. dev. of the temporal filter [s] (1.5 frames at 25 fps)")
    merge_deg: float = Field(default=20.0, ge=0, lt=180, description=(
        "after filtering, lights within this angle of a brighter one are merged into it (0: no merging). Measured on "
        "dynamic_light's 12 relit frames (true body; the candidates are about 10 deg apart; every light on them): relit PSNR "
        "27.3 dB with 31 lights unmerged and unpruned, 27.5 dB with 8.2 lights at 15 deg, 27.5 dB with 6.8 at 20, 27.4 dB "
        "with 6.0 at 25. With the brightest lights placed off the grid, min_share 0.002: 28.40 dB at 20 deg, 27.84 at 30; "
        "min_share 0.005: 27.82 at 20, 27.67 at 10, 27.04 at 5"))
    min_share: float = Field(default=0.002, ge=0, lt=1, description=(
        "after merging, drop lights below this share of the light on the body's centre; the rest keep theirs (rescaling "
        "them would move a weak front light's energy into a strong back light). A back light sheds most of that light "
        "where the camera does not look: on dynamic_light (true body, its strongest lights placed off the grid) 0.005 "
        "dropped the front's fill, pooled from the neighbours into several faint lights, and its relit frames fell from "
        "28.49 dB (the raw lights) to 27.82 dB with 5.6 lights; 0.002: 28.40 dB with 7.7 lights; 0: 28.45 dB with 10.8"))


def _on_body(positions: np.ndarray, centre: np.ndarray, intensity: np.ndarray) -> np.ndarray:
    """(L,) the luminance each light (positions, intensity (L, 3)) sheds on `centre`: intensity / distance^2."""
    r2 = ((np.asarray(positions, np.float64) - np.asarray(centre, np.float64)[None]) ** 2).sum(1)
    return (np.asarray(intensity, np.float64) @ LUMA.astype(np.float64)) / np.maximum(r2, 1e-18)


def pooled(window: list[Lights], weights: np.ndarray, me: Lights) -> tuple[np.ndarray, np.ndarray]:
    """The active lights of every frame of `window`, weighted: positions (N, 3) float64 [m]
    carried to `me`'s centre (each kept at its direction and distance from its own frame's
    centre) and intensities (N, 3) float64 times the frame's weight (weights (len(window),))."""
    pos, inten = [np.zeros((0, 3))], [np.zeros((0, 3))]
    for w, wt in zip(window, weights):
        on = np.nonzero(w.intensity.max(1) > 0)[0]
        pos.append(me.centre[None].astype(np.float64) + (w.positions[on] - w.centre[None]).astype(np.float64))
        inten.append(wt * w.intensity[on].astype(np.float64))
    return np.concatenate(pos), np.concatenate(inten)


def merge_lights(positions: np.ndarray, centre: np.ndarray, intensity: np.ndarray, cone_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Every group of `grouped` (brightest first, within `cone_deg`) as one light.

    positions (L, 3) [m] world, centre (3,) [m], intensity (L, 3) linear RGB [W/sr]. A light's
    brightness is the luminance it sheds on the centre (intensity / distance^2: the candidates
    share one distance, a light placed off their grid does not). Returns positions (L, 3)
    float32 and intensity (L, 3) float64: each group's light gathered into its brightest
    member, which moves to the group's mean direction and mean distance (both weighted by that
    brightness), every member's intensity scaled by the squared ratio of that distance to its
    own (the light on the body stays); the other members go dark. A lone light keeps its
    place, so lights farther apart than `cone_deg` come back unchanged."""
    inten = np.asarray(intensity, np.float64)
    if inten.shape != np.shape(positions) or inten.ndim != 2 or inten.shape[1] != 3:
        raise InputError(f"merge_lights: positions and intensity must both be (L, 3), got {np.shape(positions)} and {inten.shape}")
    c = np.asarray(centre, np.float64)
    pos = np.asarray(positions, np.float64).copy()
    d = pos - c[None]
    r = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
    dirs = d / r[:, None]
    lum = _on_body(pos, c, inten)
    out = np.zeros_like(inten)
    moved = np.zeros(len(pos), bool)
    for k, near, mean in grouped(lum, dirs, cone_deg):
        if near.sum() == 1:
            out[k] = inten[k]
            continue
        dist = float((lum[near] * r[near]).sum() / lum[near].sum())
        out[k] = (inten[near] * ((dist / r[near]) ** 2)[:, None]).sum(0)
        pos[k] = c + mean * dist
        moved[k] = True
    res = np.asarray(positions, np.float32).copy()
    res[moved] = pos[moved].astype(np.float32)
    return res, out


def _slotted(me: Lights, positions: np.ndarray, inten: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lights (N, 3) positions and intensities put into the slots of `me`'s candidates: each in
    the slot nearest its direction, at its own position; where two fall in one slot, the
    fainter joins the brighter (scaled to its distance). Returns positions, intensity (L, 3)."""
    out_pos = me.positions.astype(np.float64).copy()
    out = np.zeros((len(out_pos), 3))
    c = me.centre.astype(np.float64)
    d = positions - c[None]
    r = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
    lum = _on_body(positions, c, inten)
    slot = np.argmax((d / r[:, None]) @ me.directions().astype(np.float64).T, axis=1) if len(d) else np.zeros(0, int)
    taken = np.zeros(len(out_pos), bool)
    for i in np.argsort(-lum, kind="stable"):
        if lum[i] <= 0:
            continue
        j = slot[i]
        if taken[j]:
            out[j] += inten[i] * (np.linalg.norm(out_pos[j] - c) / r[i]) ** 2
        else:
            out_pos[j], out[j], taken[j] = positions[i], inten[i], True
    return out_pos.astype(np.float32), out


def _finish(me: Lights, pos: np.ndarray, inten: np.ndarray, ambient: np.ndarray, params: SmoothParams, valid: bool) -> Lights:
    if params.merge_deg > 0:
        pos, inten = merge_lights(pos, me.centre, inten, params.merge_deg)
    pos, inten = _slotted(me, np.asarray(pos, np.float64), inten)
    lum = _on_body(pos, me.centre, inten)
    if lum.sum() > 0:
        inten[lum < params.min_share * lum.sum()] = 0.0
    inten = np.round(inten, 5).astype(np.float32)
    return Lights(positions=pos, intensity=inten, ambient=np.round(ambient, 6).astype(np.float32), centre=me.centre,
                  valid=valid, residual=me.residual if valid else 0.0, points=me.points, active=int((inten.max(1) > 0).sum()),
                  frame=me.frame)


@task(version=3)
def smooth_lights(window: list[Lights], params: SmoothParams, previous: Lights | None = None) -> Lights:
    """Temporal filtering of the light intensities (§5.3): the Gaussian-weighted pool of the
    lights of the valid frames in `window` (frames around params.frame, itself included), each
    frame's carried to this frame's body centre (`pooled`), merged (`merge_lights` within
    params.merge_deg), put into the slots of this frame's candidates nearest their directions,
    and the faintest dropped. A frame with no valid frame in its window takes `previous` (the
    smoothed lights of the frame before), and is marked valid = False."""
    me = [w for w in window if w.frame == params.frame]
    if len(me) != 1:
        raise InputError(f"smooth_lights: the window must hold frame {params.frame} once, got frames {[w.frame for w in window]}")
    me = me[0]
    valid = [w for w in window if w.valid]
    if not valid:
        if previous is None:
            return me
        return _finish(me, *pooled([previous], np.ones(1), me), previous.ambient.astype(np.float64), params, valid=False)
    sigma = params.sigma_s * params.fps  # [frames]
    wts = np.array([np.exp(-0.5 * ((w.frame - params.frame) / sigma) ** 2) for w in valid])
    wts /= wts.sum()
    amb = sum(wt * w.ambient.astype(np.float64) for wt, w in zip(wts, valid))
    return _finish(me, *pooled(valid, wts, me), amb, params, valid=me.valid)
