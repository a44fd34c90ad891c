"""The strongest lights of a frame placed off the candidates' grid (beyond the thesis, §5.3).

The thesis' candidates are point lights at one distance, spread over a cap (ours ~10° apart,
tasks/light/illum.py). A real light between candidates, or nearer or farther than their
sphere, falls off across the body and casts its shadows differently from any one of them, and
the least squares approximate it with a cluster of neighbours whose sum is still wrong
where it matters: on the hand nearest the light, on the shadowed side. On dynamic_light (true
body, key light ~2.0 m from the body, candidates at the sequence's 2.36 m; its 12 relit
frames, the true albedo, the samples clear of any clipped pixel) adding the true light's
position as a 401st candidate took the relit body from 28.3 to 31.0 dB: the grid, not the
solve, was what the relit body lost.

`place_lights` therefore starts from the grid solve (`solve_frame_lights`, with its pruning)
and moves the `count` brightest active lights continuously: Nelder-Mead (scipy) over their
3D positions, every other active light kept where it is, all intensities and the ambient term
re-solved by non-negative least squares at every step (the intensities enter linearly, the
positions do not: variable projection), and each moved light's shadows cast afresh by Embree
rays against the body. A light may not come nearer the body's centre than the body's
farthest vertex plus `clearance_m`, nor go below the floor where the world has one. The
placed lights keep their slots in the candidates' arrays (their positions replaced); the
temporal filter (tasks/light/smooth.py) pools them with the neighbouring frames' lights by
direction and distance. The placement is kept only where it lowers the residual of the grid
solve.

Measured on dynamic_light's 12 relit frames with the recovered albedo (raw lights, before
the temporal filter): 27.49 dB with the grid alone; 28.69 dB with the brightest light placed
(60 evaluations); 28.67 dB with two (the default: yoga has a key and a fill); 28.65 dB with
two at 100 evaluations each. Placing the lights in the albedo's refinement rounds too gave
28.54 dB, so the rounds stay on the grid. Through the stage, the temporal filter included:
dynamic_light (true body) relit 27.6 -> 28.4 dB and its light found within 1.8° instead of
2.8° (median); yoga (true body) 32.3 -> 32.9 dB, its key light within 1.5° instead of 2.3°.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field, model_validator
from scipy.optimize import minimize, nnls

from schemas.params import TaskParams
from schemas.task import task
from tasks.light.albedo import Albedo
from tasks.light.illum import (LUMA, LightParams, Lights, LightSystem, _body_scene, _unit_normals, light_transport,
                               light_visibility, solve_frame_lights)
from tasks.light.sample import ColorSamples, MeshTopology, PosedSurface


class PlaceParams(TaskParams):
    frame: int = Field(ge=0)
    light: LightParams = Field(description="the grid solve's parameters (its frame must be `frame`)")
    count: int = Field(default=2, ge=0, description="the brightest active lights placed off the grid (0: the grid solve alone)")
    evals: int = Field(default=60, ge=1, description="Nelder-Mead evaluations per placed light")
    step_m: float = Field(default=0.15, gt=0, description="the initial simplex's step of a light's coordinates [m]")
    clearance_m: float = Field(default=0.2, ge=0, description=(
        "a placed light stays at least this far [m] beyond the body's farthest vertex from its centre"))

    @model_validator(mode="after")
    def _same_frame(self) -> PlaceParams:
        if self.light.frame != self.frame:
            raise ValueError(f"the grid solve's params are for frame {self.light.frame}, the placement's for frame {self.frame}")
        return self


def _nnls3(A: np.ndarray, albedo: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    """Per channel NNLS of (albedo_c * A) x_c = b_c: x (n, 3) and the summed squared residual."""
    x = np.zeros((A.shape[1], 3))
    ssr = 0.0
    for c in range(3):
        x[:, c], r = nnls(A * albedo[:, c:c + 1], b[:, c], maxiter=50 * A.shape[1])
        ssr += r * r
    return x, ssr


@task(version=1, libraries=("embreex", "scipy"))
def place_lights(system: LightSystem, samples: ColorSamples, albedo: Albedo, body: PosedSurface,
                 topology: MeshTopology, params: PlaceParams) -> tuple[Lights, np.ndarray]:
    """The frame's lights (as `solve_frame_lights`: the grid solve) with the params.count
    brightest active ones (by their share of the rendered luminance) moved off the grid to
    where they explain the samples best, and the shading (V, 3) float32 they give every
    validly sampled vertex (0 elsewhere). positions [m] world; intensities linear RGB
    [W/sr]; the residual is the RMS of A x - b over the solve's rows, as the grid solve's.
    A frame without samples, or dark, comes back as the grid solve left it."""
    lights, shading = solve_frame_lights(system, samples, albedo, body, topology, params.light)
    x0 = lights.intensity.astype(np.float64)
    on = np.nonzero(x0.max(1) > 0)[0]
    if not lights.valid or params.count == 0 or on.size == 0:
        return lights, shading
    idx = system.sampled
    sub = idx[system.rows]
    v, n = body.vertices.astype(np.float32), _unit_normals(body)
    vis = system.visibility()
    a = albedo.rgb[sub].astype(np.float64)
    # the brightest: the largest share of the rendered luminance (as the grid solve's pruning ranks them)
    G_on = light_transport(v[sub], n[sub], system.positions[on], None, visible=vis[system.rows][:, on]).astype(np.float64)
    share = ((a.T @ G_on).T * x0[on]) @ LUMA.astype(np.float64)
    order = np.argsort(-share, kind="stable")
    moved, kept = on[order[: params.count]], on[order[params.count:]]
    G_kept = G_on[:, order[params.count:]]
    cols_amb = samples.ao[sub].astype(np.float64)[:, None] if params.light.ambient else np.zeros((len(sub), 0))
    b = samples.rgb[sub].astype(np.float64)
    centre = system.centre.astype(np.float64)
    reach = float(np.max(np.linalg.norm(v.astype(np.float64) - centre[None], axis=1))) + params.clearance_m
    scene = _body_scene(body, topology)
    try:
        def columns(pos: np.ndarray) -> np.ndarray:
            return np.concatenate([light_transport(v[sub], n[sub], pos.astype(np.float32), scene).astype(np.float64), G_kept,
                                   cols_amb], 1)

        def energy(theta: np.ndarray) -> float:
            pos = theta.reshape(-1, 3)
            inside = np.maximum(0.0, reach - np.linalg.norm(pos - centre[None], axis=1)).sum()
            below = np.maximum(0.0, -pos[:, 2]).sum() if params.light.floor else 0.0
            return _nnls3(columns(pos), a, b)[1] + 1e3 * (inside + below)

        p0 = system.positions[moved].astype(np.float64).ravel()
        simplex = np.vstack([p0, p0[None] + params.step_m * np.eye(len(p0))])
        res = minimize(energy, p0, method="Nelder-Mead",
                       options={"initial_simplex": simplex, "maxfev": params.evals * len(moved), "xatol": 0.005, "fatol": 1e-10})
        placed = res.x.reshape(-1, 3)
        if energy(res.x) >= energy(p0):  # nowhere better than the grid (the simplex keeps its best vertex: ties only)
            return lights, shading
        x, ssr = _nnls3(columns(placed), a, b)
        positions = system.positions.copy()
        positions[moved] = placed.astype(np.float32)
        inten = np.zeros_like(x0)
        inten[moved] = x[: len(moved)]
        inten[kept] = x[len(moved): len(moved) + len(kept)]
        ambient = x[-1] if params.light.ambient else np.zeros(3)
        lit = np.nonzero(inten.max(1) > 0)[0]
        out = np.zeros_like(shading)
        if lit.size:  # every sampled vertex's shading: the moved lights' shadows cast afresh
            seen = vis[:, lit].copy()
            fresh = np.isin(lit, moved)
            seen[:, fresh] = light_visibility(v[idx], n[idx], positions[lit[fresh]], scene)
            out[idx] = light_transport(v[idx], n[idx], positions[lit], None, visible=seen) @ inten[lit]
        out[idx] += samples.ao[idx, None] * ambient[None]
    finally:
        scene.close()
    resid = float(np.sqrt(ssr / b.size))
    return Lights(positions=positions, intensity=inten.astype(np.float32), ambient=ambient.astype(np.float32), centre=system.centre,
                  valid=True, residual=round(resid, 6), points=lights.points, active=int(lit.size), frame=lights.frame), out
