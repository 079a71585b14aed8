"""Canvas waypoints -> 512-step joint trajectories, for a batch of drawings at once (SPEC 3).

For a batch, every IK problem of one kind is solved for all drawings in one compiled call
(robot.solve_ik): stroke starts from a seed pose over the canvas, hover points from the
starts, then every stroke as a warm-started chain (robot.solve_ik_chains).
Transits are straight joint segments where the planner's collision model allows, else OMPL
(planning.py). The result is resampled segment-aware (resample.py).

A drawing that cannot be made is *rejected* with a reason, never raised:
``ik_failed``, ``too_many_strokes``, ``transit_planning_failed``, ``joint_step_budget``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from trajectory_lib.sketches.canvas import WaypointSet
from trajectory_lib.core.config import PenConfig
from trajectory_lib.planning.transits import PlanningConfig, PlanningError, TransitPlanner
from trajectory_lib.planning.resample import (N_MAX, ResampleError, allocate, largest_remainder, sample_path,
                                              sample_stroke, vertical_fractions)
from trajectory_lib.robot.panda import Q_READY, PandaModel
from trajectory_lib.robot.kinematics import BatchKinematics, IKSettings, solve_ik, solve_ik_chains
from trajectory_lib.planning.scene import SceneConfig, SphereCollisionModel


@dataclass(frozen=True)
class TrajectoryConfig:
    ik: IKSettings = field(default_factory=IKSettings)
    planning: PlanningConfig = field(default_factory=PlanningConfig)
    n_max: int = N_MAX
    max_joint_step: float = 0.25  # rad; the validator's bound between consecutive steps
    step_margin: float = 0.7  # transits are sampled to stay under margin * bound
    transit_metres_per_rad: float = 0.30  # weight of transit length (rad) vs pen-down length (m); RunConfig.planning
    # height (m) above the surface down to which the pen's descent and rise get steps by length
    # (resample.py); None: the whole lift height in one step
    vertical_floor: float | None = None
    chain_iterations: int = 30  # IK iterations per stroke sample (warm-started)


@dataclass
class PlannedDrawing:
    joints: np.ndarray  # (n_max, 7) rad
    pen: np.ndarray  # (n_max,) bool, True = pen down
    stroke: np.ndarray  # (n_max,) int16, -1 on pen-up steps
    target: np.ndarray  # (n_max, 3) commanded tip on pen-down steps, NaN elsewhere
    transit_methods: list[int]
    polylines: list[np.ndarray]  # commanded (densified) stroke polylines, world frame
    vertices_dropped: int = 0  # stroke vertices not among the samples (more vertices than samples)


@dataclass
class _Drawing:
    """One drawing's state between the stages of TrajectoryBuilder.build."""
    index: int  # in the waypoint set
    strokes: list[tuple[np.ndarray, np.ndarray]]  # per stroke: dense points (m, 3), vertex mask (m,)
    q_start: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))  # (S, 7) pen-down at stroke starts
    q_hover: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))  # (S, 7) lift height above them
    q_lift_estimate: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))  # (S, 7) provisional lifts
    # samples per stroke (S,), transit interior (S + 1,), approach and retreat (S, 2)
    alloc: tuple[np.ndarray, np.ndarray, np.ndarray] = (np.zeros(0, int), np.zeros(0, int), np.zeros((0, 2), int))


@dataclass(frozen=True)
class Rejection:
    index: int  # drawing index in the waypoint set
    reason: str
    detail: str


class TrajectoryBuilder:
    """Per-worker scratch: the robot, kinematics, collision model and planner for one scene."""

    def __init__(self, robot: PandaModel, scene: SceneConfig, pen: PenConfig, config: TrajectoryConfig):
        self.robot, self.scene, self.pen, self.config = robot, scene, pen, config
        self.kin = BatchKinematics(robot)
        self.collision = SphereCollisionModel(robot, scene)
        self.planner = TransitPlanner(self.collision, config.planning)
        c = scene.canvas
        above_centre = np.array([[c.center_xyz[0], c.center_xyz[1], c.center_xyz[2] + pen.lift_height]])
        q, ok, _ = solve_ik(self.kin, above_centre, Q_READY[None], config.ik, max_iterations=500)
        # If even the canvas centre is out of reach the seed stays the ready pose, and the
        # stroke IK below rejects every drawing with ik_failed.
        self.q_seed = q[0] if ok[0] else Q_READY.copy()

    # ------------------------------------------------------------------ helpers
    def _ik(self, targets: np.ndarray, q0: np.ndarray, iterations: int | None = None):
        if len(targets) == 0:
            return np.zeros((0, 7)), np.zeros(0, bool), np.zeros(0)
        return solve_ik(self.kin, targets, q0, self.config.ik, max_iterations=iterations)

    def _min_interior(self, length: np.ndarray | float) -> np.ndarray:
        step = self.config.step_margin * self.config.max_joint_step
        return np.maximum(0, np.ceil(np.asarray(length) / step).astype(int) - 1)

    # ------------------------------------------------------------------ main entry
    def build(self, ws: WaypointSet, indices: list[int]) -> tuple[dict[int, PlannedDrawing], list[Rejection]]:
        """Plan drawings ``indices`` of ``ws`` together; every one is planned or rejected."""
        rejections: list[Rejection] = []
        drawings = self._split_strokes(ws, indices, rejections)
        drawings = self._key_poses(drawings, rejections)
        drawings = self._allocate(drawings, rejections)
        planned = self._plan(drawings, rejections)
        return planned, sorted(rejections, key=lambda r: r.index)

    # ------------------------------------------------------------------ stages of build
    def _split_strokes(self, ws: WaypointSet, indices: list[int], rejections: list[Rejection]) -> list[_Drawing]:
        """Strokes of each drawing; no strokes, or more than 512 steps can hold: too_many_strokes."""
        out = []
        for i in indices:
            w = ws.drawing(i)
            n_strokes = int(w.stroke.max()) + 1 if (w.stroke >= 0).any() else 0
            strokes = [(w.points[w.stroke == k], w.vertex[w.stroke == k]) for k in range(n_strokes)]
            if n_strokes == 0:
                rejections.append(Rejection(i, "too_many_strokes", "drawing has no strokes"))
            elif 2 + 4 * n_strokes > self.config.n_max:
                rejections.append(Rejection(i, "too_many_strokes",
                                            f"{n_strokes} strokes need > {self.config.n_max} steps"))
            else:
                out.append(_Drawing(i, strokes))
        return out

    def _key_poses(self, drawings: list[_Drawing], rejections: list[Rejection]) -> list[_Drawing]:
        """Stroke starts (from the seed), hovers, and provisional ends and lifts, all strokes of
        the batch in one IK call each; a failed start or hover: ik_failed."""
        lift = np.array([0.0, 0.0, self.pen.lift_height])
        starts = np.array([s[0][0] for d in drawings for s in d.strokes]).reshape(-1, 3)
        ends = np.array([s[0][-1] for d in drawings for s in d.strokes]).reshape(-1, 3)
        q_s, ok_s, _ = self._ik(starts, np.repeat(self.q_seed[None], len(starts), 0), 500)
        q_h, ok_h, _ = self._ik(starts + lift, q_s)
        q_e, ok_e, _ = self._ik(ends, q_s, 500)
        q_l, ok_l, _ = self._ik(ends + lift, q_e)
        # The provisional end and lift poses only estimate transit lengths (the real ones come from
        # the chain along the stroke): where they fail, estimate from the hover pose instead.
        q_l = np.where((ok_e & ok_l)[:, None], q_l, q_h)
        out, a = [], 0
        for d in drawings:
            S = len(d.strokes)
            bad = np.nonzero(~(ok_s[a:a + S] & ok_h[a:a + S]))[0]
            if len(bad):
                k = int(bad[0])
                which = "start" if not ok_s[a + k] else "hover"
                rejections.append(Rejection(d.index, "ik_failed", f"stroke {k} {which}: "
                                            f"no solution within {self.config.ik.tolerance * 1e3:g} mm"))
            else:
                d.q_start, d.q_hover, d.q_lift_estimate = q_s[a:a + S], q_h[a:a + S], q_l[a:a + S]
                out.append(d)
            a += S
        return out

    def _allocate(self, drawings: list[_Drawing], rejections: list[Rejection]) -> list[_Drawing]:
        """Provisional samples per stroke and transit from straight-transit estimates."""
        out = []
        for d in drawings:
            lengths = self._transit_lengths(d.q_hover, d.q_lift_estimate)
            try:
                d.alloc = self._allocation(d, lengths, self._min_interior(lengths))
                out.append(d)
            except ResampleError as exc:
                rejections.append(Rejection(d.index, "too_many_strokes", str(exc)))
        return out

    def _plan(self, drawings: list[_Drawing], rejections: list[Rejection]) -> dict[int, PlannedDrawing]:
        """IK chains along the strokes, lifts, transits and assembly; a drawing whose real
        transits need more steps than allocated is re-allocated and planned once more."""
        planned: dict[int, PlannedDrawing] = {}
        live = drawings
        for attempt in range(2):
            # stroke samples, IK along every stroke as warm-started chains in lock-step; then the
            # lifts and straight-transit checks for the whole batch at once; then per drawing the
            # transits (OMPL where straight fails) and assembly.
            chains = self._stroke_chains(live)
            lifts = self._lifts(live, chains)
            redo = []
            for d in live:
                result = self._assemble(d, chains[d.index], *lifts[d.index])
                if isinstance(result, _TransitsTooLong):
                    if attempt == 0:  # re-allocate from the real transit lengths, once
                        try:
                            d.alloc = self._allocation(d, result.lengths, self._min_interior(result.lengths) + 1)
                            redo.append(d)
                            continue
                        except ResampleError:
                            pass
                    rejections.append(Rejection(d.index, "joint_step_budget",
                                                "the transits need more of the 512 steps than are left"))
                elif isinstance(result, Rejection):
                    rejections.append(result)
                else:
                    planned[d.index] = result
            if not redo:
                break
            live = redo
        return planned

    def _allocation(self, d: _Drawing, transit_lengths: np.ndarray, min_interior: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cfg = self.config
        floor = cfg.vertical_floor
        return allocate(np.array([_polyline_length(p) for p, _ in d.strokes]), transit_lengths, min_interior,
                        cfg.n_max, cfg.transit_metres_per_rad,
                        None if floor is None else self.pen.lift_height - floor)

    def _vertical(self, q_surface: np.ndarray, q_lifted: np.ndarray, n: int, descending: bool) -> np.ndarray:
        """The n samples of a vertical move, (n, 7) (resample.vertical_fractions)."""
        if n == 0:  # always so without a vertical floor (allocate gives none)
            return np.zeros((0, 7))
        f = vertical_fractions(n, self.pen.lift_height, self.config.vertical_floor, descending)
        return q_surface + f[:, None] * (q_lifted - q_surface)

    def _transit_lengths(self, q_h: np.ndarray, q_l: np.ndarray) -> np.ndarray:
        starts, goals = transit_ends(q_h, q_l)
        return np.linalg.norm(goals - starts, axis=1)

    def _stroke_chains(self, live: list[_Drawing]) -> dict[int, list[tuple[np.ndarray, np.ndarray, bool]]]:
        """Per drawing and stroke: (tip samples, joint chain, converged)."""
        samples, q0 = [], []
        for d in live:
            for k, (dense, vertex) in enumerate(d.strokes):
                samples.append(sample_stroke(dense[vertex], int(d.alloc[0][k])))
                q0.append(d.q_start[k])
        n = np.array([len(s) for s in samples], int)
        C, L = len(samples), int(n.max(initial=0))
        T = np.zeros((C, L, 3))  # padded (chain, sample): one compiled call for every chain
        for c, smp in enumerate(samples):
            T[c, :len(smp)] = smp
        Qp, ok = solve_ik_chains(self.kin, T, n, np.array(q0).reshape(-1, 7), self.config.ik,
                                 self.config.chain_iterations)
        Q = [Qp[c, :n[c]] for c in range(C)]
        out: dict[int, list] = {}
        c = 0
        for d in live:
            out[d.index] = []
            for _ in d.strokes:
                out[d.index].append((samples[c], Q[c], bool(ok[c])))
                c += 1
        return out

    def _lifts(self, live: list[_Drawing], chains: dict[int, list]
               ) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per drawing: lift poses over the chain ends (S, 7), their convergence (S,), and for
        each of its S + 1 transits whether the straight segment is clear (planner.straight_ok)."""
        lift = np.array([0.0, 0.0, self.pen.lift_height])
        chain_end = np.array([q[-1] for d in live for _, q, _ in chains[d.index]]).reshape(-1, 7)
        ends = np.array([p[-1] for d in live for p, _, _ in chains[d.index]]).reshape(-1, 3)
        q_l, ok_l, _ = self._ik(ends + lift, chain_end)
        lifts, ends_of = {}, []
        a = 0
        for d in live:
            S = len(d.strokes)
            lifts[d.index] = (q_l[a:a + S], ok_l[a:a + S])
            ends_of.append(transit_ends(d.q_hover, lifts[d.index][0]))
            a += S
        straight = (self.planner.straight_ok(np.vstack([s for s, _ in ends_of]), np.vstack([g for _, g in ends_of]))
                    if live else np.zeros(0, bool))
        out, t = {}, 0
        for d in live:
            S = len(d.strokes)
            out[d.index] = (*lifts[d.index], straight[t:t + S + 1])
            t += S + 1
        return out

    def _assemble(self, d: _Drawing, chains_i: list, q_l: np.ndarray, ok_l: np.ndarray, straight: np.ndarray
                  ) -> "PlannedDrawing | Rejection | _TransitsTooLong":
        """One drawing's transits and its 512 steps: ready, then per stroke transit, hover,
        approach, stroke, retreat, lift (approach and retreat empty without a vertical floor),
        then the last transit and ready."""
        cfg = self.config
        i, q_h = d.index, d.q_hover
        n_stroke, n_transit, n_vertical = d.alloc
        for k, (_, _, ok) in enumerate(chains_i):
            if not ok:
                return Rejection(i, "ik_failed", f"stroke {k}: a sample has no solution within "
                                 f"{cfg.ik.tolerance * 1e3:g} mm")
        if not ok_l.all():
            return Rejection(i, "ik_failed", f"lift after stroke {int(np.argmin(ok_l))}")
        starts, goals = transit_ends(q_h, q_l)
        paths, methods = [], []
        for t in range(len(starts)):
            try:
                path, method = self.planner.transit(starts[t], goals[t], bool(straight[t]))
            except PlanningError as exc:
                return Rejection(i, "transit_planning_failed", f"transit {t}: {exc}")
            paths.append(path)
            methods.append(int(method))
        lengths = np.array([np.linalg.norm(np.diff(p, axis=0), axis=1).sum() for p in paths])
        need = self._min_interior(lengths)
        have = np.asarray(n_transit).copy()
        if (need > have).any():
            # borrow interior samples from transits that have more than they need
            deficit = int((need - have).clip(0).sum())
            surplus = (have - need).clip(0)
            if surplus.sum() < deficit:
                return _TransitsTooLong(lengths)
            have = np.maximum(have - largest_remainder_take(surplus, deficit), need)
        joints, pen, stroke, target = [Q_READY[None]], [False], [-1], [np.full((1, 3), np.nan)]
        for k, (pts, Q, _) in enumerate(chains_i):
            interior = sample_path(paths[k], int(have[k]))
            # the vertical moves: joint-linear between the surface pose and the lift-height pose
            # (over <= 30 mm the tip stays within a fraction of a mm of the vertical line)
            approach = self._vertical(Q[0], q_h[k], int(n_vertical[k, 0]), descending=True)
            retreat = self._vertical(Q[-1], q_l[k], int(n_vertical[k, 1]), descending=False)
            up_before, up_after = len(interior) + 1 + len(approach), len(retreat) + 1
            joints += [interior, q_h[k][None], approach, Q, retreat, q_l[k][None]]
            pen += [False] * up_before + [True] * len(Q) + [False] * up_after
            stroke += [-1] * up_before + [k] * len(Q) + [-1] * up_after
            target += [np.full((up_before, 3), np.nan), pts, np.full((up_after, 3), np.nan)]
        interior = sample_path(paths[-1], int(have[-1]))
        joints += [interior, Q_READY[None]]
        pen += [False] * (len(interior) + 1)
        stroke += [-1] * (len(interior) + 1)
        target += [np.full((len(interior) + 1, 3), np.nan)]
        J = np.vstack(joints)
        if len(J) != cfg.n_max:  # an allocation bug, not bad input
            raise AssertionError(f"drawing {i}: {len(J)} steps instead of {cfg.n_max}")
        return PlannedDrawing(joints=J, pen=np.array(pen, bool), stroke=np.array(stroke, np.int16),
                              target=np.vstack(target), transit_methods=methods,
                              polylines=[p for p, _ in d.strokes],
                              vertices_dropped=sum(max(0, int(v.sum()) - int(n)) for (_, v), n in zip(d.strokes, n_stroke)))


@dataclass(frozen=True)
class _TransitsTooLong:
    lengths: np.ndarray  # real transit lengths, rad


def transit_ends(q_h: np.ndarray, q_l: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Starts and goals of a drawing's S + 1 transits from its S hover and S lift poses:
    ready -> hover 0, lift k -> hover k + 1, last lift -> ready."""
    return np.vstack([Q_READY[None], q_l]), np.vstack([q_h, Q_READY[None]])


def largest_remainder_take(surplus: np.ndarray, amount: int) -> np.ndarray:
    """Take `amount` units from `surplus`, proportionally, never more than each has."""
    take = np.minimum(largest_remainder(surplus, amount), surplus)
    while take.sum() < amount:
        k = int(np.argmax(surplus - take))
        take[k] += 1
    return take


def _polyline_length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum()) if len(points) > 1 else 0.0

