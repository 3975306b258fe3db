"""``jointfree bench`` runs, prints JSON with its keys, and its peers compute what they claim to.

No timing is asserted anywhere (machines are shared and noisy): only that the harness runs, that the
numbers it reports are there and finite, and that the straightforward law and the full-frame matcher
it compares against give the production results.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from jointfree.bench import BENCHMARKS, time_call, time_stages


def _bench(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "jointfree.cli", "bench", *args],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )


def test_quick_json_of_cheap_benchmarks_has_their_keys() -> None:
    proc = _bench("--quick", "--json", "--only", "bus_load", "--only", "law_vs_straightforward")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["quick"] is True
    assert out["unavailable"] == {}, out["unavailable"]
    for key in (
        "max_cycle_rate_hz_1mbit",
        "max_cycle_rate_hz_500kbit",
        "law_step_ours_median_s",
        "law_step_straightforward_median_s",
        "law_vs_straightforward_speedup",
    ):
        assert isinstance(out[key], float) and math.isfinite(out[key]) and out[key] > 0, key
    # The peer is the same computation: same joint velocities as the production law.
    assert out["law_vs_straightforward_max_qdot_diff"] < 1e-9
    assert "machine" in out and "cores" in out["machine"]


def test_every_issue_key_has_a_registered_benchmark() -> None:
    import jointfree.bench_suite  # noqa: F401  (registers them)

    assert {
        "bus_load",
        "leg_edge_pipeline",
        "pose_pipeline",
        "laws",
        "law_vs_straightforward",
        "tracker_vs_fullframe",
        "sim_realtime",
        "render",
        "calibration",
        "diagnose",
    } <= set(BENCHMARKS)


def test_sim_realtime_reports_the_simulator_and_the_hil_loop_apart(monkeypatch: pytest.MonkeyPatch) -> None:
    """The four issue keys, each finite and positive, and the JSON says what each one measures."""
    import jointfree.bench_suite as suite

    monkeypatch.setitem(suite.SIM_PLAN, True, {"geometric": (0.3, 1), "rendered": (2 / 30, 1)})
    monkeypatch.setitem(suite.HIL_PLAN, True, {"geometric": 0.3, "rendered": 0.15})
    out = BENCHMARKS["sim_realtime"](True)
    for key in (
        "sim_realtime_factor_geometric",
        "sim_realtime_factor_rendered",
        "hil_realtime_factor_geometric",
        "hil_realtime_factor_rendered",
    ):
        assert isinstance(out[key], float) and math.isfinite(out[key]) and out[key] > 0, key
        assert set(out[f"{key}_by_law"]) == {"pose", "leg-edge"}
    what = out["realtime_factor_measures"]
    assert "without a bus" in what["sim_realtime_factor"] and "renderer" in what["sim_realtime_factor"]
    assert "CanopenBank" in what["hil_realtime_factor"] and "virtual bus" in what["hil_realtime_factor"]
    assert out["sim_runs_geometric"]["pose"].startswith("10 frames at 30 fps")


def test_table_output_names_the_machine() -> None:
    proc = _bench("--quick", "--only", "bus_load")
    assert proc.returncode == 0, proc.stderr
    assert "jointfree bench" in proc.stdout and "max_cycle_rate_hz_1mbit" in proc.stdout


def test_time_stages_passes_results_along_and_counts_passes() -> None:
    seen: list[int] = []
    counter = iter(range(100))
    t = time_stages(
        [("double", lambda x: 2 * x), ("record", seen.append)], n=7, warmup=2, setup=lambda: next(counter)
    )
    assert seen == [2 * i for i in range(9)]
    assert t["total"].n == 7 and set(t) == {"double", "record", "total"}
    assert time_call(lambda: None, n=3, warmup=0).n == 3


def test_full_frame_matcher_fits_the_segments_near_the_prediction() -> None:
    from jointfree.bench_suite import match_segments
    from jointfree.vision.camera_model import CameraModel

    cam = CameraModel.default()
    # Two collinear pieces of the line v = 300 px and a distractor far away.
    segs = np.array(
        [[[100.0, 300.0], [250.0, 300.0]], [[300.0, 300.0], [500.0, 300.0]], [[100.0, 50.0], [500.0, 60.0]]]
    )
    xy = cam.normalize(np.array([[0.0, 301.0], [600.0, 301.0]]))  # prediction 1 px off
    pred = cam.normal_through(xy[:1], xy[1:])
    ext = cam.normalize(np.array([[50.0, 300.0], [550.0, 300.0]]))[None]
    n, ok = match_segments(cam, segs, pred, ext, window_px=8.0)
    assert ok[0]
    on_line = cam.normalize(np.array([[123.0, 300.0], [456.0, 300.0]]))
    d = np.abs(on_line @ n[0, :2] + n[0, 2]) / np.hypot(n[0, 0], n[0, 1]) * cam.pixel_scale
    assert np.all(d < 1e-6)
    assert n[0] @ pred[0] > 0


def test_machine_reference_reports_a_bandwidth_and_an_interpreter_time() -> None:
    out = BENCHMARKS["machine_reference"](True)
    # 32 MiB copied: any real machine lies between a slow VM (≈ 1 GB/s) and a workstation (tens).
    assert 0.05 < out["machine_memcopy_gb_per_s"] < 1000.0
    assert 1e-4 < out["machine_python_loop_s"] < 10.0


def test_a_rate_is_printed_as_a_number_not_as_seconds() -> None:
    from jointfree.bench import _fmt

    assert _fmt("machine_memcopy_gb_per_s", 3.4567) == "3.46"
    assert _fmt("machine_python_loop_s", 0.0172) == "17.20 ms"
