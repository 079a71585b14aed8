"""ROS 2 bags of joint trajectories with ``rosbags`` (pure Python, no ROS install).

One MCAP bag (rosbag2 format version 8) per export; topic ``TOPIC`` carries one
``trajectory_msgs/msg/JointTrajectory`` per drawing, joint names ``panda_joint1`` ..
``panda_joint7``, each point with positions (rad), velocities (rad/s), accelerations (rad/s^2)
and ``time_from_start``. The header stamp and the bag timestamp of drawing i are
``start_ns + i * spacing`` (the drawings are independent trajectories, not one timeline); the
header's frame_id is the robot base (``panda_link0``). Messages use the ROS 2 Humble type
definitions (unchanged in later distributions for these types). The bag folder also holds
``metadata.yaml`` (written by rosbags); callers add the URDF and a JSON sidecar beside it.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trajectory_lib.export.timing import TimedTrajectory

TOPIC = "/trajectory_lib/joint_trajectory"
JOINT_NAMES = tuple(f"panda_joint{i}" for i in range(1, 8))
FRAME_ID = "panda_link0"
MSGTYPE = "trajectory_msgs/msg/JointTrajectory"


@dataclass(frozen=True)
class BagMessage:
    timestamp_ns: int
    joint_names: list[str]
    time_from_start: np.ndarray  # (M,) s
    positions: np.ndarray  # (M, 7)
    velocities: np.ndarray
    accelerations: np.ndarray


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def _duration(ts, seconds: float):
    sec, nanosec = divmod(int(round(seconds * 1e9)), 1_000_000_000)  # the carry: 1.9999999999 s -> 2 s
    return ts.types["builtin_interfaces/msg/Duration"](sec=sec, nanosec=nanosec)


def _message(ts, traj: TimedTrajectory, stamp_ns: int):
    T = ts.types
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000,
                                                                          nanosec=stamp_ns % 1_000_000_000),
                                      frame_id=FRAME_ID)
    Point = T["trajectory_msgs/msg/JointTrajectoryPoint"]
    empty = np.zeros(0, float)
    points = [Point(positions=np.asarray(p, float), velocities=np.asarray(v, float), accelerations=np.asarray(a, float),
                    effort=empty, time_from_start=_duration(ts, float(t)))
              for t, p, v, a in zip(traj.time_from_start, traj.positions, traj.velocities, traj.accelerations)]
    return T[MSGTYPE](header=header, joint_names=list(JOINT_NAMES), points=points)


def write_bag(path: str | os.PathLike[str], trajectories: Iterable[TimedTrajectory], start_ns: int = 0,
              spacing_ns: int = 1_000_000_000) -> Path:
    """Write the trajectories to a new MCAP bag folder at ``path`` (replaced atomically: written
    beside it, then renamed). Returns the folder."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    path = Path(path)
    staging = path.with_name(f".{path.name}.writing")  # the bag's file is named after its folder
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    tmp = staging / path.name
    ts = _typestore()
    with Writer(tmp, version=8, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection(TOPIC, MSGTYPE, typestore=ts)
        for i, traj in enumerate(trajectories):
            stamp = start_ns + i * spacing_ns
            writer.write(conn, stamp, ts.serialize_cdr(_message(ts, traj, stamp), MSGTYPE))
    old = staging / "previous"
    if path.exists():
        os.replace(path, old)  # a rename, not a delete: the old bag is whole until the new one is in place
    os.replace(tmp, path)
    shutil.rmtree(staging)
    return path


def read_bag(path: str | os.PathLike[str]) -> Iterator[BagMessage]:
    """The JointTrajectory messages of a bag, in order, as arrays."""
    from rosbags.rosbag2 import Reader

    ts = _typestore()
    with Reader(path) as reader:
        conns = [c for c in reader.connections if c.topic == TOPIC]
        for conn, stamp, raw in reader.messages(connections=conns):
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            pts = msg.points
            yield BagMessage(int(stamp), list(msg.joint_names),
                             np.array([p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in pts]),
                             np.array([p.positions for p in pts]), np.array([p.velocities for p in pts]),
                             np.array([p.accelerations for p in pts]))
