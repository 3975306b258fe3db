"""Benchmarks of the per-frame pipelines, the laws, the simulator, calibration and diagnosis (issue 11).

Each benchmark is a function ``(quick: bool) -> dict`` registered in :data:`BENCHMARKS`; it measures with
``time.perf_counter`` over many repetitions after a warm-up and reports median and p99. The process is
pinned to one core where the OS allows it, so numbers are per core. A benchmark whose part is missing
reports why instead of a number. Targets are printed beside the results; nothing here asserts.
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

TARGETS_S = {
    "leg_edge_pipeline_median_s": 1e-3,
    "law_median_s": 100e-6,
    "calibration_s": 1.0,
    "diagnose_s": 10.0,
}
TARGET_FACTORS = {"sim_realtime_factor_geometric": 100.0, "sim_realtime_factor_rendered": 10.0}


@dataclass(frozen=True)
class Timing:
    """Median and 99th percentile of repeated calls, s."""

    median_s: float
    p99_s: float
    n: int


def time_call(fn: Callable[[], Any], *, n: int, warmup: int = 5) -> Timing:
    """Call ``fn`` ``warmup`` times, then ``n`` times, timing each call."""
    for _ in range(warmup):
        fn()
    samples = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn()
        samples[i] = time.perf_counter() - t0
    return Timing(float(np.median(samples)), float(np.percentile(samples, 99)), n)


BENCHMARKS: dict[str, Callable[[bool], dict[str, Any]]] = {}


def benchmark(name: str) -> Callable[[Callable[[bool], dict[str, Any]]], Callable[[bool], dict[str, Any]]]:
    def deco(fn: Callable[[bool], dict[str, Any]]) -> Callable[[bool], dict[str, Any]]:
        BENCHMARKS[name] = fn
        return fn

    return deco


@benchmark("bus_load")
def bench_bus_load(quick: bool) -> dict[str, Any]:
    """Bits per cycle and the highest cycle rate for the hexapod (6 drives) and Par4 (4 drives)."""
    from jointfree.busload import velocity_cycle_load

    out: dict[str, Any] = {}
    for robot, n in (("hexapod", 6), ("par4", 4)):
        for label, tpdo in (("", 0), ("_with_statusword_tpdo", 2)):
            load = velocity_cycle_load(n, tpdo_bytes=tpdo)
            out[f"bus_bits_per_cycle_{robot}{label}"] = load.bits_per_cycle
            for rate_name, bitrate in (("1mbit", 1e6), ("500kbit", 5e5)):
                out[f"max_cycle_rate_hz_{rate_name}_{robot}{label}"] = load.max_cycle_rate_hz(bitrate)
    out["max_cycle_rate_hz_1mbit"] = out["max_cycle_rate_hz_1mbit_hexapod"]
    out["max_cycle_rate_hz_500kbit"] = out["max_cycle_rate_hz_500kbit_hexapod"]
    return out


def _pin_one_core() -> str:
    try:
        cpu = sorted(os.sched_getaffinity(0))[0]
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    except (AttributeError, OSError):
        return "not pinned"


def machine_description() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}"


def run_benchmarks(*, quick: bool, as_json: bool, only: list[str]) -> int:
    """Run the registered benchmarks and print a table or JSON. Returns the exit code (0)."""
    import jointfree.bench_suite  # noqa: F401  (registers the pipeline benchmarks)

    pinning = _pin_one_core()
    results: dict[str, Any] = {"machine": machine_description(), "pinning": pinning, "quick": quick}
    unavailable: dict[str, str] = {}
    selected = [n for n in BENCHMARKS if not only or any(o in n for o in only)]
    from rich.console import Console
    from rich.progress import Progress

    console = Console(stderr=True)
    with Progress(console=console, transient=True, disable=as_json) as progress:
        task = progress.add_task("benchmarks", total=len(selected))
        for name in selected:
            progress.update(task, description=name)
            try:
                results.update(BENCHMARKS[name](quick))
            except Exception as exc:  # a missing or broken part: report it, keep benchmarking the rest
                unavailable[name] = f"{type(exc).__name__}: {exc}"
            progress.advance(task)
    results["unavailable"] = unavailable
    if as_json:
        from jointfree.cli.common import to_jsonable

        print(json.dumps(to_jsonable(results), indent=2))
        return 0
    _print_table(results)
    return 0


def _fmt(key: str, value: Any) -> str:
    if isinstance(value, float):
        if key.endswith("_s"):
            return f"{value * 1e6:.1f} µs" if value < 1e-2 else f"{value:.3f} s"
        return f"{value:.3g}"
    return str(value)


def _print_table(results: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"jointfree bench — {results['machine']} ({results['pinning']})")
    table.add_column("measure")
    table.add_column("value", justify="right")
    table.add_column("target", justify="right")
    for key, value in results.items():
        if key in ("machine", "pinning", "unavailable", "quick") or isinstance(value, (dict, list)):
            continue
        target = ""
        if key in TARGETS_S:
            ok = value <= TARGETS_S[key]
            target = f"{'[green]' if ok else '[red]'}≤ {_fmt(key, TARGETS_S[key])}[/]"
        elif key in TARGET_FACTORS:
            ok = value >= TARGET_FACTORS[key]
            target = f"{'[green]' if ok else '[red]'}≥ {TARGET_FACTORS[key]:g}×[/]"
        table.add_row(key, _fmt(key, value), target)
    console = Console()
    console.print(table)
    for name, why in results["unavailable"].items():
        console.print(f"[yellow]{name}: not measured — {why}[/]")
