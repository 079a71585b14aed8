"""Certified collision checking: conservative advancement (Schwarzer, Saha & Latombe 2005,
IEEE T-RO 21(3)) over the joint path.

The exhaustive replay (``world.py``) queries pybullet at each of the 512 states and nothing in
between. This checker certifies every state *and the straight joint-space motion between
states* collision-free in the same mesh geometry, and measures far fewer configurations (115
per drawing on quickdraw-large, benchmarks/validator_benchmark.py). It is not faster: the
numpy bookkeeping of a measured point (~100 us) costs more than the pybullet contact queries it
saves (~20 us a state), so it took 1.69x the exhaustive check's time. Its value is the guarantee
between states. How it works:

1. The path is cut into pieces whose motion bound (``RobotGeometry.path_bound``) is at most
   ``max_piece_motion``; forward kinematics of every piece end is one vectorised numpy call.
2. A query at a point gives a lower bound on the clearance of every collision pair (the pairs
   pybullet checks: its filters, the allowed and never-colliding lists): numpy bounds each pair by
   the gap between spheres that cover the two convex hulls (``sphere_cover.py``), and pybullet's
   ``getClosestPoints`` measures, exactly, the pairs whose bound is under ``exact_below``. The
   contact query of the exhaustive check cannot serve: pybullet reports positive distances
   only for some pairs, some of the time (measured: a pair 11 mm apart unreported). Clearances
   are capped at ``clearance_cap`` and each pair is charged to its pair of link groups.
3. Every following point and piece is certified while, for each pair, the exact rigid
   displacement of its moving mesh since the measured point (relative pose of its two link
   groups, the mesh's own reach) plus the piece's path bound stays within the pair's clearance
   plus the penetration tolerance: no pair can then have come closer than the tolerance. The
   next measurement is at the first point that is not certified.
4. A piece that the last measurement cannot certify is measured at its far end and bisected
   two-sided (a piece is free when its path bound is at most the sum of its ends' clearances),
   down to ``max_bisections`` levels; beyond that the motion is reported ``uncertified`` (a
   rejection, never a silent pass).

Pen rules are the exhaustive validator's: the pen may touch the canvas on pen-down states, and on
the motion next to them (lowering onto and lifting off the canvas). As on pen-down states in the
exhaustive check, how deep is not bounded there by this check (the pen-down tip error is). The pen against the table
and the canvas is also certified without pybullet where that is exact: the table top and the
canvas top are horizontal faces of boxes, so the height of the pen's lowest mesh vertex above
a top face is a lower bound on its distance to that box (separating axis z), and pybullet's
distance is at most ``support_margin`` below the meshes' (measured: 1.0 mm for a hull against a
box, 2.0 mm for two hulls, Bullet's 1 mm margin around each convex hull; 2.5 mm leaves room).
Along a piece the bound drops by at most the pen's bow off the chord (motion_bound.py).
Where it holds (pen-down on the canvas, pen-up above it), the pair is left out of the
measurements, so the pen's millimetres above the canvas do not force a measurement per state.

Pen-tip positions come from the numpy kinematics for every state and are cross-checked against
pybullet's at every queried state (``max_tip_discrepancy``; a mismatch above 1 um raises).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from trajectory_lib.robot.kinematics import BatchKinematics
from trajectory_lib.robot.panda import TIP_FRAME
from trajectory_lib.simulation.checks import Violation
from trajectory_lib.simulation.motion_bound import RobotGeometry, relative_poses, rigid_motion
from trajectory_lib.simulation.sphere_cover import PairSphereBounds
from trajectory_lib.simulation.world import ALLOWED_SELF_PAIRS, NEVER_COLLIDING_PAIRS, PybulletWorld, Replay

CANVAS_OFF, TABLE_OFF = 1, 2  # filter bits: the pen-canvas / pen-table pair is left out of a query
ALWAYS_CLEAR = 4  # a pair in one rigid group, clear once, clear always
TIP_AGREEMENT = 1e-6  # m, numpy FK vs pybullet at queried states


@dataclass(frozen=True)
class CertifiedConfig:
    clearance_cap: float = 0.10  # m, the most clearance one query is trusted with
    exact_below: float = 0.03  # m, pairs whose sphere bound is under this are measured by pybullet
    spheres_per_link: int = 4  # slabs of each hull's sphere cover (the pen: 2x)
    max_piece_motion: float = 0.02  # m, path bound of one piece
    support_margin: float = 0.0025  # m, pybullet's distance >= the meshes' minus this (measured <= 2.0 mm)
    numeric_slack: float = 1e-6  # m, numpy vs pybullet kinematics (3e-7 measured) and rounding
    max_bisections: int = 12  # levels of bisection of one piece before "uncertified"
    window: int = 16  # points examined first per advancement step (then 2x, 4x, ...)


@dataclass(frozen=True)
class CertifiedReplay(Replay):
    queries: int = 0  # pybullet collision queries made
    max_tip_discrepancy: float = 0.0  # m, numpy FK vs pybullet tip at the queried states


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
        # per pair, the reach of the moving side's own mesh from its group origin (+ Bullet margin)
        def moving(a: int, b: int) -> int:
            return a if b < 0 or geo.group[a] >= geo.group[b] else b

        self.rho_pair = np.array([0.0 if geo.group[moving(a, b)] < 0 else
                                  float(np.linalg.norm(geo.vertices_local[moving(a, b)], axis=1).max()) + geo.margin
                                  for a, _, b in self.pairs])
        self.spheres = PairSphereBounds(world, geo, self.pairs, config.spheres_per_link)
        # pairs within one rigid group keep their distance: measured once, left out if clear
        world.set_joints(np.zeros(7))
        self.pair_bit = np.where([g[0] == g[1] and self._distance(*key, 1.0) >= 0 for key, g, _ in pairs],
                                 ALWAYS_CLEAR, self.pair_bit)
        pen_group = geo.group[world.pen_link]
        self.pen_vertices = geo.vertices_local[world.pen_link]
        self.pen_group = pen_group
        self.pen_pair = index[(-1, pen_group)]
        self.canvas_top = float(world.scene.canvas.center_xyz[2])
        self._queries, self._discrepancy = 0, 0.0
        self.exact_queries = 0  # getClosestPoints calls of the last check

    # ------------------------------------------------------------------ the path
    def check(self, joints: np.ndarray, pen_down: np.ndarray) -> CertifiedReplay:
        cfg = self.config
        joints = np.asarray(joints, float)
        pen_down = np.asarray(pen_down, bool)
        n = len(joints)
        if n == 0:
            return CertifiedReplay(np.zeros((0, 3)), None, 0, 0.0)
        dq = np.diff(joints, axis=0)
        seg_bound = self.geometry.path_bound(dq, self.group_pairs).max(axis=1, initial=0.0) if n > 1 else np.zeros(0)
        pieces = np.maximum(1, np.ceil(seg_bound / cfg.max_piece_motion)).astype(int)
        seg = np.repeat(np.arange(n - 1), pieces)  # segment of each piece
        frac = np.concatenate([np.arange(k) / k for k in pieces]) if n > 1 else np.zeros(0)
        q_pts = np.vstack([joints[seg] + frac[:, None] * dq[seg], joints[-1:]])
        seg_pts = np.append(seg, n - 1)  # segment of each point (its state for frac == 0)
        is_state = np.append(frac == 0, True)
        m = len(q_pts)
        R, o = self.kin.joint_frames(q_pts)
        R_rel, p_rel = relative_poses(R, o, self.group_pairs)
        piece_bound = self.geometry.path_bound(dq[seg] / pieces[seg][:, None], self.group_pairs)  # (m-1, G)
        # how far the pen's points can leave the chord between a piece's ends: a point of group k
        # accelerates by at most 2 * Omega * M_k along a straight joint segment (Omega = sum |dq|,
        # M_k its path bound; derivation in motion_bound.py), so it deviates by at most Omega M_k / 4
        omega = np.abs(dq[seg] / pieces[seg][:, None]).sum(axis=1)
        pen_bow = omega * piece_bound[:, self.pen_pair] / 4
        pt_bits, piece_bits = self._filters(R, o, pen_down, seg, frac, pen_bow)
        tips = o[is_state, -1] + np.einsum("nij,j->ni", R[is_state, -1], self.kin.tip_t)

        self._queries, self._discrepancy, self.exact_queries = 0, 0.0, 0

        def measure(k: int) -> np.ndarray | Violation:
            s = int(seg_pts[k])
            where = f"step {s}" if is_state[k] else f"between steps {s} and {s + 1}"
            return self._measure(q_pts[k], R[k], o[k], int(pt_bits[k]), tips[s] if is_state[k] else None, where, s)

        i, budget = 0, measure(0)
        while True:
            if isinstance(budget, Violation):
                return CertifiedReplay(tips, budget, self._queries, self._discrepancy)
            if i == m - 1:
                return CertifiedReplay(tips, None, self._queries, self._discrepancy)
            t = self._advance(i, budget, int(pt_bits[i]), R_rel, p_rel, piece_bound, pt_bits, piece_bits)
            if t > i:
                i, budget = t, measure(t)
                continue
            # not even the next piece: measure its far end, then bisect it two-sided
            far = measure(i + 1)
            if isinstance(far, Violation):
                return CertifiedReplay(tips, far, self._queries, self._discrepancy)
            bits = int(piece_bits[i])
            # an end's clearances serve if its query left out no pair the piece needs
            hit = self._bisect(q_pts[i], q_pts[i + 1], bits, int(seg[i]),
                               budget if (bits & pt_bits[i]) == pt_bits[i] else None,
                               far if (bits & pt_bits[i + 1]) == pt_bits[i + 1] else None)
            if hit:
                return CertifiedReplay(tips, hit, self._queries, self._discrepancy)
            i, budget = i + 1, far

    def tips_only(self, joints: np.ndarray) -> Replay:
        """Tip positions of every state, no collision check."""
        tips, _ = self.kin.tip(np.asarray(joints, float))
        return Replay(tips, None)

    def _filters(self, R: np.ndarray, o: np.ndarray, pen_down: np.ndarray, seg: np.ndarray, frac: np.ndarray,
                 pen_bow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Filter bits of every point and piece: the pen-canvas pair is off on pen-down states and
        on the motion next to them (the rule), and off / the pen-table pair off wherever the
        separating-axis bound certifies it."""
        tol, margin = self.tol, self.config.support_margin
        z = o[:, self.pen_group, 2, None] + np.einsum("nj,vj->nv", R[:, self.pen_group, 2, :], self.pen_vertices)
        zmin = z.min(axis=1)
        lb = np.stack([zmin - self.canvas_top - margin, zmin - margin], axis=1)  # (m, 2): canvas, table
        # on a piece each vertex's height stays above the lower end's minus its bow off the chord
        lb_piece = np.minimum(lb[:-1], lb[1:]) - pen_bow[:, None]
        near_down = pen_down[seg] | pen_down[seg + 1]
        down_pt = np.append(np.where(frac == 0, pen_down[seg], near_down), pen_down[-1])
        pt = np.where(down_pt | (lb[:, 0] >= -tol), CANVAS_OFF, 0) | np.where(lb[:, 1] >= -tol, TABLE_OFF, 0)
        piece = np.where(near_down | (lb_piece[:, 0] >= -tol), CANVAS_OFF, 0) | np.where(lb_piece[:, 1] >= -tol,
                                                                                          TABLE_OFF, 0)
        return pt.astype(np.int8), piece.astype(np.int8)

    def _advance(self, i: int, budget: np.ndarray, bits: int, R_rel: np.ndarray, p_rel: np.ndarray,
                 piece_bound: np.ndarray, pt_bits: np.ndarray, piece_bits: np.ndarray) -> int:
        """The last point certified by the query at point i (i itself if not even the next)."""
        last, window = len(R_rel) - 1, self.config.window
        start = i
        while True:  # windows of growing size until one is not wholly certified
            end = min(start + window, last)
            # exact rigid motion of each pair's moving mesh since point i, plus the piece's path bound
            dp, dR = rigid_motion(R_rel[start:end], p_rel[start:end], R_rel[i], p_rel[i])
            g = self.pair_group
            moved = dp[:, g] + dR[:, g] * self.rho_pair + piece_bound[start:end][:, g]
            ok = ((moved <= budget).all(axis=1)
                  & ((piece_bits[start:end] & bits) == bits) & ((pt_bits[start + 1:end + 1] & bits) == bits))
            if not ok.all():
                return start + int(np.argmin(ok))
            if end == last:
                return last
            start, window = end, 2 * window

    def _bisect(self, qa: np.ndarray, qb: np.ndarray, bits: int, step: int, budget_a: np.ndarray | None,
                budget_b: np.ndarray | None) -> Violation | None:
        """Certify the straight motion qa -> qb by two-sided bisection: a piece is free when, for
        every group pair, its path bound is at most the sum of the clearances (plus tolerance) at
        its two ends (no point of it can then be closer than the tolerance from both)."""
        where = f"between steps {step} and {step + 1}"

        def clearance(q: np.ndarray) -> np.ndarray | Violation:
            R, o = self.kin.joint_frames(q[None])
            return self._measure(q, R[0], o[0], bits, None, where, step)

        ends = [budget_a if budget_a is not None else clearance(qa), budget_b if budget_b is not None else clearance(qb)]
        for e in ends:
            if isinstance(e, Violation):
                return e
        stack = [(qa, qb, ends[0], ends[1], 0)]
        while stack:
            a, b, ca, cb, depth = stack.pop()
            if (self.geometry.path_bound((b - a)[None], self.group_pairs)[0][self.pair_group] <= ca + cb).all():
                continue
            if depth >= self.config.max_bisections:
                return Violation("uncertified", step, f"{where}: the motion could not be certified collision-free "
                                 f"in {self.config.max_bisections} bisections (a contact within the tolerance)")
            mid = (a + b) / 2
            cm = clearance(mid)
            if isinstance(cm, Violation):
                return cm
            stack += [(mid, b, cm, cb, depth + 1), (a, mid, ca, cm, depth + 1)]
        return None

    # ------------------------------------------------------------------ clearances
    def _measure(self, q: np.ndarray, R: np.ndarray, o: np.ndarray, bits: int, tip: np.ndarray | None, where: str,
                 step: int) -> np.ndarray | Violation:
        """Clearance budget (+ tolerance) per pair at q (group frames R (7, 3, 3), o (7, 3)),
        leaving out the pen pairs in ``bits``; or the violation if a pair penetrates. Checks
        pybullet's tip against ``tip`` (the numpy kinematics') when given."""
        w, pb, cid, cfg = self.world, self.world.pb, self.world.client, self.config
        self._queries += 1
        pb.resetJointStatesMultiDof(w.body, w.arm, [[float(v)] for v in q], physicsClientId=cid)
        if tip is not None:
            self._discrepancy = max(self._discrepancy, self._tip_check(tip))
        clearance = self._sphere_bounds(R, o) - cfg.support_margin  # pybullet sees the hulls + margin
        enabled = (self.pair_bit & (bits | ALWAYS_CLEAR)) == 0
        for p in np.nonzero(enabled & (clearance < cfg.exact_below))[0].tolist():
            self.exact_queries += 1
            a, other, b = self.pairs[p]
            found = pb.getClosestPoints(w.body, other, cfg.exact_below, a, b, physicsClientId=cid)
            if not found:  # nothing closer than exact_below
                clearance[p] = cfg.exact_below
                continue
            c = min(found, key=lambda c: c[8])
            if c[8] < -self.tol:
                return self._violation(c, where, step)
            clearance[p] = c[8]
        return np.where(enabled, np.minimum(clearance, cfg.clearance_cap) + self.tol - cfg.numeric_slack, np.inf)

    def _distance(self, a: int, other: int, b: int, within: float) -> float:
        found = self.world.pb.getClosestPoints(self.world.body, other, within, a, b, physicsClientId=self.world.client)
        return min((c[8] for c in found), default=within)

    def _sphere_bounds(self, R: np.ndarray, o: np.ndarray) -> np.ndarray:
        return self.spheres.bounds(R, o)

    def _violation(self, c: tuple, where: str, step: int) -> Violation:
        link, other = self.world.contact_names(c)
        reason = "self_collision" if c[2] == self.world.body else "collision"
        return Violation(reason, step, f"{where}: {link} with {other} ({c[8] * 1e3:.2f} mm)")

    def _tip_check(self, tip: np.ndarray) -> float:
        w = self.world
        got = np.asarray(w.pb.getLinkState(w.body, w.tip_link, physicsClientId=w.client)[4])
        err = float(np.abs(got - tip).max())
        if err > TIP_AGREEMENT:
            raise RuntimeError(f"numpy kinematics and pybullet disagree on the {TIP_FRAME} position by {err:.2e} m")
        return err
