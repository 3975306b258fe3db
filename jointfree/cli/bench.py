"""``jointfree bench [--json] [--quick]``: the performance harness (issue 11). See jointfree.bench."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench",
        help="benchmark the per-frame pipelines, laws, simulator, calibration and diagnosis",
        description="Median and p99 on one core, beside the targets and the straightforward way. "
        "Never part of the unit tests: machines are shared and noisy.",
    )
    p.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke run, ~1 min)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--only", action="append", default=[], help="run only benchmarks whose name contains this")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from jointfree.bench import run_benchmarks

    return run_benchmarks(quick=args.quick, as_json=args.json, only=args.only)
