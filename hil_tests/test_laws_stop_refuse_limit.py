"""Laws refuse what they cannot do, stop with a reason instead of moving wrongly, and keep limits."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from jointfree.control.kinematics.base import ParallelRobot, pose_from_rotvec
from jointfree.control.laws import (
    AdaptiveGain,
    ConditioningMonitor,
    ConstantGain,
    Limits,
    make_law,
    parse_gain,
)
from jointfree.control.laws.kinematic_sim import GeometricFeatureCamera, KinematicPlant, run_closed_loop
from jointfree.errors import ConfigError
from jointfree.robots import load_robot
from jointfree.vision.camera_setup import default_camera_setup
from jointfree.vision.features import Measurement


@pytest.fixture(scope="module")
def hexapod() -> tuple[ParallelRobot, Any]:
    robot = load_robot("gough_stewart")
    return robot, default_camera_setup(robot)


def test_leg_directions_are_refused_on_the_prrrp_naming_the_law() -> None:
    robot = load_robot("prrrp")
    with pytest.raises(ConfigError, match=r"law leg-direction.*cannot control.*rank 1 < 2"):
        make_law("leg-direction", robot, default_camera_setup(robot), robot.home_T)
    make_law("line", robot, default_camera_setup(robot), robot.home_T)  # the lines can


def test_bad_targets_and_mounts_are_config_errors(hexapod: tuple[ParallelRobot, Any]) -> None:
    robot, setup = hexapod
    far = robot.home_T.copy()
    far[2, 3] += 0.5
    with pytest.raises(ConfigError, match="law pose: target"):
        make_law("pose", robot, setup, far)
    with pytest.raises(ConfigError, match="unknown law"):
        make_law("visual-magic", robot, setup, robot.home_T)
    with pytest.raises(ConfigError, match="eye-to-hand"):
        make_law("leg-edge", robot, default_camera_setup(robot, mount="eye_in_hand"), robot.home_T)


def test_missing_or_non_finite_features_stop_with_zero_motion(hexapod: tuple[ParallelRobot, Any]) -> None:
    robot, setup = hexapod
    cam = GeometricFeatureCamera(robot, setup)
    m = cam.measure(robot.home_T @ pose_from_rotvec([0.01, 0, 0], [0, 0, 0.05]), 0.0)
    for name in ("pose", "leg-edge", "leg-direction", "line"):
        law = make_law(name, robot, setup, robot.home_T, gain=3.0)
        out = law.compute(Measurement(timestamp_s=0.0))
        assert out.stop_reason == "tracking_lost" and not np.any(out.qdot) and name in out.stop_message
        bad = Measurement(
            0.0, m.cam_T_pattern.copy(), m.edges.copy(), m.edge_valid, m.directions.copy(), m.moments.copy()
        )
        bad.edges[2, 1, 0] = np.nan
        bad.cam_T_pattern[0, 3] = np.inf
        out = law.compute(bad)
        assert out.stop_reason == "bad_measurement" and not np.any(out.qdot)
        assert law.compute(m).stop_reason is None  # and recovers on the next good frame


def test_leg_edge_servoing_survives_lost_edges_and_stops_when_too_few_remain(
    hexapod: tuple[ParallelRobot, Any],
) -> None:
    robot, setup = hexapod
    target = robot.home_T
    start = robot.home_T @ pose_from_rotvec([0.02, -0.01, 0.015], [0.05, 0.03, -0.1])
    # fewer legs → a worse-conditioned N (cond ~3500 here): thresholds above it, so that this test
    # is about the lost rows and not about the slowdown
    law = make_law("leg-edge", robot, setup, target, gain=4.0, monitor=ConditioningMonitor(1e4, 1e5))
    cam = GeometricFeatureCamera(robot, setup)
    plant = KinematicPlant(robot, start)
    for k in range(100):  # legs 2 and 5 hidden (paper 001 §8: occlusion), one edge of leg 0 lost
        m = cam.measure(plant.T, k * 0.02)
        m.edge_valid[[2, 5]] = False
        m.edge_valid[0, 1] = False
        m.edges[[2, 5]] = 0.0  # whatever an invalid edge holds must not matter
        out = law.compute(m)
        assert out.stop_reason is None, out.stop_message
        plant.advance(out.qdot, 0.02)
    pos = np.linalg.norm(plant.T[:3, 3] - target[:3, 3])
    assert pos < 1e-4
    m = cam.measure(plant.T, 2.0)
    m.edge_valid[:] = False
    assert law.compute(m).stop_reason == "tracking_lost"


def test_pose_estimate_from_the_legs_matches_the_truth(hexapod: tuple[ParallelRobot, Any]) -> None:
    robot, setup = hexapod
    cam = GeometricFeatureCamera(robot, setup)
    T_true = robot.home_T @ pose_from_rotvec([0.03, -0.02, 0.01], [0.1, -0.05, 0.12])
    for name in ("leg-edge", "leg-direction", "line"):
        out = make_law(name, robot, setup, robot.home_T).compute(cam.measure(T_true, 0.0))
        np.testing.assert_allclose(out.base_T_platform, T_true, atol=1e-9)


def test_monitor_slows_then_stops_near_the_hidden_robot_singularity() -> None:
    """Five-bar leg directions across the hidden robot's singularity (paper 003 §4.1, §5.2)."""
    robot = load_robot("five_bar")
    setup = default_camera_setup(robot)
    target = robot.pose([0.104, 0.036])
    # Here the hidden robot's singularity (A1B1 ∥ A2B2) lies next to leg 1's full stretch: a stop
    # threshold of 400 catches the first before the model runs out of reach of the second.
    monitor = ConditioningMonitor(interaction_slow=100.0, interaction_stop=400.0)
    law = make_law(
        "leg-direction",
        robot,
        setup,
        target,
        gain=5.0,
        limits=Limits(max_joint_velocity=2.0),
        monitor=monitor,
    )
    trace = run_closed_loop(
        law,
        KinematicPlant(robot, robot.home_T),
        GeometricFeatureCamera(robot, setup),
        duration_s=3.0,
        rate_hz=100,
        keep_outputs=True,
    )
    assert trace.stop_reason == "controller_singularity"
    assert "condition number" in trace.stop_message
    slowed = [o.slowdown for o in trace.outputs if 0 < o.slowdown < 1]
    assert slowed and min(slowed) < 0.5  # it slowed down before stopping
    assert np.all(np.abs(trace.qdot) <= 2.0 + 1e-12)


def test_monitor_thresholds() -> None:
    mon = ConditioningMonitor(interaction_slow=10, interaction_stop=100, dinv_slow=None, dinv_stop=50)
    assert mon.assess(5, 1) == (1.0, None, "")
    f, reason, _ = mon.assess(math.sqrt(1000), 1)
    assert reason is None and f == pytest.approx(0.5)
    assert mon.assess(100, 1)[1] == "controller_singularity"
    assert mon.assess(math.inf, 1)[1] == "controller_singularity"
    assert mon.assess(5, 60)[1] == "robot_singularity"
    with pytest.raises(ConfigError):
        ConditioningMonitor(interaction_slow=100, interaction_stop=10)


def test_limits_scale_the_whole_command_and_keep_its_direction(hexapod: tuple[ParallelRobot, Any]) -> None:
    robot, setup = hexapod
    start = robot.home_T @ pose_from_rotvec([0.03, 0.02, -0.02], [0.1, 0.05, 0.1])
    m = GeometricFeatureCamera(robot, setup).measure(start, 0.0)
    free = make_law("pose", robot, setup, robot.home_T, gain=8.0).compute(m)
    lim = Limits(max_joint_velocity=0.01, max_linear_velocity_m_s=0.05, max_angular_velocity_rad_s=0.2)
    out = make_law("pose", robot, setup, robot.home_T, gain=8.0, limits=lim).compute(m)
    assert np.max(np.abs(out.qdot)) <= 0.01 + 1e-12
    assert 0 < out.limit_scale < 1
    np.testing.assert_allclose(out.qdot, free.qdot * out.limit_scale, rtol=1e-12)
    np.testing.assert_allclose(out.twist, free.twist * out.limit_scale, rtol=1e-12)
    np.testing.assert_allclose(robot.dinv(out.base_T_platform) @ out.twist, out.qdot, atol=1e-12)


def test_acceleration_limit_ramps_the_command(hexapod: tuple[ParallelRobot, Any]) -> None:
    robot, setup = hexapod
    start = robot.home_T @ pose_from_rotvec([0.03, 0.0, 0.0], [0.0, 0.0, 0.1])
    law = make_law("pose", robot, setup, robot.home_T, gain=5.0, limits=Limits(max_joint_acceleration=0.5))
    trace = run_closed_loop(
        law, KinematicPlant(robot, start), GeometricFeatureCamera(robot, setup), duration_s=3.0, rate_hz=100
    )
    dq = np.diff(np.vstack([np.zeros(robot.n_legs), trace.qdot]), axis=0)
    assert np.max(np.abs(dq)) <= 0.5 * 0.01 + 1e-9
    assert trace.errors_to(robot.home_T)[0][-1] < 1e-3


def test_gains() -> None:
    g = AdaptiveGain(8.0, 0.8, 200.0)  # paper 000 §5.3
    assert g(0.0) == pytest.approx(8.0)
    assert g(1.0) == pytest.approx(0.8)
    assert g(0.005) == pytest.approx(0.8 + 7.2 * math.exp(-1.0))
    assert parse_gain(3.0) == ConstantGain(3.0)
    assert parse_gain(adaptive="8,0.8,200") == g
    for bad in (
        {"gain": -1.0},
        {"adaptive": "8,0.8"},
        {"adaptive": "a,b,c"},
        {"gain": 1.0, "adaptive": "1,1,1"},
    ):
        with pytest.raises(ConfigError):
            parse_gain(**bad)
