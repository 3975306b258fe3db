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
    """Median and 99th percentile of repeated calls, s (wall, ``perf_counter``), and the median CPU time
    of the process over the same calls (all threads, ``process_time``), s.

    On a shared machine the wall time includes waiting for a core; the CPU time does not (but it does
    include the other threads of the process, e.g. a CAN notifier). Both are reported.
    """

    median_s: float
    p99_s: float
    n: int
    cpu_median_s: float = float("nan")

    def as_dict(self, prefix: str) -> dict[str, float | int]:
        return {
            f"{prefix}_median_s": self.median_s,
            f"{prefix}_p99_s": self.p99_s,
            f"{prefix}_cpu_median_s": self.cpu_median_s,
            f"{prefix}_n": self.n,
        }


def _timing(wall: np.ndarray, cpu: np.ndarray) -> Timing:
    return Timing(
        float(np.median(wall)), float(np.percentile(wall, 99)), int(wall.size), float(np.median(cpu))
    )


def time_call(
    fn: Callable[[], Any], *, n: int, warmup: int = 5, setup: Callable[[], Any] | None = None
) -> Timing:
    """Call ``fn`` ``warmup`` times, then ``n`` times, timing each call. ``setup`` (untimed) runs before
    every call, e.g. to step a simulator or to pick the next frame."""
    for _ in range(warmup):
        if setup is not None:
            setup()
        fn()
    wall = np.empty(n)
    cpu = np.empty(n)
    for i in range(n):
        if setup is not None:
            setup()
        c0 = time.process_time()
        t0 = time.perf_counter()
        fn()
        wall[i] = time.perf_counter() - t0
        cpu[i] = time.process_time() - c0
    return _timing(wall, cpu)


def time_stages(
    stages: list[tuple[str, Callable[[Any], Any]]],
    *,
    n: int,
    warmup: int = 5,
    setup: Callable[[], Any] | None = None,
    samples: dict[str, np.ndarray] | None = None,
) -> dict[str, Timing]:
    """Time a pipeline stage by stage: each stage gets the previous one's result (the first gets the
    result of ``setup``, which runs untimed before every pass). Returns one :class:`Timing` per stage
    and ``"total"`` (the sum per pass, so its median is not the sum of the stage medians). When
    ``samples`` is given it receives the raw per-pass ``"wall"`` and ``"cpu"`` arrays (n, stages), s."""
    names = [name for name, _ in stages]
    wall = np.empty((n, len(stages)))
    cpu = np.empty((n, len(stages)))
    for i in range(-warmup, n):
        x = setup() if setup is not None else None
        for j, (_, fn) in enumerate(stages):
            c0 = time.process_time()
            t0 = time.perf_counter()
            x = fn(x)
            if i >= 0:
                wall[i, j] = time.perf_counter() - t0
                cpu[i, j] = time.process_time() - c0
    if samples is not None:
        samples["wall"], samples["cpu"] = wall, cpu
    out = {name: _timing(wall[:, j], cpu[:, j]) for j, name in enumerate(names)}
    out["total"] = _timing(wall.sum(axis=1), cpu.sum(axis=1))
    return out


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


@benchmark("machine_reference")
def bench_machine_reference(quick: bool) -> dict[str, Any]:
    """Yardsticks of the machine's state, unrelated to this project's code, to compare runs made on
    different days: the VM's speed swings (its memory bandwidth more than its arithmetic — the renderer
    ran twice as fast on one day as on another, OpenCV's LSD 1.26×). ``machine_memcopy_gb_per_s``: the
    median bandwidth of copying a 32 MiB array (read + write counted once, GB/s); ``machine_python_loop_s``:
    the median time of a fixed pure-Python loop (10⁵ multiply-adds), the interpreter's speed, which bounds
    the glue of every per-frame pipeline."""
    n_bytes = 32 * 2**20
    repeats = 10 if quick else 40
    src = np.ones(n_bytes, dtype=np.uint8)
    dst = np.empty_like(src)
    copy = time_call(lambda: np.copyto(dst, src), n=repeats)

    def python_loop() -> float:
        acc = 0.0
        for i in range(100_000):
            acc += i * 1e-9
        return acc

    loop = time_call(python_loop, n=repeats)
    return {
        "machine_memcopy_gb_per_s": n_bytes / copy.median_s / 1e9,
        "machine_python_loop_s": loop.median_s,
    }


def _pin_one_core() -> str:
    """Pin this thread to one CPU and keep BLAS and OpenCV single-threaded: their worker threads were
    started at import with the old affinity, so pinning alone would let them run on another core (a
    CPU time above the wall time was seen in the vision stage)."""
    import cv2
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)
    cv2.setNumThreads(1)
    try:
        cpu = sorted(os.sched_getaffinity(0))[0]
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}, BLAS and OpenCV single-threaded"
    except (AttributeError, OSError):
        return "not pinned, BLAS and OpenCV single-threaded"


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
    try:
        import cv2

        cv = f", OpenCV {cv2.__version__}"
    except ImportError:  # pragma: no cover - OpenCV is a dependency
        cv = ""
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}{cv}"


def load_average() -> float | None:
    """1-minute load average (runnable processes): above the core count, wall times include waiting."""
    try:
        return float(os.getloadavg()[0])
    except (AttributeError, OSError):
        return None


def run_benchmarks(*, quick: bool, as_json: bool, only: list[str]) -> int:
    """Run the registered benchmarks and print a table or JSON. Returns the exit code (0)."""
    import jointfree.bench_suite  # noqa: F401  (registers the pipeline benchmarks)

    pinning = _pin_one_core()
    results: dict[str, Any] = {
        "machine": machine_description(),
        "pinning": pinning,
        "quick": quick,
        "load_average_start": load_average(),
    }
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
    results["load_average_end"] = load_average()
    if as_json:
        from jointfree.cli.common import to_jsonable

        print(json.dumps(to_jsonable(results), indent=2))
        return 0
    _print_table(results)
    return 0


def _fmt(key: str, value: Any) -> str:
    if isinstance(value, float):
        if key.endswith("_per_s"):  # a rate, not a time
            return f"{value:.3g}"
        if key.endswith("_s") or "_s_" in key:
            if value != value:  # NaN
                return "—"
            if value < 1e-3:
                return f"{value * 1e6:.1f} µs"
            return f"{value * 1e3:.2f} ms" if value < 1.0 else f"{value:.3f} s"
        return f"{value:.3g}"
    return str(value)


def _target(key: str, value: Any) -> str:
    base = key.split("[", 1)[0]
    if base in ("law_median_s", "law_median_s_max") and isinstance(value, float):
        base = "law_median_s"
    if base in TARGETS_S and isinstance(value, float):
        ok = value <= TARGETS_S[base]
        return f"{'[green]' if ok else '[red]'}≤ {_fmt(base, TARGETS_S[base])}[/]"
    if base in TARGET_FACTORS and isinstance(value, float):
        ok = value >= TARGET_FACTORS[base]
        return f"{'[green]' if ok else '[red]'}≥ {TARGET_FACTORS[base]:g}×[/]"
    return ""


def _is_matrix(value: Any) -> bool:
    """A dict of dicts of numbers (robot → law → value): printed as its own table."""
    return (
        isinstance(value, dict)
        and bool(value)
        and all(
            isinstance(v, dict) and all(isinstance(x, (int, float)) for x in v.values())
            for v in value.values()
        )
    )


def _rows(results: dict[str, Any]) -> list[tuple[str, Any]]:
    """Table rows: scalars as they are, dicts of numbers flattened as key[a]; matrices and texts apart."""
    rows: list[tuple[str, Any]] = []
    for key, value in results.items():
        if key in ("machine", "pinning", "unavailable", "quick") or key.endswith("_n"):
            continue
        if key.startswith("load_average") or _is_matrix(value):
            continue
        if isinstance(value, dict):
            rows.extend((f"{key}[{k}]", v) for k, v in value.items() if isinstance(v, (int, float)))
        elif not isinstance(value, list):
            rows.append((key, value))
    return rows


def _print_table(results: dict[str, Any]) -> None:
    import sys

    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    load = results.get("load_average_start"), results.get("load_average_end")
    load_text = "" if None in load else f", load average {load[0]:.1f} → {load[1]:.1f}"
    quick = ", --quick" if results.get("quick") else ""
    console = Console(width=None if sys.stdout.isatty() else 120)
    table = Table(title=f"jointfree bench — {results['machine']} ({results['pinning']}{load_text}{quick})")
    table.add_column("measure", no_wrap=True)
    table.add_column("value", justify="right")
    table.add_column("target", justify="right")
    for key, value in _rows(results):
        table.add_row(escape(key), escape(_fmt(key.split("[", 1)[0], value)), _target(key, value))
    console.print(table)
    for key, value in results.items():
        if not _is_matrix(value):
            continue
        cols = list(dict.fromkeys(k for row in value.values() for k in row))
        sub = Table(title=escape(key))
        sub.add_column("robot", no_wrap=True)
        for c in cols:
            sub.add_column(escape(c), justify="right")
        for robot, row in value.items():
            sub.add_row(
                escape(robot),
                *[
                    (_fmt(key, row[c]) + (" " + _target(key, row[c]) if key == "law_median_s" else ""))
                    if c in row
                    else "—"
                    for c in cols
                ],
            )
        console.print(sub)
    for key, value in results.items():
        if isinstance(value, dict) and value and all(isinstance(v, str) for v in value.values()):
            for k, v in value.items():
                console.print(escape(f"{key}[{k}]: {v}"))
    for name, why in results["unavailable"].items():
        console.print(f"[yellow]{escape(name)}: not measured — {escape(why)}[/]")


def print_saved(path: str) -> None:
    """Print the table of a saved ``jointfree bench --json`` output (so one run gives both)."""
    with open(path, encoding="utf-8") as fh:
        _print_table(json.load(fh))


if __name__ == "__main__":  # python3 -m jointfree.bench RESULTS.json
    import sys

    if len(sys.argv) != 2:
        print("usage: python3 -m jointfree.bench RESULTS.json  (the output of `jointfree bench --json`)")
        raise SystemExit(2)
    print_saved(sys.argv[1])
