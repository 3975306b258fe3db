"""Every law drives the true robot to the target from the measurement alone (fast kinematic loop).

Noise-free geometric features: the laws must converge exponentially, e^(−λt) (paper 000 eq 13,
paper 001 eq 37, paper 003 eqs 30/44). The law is given a robot model and the camera extrinsics; the
plant and the feature camera hold the truth.
"""

from __future__ import annotations

import numpy as np
import pytest

from jointfree.control.kinematics.base import ParallelRobot, inverse_pose, pose_from_rotvec
from jointfree.control.laws import CameraExtrinsics, make_law
from jointfree.control.laws.kinematic_sim import GeometricFeatureCamera, KinematicPlant, run_closed_loop
from jointfree.robots import load_robot
from jointfree.vision.camera_setup import default_camera_setup

CASES = [
    ("gough_stewart", "pose"),
    ("gough_stewart", "leg-direction"),
    ("gough_stewart", "leg-edge"),
    ("gough_stewart", "line"),
    ("par4", "pose"),
    ("par4", "leg-edge"),
    ("par4", "line"),
    ("five_bar", "leg-direction"),
    ("five_bar", "line"),
    ("five_bar", "leg-edge"),
    ("prrrp", "line"),
    ("cable_planar", "leg-edge"),
]


def _offset(robot: ParallelRobot, scale: float) -> np.ndarray:
    half = robot.workspace_half_range()
    return scale * half * np.array([1.0, -0.7, 0.5, 0.8, -0.6, 0.4][: robot.dof])


@pytest.mark.parametrize(("robot_name", "law_name"), CASES)
def test_law_converges_exponentially(robot_name: str, law_name: str) -> None:
    robot = load_robot(robot_name)
    setup = default_camera_setup(robot)
    home = robot.components(robot.home_T)
    start = robot.pose(home + _offset(robot, 0.25))
    target = robot.pose(home - _offset(robot, 0.15))
    opts = {} if law_name == "pose" else {"initial_guess_T": robot.home_T}
    lam = 4.0
    law = make_law(law_name, robot, setup, target, gain=lam, **opts)
    trace = run_closed_loop(
        law, KinematicPlant(robot, start), GeometricFeatureCamera(robot, setup), duration_s=1.5, rate_hz=50
    )
    assert trace.stop_reason is None, trace.stop_message
    pos, rot = trace.errors_to(target)
    assert pos[0] > 0.01
    # at t = 1.5 s, e^(−6) ≈ 0.25 % of the start is left; allow for the non-linear transient
    assert pos[-1] < 0.02 * pos[0]
    assert rot[-1] < 0.02 * max(rot[0], 1e-3) + 1e-6
    # the law's own error decreases monotonically after the first frames (no oscillation)
    en = trace.error_norm
    assert np.all(np.diff(en[2:]) <= 1e-9 + 1e-3 * en[2:-1])


def test_pose_servoing_eye_in_hand_converges_on_a_screw() -> None:
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot, mount="eye_in_hand")
    start = robot.home_T @ pose_from_rotvec([0.02, -0.015, 0.01], [0.05, -0.04, 0.2])
    target = robot.home_T
    law = make_law("pose", robot, setup, target, gain=3.0)
    assert law.camera.mount == "eye_in_hand"
    trace = run_closed_loop(
        law, KinematicPlant(robot, start), GeometricFeatureCamera(robot, setup), duration_s=2.0, rate_hz=100
    )
    pos, rot = trace.errors_to(target)
    assert pos[-1] < 0.005 * pos[0] and rot[-1] < 0.005 * rot[0]
    # decoupled: the error seen from the current frame keeps its direction (paper 000 §3); the
    # 100 Hz zero-order hold turns the frame within a period, a second-order departure only
    t0 = (inverse_pose(start) @ target)[:3, 3]
    worst = 0.0
    for T in trace.base_T_platform[:100]:
        t = (inverse_pose(T) @ target)[:3, 3]
        worst = max(
            worst, float(np.arccos(min(1.0, np.dot(t, t0) / (np.linalg.norm(t) * np.linalg.norm(t0)))))
        )
    assert worst < 0.01


def test_desired_features_are_what_the_camera_measures_at_the_target() -> None:
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    target = robot.home_T @ pose_from_rotvec([0.01, 0.0, -0.01], [0.0, 0.05, 0.0])
    m = GeometricFeatureCamera(robot, setup).measure(target, 0.0)
    np.testing.assert_allclose(
        make_law("leg-edge", robot, setup, target).desired_features, m.edges, atol=1e-12
    )
    np.testing.assert_allclose(
        make_law("leg-direction", robot, setup, target).desired_features[:, 0], m.directions, atol=1e-12
    )
    np.testing.assert_allclose(
        make_law("pose", robot, setup, target).desired_features, m.cam_T_pattern, atol=1e-12
    )
    # at the target every law commands (almost) nothing
    for name in ("pose", "leg-direction", "leg-edge", "line"):
        out = make_law(name, robot, setup, target, gain=5.0).compute(m)
        assert out.stop_reason is None and np.max(np.abs(out.qdot)) < 1e-9


def test_plain_extrinsics_work_without_a_camera_setup() -> None:
    robot = load_robot("five_bar")
    base_T_cam = np.diag([1.0, -1.0, -1.0, 1.0])
    base_T_cam[:3, 3] = [0.0, 0.15, 1.0]
    ext = CameraExtrinsics(base_T_cam=base_T_cam)
    target = robot.pose([0.05, 0.15])
    law = make_law("line", robot, ext, target, gain=5.0)
    trace = run_closed_loop(
        law, KinematicPlant(robot, robot.home_T), GeometricFeatureCamera(robot, ext), duration_s=2.0
    )
    assert trace.errors_to(target)[0][-1] < 1e-4


def test_same_seed_same_run() -> None:
    robot = load_robot("five_bar")
    setup = default_camera_setup(robot)
    target = robot.pose([0.05, 0.15])

    def once() -> np.ndarray:
        law = make_law("leg-direction", robot, setup, target, gain=5.0)
        cam = GeometricFeatureCamera(robot, setup, pixel_noise_px=0.5, rng=np.random.default_rng(7))
        return run_closed_loop(law, KinematicPlant(robot, robot.home_T), cam, duration_s=0.5).qdot

    np.testing.assert_array_equal(once(), once())


def test_leg_edge_servoing_in_the_image_frame_converges() -> None:
    """Paper 001 §6 servos the edges in the (pixel) image frame; here in paper 003's conditioned pixels."""
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    K = setup.model.conditioning_matrix() @ setup.model.K
    start = robot.home_T @ pose_from_rotvec([0.02, 0.01, -0.015], [-0.05, 0.04, 0.12])
    law = make_law("leg-edge", robot, setup, robot.home_T, gain=4.0, image_K=K)
    trace = run_closed_loop(
        law, KinematicPlant(robot, start), GeometricFeatureCamera(robot, setup), duration_s=1.5, rate_hz=50
    )
    assert trace.stop_reason is None, trace.stop_message
    pos, rot = trace.errors_to(robot.home_T)
    assert pos[-1] < 0.01 * pos[0] and rot[-1] < 0.01 * rot[0]
