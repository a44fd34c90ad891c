"""Temporal filtering of the per-frame lights (thesis §5.3: "temporal filtering of the N light
source colors removes high frequency fluctuations of the illumination intensity").

One task per frame, `smooth_lights`, over the raw lights of the frames around it. It lives
apart from the light solve (tasks/light/illum.py) so that tuning the filter re-runs the filter
alone, not the shadow rays and the least-squares rounds before it.

Each neighbour's lights are moved onto this frame's candidates by direction (the candidates'
cap follows the camera and the body) and averaged with Gaussian weights. Neighbouring frames
put one light on neighbouring candidates (the solve is sparse, the light between two
candidates goes to either), so the mean holds a cluster of small lights for every real one.
They are merged, not pruned: every group of lights within `merge_deg` of a brighter one
becomes one light with the group's summed intensity at its luminance-weighted mean
direction. Pruning them, as a first version did, dropped a weak fill light the solve had
split into pieces, and the shadow side went dark: on dynamic_light (true body) the relit body
was at 26.0 dB with 14.5 lights per frame; merged at 20 degrees, 27.5 dB with 6.8 lights.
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
        "dynamic_light's 12 relit frames (true body; the candidates are about 10 deg apart): relit PSNR 27.3 dB with 31 "
        "lights unmerged and unpruned, 27.5 dB with 8.2 lights at 15 deg, 27.5 dB with 6.8 at 20, 27.4 dB with 6.0 at 25"))
    min_share: float = Field(default=0.005, ge=0, lt=1, description=(
        "after merging, drop lights below this share of the luminous intensity; the rest keep theirs (rescaling them "
        "would move a weak front light's energy into a strong back light)"))


def rebin(src: Lights, dst_dirs: np.ndarray) -> np.ndarray:
    """src's intensities (L, 3) moved onto the nearest of the directions dst_dirs (L', 3)."""
    out = np.zeros((len(dst_dirs), 3), np.float64)
    on = np.nonzero(src.intensity.max(1) > 0)[0]
    if on.size:
        j = np.argmax(src.directions()[on] @ dst_dirs.T, axis=1)
        np.add.at(out, j, src.intensity[on])
    return out


def merge_lights(positions: np.ndarray, centre: np.ndarray, intensity: np.ndarray, cone_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Every group of `grouped` (brightest first, within `cone_deg`) as one light.

    positions (L, 3) [m] world, centre (3,) [m], intensity (L, 3) linear RGB [W/sr]. Returns
    positions (L, 3) float32 and intensity (L, 3) float64: each group's intensities summed
    into its brightest member, which moves to the group's luminance-weighted mean direction
    at its own distance from the centre; the other members go dark. A lone light keeps its
    place, so lights farther apart than `cone_deg` come back unchanged."""
    inten = np.asarray(intensity, np.float64)
    if inten.shape != np.shape(positions) or inten.ndim != 2 or inten.shape[1] != 3:
        raise InputError(f"merge_lights: positions and intensity must both be (L, 3), got {np.shape(positions)} and {inten.shape}")
    c = np.asarray(centre, np.float64)
    pos = np.asarray(positions, np.float64).copy()
    d = pos - c[None]
    r = np.linalg.norm(d, axis=1)
    dirs = d / np.maximum(r, 1e-12)[:, None]
    lum = inten @ LUMA.astype(np.float64)
    out = np.zeros_like(inten)
    moved = np.zeros(len(pos), bool)
    for k, near, mean in grouped(lum, dirs, cone_deg):
        out[k] = inten[near].sum(0)
        if near.sum() > 1:
            pos[k] = c + mean * r[k]
            moved[k] = True
    res = np.asarray(positions, np.float32).copy()
    res[moved] = pos[moved].astype(np.float32)
    return res, out


def _finish(me: Lights, inten: np.ndarray, ambient: np.ndarray, params: SmoothParams, valid: bool) -> Lights:
    pos = me.positions
    if params.merge_deg > 0:
        pos, inten = merge_lights(me.positions, me.centre, inten, params.merge_deg)
    lum = inten @ LUMA.astype(np.float64)
    if lum.sum() > 0:
        inten[lum < params.min_share * lum.sum()] = 0.0
    inten = np.round(inten, 5).astype(np.float32)
    return Lights(positions=pos, intensity=inten, ambient=np.round(ambient, 6).astype(np.float32), centre=me.centre,
                  valid=valid, residual=me.residual if valid else 0.0, points=me.points, active=int((inten.max(1) > 0).sum()),
                  frame=me.frame)


@task(version=2)
def smooth_lights(window: list[Lights], params: SmoothParams, previous: Lights | None = None) -> Lights:
    """Temporal filtering of the light intensities (§5.3): the Gaussian-weighted mean of the
    valid frames in `window` (frames around params.frame, itself included), each one's lights
    moved onto this frame's candidates by direction (the hemisphere follows the camera and the
    body), then merged (`merge_lights` within params.merge_deg) and the faintest dropped. A
    frame with no valid frame in its window takes `previous` (the smoothed lights of the frame
    before), and is marked valid = False."""
    me = [w for w in window if w.frame == params.frame]
    if len(me) != 1:
        raise InputError(f"smooth_lights: the window must hold frame {params.frame} once, got frames {[w.frame for w in window]}")
    me = me[0]
    dirs = me.directions()
    valid = [w for w in window if w.valid]
    if not valid:
        if previous is None:
            return me
        return _finish(me, rebin(previous, dirs), previous.ambient.astype(np.float64), params, valid=False)
    sigma = params.sigma_s * params.fps  # [frames]
    wts = np.array([np.exp(-0.5 * ((w.frame - params.frame) / sigma) ** 2) for w in valid])
    wts /= wts.sum()
    inten = sum(wt * rebin(w, dirs) for wt, w in zip(wts, valid))
    amb = sum(wt * w.ambient.astype(np.float64) for wt, w in zip(wts, valid))
    return _finish(me, inten, amb, params, valid=me.valid)
