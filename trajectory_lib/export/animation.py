"""The robot drawing, on screen: an animated GIF of the Panda drawing one trajectory in the
build's pybullet scene (simulation/world.py), rendered offscreen by pybullet's TinyRenderer (a
software rasteriser: no display, no GPU), with the pen's trace on the board.

Frames are spaced evenly in *time* along the TOPP-RA timing of the drawing (export/timing.py),
so the GIF plays at the speed the robot would draw at (``speed`` times faster). The trace is the
pen tip's path (pybullet's tip positions) over the steps where the pen is down, read from the
tip's height as the feasibility check reads it (simulation/feasibility.py). It is drawn into
each frame only where the depth buffer shows the board point in front: the arm hides the trace
behind it. The file format is GIF (Pillow, a matplotlib dependency): it plays in a README, a
browser and an image viewer without a codec.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trajectory_lib.simulation.world import PybulletWorld

TRACE_RGB = (20, 30, 140)  # the pen's ink
TABLE_RGBA = (0.62, 0.52, 0.42, 1.0)
BOARD_RGBA = (0.97, 0.97, 0.94, 1.0)
OBSTACLE_RGBA = (0.75, 0.35, 0.30, 1.0)
_NEAR, _FAR = 0.05, 5.0  # m, the camera's clipping planes


@dataclass(frozen=True)
class AnimationConfig:
    enabled: bool = True
    per_task: int = 2  # the first few exported drawings of each task get one
    frames: int = 20  # drawing frames, evenly spaced in time (the last one is held for `hold_s`)
    width: int = 320  # px
    height: int = 240  # px
    speed: float = 1.0  # playback speed against the robot's (TOPP-RA) timing
    hold_s: float = 1.0  # the finished drawing stays on screen this long
    camera_distance: float = 1.3  # m from the target (between the base and the canvas)
    camera_yaw: float = 115.0  # deg about z (pybullet's convention)
    camera_pitch: float = -32.0  # deg


class Camera:
    """pybullet's view and projection matrices (column-major OpenGL) and the projection of
    world points to pixels and depth-buffer values, so the trace can be depth-tested."""

    def __init__(self, pb, target: np.ndarray, cfg: AnimationConfig):
        self.width, self.height = cfg.width, cfg.height
        self.view = pb.computeViewMatrixFromYawPitchRoll(cameraTargetPosition=[float(v) for v in target],
                                                         distance=cfg.camera_distance, yaw=cfg.camera_yaw,
                                                         pitch=cfg.camera_pitch, roll=0.0, upAxisIndex=2)
        self.proj = pb.computeProjectionMatrixFOV(fov=45.0, aspect=cfg.width / cfg.height, nearVal=_NEAR, farVal=_FAR)
        self._clip_T_world = np.reshape(self.proj, (4, 4)).T @ np.reshape(self.view, (4, 4)).T

    def project(self, world_points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(column, row, linear depth in m) of (n, 3) world points."""
        clip = np.c_[world_points, np.ones(len(world_points))] @ self._clip_T_world.T
        ndc = clip[:, :3] / clip[:, 3:4]
        col = (ndc[:, 0] + 1) / 2 * self.width
        row = (1 - ndc[:, 1]) / 2 * self.height
        return col, row, linear_depth((ndc[:, 2] + 1) / 2)


def linear_depth(buffer: np.ndarray) -> np.ndarray:
    """Metres along the view axis of OpenGL depth-buffer values in [0, 1] (perspective)."""
    return _FAR * _NEAR / (_FAR - (_FAR - _NEAR) * np.asarray(buffer, float))


class DrawingAnimator:
    """Renders drawings in one pybullet world (the caller's: ``with PybulletWorld(...)``)."""

    def __init__(self, world: PybulletWorld, cfg: AnimationConfig = AnimationConfig()):
        self.world, self.cfg = world, cfg
        pb, cid = world.pb, world.client
        for body, name in world.bodies.items():
            rgba = TABLE_RGBA if name == "table" else BOARD_RGBA if name == "canvas" else OBSTACLE_RGBA
            pb.changeVisualShape(body, -1, rgbaColor=list(rgba), physicsClientId=cid)
        canvas = np.asarray(world.scene.canvas.center_xyz, float)
        self.camera = Camera(pb, np.array([0.55 * canvas[0], canvas[1], 0.22]), cfg)

    def frame(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rgb (H, W, 3) uint8, linear depth (H, W) m) of the robot at joints ``q``."""
        pb, cam = self.world.pb, self.camera
        self.world.set_joints(q)
        w, h, rgba, depth, _ = pb.getCameraImage(cam.width, cam.height, cam.view, cam.proj,
                                                 renderer=pb.ER_TINY_RENDERER, flags=pb.ER_NO_SEGMENTATION_MASK,
                                                 physicsClientId=self.world.client)
        rgb = np.reshape(np.asarray(rgba, np.uint8), (h, w, 4))[..., :3].copy()
        return rgb, linear_depth(np.reshape(np.asarray(depth, float), (h, w)))

    def render(self, joints: np.ndarray, tips: np.ndarray, pen_down: np.ndarray, times: np.ndarray,
               path: str | os.PathLike[str]) -> Path:
        """The GIF of one drawing: ``joints`` (n, 7), pybullet's ``tips`` (n, 3) and ``pen_down``
        (n,) per step, ``times`` (n,) s from the start of each step (its timing)."""
        from PIL import Image

        cfg = self.cfg
        n = len(joints)
        duration = float(times[-1]) if times[-1] > 0 else 1.0
        at = np.linspace(0.0, duration, cfg.frames)
        steps = np.minimum(np.searchsorted(times, at, side="right") - 1, n - 1).clip(0)
        steps[-1] = n - 1
        dense, dense_step = _trace_points(tips, pen_down)
        col, row, dist = self.camera.project(dense)
        images = []
        for s in steps.tolist():
            rgb, depth = self.frame(joints[s])
            _ink(rgb, depth, col, row, dist, dense_step <= s)
            images.append(Image.fromarray(rgb).quantize(colors=128, method=Image.Quantize.MEDIANCUT))
        frame_ms = max(20, int(round(1000 * duration / cfg.speed / max(cfg.frames - 1, 1))))
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], loop=0,
                       duration=[frame_ms] * (len(images) - 1) + [int(1000 * cfg.hold_s) + frame_ms])
        os.replace(tmp, out)
        return out


def _trace_points(tips: np.ndarray, pen_down: np.ndarray, per_segment: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Points along every pen-down segment (both ends down), ``per_segment`` per step, and the
    step each point is drawn by (its segment's end)."""
    down = np.asarray(pen_down, bool)
    seg = np.flatnonzero(down[:-1] & down[1:] & np.isfinite(tips[:-1]).all(1) & np.isfinite(tips[1:]).all(1))
    if not len(seg):
        return np.zeros((0, 3)), np.zeros(0, int)
    f = np.linspace(0.0, 1.0, per_segment, endpoint=False)
    pts = tips[seg][:, None, :] + f[None, :, None] * (tips[seg + 1] - tips[seg])[:, None, :]
    return pts.reshape(-1, 3), np.repeat(seg + 1, per_segment)


def _ink(rgb: np.ndarray, depth: np.ndarray, col: np.ndarray, row: np.ndarray, dist: np.ndarray,
         drawn: np.ndarray, tolerance: float = 0.01) -> None:
    """Paint the drawn trace points (2 x 2 px) where nothing nearer than the board hides them."""
    h, w = depth.shape
    c, r = np.floor(col[drawn]).astype(int), np.floor(row[drawn]).astype(int)
    d = dist[drawn]
    for dc, dr in ((0, 0), (1, 0), (0, 1), (1, 1)):
        cc, rr = c + dc, r + dr
        inside = (cc >= 0) & (cc < w) & (rr >= 0) & (rr < h)
        cc, rr, dd = cc[inside], rr[inside], d[inside]
        seen = dd <= depth[rr, cc] + tolerance
        rgb[rr[seen], cc[seen]] = TRACE_RGB


def animate(world: PybulletWorld, drawings: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, Path]],
            cfg: AnimationConfig = AnimationConfig()) -> list[Path]:
    """One GIF per (joints, tips, pen_down, times, path) in one world; the paths written."""
    animator = DrawingAnimator(world, cfg)
    return [animator.render(q, tips, down, times, path) for q, tips, down, times, path in drawings]
