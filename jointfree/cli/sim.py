"""``jointfree sim``: placeholder until the control loop lands — prints the robot and its kinematics."""

from __future__ import annotations

import argparse

from jointfree.cli.common import print_json
from jointfree.robots import load_robot


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="run the simulated robot (for now: print it and its kinematics)")
    p.add_argument("--robot", default="gough_stewart")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    robot = load_robot(args.robot)
    info = robot.describe()
    if args.json:
        print_json(info)
    else:
        for k, v in info.items():
            print(f"{k:>22}: {v}")
    return 0
