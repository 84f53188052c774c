"""trajectory_msgs/JointTrajectory as plain dicts (ROS 2 field names), for handing a planned
trajectory to a joint trajectory controller (e.g. through rclpy's message conversion, or as
YAML / JSON) without a ROS installation here.

    JointTrajectory:       header {stamp {sec, nanosec}, frame_id}, joint_names [d], points [...]
    JointTrajectoryPoint:  positions [d], velocities [d], accelerations [d], effort [],
                           time_from_start {sec, nanosec}   (builtin_interfaces/Duration)
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

__all__ = ["duration_msg", "joint_trajectory"]

NANOSECONDS = 1_000_000_000


def duration_msg(seconds: float) -> dict[str, int]:
    """builtin_interfaces/Duration of `seconds` >= 0: whole seconds and 0 <= nanosec < 1e9,
    rounded to the nearest nanosecond."""
    if not seconds >= 0:
        raise ValueError(f"a time from start must be >= 0 s, got {seconds}")
    sec, nanosec = divmod(int(round(float(seconds) * NANOSECONDS)), NANOSECONDS)
    return {"sec": sec, "nanosec": nanosec}


def joint_trajectory(joint_names: Sequence[str], t: np.ndarray, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray,
                     frame_id: str = "") -> dict[str, Any]:
    """The JointTrajectory of waypoints at times t (L,), positions, velocities, accelerations (L, d).
    The header's stamp is zero: a controller starts such a trajectory on receipt."""
    names = [str(n) for n in joint_names]
    if q.ndim != 2 or q.shape[1] != len(names):
        raise ValueError(f"{len(names)} joint names for waypoints of shape {q.shape}")
    points = [{"positions": q[i].tolist(), "velocities": qd[i].tolist(), "accelerations": qdd[i].tolist(),
               "effort": [], "time_from_start": duration_msg(t[i])} for i in range(len(t))]
    return {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": frame_id}, "joint_names": names,
            "points": points}
