"""Certified collision checking: conservative advancement (Schwarzer, Saha & Latombe 2005,
IEEE T-RO 21(3)) over the joint path, pair by pair.

The exhaustive replay (``world.py``) queries pybullet at each of the 512 states and nothing in
between. This checker certifies every state *and the straight joint-space motion between
states* collision-free in the same mesh geometry, and sets pybullet to a handful of
configurations per drawing (benchmarks/validator_benchmark.py). The argument, for one collision
pair (the pairs pybullet checks: its filters, the allowed and never-colliding lists) on one
straight piece of joint motion: if the pair's clearance budgets (clearance + tolerance) at the
two ends sum to at least the piece's path bound (``RobotGeometry.path_bound``: how far any point
of the moving mesh can move relative to the other), no point of the piece is closer than the
tolerance (the distance can fall by at most the motion from either end). Clearances come from
sphere covers of the convex hulls (``sphere_cover.py``: lower bounds, minus ``support_margin``
for Bullet's margin) and, where those cannot decide, from pybullet's exact ``getClosestPoints``.
A negative sphere bound need not bound pybullet's distance (deep overlap, measured), and nothing
relies on one: a piece with one end below zero passes only if the other end's budget exceeds
the path bound, and that end alone then certifies it.

1. The path is cut into pieces whose path bound is at most ``max_piece_motion``; forward
   kinematics and the sphere centres of every piece end are vectorised numpy calls.
2. Windows: sphere bounds at anchors every ``window`` points certify a pair on a whole window when
   they sum to at least its path bound. Far-apart pairs end here.
3. The pieces of the windows left, per pair: the pair's sphere bounds at each piece's ends.
4. The pieces left: pybullet's exact distance at the first one; every following point whose
   path bound from there stays within it is certified (advancement); the next measurement is at
   the first one that is not. A piece that its start cannot certify is measured at its far end
   and bisected two-sided, down to ``max_bisections`` levels; beyond that the motion is reported
   ``uncertified`` (a rejection, never a silent pass). A measured penetration deeper than the
   tolerance is a collision at that step (or "between steps").

The contact query of the exhaustive check cannot serve for clearances: pybullet reports positive
distances only for some pairs, some of the time (measured: a pair 11 mm apart unreported).

Pen rules are the exhaustive validator's: the pen may touch the canvas on pen-down states, and on
the motion next to them (lowering onto and lifting off the canvas). As on pen-down states in the
exhaustive check, how deep is not bounded there by this check (the pen-down tip error is). The
pen against the table and the canvas is also certified without pybullet where that is exact:
the table top and the canvas top are horizontal faces of boxes, so the height of the pen's
lowest mesh vertex above a top face is a lower bound on its distance to that box (separating
axis z), and pybullet's distance is at most ``support_margin`` below the meshes' (measured:
1.0 mm for a hull against a box, 2.0 mm for two hulls, Bullet's 1 mm margin around each convex
hull; 2.5 mm leaves room). Along a piece the bound drops by at most the pen's bow off the chord
(motion_bound.py). Where it holds (pen-down on the canvas, pen-up above it), those two pairs need
nothing more.

Pen-tip positions come from the numpy kinematics for every state and are cross-checked against
pybullet's at the first and last state and at every state pybullet is set to
(``max_tip_discrepancy``; a mismatch above 1 um raises).
"""

from __future__ import annotations

import itertools
from bisect import bisect_left
from dataclasses import dataclass

import numpy as np

from trajectory_lib.robot.kinematics import BatchKinematics
from trajectory_lib.robot.panda import TIP_FRAME
from trajectory_lib.simulation.checks import Violation
from trajectory_lib.simulation.motion_bound import RobotGeometry
from trajectory_lib.simulation.sphere_cover import PairSphereBounds
from trajectory_lib.simulation.world import ALLOWED_SELF_PAIRS, NEVER_COLLIDING_PAIRS, PybulletWorld, Replay

CANVAS_OFF, TABLE_OFF = 1, 2  # filter bits: the pen-canvas / pen-table pair is left out of a query
ALWAYS_CLEAR = 4  # a pair in one rigid group, clear once, clear always
TIP_AGREEMENT = 1e-6  # m, numpy FK vs pybullet at queried states


@dataclass(frozen=True)
class CertifiedConfig:
    exact_within: float = 0.05  # m, how far pybullet's closest-point query looks (farther: this much)
    spheres_per_link: int = 4  # slabs of each hull's sphere cover (the pen: 2x)
    max_piece_motion: float = 0.02  # m, path bound of one piece
    support_margin: float = 0.0025  # m, pybullet's distance >= the meshes' minus this (measured <= 2.0 mm)
    numeric_slack: float = 1e-6  # m, numpy vs pybullet kinematics (3e-7 measured) and rounding
    max_bisections: int = 12  # levels of bisection of one piece before "uncertified"
    window: int = 16  # points between the anchors of the sphere pass over all pairs


@dataclass(frozen=True)
class CertifiedReplay(Replay):
    queries: int = 0  # pybullet collision queries made
    max_tip_discrepancy: float = 0.0  # m, numpy FK vs pybullet tip at the queried states


@dataclass(frozen=True)
class _Path:
    """A joint path cut into pieces: m points (the states and the cuts between them)."""

    q_pts: np.ndarray  # (m, 7) joints of each point
    seg_pts: np.ndarray  # (m,) the segment (state) each point lies on
    is_state: np.ndarray  # (m,) whether the point is a state
    centres: np.ndarray  # (m, S, 3) world centres of the sphere covers
    piece_bound: np.ndarray  # (m - 1, G) path bound of each piece per group pair
    cum: np.ndarray  # (m, G) path bound from point 0
    pt_bits: np.ndarray  # (m,) pen filter bits
    piece_bits: np.ndarray  # (m - 1,)
    tips: np.ndarray  # (n, 3) tips of the states, numpy kinematics

    @property
    def m(self) -> int:
        return len(self.q_pts)


class CertifiedChecker:
    """Certified collision check of joint paths over one pybullet world (see the module doc)."""

    def __init__(self, world: PybulletWorld, config: CertifiedConfig = CertifiedConfig()):
        pb, cid, body = world.pb, world.client, world.body
        self.world, self.config, self.tol = world, config, world.penetration_tolerance
        self.kin = BatchKinematics(world.robot)
        geo = self.geometry = RobotGeometry.from_world(world)
        n_links = pb.getNumJoints(body, physicsClientId=cid)
        parent = {j: pb.getJointInfo(body, j, physicsClientId=cid)[16] for j in range(n_links)}
        off = {frozenset((world.link_index[a], world.link_index[b])) for a, b in ALLOWED_SELF_PAIRS + NEVER_COLLIDING_PAIRS}
        shaped = sorted(geo.vertices_local)
        # the pairs pybullet checks: (link a, other body, link b or -1), group pair, filter bit
        pairs: list[tuple[tuple[int, int, int], tuple[int, int], int]] = []
        for a, b in itertools.combinations(shaped, 2):
            if frozenset((a, b)) not in off and parent.get(b) != a and parent.get(a) != b:
                pairs.append(((a, body, b), tuple(sorted((geo.group[a], geo.group[b]))), 0))
        for link in shaped:
            for other in world.bodies:
                if other == world.table and link == -1:
                    continue  # the base stands on the table (filtered in the world)
                bit = (CANVAS_OFF if other == world.canvas else TABLE_OFF if other == world.table else 0) \
                    if link == world.pen_link else 0
                pairs.append(((link, other, -1), (-1, geo.group[link]), bit))
        self.pairs = [key for key, _, _ in pairs]
        self.group_pairs = np.array(sorted({g for _, g, _ in pairs}), dtype=int).reshape(-1, 2)
        index = {tuple(g): i for i, g in enumerate(self.group_pairs.tolist())}
        self.pair_group = np.array([index[g] for _, g, _ in pairs])
        self.pair_bit = np.array([bit for _, _, bit in pairs])
        self.spheres = PairSphereBounds(world, geo, self.pairs, config.spheres_per_link)
        # pairs within one rigid group keep their distance: measured once, left out if clear
        world.set_joints(np.zeros(7))
        self.pair_bit = np.where([g[0] == g[1] and self._distance(*key, 1.0) >= 0 for key, g, _ in pairs],
                                 ALWAYS_CLEAR, self.pair_bit)
        self.checked_pairs = np.flatnonzero(self.pair_bit != ALWAYS_CLEAR).tolist()
        pen_group = geo.group[world.pen_link]
        self.pen_vertices = geo.vertices_local[world.pen_link]
        self.pen_group = pen_group
        self.pen_pair = index[(-1, pen_group)]
        self.canvas_top = float(world.scene.canvas.center_xyz[2])
        self._queries, self._discrepancy, self._current = 0, 0.0, -1
        self.exact_queries = 0  # getClosestPoints calls of the last check
        self._path_now: _Path | None = None

    # ------------------------------------------------------------------ the path
    def check(self, joints: np.ndarray, pen_down: np.ndarray) -> CertifiedReplay:
        cfg = self.config
        joints = np.asarray(joints, float)
        pen_down = np.asarray(pen_down, bool)
        n = len(joints)
        if n == 0:
            return CertifiedReplay(np.zeros((0, 3)), None, 0, 0.0)
        path = self._path(joints, pen_down)
        self._path_now, self._current, self._queries, self._discrepancy, self.exact_queries = path, -1, 0, 0.0, 0
        self._tip_at(0)  # pybullet's tips are compared at the first and last state, and at every measured one
        self._tip_at(path.m - 1)
        # 1. windows: sphere bounds at anchors every `window` points certify a pair on the whole
        #    window when they sum to at least its path bound (two-sided, as a piece in step 3)
        W = cfg.window
        anchors = np.unique(np.append(np.arange(0, path.m, W), path.m - 1))
        budget_anchor = self._budget(self.spheres.bounds_at(path.centres, anchors))  # (A, P)
        window_bound = (path.cum[anchors[1:]] - path.cum[anchors[:-1]])[:, self.pair_group]  # (A-1, P)
        window_free = budget_anchor[:-1] + budget_anchor[1:] >= window_bound
        first: Violation | None = None
        undecided = ~window_free.all(axis=0) | (path.m == 1)
        sizes = np.diff(anchors)
        for p in self.checked_pairs:
            bit = int(self.pair_bit[p])
            if bit:  # a pen pair: only the pieces and points its filter bit does not exempt
                need_piece = (path.piece_bits & bit) == 0
                need_point = (path.pt_bits & bit) == 0
            elif undecided[p]:
                need_piece = np.repeat(~window_free[:, p], sizes)
                need_point = np.zeros(path.m, bool) if path.m > 1 else np.ones(1, bool)
            else:
                continue
            if need_piece.any() or need_point.any():
                # where even the anchors' spheres overlap (pairs in touch by design, such as the
                # wrist and the flange), spheres between them will not certify: measure directly
                spheres = bool(bit) or bool((budget_anchor[:, p] > 0).any())
                hit = self._certify_pair(p, need_piece, need_point, first.step if first else n, spheres)
                if hit is not None and (first is None or hit.step < first.step):
                    first = hit
        return CertifiedReplay(path.tips, first, self._queries, self._discrepancy)

    def tips_only(self, joints: np.ndarray) -> Replay:
        """Tip positions of every state, no collision check."""
        tips, _ = self.kin.tip(np.asarray(joints, float))
        return Replay(tips, None)

    def _path(self, joints: np.ndarray, pen_down: np.ndarray) -> "_Path":
        """The joint path cut into pieces of path bound <= max_piece_motion, with the forward
        kinematics, bounds and pen filters of every point and piece."""
        n = len(joints)
        dq = np.diff(joints, axis=0)
        seg_bound = self.geometry.path_bound(dq, self.group_pairs).max(axis=1, initial=0.0) if n > 1 else np.zeros(0)
        pieces = np.maximum(1, np.ceil(seg_bound / self.config.max_piece_motion)).astype(int)
        seg = np.repeat(np.arange(n - 1), pieces)  # segment of each piece
        first_piece = np.cumsum(pieces) - pieces
        frac = (np.arange(len(seg)) - first_piece[seg]) / pieces[seg] if n > 1 else np.zeros(0)
        q_pts = np.vstack([joints[seg] + frac[:, None] * dq[seg], joints[-1:]])
        seg_pts = np.append(seg, n - 1)  # segment of each point (its state for frac == 0)
        is_state = np.append(frac == 0, True)
        R, o = self.kin.joint_frames(q_pts)
        piece_dq = dq[seg] / pieces[seg][:, None]
        piece_bound = self.geometry.path_bound(piece_dq, self.group_pairs)  # (m-1, G)
        # how far the pen's points can leave the chord between a piece's ends: a point of group k
        # accelerates by at most 2 * Omega * M_k along a straight joint segment (Omega = sum |dq|,
        # M_k its path bound; derivation in motion_bound.py), so it deviates by at most Omega M_k / 4
        omega = np.abs(piece_dq).sum(axis=1)
        pen_bow = omega * piece_bound[:, self.pen_pair] / 4
        pt_bits, piece_bits = self._filters(R, o, pen_down, seg, frac, pen_bow)
        tips = o[is_state, -1] + np.einsum("nij,j->ni", R[is_state, -1], self.kin.tip_t)
        cum = np.vstack([np.zeros((1, len(self.group_pairs))), np.cumsum(piece_bound, axis=0)])
        return _Path(q_pts, seg_pts, is_state, self.spheres.centres(R, o), piece_bound, cum, pt_bits, piece_bits,
                     tips)

    def _filters(self, R: np.ndarray, o: np.ndarray, pen_down: np.ndarray, seg: np.ndarray, frac: np.ndarray,
                 pen_bow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Filter bits of every point and piece: the pen-canvas pair is off on pen-down states and
        on the motion next to them (the rule), and off / the pen-table pair off wherever the
        separating-axis bound certifies it."""
        tol, margin = self.tol, self.config.support_margin
        from trajectory_lib.simulation import kernels

        zmin = kernels.lowest_height(R, o, self.pen_group, self.pen_vertices)
        lb = np.stack([zmin - self.canvas_top - margin, zmin - margin], axis=1)  # (m, 2): canvas, table
        # on a piece each vertex's height stays above the lower end's minus its bow off the chord
        lb_piece = np.minimum(lb[:-1], lb[1:]) - pen_bow[:, None]
        near_down = pen_down[seg] | pen_down[seg + 1]
        down_pt = np.append(np.where(frac == 0, pen_down[seg], near_down), pen_down[-1])
        pt = np.where(down_pt | (lb[:, 0] >= -tol), CANVAS_OFF, 0) | np.where(lb[:, 1] >= -tol, TABLE_OFF, 0)
        piece = np.where(near_down | (lb_piece[:, 0] >= -tol), CANVAS_OFF, 0) | np.where(lb_piece[:, 1] >= -tol,
                                                                                          TABLE_OFF, 0)
        return pt.astype(np.int8), piece.astype(np.int8)

    def _certify_pair(self, p: int, need_piece: np.ndarray, need_point: np.ndarray, before: int,
                      spheres: bool = True) -> Violation | None:
        """Certify pair ``p`` on the needed pieces and points (steps before ``before``): first by
        its sphere bounds at the pieces' ends, then by exact distances and advancement."""
        path, g = self._path_now, int(self.pair_group[p])
        left, left_points = need_piece, need_point
        if spheres:
            ends = np.zeros(path.m, bool)
            ends[:-1] |= need_piece
            ends[1:] |= need_piece
            ends |= need_point
            idx = np.flatnonzero(ends)
            budget = np.full(path.m, np.nan)
            budget[idx] = self._budget(self.spheres.bounds_at(path.centres, idx, np.array([p]))[:, 0])
            left = need_piece & ~(budget[:-1] + budget[1:] >= path.piece_bound[:, g])  # NaN: not needed
            left_points = need_point & ~(budget >= 0)
            if not left.any() and not left_points.any():
                return None
        # 2. exact, in path order: measure at the first piece (or point) left, certify every
        #    following point whose path bound from there stays within the measured budget, and
        #    measure again at the first one not
        exact: dict[int, float] = {}
        cum = path.cum[:, g]

        def measured(k: int) -> float | Violation:
            if k not in exact:
                got = self._exact(p, path.q_pts[k], k, self._where(k), int(path.seg_pts[k]))
                if isinstance(got, Violation):
                    return got
                exact[k] = got
            return exact[k]

        # in path order, as 2 i for point i left alone and 2 i + 1 for piece i (from point i)
        todo = np.sort(np.concatenate([2 * np.flatnonzero(left_points), 2 * np.flatnonzero(left) + 1])).tolist()
        j = 0
        while j < len(todo):
            i, is_piece = divmod(todo[j], 2)
            if path.seg_pts[i] >= before:
                return None
            d = measured(i)
            if isinstance(d, Violation):
                return d
            if not is_piece:
                j += 1
                continue
            reach = int(np.searchsorted(cum, cum[i] + d, side="right")) - 1  # last point certified from i
            if reach > i:
                j = bisect_left(todo, 2 * reach, j + 1)  # pieces i .. reach-1 are certified
                continue
            far = measured(i + 1)  # not even the next piece: its far end, then two-sided bisection
            if isinstance(far, Violation):
                # the distance is continuous and the start is clear: the contact begins inside
                # the piece, which belongs to the step before the far end
                return self._inside(far, int(path.seg_pts[i]))
            hit = self._bisect(p, path.q_pts[i], path.q_pts[i + 1], int(path.seg_pts[i]), d, far)
            if hit:
                return hit
            j += 1
        return None

    @staticmethod
    def _inside(v: Violation, step: int) -> Violation:
        """``v``, measured at the end of a piece of step ``step``, as a contact between steps."""
        if v.step == step:
            return v
        detail = v.detail.split(": ", 1)[1]
        return Violation(v.reason, step, f"between steps {step} and {step + 1}: {detail} at step {step + 1}")

    def _where(self, k: int) -> str:
        s = int(self._path_now.seg_pts[k])
        return f"step {s}" if self._path_now.is_state[k] else f"between steps {s} and {s + 1}"

    def _budget(self, sphere_bound: np.ndarray) -> np.ndarray:
        """Clearance budget (+ tolerance) from sphere bounds: pybullet sees the hulls + its margin."""
        return sphere_bound - self.config.support_margin + self.tol - self.config.numeric_slack

    def _bisect(self, p: int, qa: np.ndarray, qb: np.ndarray, step: int, budget_a: float,
                budget_b: float) -> Violation | None:
        """Certify pair ``p`` on the straight motion qa -> qb by two-sided bisection: a piece is
        free when its path bound is at most the sum of the budgets at its two ends (no point of it
        can then be closer than the tolerance from both)."""
        where = f"between steps {step} and {step + 1}"
        g = int(self.pair_group[p])
        stack = [(qa, qb, budget_a, budget_b, 0)]
        while stack:
            a, b, ca, cb, depth = stack.pop()
            if self.geometry.path_bound((b - a)[None], self.group_pairs[g:g + 1])[0, 0] <= ca + cb:
                continue
            if depth >= self.config.max_bisections:
                return Violation("uncertified", step, f"{where}: the motion could not be certified collision-free "
                                 f"in {self.config.max_bisections} bisections (a contact within the tolerance)")
            mid = (a + b) / 2
            cm = self._exact(p, mid, -1, where, step)
            if isinstance(cm, Violation):
                return cm
            stack += [(mid, b, cm, cb, depth + 1), (a, mid, ca, cm, depth + 1)]
        return None

    # ------------------------------------------------------------------ pybullet
    def _exact(self, p: int, q: np.ndarray, k: int, where: str, step: int) -> float | Violation:
        """Pybullet's distance of pair ``p`` at configuration q (point k of the path, -1 for one
        in between) as a budget (+ tolerance), or the violation if the pair penetrates."""
        w, cid, cfg = self.world, self.world.client, self.config
        if k < 0 or k != self._current:
            self._queries += 1
            w.pb.resetJointStatesMultiDof(w.body, w.arm, [[float(v)] for v in q], physicsClientId=cid)
            self._current = k
            if k >= 0 and self._path_now.is_state[k]:
                self._tip_check(self._state_tip(k))
        self.exact_queries += 1
        a, other, b = self.pairs[p]
        found = w.pb.getClosestPoints(w.body, other, cfg.exact_within, a, b, physicsClientId=cid)
        d = min((c[8] for c in found), default=cfg.exact_within)
        if d < -self.tol:
            c = min(found, key=lambda c: c[8])
            return self._violation(c, where, step)
        return d + self.tol - cfg.numeric_slack

    def _tip_at(self, k: int) -> None:
        w = self.world
        w.pb.resetJointStatesMultiDof(w.body, w.arm, [[float(v)] for v in self._path_now.q_pts[k]],
                                      physicsClientId=w.client)
        self._current = k
        self._queries += 1
        self._tip_check(self._state_tip(k))

    def _state_tip(self, k: int) -> np.ndarray:
        return self._path_now.tips[int(self._path_now.seg_pts[k])]

    def _distance(self, a: int, other: int, b: int, within: float) -> float:
        found = self.world.pb.getClosestPoints(self.world.body, other, within, a, b, physicsClientId=self.world.client)
        return min((c[8] for c in found), default=within)

    def _sphere_bounds(self, R: np.ndarray, o: np.ndarray) -> np.ndarray:
        return self.spheres.bounds(R, o)

    def _violation(self, c: tuple, where: str, step: int) -> Violation:
        link, other = self.world.contact_names(c)
        reason = "self_collision" if c[2] == self.world.body else "collision"
        return Violation(reason, step, f"{where}: {link} with {other} ({c[8] * 1e3:.2f} mm)")

    def _tip_check(self, tip: np.ndarray) -> None:
        w = self.world
        got = np.asarray(w.pb.getLinkState(w.body, w.tip_link, physicsClientId=w.client)[4])
        err = float(np.abs(got - tip).max())
        if err > TIP_AGREEMENT:
            raise RuntimeError(f"numpy kinematics and pybullet disagree on the {TIP_FRAME} position by {err:.2e} m")
        self._discrepancy = max(self._discrepancy, err)
