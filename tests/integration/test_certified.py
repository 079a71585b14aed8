"""The certified collision check against the exhaustive one, and the bounds it rests on, in real
pybullet on real trajectories (planned here from the embedded sample) and adversarial ones."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pybullet as pb
import pytest

from trajectory_lib.core.config import PenConfig
from trajectory_lib.planning.builder import TrajectoryBuilder, TrajectoryConfig
from trajectory_lib.planning.scene import BoxObstacle, SceneConfig
from trajectory_lib.robot.panda import PandaModel
from trajectory_lib.simulation.certified import CertifiedChecker
from trajectory_lib.simulation.motion_bound import relative_poses, rigid_motion
from trajectory_lib.simulation.validator import ValidationConfig, validation_session
from trajectory_lib.simulation.world import PybulletWorld
from trajectory_lib.sketches.canvas import build_waypoint_set
from trajectory_lib.sketches.quickdraw import ingest_file, read_drawings

pytestmark = pytest.mark.slow  # plans and checks 2,048 real trajectories: not in the quick tier

PER_CATEGORY = 256  # x 8 categories of the embedded sample: >= 2,000 real trajectories


@pytest.fixture(scope="module")
def panda() -> PandaModel:
    return PandaModel()


@pytest.fixture(scope="module")
def real(panda, sample_dir, tmp_path_factory) -> list:
    """>= 2,000 planned trajectories of real drawings (every category of the embedded sample)."""
    tmp = tmp_path_factory.mktemp("certified")
    drawings = []
    for src in sorted((sample_dir / "simplified").glob("*.ndjson")):
        ingest_file(src, "simplified", src.stem, drawings_out=tmp / src.name, quarantine_out=tmp / f"{src.stem}.q")
        drawings += list(read_drawings(tmp / src.name))[:PER_CATEGORY]
    scene, pen = SceneConfig(), PenConfig()
    ws = build_waypoint_set(drawings, 0, scene.canvas, pen)
    planned, _ = TrajectoryBuilder(panda, scene, pen, TrajectoryConfig()).build(ws, list(range(len(ws))))
    out = [planned[i] for i in sorted(planned)]
    assert len(out) >= 2000
    return out


@pytest.fixture(scope="module")
def coarse(panda, sample_dir, tmp_path_factory) -> list:
    """200 real drawings planned with coarse transits (transit_metres_per_rad 0.05, the first
    datasets' weight): transit steps move the tip centimetres, room for a block between states."""
    tmp = tmp_path_factory.mktemp("certified-coarse")
    drawings = []
    for src in sorted((sample_dir / "simplified").glob("*.ndjson"))[:4]:
        ingest_file(src, "simplified", src.stem, drawings_out=tmp / src.name, quarantine_out=tmp / f"{src.stem}.q")
        drawings += list(read_drawings(tmp / src.name))[:50]
    scene, pen = SceneConfig(), PenConfig()
    ws = build_waypoint_set(drawings, 0, scene.canvas, pen)
    cfg = TrajectoryConfig(transit_metres_per_rad=0.05)
    planned, _ = TrajectoryBuilder(panda, scene, pen, cfg).build(ws, list(range(len(ws))))
    return [planned[i] for i in sorted(planned)]


def _verdicts(panda, scene, trajectories, check):
    with validation_session(panda, scene, ValidationConfig(collision_check=check)) as sim:
        return [sim.validate(p.joints, p.pen, p.stroke, p.polylines) for p in trajectories]


def test_certified_and_exhaustive_agree_on_every_real_trajectory(panda, real):
    scene = SceneConfig()
    exhaustive, certified = _verdicts(panda, scene, real, "exhaustive"), _verdicts(panda, scene, real, "certified")
    assert [(r.valid, r.reason) for r in certified] == [(r.valid, r.reason) for r in exhaustive]
    assert sum(r.valid for r in certified) >= 0.95 * len(real)
    # same tips (numpy kinematics vs pybullet's), far fewer queries
    assert max(float(np.abs(a.tip_xyz - b.tip_xyz).max()) for a, b in zip(certified, exhaustive)) < 1e-6
    queries = np.mean([r.queries for r in certified if r.valid])
    assert queries < 512 / 2, queries


def test_adversarial_walls_and_thin_obstacles(panda, real, coarse):
    """A wall 3 mm above the elbow's highest point passes both; 1 mm into it fails both; a small
    block that the pen sweeps through between two transit states fails only the certified check
    (on coarse transits: with the default resampling a step moves the tip ~4 mm, too little to
    fit a 6 mm block between two states that both clear it)."""
    p = next(t for t in real if (~t.pen.astype(bool)).sum() > 60)
    with PybulletWorld(panda, SceneConfig()) as world:
        checker = CertifiedChecker(world)
        elbow = world.link_index["panda_link4"]
        R, o = checker.kin.joint_frames(p.joints)
        local = checker.geometry.vertices_local[elbow]
        v = o[:, 3, None] + np.einsum("nij,vj->nvi", R[:, 3], local)  # (n, vertices, 3) world
        s, j = np.unravel_index(np.argmax(v[..., 2]), v.shape[:2])
        top, xy = float(v[s, j, 2]), v[s, j, :2]
    for gap, valid in ((0.003, True), (-0.001, False)):
        wall = BoxObstacle(center=(float(xy[0]), float(xy[1]), top + gap + 0.01), size=(0.05, 0.05, 0.02))
        scene = SceneConfig(obstacles=(wall,))
        ex, ce = _verdicts(panda, scene, [p], "exhaustive")[0], _verdicts(panda, scene, [p], "certified")[0]
        assert ex.valid is valid and ce.valid is valid, (gap, ex.detail, ce.detail)
        if not valid:
            assert ex.reason == ce.reason == "collision" and "obstacle0" in ce.detail
    # the transit step with the longest horizontal tip move (of 200 drawings): a 6 mm block at
    # the tip half-way along it
    def longest_step(t) -> tuple[float, int]:
        tips, _ = checker.kin.tip(t.joints)
        up = ~t.pen.astype(bool)
        move = np.linalg.norm(np.diff(tips[:, :2], axis=0), axis=1) * (up[:-1] & up[1:])
        return float(move.max()), int(np.argmax(move))

    candidates = sorted(coarse, key=lambda t: -longest_step(t)[0])
    for p in candidates[:10]:  # the first whose states all stay clear of the block
        k = longest_step(p)[1]
        with PybulletWorld(panda, SceneConfig()) as world:
            mid = world.tip_position((p.joints[k] + p.joints[k + 1]) / 2)
        block = SceneConfig(obstacles=(BoxObstacle(center=tuple(float(v) for v in mid), size=(0.006,) * 3),))
        ex, ce = _verdicts(panda, block, [p], "exhaustive")[0], _verdicts(panda, block, [p], "certified")[0]
        if ex.valid:
            break
    assert ex.valid
    assert not ce.valid and ce.reason == "collision" and ce.detail.startswith(f"between steps {k} and {k + 1}"), ce.detail


def test_every_state_the_exhaustive_check_rejects_the_certified_one_rejects(panda, real):
    """Real trajectories pushed into the table, the canvas and themselves by random joint offsets."""
    rng = np.random.default_rng(5)
    bent = []
    for p in real[:300]:
        joints = p.joints.copy()
        a = int(rng.integers(0, 400))
        joints[a:a + 100, int(rng.integers(0, 7))] += rng.normal(0, 0.6)
        bent.append(replace(p, joints=joints))
    scene = SceneConfig()
    cfg = {"max_joint_step": 10.0}  # let the offsets through to the collision checks
    with validation_session(panda, scene, ValidationConfig(collision_check="exhaustive", **cfg)) as ex_sim, \
            validation_session(panda, scene, ValidationConfig(collision_check="certified", **cfg)) as ce_sim:
        ex = [ex_sim.validate(p.joints, p.pen, p.stroke, p.polylines) for p in bent]
        ce = [ce_sim.validate(p.joints, p.pen, p.stroke, p.polylines) for p in bent]
    collisions = {"collision", "self_collision"}
    hit = [i for i, r in enumerate(ex) if r.reason in collisions]
    assert len(hit) > 30  # the offsets really made collisions of both kinds
    assert {ex[i].reason for i in hit} == collisions
    for i in hit:
        assert ce[i].reason in collisions | {"uncertified"} and ce[i].step <= ex[i].step, (ex[i].detail, ce[i].detail)
    for a, b in zip(ex, ce):  # where the states are free, the certified check may only add motion contacts
        if a.reason not in collisions and b.reason in collisions | {"uncertified"}:
            assert b.detail.startswith("between steps"), b.detail


# Three pen-up states (found by a review): the motion 0 -> 1 dips 0.4 mm into the canvas, state 2
# is 2 mm in it. Pieces as long as whole steps, so the dip lies inside one piece.
DIP = np.array([[0.01695285530066397, 0.20392952015811372, -0.18589917829038344, -2.445421390510126,
                 -0.006899191556250071, 2.340103413496476, 0.7853981633974483],
                [0.01695285530066397, 0.20392952015811372, 0.21410082170961658, -2.445421390510126,
                 -0.006899191556250071, 2.340103413496476, 0.7853981633974483],
                [0.017043083389195, 0.20837595822139202, 0.014175870435451318, -2.4450696829719862,
                 -0.0069359110855263875, 2.3441978923730664, 0.7853981633974483]])


def test_the_first_contact_along_the_path_is_the_one_reported(panda):
    """The earliest failing place is reported: a dip inside a long piece before a state in the
    canvas, and a state in the canvas after a clear one (the contact begins between them)."""
    from trajectory_lib.simulation.certified import CertifiedConfig

    up = np.zeros(3, bool)
    with PybulletWorld(panda, SceneConfig()) as world:
        exhaustive = world.replay(DIP, up).collision
        assert exhaustive.step == 2  # the states alone: only state 2 is in the canvas
        for motion in (0.02, 1.0):
            hit = CertifiedChecker(world, CertifiedConfig(max_piece_motion=motion)).check(DIP, up).collision
            assert hit.reason == "collision" and hit.step == 0, (motion, hit)
            assert hit.detail.startswith("between steps 0 and 1: pen with canvas"), hit.detail
        two = CertifiedChecker(world, CertifiedConfig(max_piece_motion=1.0)).check(DIP[[0, 2]], up[:2]).collision
        assert world.replay(DIP[[0, 2]], up[:2]).collision.step == 1
        assert two.step == 0 and two.detail.startswith("between steps 0 and 1"), two.detail


def test_motion_bounds_cover_the_measured_displacement_of_every_vertex(panda, real):
    rng = np.random.default_rng(3)
    with PybulletWorld(panda, SceneConfig()) as world:
        checker = CertifiedChecker(world)
        geo, pairs = checker.geometry, checker.group_pairs
        links = [link for link in sorted(geo.vertices_local) if link >= 0]
        for p in real[:20]:
            s = int(rng.integers(0, 500))
            q0, q1 = p.joints[s], p.joints[s] + rng.normal(0, 0.05, 7)
            path = q0 + np.linspace(0, 1, 41)[:, None] * (q1 - q0)
            R, o = checker.kin.joint_frames(path)
            R_rel, p_rel = relative_poses(R, o, pairs)
            dp, dR = rigid_motion(R_rel, p_rel, R_rel[0], p_rel[0])  # (41, P): origin motion, turn
            along = geo.path_bound((q1 - q0)[None], pairs)[0]
            omega = np.abs(q1 - q0).sum()
            world_v = []
            for q in path:  # every vertex in the world frame, from pybullet
                world.set_joints(q)
                world_v.append({link: _vertices(world, link) for link in links})
            for g, (a, b) in enumerate(pairs.tolist()):
                if b < 0:
                    continue
                for link in (k for k in links if geo.group[k] == b):
                    rel = np.array([_in_frame(v[link], R[t], o[t], a) for t, v in enumerate(world_v)])
                    moved = np.linalg.norm(rel - rel[0], axis=-1).max(axis=1)  # (41,)
                    rho = np.linalg.norm(geo.vertices_local[link], axis=1).max() + geo.margin
                    assert (moved <= dp[:, g] + dR[:, g] * rho + 1e-9).all()
                    assert moved.max() <= along[g] + 1e-9
                    if a < 0:  # the bow off the chord (world frame)
                        chord = rel[0] + np.linspace(0, 1, 41)[:, None, None] * (rel[-1] - rel[0])
                        assert np.linalg.norm(rel - chord, axis=-1).max() <= omega * along[g] / 4 + 1e-9


def test_sphere_and_support_bounds_never_exceed_pybullets_distances(panda, real):
    """The clearance a query assumes for a pair is at most what pybullet measures for it: the
    sphere-cover bound, and the pen's separating-axis bound on the table and the canvas."""
    rng = np.random.default_rng(9)
    with PybulletWorld(panda, SceneConfig()) as world:
        checker = CertifiedChecker(world)
        cid, body, margin = world.client, world.body, checker.config.support_margin
        checked = 0
        for p in real[:40]:
            s_all = rng.integers(0, 512, 12)
            R, o = checker.kin.joint_frames(p.joints[s_all])
            for k, s in enumerate(s_all):
                world.set_joints(p.joints[s])
                bound = checker._sphere_bounds(R[k], o[k]) - margin
                for (a, other, b), lb in zip(checker.pairs, bound):
                    found = pb.getClosestPoints(body, other, max(float(lb), 0.0) + 0.05, a, b, physicsClientId=cid)
                    d = min((c[8] for c in found), default=np.inf)
                    assert d >= lb, (world.link_name.get(a), other, b, d, lb)
                    checked += 1
                zmin = (o[k, 6, 2] + checker.pen_vertices @ R[k, 6, 2]).min()
                for other, top in ((world.table, 0.0), (world.canvas, checker.canvas_top)):
                    d = min(c[8] for c in pb.getClosestPoints(body, other, 1.0, world.pen_link, -1, physicsClientId=cid))
                    assert d >= zmin - top - margin, (d, zmin - top)
        assert checked > 20000


def test_sphere_covers_contain_their_hulls():
    from trajectory_lib.simulation.sphere_cover import sphere_cover

    rng = np.random.default_rng(1)
    with PybulletWorld(PandaModel(), SceneConfig()) as world:
        checker = CertifiedChecker(world)
        for link, V in checker.geometry.vertices_local.items():
            centres, radii = sphere_cover(V, 4)
            w = rng.dirichlet(np.ones(len(V)) * 0.05, 2000)  # points of the hull, many near its faces
            inside = np.linalg.norm((w @ V)[:, None] - centres[None], axis=2) <= radii[None] + 1e-12
            assert inside.any(axis=1).all(), world.link_name.get(link)


def _vertices(world: PybulletWorld, link: int) -> np.ndarray:
    count, raw = pb.getMeshData(world.body, link, physicsClientId=world.client)
    pos, orn = pb.getLinkState(world.body, link, physicsClientId=world.client)[:2]
    return np.asarray(raw) @ np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3).T + np.asarray(pos)


def _in_frame(v: np.ndarray, R: np.ndarray, o: np.ndarray, group: int) -> np.ndarray:
    return v if group < 0 else (v - o[group]) @ R[group]


def test_pair_enumeration_matches_pybullets_filters(panda):
    """Every pair pybullet reports in contact at random configurations is one the checker bounds."""
    from trajectory_lib.robot.panda import FEASIBLE_LOWER, FEASIBLE_UPPER

    rng = np.random.default_rng(2)
    with PybulletWorld(panda, SceneConfig()) as world:
        checker = CertifiedChecker(world)
        keys = set(checker.pairs) | {(b, other, a) for a, other, b in checker.pairs if other == world.body}
        seen = set()
        for q in rng.uniform(FEASIBLE_LOWER, FEASIBLE_UPPER, (400, 7)):
            world.set_joints(q)
            pb.performCollisionDetection(physicsClientId=world.client)
            seen |= {(c[3], c[2], c[4]) for c in pb.getContactPoints(bodyA=world.body, physicsClientId=world.client)}
        assert seen and seen <= keys, seen - keys
        assert len({k[0] for k in seen}) > 5


def test_a_link_without_a_convex_mesh_is_refused_not_left_out(panda):
    """A primitive shape has no vertex list to bound: the certified check must refuse the robot
    (here the pen as pybullet's implicit cylinder) instead of certifying its contacts unseen."""
    from trajectory_lib.simulation.motion_bound import RobotGeometry

    with PybulletWorld(panda, SceneConfig()) as world:
        world.body = pb.loadURDF(str(panda.urdf_path), useFixedBase=True, flags=pb.URDF_USE_IMPLICIT_CYLINDER,
                                 physicsClientId=world.client)
        with pytest.raises(ValueError, match="convex mesh"):
            RobotGeometry.from_world(world)
