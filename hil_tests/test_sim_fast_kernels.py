"""The simulator's compiled kernels (issue 11) compute what the numpy code they replaced computes.

* the distance-leg robots' Newton FK (``control/kinematics/fk_kernel.py``) — the reference
  ``ParallelRobot.fkm_solve``: the same iterations, the same pose to rounding, and on any failure the
  reference's own result and reason;
* the actuator effects' steps (``effects._run_steps``) — ``ActuatorEffects.step``, bit for bit, held
  or per-step commands, with the fast loop plant's hard stops (its stepwise loop);
* the geometric camera's leg lines and limb edges (``kinematic_sim._leg_features``) — ``LineModel``,
  ``transform_lines`` and ``edges_from_lines``, to rounding, and the reference's error where it raises;
* the fast closed loop as a whole — the same trajectory as with every reference path.

No timing is asserted (``jointfree bench --only sim_realtime`` measures the speed).
"""

from __future__ import annotations

import types
from dataclasses import replace

import numpy as np
import pytest

from jointfree import load_robot
from jointfree.control.kinematics.base import ParallelRobot
from jointfree.control.kinematics.distance_leg import PLANAR_AXES, DistanceLegRobot
from jointfree.control.laws.kinematic_sim import GeometricFeatureCamera, KinematicPlant, run_closed_loop
from jointfree.control.runner import SimConfig, build_law, pose_estimator, prepare_sim
from jointfree.errors import KinematicsError
from jointfree.sim_backends.effects import ActuatorEffects, EffectSpec

HEXAPOD = "gough_stewart"
ALL_EFFECTS = [
    EffectSpec("delay", None, 0.0035),
    EffectSpec("lag", None, 0.02),
    EffectSpec("lag", 2, 0.005),
    EffectSpec("gain", 2, 0.8),
    EffectSpec("deadband", None, 1e-4),
    EffectSpec("saturation", None, 0.045),
    EffectSpec("backlash", None, 2e-4),
]


def _hexapod() -> DistanceLegRobot:
    robot = load_robot(HEXAPOD)
    assert isinstance(robot, DistanceLegRobot)
    return robot


def _reference_fk(robot: ParallelRobot) -> ParallelRobot:
    """The same robot whose FK always takes the reference iterations (ParallelRobot's)."""
    ref = replace(robot)
    ref.fkm_solve = types.MethodType(ParallelRobot.fkm_solve, ref)  # type: ignore[method-assign]
    ref.fkm = types.MethodType(ParallelRobot.fkm, ref)  # type: ignore[method-assign]
    return ref


# -- FK ------------------------------------------------------------------------------------------------
def test_compiled_fk_takes_the_reference_iterations_to_the_same_pose() -> None:
    robot = _hexapod()
    rng = np.random.default_rng(2)
    for T in robot.sample_poses(rng, 60):
        q = robot.ikm(T)
        # a warm start (the plant's: last frame's pose) and a cold one (home)
        for guess in (robot.move(T, rng.normal(0.0, 3e-3, 6)), None):
            fast = robot.fkm_solve(q, guess)
            ref = ParallelRobot.fkm_solve(robot, q, guess)
            assert fast.converged and ref.converged
            assert fast.iterations == ref.iterations
            np.testing.assert_allclose(fast.T, ref.T, rtol=0, atol=1e-12)
            assert fast.residual < 1e-12
            np.testing.assert_array_equal(robot.fkm(q, guess), fast.T)


def test_compiled_fk_failures_are_the_references() -> None:
    robot = _hexapod()
    q_home = robot.ikm(robot.home_T)
    cases = [
        (q_home + np.array([3.0, 0, 0, 0, 0, 0]), None),  # no pose stretches one leg 3 m
        (np.full(6, 0.05), None),  # too short to close any chain
        (q_home, np.full((4, 4), np.nan)),  # a non-finite guess
        (q_home, np.zeros((4, 4))),  # a degenerate guess: every platform joint at the origin
    ]
    for q, guess in cases:
        fast = robot.fkm_solve(q, guess)
        ref = ParallelRobot.fkm_solve(robot, q, guess)
        assert (fast.converged, fast.iterations, fast.reason) == (ref.converged, ref.iterations, ref.reason)
        np.testing.assert_array_equal(fast.T, ref.T)
    with pytest.raises(KinematicsError, match="finite"):
        robot.fkm(np.array([0.6, 0.6, np.nan, 0.6, 0.6, 0.6]))
    # a tighter iteration budget is the reference's too
    q = robot.ikm(robot.sample_poses(np.random.default_rng(4), 1)[0])
    fast, ref = robot.fkm_solve(q, max_iter=2), ParallelRobot.fkm_solve(robot, q, max_iter=2)
    assert (fast.converged, fast.iterations) == (ref.converged, ref.iterations)


def test_compiled_fk_follows_replaced_joints_and_planar_axes() -> None:
    robot = _hexapod()
    rng = np.random.default_rng(8)
    T = robot.sample_poses(rng, 1)[0]
    shifted = robot.with_joints(
        robot.base_joints_m + rng.normal(0.0, 2e-3, (6, 3)),
        robot.platform_joints_m + rng.normal(0.0, 2e-3, (6, 3)),
    )
    robot.fkm(robot.ikm(T), T)  # the kernel's arrays of the nominal joints are now cached …
    robot.base_joints_m = shifted.base_joints_m  # … and replaced in place
    robot.platform_joints_m = shifted.platform_joints_m
    q = shifted.ikm(T)
    np.testing.assert_allclose(
        robot.fkm(q, robot.home_T), ParallelRobot.fkm(shifted, q, shifted.home_T), atol=1e-12
    )
    # A planar 3-leg distance robot (as many legs as its 3 DOF): the kernel's axis selection.
    A = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, 0.9, 0.0]])
    B = np.array([[-0.1, -0.05, 0.0], [0.1, -0.05, 0.0], [0.0, 0.1, 0.0]])
    planar = DistanceLegRobot(
        name="planar3",
        kind="cable_planar",
        joint_limits=np.tile([0.05, 2.0], (3, 1)),
        leg_radius_m=0.005,
        home_T=np.eye(4),
        twist_axes=PLANAR_AXES,
        base_joints_m=A,
        platform_joints_m=B,
    )
    planar.home_T = planar.pose([0.5, 0.35, 0.1])
    for comp in ([0.45, 0.3, 0.15], [0.55, 0.4, -0.1]):
        q = planar.ikm(planar.pose(comp))
        guess = planar.pose(np.add(comp, (4e-3, -3e-3, 0.01)))  # near: this assembly mode
        fast, ref = planar.fkm_solve(q, guess), ParallelRobot.fkm_solve(planar, q, guess)
        assert fast.converged and ref.converged and fast.iterations == ref.iterations
        np.testing.assert_allclose(fast.T, planar.pose(comp), atol=1e-12)
        np.testing.assert_allclose(fast.T, ref.T, atol=1e-12)


# -- effects -------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "specs", [[EffectSpec("deadband", None, 2e-4)], ALL_EFFECTS], ids=["friction", "all"]
)
def test_compiled_effect_steps_are_bit_identical_to_step(specs: list[EffectSpec]) -> None:
    single, many = ActuatorEffects(specs, 6), ActuatorEffects(specs, 6)
    rng = np.random.default_rng(5)
    for _ in range(30):
        k = int(rng.integers(1, 40))
        cmd = rng.normal(0.0, 0.01, 6) if rng.random() < 0.5 else rng.normal(0.0, 0.01, (k, 6))
        expected = np.array([single.step(c) for c in np.broadcast_to(cmd, (k, 6))])
        np.testing.assert_array_equal(many.step_many(cmd, k), expected)
        for a, b in zip(many.snapshot()[2:], single.snapshot()[2:]):  # lag states, motor, joint
            np.testing.assert_array_equal(a, b)
    # The delay rings hold the same commands (the compiled steps keep step()'s ring and head).
    np.testing.assert_array_equal(
        many.step_many(np.zeros(6), 8), [single.step(np.zeros(6)) for _ in range(8)]
    )
    # Non-finite commands take step() itself: NaN goes where step() sends it.
    bad = np.array([np.nan, 0.0, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(many.step_many(bad, 3), [single.step(bad) for _ in range(3)])


def test_compiled_plant_steps_hold_hard_stops_as_the_stepwise_loop() -> None:
    robot = _hexapod()
    fast = KinematicPlant(robot, robot.home_T, effects=ALL_EFFECTS)
    slow = KinematicPlant(robot, robot.home_T, effects=ALL_EFFECTS)
    slow._advance_compiled = lambda *_: False  # type: ignore[method-assign]  # the stepwise loop
    lo, hi = robot.joint_limits[:, 0], robot.joint_limits[:, 1]
    at_stop = 0
    for k in range(120):
        c = np.zeros(6)
        c[0] = 0.06 if k < 60 else -0.06  # leg 1 to its upper stop, pushing there, then back
        c[3] = -0.06 if 30 <= k < 90 else 0.02  # leg 4 to its lower stop
        fast.advance(c, 1 / 30)
        slow.advance(c, 1 / 30)
        at_stop += int(fast.q[0] == hi[0]) + int(fast.q[3] == lo[3])
        np.testing.assert_array_equal(fast.q, slow.q)
        assert fast.effects is not None and slow.effects is not None
        np.testing.assert_array_equal(fast.effects.motor_m, slow.effects.motor_m)
        np.testing.assert_array_equal(fast.effects.joint_m, slow.effects.joint_m)
        np.testing.assert_array_equal(fast.T, slow.T)
    assert at_stop > 20  # both stops were reached and held, with the play and the filters running


# -- camera --------------------------------------------------------------------------------------------
def _hexapod_setup() -> tuple[DistanceLegRobot, object]:
    prep = prepare_sim(SimConfig(robot=HEXAPOD, law="leg-edge", camera="geometric"))
    assert isinstance(prep.robot, DistanceLegRobot)
    return prep.robot, prep.setup


def test_compiled_camera_features_equal_the_line_model_path() -> None:
    robot, setup = _hexapod_setup()
    fast = GeometricFeatureCamera(robot, setup, pose_noise=(5e-4, 1e-3), rng=np.random.default_rng(3))
    ref = GeometricFeatureCamera(robot, setup, pose_noise=(5e-4, 1e-3), rng=np.random.default_rng(3))
    assert fast.compiled_path()
    ref.allow_compiled = False  # the reference: LineModel, transform_lines, edges_from_lines
    for T in robot.sample_poses(np.random.default_rng(6), 50):
        a, b = fast.measure(T, 0.25), ref.measure(T, 0.25)
        np.testing.assert_array_equal(a.cam_T_pattern, b.cam_T_pattern)  # same pose noise stream
        for name in ("edges", "directions", "moments"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-14)
        np.testing.assert_array_equal(a.edge_valid, b.edge_valid)
        assert a.timestamp_s == b.timestamp_s == 0.25
    # Where the reference raises, so does the camera, with its message.
    bad = robot.home_T.copy()
    bad[0, 3] = np.nan
    with pytest.raises(KinematicsError) as ref_err:
        ref.measure(bad, 0.0)
    with pytest.raises(KinematicsError, match="non-finite") as fast_err:
        fast.measure(bad, 0.0)
    assert str(fast_err.value) == str(ref_err.value)


def test_the_camera_keeps_its_reference_path_for_pixel_noise() -> None:
    robot, setup = _hexapod_setup()
    assert not GeometricFeatureCamera(robot, setup, round_px=True).compiled_path()


# -- the fast closed loop --------------------------------------------------------------------------------
@pytest.mark.parametrize("law_name", ["pose", "leg-edge"])
def test_the_fast_loop_follows_the_reference_trajectory(law_name: str) -> None:
    cfg = SimConfig(robot=HEXAPOD, law=law_name, camera="geometric")
    prep = prepare_sim(cfg)
    traces = []
    for compiled in (True, False):
        robot = prep.robot if compiled else _reference_fk(prep.robot)
        cam = GeometricFeatureCamera(robot, prep.setup)
        plant = KinematicPlant(robot, prep.start_T, effects=prep.effects)
        if not compiled:
            cam.allow_compiled = False
            plant._advance_compiled = lambda *_: False  # type: ignore[method-assign]
        initial_T = pose_estimator(prep.robot, prep.setup)(cam.measure(prep.start_T, 0.0))
        law = build_law(cfg, prep.robot, prep.setup, prep.target_T, initial_T)
        traces.append(run_closed_loop(law, plant, cam, duration_s=2.0, rate_hz=1.0 / prep.period))
    fast, ref = traces
    assert fast.stop_reason == ref.stop_reason and len(fast.t_s) == len(ref.t_s) > 30
    np.testing.assert_allclose(fast.base_T_platform, ref.base_T_platform, rtol=0, atol=1e-11)
    np.testing.assert_allclose(fast.qdot, ref.qdot, rtol=0, atol=1e-11)
    moved = np.abs(fast.base_T_platform[-1, :3, 3] - fast.base_T_platform[0, :3, 3]).max()
    assert moved > 1e-3  # the loop did drive the platform


# -- FK near a singular D_inv, reassigned camera, one compiled variant ------------------------------------
def _parallel_legs_planar(eps: float) -> tuple[DistanceLegRobot, np.ndarray]:
    """A planar 3-leg robot whose legs are all vertical at pose (1, 1, 0) — D_inv has a zero vx column
    there — with base joint 3 shifted by ``eps`` m (a near-singular D_inv)."""
    A = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0 + eps, 0.0, 0.0]])
    B = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    robot = DistanceLegRobot(
        name="parallel3",
        kind="cable_planar",
        joint_limits=np.tile([0.05, 3.0], (3, 1)),
        leg_radius_m=0.005,
        home_T=np.eye(4),
        twist_axes=PLANAR_AXES,
        base_joints_m=A,
        platform_joints_m=B,
    )
    return robot, robot.pose([1.0, 1.0, 0.0])


@pytest.mark.parametrize("eps", [0.0, 1e-13])
def test_compiled_fk_near_a_singular_dinv_hands_over_to_the_reference(eps: float) -> None:
    """The kernel's pivot test (below 1e-10 of the largest entry) refuses the step; the reference's
    iterations then run from the same guess, so the result is the reference's."""
    from jointfree.control.kinematics import fk_kernel

    robot, guess = _parallel_legs_planar(eps)
    q = robot.ikm(guess) + np.array([0.0, 1e-3, 0.0])
    A, B, axes = robot._fk_arrays() or (None, None, None)
    assert A is not None and B is not None and axes is not None
    T = np.empty((4, 4))
    status, _, _ = fk_kernel.fk_newton(A, B, axes, q, guess.copy(), 1e-12, 50, T)
    assert status == 1  # refused: the reference decides
    fast, ref = robot.fkm_solve(q, guess), ParallelRobot.fkm_solve(robot, q, guess)
    assert (fast.converged, fast.iterations, fast.reason) == (ref.converged, ref.iterations, ref.reason)
    np.testing.assert_array_equal(fast.T, ref.T)


def test_the_fk_arrays_follow_the_twist_axes() -> None:
    robot, _ = _parallel_legs_planar(0.5)
    first = robot._fk_arrays()
    assert first is not None and first[2].tolist() == list(PLANAR_AXES)
    robot.twist_axes = (0, 1, 2)  # same joint arrays, other axes: not the cached ones
    again = robot._fk_arrays()
    assert again is not None and again[2].tolist() == [0, 1, 2]


def test_the_camera_follows_reassigned_extrinsics() -> None:
    """The compiled path reads the camera pose on each call, as the reference does."""
    robot, setup = _hexapod_setup()
    other = replace(setup, base_T_cam=setup.base_T_cam @ np.diag([1.0, -1.0, -1.0, 1.0]))
    other.base_T_cam[:3, 3] += (0.02, -0.01, 0.03)
    fast, ref = GeometricFeatureCamera(robot, setup), GeometricFeatureCamera(robot, setup)
    ref.allow_compiled = False
    moved = GeometricFeatureCamera(robot, other)
    fast.extrinsics = ref.extrinsics = moved.extrinsics
    T = robot.sample_poses(np.random.default_rng(2), 1)[0]
    a, b = fast.measure(T, 0.0), ref.measure(T, 0.0)
    assert fast.compiled_path()
    for name in ("edges", "directions", "moments"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-14)
    np.testing.assert_array_equal(a.cam_T_pattern, b.cam_T_pattern)


def _read_only(a: np.ndarray) -> np.ndarray:
    out = np.array(a, dtype=float)
    out.flags.writeable = False
    return out


def test_one_compiled_variant_of_each_sim_kernel_with_read_only_inputs() -> None:
    """Read-only (or strided) inputs take the kernels' one layout: numba would compile a second
    variant (seconds) for each read-only array type."""
    from jointfree.control.kinematics.distance_leg import _fk_kernels
    from jointfree.control.laws.kinematic_sim import _features_kernel
    from jointfree.sim_backends.effects import _steps_kernel

    robot, setup = _hexapod_setup()
    T = robot.sample_poses(np.random.default_rng(1), 1)[0]
    q = robot.ikm(T)
    ro = robot.with_joints(_read_only(robot.base_joints_m), _read_only(robot.platform_joints_m))
    ro.base_joints_m.flags.writeable = False
    ro.platform_joints_m.flags.writeable = False
    for rb in (robot, ro):
        np.testing.assert_allclose(rb.fkm(_read_only(q), _read_only(robot.home_T)), T, atol=1e-12)
        np.testing.assert_allclose(rb.fkm(q[::1], robot.home_T.T.T), T, atol=1e-12)
        cam = GeometricFeatureCamera(rb, setup)
        assert cam.compiled_path()
        a, b = cam.measure(_read_only(T), 0.0), cam.measure(T, 0.0)
        np.testing.assert_array_equal(a.edges, b.edges)
    fx = ActuatorEffects(ALL_EFFECTS, 6, 1e-3)
    v = fx.step_many(_read_only(np.full(6, 0.01)), 5)
    assert v.shape == (5, 6) and np.all(np.isfinite(v))
    cmd, lo, hi = _read_only(np.full(6, 0.01)), _read_only(q - 1), _read_only(q + 1)
    q_new = fx.advance_with_stops(cmd, 50, _read_only(q), lo, hi)
    assert q_new is not None and np.all(q_new > q)
    plant = KinematicPlant(robot, _read_only(T), effects=ALL_EFFECTS)
    plant.advance(cmd, 0.05)
    assert np.all(plant.q > q)
    for kernel in (_fk_kernels().fk_newton, _features_kernel(), _steps_kernel()):
        assert len(kernel.signatures) == 1, (kernel.py_func.__name__, kernel.signatures)
