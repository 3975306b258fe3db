"""Issue 8 §4 a–c in simulation: true geometry = the real hexapod, config = nominal, paper 000's pose
noise (0.5 mm, 1 mrad per frame), the default frames and the shipped leg-length limits."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from jointfree import load_robot
from jointfree.control.calibration.procedure import DEFAULT_FRAMES, PAPER_POSE_NOISE
from jointfree.control.calibration.run import CalibrationRun, run_calibration, solve
from jointfree.control.kinematics.distance_leg import DistanceLegRobot

REAL_DATA_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


@pytest.fixture(scope="module")
def pairs_run() -> CalibrationRun:
    if not REAL_DATA_DIR.is_dir():
        pytest.skip(f"real reference data not found at {REAL_DATA_DIR}")
    robot = load_robot("gough_stewart")
    return run_calibration(
        robot, "pairs", sim=True, truth="real", pose_noise=PAPER_POSE_NOISE, frames=DEFAULT_FRAMES, seed=0
    )


def test_a_pairs_and_joint_values_agree_within_0_3_mm(pairs_run: CalibrationRun) -> None:
    """Same recorded configurations, two methods: paper 000 found < 0.3 mm on its real hexapod."""
    nominal = load_robot("gough_stewart")
    assert isinstance(nominal, DistanceLegRobot)
    jv = solve(pairs_run.recording, nominal, "joint-values")
    dA, dB = pairs_run.result.errors_vs(jv.base_joints_m, jv.platform_joints_m)
    assert max(dA.max(), dB.max()) <= 3e-4, (dA, dB)


def test_b_every_joint_centre_lies_within_3_reported_std_of_the_truth(pairs_run: CalibrationRun) -> None:
    truth = pairs_run.truth
    assert truth is not None
    res = pairs_run.result
    zA = np.abs(res.base_joints_m - truth.robot.base_joints_m) / res.base_std_m
    zB = np.abs(res.platform_joints_m - truth.robot.platform_joints_m) / res.platform_std_m
    assert zA.max() <= 3 and zB.max() <= 3, (zA.max(), zB.max())


def test_c_largest_error_vs_truth_is_at_most_0_5_mm(pairs_run: CalibrationRun) -> None:
    report = pairs_run.report
    assert report["max_error_vs_truth_m"] <= 5e-4
    # …and the calibration is worth it: the nominal model is off by more than 4 mm.
    assert report["nominal_max_error_vs_truth_m"] > 4e-3


def test_unreachable_configurations_are_skipped_and_named(pairs_run: CalibrationRun) -> None:
    report = pairs_run.report
    assert report["n_configurations"] + len(report["skipped"]) == 64
    assert report["n_configurations"] >= 16  # ±50 mm stroke: most combinations cross a singularity
    for entry in report["skipped"]:
        name, reason = entry.split(": ", 1)
        assert len(name) == 6 and set(name) <= {"+", "-"} and "singular" in reason
