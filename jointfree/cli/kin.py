"""``jointfree kin ik|fk``: the closed-form IKM and the numerical FK of any shipped or given robot."""

from __future__ import annotations

import argparse

import numpy as np
from rich.console import Console
from rich.table import Table

from jointfree.cli.common import parse_floats, print_json
from jointfree.robots import load_robot


def register(sub: argparse._SubParsersAction) -> None:
    kin = sub.add_parser(
        "kin",
        help="inverse and forward kinematics of a robot",
        description="Closed-form IKM (pose → joints) and numerical FK (joints → pose).",
    )
    ksub = kin.add_subparsers(dest="kin_command", metavar="ik|fk", required=True)

    ik = ksub.add_parser("ik", help="pose → joint coordinates, and D_inv at that pose")
    ik.add_argument("--robot", default="gough_stewart", help="shipped robot name or TOML path")
    ik.add_argument(
        "--pose",
        required=True,
        help="pose components in the fixed frame, m and rad (hexapod x,y,z,rx,ry,rz; "
        "Par4 x,y,z,rz; five-bar and PRRRP x,y; planar cable x,y,rz); write --pose=-0.1,… "
        "when the list starts with a minus sign",
    )
    ik.add_argument("--json", action="store_true", help="print JSON")
    ik.set_defaults(func=_ik)

    fk = ksub.add_parser("fk", help="joint coordinates → pose (Newton from home or --guess)")
    fk.add_argument("--robot", default="gough_stewart", help="shipped robot name or TOML path")
    fk.add_argument(
        "--q",
        required=True,
        help="joint coordinates, comma-separated, m or rad (write --q=-0.2,… when the list starts with a minus sign)",
    )
    fk.add_argument("--guess", help="initial pose components (default: home)")
    fk.add_argument("--json", action="store_true", help="print JSON")
    fk.set_defaults(func=_fk)


def _ik(args: argparse.Namespace) -> int:
    robot = load_robot(args.robot)
    T = robot.pose(parse_floats(args.pose, "--pose", robot.dof))
    q = robot.ikm(T)
    D = robot.dinv(T)
    inside = robot.within_limits(q)
    out = {
        "robot": robot.name,
        "pose": robot.components(T),
        "pose_components": list(robot.pose_names),
        "q": q,
        "within_limits": inside,
        "dinv": D,
        "dinv_condition": float(np.linalg.cond(D)),
    }
    for measure in ("type1_measure", "type2_measure"):  # planar two-leg robots (five-bar, PRRRP)
        if hasattr(robot, measure):
            out[measure] = float(getattr(robot, measure)(T))
    if args.json:
        print_json(out)
        return 0
    table = Table(
        title=f"{robot.name}: IKM at ({', '.join(f'{n}={v:g}' for n, v in zip(robot.pose_names, robot.components(T)))})"
    )
    table.add_column("joint")
    table.add_column("q")
    table.add_column("limits")
    table.add_column("ok")
    for i, (qi, lim, ok) in enumerate(zip(q, robot.joint_limits, inside), start=1):
        table.add_row(str(i), f"{qi:.6f}", f"[{lim[0]:g}, {lim[1]:g}]", "yes" if ok else "[red]NO[/red]")
    console = Console()
    console.print(table)
    console.print(f"cond(D_inv) = {out['dinv_condition']:.3g}")
    return 0


def _fk(args: argparse.Namespace) -> int:
    robot = load_robot(args.robot)
    q = parse_floats(args.q, "--q", robot.n_legs)
    guess = robot.pose(parse_floats(args.guess, "--guess", robot.dof)) if args.guess else None
    T = robot.fkm(q, guess)
    out = {
        "robot": robot.name,
        "q": q,
        "pose": robot.components(T),
        "pose_components": list(robot.pose_names),
        "T": T,
        "ikm_residual": float(np.linalg.norm(robot.ikm(T) - q)),
    }
    if args.json:
        print_json(out)
        return 0
    console = Console()
    console.print(
        f"{robot.name}: FK pose "
        + ", ".join(f"{n}={v:.6f}" for n, v in zip(robot.pose_names, robot.components(T)))
    )
    console.print(f"|IKM(T) − q| = {out['ikm_residual']:.2e}")
    return 0
