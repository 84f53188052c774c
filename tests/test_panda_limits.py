"""Ruckig's limit check (models/limits.py) with the Panda's per-joint Franka limits
(ARCHITECTURE.md §5, step 3): a rest-to-rest quintic timed within them passes, the same
motion three times faster does not."""
from __future__ import annotations

import numpy as np

from flowmp.models.limits import check_limits
from flowmp.models.panda import READY
from flowmp.models.robots import get_robot

# Peaks of the rest-to-rest quintic s(u) = 10u^3 - 15u^4 + 6u^5 on u in [0, 1]:
# max s' = 15/8, max s'' = 10/sqrt(3), max s''' = 60 (at both ends).
PEAK_VELOCITY, PEAK_ACCELERATION, PEAK_JERK = 15 / 8, 10 / np.sqrt(3), 60.0


def quintic(start: np.ndarray, goal: np.ndarray, duration: float, length: int = 64):
    """Positions, velocities and accelerations (L, 7) of the rest-to-rest quintic, and its dt."""
    u = np.linspace(0.0, 1.0, length)[:, None]
    delta = goal - start
    s = 10 * u**3 - 15 * u**4 + 6 * u**5
    ds = (30 * u**2 - 60 * u**3 + 30 * u**4) / duration
    dds = (60 * u - 180 * u**2 + 120 * u**3) / duration**2
    return start + s * delta, ds * delta, dds * delta, duration / (length - 1)


def shortest_duration(delta: np.ndarray, robot) -> float:
    """The shortest duration keeping every joint's velocity, acceleration and jerk peaks within limits."""
    d = np.abs(delta)
    return float(max(np.max(PEAK_VELOCITY * d / robot.max_velocity),
                     np.sqrt(np.max(PEAK_ACCELERATION * d / robot.max_acceleration)),
                     np.cbrt(np.max(PEAK_JERK * d / robot.max_jerk))))


def test_a_quintic_within_the_franka_limits_passes_and_three_times_faster_fails():
    robot = get_robot("panda")
    start = np.array(READY)
    goal = np.clip(start + np.array([0.8, -0.4, 0.6, 0.5, -0.9, 0.7, 1.2]), robot.lower, robot.upper)
    duration = 1.05 * shortest_duration(goal - start, robot)
    limits = (robot.max_velocity, robot.max_acceleration, robot.max_jerk)

    q, qd, qdd, dt = quintic(start, goal, duration)
    report = check_limits(q[None], qd[None], qdd[None], dt, *limits)
    assert report.within_limits.tolist() == [True], report
    assert report.failing_segment.tolist() == [-1] and report.limit_ratio[0] <= 1.0

    q, qd, qdd, dt = quintic(start, goal, duration / 3)
    report = check_limits(q[None], qd[None], qdd[None], dt, *limits)
    assert report.within_limits.tolist() == [False]
    assert report.limit_ratio[0] > 2.0 and report.failing_segment[0] >= 0


def test_each_joint_is_held_to_its_own_limit():
    robot = get_robot("panda")
    start = np.array(READY)
    # Joint 2 has the smallest acceleration limit (7.5 rad/s^2); a motion that suits joint 1's
    # 15 rad/s^2 but not joint 2's must fail on the per-joint limits.
    delta = np.zeros(7)
    delta[1] = 0.5
    duration = np.sqrt(PEAK_ACCELERATION * 0.5 / 12.0)   # peak 12 rad/s^2: fine for joint 1, not joint 2
    assert duration > PEAK_VELOCITY * 0.5 / robot.max_velocity[1] and duration > np.cbrt(PEAK_JERK * 0.5 / robot.max_jerk[1])
    limits = (robot.max_velocity, robot.max_acceleration, robot.max_jerk)
    q, qd, qdd, dt = quintic(start, start + delta, duration)
    assert not check_limits(q[None], qd[None], qdd[None], dt, *limits).within_limits[0]
    swapped = delta[[1, 0, 2, 3, 4, 5, 6]]              # the same motion on joint 1 passes
    q, qd, qdd, dt = quintic(start, start + swapped, duration)
    assert check_limits(q[None], qd[None], qdd[None], dt, *limits).within_limits[0]
