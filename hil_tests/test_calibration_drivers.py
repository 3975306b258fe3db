"""The calibration procedure through the drivers: the production CANopen bank drives the HIL world's
simulated CiA 402 drives into their stops, the stall is detected from the camera pose alone, no
position/velocity actual value is read, and a configuration the truth cannot reach is backed out of
and named instead of recorded."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from jointfree import load_robot
from jointfree.control.calibration.drive_procedure import PoseTrend, gray_order, record_in_hil_world
from jointfree.control.calibration.procedure import PAPER_POSE_NOISE, Truth, true_limit_configurations
from jointfree.control.kinematics.distance_leg import DistanceLegRobot

REAL_DATA_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


def cfg(name: str) -> np.ndarray:
    return np.array([c == "+" for c in name])


def test_gray_order_visits_every_configuration_flipping_one_leg_at_a_time() -> None:
    order = gray_order(6)
    assert len({tuple(c) for c in order}) == 64
    assert all(np.count_nonzero(a != b) == 1 for a, b in itertools.pairwise(order))


def test_pose_trend_sees_motion_and_stillness_through_paper_noise() -> None:
    rng = np.random.default_rng(0)
    for speed, expect_still in ((0.004, False), (0.0, True)):
        trend = PoseTrend(1.0)
        for k in range(51):
            t = 0.02 * k
            T = np.eye(4)
            T[:3, 3] = np.array([speed * t, 0.0, 0.6]) + rng.normal(0, PAPER_POSE_NOISE[0], 3)
            trend.add(t, T)
        v, _ = trend.slopes()
        assert (v < 1.5e-3) == expect_still, v


@pytest.mark.slow
@pytest.mark.skipif(not REAL_DATA_DIR.is_dir(), reason=f"real reference data not found at {REAL_DATA_DIR}")
def test_drive_into_stops_detect_stall_and_back_out_of_an_unreachable_configuration() -> None:
    nominal = load_robot("gough_stewart")
    assert isinstance(nominal, DistanceLegRobot)
    # "-++++-" is reachable; "-++-++" only for the nominal model: the true (real) hexapod meets a
    # singularity on the way (legs 4 and 6 flip), which the procedure must notice from the camera alone.
    rec, true_robot, forbidden = record_in_hil_world(
        nominal,
        truth="real",
        rng=np.random.default_rng(1),
        pose_noise=PAPER_POSE_NOISE,
        frames=20,
        configurations=[cfg("-++++-"), cfg("-++-++")],
    )
    assert all(not reads for reads in forbidden.values()), forbidden
    assert rec.joint_values is None  # nothing read a joint
    assert rec.labels == ["-++++-"]
    assert len(rec.skipped) == 1 and rec.skipped[0].startswith("-++-++: ")
    assert "predicted" not in rec.skipped[0]  # found on the robot, not by the nominal model
    # The recorded pose is the true pose of the plant with the legs at those stops, within noise.
    expected = true_limit_configurations(nominal, Truth("plant", true_robot, np.zeros(6)))
    T_true = expected.poses[expected.labels.index("-++++-")]
    err_m = float(np.linalg.norm(rec.poses[0][:3, 3] - T_true[:3, 3]))
    assert err_m < 5 * PAPER_POSE_NOISE[0] / np.sqrt(20) * np.sqrt(3), err_m
