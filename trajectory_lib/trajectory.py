"""Canvas waypoints -> 512-step joint trajectories, for a batch of drawings at once (SPEC 3).

For a batch, every IK problem of one kind is solved for all drawings together in numpy
(robot.solve_ik): stroke starts from a seed pose over the canvas, hover points from the
starts, then every stroke as a warm-started chain, all strokes of the batch in lock-step.
Transits are straight joint segments where the planner's collision model allows, else OMPL
(planning.py). The result is resampled segment-aware (resample.py).

A drawing that cannot be made is *rejected* with a reason, never raised:
``ik_failed``, ``too_many_strokes``, ``transit_planning_failed``, ``joint_step_budget``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from trajectory_lib.canvas import WaypointSet
from trajectory_lib.config import PenConfig
from trajectory_lib.planning import PlanningConfig, PlanningError, TransitPlanner
from trajectory_lib.resample import N_MAX, ResampleError, allocate, largest_remainder, sample_path, sample_stroke
from trajectory_lib.robot import Q_READY, BatchKinematics, IKSettings, PandaModel, solve_ik
from trajectory_lib.scene import SceneConfig, SphereCollisionModel


@dataclass(frozen=True)
class TrajectoryConfig:
    ik: IKSettings = field(default_factory=IKSettings)
    planning: PlanningConfig = field(default_factory=PlanningConfig)
    n_max: int = N_MAX
    max_joint_step: float = 0.25  # rad; the validator's bound between consecutive steps
    step_margin: float = 0.7  # transits are sampled to stay under margin * bound
    transit_metres_per_rad: float = 0.05  # weight of transit length vs pen-down length
    chain_iterations: int = 30  # IK iterations per stroke sample (warm-started)


@dataclass
class PlannedDrawing:
    joints: np.ndarray  # (n_max, 7) rad
    pen: np.ndarray  # (n_max,) bool, True = pen down
    stroke: np.ndarray  # (n_max,) int16, -1 on pen-up steps
    target: np.ndarray  # (n_max, 3) commanded tip on pen-down steps, NaN elsewhere
    transit_methods: list[int]
    polylines: list[np.ndarray]  # commanded (densified) stroke polylines, world frame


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
        cfg = self.config
        lift = np.array([0.0, 0.0, self.pen.lift_height])
        rejections: dict[int, Rejection] = {}
        strokes: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
        for i in indices:
            w = ws.drawing(i)
            n_strokes = int(w.stroke.max()) + 1 if (w.stroke >= 0).any() else 0
            strokes[i] = [(w.points[w.stroke == k], w.vertex[w.stroke == k]) for k in range(n_strokes)]
            if n_strokes == 0:
                rejections[i] = Rejection(i, "too_many_strokes", "drawing has no strokes")
            elif 2 + 4 * n_strokes > cfg.n_max:
                rejections[i] = Rejection(i, "too_many_strokes", f"{n_strokes} strokes need > {cfg.n_max} steps")
        live = [i for i in indices if i not in rejections]

        # 1. key poses: stroke starts (from the seed), hovers, provisional ends and lifts.
        owner = np.array([i for i in live for _ in strokes[i]], int)
        starts = np.array([s[0][0] for i in live for s in strokes[i]]).reshape(-1, 3)
        ends = np.array([s[0][-1] for i in live for s in strokes[i]]).reshape(-1, 3)
        q_s, ok_s, err_s = self._ik(starts, np.repeat(self.q_seed[None], len(starts), 0), 500)
        q_h, ok_h, _ = self._ik(starts + lift, q_s)
        q_e, ok_e, _ = self._ik(ends, q_s, 500)
        q_l, ok_l, _ = self._ik(ends + lift, q_e)
        # The provisional end and lift poses only estimate transit lengths (the real ones come from
        # the chain along the stroke): where they fail, estimate from the hover pose instead.
        q_l = np.where((ok_e & ok_l)[:, None], q_l, q_h)
        bad = ~(ok_s & ok_h)
        for t in np.nonzero(bad)[0]:
            i = int(owner[t])
            if i not in rejections:
                which = "start" if not ok_s[t] else "hover"
                rejections[i] = Rejection(i, "ik_failed", f"stroke {t - np.searchsorted(owner, i)} {which}: "
                                          f"no solution within {cfg.ik.tolerance * 1e3:g} mm")
        live = [i for i in live if i not in rejections]
        first = {i: int(np.searchsorted(owner, i)) for i in live}

        # 2. provisional allocation from straight-transit estimates.
        alloc: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for i in live:
            a, S = first[i], len(strokes[i])
            lengths = self._transit_lengths(q_h[a:a + S], q_l[a:a + S])
            try:
                alloc[i] = allocate(np.array([_polyline_length(p) for p, _ in strokes[i]]), lengths,
                                    self._min_interior(lengths), cfg.n_max, cfg.transit_metres_per_rad)
            except ResampleError as exc:
                rejections[i] = Rejection(i, "too_many_strokes", str(exc))
        live = [i for i in live if i not in rejections]

        planned: dict[int, PlannedDrawing] = {}
        for attempt in range(2):
            # 3. stroke samples, IK along every stroke as warm-started chains in lock-step.
            chains = self._stroke_chains(live, strokes, alloc, first, q_s)
            # 4. lifts from the chain ends and the straight-transit checks, for the whole batch at
            # once; then per drawing the transits (OMPL where straight fails) and assembly.
            lifts = self._lifts(live, chains, q_h, first)
            redo = []
            for i in live:
                S = len(strokes[i])
                result = self._assemble(i, strokes[i], alloc[i], chains[i], q_h[first[i]:first[i] + S], *lifts[i])
                if isinstance(result, _TransitsTooLong):
                    if attempt == 0:  # re-allocate from the real transit lengths, once
                        try:
                            alloc[i] = allocate(np.array([_polyline_length(p) for p, _ in strokes[i]]),
                                                result.lengths, self._min_interior(result.lengths) + 1,
                                                cfg.n_max, cfg.transit_metres_per_rad)
                            redo.append(i)
                            continue
                        except ResampleError:
                            pass
                    rejections[i] = Rejection(i, "joint_step_budget",
                                              "the transits need more of the 512 steps than are left")
                elif isinstance(result, Rejection):
                    rejections[i] = result
                else:
                    planned[i] = result
            if not redo:
                break
            live = redo
        return planned, sorted(rejections.values(), key=lambda r: r.index)

    def _transit_lengths(self, q_h: np.ndarray, q_l: np.ndarray) -> np.ndarray:
        starts, goals = transit_ends(q_h, q_l)
        return np.linalg.norm(goals - starts, axis=1)

    def _stroke_chains(self, live, strokes, alloc, first, q_s) -> dict[int, list[tuple[np.ndarray, np.ndarray, bool]]]:
        samples, q0 = [], []
        for i in live:
            for k, (dense, vertex) in enumerate(strokes[i]):
                samples.append(sample_stroke(dense[vertex], int(alloc[i][0][k])))
                q0.append(q_s[first[i] + k])
        n = np.array([len(s) for s in samples], int)
        C, L = len(samples), int(n.max(initial=0))
        # padded (chain, sample) arrays, so each lock-step step is one slice, not a Python loop
        T = np.zeros((C, L, 3))
        Qp = np.zeros((C, L, 7))
        for c, smp in enumerate(samples):
            T[c, :len(smp)] = smp
        ok = np.ones(C, bool)
        if C:
            q = np.array(q0)
            prev = q.copy()
            Qp[:, 0] = q
            order = np.argsort(-n, kind="stable")  # longest first: the active set is a prefix
            n_sorted = n[order]
            for j in range(1, L):
                active = order[:int(np.searchsorted(-n_sorted, -j, side="left"))]
                # warm start extrapolated from the last two solutions: often converged at once
                guess = q[active] + (q[active] - prev[active]) if j > 1 else q[active]
                qa, conv, _ = self._ik(T[active, j], guess, self.config.chain_iterations)
                prev[active] = q[active]
                q[active] = qa
                ok[active] &= conv
                Qp[active, j] = qa
        Q = [Qp[c, :n[c]] for c in range(C)]
        out: dict[int, list] = {}
        c = 0
        for i in live:
            out[i] = []
            for _ in strokes[i]:
                out[i].append((samples[c], Q[c], bool(ok[c])))
                c += 1
        return out

    def _lifts(self, live, chains, q_h, first) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per drawing: lift poses over the chain ends (S, 7), their convergence (S,), and for
        each of its S + 1 transits whether the straight segment is clear (planner.straight_ok)."""
        lift = np.array([0.0, 0.0, self.pen.lift_height])
        chain_end = np.array([q[-1] for i in live for _, q, _ in chains[i]]).reshape(-1, 7)
        ends = np.array([p[-1] for i in live for p, _, _ in chains[i]]).reshape(-1, 3)
        q_l, ok_l, _ = self._ik(ends + lift, chain_end)
        lifts, ends_of = {}, []
        a = 0
        for i in live:
            S = len(chains[i])
            lifts[i] = (q_l[a:a + S], ok_l[a:a + S])
            ends_of.append(transit_ends(q_h[first[i]:first[i] + S], lifts[i][0]))
            a += S
        straight = (self.planner.straight_ok(np.vstack([s for s, _ in ends_of]), np.vstack([g for _, g in ends_of]))
                    if live else np.zeros(0, bool))
        out, t = {}, 0
        for i in live:
            S = len(chains[i])
            out[i] = (*lifts[i], straight[t:t + S + 1])
            t += S + 1
        return out

    def _assemble(self, i, strokes_i, alloc_i, chains_i, q_h, q_l, ok_l, straight
                  ) -> "PlannedDrawing | Rejection | _TransitsTooLong":
        cfg = self.config
        n_stroke, n_transit = alloc_i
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
            joints += [interior, q_h[k][None], Q, q_l[k][None]]
            pen += [False] * len(interior) + [False] + [True] * len(Q) + [False]
            stroke += [-1] * (len(interior) + 1) + [k] * len(Q) + [-1]
            target += [np.full((len(interior) + 1, 3), np.nan), pts, np.full((1, 3), np.nan)]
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
                              polylines=[p for p, _ in strokes_i])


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

