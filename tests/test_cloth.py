"""Garments, the cloth simulation on a moving body, the garment layer, and the cloth stage."""

from __future__ import annotations

import dataclasses
import json
from types import SimpleNamespace

import numpy as np
import pytest

from schemas.errors import InputError
from schemas.garment import BUILTIN_GARMENTS, ClothSpec, GarmentSpec, Material
from tasks.body.joints import INDEX, J


# --------------------------------------------------------------------------------------
# fixtures
@pytest.fixture(scope="module")
def rig(body):
    from tasks.body.model import Shape
    from tasks.body.rig import RigParams, build_rig

    return build_rig(body, Shape(), RigParams())


@pytest.fixture(scope="module")
def coarse_shirt(rig):
    from tasks.cloth.garment import GarmentParams, make_garment

    return make_garment(rig, GarmentParams(spec=GarmentSpec(source="tshirt"), subdivide=0))


def _pose(rig, arms: float, twist: float = 0.0, shift=(0.0, 0.0, 0.0)):
    from tasks.body.rig import Poser
    from tasks.cloth.sim import PosedBody

    r = np.zeros((J, 3))
    r[INDEX["upperarm01.L"], 1], r[INDEX["upperarm01.R"], 1] = -arms, arms
    r[INDEX["spine03"], 2] = twist
    root = np.asarray(shift, np.float64)
    return PosedBody(vertices=Poser(rig).full(root, r), root_translation=root.astype(np.float32), rotvecs=r.astype(np.float32))


# --------------------------------------------------------------------------------------
# garments
def test_specs_take_a_name_or_a_mesh_and_check_the_material():
    assert ClothSpec.model_validate({"garment": "dress"}).garment.source == "dress"
    assert not GarmentSpec(source="coat.obj").builtin and GarmentSpec(source="tshirt").builtin
    with pytest.raises(ValueError, match="linear RGB"):
        Material(color=(1.2, 0.0, 0.0))
    assert set(BUILTIN_GARMENTS) == {"tshirt", "longsleeve", "dress", "newton-shirt"}


@pytest.mark.body
@pytest.mark.parametrize("kind", ["tshirt", "longsleeve", "dress"])
def test_procedural_garments_cover_their_parts_with_openings_and_stand_off_the_skin(rig, kind):
    from tasks.cloth.garment import GarmentParams, boundary_loops, make_garment
    from tasks.cloth.query import closest_points

    g = make_garment(rig, GarmentParams(spec=GarmentSpec(source=kind)))
    assert 3000 < len(g.vertices) < 12000 and g.faces.dtype == np.int32
    loops = boundary_loops(g.faces)
    assert len(loops) == 4  # collar, hem, two sleeves (armholes for the dress)
    q = closest_points(rig.vertices, rig.faces, g.vertices, radius=0.5)
    assert (q.signed > 0).all() and np.median(q.signed) > 0.005  # outside the skin, with ease
    h = rig.heads
    z = g.vertices[:, 2]
    knee = h[INDEX["lowerleg01.L"], 2]
    lowest = min(float(z[lp].mean()) for lp in loops)
    if kind == "dress":
        assert knee < lowest < h[INDEX["root"], 2] - 0.2  # a skirt to above the knees
        assert np.abs(g.vertices[:, 0]).max() < h[INDEX["upperarm01.L"], 0] + 0.06  # sleeveless
    else:
        assert h[INDEX["root"], 2] - 0.15 < lowest < h[INDEX["spine04"], 2]  # hem at the hips
        reach = np.abs(g.vertices[:, 0]).max()
        elbow, wrist = h[INDEX["lowerarm01.L"], 0], h[INDEX["wrist.L"], 0]
        assert (reach < elbow) if kind == "tshirt" else (reach > 0.9 * wrist)
    e = np.linalg.norm(g.vertices[g.faces] - g.vertices[np.roll(g.faces, 1, axis=1)], axis=2)
    assert e.min() > 0.3 * np.median(e)  # even triangles: the short edges were collapsed
    assert g.uv_faces.shape == g.faces.shape and np.isfinite(g.uv).all()


def test_bad_user_garments_are_rejected_before_simulating(tmp_path):
    import trimesh

    from tasks.cloth.garment import check_garment, load_user_mesh

    box = trimesh.creation.box((0.4, 0.25, 0.6))
    body = SimpleNamespace(vertices=np.asarray(trimesh.creation.box((0.4, 0.3, 1.7)).vertices, np.float32))
    v, f = np.asarray(box.vertices, np.float64), np.asarray(box.faces, np.int64)
    check_garment(v, f, body, "ok")  # a garment over the body passes
    with pytest.raises(InputError, match="wrong units.*centimetres"):
        check_garment(v * 100, f, body, "cm")
    with pytest.raises(InputError, match="does not overlap"):
        check_garment(v + [5.0, 0, 0], f, body, "far")
    with pytest.raises(InputError, match="Y-up"):
        check_garment(v[:, [0, 2, 1]] * [1, 2.5, 0.3], f, body, "yup")
    bad = np.concatenate([f, [[0, 0, 1]]])
    with pytest.raises(InputError, match="1 of 13 triangles are degenerate"):
        check_garment(v, bad, body, "degenerate")
    with pytest.raises(InputError, match="no such file"):
        load_user_mesh(str(tmp_path / "missing.obj"))
    (tmp_path / "junk.obj").write_text("this is not a mesh\n")
    with pytest.raises(InputError, match="junk.obj"):
        load_user_mesh(str(tmp_path / "junk.obj"))
    box.export(tmp_path / "box.obj")
    v2, f2, _uv = load_user_mesh(str(tmp_path / "box.obj"))
    assert len(f2) == 12 and v2.shape[1] == 3


# --------------------------------------------------------------------------------------
# simulation
@pytest.mark.body
def test_the_garment_follows_the_moving_body_outside_it_and_deterministically(rig, coarse_shirt):
    from tasks.cloth.sim import DrapeParams, EngineConfig, SimParams, drape, load_cloth_engine, simulate_frame

    engine = load_cloth_engine(EngineConfig())
    frames = [_pose(rig, a, t, (0.02 * k, 0.0, 0.0)) for k, (a, t) in enumerate([(0.0, 0.0), (0.15, 0.05), (0.3, 0.1), (0.45, 0.15)])]
    s = drape(coarse_shirt, rig, frames[0], engine, DrapeParams(settle_frames=3))
    states = [s]
    for k in range(1, len(frames)):
        states.append(simulate_frame(states[-1], coarse_shirt, rig, frames[k - 1], frames[k], engine, SimParams(frame=k)))
    for st in states:
        assert st.inside_frac <= 0.01 and st.stretch_p99 < 0.3 and np.isfinite(st.positions).all()
    # the shirt moved with the body: its centre shifted with the root (6 cm along x)
    shift = states[-1].positions.mean(0) - states[0].positions.mean(0)
    assert 0.03 < shift[0] < 0.09
    # a node's result depends only on its inputs: recomputed from the stored state in a fresh engine
    again = simulate_frame(states[2], coarse_shirt, rig, frames[2], frames[3], load_cloth_engine(EngineConfig()), SimParams(frame=3))
    assert np.array_equal(again.positions, states[3].positions) and np.array_equal(again.velocities, states[3].velocities)


def test_strain_limiting_keeps_the_shirt_from_stretching_with_the_skin(rig, coarse_shirt):
    """Arms lowered from the rest pose: the skin under them stretches and the cloth pressed onto
    it follows unless held; the strain limiter holds it (same run without it for comparison)."""
    from tasks.cloth.sim import DrapeParams, EngineConfig, SimParams, drape, load_cloth_engine, simulate_frame

    frames = [_pose(rig, a) for a in np.linspace(0.0, 0.6, 5)]
    engine = load_cloth_engine(EngineConfig())
    worst = {}
    for limit, final in ((None, None), (None, 0.14), (0.1, 0.14)):
        p = SimParams(strain_limit=limit, strain_final=final)
        st = drape(coarse_shirt, rig, frames[0], engine, DrapeParams(sim=p, settle_frames=2))
        top = [st.stretch_max]
        for k in range(1, len(frames)):
            st = simulate_frame(st, coarse_shirt, rig, frames[k - 1], frames[k], engine, p.model_copy(update={"frame": k}))
            top.append(st.stretch_max)
            assert st.inside_frac <= 0.01
        worst[limit, final] = max(top[1:])  # the simulated frames (the last pass runs in the solver's steps)
    # measured: 0.100 (the cap) vs 0.53 unlimited; the last pass alone, left all the work, holds every edge near
    # its own cap (0.1413: its 64 sweeps do not quite settle so many edges)
    assert worst[0.1, 0.14] < 0.105 and worst[None, None] > 0.2 and worst[None, 0.14] < 0.145, worst


def test_simulation_windows_cover_every_frame_once_with_their_preroll_and_overlap():
    from flows.stages.cloth import plan_windows

    plan = plan_windows(299, 40, 10, 6)
    assert [s for s, _, _ in plan] == list(range(0, 299, 40)) and plan[0][1] == 0 and plan[-1][2] == 299
    for (s, lead, end), (s2, _, _) in zip(plan, plan[1:]):
        assert lead == max(0, s - 10) and end == s2 + 6  # the next window's first 6 frames are simulated by both
    assert plan_windows(10, None, 3, 2) == [(0, 0, 10)] == plan_windows(10, 10, 3, 2)
    assert plan_windows(45, 40, 10, 6) == [(0, 0, 45)]  # a last window no longer than the overlap joins the one before
    assert plan_windows(4, 2, 5, 1) == [(0, 0, 3), (2, 0, 4)]  # the preroll stops at the first frame
    with pytest.raises(InputError, match="overlap"):
        plan_windows(10, 4, 1, 4)
    with pytest.raises(ValueError, match="shorter than cloth.window"):
        ClothSpec(window=4, overlap=4)



def test_later_windows_are_draped_on_the_automatic_track_so_an_edit_there_keeps_their_drape(tmp_path):
    """On the fitted body a window after the first is draped on the body of the automatic
    track at its unshown lead frame (a per-joint edit refits frames into `unsteered` and
    `bodies` differing), and its first simulated frame starts from that body; the first
    window shows its lead frame, so it is draped on the edited body."""
    from flows.graph import Out
    from flows.run import Runner
    from flows.stages import Context
    from flows.stages.cloth import build_variant
    from store import Store
    from tests.test_synth import tiny

    base = tiny(tmp_path)
    seq = dataclasses.replace(base, spec=base.spec.model_copy(update={"cloth": ClothSpec(window=2, preroll=1, overlap=1)}))
    frames = [0, 1, 2, 3]
    bodies = {f: Out(f"body/mesh/{f:06d}") for f in frames}
    track = {**bodies, 1: Out("body/mesh/unsteered/000001")}  # frame 1 refitted towards an edit
    st = Store(tmp_path / "st")
    with Runner(st, scheduler="sync") as r:
        ctx = Context(seq=seq, store=st, runner=r, mode="plan")
        from flows.graph import Node
        from tests import toytasks as toy

        upstream = ["ingest/camera", "body/rig", *(f"{k}/{f:06d}" for f in frames for k in ("ingest/frame", "body/mesh", "light/lights")),
                    "body/mesh/unsteered/000001"]
        for nid in upstream:  # stand-ins for the stages before (the test looks at the graph, nothing runs)
            ctx.add(Node(nid, toy.source, "toy", params=toy.SourceParams()))
        ctx.outputs = {"ingest": {"indices": frames, "fps": 25.0, "camera": Out("ingest/camera"),
                                  "frames": {f: Out(f"ingest/frame/{f:06d}") for f in frames}},
                       "body": {"bodies": bodies, "unsteered": track, "rig": Out("body/rig")},
                       "light": {"lights": {f: Out(f"light/lights/{f:06d}") for f in frames}}}
        o = build_variant(ctx, "fitted")
    nodes = ctx.graph.nodes
    assert o["windows"] == [(0, 0, 3), (2, 1, 4)]
    assert nodes["cloth/drape/000001"].inputs["first"] == track[1] != bodies[1]
    first = nodes["cloth/sim/w000002/000002"].inputs
    assert first["before"] == track[1] and first["after"] == bodies[2] and first["state"].node == "cloth/drape/000001"
    assert nodes["cloth/drape"].inputs["first"] == bodies[0]  # the first window shows its lead frame
    assert nodes["cloth/sim/000001"].inputs["after"] == bodies[1] and nodes["cloth/layer/000001"].inputs["body"] == bodies[1]


@pytest.mark.body
def test_a_crossfade_mixes_two_windows_without_stretching_or_entering_the_body(rig, coarse_shirt):
    from tasks.cloth.sim import ClothState, CrossfadeParams, crossfade, edge_stretch
    from tasks.cloth.query import closest_points

    body = _pose(rig, 0.0)
    rng = np.random.default_rng(3)
    x = coarse_shirt.vertices.astype(np.float64)

    def state(pos):
        return ClothState(pos.astype(np.float32), np.zeros_like(pos, np.float32), 5, 0, 0, 0, 0, 0, 1, "")

    a = state(x + rng.normal(0, 0.003, x.shape))
    b = state(x * np.array([1.04, 1.04, 1.0]) + rng.normal(0, 0.003, x.shape))  # wider: 4 % stretched
    from tasks.cloth.sim import SimParams

    plain = SimParams(strain_final=None)  # the mix and the push out alone
    out = crossfade(a, b, coarse_shirt, rig, body, CrossfadeParams(frame=5, weight=0.25, sim=plain))
    mix = 0.75 * a.positions.astype(np.float64) + 0.25 * b.positions
    moved = np.linalg.norm(out.positions - mix, axis=1) > 1e-5
    q = closest_points(rig.vertices, rig.faces, out.positions, 0.05)
    assert not ((q.face >= 0) & (q.signed < -1e-4)).any()  # nothing left inside the skin
    assert (q.signed[moved] > 0).all()  # what moved was inside and is now just outside
    np.testing.assert_allclose(out.positions[~moved], mix[~moved], atol=1e-5)
    worst = max(edge_stretch(coarse_shirt.vertices, s.positions, coarse_shirt.faces).max() for s in (a, b))
    assert edge_stretch(coarse_shirt.vertices, mix, coarse_shirt.faces).max() <= worst + 1e-6
    assert out.frame == 5 and out.inside_frac <= 0.01
    # by default the edges the noise and the push stretched beyond 14 % are shortened to it, nothing left inside
    capped = crossfade(a, b, coarse_shirt, rig, body, CrossfadeParams(frame=5, weight=0.25))
    assert edge_stretch(coarse_shirt.vertices, out.positions, coarse_shirt.faces).max() > 0.15
    assert edge_stretch(coarse_shirt.vertices, capped.positions, coarse_shirt.faces).max() <= 0.1402 and capped.inside_frac <= 0.01
    same = crossfade(a, a, coarse_shirt, rig, body, CrossfadeParams(frame=5, weight=0.5, sim=plain))
    q_a = closest_points(rig.vertices, rig.faces, a.positions, 0.05)
    outside = (q_a.face < 0) | (q_a.signed > 0)
    np.testing.assert_allclose(same.positions[outside], a.positions[outside], atol=1e-6)
    with pytest.raises(InputError, match="crossfade at frame 5"):
        crossfade(a, state(x[:10]), coarse_shirt, rig, body, CrossfadeParams(frame=5, weight=0.5))


@pytest.mark.body
def test_a_skirts_hem_rides_free_of_the_thigh_it_was_bound_to_when_the_legs_part(rig, coarse_shirt):
    """The motion constraints bind every garment vertex to the rest-body triangle it was
    closest to; a skirt's hem is bound to one thigh or the other. In a forward split the
    thighs part by more than the hem can span, and the hem must ride free of its anchors:
    the constraints' radius grows with how far the vertex hung below the hips."""
    from tasks.body.rig import Poser
    from tasks.cloth.garment import GarmentParams, make_garment
    from tasks.cloth.sim import DrapeParams, EngineConfig, PosedBody, SimParams, drape, hip_height, load_cloth_engine, simulate_frame

    dress = make_garment(rig, GarmentParams(spec=GarmentSpec(source="dress"), subdivide=0))

    def split(a: float) -> PosedBody:
        r = np.zeros((J, 3))
        r[INDEX["upperleg01.L"], 0], r[INDEX["upperleg01.R"], 0], r[INDEX["upperleg01.L"], 1] = a, -a, 0.6 * a
        r[INDEX["lowerleg01.L"], 0] = -1.2 * a  # the front knee bent, as in a lunge
        return PosedBody(vertices=Poser(rig).full(np.zeros(3), r), root_translation=np.zeros(3, np.float32), rotvecs=r.astype(np.float32))

    frames = [split(a) for a in np.linspace(0.0, 1.4, 6)]
    engine = load_cloth_engine(EngineConfig())
    p = SimParams()
    st = drape(dress, rig, frames[0], engine, DrapeParams(sim=p, settle_frames=2))
    for k in range(1, len(frames)):
        st = simulate_frame(st, dress, rig, frames[k - 1], frames[k], engine, p.model_copy(update={"frame": k}))
        assert st.inside_frac <= 0.01 and st.stretch_max <= 0.145, (k, st.inside_frac, st.stretch_max)
    sim = engine.sim(dress, rig, p)
    held = p.tether_radius + p.tether_loose * sim.offset  # the radius without the hang
    beyond = np.linalg.norm(st.positions - sim.anchors(frames[-1].vertices), axis=1) - held
    below = dress.vertices[:, 2] < hip_height(rig)
    # measured: 230 of the 1203 vertices, all of the skirt, up to 13 cm beyond where the thigh would have held them
    assert (beyond > 0.05).sum() > 50 and not (beyond[~below] > 0.01).any() and beyond.max() < sim.radius.max()
    # a T-shirt's hem hangs a few cm below the hips: its constraints barely change
    shirt = engine.sim(coarse_shirt, rig, p)
    assert np.max(shirt.radius - (p.tether_radius + p.tether_loose * shirt.offset)) < 0.06


@pytest.mark.body
def test_a_body_that_jumps_gets_the_garment_put_back_on_it(rig, coarse_shirt):
    """A fitted body that jumps 1.5 m in one frame tears any garment; it is put back on the
    body there and the frame flagged (or, with recover=False, the simulation stops)."""
    from tasks.cloth.sim import DrapeParams, EngineConfig, SimParams, SimulationExploded, drape, load_cloth_engine, simulate_frame

    engine = load_cloth_engine(EngineConfig())
    a, b = _pose(rig, 0.0), _pose(rig, 0.2, 0.0, (1.5, 0.0, 0.0))
    s0 = drape(coarse_shirt, rig, a, engine, DrapeParams(settle_frames=2))
    with pytest.raises(SimulationExploded, match="frame 1"):
        simulate_frame(s0, coarse_shirt, rig, a, b, engine, SimParams(frame=1, recover=False))
    s1 = simulate_frame(s0, coarse_shirt, rig, a, b, engine, SimParams(frame=1))
    assert "re-draped after an explosion" in s1.flagged and s1.inside_frac <= 0.02 and s1.stretch_p99 < 0.3
    assert abs(s1.positions.mean(0)[0] - s0.positions.mean(0)[0] - 1.5) < 0.05  # on the body where it jumped to


def test_strain_limiting_pulls_overstretched_edges_back_and_leaves_the_rest_alone():
    from tasks.cloth.sim import _edges, limit_strain

    g = np.stack(np.meshgrid(np.arange(8.0), np.arange(8.0), indexing="ij"), -1).reshape(-1, 2) * 0.01
    rest = np.column_stack([g, np.zeros(len(g))])
    faces = np.array([[i * 8 + j, i * 8 + j + 1, (i + 1) * 8 + j] for i in range(7) for j in range(7)]
                     + [[i * 8 + j + 1, (i + 1) * 8 + j + 1, (i + 1) * 8 + j] for i in range(7) for j in range(7)])
    e = _edges(faces)
    L0 = np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1)
    cap = 1.1 * L0
    x = rest * [1.5, 1.0, 1.0]  # stretched 50 % along x
    x[27] += [0.0, 0.0, 0.05]  # and one vertex pulled 5 cm out of the plane (pinched)

    def excess(y):
        return (np.linalg.norm(y[e[:, 0]] - y[e[:, 1]], axis=1) / cap - 1).max()

    few, many = limit_strain(x, e, cap, 5), limit_strain(x, e, cap, 400)
    assert excess(x) > 3 and excess(many) < 1e-3 < excess(few) < excess(x)
    # the patch shrinks back about its middle: no drift of the whole
    assert np.abs(many.mean(0) - x.mean(0)).max() < 0.005
    # a garment within its caps comes back bit for bit; the input is not touched
    slack = rest * 1.05
    assert np.array_equal(limit_strain(slack, e, cap, 10), slack) and x[27, 2] == 0.05
    with pytest.raises(InputError, match=r"\(E, 2\) edges and \(E,\) caps, got \(.*\) and \(3,\)"):
        limit_strain(x, e, cap[:3], 4)


def test_strain_limiting_with_skin_planes_holds_both_and_skipping_settled_edges_changes_nothing():
    """Each sweep is followed by pushing the near vertices out of their skin plane; edges whose
    ends did not move are skipped, which must give what plain Gauss-Seidel sweeps give."""
    from tasks.cloth.sim import StrainLimiter, _edges

    g = np.stack(np.meshgrid(np.arange(6.0), np.arange(6.0), indexing="ij"), -1).reshape(-1, 2) * 0.01
    rest = np.column_stack([g, np.zeros(len(g))])
    faces = np.array([[i * 6 + j, i * 6 + j + 1, (i + 1) * 6 + j] for i in range(5) for j in range(5)]
                     + [[i * 6 + j + 1, (i + 1) * 6 + j + 1, (i + 1) * 6 + j] for i in range(5) for j in range(5)])
    e = _edges(faces)
    cap = 1.1 * np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1)
    rng = np.random.default_rng(3)
    x = rest * [1.4, 1.2, 1.0] + rng.normal(0.0, 0.002, rest.shape)
    x[:, 2] -= 0.004 * (g[:, 0] > 0.025)  # half of it pressed 4 mm into the skin (the plane z = 0)
    lim = StrainLimiter(e, cap)

    # plain Gauss-Seidel in float32, every edge every sweep, for reference
    ref = x.astype(np.float32)
    for _ in range(7):
        for (a, b), c in zip(e, cap.astype(np.float32)):
            d = ref[b] - ref[a]
            L = np.float32(np.sqrt(np.float32(d @ d)))
            if L > c * np.float32(1.0001):
                k = d * (np.float32(0.5) * (L - c) / L)
                ref[a] += k
                ref[b] -= k
    got = lim(x, 7)
    assert got.sweeps == 7 and np.allclose(got.positions, ref, atol=1e-6) and not got.pushed.any()

    near = np.arange(len(x))
    up = np.tile([0.0, 0.0, 1.0], (len(x), 1))
    held = lim(x, 2000, near, np.zeros((len(x), 3)), up, gap=0.002)
    y = held.positions
    L = np.linalg.norm(y[e[:, 0]] - y[e[:, 1]], axis=1)
    assert held.sweeps < 2000 and (L <= cap * 1.0002).all() and (y[:, 2] >= -1e-7).all()
    # what the planes did is only along their normal, and only to the vertices they caught
    assert np.allclose(held.pushed[:, :2], 0.0) and (held.pushed[:, 2] > 0).sum() >= (x[:, 2] < 0).sum() // 2
    # a vertex the planes do not cover is free to stay where the edges leave it
    assert lim(x, 2000).positions[:, 2].min() < -0.001
    with pytest.raises(InputError, match=r"vertex indices below 36 with \(K, 3\) plane points"):
        lim(x, 4, near, np.zeros((3, 3)), up)


def test_relaxing_takes_the_cloth_the_last_cap_pulled_into_the_body_back_out_within_the_cap():
    """A sheet stretched 35 % over a sphere's cap: the cap at 14 % alone shortens it along the
    chords, into the sphere; `relax_out` puts it back out, every edge still within the cap."""
    import trimesh

    from tasks.cloth.query import closest_points
    from tasks.cloth.sim import StrainLimiter, _edges, relax_out

    s = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    bv, bf = np.asarray(s.vertices), np.asarray(s.faces)
    n = 16
    g = np.stack(np.meshgrid(np.linspace(-0.12, 0.12, n), np.linspace(-0.12, 0.12, n), indexing="ij"), -1).reshape(-1, 2)
    faces = np.array([[i * n + j, i * n + j + 1, (i + 1) * n + j] for i in range(n - 1) for j in range(n - 1)]
                     + [[i * n + j + 1, (i + 1) * n + j + 1, (i + 1) * n + j] for i in range(n - 1) for j in range(n - 1)])
    flat = np.column_stack([g, np.full(len(g), 0.1)])
    c = closest_points(bv, bf, flat, 1.0)
    x = c.point + 0.002 * c.normal  # draped on the sphere, 2 mm out
    rest = flat * [0.75, 0.75, 1.0]
    e = _edges(faces)
    rl = np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1)
    final, skin = StrainLimiter(e, rl * 1.14), StrainLimiter(e, rl * 1.10)

    def inside(y):
        q = closest_points(bv, bf, y, 0.05)
        return int(((q.face >= 0) & (q.signed < 0)).sum())

    def stretch(y):
        return (np.linalg.norm(y[e[:, 0]] - y[e[:, 1]], axis=1) / rl - 1.0).max()

    capped = final(x, 512).positions
    assert inside(x) == 0 and stretch(x) > 0.3 and inside(capped) >= 10 and stretch(capped) <= 0.1402
    out, rounds = relax_out(capped, bv, bf, skin, final, 0.002, 8, 512)
    assert inside(out) == 0 and stretch(out) <= 0.1402 and 1 <= rounds < 8
    # nothing inside: no round, the same positions; no rounds allowed: the same positions
    again, none = relax_out(out, bv, bf, skin, final, 0.002, 8, 512)
    assert none == 0 and np.array_equal(again, out)
    assert np.array_equal(relax_out(capped, bv, bf, skin, final, 0.002, 0, 512)[0], capped)


def test_the_sag_limiter_lifts_a_hanging_strip_from_the_top_down():
    """A hanging strip whose rows sag further the lower they hang (VBD's bias) comes back to
    much closer to its caps in one top-down pass; the top row stays; the same as the band-by-band
    numpy pass it replaced."""
    from tasks.cloth.sim import _edges, hold_up

    w, h = 5, 12
    g = np.stack(np.meshgrid(np.arange(w) * 0.01, -np.arange(h) * 0.01, indexing="xy"), -1).reshape(-1, 2)
    rest = np.column_stack([g[:, 0], np.zeros(len(g)), g[:, 1]])  # in the x-z plane, row 0 on top
    faces = np.array([[r * w + c, r * w + c + 1, (r + 1) * w + c] for r in range(h - 1) for c in range(w - 1)]
                     + [[r * w + c + 1, (r + 1) * w + c + 1, (r + 1) * w + c] for r in range(h - 1) for c in range(w - 1)])
    e = _edges(faces)
    d = np.concatenate([e, e[:, ::-1]])
    cap = 1.02 * np.linalg.norm(rest[d[:, 0]] - rest[d[:, 1]], axis=1)
    row = np.repeat(np.arange(h), w)
    x = rest.copy()
    x[:, 2] -= 0.0008 * row * (row + 1) / 2  # row r hangs 0.8 mm x (1 + ... + r) low
    y = hold_up(x, d, cap, band_height=0.008)

    vertical = (np.abs(rest[e[:, 0], 0] - rest[e[:, 1], 0]) < 1e-9)
    L = lambda p: np.linalg.norm(p[e[:, 0]] - p[e[:, 1]], axis=1)  # noqa: E731
    L0 = L(rest)
    assert (L(x)[vertical] / L0[vertical]).max() > 1.8
    assert (L(y)[vertical] / L0[vertical]).max() < 1.2
    sag = lambda p: rest[-w:, 2] - p[-w:, 2]  # noqa: E731  (the bottom row, measured: 5.3 cm -> 0.2-1.3 cm)
    assert (sag(y) < 0.3 * sag(x)).all() and (sag(y) > 0).all()
    assert np.allclose(y[:w], x[:w], rtol=0, atol=1e-8)  # the top row holds the rest up (float32 round trip)

    # the band-by-band numpy pass, for reference
    ref = x.copy()
    band = np.floor((ref[:, 2].max() - ref[:, 2]) / 0.008).astype(np.int64)
    a, b = d[:, 0], d[:, 1]
    up = band[b] < band[a]
    a, b, c = a[up], b[up], cap[up]
    o = np.argsort(band[a], kind="stable")
    a, b, c = a[o], b[o], c[o]
    for k in np.unique(band[a]):
        s = band[a] == k
        dd = ref[b[s]] - ref[a[s]]
        LL = np.linalg.norm(dd, axis=1)
        over = (LL > c[s]) & (dd[:, 2] > 0.5 * LL)
        acc, cnt = np.zeros_like(ref), np.zeros(len(ref))
        np.add.at(acc, a[s][over], dd[over] * ((LL[over] - c[s][over]) / LL[over])[:, None])
        np.add.at(cnt, a[s][over], 1.0)
        m = cnt > 0
        ref[m] += acc[m] / cnt[m, None]
    assert np.abs(y - ref).max() < 1e-5
    with pytest.raises(InputError, match=r"hold_up: needs .* got \(60, 3\), \(.*, 2\) and \(4,\)"):
        hold_up(x, d, cap[:4], 0.008)


def test_an_exploding_simulation_stops_with_the_frame_and_the_measure():
    from tasks.cloth.garment import Garment
    from tasks.cloth.sim import SimParams, SimulationExploded, assess

    v = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0.01, 0.01, 0]], np.float32)
    f = np.array([[0, 1, 2], [1, 3, 2]], np.int32)
    g = Garment("patch", v, f, np.zeros((6, 2), np.float32), np.arange(6, dtype=np.int32).reshape(2, 3), Material())
    body = np.array([[0, 0, -1], [1, 0, -1], [0, 1, -1]], np.float32)
    faces = np.array([[0, 1, 2]], np.int32)
    with pytest.raises(SimulationExploded, match="frame 7: non-finite"):
        assess(g, np.full_like(v, np.nan), np.zeros_like(v), body, faces, 7, None, 0.0, SimParams())
    torn = v * [5.0, 5.0, 1.0]
    with pytest.raises(SimulationExploded, match="frame 8: 0.5 % of the edges stretched beyond 400 % \\(> 300 %\\)"):
        assess(g, torn, np.zeros_like(v), body, faces, 8, None, 0.0, SimParams())
    with pytest.raises(SimulationExploded, match="while draping it at rest"):
        assess(g, v, np.zeros_like(v), body, faces, -1, None, 50.0, SimParams(), draping=True)
    with pytest.raises(SimulationExploded, match="while draping it onto frame 40's pose"):
        assess(g, v, np.zeros_like(v), body, faces, 40, None, 50.0, SimParams(), draping=True)
    ok = assess(g, v * [1.2, 1.0, 1.0], np.zeros_like(v), body, faces, 9, None, 0.0, SimParams())
    assert ok.flagged == "max stretch 20%" and ok.inside_frac == 0.0


# --------------------------------------------------------------------------------------
# rendering
def test_sheen_brightens_grazing_views():
    from tasks.cloth.render import sheen_brdf

    n_l = np.full(3, 0.8)
    front, side, grazing = sheen_brdf(n_l, np.array([1.0, 0.5, 0.1]), np.array([0.95, 0.7, 0.3]), 0.6)
    assert 0 < front < side < grazing


def _scene():
    """A 20 x 20 cm garment patch 5 cm in front of a 60 x 60 cm body wall, 2 m from the camera, lit from the side."""
    from tasks.camera import Camera
    from tasks.cloth.garment import Garment
    from tasks.cloth.sim import ClothState
    from tasks.light.illum import Lights

    n = 11
    xs, zs = np.meshgrid(np.linspace(-0.1, 0.1, n), np.linspace(-0.1, 0.1, n))
    v = np.column_stack([xs.ravel(), np.full(n * n, -0.05), zs.ravel()]).astype(np.float32)
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            f += [[a, a + 1, a + n], [a + 1, a + n + 1, a + n]]
    f = np.array(f, np.int32)
    uv = v[:, [0, 2]][f].reshape(-1, 2)
    g = Garment("patch", v, f, uv, np.arange(len(uv), dtype=np.int32).reshape(-1, 3), Material(color=(0.5, 0.1, 0.1)))
    wall = np.array([[-0.3, 0, -0.3], [0.3, 0, -0.3], [0.3, 0, 0.3], [-0.3, 0, 0.3]], np.float32)
    rig = SimpleNamespace(vertices=wall, faces=np.array([[0, 1, 2], [0, 2, 3]], np.int32), body_part=np.full(4, 3, np.int8))
    R = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float64)  # looking along +y
    t = -R @ np.array([0.0, -2.0, 0.0])
    K = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    cam = Camera(K=np.stack([K, K]), R=np.stack([R, R]), t=np.stack([t, t]), width=160, height=120)
    lights = Lights(positions=np.array([[1.5, -1.0, 0.0]], np.float32), intensity=np.full((1, 3), 4.0, np.float32),
                    ambient=np.zeros(3, np.float32), centre=np.zeros(3, np.float32), valid=True, residual=0.0, points=0,
                    active=1, frame=1)
    state = lambda x: ClothState(x, np.zeros_like(x), 1, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, "")  # noqa: E731
    return g, rig, cam, lights, state


def test_the_garment_layer_covers_occludes_shadows_and_moves_as_projected():
    from tasks.cloth.render import GarmentRenderParams, render_garment

    g, rig, cam, lights, state = _scene()
    body = SimpleNamespace(vertices=rig.vertices)
    prev = state(g.vertices - np.array([0.02, 0.0, 0.0], np.float32))  # it moved 2 cm to the right since
    lay = render_garment(state(g.vertices), g, body, rig, lights, cam, GarmentRenderParams(frame=1), previous=prev)
    alpha = lay.full("linear")[..., 3].astype(np.float32)
    # 20 cm at 1.95 m with f = 200 px: a 20.5 px square
    assert abs(alpha.sum() - (0.2 * 200 / 1.95) ** 2) < 12
    depth = lay.full("depth", np.inf)
    assert np.isclose(np.median(depth[np.isfinite(depth)]), 1.95, atol=1e-3)
    inside = alpha > 0.99
    mv = lay.full("motion")[inside]
    assert np.allclose(mv[:, 0], 0.02 * 200 / 1.95, atol=0.05) and np.allclose(mv[:, 1], 0.0, atol=0.05)
    # the body shows around it, with its part label; the garment shadows the wall behind it
    part = lay.full("body_part", -1)
    assert (part[(alpha == 0) & np.isfinite(lay.full("body_depth", np.inf))] == 3).all()
    shade = lay.full("body_shade", 1.0).astype(np.float32)
    assert shade.min() < 0.05 and np.isclose(np.median(shade[part == 3]), 1.0)
    # premultiplied: colour never exceeds alpha, and the red cloth is red
    lin = lay.full("linear").astype(np.float32)
    assert (lin[..., :3] <= lin[..., 3:] * 10).all() and lin[inside][:, 0].mean() > 3 * lin[inside][:, 1].mean()
    assert lay.srgb.dtype == np.uint8 and (lay.srgb[..., 3] == np.rint(lay.linear[..., 3].astype(np.float32) * 255)).all()


def test_a_hand_in_front_hides_the_garment():
    from tasks.cloth.render import GarmentRenderParams, render_garment

    g, rig, cam, lights, state = _scene()
    hand = np.array([[-0.03, -0.3, -0.03], [0.03, -0.3, -0.03], [0.03, -0.3, 0.03], [-0.03, -0.3, 0.03]], np.float32)
    both = SimpleNamespace(vertices=np.concatenate([rig.vertices, hand]), faces=np.concatenate([rig.faces, rig.faces + 4]),
                           body_part=np.array([3, 3, 3, 3, 15, 15, 15, 15], np.int8))
    lay = render_garment(state(g.vertices), g, SimpleNamespace(vertices=both.vertices), both, lights, cam, GarmentRenderParams(frame=1))
    part = lay.full("body_part", -1)
    alpha = lay.full("linear")[..., 3].astype(np.float32)
    import cv2

    hand_px = cv2.erode((part == 15).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0  # inside its anti-aliased edge
    assert hand_px.sum() > 20 and alpha[hand_px].max() == 0.0 and alpha[part == 15].mean() < 0.3


# --------------------------------------------------------------------------------------
# the stage
_METRIC_CALLS: list = []


def _counted_cloth_metrics(ctx):
    from flows.stages.cloth import metrics

    _METRIC_CALLS.append(ctx)
    return metrics(ctx)


@pytest.mark.body
def test_cloth_stage_on_the_true_body_exports_checks_and_recomputes_only_what_changed(tmp_path):
    from flows.pipeline import augment, evaluate
    from flows.run import Runner
    from store import Store
    from tests.test_synth import tiny

    base = tiny(tmp_path, width=160, height=96, frames=4, fps=25.0,
                motion=[{"t": 0.0, "preset": "mountain"}, {"t": 1.0, "preset": "arms_up"}])
    # two simulation windows: frames 0-1 and 2-3, the second simulated from frame 1 on, cross-faded at 2
    cloth = ClothSpec(geometry="truth", settle_frames=2, window=2, preroll=1, overlap=1)
    seq = dataclasses.replace(base, spec=base.spec.model_copy(update={"cloth": cloth}))
    st = Store(tmp_path / "st")
    with Runner(st, scheduler="sync") as r:
        ctx, summary = augment(seq, st, r, out_dir=tmp_path / "out")
    assert "cloth" in summary["stages"] and "body" in summary["stopped"]
    o = ctx.outputs["cloth"]
    assert o["windows"] == [(0, 0, 3), (2, 1, 4)] and o["states"][2].node == "cloth/blend/000002"
    assert o["states"][3].node == "cloth/sim/w000002/000003" and o["states"][1].node == "cloth/sim/000001"
    # the second window depends on no body before its lead frame: an edit there leaves it alone
    up = set(ctx.graph.upstream(["cloth/sim/w000002/000003"]))
    bodies = ctx.outputs["synth"]["bodies"]
    assert bodies[1].node in up and bodies[0].node not in up and "cloth/rest" in up and "cloth/sim/000001" not in up
    # `status` says which windows an edit makes run again
    from flows.stages.cloth import flags

    assert not any("run again" in n for n in flags(ctx))
    stale = dataclasses.replace(ctx, result=dataclasses.replace(ctx.result, digests={
        k: v for k, v in ctx.result.digests.items() if k != "cloth/sim/w000002/000003"}))
    assert any(n.startswith("cloth: 1 of 2 simulation window(s) run again (frames 3-3)") for n in flags(stale))
    d = tmp_path / "out" / "cloth"
    assert all((d / f).stat().st_size > 0 for f in ("garment.ply", "garment_first.ply", "quality.json", "cloth_sheet.png"))
    with Runner(st, scheduler="sync") as r:
        m = evaluate(seq, st, r, stage="cloth")
    assert m["frames"] == 4 and m["geometry_truth"] and m["penetration_frac_max"] <= 0.01 and m["explosions"] == 0
    assert m["sim_s_per_frame"] > 0 and m["render_s_per_frame"] > 0
    # the composite stage ran after it: the video, the layers, the report
    out = tmp_path / "out"
    assert all((out / f).stat().st_size > 0 for f in ("augmented.mp4", "side_by_side.mp4", "report.json", "report.md",
                                                      "composite/composite_sheet.png", "composite/alignment_sheet.png"))
    assert len(list((out / "layers" / "garment").glob("*.png"))) == 4 and len(list((out / "layers" / "mask").glob("*.png"))) == 4
    rep = json.loads((out / "report.json").read_text())
    assert rep["frames"] == 4 and rep["edited_frames"] == {"pose": 0, "warp": 0, "mask": 0} and rep["fit_keyframes"]["automatic"]
    assert rep["processing_cpu_min"]["cloth"] > 0 and "cloth" in rep["metrics"] and "composite" in rep["metrics"]
    # the report's metrics are remembered under their inputs: the same results are not measured again
    from flows.registry import STAGES
    from flows.stages.composite import all_metrics

    calls = _METRIC_CALLS
    calls.clear()
    stage = next(s for s in STAGES if s.name == "cloth")
    counted = dataclasses.replace(stage, metrics=_counted_cloth_metrics)
    first = all_metrics(ctx, [counted])
    assert all_metrics(ctx, [counted]) == first == {"cloth": rep["metrics"]["cloth"]} and len(calls) == 1
    respec = dataclasses.replace(ctx, seq=dataclasses.replace(seq, spec=seq.spec.model_copy(update={"cloth": cloth.model_copy(
        update={"overlap": 0})})))
    assert all_metrics(respec, [counted]) == first and len(calls) == 2  # another spec: measured again
    with Runner(st, scheduler="sync") as r:
        mc = evaluate(seq, st, r, stage="composite")
    # on the true body the reference is the unwarped composite: they differ only where the warp
    # pulled the garment's outline (its ease) onto the actor's
    assert mc["psnr_db"] > 20 and mc["ssim"] > 0.8 and mc["garment_iou_vs_reference"] > 0.7 and mc["frames"] == 4
    # (the true body's garment hugs the actor here: the warp finds little or nothing to pull, and must not make it worse)
    assert mc["outside_frac_after"] <= mc["outside_frac_before"] and "jitter_px_after" in mc, json.dumps(mc)
    # a fit keyframe edit recomputes the composite's chains and frames, nothing upstream
    from schemas.edits import Edits, FitKeyframe

    seq3 = dataclasses.replace(seq, edits=Edits(fit_keyframes=[FitKeyframe(frame=3)]))
    with Runner(st, scheduler="sync") as r:
        ctx3, _ = augment(seq3, st, r, out_dir=None)
    ran3 = set(ctx3.result.ran)
    assert "composite/seed/000003" in ran3 and all(n.startswith("composite/") for n in ran3)
    assert not any(n.startswith("composite/flow/") for n in ran3)  # the video's flow does not change
    with pytest.raises(InputError, match="fit keyframe at frame 9: frame 9 of .* has no simulated garment"):
        with Runner(st, scheduler="sync") as r:
            augment(dataclasses.replace(seq, edits=Edits(fit_keyframes=[FitKeyframe(frame=9)])), st, r, out_dir=None)
    # a new look (a striped texture) re-renders the layers and reuses every simulated frame
    import cv2

    stripes = np.zeros((64, 64, 3), np.uint8)
    stripes[:, ::8] = 255
    cv2.imwrite(str(tmp_path / "stripes.png"), stripes)
    look = Material(color=(0.1, 0.1, 0.6), texture="stripes.png")
    blue = cloth.model_copy(update={"garment": GarmentSpec(source="tshirt", material=look)})
    seq2 = dataclasses.replace(base, spec=base.spec.model_copy(update={"cloth": blue}))
    with Runner(st, scheduler="sync") as r:
        ctx2, _ = augment(seq2, st, r, out_dir=None)
    ran = set(ctx2.result.ran)
    assert any("/layer/" in n for n in ran) and "cloth/texture" in ran
    # the composite re-anchors its keyframes on the new layers; its tracks follow the video alone
    assert any(n.startswith("composite/anchor/") for n in ran)
    assert not any(n.startswith(("composite/seed/", "composite/track/", "composite/flow/")) for n in ran)
    assert not any(n.startswith(("synth/", "segment/", "cloth/sim/", "cloth/drape", "cloth/rest", "cloth/blend", "cloth/garment"))
                   for n in ran)


@pytest.mark.body
def test_newton_shirt_and_a_user_mesh_are_placed_and_pushed_out_of_the_skin(rig, coarse_shirt, tmp_path):
    import trimesh

    from tasks.cloth.garment import GarmentParams, make_garment
    from tasks.cloth.query import closest_points

    shirt = make_garment(rig, GarmentParams(spec=GarmentSpec(source="newton-shirt")))
    neck = rig.heads[INDEX["neck01"]]
    assert abs(shirt.vertices[:, 2].max() - neck[2]) < 0.08 and abs(shirt.vertices[:, 0].mean()) < 0.02
    assert (closest_points(rig.vertices, rig.faces, shirt.vertices, 0.5).signed > 0).all()
    # a user's mesh: the coarse T-shirt pushed 1 cm into the body, saved as OBJ
    q = closest_points(rig.vertices, rig.faces, coarse_shirt.vertices, 0.5)
    sunk = coarse_shirt.vertices - 0.02 * q.normal.astype(np.float32)
    path = tmp_path / "sunk.obj"
    trimesh.Trimesh(sunk, coarse_shirt.faces, process=False).export(path)
    user = make_garment(rig, GarmentParams(spec=GarmentSpec(source=str(path))), source=str(path))
    assert user.name == "sunk.obj" and len(user.vertices) == len(coarse_shirt.vertices)
    assert (closest_points(rig.vertices, rig.faces, user.vertices, 0.5).signed > 0.005).all()
