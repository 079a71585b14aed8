"""Pen-up transits in joint space: a straight segment where it is collision-free, else OMPL.

Both are checked with the planner's sphere model (trajectory_lib.planning.scene) at the same joint
resolution, and the final densified path is always re-checked. The planner is any OMPL
geometric planner, chosen by its class name (``RRTConnect`` by default).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from trajectory_lib.robot.panda import FEASIBLE_LOWER, FEASIBLE_UPPER
from trajectory_lib.planning.scene import SphereCollisionModel


class TransitMethod(IntEnum):
    STRAIGHT = 0
    OMPL = 1


@dataclass(frozen=True)
class PlanningConfig:
    planner: str = "RRTConnect"  # any ompl.geometric planner class name
    time_budget: float = 1.0  # s per OMPL query
    resolution: float = 0.02  # rad, joint-space collision-checking resolution (max-norm)
    force_ompl: bool = False  # plan every transit with OMPL (benchmarks, tests)
    simplify_time: float = 0.0  # s of OMPL's own path simplification (slow in Python; 0: none)
    shortcut: bool = True  # greedy shortcutting of the OMPL path with batched segment checks


class PlanningError(RuntimeError):
    pass


def interpolate(path: np.ndarray, resolution: float) -> np.ndarray:
    """Densify a joint path so consecutive states differ by <= resolution in every joint."""
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:]):
        n = max(1, int(np.ceil(np.abs(b - a).max() / resolution)))
        out.append(a + np.outer(np.arange(1, n + 1) / n, b - a))
    return np.vstack(out)


class TransitPlanner:
    """Per-worker planner: owns nothing mutable but OMPL objects made per query."""

    def __init__(self, collision: SphereCollisionModel, config: PlanningConfig):
        from ompl import geometric as og
        from ompl import util as ou

        ou.setLogLevel(ou.LogLevel.LOG_ERROR)
        self.collision = collision
        self.config = config
        self._planner_cls = getattr(og, config.planner, None)
        if self._planner_cls is None:
            raise ValueError(f"unknown OMPL geometric planner {config.planner!r}")

    def straight_ok(self, starts: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """Batched: is the straight segment start->goal collision-free at the resolution?"""
        res = self.config.resolution
        counts = np.maximum(1, np.ceil(np.abs(goals - starts).max(axis=1) / res).astype(int)) + 1
        owner = np.repeat(np.arange(len(starts)), counts)
        t = np.concatenate([np.linspace(0, 1, c) for c in counts])
        states = starts[owner] + t[:, None] * (goals - starts)[owner]
        bad = ~self.collision.valid(states)
        ok = np.ones(len(starts), bool)
        ok[owner[bad]] = False
        return ok

    def plan(self, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """OMPL query; returns the simplified path's states (n, 7), densified and re-checked."""
        from ompl import base as ob
        from ompl import geometric as og

        space = ob.RealVectorStateSpace(7)
        bounds = ob.RealVectorBounds(7)
        for i in range(7):
            bounds.setLow(i, float(FEASIBLE_LOWER[i]))
            bounds.setHigh(i, float(FEASIBLE_UPPER[i]))
        space.setBounds(bounds)
        ss = og.SimpleSetup(space)
        valid = self.collision.valid

        def is_valid(state) -> bool:
            return bool(valid(np.array([[state[i] for i in range(7)]]))[0])

        ss.setStateValidityChecker(is_valid)
        si = ss.getSpaceInformation()
        si.setStateValidityCheckingResolution(self.config.resolution / space.getMaximumExtent())
        # One batched numpy call per motion instead of one Python callback per state.
        motion_validator = _batch_motion_validator(ob)(si, self.collision, self.config.resolution)
        si.setMotionValidator(motion_validator)
        s, g = space.allocState(), space.allocState()
        for i in range(7):
            s[i], g[i] = float(start[i]), float(goal[i])
        ss.setStartAndGoalStates(s, g)
        ss.setPlanner(self._planner_cls(si))
        status = ss.solve(self.config.time_budget)
        if not ss.haveExactSolutionPath():
            raise PlanningError(f"{self.config.planner}: no exact solution in {self.config.time_budget:g} s ({status})")
        if self.config.simplify_time > 0:
            ss.simplifySolution(self.config.simplify_time)
        path = ss.getSolutionPath()
        states = np.array([[path.getState(j)[i] for i in range(7)] for j in range(path.getStateCount())])
        if self.config.shortcut:
            states = self.shortcut(states)
        dense = interpolate(states, self.config.resolution)
        if not self.collision.valid(dense).all():
            raise PlanningError("OMPL path fails the re-check of its densified states")
        return states

    def shortcut(self, states: np.ndarray) -> np.ndarray:
        """Greedy: from each kept state jump to the farthest later state reachable straight."""
        keep, i = [0], 0
        while i < len(states) - 1:
            later = np.arange(len(states) - 1, i, -1)
            ok = self.straight_ok(np.repeat(states[i:i + 1], len(later), 0), states[later])
            i = int(later[np.argmax(ok)]) if ok.any() else i + 1
            keep.append(i)
        return states[keep]

    def transit(self, start: np.ndarray, goal: np.ndarray, straight_ok: bool) -> tuple[np.ndarray, TransitMethod]:
        if straight_ok and not self.config.force_ompl:
            return np.vstack([start, goal]), TransitMethod.STRAIGHT
        return self.plan(start, goal), TransitMethod.OMPL


_MV_CLASS = None


def _batch_motion_validator(ob):
    """An ompl.base.MotionValidator checking a whole segment with one batched call."""
    global _MV_CLASS
    if _MV_CLASS is None:
        class BatchMotionValidator(ob.MotionValidator):
            def __init__(self, si, collision: SphereCollisionModel, resolution: float):
                super().__init__(si)
                self.collision, self.resolution = collision, resolution

            def checkMotion(self, s1, s2, *last_valid) -> bool:  # noqa: N802 (OMPL's name)
                a = np.array([s1[i] for i in range(7)])
                b = np.array([s2[i] for i in range(7)])
                n = max(1, int(np.ceil(np.abs(b - a).max() / self.resolution)))
                states = a + np.outer(np.arange(1, n + 1) / n, b - a)
                return bool(self.collision.valid(states).all())

        _MV_CLASS = BatchMotionValidator
    return _MV_CLASS
