"""``jointfree servo --config FILE``: the same joint-free loop as ``jointfree sim``, on hardware.

The setup file (``configs/setups/*.toml``) names the robot, the law and its gains, the CAN interface, the
drives (node ids, drive types, per-axis scaling), the camera and the supervisor's limits. The whole file
is validated — robot, law controllability at the target, every drive dictionary — before the bus is
opened; only then are the drives configured and enabled, and the loop runs on the wall clock at the
camera's rate. ``--check`` stops after the validation and prints the resolved configuration.

It runs unchanged against the simulator in another process: point ``[bus]`` at what
``jointfree sim serve`` prints (loopback only) and ``[camera] device`` at its camera.

Exit codes: 0 converged or ran to its end, 1 stopped for a safety reason, 2 bad input.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from jointfree.cli.common import print_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "servo",
        help="run the joint-free loop on hardware from a setup file",
        description=__doc__.split("\n\n")[1] if __doc__ else None,
    )
    p.add_argument("--config", required=True, metavar="FILE", help="setup TOML (configs/setups name or path)")
    p.add_argument(
        "--eds-dir", action="append", default=[], metavar="DIR", help="extra folder of EDS/DCF files"
    )
    p.add_argument("--log", metavar="DIR", help="session folder (default: ./sessions/servo-<time>)")
    p.add_argument("--plot", metavar="DIR", help="write figures into DIR after the run")
    p.add_argument("--duration", type=float, metavar="S", help="override the setup's duration_s")
    p.add_argument("--reset-fault", action="store_true", help="reset drive faults deliberately when enabling")
    p.add_argument("--check", action="store_true", help="validate the setup and print it; open nothing")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from jointfree.cli.report import plot_session, print_summary
    from jointfree.cli.sim import LiveLine, default_session_dir
    from jointfree.control.runner import load_setup, run_servo
    from jointfree.control.session import read_session
    from jointfree.errors import ConfigError

    setup = load_setup(args.config, eds_dirs=args.eds_dir)
    if args.duration is not None:
        if not (0 < args.duration < float("inf")):
            raise ConfigError(
                "command line", "--duration", f"expected a positive number of seconds, got {args.duration}"
            )
        setup.duration_s = float(args.duration)
        setup.resolved["duration_s"] = setup.duration_s
    if args.check:
        print_json({"valid": True, **setup.resolved})
        return 0
    session_dir = Path(args.log) if args.log else default_session_dir("servo")
    progress = None if args.json else LiveLine()
    try:
        outcome = run_servo(
            setup,
            session_dir=session_dir,
            reset_faults=args.reset_fault,
            on_cycle=progress.update if progress else None,
        )
    finally:
        if progress is not None:
            progress.close()
    summary = outcome.summary
    if args.plot:
        summary["plots"] = plot_session(read_session(session_dir), Path(args.plot))
    if args.json:
        print_json(summary)
    else:
        print_summary(summary, title=f"jointfree servo — session {session_dir}")
    if outcome.exit_code == 1:
        print(
            f"jointfree servo: stopped for a safety reason: {summary.get('stop_reason')}: {summary.get('stop_message')}",
            file=sys.stderr,
        )
    return outcome.exit_code
