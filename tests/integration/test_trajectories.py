"""Real IK, real OMPL, real pybullet on real drawings (the embedded sample and test fixtures)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from trajectory_lib.sketches.canvas import build_waypoint_set, world_T_canvas
from trajectory_lib.core.config import CanvasConfig, PenConfig, RunConfig
from trajectory_lib.pipeline import plan_and_validate
from trajectory_lib.planning.transits import PlanningConfig, TransitMethod, interpolate
from trajectory_lib.sketches.quickdraw import Drawing, ingest_file, read_drawings
from trajectory_lib.robot.panda import Q_READY, PandaModel
from trajectory_lib.planning.scene import BoxObstacle, SceneConfig
from trajectory_lib.simulation.validator import ValidationConfig, validation_session
from trajectory_lib.planning.builder import TrajectoryBuilder, TrajectoryConfig
from trajectory_lib.dataset.trajectory_io import load_batch


@pytest.fixture(scope="module")
def panda():
    return PandaModel()


@pytest.fixture(scope="module")
def drawings(sample_dir, fixtures_dir, tmp_path_factory):
    out = []
    tmp = tmp_path_factory.mktemp("traj")
    for src, cat in ((sample_dir, "crab"), (sample_dir, "candle"), (fixtures_dir, "The Eiffel Tower")):
        ingest_file(src / "simplified" / f"{cat}.ndjson", "simplified", cat, drawings_out=tmp / f"{cat}.ndjson",
                    quarantine_out=tmp / f"{cat}.q")
        out += list(read_drawings(tmp / f"{cat}.ndjson"))[:10]
    return out


def _plan(panda, drawings, scene=SceneConfig(), planning=PlanningConfig(), vertical_floor: float | None = None):
    pen = PenConfig()
    ws = build_waypoint_set(drawings, 0, scene.canvas, pen)
    builder = TrajectoryBuilder(panda, scene, pen, TrajectoryConfig(planning=planning, vertical_floor=vertical_floor))
    planned, rejections = builder.build(ws, list(range(len(ws))))
    return ws, builder, planned, rejections


def test_real_drawings_become_valid_512_step_trajectories(panda, drawings):
    ws, _, planned, rejections = _plan(panda, drawings)
    assert rejections == [] and len(planned) == len(drawings)
    with validation_session(panda, SceneConfig(), ValidationConfig()) as sim:
        for i, p in planned.items():
            assert p.joints.shape == (512, 7)
            np.testing.assert_allclose(p.joints[[0, -1]], [Q_READY, Q_READY])
            res = sim.validate(p.joints, p.pen, p.stroke, p.polylines)
            assert res.valid, (i, res.reason, res.detail)
            assert res.max_tip_error <= 1e-3
            assert res.min_pen_up_clearance >= 0.005
            for k, poly in enumerate(p.polylines):
                on = np.nonzero(p.pen & (p.stroke == k))[0]
                assert len(on) >= 2
                assert (np.diff(on) == 1).all()  # one contiguous pen-down run per stroke
                # the stroke's end points are samples, and the robot reaches them
                np.testing.assert_allclose(p.target[on[0]], poly[0], atol=1e-12)
                np.testing.assert_allclose(p.target[on[-1]], poly[-1], atol=1e-12)
                assert np.linalg.norm(res.tip_xyz[on[[0, -1]]] - poly[[0, -1]], axis=1).max() <= 1e-4
            assert len(p.transit_methods) == p.polylines.__len__() + 1


def test_stored_trajectory_replayed_in_pybullet_reproduces_its_tip_xyz(panda, drawings, tmp_path):
    cfg = RunConfig()
    ws = build_waypoint_set(drawings[:6], 2, cfg.canvas, cfg.pen)
    from trajectory_lib.sketches.canvas import save_waypoint_set

    wp = save_waypoint_set(ws, tmp_path / "w.npz")
    stats = plan_and_validate(wp, 0, 6, cfg, tmp_path / "batch.npz")
    assert stats["valid"] == 6
    batch = load_batch(tmp_path / "batch.npz")
    assert batch.joints.shape == (6, 512, 7) and batch.tip_xyz.shape == (6, 512, 3)
    assert list(batch.key_id) == [d.key_id for d in drawings[:6]] and (batch.label == 2).all()
    assert batch.transit_offsets[-1] == len(batch.transit_method)
    with validation_session(panda, SceneConfig(), ValidationConfig()) as sim:
        for n in range(len(batch)):
            for s in range(0, 512, 7):
                assert np.linalg.norm(sim.world.tip_position(batch.joints[n, s]) - batch.tip_xyz[n, s]) < 1e-6
    # and the stored tips (pybullet's) equal the Pinocchio model's FK of the stored joints
    from trajectory_lib.robot.kinematics import BatchKinematics

    fk = BatchKinematics(panda).tip(batch.joints.reshape(-1, 7))[0].reshape(batch.tip_xyz.shape)
    assert np.abs(fk - batch.tip_xyz).max() < 1e-6


def test_a_batch_planned_in_pieces_is_the_batch_planned_whole(drawings, tmp_path):
    """The pool spreads a batch's pieces over its processes: a drawing's trajectory must not
    depend on which others it is planned with, nor the artifact on the cut or the execution
    settings."""
    from trajectory_lib.pipeline import piece_bounds, plan_piece, save_pieces
    from trajectory_lib.sketches.canvas import save_waypoint_set

    cfg = RunConfig()
    n = min(len(drawings), 10)
    wp = save_waypoint_set(build_waypoint_set(drawings[:n], 1, cfg.canvas, cfg.pen), tmp_path / "w.npz")
    whole = plan_and_validate(wp, 0, n, cfg, tmp_path / "whole.npz")
    assert piece_bounds(0, n, 3) == [(a, min(a + 3, n)) for a in range(0, n, 3)]
    # ... nor on where it runs: the artifact records only the sections that change a trajectory
    elsewhere = cfg.with_overrides(execution={"workers": 1, "batch_size": 3, "piece_size": 3}, ingest={"per_class": 5})
    pieces = [plan_piece(wp, a, b, elsewhere) for a, b in piece_bounds(0, n, 3)]
    cut = save_pieces(pieces, wp, elsewhere, tmp_path / "cut.npz")
    assert cut["pieces"] == len(pieces) > 2 and cut["valid"] == whole["valid"] > 0
    assert whole["transits_ompl"] == 0  # OMPL is not seeded: with it, equal bytes could not be asked
    assert (tmp_path / "cut.npz").read_bytes() == (tmp_path / "whole.npz").read_bytes()


def _two_strokes_either_side() -> Drawing:
    # two vertical strokes at the image's left and right edges: on the canvas, at world y = +-0.13
    left = np.array([[0.0, 0.0], [0.0, 255.0]])
    right = np.array([[255.0, 255.0], [255.0, 0.0]])
    return Drawing(key_id="synthetic-wall", word="line", strokes=(left, right))


@pytest.mark.parametrize("floor", [0.006, None])
def test_the_pen_descends_and_rises_in_steps_down_to_the_floor_or_in_one(panda, drawings, floor):
    """vertical_floor (resample.py): between each stroke's hover point and its start the tip falls
    from the lift height to the floor in even steps (the floor last), and rises the same way after
    the stroke; with None it drops the whole 30 mm in one step. Either way the validator accepts it."""
    pen = PenConfig()
    ws, _, planned, rejections = _plan(panda, drawings[:6], vertical_floor=floor)
    assert rejections == []
    surface = SceneConfig().canvas.center_xyz[2]
    with validation_session(panda, SceneConfig(), ValidationConfig()) as sim:
        for p in planned.values():
            res = sim.validate(p.joints, p.pen, p.stroke, p.polylines)
            assert res.valid, (res.reason, res.detail)
            height = res.tip_xyz[:, 2] - surface
            for k in range(len(p.polylines)):
                on = np.nonzero(p.stroke == k)[0]
                # hover .. start and end .. lift: pen-up steps between the lift height and the stroke
                hover = on[0] - 1 - np.argmax(np.isclose(height[on[0] - 1::-1], pen.lift_height, atol=2e-4))
                lift = on[-1] + 1 + np.argmax(np.isclose(height[on[-1] + 1:], pen.lift_height, atol=2e-4))
                down, up = height[hover:on[0] + 1], height[on[-1]:lift + 1]
                n = len(down) - 2  # approach samples
                if floor is None:
                    assert n == 0 and len(up) == 2
                    continue
                assert n > 0 and len(up) > 2
                np.testing.assert_allclose(down[1:-1], pen.lift_height - (pen.lift_height - floor) * np.arange(1, n + 1) / n,
                                           atol=3e-4)  # joint-linear: within 0.3 mm of the vertical line's heights
                assert (np.diff(down) < 0).all() and (np.diff(up) > 0).all()
                assert abs(down[-2] - floor) < 3e-4 and abs(up[1] - floor) < 3e-4  # the one step onto the paper


def test_obstacle_across_the_canvas_makes_ompl_find_a_valid_path(panda):
    canvas = CanvasConfig()
    wall = BoxObstacle(center=(canvas.center_xyz[0], 0.0, 0.06), size=(0.40, 0.02, 0.12))
    scene = SceneConfig(canvas=canvas, obstacles=(wall,))
    ws, builder, planned, rejections = _plan(panda, [_two_strokes_either_side()], scene)
    assert rejections == []
    p = planned[0]
    assert p.transit_methods[1] == TransitMethod.OMPL  # the transit over the wall
    with validation_session(panda, scene, ValidationConfig(collision_check="certified")) as certified:
        # the planner checks states (and OMPL's 0.02 rad resolution) with its sphere model, which
        # leaves out wrist-hand pairs: the certified check may find contact between states
        res = certified.validate(p.joints, p.pen, p.stroke, p.polylines)
        assert res.valid or res.detail.startswith("between steps"), (res.reason, res.detail)
    with validation_session(panda, scene, ValidationConfig(collision_check="exhaustive")) as sim:
        res = sim.validate(p.joints, p.pen, p.stroke, p.polylines)
        assert res.valid, (res.reason, res.detail)  # every state is free
        # the straight joint segment for that transit really collides (pybullet agrees)
        lift_end = np.nonzero(p.stroke == 0)[0][-1] + 1
        hover_next = np.nonzero(p.stroke == 1)[0][0] - 1
        straight = interpolate(p.joints[[lift_end, hover_next]], 0.02)
        assert not builder.planner.straight_ok(p.joints[[lift_end]], p.joints[[hover_next]])[0]
        hits = []
        for q in straight:
            sim.world.set_joints(q)
            hits += [c for c in sim.world.contacts() if c[1] == "obstacle0"]
        assert hits


def test_forced_ompl_plans_every_transit_and_stays_valid(panda, drawings):
    ws, _, planned, rejections = _plan(panda, drawings[:4], planning=PlanningConfig(force_ompl=True))
    assert rejections == []
    with validation_session(panda, SceneConfig(), ValidationConfig()) as sim:
        for p in planned.values():
            assert set(p.transit_methods) == {TransitMethod.OMPL}
            assert sim.validate(p.joints, p.pen, p.stroke, p.polylines).valid


def test_unreachable_canvas_yields_ik_rejections_not_a_crash(panda, drawings):
    far = SceneConfig(canvas=replace(CanvasConfig(), center_xyz=(1.3, 0.0, 0.005)))
    ws, _, planned, rejections = _plan(panda, drawings[:5], far)
    assert planned == {} and len(rejections) == 5
    assert {r.reason for r in rejections} == {"ik_failed"}
    assert all("mm" in r.detail for r in rejections)


def test_a_batch_of_only_rejections_is_still_written_with_its_reasons(drawings, tmp_path):
    from trajectory_lib.sketches.canvas import save_waypoint_set

    cfg = RunConfig().with_overrides(canvas={"center_xyz": (1.3, 0.0, 0.005)})
    wp = save_waypoint_set(build_waypoint_set(drawings[:3], 0, cfg.canvas, cfg.pen), tmp_path / "w.npz")
    stats = plan_and_validate(wp, 0, 3, cfg, tmp_path / "b.npz")
    assert stats["valid"] == 0 and stats["rejection_reasons"] == {"ik_failed": 3}
    batch = load_batch(tmp_path / "b.npz")
    assert batch.joints.shape == (0, 512, 7) and list(batch.rejected_reason) == ["ik_failed"] * 3
    assert list(batch.rejected_key_id) == [d.key_id for d in drawings[:3]]


def test_canvas_pose_is_respected(panda, drawings):
    moved = SceneConfig(canvas=replace(CanvasConfig(), center_xyz=(0.45, 0.10, 0.005), yaw=0.4))
    ws, _, planned, rejections = _plan(panda, drawings[:3], moved)
    T = world_T_canvas(moved.canvas)
    for p in planned.values():
        tips = p.target[p.pen]
        local = (tips - T[:3, 3]) @ T[:3, :3]
        assert np.abs(local[:, :2]).max() <= 0.15 and np.allclose(local[:, 2], 0)
    assert not rejections


def test_pairs_skipped_by_pybullet_never_come_close_and_real_self_collisions_are_still_found(panda):
    """NEVER_COLLIDING_PAIRS is a measured list (benchmarks/never_colliding_pairs.py): re-sample."""
    import pybullet as pb

    from trajectory_lib.robot.panda import FEASIBLE_LOWER, FEASIBLE_UPPER
    from trajectory_lib.simulation.world import NEVER_COLLIDING_PAIRS

    rng = np.random.default_rng(7)
    with validation_session(panda, SceneConfig(), ValidationConfig()) as sim:
        pairs = [(sim.world.link_index[a], sim.world.link_index[b]) for a, b in NEVER_COLLIDING_PAIRS]
        self_hits = set()
        for q in rng.uniform(FEASIBLE_LOWER, FEASIBLE_UPPER, (3000, 7)):
            sim.world.set_joints(q)
            for a, b in pairs:
                assert not pb.getClosestPoints(sim.world.body, sim.world.body, 0.05, a, b, physicsClientId=sim.world.client), \
                    f"{sim.world.link_name[a]}-{sim.world.link_name[b]} within 5 cm at {q.tolist()}"
            self_hits |= {(link, other) for link, other, _, body in sim.world.contacts() if body == sim.world.body}
    assert self_hits, "random configurations should include real self-collisions"
    assert not self_hits & (set(NEVER_COLLIDING_PAIRS) | {p[::-1] for p in NEVER_COLLIDING_PAIRS})


@pytest.mark.parametrize("check", ["certified", "exhaustive"])
def test_validator_rejects_each_kind_of_bad_state_with_its_reason(panda, drawings, check):
    # the certified check also sees the motion into a bad state: it may report it between steps
    def at(step: int) -> tuple[str, ...]:
        return (f"step {step}:",) if check == "exhaustive" else (f"step {step}:", f"between steps {step - 1} and {step}:")

    _, _, planned, _ = _plan(panda, drawings[:2])
    p = next(iter(planned.values()))
    down = np.nonzero(p.pen)[0]
    k = int(down[len(down) // 2])
    into_canvas = p.joints.copy()
    into_canvas[k, 1] += 0.005  # shoulder forward: the pen tip goes a few mm into the canvas board
    with validation_session(panda, SceneConfig(), ValidationConfig(collision_check=check)) as sim:
        assert sim.validate(p.joints, p.pen, p.stroke, p.polylines).valid
        # pen-down: touching the canvas is allowed, leaving the stroke is not
        res = sim.validate(into_canvas, p.pen, p.stroke, p.polylines)
        assert res.reason == "tip_error", res.detail
        pen_up = p.pen.copy()
        pen_up[k] = False
        res = sim.validate(into_canvas, pen_up, p.stroke, p.polylines)
        assert res.reason == "collision" and res.detail.startswith(at(k)) and "pen with canvas" in res.detail, \
            res.detail
        # the validator keeps no state from one trajectory to the next
        assert sim.validate(p.joints, p.pen, p.stroke, p.polylines).valid
        jump = p.joints.copy()
        jump[3:, 0] += 0.5
        assert sim.validate(jump, p.pen, p.stroke, p.polylines).reason == "joint_step"
        beyond = p.joints.copy()
        beyond[3, 0] = 3.0
        assert sim.validate(beyond, p.pen, p.stroke, p.polylines).reason == "joint_limits"
        # NaN fails every comparison, so it is caught first, before pybullet sees it
        for bad in (np.nan, np.inf, -np.inf):
            broken = p.joints.copy()
            broken[7:9, 2] = bad
            res = sim.validate(broken, p.pen, p.stroke, p.polylines)
            assert not res.valid and res.reason == "non_finite" and res.detail.startswith("step 7: joint 3"), res
        assert sim.validate(p.joints, p.pen, p.stroke, p.polylines).valid
    from trajectory_lib.robot.panda import FEASIBLE_LOWER, FEASIBLE_UPPER

    with validation_session(panda, SceneConfig(), ValidationConfig(max_joint_step=10.0, collision_check=check)) as sim:
        rng = np.random.default_rng(11)
        for q in rng.uniform(FEASIBLE_LOWER, FEASIBLE_UPPER, (2000, 7)):
            sim.world.set_joints(q)
            hits = sim.world.contacts()
            if hits and all(body == sim.world.body for *_, body in hits):
                break
        folded = p.joints.copy()
        folded[1] = q
        res = sim.validate(folded, p.pen, p.stroke, p.polylines)
        assert res.reason == "self_collision" and res.detail.startswith(at(1)), res.detail


def test_a_stroke_with_more_vertices_than_samples_reports_the_vertices_it_drops(panda):
    """512 steps cannot hold a 700-vertex spiral: the builder keeps the most important vertices
    and counts the rest, it never drops them silently."""
    from trajectory_lib.sketches.quickdraw import Drawing

    t = np.linspace(0, 6 * np.pi, 700)
    xs = (128 + 120 * t / t[-1] * np.cos(t)).round(1)
    ys = (128 + 120 * t / t[-1] * np.sin(t)).round(1)
    spiral = Drawing(key_id="spiral", word="spiral", strokes=(np.column_stack([xs, ys]),))
    ws, _, planned, rejections = _plan(panda, [spiral])
    assert not rejections, rejections
    p = planned[0]
    vertices = int(ws.drawing(0).vertex.sum())
    assert vertices > 512 and p.vertices_dropped == vertices - int(p.pen.sum())
