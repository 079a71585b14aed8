"""Time-optimal parameterisation of a joint path under the Panda's velocity and acceleration limits.

TOPP-RA (Pham & Pham 2018, the ``toppra`` package): the waypoints are joined by a cubic spline in a
chord-length path parameter s (cumulative joint-space distance), and TOPP-RA finds the fastest
s(t) whose joint velocities q' s_dot and accelerations q'' s_dot^2 + q' s_ddot stay within the
limits *at the gridpoints*, which we set to the waypoints themselves. So every output point is
a waypoint (positions exact), and its velocity and acceleration are the ones the solver
constrained; the test checks them against the limits at every point. Between waypoints the
spline is not checked (as in every TOPP-RA use); ``scale`` < 1 keeps a margin for that and for
the solver's tolerance. Rest to rest: s_dot = 0 at both ends.

Consistency: the path profile is exact. Over interval i the path acceleration s_ddot_i is
constant and is derived from the solver's squared path speeds, s_ddot_i = (s_dot_{i+1}^2 -
s_dot_i^2) / (2 ds_i) (TOPP-RA's own ``sdd_vec`` agrees to ~1e-9), and dt_i = 2 ds_i / (s_dot_i +
s_dot_{i+1}); so s_dot_{i+1} = s_dot_i + s_ddot_i dt_i holds to rounding (tested to 1e-9 relative).
The joint velocities and accelerations are the chain rule at each waypoint, q' s_dot and
q'' s_dot^2 + q' s_ddot (s_ddot of the interval that starts there). A finite difference of joint
velocities between waypoints differs from them by O(dt) where the path curves: that is the
spline, not an inconsistency, and a check of that kind (the ~1e-4 once noted) measures it.

Consecutive identical waypoints (a pen dwell) have no path length; they are merged and the
output lists each distinct waypoint once (``index`` maps output points to input steps).

Limits: Franka Emika Panda datasheet ("Robot and interface specifications"), joint velocity
q_dot_max = 2.175 rad/s (joints 1-4), 2.61 rad/s (5-7); acceleration q_ddot_max = 15, 7.5, 10,
12.5, 15, 20, 20 rad/s^2. Jerk limits (7500 ... 10000 rad/s^3) are not enforced by TOPP-RA's
second-order model; a controller's interpolation handles them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PANDA_VELOCITY_LIMITS = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])  # rad/s, datasheet
PANDA_ACCELERATION_LIMITS = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])  # rad/s^2, datasheet
_MIN_STEP = 1e-9  # rad: closer consecutive waypoints are one waypoint


@dataclass(frozen=True)
class TimingConfig:
    velocity_limits: tuple[float, ...] = tuple(PANDA_VELOCITY_LIMITS)  # rad/s per joint
    acceleration_limits: tuple[float, ...] = tuple(PANDA_ACCELERATION_LIMITS)  # rad/s^2 per joint
    scale: float = 0.9  # fraction of the limits the parameterisation may use (margin)


@dataclass(frozen=True)
class TimedTrajectory:
    time_from_start: np.ndarray  # (M,) s, strictly increasing, 0 first
    positions: np.ndarray  # (M, 7) rad: the distinct waypoints
    velocities: np.ndarray  # (M, 7) rad/s, 0 at both ends
    accelerations: np.ndarray  # (M, 7) rad/s^2
    index: np.ndarray  # (M,) the input step of each output point
    path_velocity: np.ndarray | None = None  # (M,) s_dot, path parameter s = cumulative joint-space distance
    path_acceleration: np.ndarray | None = None  # (M - 1,) s_ddot, constant over each interval

    @property
    def duration(self) -> float:
        return float(self.time_from_start[-1])

    def step_times(self, n_steps: int) -> np.ndarray:
        """(n_steps,) s from the start at which each input step is reached (a merged dwell step
        takes the time of the step it repeats)."""
        times = np.zeros(n_steps)
        times[self.index] = self.time_from_start
        return np.maximum.accumulate(times)


class TimingFailed(RuntimeError):
    """TOPP-RA found no parameterisation (e.g. a non-finite waypoint)."""


def time_parameterise(joints: np.ndarray, cfg: TimingConfig = TimingConfig()) -> TimedTrajectory:
    """Rest-to-rest, time-optimal under ``cfg`` (module docstring): joints (n, 7) rad."""
    import toppra as ta
    import toppra.algorithm as algo
    import toppra.constraint as constraint

    q = np.asarray(joints, float)
    if not np.isfinite(q).all():
        raise TimingFailed("non-finite waypoint")
    step = np.linalg.norm(np.diff(q, axis=0), axis=1)
    keep = np.concatenate([[True], step > _MIN_STEP])
    index = np.flatnonzero(keep)
    q = q[keep]
    if len(q) < 2:  # nothing moves
        z = np.zeros_like(q)
        return TimedTrajectory(np.zeros(1), q[:1], z[:1], z[:1], index[:1], np.zeros(1), np.zeros(0))
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
    path = ta.SplineInterpolator(s, q)
    v = np.asarray(cfg.velocity_limits) * cfg.scale
    a = np.asarray(cfg.acceleration_limits) * cfg.scale
    cons = [constraint.JointVelocityConstraint(np.stack([-v, v], axis=1)),
            constraint.JointAccelerationConstraint(np.stack([-a, a], axis=1))]
    instance = algo.TOPPRA(cons, path, gridpoints=s, parametrizer="ParametrizeConstAccel")
    instance.compute_parameterization(0.0, 0.0)
    data = instance.problem_data
    if data.return_code != algo.ParameterizationReturnCode.Ok or data.sd_vec is None:
        raise TimingFailed(f"TOPP-RA: {data.return_code}")
    sd = np.maximum(np.asarray(data.sd_vec, float), 0.0)
    ds = np.diff(s)
    sdd = (sd[1:] ** 2 - sd[:-1] ** 2) / (2.0 * ds)  # per interval, exactly consistent with sd (docstring)
    dt = 2.0 * ds / np.maximum(sd[:-1] + sd[1:], 1e-12)  # constant path acceleration per interval
    t = np.concatenate([[0.0], np.cumsum(dt)])
    d1, d2 = path(s, 1), path(s, 2)
    u = np.concatenate([sdd, sdd[-1:]])  # the last point: the final interval's deceleration
    vel = d1 * sd[:, None]
    acc = d2 * sd[:, None] ** 2 + d1 * u[:, None]
    return TimedTrajectory(t, q, vel, acc, index, sd, sdd)
