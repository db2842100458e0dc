"""``space-robot``: the project's command line (model summary, and the experiments as they land).

Subcommands:

* ``space-robot model [--urdf PATH] [--joints q1 ... q7] [--json]``: masses, CoM, reach and manipulability
  (eq. 29) of the robot model at a pose (default: the home pose of the experiments).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

import numpy as np

from space_robot_control.model import SpaceRobotModel

HOME_JOINTS = (0.2, -0.6, 0.3, 1.4, -0.2, -0.9, 0.1)
"""Home pose of the arm (rad): a 3-D pose, elbow bent, the flange about 0.8 m in front of the satellite."""


def _cmd_model(args: argparse.Namespace) -> int:
    robot = SpaceRobotModel.from_urdf(args.urdf) if args.urdf else SpaceRobotModel.default()
    joints = np.array(args.joints if args.joints else HOME_JOINTS, dtype=float)
    if joints.shape != (robot.n,):
        print(f"error: --joints needs {robot.n} values, got {joints.size}", file=sys.stderr)
        return 2
    q = robot.configuration(joints)
    summary = robot.summary(q)
    summary["joint_positions_rad"] = joints.tolist()
    straight = robot.state(robot.neutral())
    summary["manipulability_straight_arm"] = straight.manipulability
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    vec = lambda x: "[" + ", ".join(f"{v:+.4f}" for v in x) + "]"  # noqa: E731
    print(f"robot model          {summary['urdf']}")
    print(f"joints               {', '.join(summary['joints'])}")
    print(f"mass                 total {robot.mass:.3f} kg = satellite {robot.base_mass:.3f}"
          f" + arm {robot.arm_mass:.3f}")
    print(f"pose (rad)           {vec(joints)}")
    print(f"system CoM (world)   {vec(summary['com_world_m'])} m")
    print(f"flange (world)       {vec(summary['ee_position_world_m'])} m")
    print(f"arm reach            {summary['arm_reach_m']:.4f} m (mount to flange, arm straight)")
    print(f"manipulability       {summary['manipulability']:.5f} (eq. 29; straight arm: "
          f"{summary['manipulability_straight_arm']:.2e}, singular)")
    print(f"armature (kg m^2)    {vec(summary['armature_kg_m2'])}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``space-robot``."""
    parser = argparse.ArgumentParser(prog="space-robot", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("model", help="print the robot model's summary")
    p.add_argument("--urdf", help="URDF file (default: the packaged config/robot.urdf)")
    p.add_argument("--joints", nargs="+", type=float, help="joint positions (rad), default: the home pose")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_cmd_model)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``space-robot`` console script."""
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
