"""A drawing as the pen tip draws it: joints -> FK tip path -> canvas frame -> pen-down raster.

One rendering for dataset trajectories and generated ones, so the recogniser
(evaluation/recogniser.py) and the generation-quality metrics (evaluation/generation_quality.py)
compare like with like:

1. forward kinematics of the Panda + pen (robot/kinematics.py) at every step;
2. into the canvas frame: ``canvas_p = canvas_R_world (world_p - world_t_canvas)``;
3. pen down where the tip is over the canvas square and at most ``pen_down_height`` above the
   surface (simulation/feasibility.py's rule, from the tip's height, not from a stored flag);
4. every segment between two consecutive pen-down steps drawn into a ``size`` x ``size`` image
   of the whole canvas square: densified to 0.4 pixel, splatted bilinearly, clipped at 1. Image
   rows run along canvas -x (Quick, Draw! up is canvas +x: the top row), columns along canvas -y
   (Quick, Draw! right), so a raster reads like the original sketch.

A raster is float32 in [0, 1], (size, size). Pure numpy apart from the FK kernel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trajectory_lib.core.config import CanvasConfig
from trajectory_lib.robot.kinematics import BatchKinematics
from trajectory_lib.robot.panda import PandaModel, denormalise_joints
from trajectory_lib.sketches.canvas import world_T_canvas

RASTER_SIZE = 32  # pixels a side: 9.4 mm a pixel on the default 0.30 m canvas
PEN_DOWN_HEIGHT = 0.002  # m, simulation/feasibility.py FeasibilityConfig.pen_down_height
SUBPIXEL = 0.4  # densify segments to this many pixels


@dataclass(frozen=True)
class TipPaths:
    """Pen-tip paths in the canvas frame."""

    xyz: np.ndarray  # (N, T, 3) canvas frame, m (z: height above the drawing surface)
    pen_down: np.ndarray  # (N, T) bool, from the height


def tip_paths(joints: np.ndarray, robot: PandaModel, canvas: CanvasConfig, normalised: bool = True,
              pen_down_height: float = PEN_DOWN_HEIGHT) -> TipPaths:
    """FK of (N, T, 7) joint trajectories (normalised, the model's space, or radians)."""
    q = np.asarray(joints, np.float64)
    q = denormalise_joints(q) if normalised else q
    n, t = q.shape[:2]
    tips, _ = BatchKinematics(robot).tip(q.reshape(-1, 7))
    T = world_T_canvas(canvas)
    p = ((tips - T[:3, 3]) @ T[:3, :3]).reshape(n, t, 3)  # R^T (p - t), row vectors
    half = canvas.size / 2
    over = (np.abs(p[..., 0]) <= half) & (np.abs(p[..., 1]) <= half)
    finite = np.isfinite(p).all(-1)
    return TipPaths(p, over & finite & (p[..., 2] <= pen_down_height))


def rasterise(paths: TipPaths, canvas_size: float, size: int = RASTER_SIZE) -> np.ndarray:
    """(N, size, size) float32 pen-down rasters of the whole canvas square (module docstring)."""
    xyz, down = paths.xyz, paths.pen_down
    out = np.zeros((len(xyz), size * size), np.float32)
    cell = canvas_size / size
    half = canvas_size / 2
    # pixel coordinates (row, col), continuous: pixel centres at integers
    rc = np.stack([(half - xyz[..., 0]) / cell - 0.5, (half - xyz[..., 1]) / cell - 0.5], -1)
    seg = down[:, 1:] & down[:, :-1]
    for i in range(len(xyz)):
        s = np.nonzero(seg[i])[0]
        if len(s) == 0:
            dots = rc[i][down[i]]  # isolated pen-down steps: dots
            _splat(out[i], dots, size)
            continue
        a, b = rc[i][s], rc[i][s + 1]
        k = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / SUBPIXEL).astype(np.int64))
        which = np.repeat(np.arange(len(s)), k)
        frac = (np.arange(k.sum()) - np.repeat(np.cumsum(k) - k, k)) / np.repeat(k, k)
        pts = a[which] + (b - a)[which] * frac[:, None]
        lonely = down[i] & ~np.r_[seg[i], False] & ~np.r_[False, seg[i]]
        _splat(out[i], np.concatenate([pts, b[-1:], rc[i][lonely]]), size)
    return np.minimum(out, 1.0).reshape(-1, size, size)


def _splat(img: np.ndarray, pts: np.ndarray, size: int) -> None:
    """Bilinear splat of unit mass at each point into a flat image (points off it dropped)."""
    if not len(pts):
        return
    r0, c0 = np.floor(pts[:, 0]), np.floor(pts[:, 1])
    fr, fc = pts[:, 0] - r0, pts[:, 1] - c0
    r0, c0 = r0.astype(np.int64), c0.astype(np.int64)
    for dr, dc, w in ((0, 0, (1 - fr) * (1 - fc)), (0, 1, (1 - fr) * fc), (1, 0, fr * (1 - fc)), (1, 1, fr * fc)):
        r, c = r0 + dr, c0 + dc
        ok = (r >= 0) & (r < size) & (c >= 0) & (c < size)
        np.add.at(img, r[ok] * size + c[ok], w[ok])


def render(joints: np.ndarray, robot: PandaModel, canvas: CanvasConfig, size: int = RASTER_SIZE,
           normalised: bool = True, chunk: int = 256) -> np.ndarray:
    """Joints (N, T, 7) -> rasters (N, size, size), in chunks (FK of ``chunk`` x T states at once)."""
    out = np.empty((len(joints), size, size), np.float32)
    for s in range(0, len(joints), chunk):
        out[s:s + chunk] = rasterise(tip_paths(joints[s:s + chunk], robot, canvas, normalised), canvas.size, size)
    return out
