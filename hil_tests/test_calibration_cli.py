"""``jointfree calibrate`` through ``jointfree.cli.main``: the JSON of issue 8, a calibrated robot file the
loop can load, recorded data in and out, and bad input → exit 2 with one line, no traceback."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from jointfree import load_robot
from jointfree.cli import main
from jointfree.control.kinematics.distance_leg import DistanceLegRobot

REAL_DATA_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
needs_real = pytest.mark.skipif(
    not REAL_DATA_DIR.is_dir(), reason=f"real reference data not found at {REAL_DATA_DIR}"
)


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


@needs_real
def test_json_has_the_issue_keys_and_out_file_loads(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    out_file = tmp_path / "calibrated.toml"
    code, out, err = run(
        capsys, "calibrate", "--sim", "--method", "pairs", "--truth", "real", "--frames", "100", "--seed", "4",
        "--json", "--out", str(out_file),
    )  # fmt: skip
    assert code == 0, err
    report = json.loads(out)
    for key in ("method", "n_configurations", "residual_rms", "legs", "max_error_vs_truth_m"):
        assert key in report
    assert report["method"] == "pairs"
    assert len(report["legs"]) == 6
    for i, leg in enumerate(report["legs"], start=1):
        assert leg["leg"] == i
        for key in ("A", "B", "A_std_m", "B_std_m"):
            assert len(leg[key]) == 3 and all(isinstance(v, float) for v in leg[key])
    robot = load_robot(out_file)
    assert isinstance(robot, DistanceLegRobot)
    np.testing.assert_allclose(robot.base_joints_m, [leg["A"] for leg in report["legs"]], atol=1e-12)
    np.testing.assert_allclose(robot.platform_joints_m, [leg["B"] for leg in report["legs"]], atol=1e-12)
    # The identified stop lengths replace the nominal limits, per leg.
    assert robot.joint_limits.shape == (6, 2) and not np.allclose(robot.joint_limits, robot.joint_limits[0])


@needs_real
def test_table_output_names_skipped_configurations(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "calibrate", "--sim", "--method", "joint-values", "--frames", "20")
    assert code == 0
    assert "joint-values calibration from" in out and "skipped" in out and "error vs truth" in out


def test_record_then_calibrate_from_the_recording(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    rec = tmp_path / "rec.json"
    code, out, err = run(
        capsys, "calibrate", "--sim", "--truth", "nominal", "--method", "pairs", "--frames", "50", "--json",
        "--record", str(rec),
    )  # fmt: skip
    assert code == 0, err
    sim_report = json.loads(out)
    code, out, err = run(capsys, "calibrate", "--data", str(rec), "--method", "pairs", "--json")
    assert code == 0, err
    data_report = json.loads(out)
    assert "max_error_vs_truth_m" not in data_report  # no truth outside the simulator
    np.testing.assert_allclose(
        [leg["A"] for leg in data_report["legs"]], [leg["A"] for leg in sim_report["legs"]], atol=1e-12
    )


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["calibrate", "--method", "pairs"], "calibrating real hardware is not wired yet"),
        (
            ["calibrate", "--sim", "--drivers", "--method", "joint-values"],
            "not available through the drivers",
        ),
        (["calibrate", "--sim", "--method", "pairs", "--frames", "0"], "--frames: expected an integer >= 1"),
        (
            ["calibrate", "--sim", "--method", "pairs", "--pose-noise", "0.001"],
            "--pose-noise: expected 2 numbers",
        ),
        (
            ["calibrate", "--sim", "--method", "pairs", "--pose-noise=-1,0"],
            "--pose-noise: expected two numbers >= 0",
        ),
        (
            ["calibrate", "--sim", "--method", "pairs", "--robot", "five_bar"],
            "implemented for distance-leg robots",
        ),
        (
            ["calibrate", "--sim", "--method", "pairs", "--robot", "cable_planar", "--truth", "nominal"],
            "redundant",
        ),
        (
            ["calibrate", "--sim", "--method", "rough-limits", "--rough-limit-std=-0.001"],
            "--rough-limit-std: expected a number >= 0",
        ),
        (["calibrate", "--method", "pairs", "--data", "/nonexistent/rec.json"], "no such file"),
        (["calibrate", "--sim", "--method", "pairs", "--robot", "nope"], "not a shipped robots config"),
    ],
)
def test_bad_input_exits_2_with_one_line(
    capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    code, out, err = run(capsys, *argv)
    assert code == 2
    assert message in err
    assert "Traceback" not in out + err
    assert len(err.strip().splitlines()) == 1


def test_unknown_method_is_an_argparse_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["calibrate", "--sim", "--method", "magic"])
    assert info.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


@needs_real
def test_rough_limit_prior_enters_the_reported_std_and_the_bias_is_named(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The rough limits' prior σ is the user's to state: a tighter prior gives smaller reported stds, and
    the data's contradiction of the assumed limits is said in the table output."""
    stds = {}
    for prior in ("0.0005", "0.005"):
        code, out, err = run(
            capsys, "calibrate", "--sim", "--method", "rough-limits", "--truth", "real", "--frames", "50",
            "--rough-limit-std", prior, "--json",
        )  # fmt: skip
        assert code == 0, err
        report = json.loads(out)
        assert report["model_bias"]["prior_std"] == pytest.approx(float(prior))
        stds[prior] = report["max_std_m"]
    assert stds["0.0005"] < stds["0.005"]
    code, out, err = run(
        capsys, "calibrate", "--sim", "--method", "rough-limits", "--truth", "real", "--frames", "50"
    )
    assert code == 0, err
    assert "contradict the assumed limits" in out
