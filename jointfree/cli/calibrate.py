"""``jointfree calibrate``: joint-free self-calibration (paper 000 §4, §5.2) of a distance-leg robot or the Par4.

Simulated (``--sim``): the 2^n stretched/tucked configurations of the simulated robot (true geometry
``--truth real``: the real hexapod of ../shared/data/real/hexapod_geometry.json; the config stays
nominal), measured with ``--pose-noise`` per camera frame averaged over ``--frames``. With
``--drivers`` the same procedure runs through the production CANopen bank against the HIL world
(simulated CiA 402 drives on a virtual CAN bus, 1 kHz plant): legs are driven into their stops and the
stall is detected from the camera pose — slow (minutes of simulated motion). ``--data FILE``
calibrates from a recorded limit recording. ``--out FILE`` writes the calibrated robot TOML.

Par4 (``--robot par4``; methods pairs, joint-values, rough-limits): A and B are the centres of the
spheres the forearm's nacelle point moves on with the arm at its lower / upper stop (A = E_lo − c,
B = E_hi − c, fixed frame: only that difference is observable, the nacelle parts only translate). The
procedure visits a grid of ``--levels`` joint values per arm (only 6 of the 16 all-at-a-stop
configurations are reachable); the truth is ``--truth perturbed``, a seeded perturbation of the nominal
Par4 (no measured Par4 geometry exists).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from jointfree.cli.common import parse_floats, print_json
from jointfree.control.calibration.methods import METHODS
from jointfree.control.calibration.par4 import DEFAULT_LEVELS
from jointfree.control.calibration.procedure import DEFAULT_FRAMES, PAPER_POSE_NOISE
from jointfree.control.calibration.run import run_calibration
from jointfree.errors import ConfigError
from jointfree.robots import load_robot

SKIPPED_SHOWN = 20  # unreachable configurations named in the table output (the JSON has all)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate",
        help="identify the joint centres from camera poses alone (self-calibration)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--robot", default="gough_stewart", help="shipped robot name or TOML path (nominal model)")
    p.add_argument(
        "--method", required=True, choices=METHODS, help="calibration method (paper 000 eqs 19–21, 29–30)"
    )
    p.add_argument("--sim", action="store_true", help="run the procedure on the simulated robot")
    p.add_argument(
        "--drivers",
        action="store_true",
        help="with --sim: run the procedure through the drivers (HIL world: plant, simulated CiA 402 "
        "drives on a virtual CAN bus, the production CANopen bank; stall detection from the camera)",
    )
    p.add_argument(
        "--truth",
        choices=("nominal", "real", "perturbed"),
        default=None,
        help="the simulator's true geometry (default: real for the hexapod — hexapod_geometry.json; "
        "perturbed for the Par4 — a seeded perturbation of the nominal one)",
    )
    p.add_argument(
        "--levels",
        type=int,
        default=DEFAULT_LEVELS,
        help=f"Par4: joint values per arm in the procedure's grid, the stops included (default {DEFAULT_LEVELS})",
    )
    p.add_argument(
        "--pose-noise",
        default=f"{PAPER_POSE_NOISE[0]},{PAPER_POSE_NOISE[1]}",
        help="per-frame pose noise: position std (m), rotation std (rad); default paper 000's 0.5 mm, 1 mrad",
    )
    p.add_argument(
        "--frames",
        type=int,
        default=DEFAULT_FRAMES,
        help=f"camera frames averaged per pose (default {DEFAULT_FRAMES})",
    )
    p.add_argument(
        "--rough-limit-std",
        type=float,
        default=None,
        help="rough-limits: how far the assumed limits may be off (prior std; m for the hexapod's leg "
        "lengths, rad for the Par4's stop angles; default 0.003), counted in the reported stds",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed of the simulation")
    p.add_argument("--data", type=Path, help="calibrate from a recorded limit recording (JSON) instead")
    p.add_argument("--record", type=Path, help="save the (simulated) limit recording to this JSON file")
    p.add_argument("--out", type=Path, help="write the calibrated robot TOML here")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    noise = parse_floats(args.pose_noise, "--pose-noise", 2)
    if noise.min() < 0:
        raise ConfigError(
            "command line", "--pose-noise", f"expected two numbers >= 0, got {args.pose_noise!r}"
        )
    if args.frames < 1:
        raise ConfigError("command line", "--frames", f"expected an integer >= 1, got {args.frames}")
    if args.levels < 2:
        raise ConfigError("command line", "--levels", f"expected an integer >= 2, got {args.levels}")
    if args.rough_limit_std is not None and not (
        args.rough_limit_std >= 0 and math.isfinite(args.rough_limit_std)
    ):
        raise ConfigError(
            "command line", "--rough-limit-std", f"expected a number >= 0, got {args.rough_limit_std}"
        )
    robot = load_robot(args.robot)
    console = Console(stderr=True)
    with Progress(
        TextColumn("[bold]configurations"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.description}"),
        TimeElapsedColumn(),
        console=console,
        transient=True,
        disable=args.data is not None or not args.sim,
    ) as bar:
        task = bar.add_task("", total=None)

        def progress(k: int, total: int, name: str) -> None:
            bar.update(task, completed=k, total=total, description=name)

        run = run_calibration(
            robot,
            args.method,
            sim=args.sim,
            truth=args.truth,
            pose_noise=(float(noise[0]), float(noise[1])),
            frames=args.frames,
            seed=args.seed,
            data_path=args.data,
            drivers=args.drivers,
            record_path=args.record,
            out_path=args.out,
            progress=progress,
            levels=args.levels,
            rough_limit_std=args.rough_limit_std,
        )
    report = run.report
    if args.json:
        print_json(report)
        return 0
    out = Console()
    table = Table(
        title=f"{robot.name}: {args.method} calibration from {report['n_configurations']} configurations"
    )
    for col in ("leg", "A (mm)", "±A (mm)", "B (mm)", "±B (mm)"):
        table.add_column(col)
    if "max_error_vs_truth_m" in report:
        table.add_column("err A / B vs truth (mm)")
    for leg in report["legs"]:
        cells = [
            str(leg["leg"]),
            " ".join(f"{1e3 * v:.2f}" for v in leg["A"]),
            " ".join(f"{1e3 * v:.2f}" for v in leg["A_std_m"]),
            " ".join(f"{1e3 * v:.2f}" for v in leg["B"]),
            " ".join(f"{1e3 * v:.2f}" for v in leg["B_std_m"]),
        ]
        if "A_error_vs_truth_m" in leg:
            cells.append(f"{1e3 * leg['A_error_vs_truth_m']:.3f} / {1e3 * leg['B_error_vs_truth_m']:.3f}")
        table.add_row(*cells)
    out.print(table)
    out.print(
        f"residual RMS {report['residual_rms']:.3g} {report['residual_unit']}; condition ≤ {report['condition_max']:.3g}"
    )
    out.print(f"A: {report['A_meaning']}\nB: {report['B_meaning']}")
    if report["skipped"]:
        shown = report["skipped"][:SKIPPED_SHOWN]
        more = len(report["skipped"]) - len(shown)
        out.print(
            f"skipped {len(report['skipped'])} unreachable configurations: "
            + "; ".join(shown)
            + (f"; … and {more} more (--json lists them all)" if more > 0 else "")
        )
    if "max_error_vs_truth_m" in report:
        out.print(
            f"largest error vs truth {1e3 * report['max_error_vs_truth_m']:.3f} mm "
            f"(nominal model: {1e3 * report['nominal_max_error_vs_truth_m']:.3f} mm)"
        )
    bias = report.get("model_bias")
    if bias and bias.get("flagged"):
        out.print(
            f"the data contradict the assumed limits of legs {', '.join(map(str, bias['flagged_legs']))} "
            f"(p < {bias['p_value_threshold']:g}): rough-limits is biased there; use pairs"
        )
    if "out" in report:
        out.print(f"calibrated robot written to {report['out']}")
    sys.stdout.flush()
    return 0
