"""Per-frame scene illumination from the posed body, its albedo and the frame (thesis §5.3).

Two tasks per frame: `light_system` (the candidates, the surface points, and which candidates
each sampled vertex sees past the body: the shadow rays, computed once) and
`solve_frame_lights` (the intensities for an albedo: run again in every round of the albedo
refinement, with no ray cast). `estimate_lights` is both in one call.

Candidate lights: L = 400 point lights on a spherical cap about the body's centre, oriented
toward the camera, placed equidistantly by a golden spiral [SP06] at `radius`. The thesis gives
no distance, and it matters: a near light falls off across the body and casts its shadows at
another angle than a far one in the same direction. `light_radius` chooses it once per
sequence: the distance whose lights, after a few rounds of the albedo refinement, explain a
spread of frames best (dynamic_light, true body, key light 2.1 m and fill 3.4 m from the body:
2.4 m, relit 27.2 -> 27.6 dB against the fixed 3 m). The thesis' cap is a hemisphere; ours reaches 150° from the
camera direction by default, so that lights behind the actor (which still light its rim)
are found (see LightParams.cap_deg). Where the world has a floor, candidates below it are
dropped (no light shines from inside the floor).

The linear system (Eq. 5.2) per colour channel c: for an equidistant subset of the frame's
validly sampled vertices (one per `spacing` cube), row i, column j is the Lambertian
radiance a light of unit intensity j gives vertex i,

    A_ij = rho_ic * max(0, n_i . l_ij) / (pi d_ij^2) * vis_ij,

the same units as our renderer (tasks/render/embree.py), so the recovered intensities drive
it directly. vis_ij is the light's visibility from the vertex, by an Embree shadow ray
against the body: the body shadows itself (an arm over the torso, the far side of a limb),
and without it lights on the far side of a limb would be credited to the near side. One more
column, rho_ic * ao_i, is the ambient light (our renderer's ambient term; beyond the thesis,
which has none, but a real room always has some). b_ic is the vertex's colour in the frame.

x_c >= 0 comes from non-negative least squares [LH95] (scipy.optimize.nnls). The thesis'
extra constraint that keeps the number of active lights small is a cardinality constraint
here: lights whose share of the rendered radiance is below `min_share` are dropped and the
system re-solved on the rest, until none is below it, and at most `max_lights` stay.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from pydantic import Field, field_validator
from scipy.optimize import nnls

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.camera import Camera
from tasks.light.albedo import Albedo, RefineParams, refine_albedo
from tasks.light.sample import ColorSamples, MeshTopology, PosedSurface, camera_centre, check_surface
from tasks.render.embree import EPS, Mesh, Scene

log = logging.getLogger(__name__)
GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))
#: luminance weights of linear RGB (Rec. 709)
LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)


@dataclass(frozen=True)
class Lights:
    """A frame's illumination: positions (L, 3) float32 [m] world of the point lights (the
    candidates; a light merged by the temporal filter sits at its group's mean direction),
    intensity (L, 3) float32 linear RGB [W/sr] (0: inactive), ambient (3,) float32 ambient
    radiance factor; centre (3,) float32 [m] the body centre the hemisphere is built about;
    valid: the frame had samples to estimate from (else the lights are borrowed, see
    tasks/light/smooth.py); residual: RMS of Ax - b over the samples (linear units); points:
    rows of the system; active: lights with nonzero intensity; frame: the frame index."""

    positions: np.ndarray
    intensity: np.ndarray
    ambient: np.ndarray
    centre: np.ndarray
    valid: bool
    residual: float
    points: int
    active: int
    frame: int

    def directions(self) -> np.ndarray:
        """(L, 3) float32 unit directions from the centre to each candidate."""
        d = self.positions - self.centre[None]
        return (d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)).astype(np.float32)


class LightParams(TaskParams):
    frame: int = Field(ge=0)
    count: int = Field(default=400, ge=1, description="thesis §5.3: L candidate lights on the cap")
    radius: float = Field(default=3.0, gt=0, description="distance of the candidates from the body's centre [m]")
    cap_deg: float = Field(default=150.0, gt=0, le=180, description=(
        "half-angle of the cap of candidates about the camera direction. The thesis uses a hemisphere (90); a light "
        "behind the actor still lights its rim, shoulders and head, and dynamic_light's light circling behind the actor "
        "is found within 4.8 deg (median, mean 6.4) with 150 against 10.7 deg (mean 30) with 90, from the true albedo"))
    floor: bool = Field(default=False, description="the world has a floor at z = 0: drop candidates below it")
    spacing: float = Field(default=0.03, gt=0, description="one surface point per cube of this side [m] (the equidistant subset)")
    shadows: bool = Field(default=True, description="shadow rays against the body in A")
    ambient: bool = Field(default=True, description="an ambient column in A (beyond the thesis)")
    min_share: float = Field(default=0.02, ge=0, lt=1, description="drop lights giving less than this share of the rendered radiance, re-solve")
    max_lights: int = Field(default=12, ge=1, description="at most this many active lights")


def golden_hemisphere(count: int, pole: np.ndarray, cap_deg: float = 90.0) -> np.ndarray:
    """(count, 3) float64 unit directions spread evenly (golden spiral, equal area) over the
    spherical cap of half-angle `cap_deg` about the unit vector `pole` (3,)."""
    i = np.arange(count) + 0.5
    zmin = np.cos(np.radians(cap_deg))
    z = 1.0 - i / count * (1.0 - zmin)
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = i * GOLDEN_ANGLE
    local = np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
    p = np.asarray(pole, np.float64)
    p = p / np.linalg.norm(p)
    a = np.array([0.0, 0.0, 1.0]) if abs(p[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    t1 = np.cross(a, p)
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(p, t1)
    return local[:, :1] * t1 + local[:, 1:2] * t2 + local[:, 2:] * p


def candidate_lights(centre: np.ndarray, camera_pos: np.ndarray, params: LightParams) -> np.ndarray:
    """(L', 3) float32 candidate positions [m] about `centre`, facing `camera_pos`."""
    pole = np.asarray(camera_pos, np.float64) - np.asarray(centre, np.float64)
    if np.linalg.norm(pole) < 1e-9:
        raise InputError("candidate_lights: the camera sits at the body's centre, the hemisphere has no direction")
    pos = np.asarray(centre, np.float64)[None] + params.radius * golden_hemisphere(params.count, pole, params.cap_deg)
    if params.floor:
        pos = pos[pos[:, 2] > 0.0]
    return pos.astype(np.float32)


def equidistant_subset(points: np.ndarray, spacing: float) -> np.ndarray:
    """Indices into points (P, 3): the first point of every occupied cube of side `spacing`."""
    cell = np.floor(points / spacing).astype(np.int64)
    _, first = np.unique(cell, axis=0, return_index=True)
    return np.sort(first)


def _facing(points: np.ndarray, normals: np.ndarray, lights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P, L) float64 distances from each point (P, 3) to each light (L, 3) and the cosines
    between the normal (P, 3, unit) and the direction to the light; by products of (P, 3) and
    (L, 3), without a (P, L, 3) array."""
    p, n, l = (np.asarray(a, np.float64) for a in (points, normals, lights))
    d2 = (p * p).sum(1)[:, None] + (l * l).sum(1)[None] - 2.0 * (p @ l.T)
    d = np.sqrt(np.maximum(d2, 1e-24))
    cos = (n @ l.T - (n * p).sum(1)[:, None]) / d
    return d, cos


def light_transport(points: np.ndarray, normals: np.ndarray, lights: np.ndarray, scene: Scene | None,
                    visible: np.ndarray | None = None) -> np.ndarray:
    """(P, L) float32: irradiance / pi a unit-intensity point light at `lights` (L, 3) gives
    each point (P, 3) with unit normal (P, 3), zero where `scene` blocks the way (shadow rays)
    or, instead, where `visible` (P, L) bool (what light_visibility gave) is False."""
    d, cos = _facing(points, normals, lights)
    G = np.where(cos > 0, cos / (np.pi * d * d), 0.0)
    if visible is not None:
        G[~visible] = 0.0
    elif scene is not None:
        G[~light_visibility(points, normals, lights, scene)] = 0.0
    return G.astype(np.float32)


def light_visibility(points: np.ndarray, normals: np.ndarray, lights: np.ndarray, scene: Scene) -> np.ndarray:
    """(P, L) bool: point i (P, 3), unit normal (P, 3), faces light j (L, 3) and nothing of
    `scene` lies between them (one Embree shadow ray per facing pair)."""
    d, cos = _facing(points, normals, lights)
    out = cos > 0
    p, l = np.nonzero(out)
    if p.size:
        pts = np.asarray(points, np.float32)
        nrm = np.asarray(normals, np.float32)
        lit = np.asarray(lights, np.float32)
        dist = d[p, l].astype(np.float32)
        dirs = (lit[l] - pts[p]) / dist[:, None]
        start = pts[p] + nrm[p] * np.float32(EPS * 10)
        blocked = scene.occluded(start, dirs, dist - np.float32(EPS * 20))
        out[p[blocked], l[blocked]] = False
    return out


def solve_lights(G: np.ndarray, albedo: np.ndarray, b: np.ndarray, ambient_col: np.ndarray | None,
                 params: LightParams) -> tuple[np.ndarray, np.ndarray, float]:
    """Per channel NNLS of (albedo * [G | ambient]) x = b with the cardinality pruning:
    intensities (L, 3), ambient (3,), RMS residual."""
    P, L = G.shape
    cols = np.concatenate([G, ambient_col[:, None]], 1) if ambient_col is not None else G
    active = np.arange(L)
    x = np.zeros((cols.shape[1], 3))
    for _ in range(L + 1):
        keep = np.r_[active, [L]] if ambient_col is not None else active
        x = np.zeros((cols.shape[1], 3))
        for c in range(3):
            A = cols[:, keep].astype(np.float64) * albedo[:, c:c + 1]
            x[keep, c], _ = nnls(A, b[:, c].astype(np.float64), maxiter=50 * len(keep))
        # each light's share of the rendered luminance
        contrib = ((albedo.T @ cols[:, :L]).T * x[:L]) @ LUMA
        total = contrib.sum()
        if total <= 0:
            break
        share = contrib / total
        lit = active[share[active] > 0]
        drop = lit[share[lit] < params.min_share]
        if len(lit) > params.max_lights:
            order = lit[np.argsort(-share[lit], kind="stable")]
            drop = np.union1d(drop, order[params.max_lights:])
        new = np.setdiff1d(lit, drop)
        if len(new) == len(active) or len(new) == 0:
            break
        active = new
    pred = (cols @ x)  # (P, 3) before albedo
    res = float(np.sqrt(np.mean((pred * albedo - b) ** 2)))
    amb = x[L] if ambient_col is not None else np.zeros(3)
    return x[:L].astype(np.float32), amb.astype(np.float32), res


@dataclass(frozen=True)
class LightSystem:
    """What one frame's light solve needs of its geometry beyond the posed body, computed
    once and reused by every round of the albedo refinement (the shadow rays are most of a
    solve's cost).

    positions (L, 3) float32 [m] the candidate lights; centre (3,) float32 [m] the body centre
    they surround; sampled (N,) int32 the validly sampled vertices; rows (P,) int32 positions
    in `sampled` of the equidistant subset the lights are solved on; visible (N, ceil(L / 8))
    uint8 which candidates each sampled vertex faces and sees past the body (np.packbits of an
    (N, L) bool along the lights); frame."""

    positions: np.ndarray
    centre: np.ndarray
    sampled: np.ndarray
    rows: np.ndarray
    visible: np.ndarray
    frame: int

    def visibility(self) -> np.ndarray:
        """(N, L) bool, unpacked."""
        return np.unpackbits(self.visible, axis=1, count=len(self.positions)).astype(bool)


def _check_inputs(samples: ColorSamples, body: PosedSurface, topology: MeshTopology, frame: int) -> None:
    check_surface(body, topology.faces, f"frame {frame} body")
    V = len(body.vertices)
    if samples.valid.shape != (V,):
        raise InputError(f"frame {frame}: the colour samples cover {samples.valid.shape[0]} vertices, the body has {V}")


def _unit_normals(body: PosedSurface) -> np.ndarray:
    return (body.normals / np.maximum(np.linalg.norm(body.normals, axis=1, keepdims=True), 1e-12)).astype(np.float32)


def _body_scene(body: PosedSurface, topology: MeshTopology) -> Scene:
    v = body.vertices.astype(np.float32)
    return Scene([Mesh(v, topology.faces, albedo=np.zeros_like(v))], threads=1)


@task(version=1, libraries=("embreex",))
def light_system(samples: ColorSamples, body: PosedSurface, topology: MeshTopology, camera: Camera,
                 params: LightParams, radius: LightRadius | None = None) -> LightSystem:
    """The frame's candidate lights, the equidistant subset of its validly sampled vertices
    that the lights are solved on (the rows of Eq. 5.2), and which candidates every sampled
    vertex sees (shadow rays against the body: the body shadows itself, an arm over the torso,
    the far side of a limb; without them lights on the far side of a limb would be credited to
    the near side). A frame with fewer than 8 valid samples gets no rows (its solve is marked
    invalid). `radius`, where given (the sequence's, from `light_radius`), replaces
    params.radius."""
    i = params.frame
    _check_inputs(samples, body, topology, i)
    if radius is not None:
        params = params.model_copy(update={"radius": float(radius.radius)})
    v = body.vertices.astype(np.float32)
    centre = v.mean(0)
    positions = candidate_lights(centre, camera_centre(camera, i), params)
    idx = np.nonzero(samples.valid)[0].astype(np.int32)
    if idx.size < 8:
        rows = np.zeros(0, np.int32)
    else:
        rows = equidistant_subset(v[idx], params.spacing).astype(np.int32)
    n = _unit_normals(body)[idx]
    if params.shadows and idx.size:
        scene = _body_scene(body, topology)
        try:
            vis = light_visibility(v[idx], n, positions, scene)
        finally:
            scene.close()
    else:
        vis = _facing(v[idx], n, positions)[1] > 0
    return LightSystem(positions=positions, centre=centre, sampled=idx, rows=rows, visible=np.packbits(vis, axis=1), frame=i)


@task(version=1, libraries=("embreex", "scipy"))
def solve_frame_lights(system: LightSystem, samples: ColorSamples, albedo: Albedo, body: PosedSurface,
                       topology: MeshTopology, params: LightParams) -> tuple[Lights, np.ndarray]:
    """The frame's lights from its light system, colour samples and the sequence's albedo
    (NNLS with the cardinality pruning); and the shading (V, 3) float32 they give every
    validly sampled vertex (irradiance / pi per channel, shadows and the ambient term
    included; 0 elsewhere), which the albedo refinement divides the samples by."""
    i = params.frame
    _check_inputs(samples, body, topology, i)
    V = len(body.vertices)
    if albedo.rgb.shape != (V, 3):
        raise InputError(f"frame {i}: the albedo covers {albedo.rgb.shape[0]} vertices, the body has {V}")
    idx = np.nonzero(samples.valid)[0]
    L = len(system.positions)
    if system.frame != i or not np.array_equal(system.sampled, idx) or system.visible.shape != (len(idx), (L + 7) // 8):
        raise InputError(f"frame {i}: the light system is frame {system.frame}'s, for {len(system.sampled)} sampled vertices "
                         f"and visibility {system.visible.shape}; the samples have {len(idx)} valid vertices and {L} lights")
    positions = system.positions
    shading = np.zeros((V, 3), np.float32)
    if len(system.rows) == 0:  # nothing to estimate from: the smoothing node borrows a neighbour's lights
        return Lights(positions=positions, intensity=np.zeros((L, 3), np.float32), ambient=np.zeros(3, np.float32),
                      centre=system.centre, valid=False, residual=0.0, points=int(idx.size), active=0, frame=i), shading
    vis = system.visibility()
    v, n = body.vertices.astype(np.float32), _unit_normals(body)
    sub = idx[system.rows]
    G = light_transport(v[sub], n[sub], positions, None, visible=vis[system.rows])
    amb_col = samples.ao[sub].astype(np.float64) if params.ambient else None
    x, amb, res = solve_lights(G.astype(np.float64), albedo.rgb[sub].astype(np.float64), samples.rgb[sub], amb_col, params)
    on = np.nonzero(x.max(1) > 0)[0]
    if on.size:
        shading[idx] = light_transport(v[idx], n[idx], positions[on], None, visible=vis[:, on]) @ x[on]
    shading[idx] += samples.ao[idx, None] * amb[None]
    return Lights(positions=positions, intensity=x, ambient=amb, centre=system.centre, valid=True, residual=round(res, 6),
                  points=int(sub.size), active=int(on.size), frame=i), shading


@task(version=2, libraries=("embreex", "scipy"))
def estimate_lights(samples: ColorSamples, albedo: Albedo, body: PosedSurface, topology: MeshTopology, camera: Camera,
                    params: LightParams) -> tuple[Lights, np.ndarray]:
    """The frame's lights and shading in one call: light_system then solve_frame_lights."""
    system = light_system(samples, body, topology, camera, params)
    return solve_frame_lights(system, samples, albedo, body, topology, params)


class RadiusParams(TaskParams):
    """The candidates' distance from the body, chosen from the data (`light_radius`)."""

    radii: tuple[float, ...] = Field(default=(1.5, 2.0, 2.5, 3.0, 4.0, 5.0), min_length=2, description=(
        "distances tried [m], increasing; the one whose lights explain the frames' samples best is refined between its "
        "neighbours by a parabola in log-distance"))
    floor: bool = Field(default=False, description="as LightParams.floor")
    fallback: float = Field(default=3.0, gt=0, description="the distance [m] where no scored frame has valid samples")
    rounds: int = Field(default=6, ge=0, le=16, description=(
        "rounds of the albedo refinement (refine_albedo) on the scored frames at each distance before it is scored: the "
        "statistical albedo carries the shading of the light it was seen under, and scored with it every sequence "
        "chose the nearest distance"))

    @field_validator("radii")
    @classmethod
    def _increasing(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if any(r <= 0 for r in v) or any(b <= a for a, b in zip(v, v[1:])):
            raise ValueError(f"radii must be positive and increasing, got {v}")
        return v


@dataclass(frozen=True)
class LightRadius:
    """The distance [m] of the candidate lights from the body's centre, for a whole sequence;
    radii (R,) float32 [m] the distances tried and residuals (R,) float32 the RMS residual
    (linear units) of every scored frame's light solve at each, over all their rows (NaN where
    no frame had samples and the distance is RadiusParams.fallback); frames (K,) int32 the
    frames scored."""

    radius: float
    radii: np.ndarray
    residuals: np.ndarray
    frames: np.ndarray


def _parabola_min(x: np.ndarray, y: np.ndarray, k: int) -> float:
    """The vertex of the parabola through (x, y)[k - 1 : k + 2], kept within x[k - 1], x[k + 1];
    x[k] where k is an end or the three points are not convex."""
    if k == 0 or k == len(x) - 1:
        return float(x[k])
    (x0, x1, x2), (y0, y1, y2) = x[k - 1:k + 2], y[k - 1:k + 2]
    den = (x0 - x1) * (x0 - x2) * (x1 - x2)
    a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / den
    b = (x2 * x2 * (y0 - y1) + x1 * x1 * (y2 - y0) + x0 * x0 * (y1 - y2)) / den
    if not a > 0:
        return float(x1)
    return float(np.clip(-b / (2 * a), x0, x2))


@task(version=1, libraries=("embreex", "scipy"))
def light_radius(samples: list[ColorSamples], bodies: list[PosedSurface], topology: MeshTopology, camera: Camera,
                 albedo: Albedo, params: RadiusParams) -> LightRadius:
    """How far the candidate lights lie from the body: the thesis gives no distance, and it
    matters (a near light falls off across the body and casts its shadows at another angle
    than a far one in the same direction). Each distance of params.radii is scored by the
    RMS residual of the lights solved (light_system, solve_frame_lights) on the given frames
    (samples and posed bodies (V, 3) [m], pairwise) after params.rounds rounds of refining
    `albedo` (the statistical one) on those frames at that distance; the best is refined by a
    parabola in log-distance through it and its neighbours. Frames that see no body at all
    leave the distance at params.fallback."""
    if not samples or len(samples) != len(bodies):
        raise InputError(f"light_radius: expected as many posed bodies as colour samples (at least one), "
                         f"got {len(samples)} samples and {len(bodies)} bodies")
    radii = np.asarray(params.radii, np.float64)
    frames = np.asarray([s.frame for s in samples], np.int32)
    if not any(int(s.valid.sum()) >= 8 for s in samples):  # the body is seen in none: their lights are borrowed (tasks/light/smooth.py)
        log.warning("light_radius: frames %s have no valid colour samples; the lights' distance stays %.1f m", frames.tolist(), params.fallback)
        return LightRadius(radius=params.fallback, radii=radii.astype(np.float32), residuals=np.full(len(radii), np.nan, np.float32),
                           frames=frames)
    sse = np.zeros(len(radii))
    rows = 0
    for k, r in enumerate(radii):
        lps = [LightParams(frame=s.frame, radius=float(r), floor=params.floor) for s in samples]
        systems = [light_system(s, b, topology, camera, lp) for s, b, lp in zip(samples, bodies, lps)]
        current = albedo
        for round_ in range(params.rounds + 1):
            solved = [solve_frame_lights(y, s, current, b, topology, lp) for y, s, b, lp in zip(systems, samples, bodies, lps)]
            if round_ == params.rounds:
                break
            try:
                current = refine_albedo(samples, [sh for _, sh in solved], current, albedo, topology, bodies[0], RefineParams())
            except InputError:  # no light found on any sample at this distance: score the lights as they are
                break
        for lights, _ in solved:
            if lights.valid:
                sse[k] += lights.residual ** 2 * lights.points
                if k == 0:
                    rows += lights.points
    rms = np.sqrt(sse / max(rows, 1))
    best = int(np.argmin(rms))
    radius = float(np.exp(_parabola_min(np.log(radii), rms, best)))
    log.info("light radius %.2f m (residuals %s at %s m)", radius, np.round(rms, 5).tolist(), radii.tolist())
    return LightRadius(radius=round(radius, 3), radii=radii.astype(np.float32), residuals=rms.astype(np.float32), frames=frames)


def grouped(lum: np.ndarray, dirs: np.ndarray, cone_deg: float):
    """Greedy cone grouping of lights: the brightest left (luminance lum (L,) > 0) and every
    light left within `cone_deg` of it (unit directions dirs (L, 3)) form a group, until none
    is left. Yields (head, members, direction): the group's brightest index, its (L,) bool
    mask and its luminance-weighted mean unit direction (3,)."""
    left = lum > 0
    c = np.cos(np.radians(cone_deg))
    while left.any():
        k = int(np.argmax(np.where(left, lum, -np.inf)))
        near = left & (dirs @ dirs[k] > c)
        near[k] = True  # itself, whatever the rounding (a cone of 0 deg groups a light alone)
        left &= ~near
        m = (dirs[near] * lum[near, None]).sum(0)
        yield k, near, m / np.linalg.norm(m)


def light_groups(lights: Lights, cone_deg: float = 25.0) -> tuple[np.ndarray, np.ndarray]:
    """The active candidates grouped into lights (a light the solver split between
    neighbouring candidates counts as one): see `grouped`. A light's luminance is the luminous
    irradiance it gives the centre (intensity / distance^2: the candidates share one distance,
    a light placed off their grid, tasks/light/place.py, does not). Returns the groups' unit
    directions (G, 3) float32 from the centre (the luminance-weighted mean) and their
    luminances (G,) float32, brightest group first; empty when dark."""
    r2 = ((lights.positions - lights.centre[None]) ** 2).sum(1)
    lum = (lights.intensity @ LUMA) / np.maximum(r2, 1e-12)
    d = lights.directions()
    dirs, power = [], []
    for _, near, mean in grouped(lum, d, cone_deg):
        dirs.append(mean)
        power.append(lum[near].sum())
    return np.asarray(dirs, np.float32).reshape(-1, 3), np.asarray(power, np.float32)


def dominant_direction(lights: Lights, cone_deg: float = 25.0) -> np.ndarray:
    """(3,) unit direction from the centre toward the strongest light: the direction of the
    first of light_groups (the luminance-weighted mean direction of the active candidates
    within `cone_deg` of the brightest). Zero vector when dark."""
    dirs, _ = light_groups(lights, cone_deg)
    return dirs[0] if len(dirs) else np.zeros(3, np.float32)


class ChooseParams(TaskParams):
    frames: int = Field(ge=1, description="frames per round in `lights`")


@task(version=1)
def choose_albedo(albedos: list[Albedo], lights: list[Lights], params: ChooseParams) -> Albedo:
    """The albedo of the round whose lights fit the frames best: the lowest mean RMS residual
    of its per-frame light solves (the earliest on a tie). `lights` holds the raw lights round
    after round, `params.frames` per round. Alternating albedo and lights need not improve
    every round (a misfitted body can send it astray), so the stage keeps the best round."""
    n = params.frames
    if len(lights) != len(albedos) * n:
        raise InputError(f"choose_albedo: {len(albedos)} rounds of {n} frames need {len(albedos) * n} lights, got {len(lights)}")
    means = []
    for r in range(len(albedos)):
        res = [w.residual for w in lights[r * n:(r + 1) * n] if w.valid]
        means.append(float(np.mean(res)) if res else float("inf"))
    best = int(np.argmin(means))
    log.info("albedo: round %d of %d fits the frames best (mean residuals %s)", best, len(albedos), [round(m, 5) for m in means])
    return albedos[best]
