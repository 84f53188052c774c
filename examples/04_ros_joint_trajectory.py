"""04 - A trajectory for a ROS controller, asked for in MoveIt's words.

Asks the service what it knows (GET /robots), plans at a fixed 100 Hz (`dt`) with MoveIt's
request names (`max_velocity_scaling_factor`, `allowed_planning_time`), reads MoveIt's
`error_code`, evaluates the best trajectory between its waypoints on the service's own spline
(`at_time`), and writes it as a trajectory_msgs/JointTrajectory dict (`joint_trajectory.json`,
the field names of the ROS 2 message: hand it to rclpy's message conversion or publish it as
YAML). Uses 01's local service (FLOWMP_URL, or a `flowmp serve` started here).

    .venv/bin/python examples/04_ros_joint_trajectory.py
"""
from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import numpy as np
from flowmp_client import FlowMPClient

sys.path.insert(0, str(Path(__file__).resolve().parent))
first = importlib.import_module("01_plan_with_client")  # local_service(), wait_until_ready()


def main() -> int:
    with first.local_service() as url, FlowMPClient(url) as client:
        first.wait_until_ready(client)
        robot = next(r for r in client.robots() if r.name == "point_mass_2d")
        print(f"{robot.name}: joints {list(robot.joint_names)}, velocity limits {robot.default_limits['velocity']} "
              f"{robot.units['velocity']}, models {robot.models}")
        result = client.plan(robot="point_mass_2d", scene="simple2d", start=[-0.9, -0.9], goal=[0.9, 0.9],
                             dt=0.01, max_velocity_scaling_factor=0.5, allowed_planning_time=10.0, seed=0)
        print(f"{result.status.value} (MoveIt error_code {result.error_code.val}), planning_time "
              f"{result.planning_time:.3f} s")
        best = result.best
        if best is None:
            return 1
        print(f"best: {len(best.t)} points at 100 Hz over {best.duration:.2f} s, peak speed "
              f"{np.abs(best.qd).max():.3f} m/s")
        halfway = best.at_time(0.505 * best.duration)  # between two waypoints, on the spline
        print(f"at t = {float(halfway.t):.4f} s: q = {np.round(halfway.q, 4)}, qd = {np.round(halfway.qd, 4)}")
        message = best.to_joint_trajectory()
        Path("joint_trajectory.json").write_text(json.dumps(message))
        last = message["points"][-1]
        print(f"JointTrajectory: joints {message['joint_names']}, {len(message['points'])} points, last at "
              f"{last['time_from_start']['sec']} s + {last['time_from_start']['nanosec']} ns "
              f"-> joint_trajectory.json")
        return 0


if __name__ == "__main__":
    sys.exit(main())
