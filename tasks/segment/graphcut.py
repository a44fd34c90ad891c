"""One frame's segmentation: minimise the energy of thesis Eq. 3.6 with a grid graph cut.

E = sigma_C C + sigma_N N + sigma_G G + sigma_M M + sigma_T T (+ sigma_R R). C, G, M, T
are per-pixel (unary) energies from the learned tables; N is the pairwise cost of cutting
between 4-neighbours. Given the previous frame's image, the previous masks are first carried
along the optical flow to where the actor is now, and R, the residual-motion table, adds the
pixel's departure from the camera's motion (motion.py) — for hand-held footage. The graph is built with PyMaxflow's vectorised grid calls (no Python loop
over pixels): the source side is foreground.
"""

from __future__ import annotations

import cv2
import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.segment.features import FeatureParams, features, rescale_image, rescale_mask, upsample_mask
from tasks.segment.motion import MotionParams, frame_motion, residual_bins, warp_mask
from tasks.segment.priors import Priors
from tasks.segment.person import person_energies


class GraphCutParams(TaskParams):
    """Weights of the five terms (the thesis gives no values; these were tuned on synthetic
    sequences) and the feature bins, which must match the priors'."""

    sigma_c: float = Field(default=1.0, ge=0)
    sigma_n: float = Field(default=1.5, ge=0)
    sigma_g: float = Field(default=0.5, ge=0)
    sigma_m: float = Field(default=0.2, ge=0)
    sigma_t: float = Field(default=0.3, ge=0)
    sigma_r: float = Field(default=0.5, ge=0, description="weight of the residual-motion table R (used when the previous frame is given)")
    potts: float = Field(
        default=2.0, ge=0,
        description=(
            "a constant added to every neighbour edge (beyond the thesis' learned N): the learned "
            "term makes high-contrast pixels cheap to cut off, so alone it keeps isolated "
            "foreground-coloured pixels; this floor removes them"
        ),
    )
    roi_margin: float = Field(
        default=0.15, ge=0,
        description=(
            "soft region of interest around the previous mask: foreground farther than this "
            "fraction of the previous mask's height from it costs sigma_roi per margin (0: off)"
        ),
    )
    sigma_roi: float = Field(default=4.0, ge=0)
    crop: float = Field(
        default=3.0, ge=0,
        description=(
            "solve only inside the previous mask's box grown by this many ROI margins (0: the whole "
            "frame); beyond it foreground would cost sigma_roi * (crop - 1) per pixel or more, so "
            "those pixels are background - and a 1080p cut costs a fraction"
        ),
    )
    scale: float = Field(
        default=1.0, gt=0, le=1,
        description=(
            "solve at this fraction of the frame's resolution and upsample the mask (the priors "
            "must be learned at the same scale): 0.5 is 4x fewer pixels, for real-time use"
        ),
    )
    keep_connected: bool = Field(
        default=True, description="keep only the foreground regions that overlap the previous mask (the actor moves, it does not jump)"
    )
    sigma_p: float = Field(default=1.0, ge=0, description=(
        "beyond the thesis: weight of the learned person prior (tasks/segment/person.py), used where a frame has one"))
    person_floor: float = Field(default=0.05, gt=0, lt=0.5, description=(
        "the person prior's probabilities are clipped to [floor, 1 - floor]: a pixel it is sure of costs at most "
        "sigma_p * -log(floor) to label otherwise"))
    features: FeatureParams = FeatureParams()
    motion: MotionParams = MotionParams()


def roi_energy(prev: np.ndarray, margin_frac: float) -> np.ndarray:
    """(H, W) float32: 0 within the margin around `prev`'s foreground, growing linearly beyond
    (in units of the margin); the actor moves a limited distance between frames."""
    ys = np.nonzero(prev.any(axis=1))[0]
    if ys.size == 0 or margin_frac <= 0:
        return np.zeros(prev.shape, np.float32)
    margin = max(2.0, margin_frac * float(ys[-1] - ys[0] + 1))
    dist = cv2.distanceTransform((~prev).astype(np.uint8), cv2.DIST_L2, 5)
    return np.maximum(0.0, dist / margin - 1.0).astype(np.float32)


def unary_energies(frame: np.ndarray, priors: Priors, prev: np.ndarray | None, prev2: np.ndarray | None,
                   params: GraphCutParams, residual: np.ndarray | None = None,
                   person: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, object]:
    """(E_bg, E_fg) (H, W) float32 and the frame's features; `prev`, `prev2` already carried
    to the current frame; `residual` (H, W) px of motion.frame_motion, or None; `person`
    (H, W) uint8 the person prior (p x 255), or None."""
    ft = features(frame, params.features)
    e = [params.sigma_c * priors.colour[a][ft.colour] + params.sigma_g * priors.grad[a][ft.grad] for a in (0, 1)]
    if person is not None and params.sigma_p > 0:
        pe = person_energies(person, params.person_floor)
        for a in (0, 1):
            e[a] = e[a] + params.sigma_p * pe[a]
    if residual is not None and params.sigma_r > 0:
        if priors.motion.shape != (2, params.motion.bins):
            raise InputError(f"priors.motion has shape {priors.motion.shape}, the params ask for (2, {params.motion.bins}) bins")
        rb = residual_bins(residual, params.motion)
        for a in (0, 1):
            e[a] = e[a] + params.sigma_r * priors.motion[a][rb]
    if prev is not None:
        b = prev.astype(np.int64)
        bb = (prev2 if prev2 is not None else prev).astype(np.int64)
        for a in (0, 1):
            e[a] = e[a] + params.sigma_m * priors.gmag_temporal[a, b, ft.gmag] + params.sigma_t * priors.labels_temporal[a, b, bb]
        if params.sigma_roi > 0 and params.roi_margin > 0:
            e[1] = e[1] + params.sigma_roi * roi_energy(prev, params.roi_margin)
    return e[0].astype(np.float32), e[1].astype(np.float32), ft


@task(version=3, libraries=("opencv-python-headless", "PyMaxflow"))
def segment_frame(frame: np.ndarray, priors: Priors, params: GraphCutParams,
                  prev: np.ndarray | None = None, prev2: np.ndarray | None = None,
                  prev_frame: np.ndarray | None = None, person: np.ndarray | None = None) -> np.ndarray:
    """`frame` (H, W, 3) uint8 -> (H, W) bool foreground mask. `prev`, `prev2`: the two
    previous frames' masks (H, W) bool, or None at the start of a chain; `prev_frame`: the
    previous frame's image (H, W, 3) uint8 (in chain order), or None for a fixed camera and
    no motion term; `person`: the frame's person prior (H, W) uint8 (tasks/segment/person.py),
    or None."""
    H, W = frame.shape[:2]
    for name, m in (("prev", prev), ("prev2", prev2)):
        if m is not None and (m.shape != (H, W) or m.dtype != bool):
            raise InputError(f"{name} must be an (H, W) = ({H}, {W}) bool mask, got {m.shape} {m.dtype}")
    if person is not None and (person.shape != (H, W) or person.dtype != np.uint8):
        raise InputError(f"person must be an (H, W) = ({H}, {W}) uint8 prior, got {person.shape} {person.dtype}")
    if prev_frame is not None and prev_frame.shape != frame.shape:
        raise InputError(f"prev_frame must have the frame's shape {frame.shape}, got {prev_frame.shape}")
    if abs(priors.scale - params.scale) > 1e-9:
        raise InputError(f"the priors were learned at scale {priors.scale}, the graph cut runs at scale {params.scale}: they must match")
    if params.scale != 1.0:
        s = params.scale
        frame = rescale_image(frame, s)
        prev, prev2 = (rescale_mask(m, s) if m is not None else None for m in (prev, prev2))
        prev_frame = rescale_image(prev_frame, s) if prev_frame is not None else None
        person = rescale_image(person, s) if person is not None else None
        return upsample_mask(_segment(frame, priors, params, prev, prev2, prev_frame, person), (H, W))
    return _segment(frame, priors, params, prev, prev2, prev_frame, person)


def _segment(frame: np.ndarray, priors: Priors, params: GraphCutParams, prev: np.ndarray | None,
             prev2: np.ndarray | None, prev_frame: np.ndarray | None, person: np.ndarray | None = None) -> np.ndarray:
    H, W = frame.shape[:2]
    residual = None
    if prev_frame is not None:
        mo = frame_motion(frame, prev_frame, prev, params.motion)
        residual = mo.residual
        # the labels a pixel had a frame ago are those where it came from; prev2 is carried
        # by the same flow (one frame's motion of misalignment left, within the smoothing)
        prev = warp_mask(prev, mo.flow) if prev is not None else None
        prev2 = warp_mask(prev2, mo.flow) if prev2 is not None else None
    out = np.zeros((H, W), bool)
    if params.crop > 0 and params.roi_margin > 0 and params.sigma_roi > 0 and prev is not None and prev.any():
        rows, cols = np.nonzero(prev.any(axis=1))[0], np.nonzero(prev.any(axis=0))[0]
        pad = int(np.ceil(params.crop * max(2.0, params.roi_margin * float(rows[-1] - rows[0] + 1))))
        box = (slice(max(0, rows[0] - pad), min(H, rows[-1] + 1 + pad)), slice(max(0, cols[0] - pad), min(W, cols[-1] + 1 + pad)))
        frame, prev = frame[box], prev[box]
        prev2 = prev2[box] if prev2 is not None else None
        residual = residual[box] if residual is not None else None
        person = person[box] if person is not None else None
    else:
        box = (slice(0, H), slice(0, W))
    out[box] = _cut(frame, priors, params, prev, prev2, residual, person)
    return out


def _cut(frame: np.ndarray, priors: Priors, params: GraphCutParams, prev: np.ndarray | None,
         prev2: np.ndarray | None, residual: np.ndarray | None, person: np.ndarray | None = None) -> np.ndarray:
    import maxflow

    H, W = frame.shape[:2]
    e_bg, e_fg, ft = unary_energies(frame, priors, prev, prev2, params, residual, person)
    g = maxflow.Graph[float]()
    nodes = g.add_grid_nodes((H, W))
    right = np.zeros((H, W), np.float64)
    right[:, :-1] = params.sigma_n * priors.pair_cut[ft.diff_right] + params.potts
    down = np.zeros((H, W), np.float64)
    down[:-1] = params.sigma_n * priors.pair_cut[ft.diff_down] + params.potts
    g.add_grid_edges(nodes, weights=right, structure=np.array([[0, 0, 0], [0, 0, 1], [0, 0, 0]]), symmetric=True)
    g.add_grid_edges(nodes, weights=down, structure=np.array([[0, 0, 0], [0, 0, 0], [0, 1, 0]]), symmetric=True)
    # a node left on the sink (background) side cuts its source edge: that edge costs E_bg
    base = np.minimum(e_bg, e_fg)
    g.add_grid_tedges(nodes, (e_bg - base).astype(np.float64), (e_fg - base).astype(np.float64))
    g.maxflow()
    fg = ~g.get_grid_segments(nodes)
    if params.keep_connected and prev is not None and prev.any() and fg.any():
        n, labels = cv2.connectedComponents(fg.astype(np.uint8), connectivity=8)
        touching = np.unique(labels[prev & fg])
        touching = touching[touching > 0]
        if touching.size:
            fg = np.isin(labels, touching)
    return fg
