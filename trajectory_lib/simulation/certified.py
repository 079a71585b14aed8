"""Certified collision checking with fewer pybullet queries: conservative advancement
(Schwarzer, Saha & Latombe 2005, IEEE T-RO 21(3)) over the joint path.

The exhaustive replay (``world.py``) queries pybullet at each of the 512 states and nothing in
between. This checker certifies every state *and the straight joint-space motion between
states* collision-free in the same mesh geometry, and queries far fewer configurations:

1. The path is cut into pieces whose motion bound (``RobotGeometry.path_bound``) is at most
   ``max_piece_motion``; forward kinematics of every piece end is one vectorised numpy call.
2. A query at a point (``performCollisionDetection`` + ``getContactPoints``, pybullet's own
   filters) gives the clearance of every collision pair: pybullet reports a pair when it is
   closer than ``contact_threshold`` times the smaller angular-motion disc of the two shapes
   (Bullet's relative contact-breaking threshold; tested: an unreported pair is never closer),
   capped at ``clearance_cap``. Each pair is charged to its pair of link groups.
3. Every following point and piece is certified while, for each group pair, the exact
   displacement since the query point (``rigid_displacement``) plus the piece's path bound stays
   within that pair's clearance plus the penetration tolerance: no pair can then have come
   closer than the tolerance. The next query is at the first point that is not certified.
4. A piece that the last query cannot certify is bisected, with a query at each midpoint
   (classic adaptive CA), down to ``max_bisections`` levels; beyond that the motion is
   reported ``uncertified`` (a rejection, never a silent pass).

Pen rules are the exhaustive validator's: the pen may touch the canvas on pen-down states, and on
the motion next to them (lowering onto and lifting off the canvas). The pen against the table
and the canvas is also certified without pybullet where that is exact: the table top and the
canvas top are horizontal faces of boxes, so the height of the pen's lowest mesh vertex above
a top face is a lower bound on its distance to that box (separating axis z), and pybullet's
distance is at most ``support_margin`` below the meshes' (measured 1.0 mm: the collision
margin). Where that bound holds (pen-down on the canvas, pen-up above it), the pair is switched
off in the queries, so the pen's millimetres above the canvas do not force a query per state.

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
from trajectory_lib.simulation.motion_bound import RobotGeometry, relative_poses, rigid_displacement
from trajectory_lib.simulation.world import ALLOWED_SELF_PAIRS, NEVER_COLLIDING_PAIRS, PybulletWorld, Replay

CANVAS_OFF, TABLE_OFF = 1, 2  # filter bits: the pen-canvas / pen-table pair is off in a query
TIP_AGREEMENT = 1e-6  # m, numpy FK vs pybullet at queried states


@dataclass(frozen=True)
class CertifiedConfig:
    contact_threshold: float = 1.0  # pybullet contactBreakingThreshold while querying (x the shape's disc)
    clearance_cap: float = 0.10  # m, the most clearance one query is trusted with
    max_piece_motion: float = 0.01  # m, path bound of one piece
    support_margin: float = 0.002  # m, pybullet's distance >= the meshes' minus this (measured 1.0 mm)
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
        pb.setPhysicsEngineParameter(contactBreakingThreshold=config.contact_threshold, physicsClientId=cid)
        geo = self.geometry = RobotGeometry.from_world(world)
        n_links = pb.getNumJoints(body, physicsClientId=cid)
        parent = {j: pb.getJointInfo(body, j, physicsClientId=cid)[16] for j in range(n_links)}
        off = {frozenset((world.link_index[a], world.link_index[b])) for a, b in ALLOWED_SELF_PAIRS + NEVER_COLLIDING_PAIRS}
        shaped = sorted(geo.disc)
        # (key of a contact point, group pair, threshold, filter bit that switches it off)
        pairs: list[tuple[tuple[int, int, int], tuple[int, int], float, int]] = []
        for a, b in itertools.combinations(shaped, 2):
            if frozenset((a, b)) in off or parent.get(b) == a or parent.get(a) == b:
                continue
            g = tuple(sorted((geo.group[a], geo.group[b])))
            thr = config.contact_threshold * min(geo.disc[a], geo.disc[b])
            pairs += [((a, body, b), g, thr, 0), ((b, body, a), g, thr, 0)]
        self.static_disc = _box_discs(world)
        for link in shaped:
            for other, name in world.bodies.items():
                if other == world.table and link == -1:
                    continue  # the base stands on the table (filtered in the world)
                bit = (CANVAS_OFF if other == world.canvas else TABLE_OFF if other == world.table else 0) \
                    if link == world.pen_link else 0
                thr = config.contact_threshold * min(geo.disc[link], self.static_disc[other])
                pairs.append(((link, other, -1), (-1, geo.group[link]), thr, bit))
        self.group_pairs = np.array(sorted({g for _, g, _, _ in pairs}), dtype=int).reshape(-1, 2)
        index = {tuple(g): i for i, g in enumerate(self.group_pairs.tolist())}
        self.pair_group = {key: index[g] for key, g, _, _ in pairs}
        self.rho_pairs = geo.rho[np.maximum(self.group_pairs[:, 1], 0)] * (self.group_pairs[:, 1] >= 0)
        # clearance of the pairs a query does not report, per filter state
        self.base_budget = np.full((4, len(self.group_pairs)), config.clearance_cap)
        for filt in range(4):
            for key, g, thr, bit in pairs:
                if not bit & filt:
                    i = index[g]
                    self.base_budget[filt, i] = min(self.base_budget[filt, i], thr)
        self.base_budget += self.tol
        pen_group = geo.group[world.pen_link]
        self.pen_vertices = geo.vertices_local[world.pen_link]
        self.pen_group = pen_group
        self.pen_pair = index[(-1, pen_group)]
        self.canvas_top = float(world.scene.canvas.center_xyz[2])
        self._filter = 0
        self._queries = 0

    # ------------------------------------------------------------------ the path
    def check(self, joints: np.ndarray, pen_down: np.ndarray) -> CertifiedReplay:
        cfg, tol = self.config, self.tol
        joints = np.asarray(joints, float)
        pen_down = np.asarray(pen_down, bool)
        n = len(joints)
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

        self._queries, discrepancy = 0, 0.0
        i, contacts = 0, None
        while True:
            if contacts is None:
                contacts = self._query(q_pts[i], int(pt_bits[i]))
            hit = self._penetration(contacts, i, seg_pts, is_state)
            if hit:
                return CertifiedReplay(tips, hit, self._queries, discrepancy)
            if is_state[i]:
                discrepancy = max(discrepancy, self._tip_check(tips[seg_pts[i]]))
            if i == m - 1:
                return CertifiedReplay(tips, None, self._queries, discrepancy)
            budget = self._budget(contacts, int(pt_bits[i]))
            t = self._advance(i, budget, int(pt_bits[i]), R_rel, p_rel, piece_bound, pt_bits, piece_bits)
            contacts = None
            if t == i:  # not even the next piece: query its far end, then bisect it two-sided
                contacts = self._query(q_pts[i + 1], int(pt_bits[i + 1]))
                hit = self._penetration(contacts, i + 1, seg_pts, is_state)
                if hit:
                    return CertifiedReplay(tips, hit, self._queries, discrepancy)
                bits = int(piece_bits[i])
                # an end's clearances serve if its query switched off no pair the piece needs on
                far = self._budget(contacts, int(pt_bits[i + 1]))
                hit = self._bisect(q_pts[i], q_pts[i + 1], bits, int(seg[i]),
                                   budget if (bits & pt_bits[i]) == pt_bits[i] else None,
                                   far if (bits & pt_bits[i + 1]) == pt_bits[i + 1] else None)
                if hit:
                    return CertifiedReplay(tips, hit, self._queries, discrepancy)
                t = i + 1  # the query at i + 1 is already made (``contacts``)
            i = t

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
            moved = rigid_displacement(R_rel[start:end], p_rel[start:end], R_rel[i], p_rel[i], self.rho_pairs)
            ok = ((moved + piece_bound[start:end] <= budget).all(axis=1)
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
            contacts = self._query(q, bits)
            hit = self._first_penetration(contacts)
            return self._violation(hit, where, step) if hit is not None else self._budget(contacts, bits)

        ends = [budget_a if budget_a is not None else clearance(qa), budget_b if budget_b is not None else clearance(qb)]
        for e in ends:
            if isinstance(e, Violation):
                return e
        stack = [(qa, qb, ends[0], ends[1], 0)]
        while stack:
            a, b, ca, cb, depth = stack.pop()
            if (self.geometry.path_bound((b - a)[None], self.group_pairs)[0] <= ca + cb).all():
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

    # ------------------------------------------------------------------ pybullet
    def _query(self, q: np.ndarray, bits: int) -> tuple:
        w, pb, cid = self.world, self.world.pb, self.world.client
        if bits != self._filter:
            pb.setCollisionFilterPair(w.body, w.canvas, w.pen_link, -1, 0 if bits & CANVAS_OFF else 1, physicsClientId=cid)
            pb.setCollisionFilterPair(w.body, w.table, w.pen_link, -1, 0 if bits & TABLE_OFF else 1, physicsClientId=cid)
            self._filter = bits
        self._queries += 1
        pb.resetJointStatesMultiDof(w.body, w.arm, [[float(v)] for v in q], physicsClientId=cid)
        pb.performCollisionDetection(physicsClientId=cid)
        return pb.getContactPoints(bodyA=w.body, physicsClientId=cid)

    def reset_filters(self) -> None:
        """Leave the world with every pair on (as the exhaustive replay expects it)."""
        if self._filter:
            self._query(np.zeros(7), 0)

    def _budget(self, contacts: tuple, bits: int) -> np.ndarray:
        budget = self.base_budget[bits].copy()
        pair_group, tol = self.pair_group, self.tol
        for c in contacts:
            g = pair_group.get((c[3], c[2], c[4]))
            if g is not None and c[8] + tol < budget[g]:
                budget[g] = c[8] + tol
        return budget

    def _first_penetration(self, contacts: tuple) -> tuple | None:
        bad = [c for c in contacts if c[8] < -self.tol]
        return min(bad, key=lambda c: c[8]) if bad else None

    def _penetration(self, contacts: tuple, i: int, seg_pts: np.ndarray, is_state: np.ndarray) -> Violation | None:
        c = self._first_penetration(contacts)
        if c is None:
            return None
        s = int(seg_pts[i])
        return self._violation(c, f"step {s}" if is_state[i] else f"between steps {s} and {s + 1}", s)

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


def _box_discs(world: PybulletWorld) -> dict[int, float]:
    """Bullet's angular-motion disc of each static box (half its diagonal: boxes are centred on
    their body frame), from the scene's dimensions."""
    tx, ty = world.scene.table_size
    half = {"table": np.array([tx / 2, ty / 2, 0.025])} | {name: h for _, h, _, name in world.scene.boxes()}
    return {body: float(np.linalg.norm(half[name])) for body, name in world.bodies.items()}
