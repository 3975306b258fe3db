"""The per-cycle kernels written for speed (issue 11) compute what the plain numpy formulas do.

Covered here (the laws as a whole are checked against a straightforward implementation in
test_laws_fast_path_equivalence.py): packing Python floats into arrays, the two-DOF closed-form solvers
and the Gram-matrix condition numbers with their fall-backs near singularities, the camera model's
fused features against its own line Jacobians, the Par4 and planar closed-form IKMs on Python floats,
and the law's all-valid edge mask.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from jointfree.control.kinematics.base import pack, pose_from_rotvec, se3_exp
from jointfree.control.laws import make_law
from jointfree.control.laws.fastpath import (
    CameraLegModel,
    edge_model,
    gn_step,
    gram_cond,
    lsq_twist,
    matrix_cond,
    measurement_finite,
    move,
    square_solve,
)
from jointfree.control.laws.kinematic_sim import GeometricFeatureCamera
from jointfree.errors import KinematicsError
from jointfree.robots import load_robot
from jointfree.vision.camera_setup import default_camera_setup

ROBOTS = ("gough_stewart", "par4", "five_bar", "prrrp", "cable_planar")


def test_pack_builds_a_new_writable_array_equal_to_np_array() -> None:
    rng = np.random.default_rng(0)
    for n, shape in ((1, None), (6, (2, 3)), (16, (4, 4)), (396, (6, 66))):
        values = rng.normal(size=n).tolist()
        a = pack(values, shape)
        np.testing.assert_array_equal(a, np.array(values).reshape(shape if shape else (n,)))
        assert a.dtype == np.float64 and a.flags.writeable and a.flags.c_contiguous
        a[...] = 0.0  # a fresh buffer: the next pack is unaffected
        np.testing.assert_array_equal(pack(values, shape).ravel(), values)


def _two_column(rng: np.random.Generator, k: int, ratio: float) -> np.ndarray:
    """(k, 2) with singular values 1 and ``ratio``."""
    U, _ = np.linalg.qr(rng.normal(size=(k, 2)))
    V, _ = np.linalg.qr(rng.normal(size=(2, 2)))
    return np.asarray(U @ np.diag([1.0, ratio]) @ V.T)


@pytest.mark.parametrize("ratio", [1.0, 0.3, 1e-2, 2e-3, 1e-4, 1e-9, 0.0])
def test_two_dof_solvers_equal_pinv_and_cond_across_conditioning(ratio: float) -> None:
    """Closed form where well conditioned, the eigen path below 1e-3 (the law's own rule), pinv-like
    rank cut when singular: each as numpy's pinv/cond."""
    rng = np.random.default_rng(int(1e6 * ratio) + 1)
    for k in (2, 4, 12):
        N = _two_column(rng, k, ratio)
        e = rng.normal(size=k)
        tau, cond = lsq_twist(N, e)
        if ratio >= 1e-4:
            want = np.linalg.pinv(N) @ e
            np.testing.assert_allclose(tau, want, rtol=1e-9, atol=1e-12 * np.abs(want).max())
            np.testing.assert_allclose(gn_step(N, e), want, rtol=1e-9, atol=1e-12 * np.abs(want).max())
            assert cond == pytest.approx(np.linalg.cond(N), rel=1e-8)
            assert gram_cond(N) == pytest.approx(np.linalg.cond(N), rel=1e-9)
        else:  # rank cut at 1e-12 of the largest eigenvalue of NᵀN: the lost direction is dropped
            w, V = np.linalg.eigh(N.T @ N)
            keep = w > 1e-12 * w[-1]
            g = V.T @ (N.T @ e)
            want = V @ np.where(keep, g / np.where(keep, w, 1.0), 0.0)
            np.testing.assert_allclose(tau, want, rtol=1e-6, atol=1e-9 * max(1.0, np.abs(want).max()))
            assert cond > 1e3 and gram_cond(N) > 1e3  # the monitor sees the singularity
            assert gram_cond(N) == matrix_cond(N)  # the fall-back: singular values


def test_gram_cond_equals_numpy_cond_and_falls_back_near_singularity() -> None:
    rng = np.random.default_rng(4)
    for cols in (2, 3, 4, 6):
        for spread in (0.0, 1.0, 2.0, 4.0, 8.0):
            D = rng.normal(size=(max(cols, 6), cols)) * np.logspace(0, -spread, cols)
            want = np.linalg.cond(D)
            got = gram_cond(D)
            if want < 300:
                assert got == pytest.approx(want, rel=1e-10)
            else:  # the singular values themselves
                assert got == pytest.approx(want, rel=1e-12)
    singular = np.ones((4, 2))  # rank 1: the singular values decide, as numpy's cond
    assert gram_cond(singular) == matrix_cond(singular) and gram_cond(singular) > 1e15
    S = rng.normal(size=(6, 6))
    x, c = square_solve(S, np.ones(6), gram=True)
    np.testing.assert_allclose(x, np.linalg.solve(S, np.ones(6)), rtol=1e-9)
    assert c == pytest.approx(np.linalg.cond(S), rel=1e-9)
    x0, c0 = square_solve(np.ones((3, 3)), np.ones(3), gram=True)
    assert c0 == math.inf and not np.any(x0)


def test_lsq_twist_direct_solve_equals_the_eigen_path() -> None:
    """Well-conditioned N (cond < 1000): the Cholesky solve gives the eigen-decomposition's N⁺e."""
    rng = np.random.default_rng(5)
    for trial in range(30):
        dof = (4, 6)[trial % 2]
        N = rng.normal(size=(3 * dof, dof)) * np.logspace(0, -(trial % 3), dof)
        e = rng.normal(size=3 * dof)
        w, V = np.linalg.eigh(N.T @ N)
        want = V @ ((V.T @ (N.T @ e)) / w)
        tau, cond = lsq_twist(N, e)
        np.testing.assert_allclose(tau, want, rtol=1e-10, atol=1e-13 * np.abs(want).max())
        assert cond == pytest.approx(np.linalg.cond(N), rel=1e-9)


def test_move_pure_translation_is_the_se3_exponential() -> None:
    rng = np.random.default_rng(6)
    for _ in range(5):
        T = pose_from_rotvec(rng.normal(size=3), rng.normal(size=3))
        v = rng.normal(size=2) * 0.01
        np.testing.assert_allclose(move(T, v, (0, 1)), T @ se3_exp(np.r_[v, 0.0, 0.0, 0.0, 0.0]), atol=1e-15)
        np.testing.assert_array_equal(move(T, np.zeros(3), (0, 1, 2)), T)


def test_measurement_finite_accepts_lists_and_finds_bad_entries() -> None:
    assert measurement_finite([[1.0, 2.0], [3.0, 4.0]], None)
    assert not measurement_finite([[1.0, np.nan]])
    assert not measurement_finite(np.ones(3), np.array([[-np.inf, 0.0]]))


@pytest.mark.parametrize("name", ROBOTS)
def test_fused_features_are_the_line_jacobians_and_edge_model(name: str) -> None:
    """``features(T, kind)`` (one fused kernel per family) against ``jacobians`` + ``edge_model``."""
    robot = load_robot(name)
    setup = default_camera_setup(robot)
    cam_T_base = np.linalg.inv(setup.base_T_cam)
    for legs in (np.arange(robot.n_legs), np.arange(1, robot.n_legs)):
        model = CameraLegModel(robot, cam_T_base, legs)
        n, dof = len(legs), robot.dof
        for T in robot.sample_poses(np.random.default_rng(8), 3, spread=0.5):
            u, h, Mu, Mh = model.jacobians(T)
            s, J = model.features(T, "directions")
            np.testing.assert_allclose(s, u.ravel(), atol=1e-15)
            np.testing.assert_allclose(J, Mu.reshape(3 * n, dof), atol=1e-14 * np.abs(Mu).max())
            s, J = model.features(T, "lines")
            np.testing.assert_allclose(s, np.concatenate([u, h], axis=1).ravel(), atol=1e-15)
            want_J = np.stack([Mu, Mh], axis=1).reshape(6 * n, dof)
            np.testing.assert_allclose(J, want_J, atol=1e-14 * np.abs(want_J).max())
            edges, L = edge_model(u, h, robot.leg_radius_m, Mu, Mh)
            s, J = model.features(T, "edges")
            np.testing.assert_allclose(s, edges.ravel(), atol=1e-15)
            np.testing.assert_allclose(J, L.reshape(6 * n, dof), atol=1e-13 * np.abs(L).max())


def _par4_ikm_numpy(robot: object, T: np.ndarray) -> np.ndarray:
    """Paper 001 eq 40 with numpy, per arm: p_r cos q − p_z sin q = (|p|² + l² − L²)/(2l)."""
    p = robot.nacelle_points(T) - robot.motor_points_m  # type: ignore[attr-defined]
    r = robot.radial()  # type: ignore[attr-defined]
    l, L = robot.arm_length_m, robot.forearm_length_m  # type: ignore[attr-defined]
    p_r, p_z = np.sum(p * r, axis=1), p[:, 2]
    K = (np.sum(p * p, axis=1) + l**2 - L**2) / (2 * l)
    return -np.arctan2(p_z, p_r) + robot.elbow * np.arccos(K / np.hypot(p_r, p_z))  # type: ignore[attr-defined]


def test_par4_float_ikm_equals_the_numpy_formula_and_raises_like_it() -> None:
    robot = load_robot("par4")
    for T in robot.sample_poses(np.random.default_rng(9), 20, spread=0.8):
        np.testing.assert_allclose(robot.ikm(T), _par4_ikm_numpy(robot, T), atol=1e-13)
        st = robot.chains(T)
        assert st.theta == pytest.approx(robot.nacelle_angle(T), abs=1e-15)
        # the named arm fields are what they say: x_p0i, y_p0i of q (eq 41), N_i − A_0i
        q = np.array([arm.q for arm in st.arms])
        x_p0, y_p0 = robot.arm_directions(q)  # type: ignore[attr-defined]
        np.testing.assert_allclose([arm.x_p0 for arm in st.arms], x_p0, atol=1e-15)
        np.testing.assert_allclose([arm.y_p0 for arm in st.arms], y_p0, atol=1e-15)
        p = robot.nacelle_points(T) - robot.motor_points_m  # type: ignore[attr-defined]
        np.testing.assert_allclose([arm.p for arm in st.arms], p, atol=1e-15)
    far = robot.home_T.copy()
    far[2, 3] -= 10.0  # 10 m below: no arm reaches
    with pytest.raises(KinematicsError, match="out of reach of chain"):
        robot.ikm(far)
    with pytest.raises(KinematicsError, match="out of reach of chain"):
        robot.dinv(far)
    tilted = robot.home_T @ pose_from_rotvec(np.zeros(3), np.array([0.1, 0.0, 0.0]))
    with pytest.raises(KinematicsError, match="tilted"):
        robot.dinv(tilted)


def test_planar_float_ikm_equals_the_numpy_formulas() -> None:
    fb = load_robot("five_bar")
    pr = load_robot("prrrp")
    for robot in (fb, pr):
        for T in robot.sample_poses(np.random.default_rng(10), 20, spread=0.8):
            x, y = T[0, 3], T[1, 3]
            if robot is fb:
                dx = x - fb.base_points_m[:, 0]
                l1, l2 = fb.proximal_lengths_m, fb.distal_lengths_m
                a, b, c = -2 * l1 * dx, -2 * l1 * y, dx**2 + y**2 + l1**2 - l2**2
                signs = np.asarray(fb.working_modes, dtype=float)
                raw = 2 * np.arctan2(-b + signs * np.sqrt(b**2 - c**2 + a**2), c - a)
                want = np.pi - np.mod(np.pi - raw, 2 * np.pi)
            else:
                d = np.array([x, y]) - pr.rail_origins_m
                p = d @ pr.rail_direction
                want = p + np.asarray(pr.working_modes, float) * np.sqrt(
                    p**2 - np.sum(d * d, axis=1) + pr.distal_lengths_m**2
                )
            np.testing.assert_allclose(robot.ikm(T), want, atol=1e-13)
            np.testing.assert_allclose(robot.ikm_point(np.array([x, y])), want, atol=1e-13)
    # the other assembly mode is refused, as before
    other = replace(fb, assembly_mode=-fb.assembly_mode)
    with pytest.raises(KinematicsError, match="assembly mode"):
        other.ikm(fb.home_T)


@pytest.mark.parametrize("law_name", ["leg-direction", "leg-edge", "line"])
def test_an_all_valid_edge_mask_gives_the_same_command_as_no_mask(law_name: str) -> None:
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    cam = GeometricFeatureCamera(
        robot, setup, pixel_noise_px=0.0, round_px=False, rng=np.random.default_rng(1)
    )
    start = robot.move(robot.home_T, np.array([0.01, -0.005, 0.004, 0.01, -0.02, 0.015]))
    frames = [cam.measure(robot.move(start, a * np.full(6, 1e-3)), 0.04 * k) for k, a in enumerate(range(4))]
    law_a = make_law(law_name, robot, setup, robot.home_T, gain=2.0, initial_guess_T=start)
    law_b = make_law(law_name, robot, setup, robot.home_T, gain=2.0, initial_guess_T=start)
    for m in frames:
        masked = replace(m, edge_valid=np.ones((robot.n_legs, 2), dtype=bool))
        bare = replace(m, edge_valid=None)
        a, b = law_a.compute(masked), law_b.compute(bare)
        assert a.stop_reason is None and b.stop_reason is None
        np.testing.assert_array_equal(a.qdot, b.qdot)
        np.testing.assert_array_equal(a.error, b.error)
