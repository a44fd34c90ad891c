"""Garment simulation on the moving body with newton's VBD cloth solver (on the CPU).

The body is one triangle-mesh collision shape whose points *and velocities* are rewritten
and whose BVH is refitted every substep (the body deforms every frame: skinning); the
collision pipeline then finds cloth-body contacts, with friction against the mesh's own
surface velocity, so the cloth is carried along instead of slipping. This is the mechanism
newton supports for a deforming collider; kinematic body particles barely drag the cloth.

After every solver step the cloth is strain-limited (Provot's isotropic limiter, each sweep
followed by the push out of the body): the skinned body's surface stretches by up to 270 % under a
raised arm, and VBD's few iterations let the cloth pressed onto it follow (single edges of a
T-shirt reached 1,000 %); production cloth solvers cap strain the same way. A last pass then
shortens whatever edge the skin's planes and the pushes left beyond `strain_final` without
regard for the skin (where the two constraints conflict, the stretch bar wins and a vertex may
end a few mm inside the body). After the frame's last substep, with the body held at the frame's
pose, the three passes (skin-aware limiter, push out, final cap) are repeated while anything is
left inside: where an arm presses on the torso the cloth between them is pinched, and a single
round leaves up to 1.2 % of a T-shirt inside; a few rounds let the cloth around the pinch give.

One node per frame: the garment's state (positions, velocities) at the previous frame and the
body at both frames in, the state at this frame out. Substep s of S sees the body linearly
interpolated between the two frames and moving at their difference times the frame rate.

The simulator (newton model, solver, collision pipeline) is a per-worker resource cached by
garment and body topology: built once, then every node overwrites its whole state, so a node's
result depends only on its inputs (checked bit for bit in the tests).
"""

from __future__ import annotations

import hashlib
import math
import logging
import dataclasses
import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.body.joints import INDEX
from tasks.body.rig import Poser, Rig
from tasks.cloth.garment import Garment, vertex_normals
from tasks.cloth.query import Closest, closest_points, query_mesh, quiet_warp, warp_mesh

log = logging.getLogger(__name__)


class SimParams(TaskParams):
    """Solver settings (one simulated frame)."""

    frame: int = Field(default=0, description="the frame this node simulates (bookkeeping; in the key)")
    fps: float = Field(default=25.0, gt=0, description="the sequence's frame rate [1/s]")
    substeps: int = Field(default=8, ge=1, le=1000, description=(
        "solver steps per frame at least (5 let a tube slide off the body; on the fitted yoga 8 instead of 10, with the "
        "strain limiter, cost the T-shirt little: the highest 99th percentile of edge stretch 12.4 % instead of 11.9 %)"))
    max_substep_s: float = Field(default=0.005, gt=0, description=(
        "no solver step is longer than this [s]: footage below 25 fps gets more substeps per frame (at 2.5 fps a "
        "T-shirt tore with 10)"))
    iterations: int = Field(default=4, ge=1, le=100, description=(
        "VBD iterations per substep (each ~15 ms for 4,100 vertices on one core). Before strain limiting 6 let the drape into "
        "a pose with the arms down tear the armpits; with it, on the fitted yoga, 4 instead of 8 halved the solver's time "
        "and, with 256 limiter sweeps, lowered the worst edge of the T-shirt over the sequence from 105 % to 81 %"))
    contact_ke: float = Field(default=1.0e5, gt=0, description="cloth-body contact stiffness [N/m]")
    contact_kd: float = Field(default=1.0e-2, ge=0, description="cloth-body contact damping")
    contact_margin: float = Field(default=0.01, gt=0, description="contacts are gathered this far from the body [m]")
    sag_limit: float | None = Field(default=0.02, ge=0, description=(
        "directional strain limit against sag: no edge stays stretched beyond this fraction while the garment hangs "
        "(None: off, VBD alone)"))
    sag_band: float = Field(default=0.008, gt=0, description="height of the bands the top-down pass works through [m]")
    strain_limit: float | None = Field(default=0.1, ge=0, description=(
        "isotropic strain limiting (Provot 1995, as production cloth solvers do): after each solver step every edge "
        "stretched beyond this fraction of its rest length is pulled back, in Gauss-Seidel sweeps each followed by the "
        "push out of the body. The skinned body's own surface stretches by up to 270 % under a raised arm, and the cloth "
        "pressed onto it by the contacts follows it unless it is held (None: off)"))
    strain_iterations: int = Field(default=256, ge=1, le=10000, description=(
        "Gauss-Seidel sweeps of the strain limiter per solver step at most (it stops once a sweep moves nothing, which "
        "in a crease it never does). On the fitted yoga T-shirt 256 instead of 128 lowered the highest 99th percentile of "
        "edge stretch from 13.5 % to 11.9 % and the frames with an edge over 15 % from 139 to 129; 64 let single edges "
        "in the forward fold reach 7x their rest length"))
    strain_final: float | None = Field(default=0.14, ge=0, description=(
        "after the push out of the body, every edge still stretched beyond this fraction of its rest length (where the "
        "skin's planes and the pushes held the limiter back: a crease, or cloth wrapped round a bulging skinned limb) "
        "is shortened to it without regard for the skin, so that no edge of a simulated frame ends beyond it; the few "
        "vertices this moves are left at most a few mm inside the body (the penetration check counts them) and go out "
        "again in the next substep (None: off). On yoga's true body, frames 61-74, it took the T-shirt's worst edge "
        "from 24 % to 14 % and left no vertex inside"))
    final_iterations: int = Field(default=64, ge=1, le=10000, description="Gauss-Seidel sweeps of that last pass at most")
    tether_radius: float = Field(default=0.08, ge=0, description=(
        "motion constraints (NvCloth's, Unreal's 'max distance'): a garment vertex stays within this distance [m] of where "
        "it sat on the rest body, carried along by the skin: a safety net against a garment sliding off (tighter "
        "radii force the skin's own skinning stretch onto the cloth when the arms rise; 0: off)"))
    tether_loose: float = Field(default=1.5, ge=0, description="the radius grows by this much per metre the vertex stood off the skin at rest (a skirt swings)")
    tether_hang: float = Field(default=0.5, ge=0, description=(
        "... and by this much per metre the vertex hung below the hip joints at rest: a skirt's hem, bound to the thigh "
        "it was closest to, must be free to span the stance when the legs part. In yoga's warrior-2 lunge (true body, "
        "frames 191-220), a dress hem held at 17 cm stretched the skirt's edges by 23 % and left 3.5 % of its vertices "
        "inside the thighs; at 0.5 (35 cm at the hem) the worst edge was 10.3 % and none was inside. A T-shirt's hem "
        "hangs a few cm below the hips"))
    push_gap: float | None = Field(default=0.002, ge=0, description=(
        "after each substep, garment vertices the solver left inside the body are put back on the skin this far out [m], "
        "their velocity into the skin removed (None: off)"))
    relax_rounds: int = Field(default=8, ge=0, le=1000, description=(
        "after a frame's last substep (and after a crossfade), with the body held still, rounds of the three passes (the "
        "limiter at `strain_limit` against the skin's planes, the push out, the cap at `strain_final`) while a garment "
        "vertex is still inside the body (0: none). On the fitted yoga, where the fitted upper arm presses 1-7 mm into "
        "the torso (frames 160-168; more than the true arm does), the T-shirt pinched between them kept 1.21 % of its "
        "vertices inside a crossfaded frame with one round; 8 rounds left 0.18 % (0.4 s), 3 left 0.60 %. Over the whole "
        "sequence 8 rounds took the worst frame from 1.21 % to 0.73 % (on the true body 0.26 % to 0.14 %) for 3 % more "
        "simulation time; a pinch they do not clear stays within the cap, flagged if over `max_inside_frac`"))
    relax_iterations: int = Field(default=512, ge=1, le=10000, description="Gauss-Seidel sweeps of each strain pass of those rounds at most")
    air_damping: float = Field(default=0.0, ge=0, description="velocity damping per second while draping (0: none)")
    # quality thresholds
    max_inside_frac: float = Field(default=0.01, ge=0, le=1, description="a frame with more garment vertices inside the body is flagged")
    max_stretch: float = Field(default=0.15, ge=0, description="a frame whose longest edge is stretched more than this (fraction of rest) is flagged")
    explode_stretch: float = Field(default=3.0, gt=0, description=(
        "the simulation has exploded (it stops) when 0.5 % of the edges are stretched beyond this (a single edge pinched "
        "between arm and torso is not an explosion; arms raised overhead stretch a T-shirt's shoulders by 100 % in "
        "places and are flagged, not stopped)"))
    spike_ratio: float = Field(default=25.0, gt=1, description="a frame whose kinetic energy jumps by this factor over the previous frame's is flagged")
    spike_floor: float = Field(default=0.02, ge=0, description="... when it also exceeds this many joules")
    explode_speed: float = Field(default=20.0, gt=0, description="a garment vertex faster than this [m/s] means an explosion: it stops")
    recover: bool = Field(default=True, description=(
        "after an explosion in a frame (a fitted body that jumps or folds into itself), put the garment back on the body "
        "(carried from the rest pose by the nearest body vertices, settled for `recover_frames`) and go on, flagging the "
        "frame; False: stop there"))
    recover_frames: int = Field(default=3, ge=1, description="frames of damped settling after a recovery")


@dataclass(frozen=True)
class ClothState:
    """The garment at one frame.

    positions, velocities (N, 3) float32 [m], [m/s] world; frame: the frame index (-1: rest);
    quality: inside_frac (garment vertices inside the body), stretch_max / stretch_mean /
    stretch_p99 (edge length over rest, minus 1: the largest, the mean absolute, the 99th percentile), kinetic [J], kinetic_ratio (over the previous frame's),
    flagged: which check failed ("" if none)."""

    positions: np.ndarray
    velocities: np.ndarray
    frame: int
    inside_frac: float
    stretch_max: float
    stretch_mean: float
    stretch_p99: float
    kinetic: float
    kinetic_ratio: float
    flagged: str


@dataclass(frozen=True)
class PosedBody:
    """The posed body of one frame as the cloth sees it (decodes the synthetic BodyFrame and the
    fitted FittedBody alike): vertices (V, 3) float32 [m] world; root_translation (3,) float32
    [m]; rotvecs (J, 3) float32 [rad] the major joints' rotations."""

    vertices: np.ndarray
    root_translation: np.ndarray
    rotvecs: np.ndarray


class SimulationExploded(InputError):
    """The cloth blew up: the frame and the failing measure are in the message."""


# --------------------------------------------------------------------------------------
# the per-worker simulator
def hip_height(rig: Rig) -> float:
    """The height [m] of the hip joints (the heads of the thighs) on the rest body."""
    h = np.asarray(rig.heads, np.float64)
    return float(0.5 * (h[INDEX["upperleg01.L"], 2] + h[INDEX["upperleg01.R"], 2]))


class EngineConfig(TaskParams):
    """The cloth simulator resource: which newton solver runs on which device."""

    solver: str = Field(default="vbd", description="newton's VBD cloth solver")
    device: str = Field(default="cpu")


class _Sim:
    """newton model + VBD solver + collision pipeline for one garment on one body topology."""

    def __init__(self, garment: Garment, body_vertices: np.ndarray, body_faces: np.ndarray, params: SimParams, device: str,
                 hips: float):
        import newton
        import warp as wp

        quiet_warp()
        m = garment.material
        b = newton.ModelBuilder(up_axis=newton.Axis.Z)
        b.add_cloth_mesh(pos=wp.vec3(0.0, 0.0, 0.0), rot=wp.quat_identity(), scale=1.0, vel=wp.vec3(0.0, 0.0, 0.0),
                         vertices=[wp.vec3(*p) for p in garment.vertices.astype(np.float64)],
                         indices=garment.faces.ravel().tolist(), density=m.density,
                         tri_ke=m.stretch_stiffness, tri_ka=m.stretch_stiffness, tri_kd=m.stretch_damping,
                         edge_ke=m.bend_stiffness, edge_kd=m.bend_damping, particle_radius=m.thickness)
        b.color()
        self.body_mesh = newton.Mesh(np.asarray(body_vertices, np.float32), np.asarray(body_faces, np.int32).ravel(),
                                     compute_inertia=False)
        cfg = newton.ModelBuilder.ShapeConfig(ke=params.contact_ke, kd=params.contact_kd, mu=m.friction, density=0.0)
        self.shape = b.add_shape_mesh(body=-1, mesh=self.body_mesh, cfg=cfg)
        self.model = b.finalize(device=device)
        self.model.soft_contact_ke = params.contact_ke
        self.model.soft_contact_kd = params.contact_kd
        self.model.soft_contact_mu = m.friction
        self.solver = newton.solvers.SolverVBD(self.model, iterations=params.iterations)
        self.pipeline = newton.CollisionPipeline(self.model, soft_contact_gap=params.contact_margin)
        self.contacts = self.pipeline.contacts()
        self.s0, self.s1 = self.model.state(), self.model.state()
        self.control = self.model.control()
        self.wmesh = self.body_mesh.mesh
        self.device = device
        # motion constraints: each garment vertex bound to its closest rest-body triangle
        q = closest_points(body_vertices, body_faces, garment.vertices, radius=1.0)
        if (q.face < 0).any():
            raise InputError("garment vertices lie more than 1 m from the body")
        self.tri = np.asarray(body_faces, np.int64)[q.face]
        self.bary = _barycentric(np.asarray(body_vertices, np.float64)[self.tri], q.point)
        self.offset = np.maximum(q.signed, 0.0)
        hang = np.maximum(hips - garment.vertices[:, 2].astype(np.float64), 0.0)  # below the hip joints [m]
        self.radius = params.tether_radius + params.tether_loose * self.offset + params.tether_hang * hang
        self.body_faces = np.asarray(body_faces, np.int64)
        self.tethers = params.tether_radius > 0
        self.push_gap = params.push_gap
        e = _edges(garment.faces)
        self.dir_edges = np.concatenate([e, e[:, ::-1]]).astype(np.int64)
        rest = garment.vertices.astype(np.float64)
        rl = np.linalg.norm(rest[self.dir_edges[:, 0]] - rest[self.dir_edges[:, 1]], axis=1)
        self.sag_limit = params.sag_limit
        self.sag_band = params.sag_band
        self.dir_cap = rl * (1.0 + (params.sag_limit or 0.0))
        self.strain = params.strain_limit
        self.strain_iterations = params.strain_iterations
        self.limiter = StrainLimiter(self.dir_edges[: len(e)], rl[: len(e)] * (1.0 + (params.strain_limit or 0.0)))
        self.final = _final_limiter(garment, params.strain_final) if params.strain_final is not None else None
        self.final_iterations = params.final_iterations
        self.relax_rounds = params.relax_rounds if None not in (params.push_gap, params.strain_limit, params.strain_final) else 0
        self.relax_iterations = params.relax_iterations

    def hold_up(self, x: np.ndarray) -> np.ndarray:
        """Directional strain limiting against gravity's sag: vertices taken from the highest
        down, in bands of `sag_band`, each pulled back towards its (already final) higher
        neighbours along every edge stretched beyond (1 + sag_limit) x rest. VBD's few
        iterations per substep leave a hanging garment sagging by a bias that grows with
        its length; one such top-down pass removes it, as follow-the-leader does for hair."""
        if self.sag_limit is None:
            return x
        return hold_up(x, self.dir_edges, self.dir_cap, self.sag_band)

    def limit_strain(self, x: np.ndarray, v: np.ndarray, vel: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Strain limiting at (1 + strain_limit) x rest, with the vertices within 5 cm of the body
        held outside the skin's tangent plane under them (`push_gap` out once pushed): x, v (N, 3)
        positions [m] and velocities [m/s] after the solver step, vel (V, 3) the skin's velocity;
        returns the new (positions, velocities). The limiter's own displacements become velocity
        (over `dt` [s]); the pushes do not, they only remove the velocity into the skin."""
        if self.strain is None:
            return x, v
        if self.push_gap is None:
            lim = self.limiter(x, self.strain_iterations)
            return lim.positions, v + (lim.positions - x) / dt
        c = query_mesh(self.wmesh, x, radius=0.05)
        near = np.flatnonzero(c.face >= 0)
        lim = self.limiter(x, self.strain_iterations, near, c.point[near], c.normal[near], self.push_gap)
        v = v + (lim.positions - x - lim.pushed) / dt
        pushed = (lim.pushed != 0).any(axis=1)
        if pushed.any():
            _no_velocity_into_skin(v, pushed, c.normal[pushed], vel[inside_body(c, pushed, self.body_faces)])
        return lim.positions, v

    def push_out(self, x: np.ndarray, v: np.ndarray, vel: np.ndarray) -> None:
        """Garment vertices inside the body (pinched in an armpit, or pulled in by the strain
        limiter) put back on the skin `push_gap` out, their velocity into the skin removed; in place."""
        c = query_mesh(self.wmesh, x, radius=0.05)
        inside = _onto_skin(x, c, self.push_gap)
        if inside.any():
            _no_velocity_into_skin(v, inside, c.normal[inside], vel[inside_body(c, inside, self.body_faces)])

    def anchors(self, body: np.ndarray) -> np.ndarray:
        """(N, 3) float64: where each garment vertex sits on the body `body` (V, 3) as it sat on
        the rest body (same barycentric point, same offset along the skin's normal)."""
        b = np.asarray(body, np.float64)
        n = vertex_normals(b, self.body_faces)
        t = self.tri
        p = np.einsum("nk,nkd->nd", self.bary, b[t])
        nn = np.einsum("nk,nkd->nd", self.bary, n[t])
        nn /= np.maximum(np.linalg.norm(nn, axis=1, keepdims=True), 1e-12)
        return p + self.offset[:, None] * nn

    def tether(self, x: np.ndarray, anchor: np.ndarray) -> np.ndarray:
        """Vertices farther than their radius from their anchor pulled back onto that sphere."""
        d = x - anchor
        L = np.linalg.norm(d, axis=1)
        over = L > self.radius
        if not over.any():
            return x
        out = x.copy()
        out[over] = anchor[over] + d[over] * (self.radius[over] / L[over])[:, None]
        return out

    def _set_body(self, verts: np.ndarray, vel: np.ndarray) -> None:
        import warp as wp

        self.wmesh.points.assign(wp.array(verts, dtype=wp.vec3, device=self.device))
        self.wmesh.velocities.assign(wp.array(vel, dtype=wp.vec3, device=self.device))
        self.wmesh.refit()

    def _set_bounds(self, lo: np.ndarray, hi: np.ndarray) -> None:
        a = self.model.shape_collision_aabb_lower.numpy()
        c = self.model.shape_collision_aabb_upper.numpy()
        a[self.shape], c[self.shape] = lo, hi
        self.model.shape_collision_aabb_lower.assign(a)
        self.model.shape_collision_aabb_upper.assign(c)

    def advance(self, x: np.ndarray, v: np.ndarray, body0: np.ndarray, body1: np.ndarray, duration: float,
                substeps: int, damping: float = 0.0) -> tuple[np.ndarray, np.ndarray, float]:
        """Simulate `duration` [s] in `substeps` steps while the body goes from body0 to body1
        (V, 3); returns the garment's (positions, velocities) (N, 3) float32 and its fastest
        vertex's speed at the end [m/s]. After every solver step: the top-down sag limiter, the
        motion constraints, strain limiting against the skin's tangent planes, vertices still
        inside the body put back on the skin, then the edges still beyond `strain_final`
        shortened to it; after the last one, `relax_out` with the body at body1."""
        import warp as wp

        self.s0.particle_q.assign(wp.array(np.asarray(x, np.float32), dtype=wp.vec3, device=self.device))
        self.s0.particle_qd.assign(wp.array(np.asarray(v, np.float32), dtype=wp.vec3, device=self.device))
        b0, b1 = np.asarray(body0, np.float32), np.asarray(body1, np.float32)
        both = np.concatenate([b0, b1])
        pad = 0.1
        self._set_bounds(both.min(0) - pad, both.max(0) + pad)
        dt = duration / substeps
        vel = ((b1 - b0) / duration).astype(np.float32)
        if self.tethers:  # anchors move with the skin; between frames they are interpolated like it
            anc0, anc1 = self.anchors(b0), self.anchors(b1)
        for s in range(1, substeps + 1):
            a = np.float32(s / substeps)
            self._set_body(b0 + a * (b1 - b0), vel)
            self.pipeline.collide(self.s0, self.contacts)
            self.s0.clear_forces()
            self.solver.step(self.s0, self.s1, self.control, self.contacts, dt)
            self.s0, self.s1 = self.s1, self.s0
            q = self.s0.particle_q.numpy().astype(np.float64)
            qd = self.s0.particle_qd.numpy().astype(np.float64)
            q2 = self.hold_up(q)
            q2 = self.tether(q2, anc0 + float(a) * (anc1 - anc0)) if self.tethers else q2
            qd = (qd + (q2 - q) / dt) * max(0.0, 1.0 - damping * dt)
            q2, qd = self.limit_strain(q2, qd, vel, dt)
            if self.push_gap is not None:  # what is still inside goes out (only after the last substep
                self.push_out(q2, qd, vel)  # let a T-shirt edge reach 4x its rest length in the fold)
            if self.final is not None:  # and no edge stays beyond the final cap, skin or not
                q3 = self.final(q2, self.final_iterations).positions
                qd = qd + (q3 - q2) / dt
                q2 = q3
            self.s0.particle_q.assign(q2.astype(np.float32))
            self.s0.particle_qd.assign(qd.astype(np.float32))
        xo = self.s0.particle_q.numpy().astype(np.float32)
        vo = self.s0.particle_qd.numpy().astype(np.float32)
        if self.relax_rounds:  # its moves are position corrections, like the pushes: no velocity
            xs, _ = relax_out(xo, b1, self.body_faces, self.limiter, self.final, self.push_gap, self.relax_rounds,
                              self.relax_iterations)
            xo = xs.astype(np.float32)
        top = float(np.sqrt((vo.astype(np.float64) ** 2).sum(1).max())) if len(vo) else 0.0
        return xo, vo, top


class ClothEngine:
    """A per-worker cache of simulators, keyed by garment, body topology and solver settings."""

    def __init__(self, config: EngineConfig) -> None:
        self.config = config
        self._sims: dict[str, _Sim] = {}

    def identity(self) -> dict[str, Any]:
        import newton
        import warp

        return {"newton": newton.__version__, "warp": warp.__version__, "config": self.config.model_dump(mode="json")}

    def sim(self, garment: Garment, rig: Rig, params: SimParams) -> _Sim:
        """The simulator of `garment` on `rig`'s body (bound to its rest pose)."""
        h = hashlib.sha256()
        for a in (garment.vertices, garment.faces, rig.vertices, rig.faces):
            h.update(np.ascontiguousarray(a).tobytes())
        h.update(garment.material.model_dump_json().encode())
        h.update(params.model_dump_json(include={"iterations", "contact_ke", "contact_kd", "contact_margin", "tether_radius", "tether_loose", "tether_hang", "sag_limit", "sag_band", "push_gap", "strain_limit", "strain_iterations", "strain_final", "final_iterations"}).encode())
        key = h.hexdigest()
        if key not in self._sims:
            if len(self._sims) >= 2:  # a worker seldom alternates between more garments
                self._sims.pop(next(iter(self._sims)))
            self._sims[key] = _Sim(garment, rig.vertices, rig.faces, params, self.config.device, hips=hip_height(rig))
        return self._sims[key]


def load_cloth_engine(config: EngineConfig) -> ClothEngine:
    __import__("newton")  # fail here, at the worker's start, when it is missing
    quiet_warp()

    return ClothEngine(config)


@functools.cache
def _sag_kernel():
    import warp as wp

    quiet_warp()

    @wp.kernel
    def top_down(x: wp.array(dtype=wp.vec3), a: wp.array(dtype=wp.int32), b: wp.array(dtype=wp.int32),
                 cap: wp.array(dtype=float), starts: wp.array(dtype=wp.int32), acc: wp.array(dtype=wp.vec3),
                 cnt: wp.array(dtype=wp.int32)):
        # one thread: band after band from the top; within a band (the edges from its
        # vertices a up to higher vertices b) the corrections are averaged per vertex
        for seg in range(starts.shape[0] - 1):
            for i in range(starts[seg], starts[seg + 1]):
                d = x[b[i]] - x[a[i]]
                L = wp.length(d)
                if L > cap[i] and d[2] > 0.5 * L:  # stretched and mostly vertical: sag
                    acc[a[i]] = acc[a[i]] + d * ((L - cap[i]) / L)
                    cnt[a[i]] = cnt[a[i]] + 1
            for i in range(starts[seg], starts[seg + 1]):
                k = a[i]
                if cnt[k] > 0:
                    x[k] = x[k] + acc[k] / float(cnt[k])
                    acc[k] = wp.vec3(0.0)
                    cnt[k] = 0

    return top_down


def hold_up(x: np.ndarray, edges: np.ndarray, cap: np.ndarray, band_height: float) -> np.ndarray:
    """The top-down sag limiter (`_Sim.hold_up`): x (N, 3) [m] positions (z up); edges (E, 2)
    directed vertex pairs (both directions of every edge); cap (E,) [m] the longest each may be
    while hanging; band_height [m]. Vertices are taken in bands of `band_height` from the
    highest down; each is moved by the mean correction of its edges up to a higher band that
    are stretched beyond their cap and mostly vertical. Returns new positions (N, 3) float64
    (worked in float32 in a one-thread warp kernel, like the solver)."""
    import warp as wp

    x = np.asarray(x, np.float64)
    edges = np.asarray(edges, np.int64)
    if edges.ndim != 2 or edges.shape[1] != 2 or np.shape(cap) != (len(edges),) or x.ndim != 2 or x.shape[1] != 3:
        raise InputError(f"hold_up: needs (N, 3) positions, (E, 2) edges and (E,) caps, got {x.shape}, {edges.shape} and {np.shape(cap)}")
    z = x[:, 2]
    band = np.floor((z.max() - z) / band_height).astype(np.int64)
    a, b = edges[:, 0], edges[:, 1]
    up = band[b] < band[a]  # b lies in a higher band than a
    a, b, c = a[up], b[up], np.asarray(cap, np.float64)[up]
    order = np.argsort(band[a], kind="stable")
    a, b, c = a[order], b[order], c[order]
    ba = band[a]
    starts = np.r_[np.flatnonzero(np.r_[True, ba[1:] != ba[:-1]]), len(a)] if len(a) else np.zeros(1, np.int64)
    dev = "cpu"
    wx = wp.array(x.astype(np.float32), dtype=wp.vec3, device=dev)
    wp.launch(_sag_kernel(), dim=1, device=dev, inputs=[
        wx, wp.array(a.astype(np.int32), dtype=wp.int32, device=dev), wp.array(b.astype(np.int32), dtype=wp.int32, device=dev),
        wp.array(c.astype(np.float32), dtype=float, device=dev), wp.array(starts.astype(np.int32), dtype=wp.int32, device=dev),
        wp.zeros(len(x), dtype=wp.vec3, device=dev), wp.zeros(len(x), dtype=wp.int32, device=dev)])
    return wx.numpy().astype(np.float64)


@functools.cache
def _strain_kernel():
    import warp as wp

    quiet_warp()

    @wp.kernel
    def sweep(x: wp.array(dtype=wp.vec3), a: wp.array(dtype=wp.int32), b: wp.array(dtype=wp.int32),
              cap: wp.array(dtype=float), iterations: int, near: wp.array(dtype=wp.int32),
              plane_p: wp.array(dtype=wp.vec3), plane_n: wp.array(dtype=wp.vec3), gap: float,
              pushed: wp.array(dtype=wp.vec3), stamp: wp.array(dtype=wp.int32), sweeps: wp.array(dtype=wp.int32)):
        # one thread (the CPU runs it serially): Gauss-Seidel sweeps over the edges in their
        # order, each followed by the projection of the `near` vertices out of their skin
        # plane, until a sweep moves nothing. stamp[v] is the last sweep that moved v: an edge
        # neither of whose ends moved since it was last checked is still within its cap and is
        # skipped, with the same result (it saves little where a crease keeps many moving).
        done = int(0)
        for it in range(1, iterations + 1):
            moved = int(0)
            for i in range(a.shape[0]):
                ia = a[i]
                ib = b[i]
                if stamp[ia] >= it - 1 or stamp[ib] >= it - 1:
                    d = x[ib] - x[ia]
                    L = wp.length(d)
                    if L > cap[i] * 1.0001:
                        c = d * (0.5 * (L - cap[i]) / L)
                        x[ia] = x[ia] + c
                        x[ib] = x[ib] - c
                        stamp[ia] = it
                        stamp[ib] = it
                        moved = moved + 1
            for j in range(near.shape[0]):
                k = near[j]
                if stamp[k] >= it - 1:
                    s = wp.dot(x[k] - plane_p[j], plane_n[j])
                    if s < 0.0:
                        c = plane_n[j] * (gap - s)
                        x[k] = x[k] + c
                        pushed[k] = pushed[k] + c
                        stamp[k] = it
                        moved = moved + 1
            done = it
            if moved == 0:
                break
        sweeps[0] = done

    return sweep


@dataclass(frozen=True)
class Limited:
    """What `StrainLimiter` did: positions (N, 3) float64 [m]; pushed (N, 3) float64 [m], the
    part of each vertex's displacement that came from the skin planes (not a motion of the
    cloth: it carries no velocity); sweeps, how many it took (the limit when it did not settle)."""

    positions: np.ndarray
    pushed: np.ndarray
    sweeps: int


class StrainLimiter:
    """Isotropic strain limiting (Provot 1995) on a fixed set of edges: every edge longer than
    its cap shortened to it, both ends moved by half the excess along the edge, in Gauss-Seidel
    sweeps over the edges in a fixed order (one warp kernel thread on the CPU, whatever device
    the solver runs on; deterministic). Optionally each sweep is followed by pushing vertices
    near the body back out of the skin's tangent plane under them: in a crease the two fight, and
    settling them together in one loop (rather than in alternating rounds) is what holds the
    cloth. Edges whose ends did not move since they were last checked are skipped.

    Measured on a folded T-shirt (99th percentile 85 %): 32 sweeps bring it to 31 % in 7 ms,
    where 32 Jacobi passes in numpy reach 51 % in 84 ms.

    edges (E, 2) int vertex pairs; cap (E,) [m] the longest each edge may be."""

    def __init__(self, edges: np.ndarray, cap: np.ndarray) -> None:
        import warp as wp

        edges = np.asarray(edges)
        cap = np.asarray(cap, np.float64)
        if edges.ndim != 2 or edges.shape[1] != 2 or cap.shape != (len(edges),):
            raise InputError(f"limit_strain: needs (E, 2) edges and (E,) caps, got {edges.shape} and {cap.shape}")
        self.n_edges = len(edges)
        self.cap64 = cap
        self.edges = edges.astype(np.int64)
        self._a = wp.array(edges[:, 0].astype(np.int32), dtype=wp.int32, device="cpu")
        self._b = wp.array(edges[:, 1].astype(np.int32), dtype=wp.int32, device="cpu")
        self._cap = wp.array(cap.astype(np.float32), dtype=float, device="cpu")

    def __call__(self, x: np.ndarray, iterations: int, near: np.ndarray | None = None, point: np.ndarray | None = None,
                 normal: np.ndarray | None = None, gap: float = 0.0) -> Limited:
        """x (N, 3) [m] -> `Limited` (worked in float32, like the solver). near (K,) int: the
        vertices held outside the planes through point (K, 3) [m] with unit normal (K, 3), at
        `gap` [m] once pushed; None: no planes. A garment with no edge over its cap and no
        vertex behind its plane comes back unchanged."""
        import warp as wp

        x = np.asarray(x, np.float64)
        n = len(x)
        near = np.zeros(0, np.int64) if near is None else np.asarray(near, np.int64)
        k = len(near)
        point = np.zeros((0, 3)) if point is None else np.asarray(point, np.float64)
        normal = np.zeros((0, 3)) if normal is None else np.asarray(normal, np.float64)
        if point.shape != (k, 3) or normal.shape != (k, 3) or (k and (near.min() < 0 or near.max() >= n)):
            raise InputError(f"limit_strain: needs (K,) vertex indices below {n} with (K, 3) plane points and normals, "
                             f"got {near.shape}, {point.shape}, {normal.shape}")
        unchanged = Limited(x.copy(), np.zeros_like(x), 0)
        if iterations < 1:
            return unchanged
        d = x[self.edges[:, 1]] - x[self.edges[:, 0]]
        over = self.n_edges and (np.sqrt(np.einsum("ij,ij->i", d, d)) > self.cap64 * 1.0001).any()
        behind = k and (np.einsum("ij,ij->i", x[near] - point, normal) < 0).any()
        if not over and not behind:
            return unchanged
        dev = "cpu"
        wx = wp.array(x.astype(np.float32), dtype=wp.vec3, device=dev)
        pushed = wp.zeros(n, dtype=wp.vec3, device=dev)
        sweeps = wp.zeros(1, dtype=wp.int32, device=dev)
        wp.launch(_strain_kernel(), dim=1, device=dev, inputs=[
            wx, self._a, self._b, self._cap, int(iterations), wp.array(near.astype(np.int32), dtype=wp.int32, device=dev),
            wp.array(point.astype(np.float32), dtype=wp.vec3, device=dev),
            wp.array(normal.astype(np.float32), dtype=wp.vec3, device=dev), float(gap), pushed,
            wp.zeros(n, dtype=wp.int32, device=dev), sweeps])
        return Limited(wx.numpy().astype(np.float64), pushed.numpy().astype(np.float64), int(sweeps.numpy()[0]))


def limit_strain(x: np.ndarray, edges: np.ndarray, cap: np.ndarray, iterations: int) -> np.ndarray:
    """`StrainLimiter(edges, cap)(x, iterations).positions`: x (N, 3) [m] positions, edges (E, 2),
    cap (E,) [m]; returns the new positions (N, 3) float64."""
    return StrainLimiter(edges, cap)(x, iterations).positions


def relax_out(x: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray, skin: StrainLimiter, final: StrainLimiter,
              gap: float, rounds: int, iterations: int) -> tuple[np.ndarray, int]:
    """Garment positions x (N, 3) [m] on a body held still (vertices (V, 3) [m], faces (F, 3)):
    while a vertex is inside the body, at most `rounds` rounds of `skin` (the strain limiter at
    the working cap) against the tangent planes of the skin within 5 cm, the vertices still
    inside put back on the skin `gap` [m] out, and `final` (the cap no edge may end beyond),
    each limiter at most `iterations` sweeps. Returns (positions (N, 3) float64, rounds run).
    Every round ends with `final`, so the result is never stretched beyond it; what it
    removes is the cloth the last cap pulled back into a pinch."""
    x = np.asarray(x, np.float64)
    mesh = warp_mesh(body_vertices, body_faces)  # the body is still: one BVH for every query
    for k in range(rounds):
        c = query_mesh(mesh, x, radius=0.05)
        if not ((c.face >= 0) & (c.signed < 0)).any():
            return x, k
        near = np.flatnonzero(c.face >= 0)
        x = skin(x, iterations, near, c.point[near], c.normal[near], gap).positions
        _onto_skin(x, query_mesh(mesh, x, radius=0.05), gap)
        x = final(x, iterations).positions
    return x, rounds


def _onto_skin(x: np.ndarray, c: Closest, gap: float) -> np.ndarray:
    """The vertices of x (N, 3) [m] that `c` (their closest body points) finds inside the body
    put on the skin `gap` [m] out along its normal, in place; returns which (N,) bool."""
    inside = (c.face >= 0) & (c.signed < 0)
    x[inside] = c.point[inside] + gap * c.normal[inside]
    return inside


def _no_velocity_into_skin(v: np.ndarray, sel: np.ndarray, normal: np.ndarray, skin_vel: np.ndarray) -> None:
    """The velocity of the garment vertices `sel` selects (of v (N, 3) [m/s], in place) into the
    skin (unit normals (K, 3), moving at skin_vel (K, 3) [m/s]) removed; away from it kept."""
    vn = np.einsum("ij,ij->i", v[sel] - skin_vel, normal)
    v[sel] -= np.minimum(vn, 0.0)[:, None] * normal


def inside_body(c, inside: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The body vertex whose velocity stands for the skin's under each garment vertex that
    `inside` selects: the first corner of its closest body face (c: a Closest)."""
    return faces[c.face[inside], 0]


def _barycentric(tri: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(N, 3) barycentric coordinates of points p (N, 3) in triangles tri (N, 3, 3)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = np.maximum(d00 * d11 - d01 * d01, 1e-30)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    return np.column_stack([1.0 - v - w, v, w])


# --------------------------------------------------------------------------------------
# quality
def _edges(faces: np.ndarray) -> np.ndarray:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def edge_stretch(rest: np.ndarray, now: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(E,) float64: each edge's length over its rest length, minus 1."""
    e = _edges(faces)
    r = np.linalg.norm(rest[e[:, 0]].astype(np.float64) - rest[e[:, 1]], axis=1)
    n = np.linalg.norm(now[e[:, 0]].astype(np.float64) - now[e[:, 1]], axis=1)
    return n / np.maximum(r, 1e-12) - 1.0


def vertex_masses(garment: Garment) -> np.ndarray:
    """(N,) float64 [kg]: a third of each adjacent triangle's area times the areal density."""
    v = garment.vertices.astype(np.float64)
    f = garment.faces
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    m = np.zeros(len(v))
    for k in range(3):
        np.add.at(m, f[:, k], area / 3.0)
    return m * garment.material.density


def assess(garment: Garment, x: np.ndarray, v: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray,
           frame: int, previous_kinetic: float | None, speed: float, params: SimParams, draping: bool = False) -> ClothState:
    """The state with its quality checks; raises SimulationExploded instead of returning garbage
    (`draping`: the state ends a drape onto `frame`'s pose, -1 the rest pose; its message says so)."""
    stretch = edge_stretch(garment.vertices, x, garment.faces)
    smax = float(stretch.max()) if len(stretch) else 0.0
    finite = bool(np.isfinite(x).all() and np.isfinite(v).all())
    torn = float(np.percentile(stretch, 99.5)) if finite and len(stretch) else 0.0
    if not finite or torn > params.explode_stretch or speed > params.explode_speed:
        what = ("non-finite positions" if not finite else
                f"0.5 % of the edges stretched beyond {100 * torn:.0f} % (> {100 * params.explode_stretch:.0f} %)"
                if torn > params.explode_stretch else f"a vertex at {speed:.1f} m/s > {params.explode_speed}")
        where = (f"at frame {frame}" if not draping else "while draping it at rest" if frame < 0
                 else f"while draping it onto frame {frame}'s pose")
        raise SimulationExploded(f"the cloth simulation exploded {where}: {what}; nothing was written for it "
                                 "(more substeps, or check the body's motion there)")
    q = closest_points(body_vertices, body_faces, x, radius=0.05)
    inside = float(((q.face >= 0) & (q.signed < 0)).mean())
    kin = float(0.5 * (vertex_masses(garment) * (v.astype(np.float64) ** 2).sum(1)).sum())
    ratio = kin / previous_kinetic if previous_kinetic and previous_kinetic > 1e-9 else 1.0
    flags = []
    if inside > params.max_inside_frac:
        flags.append(f"{100 * inside:.1f}% of the garment inside the body")
    if smax > params.max_stretch:
        flags.append(f"max stretch {100 * smax:.0f}%")
    if ratio > params.spike_ratio and kin > params.spike_floor:
        flags.append(f"kinetic energy spike x{ratio:.0f} ({kin:.3f} J)")
    return ClothState(positions=x.astype(np.float32), velocities=v.astype(np.float32), frame=frame, inside_frac=round(inside, 6),
                      stretch_max=round(smax, 6), stretch_mean=round(float(np.abs(stretch).mean()), 6),
                      stretch_p99=round(float(np.percentile(stretch, 99)) if len(stretch) else 0.0, 6), kinetic=kin,
                      kinetic_ratio=round(ratio, 4), flagged="; ".join(flags))


# --------------------------------------------------------------------------------------
# tasks
class DrapeParams(TaskParams):
    """Drape at rest, then blend into a frame's pose."""

    sim: SimParams = SimParams()
    settle_frames: int = Field(default=25, ge=1, le=500, description="frames in the rest pose, then as many blending into the frame's pose")


def substeps_for(params: SimParams) -> int:
    """Solver steps per frame: `substeps`, or more so that none is longer than `max_substep_s`."""
    return max(params.substeps, math.ceil(1.0 / (params.fps * params.max_substep_s) - 1e-9))


def _slerp_pose(rotvecs: np.ndarray, a: float) -> np.ndarray:
    """A fraction `a` of each joint's rotation (rest -> pose), per joint about its own axis."""
    return np.asarray(rotvecs, np.float64) * a


def _rest_body(rig: Rig) -> np.ndarray:
    """(V, 3) float32 [m]: the rig's body in its rest pose at the origin."""
    return Poser(rig).full(np.zeros(3), np.zeros((len(rig.heads), 3)))


@task(version=1, libraries=("newton", "warp-lang"))
def settle_at_rest(garment: Garment, rig: Rig, engine: ClothEngine, params: DrapeParams) -> ClothState:
    """The garment hanging on the body in its rest pose (at the origin) for `settle_frames`
    damped frames: where every drape starts (the first frame's and each simulation window's).
    The result is a state at frame index -1."""
    p = params.sim
    rest = _rest_body(rig)
    sim = engine.sim(garment, rig, p)
    x = garment.vertices.astype(np.float32)
    v = np.zeros_like(x)
    speed = 0.0
    for _ in range(params.settle_frames):
        x, v, speed = sim.advance(x, v, rest, rest, 1.0 / p.fps, substeps_for(p), damping=2.0)
    return assess(garment, x, v, rest, rig.faces, -1, None, speed, p, draping=True)


@task(version=1, libraries=("newton", "warp-lang"))
def pose_in(rest: ClothState, garment: Garment, rig: Rig, first: PosedBody, engine: ClothEngine, params: DrapeParams) -> ClothState:
    """The garment settled at rest (`settle_at_rest`) carried onto `first`'s body: the rest body
    and the garment moved rigidly to `first`'s root, then `settle_frames` frames in which the
    body blends from rest into `first`'s pose (each joint's rotation scaled from 0, eased in and
    out), then a last correction onto `first`'s own vertices (its skinning can differ from the
    rig's by millimetres) and 3 damped frames on them.

    `first`: the body of the frame (vertices (V, 3) [m], root_translation (3,) [m], rotvecs
    (J, 3) [rad]); the result is the state at frame `params.sim.frame`."""
    p = params.sim
    if rest.positions.shape != garment.vertices.shape:
        raise InputError(f"pose_in: the rest state has {rest.positions.shape} positions, the garment {garment.vertices.shape}")
    poser = Poser(rig)
    sim = engine.sim(garment, rig, p)
    dt = 1.0 / p.fps
    root = np.asarray(first.root_translation, np.float64)
    # translation moves nothing physical: the settled garment goes with the body to its root
    x = (rest.positions.astype(np.float64) + root).astype(np.float32)
    v = rest.velocities.astype(np.float32)
    target = np.asarray(first.vertices, np.float32)
    posed_first = poser.full(root, np.asarray(first.rotvecs, np.float64))
    prev = poser.full(root, np.zeros_like(np.asarray(first.rotvecs, np.float64)))
    for k in range(1, params.settle_frames + 1):
        s = 0.5 - 0.5 * np.cos(np.pi * k / params.settle_frames)  # ease in and out
        body = poser.full(root, _slerp_pose(first.rotvecs, s)) + s * (target - posed_first)
        x, v, _s = sim.advance(x, v, prev, body, dt, substeps_for(p), damping=1.0)
        prev = body
    speed = 0.0
    for _ in range(3):  # let it come to rest on the frame's own body
        x, v, speed = sim.advance(x, v, prev, target, dt, substeps_for(p), damping=2.0)
        prev = target
    return assess(garment, x, v, target, rig.faces, p.frame, None, speed, p, draping=True)


def drape(garment: Garment, rig: Rig, first: PosedBody, engine: ClothEngine, params: DrapeParams) -> ClothState:
    """`pose_in(settle_at_rest(...), ...)`: the garment draped onto `first`'s body in one call
    (the stage runs the two as nodes, so that every simulation window shares the rest drape)."""
    return pose_in(settle_at_rest(garment, rig, engine, params), garment, rig, first, engine, params)


class CrossfadeParams(TaskParams):
    """Where one simulation window hands over to the next."""

    frame: int = Field(description="the frame (bookkeeping; in the key)")
    weight: float = Field(gt=0, lt=1, description="the later window's share of the positions and velocities")
    sim: SimParams = SimParams()
    final_iterations: int = Field(default=512, ge=1, le=10000, description=(
        "Gauss-Seidel sweeps of the last strain pass at most: more than a solver step's (`sim.final_iterations`), as a "
        "whole patch the mix left inside a limb may have been pushed out at once (on the fitted yoga 64 left an edge "
        "at 15.9 % in the fold)"))


def _final_limiter(garment: Garment, strain: float) -> "StrainLimiter":
    """A strain limiter for `garment` (the last pass's, or `relax_out`'s working one): every edge
    capped at (1 + strain) x rest."""
    e = _edges(garment.faces)
    rest = garment.vertices.astype(np.float64)
    return StrainLimiter(e.astype(np.int64), np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1) * (1.0 + strain))


@task(version=1, libraries=("warp-lang",))
def crossfade(earlier: ClothState, later: ClothState, garment: Garment, rig: Rig, body: PosedBody,
              params: CrossfadeParams) -> ClothState:
    """The garment at a frame two simulation windows both simulated: their positions and
    velocities mixed, `weight` of the later one's, then the vertices the mix left inside the
    body put back on its skin `sim.push_gap` out, then, as after a solver step, the edges left
    beyond `sim.strain_final` shortened to it. The mix itself is never stretched more than the
    more stretched of the two states (every edge vector is the same mix of theirs), but where
    the windows' garments lie on either side of a limb it lies inside, and the push out
    stretched the edges of the vertices it moved (on yoga, up to 37 % on the true body); then
    `relax_out` on the body, as after a frame's last substep (where the two garments lay on either
    side of a pinch, the cap pulls the mix back into it). Quality checks as for a simulated
    frame, without the kinetic-energy spike test (the mix has no predecessor of its own)."""
    n = garment.vertices.shape
    if earlier.positions.shape != n or later.positions.shape != n:
        raise InputError(f"crossfade at frame {params.frame}: the states have {earlier.positions.shape} and "
                         f"{later.positions.shape} positions, the garment {n}")
    b = np.asarray(body.vertices, np.float32)
    if b.shape != (len(rig.vertices), 3):
        raise InputError(f"crossfade at frame {params.frame}: the body must have ({len(rig.vertices)}, 3) vertices, got {b.shape}")
    w = params.weight
    x = (1.0 - w) * earlier.positions.astype(np.float64) + w * later.positions.astype(np.float64)
    v = (1.0 - w) * earlier.velocities.astype(np.float64) + w * later.velocities.astype(np.float64)
    gap = params.sim.push_gap
    if gap is not None:
        _onto_skin(x, closest_points(b, rig.faces, x, radius=0.05), gap)
    sim = params.sim
    if sim.strain_final is not None:
        final = _final_limiter(garment, sim.strain_final)
        x = final(x, params.final_iterations).positions
        if sim.relax_rounds and gap is not None and sim.strain_limit is not None:
            x, _ = relax_out(x, b, rig.faces, _final_limiter(garment, sim.strain_limit), final, gap, sim.relax_rounds,
                             sim.relax_iterations)
    speed = float(np.sqrt((v ** 2).sum(1).max())) if len(v) else 0.0
    return assess(garment, x, v, b, rig.faces, params.frame, None, speed, params.sim)


@task(version=1, libraries=("newton", "warp-lang"))
def simulate_frame(state: ClothState, garment: Garment, rig: Rig, before: PosedBody, after: PosedBody, engine: ClothEngine,
                   params: SimParams) -> ClothState:
    """One frame: the garment from `state` while the body moves from `before` to `after` (each
    with vertices (V, 3) [m] in the world)."""
    b0 = np.asarray(before.vertices, np.float32)
    b1 = np.asarray(after.vertices, np.float32)
    if b0.shape != (len(rig.vertices), 3) or b1.shape != b0.shape:
        raise InputError(f"simulate_frame: the bodies must have ({len(rig.vertices)}, 3) vertices like the rig, got {b0.shape} and {b1.shape}")
    if state.positions.shape != garment.vertices.shape:
        raise InputError(f"simulate_frame: the state has {state.positions.shape} positions, the garment {garment.vertices.shape}")
    sim = engine.sim(garment, rig, params)
    x, v, speed = sim.advance(state.positions, state.velocities, b0, b1, 1.0 / params.fps, substeps_for(params), params.air_damping)
    try:
        return assess(garment, x, v, b1, rig.faces, params.frame, state.kinetic, speed, params)
    except SimulationExploded as exc:
        if not params.recover:
            raise
        # back onto the body: each garment vertex keeps its rest offset from the nearest body vertex
        from scipy.spatial import cKDTree

        _, nn = cKDTree(np.asarray(rig.vertices, np.float64)).query(np.asarray(garment.vertices, np.float64))
        x = (b1[nn] + (garment.vertices - np.asarray(rig.vertices, np.float32)[nn])).astype(np.float32)
        v = np.zeros_like(x)
        for _ in range(params.recover_frames):
            x, v, speed = sim.advance(x, v, b1, b1, 1.0 / params.fps, substeps_for(params), damping=2.0)
        # the body itself may be folded into itself there: keep what the settling gives, flagged, rather than stop
        loose = params.model_copy(update={"explode_stretch": 1e9, "explode_speed": 1e9})
        out = assess(garment, x, v, b1, rig.faces, params.frame, None, speed, loose)
        note = f"re-draped after an explosion ({str(exc).split(': ', 1)[-1].split(';')[0]})"
        return dataclasses.replace(out, flagged="; ".join(f for f in (note, out.flagged) if f))


__all__ = ["ClothEngine", "ClothState", "CrossfadeParams", "PosedBody", "DrapeParams", "crossfade", "pose_in", "settle_at_rest", "EngineConfig", "SimParams", "SimulationExploded", "assess", "drape",
           "StrainLimiter", "edge_stretch", "hold_up", "limit_strain", "load_cloth_engine", "relax_out", "simulate_frame", "vertex_masses"]
