"""The compiled robot models of the per-frame law step (control/kinematics/model_kernels.py) and the
fused pose-estimate iterations (control/laws/kernels.py ``*_pose_features``, ``*_gn``) against the
Python models they replace (issue 11): D_inv, the Par4's IKM, the planar leg state, the leg laws' camera
model and one Gauss–Newton iteration — the same numbers (to ~1e-12, bit-equal where the arithmetic is
the same), the same failures with the Python model's messages, and the laws' outputs unchanged."""

from __future__ import annotations

import types
from typing import Any

import numpy as np
import pytest
from numba.core.registry import CPUDispatcher

from jointfree.control.kinematics import model_kernels as mk
from jointfree.control.laws import make_law
from jointfree.control.laws.fastpath import CameraLegModel, gn_move, kernels
from jointfree.control.laws.kinematic_sim import GeometricFeatureCamera
from jointfree.errors import JointfreeError, KinematicsError
from jointfree.numba_kernels import as_i64
from jointfree.robots import load_robot
from jointfree.vision.camera_setup import default_camera_setup

ROBOTS = ("gough_stewart", "par4", "five_bar", "prrrp", "cable_planar")


def _poses(robot: Any, n: int, seed: int) -> list[np.ndarray]:
    return list(robot.sample_poses(np.random.default_rng(seed), n, spread=1.0))


@pytest.mark.parametrize("name", ROBOTS)
def test_compiled_dinv_equals_the_python_model(name: str) -> None:
    robot = load_robot(name)
    for T in _poses(robot, 60, 21):
        D, D_ref = robot.dinv_compiled(T), robot.dinv(T)
        np.testing.assert_allclose(D, D_ref, rtol=0, atol=1e-12 * max(1.0, float(np.abs(D_ref).max())))
        # the same formulas in the same order: bit-equal, but for the Par4's hypot (CPython's own
        # algorithm vs the C library's, which may differ in the last bit)
        if robot.kind != "par4":
            assert np.array_equal(D, D_ref)
    # a strided (non-contiguous) pose gives the same answer (the kernel gets a copy)
    T = _poses(robot, 1, 22)[0]
    big = np.zeros((8, 8))
    big[::2, ::2] = T
    np.testing.assert_allclose(robot.dinv_compiled(big[::2, ::2]), robot.dinv(T), rtol=1e-14, atol=1e-15)


def _failing_poses(robot: Any) -> list[np.ndarray]:
    nan = robot.home_T.copy()
    nan[0, 3] = np.nan
    inf = robot.home_T.copy()
    inf[1, 3] = np.inf
    far = robot.home_T.copy()
    far[:3, 3] += 10.0
    out = [nan, inf, far]
    if robot.kind == "par4":
        tilted = robot.home_T.copy()
        c, s = np.cos(0.1), np.sin(0.1)
        tilted[:3, :3] = [[1, 0, 0], [0, c, -s], [0, s, c]]
        turned = robot.pose(robot.components(robot.home_T) + np.array([0, 0, 0, 2.6]))  # θ beyond ±π/4
        out += [tilted, turned]
    return out


@pytest.mark.parametrize("name", ROBOTS)
def test_compiled_dinv_fails_where_and_as_the_python_model_does(name: str) -> None:
    robot = load_robot(name)
    for T in _failing_poses(robot):
        try:
            expected: Any = robot.dinv(T)
        except KinematicsError as exc:
            with pytest.raises(KinematicsError) as got:
                robot.dinv_compiled(T)
            assert str(got.value) == str(exc)
        else:
            np.testing.assert_array_equal(robot.dinv_compiled(T), expected)


def test_par4_compiled_arms_equal_the_chains() -> None:
    robot = load_robot("par4")
    out = np.empty(mk.PAR4_ARMS_SIZE)
    for T in _poses(robot, 40, 23):
        assert mk.par4_arms(np.ascontiguousarray(T), *robot.kernel_geometry(), out) == mk.OK
        st = robot.chains(T)
        assert out[0] == st.theta and tuple(out[1:4]) == st.rod
        for i, arm in enumerate(st.arms):
            o = 4 + 8 * i
            # q through hypot: the last bit may differ (CPython's hypot vs the C library's)
            expected = (arm.q, arm.cos_q, arm.sin_q, arm.cos_psi, arm.sin_psi)
            np.testing.assert_allclose(out[o : o + 5], expected, rtol=1e-14, atol=1e-15)
            assert tuple(out[o + 5 : o + 8]) == arm.p
    for T in _failing_poses(robot):
        assert mk.par4_arms(np.ascontiguousarray(T), *robot.kernel_geometry(), out) == mk.FAILED
        with pytest.raises(KinematicsError):
            robot.chains(T)


@pytest.mark.parametrize("name", ["five_bar", "prrrp"])
def test_planar_compiled_state_equals_the_leg_state(name: str) -> None:
    robot = load_robot(name)
    out = np.empty(mk.PLANAR_STATE_SIZE)
    for T in _poses(robot, 60, 24):
        assert mk.planar_state(np.ascontiguousarray(T), *robot.kernel_geometry(), out) == mk.OK
        q, legs, cx, cy = robot.leg_state(T)
        assert tuple(out[:2]) == q and (out[10], out[11]) == (cx, cy)
        assert tuple(out[2:6]) == legs[0] and tuple(out[6:10]) == legs[1]


def test_kernel_geometry_follows_replaced_and_mutated_geometry() -> None:
    robot = load_robot("par4")
    T = _poses(robot, 1, 25)[0]
    before = robot.dinv_compiled(T)
    robot.motor_points_m[0, 0] += 1e-3  # mutated in place: the kernel reads the same array
    mutated = robot.dinv_compiled(T)
    assert np.abs(mutated - before).max() > 1e-6  # the change is seen...

    def same(a: np.ndarray, b: np.ndarray) -> None:  # ...and it is the Python model's (hypot: 1e-14)
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-14)

    same(mutated, robot.dinv(T))
    robot.arm_length_m += 1e-3  # a scalar
    same(robot.dinv_compiled(T), robot.dinv(T))
    robot.attachments_m = robot.attachments_m + 1e-3  # replaced
    same(robot.dinv_compiled(T), robot.dinv(T))
    robot.rod_m = robot.rod_m * 1.01  # a new array again
    same(robot.dinv_compiled(T), robot.dinv(T))
    fb = load_robot("five_bar")
    T = _poses(fb, 1, 26)[0]
    fb.proximal_lengths_m[0] += 1e-3
    assert np.array_equal(fb.dinv_compiled(T), fb.dinv(T))
    sampled = _poses(fb, 5, 27)
    fb.working_modes = (fb.working_modes[0], -fb.working_modes[1])  # the kernels' modes follow
    for T in sampled:
        try:
            ref = fb.dinv(T)
        except KinematicsError:
            with pytest.raises(KinematicsError):
                fb.dinv_compiled(T)
        else:
            assert np.array_equal(fb.dinv_compiled(T), ref)


def _reference_features(model: CameraLegModel, T: np.ndarray, code: int) -> tuple[np.ndarray, np.ndarray]:
    """The camera model's features through the Python models (chains, leg_state) and the state kernels."""
    k = kernels()
    if model.kind == "par4":
        status, s, J = k.par4_features(model._par4_state(T), model._const, model.radius, code)
    else:
        status, s, J = k.planar_features(model._planar_state(T), model._const, model.radius, code)
    assert status == k.OK
    return s, J


@pytest.mark.parametrize("name", ["par4", "five_bar", "prrrp"])
@pytest.mark.parametrize("legs", [None, [1]])
def test_pose_input_features_equal_the_python_models_state(name: str, legs: list[int] | None) -> None:
    robot = load_robot(name)
    setup = default_camera_setup(robot)
    from jointfree.control.laws.base import CameraExtrinsics

    cam_T_base = CameraExtrinsics.from_setup(setup).cam_T_base
    model = CameraLegModel(robot, cam_T_base, np.arange(robot.n_legs) if legs is None else np.array(legs))
    for T in _poses(robot, 30, 28):
        for kind, code in kernels().KIND_CODES.items():
            s, J = model.features(T, kind)  # type: ignore[arg-type]
            s_ref, J_ref = _reference_features(model, T, code)
            np.testing.assert_allclose(s, s_ref, rtol=0, atol=1e-14)
            np.testing.assert_allclose(J, J_ref, rtol=0, atol=1e-13 * max(1.0, float(np.abs(J_ref).max())))
            if name != "par4":  # bit-equal but for the Par4's hypot (see above)
                assert np.array_equal(s, s_ref) and np.array_equal(J, J_ref)
    for T in _failing_poses(robot):
        with pytest.raises(KinematicsError) as got:
            model.features(T, "edges")
        with pytest.raises(KinematicsError) as ref:
            robot.ikm(T)
        assert str(got.value) == str(ref.value)


@pytest.mark.parametrize("name", ROBOTS)
def test_the_estimate_iteration_equals_the_separate_calls(name: str) -> None:
    robot = load_robot(name)
    setup = default_camera_setup(robot)
    from jointfree.control.laws.base import CameraExtrinsics

    model = CameraLegModel(robot, CameraExtrinsics.from_setup(setup).cam_T_base, np.arange(robot.n_legs))
    axes = as_i64(robot.twist_axes)
    poses = _poses(robot, 12, 29)
    for T, T_meas in zip(poses, poses[1:] + poses[:1]):
        for kind in ("directions", "lines", "edges"):
            target, _ = model.features(T_meas, kind)  # type: ignore[arg-type]
            for scale in (1e-3, 1.0):  # undamped and (far) damped steps
                tgt = model.features(T, kind)[0] + scale * (target - model.features(T, kind)[0])  # type: ignore[arg-type]
                s, J, r, T_next, norm = model.gn_iteration(T, kind, tgt, axes)  # type: ignore[arg-type]
                s_ref, J_ref = model.features(T, kind)  # type: ignore[arg-type]
                r_ref = tgt - s_ref
                T_ref, norm_ref = gn_move(T, J_ref, r_ref, axes)
                assert np.array_equal(s, s_ref) and np.array_equal(J, J_ref) and np.array_equal(r, r_ref)
                assert np.array_equal(T_next, T_ref) and norm == norm_ref
    # the model's failure: the separate calls raise with the model's message
    bad = robot.home_T.copy()
    bad[0, 3] = np.nan
    target = model.features(robot.home_T, "edges")[0]
    with pytest.raises(KinematicsError):
        model.gn_iteration(bad, "edges", target, axes)


@pytest.mark.parametrize("name", ROBOTS)
def test_leg_laws_give_the_same_outputs_as_with_the_python_models(name: str) -> None:
    """Every leg law, with the compiled models and fused iterations vs with the Python models
    (D_inv, the IKM, the separate feature and step calls): q̇, stops and the pose estimate."""
    robot0 = load_robot(name)
    setup = default_camera_setup(robot0)
    cam = GeometricFeatureCamera(robot0, setup)
    start = robot0.move(robot0.home_T, 0.03 * robot0.workspace_half_range())
    poses = [robot0.move(start, 0.004 * k * robot0.workspace_half_range()) for k in range(8)]
    meas = [cam.measure(T, 0.04 * k) for k, T in enumerate(poses)]
    for law_name in ("pose", "leg-direction", "leg-edge", "line"):
        outs = []
        for compiled in (True, False):
            r = load_robot(name)
            try:
                law = make_law(
                    law_name,
                    r,
                    setup,
                    r.home_T,
                    gain=2.0,
                    **({} if law_name == "pose" else {"initial_guess_T": start}),
                )
            except JointfreeError:  # a law that cannot control this robot (refused at construction)
                break
            if not compiled:
                r.dinv_compiled = r.dinv  # type: ignore[method-assign]
                if hasattr(law, "cam_model"):
                    cm = law.cam_model
                    law.fused_kind = lambda model: None  # type: ignore[method-assign]
                    if cm.kind in ("par4", "planar_two_leg"):
                        cm._evaluate = types.MethodType(  # type: ignore[method-assign]
                            lambda self, T, code: _reference_features(self, T, code), cm
                        )
            outs.append([law.compute(m) for m in meas])
        if len(outs) < 2:
            continue
        for a, b in zip(*outs):
            assert a.stop_reason == b.stop_reason, (a.stop_message, b.stop_message)
            np.testing.assert_allclose(a.qdot, b.qdot, rtol=1e-12, atol=1e-15)
            if a.base_T_platform is not None:
                np.testing.assert_allclose(a.base_T_platform, b.base_T_platform, rtol=0, atol=1e-13)


def test_one_compiled_variant_of_each_model_kernel() -> None:
    for name in ROBOTS:
        robot = load_robot(name)
        for T in _poses(robot, 2, 30):
            robot.dinv_compiled(T)
            robot.dinv_compiled(np.asfortranarray(T))
    compiled = {
        n: len(getattr(mk, n).signatures) for n in dir(mk) if isinstance(getattr(mk, n), CPUDispatcher)
    }
    for n in ("par4_dinv", "planar_dinv", "distance_dinv"):
        assert compiled[n] == 1, compiled
