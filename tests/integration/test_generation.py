"""Generation for a robot on real data: feasibility rules in the build's pybullet scene, TOPP-RA
timing within the Panda's limits, ROS 2 bags written and read back with rosbags."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pandas as pd
import pytest

from trajectory_lib.export.ros2 import JOINT_NAMES, TOPIC, read_bag, write_bag
from trajectory_lib.export.timing import (PANDA_ACCELERATION_LIMITS, PANDA_VELOCITY_LIMITS, TimingConfig,
                                          time_parameterise)
from trajectory_lib.generation.config import GenerateConfig
from trajectory_lib.generation.run import dataset_scene, export_dataset, generate_for_robot
from trajectory_lib.model import registry
from trajectory_lib.model.config import LossConfig, ModelConfig, TrainConfig
from trajectory_lib.model.training import train
from trajectory_lib.robot.panda import FEASIBLE_UPPER, PandaModel, denormalise_joints
from trajectory_lib.simulation.feasibility import REASONS, FeasibilityConfig, feasibility_session


def _dataset_joints(manifest, n: int = 3) -> list[np.ndarray]:
    m = json.loads(manifest.read_text())
    with h5py.File(manifest.parent / m["shards"][0]["file"], "r") as f:
        return [denormalise_joints(f["joints"][i].astype(np.float64)) for i in range(n)]


@pytest.fixture(scope="module")
def checker(tiny_dataset):
    manifest, _ = tiny_dataset
    scene, tip = dataset_scene(manifest)
    with feasibility_session(PandaModel(tip_offset=tip), scene, FeasibilityConfig()) as c:
        yield c


def test_dataset_trajectories_pass_and_their_pen_state_is_read_from_the_height(tiny_dataset, checker):
    manifest, _ = tiny_dataset
    m = json.loads(manifest.read_text())
    with h5py.File(manifest.parent / m["shards"][0]["file"], "r") as f:
        for i in range(3):
            r = checker.check(denormalise_joints(f["joints"][i].astype(np.float64)))
            assert r.valid and r.reason == "" and r.step == -1, r.detail
            assert np.array_equal(r.pen_down, f["pen"][i].astype(bool))  # the planned pen state, recovered
            assert r.max_depth <= 1e-3


def test_infeasible_trajectories_are_rejected_with_the_right_reason_and_step(tiny_dataset, checker):
    q = _dataset_joints(tiny_dataset[0], 1)[0]
    beyond = q.copy()
    beyond[300:, 0] = np.minimum(beyond[300:, 0] + np.linspace(0, 4, len(q) - 300), FEASIBLE_UPPER[0] + 0.3)
    r = checker.check(beyond)
    assert r.reason == "joint_limits" and r.step >= 300
    jump = q.copy()
    jump[200:, 3] += 0.4
    r = checker.check(jump)
    assert r.reason == "joint_step" and r.step == 199
    nan = q.copy()
    nan[17, 2] = np.nan
    assert checker.check(nan).reason == "non_finite"
    # down through the canvas and the table: lean the shoulder forward slowly (no joint step)
    dive = q.copy()
    dive[256:, 1] = np.minimum(dive[256:, 1] + np.arange(len(q) - 256) * 0.01, 1.7)
    r = checker.check(dive)
    assert r.reason in ("collision", "pen_penetration") and r.step > 256, r.detail
    if r.reason == "collision":
        assert "table" in r.detail or "canvas" in r.detail
    # pressing the pen 5 mm into the canvas while drawing: penetration, not a collision
    scene = checker.world.scene
    pressed = q.copy()
    down = checker.check(q).pen_down
    k = int(np.flatnonzero(down)[len(np.flatnonzero(down)) // 2])
    # joint 4 (elbow) bends the forearm down a little: lower the tip by a few mm at one step
    for dq in np.linspace(0.0, 0.2, 201)[1:]:
        pressed[k, 3] = q[k, 3] - dq
        tip = checker.world.tip_position(pressed[k])
        if tip[2] < scene.canvas.center_xyz[2] - 0.005:
            break
    r = checker.check(pressed)
    assert r.reason in ("pen_penetration", "collision") and r.step == k, r.detail


def test_timing_respects_the_limits_at_every_point_and_keeps_the_positions(tiny_dataset):
    cfg = TimingConfig()
    for q in _dataset_joints(tiny_dataset[0], 2):
        t = time_parameterise(q, cfg)
        assert np.all(np.diff(t.time_from_start) > 0) and t.time_from_start[0] == 0.0
        np.testing.assert_array_equal(t.positions, q[t.index])  # every waypoint, exactly
        assert np.all(np.abs(t.velocities) <= PANDA_VELOCITY_LIMITS * (1 + 1e-6))
        assert np.all(np.abs(t.accelerations) <= PANDA_ACCELERATION_LIMITS * (1 + 1e-6))
        assert np.abs(t.velocities[[0, -1]]).max() < 1e-6  # rest to rest
        # the path profile is consistent: s_dot advances by s_ddot dt over every interval
        dt = np.diff(t.time_from_start)
        sd, sdd = t.path_velocity, t.path_acceleration
        np.testing.assert_allclose(sd[1:], sd[:-1] + sdd * dt, rtol=0, atol=1e-9 * sd.max())
        # time-optimal: some joint reaches its (scaled) velocity or acceleration bound
        use = max((np.abs(t.velocities) / PANDA_VELOCITY_LIMITS).max(), (np.abs(t.accelerations) / PANDA_ACCELERATION_LIMITS).max())
        assert use > 0.85 * cfg.scale
    dwell = np.repeat(_dataset_joints(tiny_dataset[0], 1)[0][:20], 2, axis=0)  # every waypoint twice
    t = time_parameterise(dwell, cfg)
    assert len(t.positions) == 20 and list(t.index) == list(range(0, 40, 2))


def test_a_bag_read_back_equals_the_arrays(tiny_dataset, tmp_path):
    timed = [time_parameterise(q) for q in _dataset_joints(tiny_dataset[0], 3)]
    bag = write_bag(tmp_path / "bag", timed, start_ns=10**18)
    assert sorted(p.name for p in bag.iterdir()) == ["bag.mcap", "metadata.yaml"]
    msgs = list(read_bag(bag))
    assert len(msgs) == 3
    for m, t in zip(msgs, timed):
        assert m.joint_names == list(JOINT_NAMES)
        np.testing.assert_array_equal(m.positions, t.positions)  # exact (float64 in CDR)
        np.testing.assert_array_equal(m.velocities, t.velocities)
        assert np.all(np.diff(m.time_from_start) > 0)
        np.testing.assert_allclose(m.time_from_start, t.time_from_start, atol=1e-9)  # ns resolution
    assert [m.timestamp_ns for m in msgs] == [10**18 + i * 10**9 for i in range(3)]
    # any rosbags reader sees the topic and type
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        assert [(c.topic, c.msgtype) for c in reader.connections] == [(TOPIC, "trajectory_msgs/msg/JointTrajectory")]


def test_generate_for_robot_and_export_write_bag_sidecar_table_figure(tiny_dataset, tmp_path):
    manifest, tasks = tiny_dataset
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    result = train(ModelConfig(latent=16, channels=(8, 16, 32, 64), kernel=5), LossConfig(),
                   TrainConfig(epochs=1, batch_size=8, block_rows=4, threads=2, device="cpu", progress=False),
                   manifest, tmp_path / "model")
    run_id = registry.log_training(result, uri, artifact_root=tmp_path / "artifacts")
    registry.register(run_id, "cvae-latent16", uri)
    cfg = GenerateConfig(n=5, seed=3)
    summary = tmp_path / "feasibility.parquet"
    out = generate_for_robot("models:/cvae-latent16@champion", uri, manifest, tasks[0], cfg, tmp_path / "gen",
                             from_test=2, summary_path=summary)
    side = json.loads((tmp_path / "gen" / "generation.json").read_text())
    assert side["model"]["run_id"] == run_id and side["task"] == tasks[0] and side["seed"] == 3
    assert len(side["drawings"]) == 5 and (tmp_path / "gen" / "panda_pen.urdf").stat().st_size > 1000
    per = pd.read_parquet(out["table"])
    assert len(per) == 5 and set(per.reason) <= {"", *REASONS, "timing_failed"}
    assert set(per.reason_as_decoded) <= {"", *REASONS, "timing_failed"}
    assert (per.valid == (per.reason == "")).all()
    msgs = list(read_bag(out["bag"]))
    assert len(msgs) == int(per.bag_index.notna().sum()) == out["summary"]["feasible"]
    assert (tmp_path / "gen" / "generated.png").stat().st_size > 5_000
    again = generate_for_robot("models:/cvae-latent16@champion", uri, manifest, tasks[0], cfg, tmp_path / "gen2",
                               from_test=2, summary_path=summary)
    assert json.loads((tmp_path / "gen2" / "generation.json").read_text())["drawings"] == side["drawings"]  # seeded
    table = pd.read_parquet(summary)  # one row as decoded, one after repair: the rerun replaced both
    assert sorted(table.repair) == [False, True] and again["summary"]["n"] == 5 and again["summary"]["repair"]
    n_test = sum(json.loads(manifest.read_text())["counts"]["test"].values())
    exported = export_dataset(manifest, "test", tmp_path / "export", cfg, limit=2)
    assert exported["n"] == min(2, n_test) and len(list(read_bag(exported["bag"]))) == exported["n"]
    everything = export_dataset(manifest, "test", tmp_path / "export_all", cfg)
    assert everything["n"] == n_test


def test_a_collision_between_two_states_is_found(tiny_dataset):
    """Two collision-free states whose motion sweeps the pen through a small obstacle placed
    half-way: a state-only replay would accept it; the sub-state check rejects it between them."""
    from dataclasses import replace

    from trajectory_lib.planning.scene import BoxObstacle

    manifest, _ = tiny_dataset
    scene, tip = dataset_scene(manifest)
    robot = PandaModel(tip_offset=tip)
    q = _dataset_joints(manifest, 1)[0]
    a = q[0].copy()  # the start pose: pen up, high above the canvas
    b = a.copy()
    b[0] += 0.20  # one step of joint 1, within the 0.25 rad bound: sub-states every 0.05 rad
    two_states = FeasibilityConfig(min_pen_down_fraction=0.0)  # pen up: no drawing, only the motion is judged
    with feasibility_session(robot, scene, two_states) as free:
        mid_tip = free.world.tip_position((a + b) / 2)
        assert np.linalg.norm(free.world.tip_position(a) - mid_tip) > 0.025  # the box stays clear of both ends
        assert free.check(np.stack([a, b])).valid
    walled = replace(scene, obstacles=(BoxObstacle(center=tuple(mid_tip), size=(0.01, 0.01, 0.01)),))
    with feasibility_session(robot, walled, two_states) as chk:
        assert chk.check(np.stack([a, a])).valid and chk.check(np.stack([b, b])).valid  # both states are free
        r = chk.check(np.stack([a, b]))
        assert r.reason == "collision" and r.step == 1 and "between steps 0 and 1" in r.detail, r.detail
        assert "obstacle0" in r.detail


def test_durations_carry_into_the_seconds():
    from trajectory_lib.export.ros2 import _duration, _typestore

    ts = _typestore()
    assert [(d.sec, d.nanosec) for d in (_duration(ts, 1.9999999999), _duration(ts, 0.25), _duration(ts, 3.0))] == \
        [(2, 0), (0, 250_000_000), (3, 0)]


def test_the_robot_drawing_animation_shows_the_arm_and_the_trace_growing_on_the_board(tiny_dataset, checker,
                                                                                      tmp_path):
    """A dataset trajectory rendered offscreen (TinyRenderer) in the scene it was checked in: a
    GIF of the asked size and frame count, its frames timed by TOPP-RA; the camera's projection
    lands the canvas centre on board-coloured pixels of the render; the ink grows frame by frame
    and lies on the board where the pen went down."""
    from PIL import Image

    from trajectory_lib.export.animation import BOARD_RGBA, TRACE_RGB, AnimationConfig, DrawingAnimator

    q = _dataset_joints(tiny_dataset[0], 1)[0]
    check = checker.check(q)
    timed = time_parameterise(q, TimingConfig())
    times = timed.step_times(len(q))
    assert times[0] == 0 and np.all(np.diff(times) >= 0) and times[-1] == pytest.approx(timed.duration)
    cfg = AnimationConfig(frames=8, width=160, height=120)
    animator = DrawingAnimator(checker.world, cfg)
    path = animator.render(q, check.tips, check.pen_down, times, tmp_path / "drawing.gif")
    gif = Image.open(path)
    assert gif.n_frames == 8 and gif.size == (160, 120)
    # frames evenly spaced in the robot's time; the last one held
    durations = []
    ink = []
    for k in range(gif.n_frames):
        gif.seek(k)
        durations.append(gif.info["duration"])
        rgb = np.asarray(gif.convert("RGB")).astype(int)
        ink.append(int((np.abs(rgb - np.array(TRACE_RGB)).sum(axis=2) < 40).sum()))
    assert durations[-1] > durations[0] and abs(sum(durations[:-1]) - 1000 * timed.duration) < 30 * len(durations)
    assert ink[0] < ink[-1] and ink == sorted(ink) and ink[-1] > 50, ink
    # the camera model against the renderer: the canvas centre projects onto the board
    rgb, depth = animator.frame(q[0])
    centre = np.asarray(checker.world.scene.canvas.center_xyz, float)[None]
    col, row, dist = animator.camera.project(centre)
    c, r = int(col[0]), int(row[0])
    board = np.array(BOARD_RGBA[:3]) * 255
    assert np.abs(rgb[r - 1:r + 2, c - 1:c + 2].astype(float) - board).max() < 40, rgb[r, c]
    assert depth[r, c] == pytest.approx(dist[0], abs=0.01)  # the depth test compares like with like


def test_write_animations_draws_the_first_exported_drawings_of_each_task(tiny_dataset, tmp_path):
    """The generation's wiring: real (feasible) trajectories made robot-ready, then one GIF per
    task for its first `per_task` exported drawings, named by task and index; none when off."""
    from trajectory_lib.export.animation import AnimationConfig
    from trajectory_lib.generation.generate import Generated, make_robot_ready
    from trajectory_lib.generation.outputs import write_animations

    manifest, tasks = tiny_dataset
    scene, tip = dataset_scene(manifest)
    robot = PandaModel(tip_offset=tip)
    joints = np.stack(_dataset_joints(manifest, 3))
    gen = Generated(tasks[0], 0, "test:3", 0, joints, ["a", "b", "c"])
    ready = make_robot_ready(gen, robot, scene, FeasibilityConfig(), TimingConfig())
    assert ready.n_feasible == 3
    small = AnimationConfig(per_task=2, frames=3, width=64, height=48)
    paths = write_animations([(tasks[0], ready)], robot, scene, tmp_path / "animations", small)
    assert [p.rsplit("/", 1)[1] for p in paths] == [f"{tasks[0].replace(' ', '_')}_00.gif",
                                                    f"{tasks[0].replace(' ', '_')}_01.gif"]
    assert write_animations([(tasks[0], ready)], robot, scene, tmp_path / "off",
                            AnimationConfig(enabled=False)) == [] and not (tmp_path / "off").exists()


def test_a_pen_head_sets_the_pen_state_repair_draws_with(tiny_dataset):
    """generate_trajectories returns a pen head's state and make_robot_ready's repair draws with
    it: a head that says "up" everywhere draws nothing, one that says "down" puts every step over
    the canvas on it. The decoder writes the task's mean trajectory (its last layer zeroed)."""
    import torch

    from trajectory_lib.generation.generate import generate_trajectories, make_robot_ready
    from trajectory_lib.model.cvae import CVAE
    from trajectory_lib.model.data import ShardBatches, split_moments

    manifest, tasks = tiny_dataset
    scene, tip = dataset_scene(manifest)
    robot = PandaModel(tip_offset=tip)
    torch.manual_seed(0)
    model = CVAE(ModelConfig(latent=16, n_tasks=len(tasks), residual="task_mean", output="linear", pen_head=True))
    with ShardBatches(manifest, "train", 8) as data:
        model.fit_statistics(*split_moments(data))
    with torch.no_grad():
        model.decoder[-1].weight.zero_()
        model.decoder[-1].bias.zero_()
    cfg = GenerateConfig(n=2)
    pen_down = {}
    for bias in (-50.0, 50.0):
        with torch.no_grad():
            model.pen_decoder[-1].bias.fill_(bias)
        gen = generate_trajectories(model, tasks, tasks[0], 2, seed=0)
        assert gen.pen_down.shape == (2, 512) and gen.pen_down.all() == (bias > 0)
        ready = make_robot_ready(gen, robot, scene, cfg.feasibility, cfg.timing, cfg.repair)
        pen_down[bias] = [r.pen_down_steps for r in ready.repairs]
    assert pen_down[-50.0] == [0, 0]
    assert min(pen_down[50.0]) > 100  # the task mean trajectory lies over the canvas for most of its steps
    plain = CVAE(ModelConfig(latent=16, n_tasks=len(tasks)))
    assert generate_trajectories(plain, tasks, tasks[0], 2, seed=0).pen_down is None
