"""A NaN or inf pose is named as such by every model (IKM, D_inv, the laws' leg lines), never passed
on silently as NaN nor reported as a misleading "out of reach"; and the laws stop on it with that reason."""

from __future__ import annotations

import math

import numpy as np
import pytest

from jointfree.control.kinematics.base import ParallelRobot, require_finite
from jointfree.control.kinematics.planar_two_leg import PlanarTwoLegRobot
from jointfree.control.laws import make_law
from jointfree.control.laws.fastpath import CameraLegModel
from jointfree.control.laws.interaction import LineModel
from jointfree.control.laws.kinematic_sim import GeometricFeatureCamera
from jointfree.errors import JointfreeError, KinematicsError
from jointfree.robots import load_robot
from jointfree.vision.camera_setup import default_camera_setup

ROBOTS = ("gough_stewart", "par4", "five_bar", "prrrp", "cable_planar")


def _spoiled(robot: ParallelRobot) -> list[np.ndarray]:
    """Home with one entry NaN or ±inf: a translation, and a rotation entry the model reads."""
    out = []
    for (i, j), bad in (((0, 3), math.nan), ((1, 3), math.inf), ((0, 0), math.nan), ((1, 0), -math.inf)):
        T = robot.home_T.copy()
        T[i, j] = bad
        out.append(T)
    return out


@pytest.mark.parametrize("name", ROBOTS)
def test_every_model_names_a_non_finite_pose(name: str) -> None:
    robot = load_robot(name)
    setup = default_camera_setup(robot)
    cam_model = CameraLegModel(robot, np.linalg.inv(setup.base_T_cam), np.arange(robot.n_legs))
    for T in _spoiled(robot):
        features = (lambda T: cam_model.features(T, "edges"), LineModel(robot).jacobians)
        for model in (robot.ikm, robot.dinv, *features):
            # inf·0 in the camera transform warns before the check names the pose: expected here.
            with (
                np.errstate(invalid="ignore"),
                pytest.raises(KinematicsError, match=r"non-finite .*NaN or inf"),
            ):
                model(T)
    assert np.all(np.isfinite(robot.dinv(robot.home_T)))  # the check does not fire on a good pose


@pytest.mark.parametrize("name", ["five_bar", "prrrp"])
def test_planar_ikm_names_a_non_finite_point_not_out_of_reach(name: str) -> None:
    robot = load_robot(name)
    assert isinstance(robot, PlanarTwoLegRobot)
    x, y = robot.home_T[:2, 3].tolist()
    for bad in ((math.nan, y), (x, math.inf)):
        with pytest.raises(KinematicsError, match=r"non-finite end-effector point C") as info:
            robot.ikm_xy(*bad)
        assert "reach" not in str(info.value) and "farther" not in str(info.value)


def test_require_finite_passes_large_finite_values_whose_sum_overflows() -> None:
    require_finite("r", "pose", [1e308, 1e308, -1.0])  # the sum is inf, every entry finite
    with pytest.raises(KinematicsError, match=r"r: non-finite pose \(1 of 5 entries NaN or inf\)"):
        require_finite("r", "pose", [0.0, 1.0, math.nan, 2.0, 3.0])


@pytest.mark.parametrize("name", ROBOTS)
def test_leg_laws_stop_on_a_non_finite_pose_estimate_saying_so(name: str) -> None:
    """A corrupted warm start (the estimate's state NaN): a kinematics stop naming the non-finite
    pose, zero motion, and the estimate reset (the next frame cold-starts and moves again)."""
    robot = load_robot(name)
    setup = default_camera_setup(robot)
    m = GeometricFeatureCamera(robot, setup).measure(robot.home_T, 0.0)
    ran = 0
    for law_name in ("leg-direction", "leg-edge", "line"):
        try:
            law = make_law(law_name, robot, setup, robot.home_T)
        except JointfreeError:
            continue  # refused at construction (leg directions on the PRRRP), tested elsewhere
        law._T_est = np.full((4, 4), math.nan)
        out = law.compute(m)
        assert out.stop_reason == "kinematics"
        assert "non-finite pose" in (out.stop_message or "")
        assert not np.any(out.qdot)
        assert law.compute(m).stop_reason is None
        ran += 1
    assert ran >= 2


def test_leg_laws_refuse_a_non_finite_initial_guess() -> None:
    robot = load_robot("gough_stewart")
    guess = robot.home_T.copy()
    guess[2, 3] = math.nan
    with pytest.raises(JointfreeError, match="initial_guess_T"):
        make_law("leg-edge", robot, default_camera_setup(robot), robot.home_T, initial_guess_T=guess)


def test_pose_estimate_names_non_finite_model_features() -> None:
    """A model giving NaN features (none of the shipped ones does at a finite pose: they raise first)
    stops the estimate saying so, not as a misfit "RMS residual nan"."""
    from jointfree.control.laws.base import STOP_POSE_ESTIMATE, StepFailure

    robot = load_robot("gough_stewart")
    law = make_law("leg-direction", robot, default_camera_setup(robot), robot.home_T)
    k, dof = 3 * robot.n_legs, robot.dof

    def nan_model(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.full(k, math.nan), np.full((k, dof), math.nan)

    with pytest.raises(StepFailure, match="the robot model gave non-finite leg directions") as info:
        law.estimate_pose(nan_model, np.zeros(k), None, "leg directions")
    assert info.value.reason == STOP_POSE_ESTIMATE
    assert law._T_est is None
