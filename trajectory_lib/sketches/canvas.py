"""Strokes (simplified frame, 0..255, y down) -> canvas waypoints in the world frame (pure numpy).

Frames (SPEC 2): world = robot base, z up, table top at z = 0. The canvas frame has its origin at
the centre of the drawing surface, z up; ``world_T_canvas`` places it (centre and yaw from
``CanvasConfig``). On the canvas, Quick-Draw "up" (small y) maps to canvas +x (away from the
robot) and Quick-Draw "right" to canvas -y, so the drawing is not mirrored seen from above.
A drawing is scaled uniformly (aspect kept) so its larger extent spans ``size - 2 * margin``,
and centred.

Augmentation (``similarity_copies``): a copy of a drawing is that fitted drawing under a
similarity transform in the canvas plane, drawn from a generator seeded by (key_id, copy):
rotation uniform in [-r, r] about the canvas centre, scale uniform in [s_lo, s_hi] (shrunk
further if the rotated drawing would leave the free square), then a shift uniform over the room
left inside the margin. With ``stretch`` a > 0 the rotated drawing's two canvas axes are also
scaled apart, each by a factor uniform in [1 - a, 1 + a] (drawn after the scale, so a = 0 gives
the same copies): an affine copy with a shape of its own, like sketch-rnn's random scale factor
(Ha & Eck 2017, sec. 4). Its key is ``<key_id>~a<j>`` (j = 1..K): the split of a copy is its
source drawing's (dataset/shards.py split_of) and the evaluation commands originals only.

Waypoint sequence of one drawing, for each stroke k: a *hover* point ``lift_height`` above the
stroke's first point (pen up), the stroke densified to <= ``max_spacing`` (pen down; a
one-point stroke, a dot, becomes two identical points), then a *lift* point above its last
point (pen up). The pen-up transits between a lift and the next hover are planned in joint
space later (trajectory_lib.planning.transits); they have no Cartesian waypoints here.

On-disk schema (``waypoints`` in the catalog; one ``.npz`` per category, CSR layout)::

    points      (P, 3) float64  world-frame xyz, metres
    pen_down    (P,)   bool     True on the drawing surface
    stroke      (P,)   int16    stroke index within its drawing; -1 on pen-up points
    vertex      (P,)   bool     True on an original stroke vertex (not a densification point)
    offsets     (D+1,) int64    drawing i is rows offsets[i]:offsets[i+1]
    key_id      (D,)   str
    word        (D,)   str
    countrycode (D,)   str      '' when the record had none
    label       (D,)   int16    index of the category in the run's task list
    world_T_canvas (4, 4) float64
    config_json ()     str      the canvas and pen configuration used
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from trajectory_lib.core.config import CanvasConfig, PenConfig
from trajectory_lib.core.fileio import load_npz_mapped, save_npz_atomic
from trajectory_lib.sketches.quickdraw import Drawing


def world_T_canvas(canvas: CanvasConfig) -> np.ndarray:
    """Homogeneous placement of the canvas frame in the world frame."""
    c, s = np.cos(canvas.yaw), np.sin(canvas.yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = canvas.center_xyz
    return T


def strokes_to_canvas_xy(strokes: Sequence[np.ndarray], canvas: CanvasConfig) -> list[np.ndarray]:
    """Scale strokes uniformly into the canvas (margin kept, centred); canvas-frame metres (n, 2)."""
    pts = np.concatenate(strokes)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    extent = float((hi - lo).max())
    if extent <= 0:
        raise ValueError("drawing has no extent")
    scale = (canvas.size - 2 * canvas.margin) / extent
    centre = (lo + hi) / 2
    out = []
    for s in strokes:
        u, v = (s[:, 0] - centre[0]) * scale, (s[:, 1] - centre[1]) * scale
        out.append(np.column_stack([-v, -u]))  # image up -> +x, image right -> -y
    return out


AUGMENT_SEP = "~a"  # "<key_id>~a<j>": copy j of drawing key_id (Quick, Draw! key_ids are digits)


def source_key(key_id: str) -> str:
    """The drawing a key belongs to: itself, or the source of an augmented copy."""
    return key_id.split(AUGMENT_SEP, 1)[0]


def is_augmented(key_id: str) -> bool:
    return AUGMENT_SEP in key_id


def similarity_copies(xy_strokes: Sequence[np.ndarray], key_id: str, copies: int, canvas: CanvasConfig,
                      rotation_deg: float, scale: tuple[float, float], stretch: float = 0.0) -> list[list[np.ndarray]]:
    """``copies`` transformed versions of a fitted drawing (canvas-frame metres, module docstring)."""
    import hashlib

    pts = np.concatenate(xy_strokes)
    half = canvas.size / 2 - canvas.margin  # the free square is [-half, half]^2
    out = []
    for j in range(1, copies + 1):
        seed = int.from_bytes(hashlib.sha256(f"augment/{key_id}/{j}".encode()).digest()[:8], "little")
        rng = np.random.default_rng(seed)
        theta = np.deg2rad(rng.uniform(-rotation_deg, rotation_deg))
        s = rng.uniform(*scale)
        c, si = np.cos(theta), np.sin(theta)
        canvas_R_copy = np.array([[c, -si], [si, c]])
        # per canvas axis, after the rotation; ones (no draw) keeps a = 0's copies bit-equal
        axis_scale = rng.uniform(1 - stretch, 1 + stretch, 2) if stretch else np.ones(2)
        rotate_stretch = canvas_R_copy.T * axis_scale  # row vectors: p @ R^T, then each axis scaled
        rotated = pts @ rotate_stretch
        lo, hi = rotated.min(axis=0), rotated.max(axis=0)
        centre = (lo + hi) / 2
        s = min(s, 2 * half / max(float((hi - lo).max()), 1e-12))  # stays inside the margin
        room = half - s * (hi - lo) / 2  # per axis, >= 0
        shift = rng.uniform(-room, room) - s * centre
        out.append([(st @ rotate_stretch) * s + shift for st in xy_strokes])
    return out


def densify(points: np.ndarray, max_spacing: float) -> np.ndarray:
    """Insert points so consecutive ones are <= max_spacing apart; original vertices are kept."""
    return densify_with_vertices(points, max_spacing)[0]


def densify_with_vertices(points: np.ndarray, max_spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Like :func:`densify`, plus a mask of which output points are original vertices."""
    dense, vertex, _ = densify_strokes([points], max_spacing)
    return dense, vertex


def densify_strokes(strokes: Sequence[np.ndarray], max_spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`densify` of each stroke, all at once: the dense points one stroke after another,
    the vertex mask, and each stroke's number of dense points. A one-point stroke (a dot) gives
    that point twice: down and up at one place."""
    pts = np.concatenate([s if len(s) >= 2 else np.repeat(s, 2, axis=0) for s in strokes])
    n_pts = np.array([max(len(s), 2) for s in strokes])
    last = np.cumsum(n_pts) - 1  # each stroke's last point: it ends the stroke, no segment
    seg = np.diff(pts, axis=0, append=pts[-1:])
    n_sub = np.maximum(1, np.ceil(np.linalg.norm(seg, axis=1) / max_spacing).astype(int))
    n_sub[last] = 1
    # point j gives pts[j] + (k / n_j) * seg[j] for k < n_j; a stroke's last point itself
    ends = np.cumsum(n_sub)
    owner = np.repeat(np.arange(len(pts)), n_sub)
    k = np.arange(ends[-1]) - (ends - n_sub)[owner]
    dense = pts[owner] + (k / n_sub[owner])[:, None] * seg[owner]
    dense[ends[last] - 1] = pts[last]
    vertex = k == 0
    per_stroke = np.diff(np.concatenate([[0], ends[last]]))
    return dense, vertex, per_stroke


@dataclass(frozen=True)
class DrawingWaypoints:
    points: np.ndarray  # (M, 3) world
    pen_down: np.ndarray  # (M,) bool
    stroke: np.ndarray  # (M,) int16, -1 pen up
    vertex: np.ndarray  # (M,) bool, original stroke vertex


def drawing_waypoints(strokes: Sequence[np.ndarray], canvas: CanvasConfig, pen: PenConfig) -> DrawingWaypoints:
    """Per stroke: a hover point, the densified stroke (pen down), a lift point (module docstring)."""
    return canvas_waypoints(strokes_to_canvas_xy(strokes, canvas), canvas, pen)


def canvas_waypoints(xy_strokes: Sequence[np.ndarray], canvas: CanvasConfig, pen: PenConfig) -> DrawingWaypoints:
    """:func:`drawing_waypoints` of strokes already on the canvas (canvas-frame metres)."""
    T = world_T_canvas(canvas)
    dense, is_vertex, per_stroke = densify_strokes(xy_strokes, pen.max_spacing)
    world = np.column_stack([dense, np.zeros(len(dense))]) @ T[:3, :3].T + T[:3, 3]
    # stroke k's rows: its hover, its dense points, its lift
    n = len(per_stroke)
    first = np.concatenate([[0], np.cumsum(per_stroke)[:-1]])
    out_first = first + 2 * np.arange(n) + 1  # where stroke k's dense points start in the output
    rows = np.repeat(out_first - first, per_stroke) + np.arange(len(dense))
    total = len(dense) + 2 * n
    points = np.empty((total, 3))
    points[rows] = world
    up = np.array([0.0, 0.0, pen.lift_height])
    points[out_first - 1] = world[first] + up
    points[out_first + per_stroke] = world[first + per_stroke - 1] + up
    pen_down = np.zeros(total, bool)
    pen_down[rows] = True
    stroke = np.full(total, -1, np.int16)
    stroke[rows] = np.repeat(np.arange(n), per_stroke)
    vertex = np.zeros(total, bool)
    vertex[rows] = is_vertex
    return DrawingWaypoints(points=points, pen_down=pen_down, stroke=stroke, vertex=vertex)


@dataclass(frozen=True)
class WaypointSet:
    """All drawings of one category file (the on-disk schema above)."""

    points: np.ndarray
    pen_down: np.ndarray
    stroke: np.ndarray
    vertex: np.ndarray
    offsets: np.ndarray
    key_id: np.ndarray
    word: np.ndarray
    countrycode: np.ndarray
    label: np.ndarray
    world_T_canvas: np.ndarray
    config_json: str

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def drawing(self, i: int) -> DrawingWaypoints:
        a, b = self.offsets[i], self.offsets[i + 1]
        return DrawingWaypoints(self.points[a:b], self.pen_down[a:b], self.stroke[a:b], self.vertex[a:b])


def build_waypoint_set(drawings: Iterable[Drawing], label: int, canvas: CanvasConfig, pen: PenConfig,
                       augment: int = 0, rotation_deg: float = 10.0, scale: tuple[float, float] = (0.75, 1.0),
                       stretch: float = 0.0) -> WaypointSet:
    """The waypoints of every drawing, each followed by its ``augment`` copies (module docstring)."""
    pts, down, stroke, vert, offsets, keys, words, ccs = [], [], [], [], [0], [], [], []
    for d in drawings:
        xy = strokes_to_canvas_xy(d.strokes, canvas)
        versions = [(d.key_id, xy)] + [(f"{d.key_id}{AUGMENT_SEP}{j}", c) for j, c in enumerate(
            similarity_copies(xy, d.key_id, augment, canvas, rotation_deg, scale, stretch) if augment else [], start=1)]
        for key, strokes_xy in versions:
            w = canvas_waypoints(strokes_xy, canvas, pen)
            pts.append(w.points)
            down.append(w.pen_down)
            stroke.append(w.stroke)
            vert.append(w.vertex)
            offsets.append(offsets[-1] + len(w.points))
            keys.append(key)
            words.append(d.word)
            ccs.append(d.countrycode or "")
    n = len(keys)
    return WaypointSet(
        points=np.vstack(pts) if pts else np.zeros((0, 3)),
        pen_down=np.concatenate(down) if down else np.zeros(0, bool),
        stroke=np.concatenate(stroke) if stroke else np.zeros(0, np.int16),
        vertex=np.concatenate(vert) if vert else np.zeros(0, bool),
        offsets=np.asarray(offsets, np.int64), key_id=np.asarray(keys, dtype=str),
        word=np.asarray(words, dtype=str), countrycode=np.asarray(ccs, dtype=str),
        label=np.full(n, label, np.int16), world_T_canvas=world_T_canvas(canvas),
        config_json=json.dumps({"canvas": asdict(canvas), "pen": asdict(pen)}, sort_keys=True),
    )


def save_waypoint_set(ws: WaypointSet, path: str | os.PathLike[str]) -> Path:
    """Write atomically (temporary name, then rename)."""
    return save_npz_atomic(path, {k: getattr(ws, k) for k in ws.__dataclass_fields__})


def load_waypoint_set(path: str | os.PathLike[str]) -> WaypointSet:
    """The per-point arrays memory-mapped (a batch reads only its drawings' rows), the per-drawing
    ones read."""
    z = load_npz_mapped(path)
    per_point = ("points", "pen_down", "stroke", "vertex")
    return WaypointSet(**{k: (str(z[k]) if k == "config_json" else z[k] if k in per_point else np.array(z[k]))
                          for k in WaypointSet.__dataclass_fields__})
