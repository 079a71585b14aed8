"""Importing this module readies every compiled kernel (numba: compiled, or loaded from its disk
cache) by calling each once on tiny inputs of the types the library passes.

The compute pool's forkserver imports it (tasks/compute_pool.py), so its worker processes fork
with the kernels ready instead of each paying numba's start-up (~0.7 s measured: its import and
the first kernel's load). Nothing else should import it: it exists for its side effect.
"""

from __future__ import annotations

import numpy as np

from trajectory_lib.planning import scene_kernel
from trajectory_lib.robot import fk_kernel, ik_kernel
from trajectory_lib.simulation import kernels

_f3 = np.zeros((1, 3))
_i1 = np.zeros(1, np.int64)
fk_kernel.joint_frames(np.zeros((1, 7)), np.zeros((7, 3, 3)), np.zeros((7, 3)))
_R, _o = np.zeros((1, 7, 3, 3)), np.zeros((1, 7, 3))
kernels.sphere_centres(_R, _o, _i1, _f3)
_ik = (np.zeros((7, 3, 3)), np.zeros((7, 3)), np.eye(3), np.zeros(3), np.ones(5), np.zeros(7), -np.ones(7), np.ones(7))
ik_kernel.solve_batch(_f3, np.zeros((1, 7)), 1, *_ik)
ik_kernel.solve_chains(np.zeros((1, 2, 3)), np.array([2]), np.zeros((1, 7)), 1, *_ik)
kernels.pair_bounds(np.zeros((1, 1, 3)), _i1, _i1, np.array([0, 1]), _i1, _i1, _i1, np.zeros(1), np.zeros((1, 8)))
kernels.lowest_height(_R, _o, 0, _f3)
kernels.points_polyline_distance(_f3, np.zeros((2, 3)))
_b1 = np.zeros(1, np.bool_)
scene_kernel.violations(np.zeros((1, 7)), np.zeros((7, 3, 3)), np.zeros((7, 3)), _f3, _i1, np.zeros(1), _b1, _b1,
                        -np.ones(7), np.ones(7), 0.0, 0.0, 0.0, _f3, _f3, np.zeros(1), _b1, _i1, np.array([0, 1]), _i1,
                        np.array([0, 1]), np.zeros(1))
