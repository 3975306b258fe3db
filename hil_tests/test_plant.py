"""The plant integrates the actuators' real velocities, stops hard at limits and poses by the TRUE geometry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from jointfree.control.kinematics.base import ParallelRobot
from jointfree.errors import ConfigError, KinematicsError
from jointfree.robots import load_robot
from jointfree.sim_backends.effects import EffectSpec
from jointfree.sim_backends.plant import Plant


@pytest.fixture(scope="module")
def hexapod() -> ParallelRobot:
    return load_robot("gough_stewart")


def test_joints_integrate_commands_and_pose_follows_by_fk(hexapod: ParallelRobot) -> None:
    plant = Plant(hexapod)
    q0 = plant.q
    v = np.array([0.01, -0.01, 0.005, 0.0, -0.005, 0.002])
    plant.run(v, 0.2)
    assert plant.t_s == pytest.approx(0.2)
    np.testing.assert_allclose(plant.q, q0 + v * 0.2, atol=1e-12)
    T = plant.true_pose()
    np.testing.assert_allclose(hexapod.ikm(T), plant.q, atol=1e-9)


def test_effects_act_between_command_and_joint(hexapod: ParallelRobot) -> None:
    plant = Plant(hexapod, effects=[EffectSpec("gain", 2, 0.5), EffectSpec("deadband", 3, 0.004)])
    q0 = plant.q
    plant.run(np.full(6, 0.01), 0.1)
    dq = plant.q - q0
    np.testing.assert_allclose(dq, [0.001, 0.0005, 0.0006, 0.001, 0.001, 0.001], atol=1e-12)


def test_real_truth_differs_from_nominal(hexapod: ParallelRobot, real_data_dir: Path) -> None:
    plant = Plant(hexapod, truth="real")
    import json

    lo_real = np.asarray(json.loads((real_data_dir / "hexapod_geometry.json").read_text())["lo_real"]) / 1000
    np.testing.assert_allclose(plant.q, lo_real, atol=1e-12)
    T = plant.true_pose()
    # The true geometry explains the true joints; the nominal one is off by millimetres.
    np.testing.assert_allclose(plant.truth.ikm(T), plant.q, atol=1e-9)
    nominal_error = np.abs(hexapod.ikm(T) - plant.q)
    assert 0.5e-3 < nominal_error.max() < 20e-3
    # Warm-started FK keeps tracking while the legs move.
    plant.run(np.array([0.01, 0.0, -0.01, 0.0, 0.01, 0.0]), 0.5)
    np.testing.assert_allclose(plant.truth.ikm(plant.true_pose()), plant.q, atol=1e-9)


def test_real_truth_only_for_its_hexapod(real_data_dir: Path) -> None:
    with pytest.raises(ConfigError, match="only for the hexapod"):
        Plant(load_robot("cable_planar"), truth="real")


def test_hard_stop_holds_reports_once_and_releases(hexapod: ParallelRobot) -> None:
    plant = Plant(hexapod)
    hi = hexapod.joint_limits[0, 1]
    v = np.zeros(6)
    v[0] = 0.02
    hits = plant.run(v, 3.0)  # 50 mm to the stop at 20 mm/s: arrives after 2.5 s, then pushes
    assert [(h.actuator, h.side) for h in hits] == [(1, "upper")]
    assert hits[0].speed == pytest.approx(0.02)
    assert hits[0].t_s == pytest.approx((hi - plant.q0[0]) / 0.02, abs=2e-3)
    assert plant.q[0] == hi
    assert plant.at_stop.tolist() == [1, 0, 0, 0, 0, 0]
    plant.run(-v, 0.1)
    assert plant.q[0] == pytest.approx(hi - 0.002, abs=1e-12)
    assert plant.at_stop[0] == 0
    assert len(plant.stop_hits) == 1


def test_hard_stop_with_backlash_loses_the_play_on_reversal(hexapod: ParallelRobot) -> None:
    b = 0.0008
    plant = Plant(hexapod, effects=[EffectSpec("backlash", 1, b)])
    hi = hexapod.joint_limits[0, 1]
    v = np.zeros(6)
    v[0] = 0.02
    plant.run(v, 3.0)  # pressed into the stop: the motor is b/2 beyond the joint, not further
    assert plant.q[0] == hi
    assert plant.motor_q[0] == pytest.approx(hi + b / 2)
    plant.run(-v, 0.1)  # 2 mm of motor travel back, b of it lost in the play
    assert plant.q[0] == pytest.approx(hi - (0.002 - b), abs=1e-12)


def test_same_inputs_same_run(hexapod: ParallelRobot) -> None:
    rng = np.random.default_rng(11)
    cmds = rng.uniform(-0.02, 0.02, size=(40, 6))
    fx = [EffectSpec("lag", None, 0.01), EffectSpec("backlash", None, 3e-4)]
    runs = []
    for _ in range(2):
        plant = Plant(hexapod, effects=fx)
        poses = []
        for c in cmds:
            plant.run(c, 0.01)
            poses.append(plant.true_pose())
        runs.append((plant.q, np.stack(poses)))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])


def test_initial_joints_outside_stops_are_refused(hexapod: ParallelRobot) -> None:
    with pytest.raises(KinematicsError, match="outside the hard stops"):
        Plant(hexapod, q0=np.full(6, 0.7))


def test_step_many_equals_single_steps_and_stops_before_a_hard_stop(hexapod: ParallelRobot) -> None:
    specs = [
        EffectSpec("delay", None, 0.002),
        EffectSpec("lag", None, 0.01),
        EffectSpec("backlash", 2, 0.0005),
    ]
    q0 = hexapod.ikm(hexapod.home_T)
    q0[0] = hexapod.joint_limits[0, 1] - 0.0003  # 0.3 mm below the upper stop
    single, many = Plant(hexapod, effects=specs, q0=q0), Plant(hexapod, effects=specs, q0=q0)
    v = np.array([0.01, -0.004, 0.002, 0.0, 0.003, -0.002])
    taken = many.step_many(v, 60)
    for _ in range(taken):
        assert single.step(v) == []
    # Free motion until the step in which leg 1 would pass its stop: that step is left to step().
    assert 0 < taken < 60
    np.testing.assert_array_equal(many.q, single.q)
    np.testing.assert_array_equal(many.qdot, single.qdot)
    assert many.t_s == single.t_s
    hits = many.step(v)
    assert [h.actuator for h in hits] == [1] and single.step(v) == hits
    assert many.step_many(v, 10) == 0  # a joint held at its stop: no batching
    np.testing.assert_allclose(hexapod.ikm(many.true_pose()), many.q, atol=1e-9)
