"""The interaction matrices the laws rely on are the true derivatives of their features.

Each analytic matrix is checked against central finite differences of the feature itself, moved by
the robot model's own ``move`` (mobile-frame twist) — an independent oracle.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from jointfree.control.kinematics.base import ParallelRobot, inverse_pose, pose_from_rotvec, se3_exp
from jointfree.control.laws.interaction import (
    LineModel,
    edge_jacobians,
    edges_from_lines,
    edges_to_image,
    intersect_two_lines,
    lines_from_edges,
    pose_error,
    pose_interaction,
    rotvec_fast,
    se3_exp_fast,
    transform_line_jacobians,
    transform_lines,
)
from jointfree.robots import load_robot
from jointfree.vision.camera_setup import default_camera_setup

EPS = 1e-6


def _fd(f: Callable[[np.ndarray], np.ndarray], T: np.ndarray, robot: ParallelRobot) -> np.ndarray:
    """d f(T·exp(ε e_k)) / dε for each controlled twist axis → (..., dof)."""
    cols = []
    for k in robot.twist_axes:
        e = np.zeros(6)
        e[k] = EPS
        cols.append((f(T @ se3_exp(e)) - f(T @ se3_exp(-e))) / (2 * EPS))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("name", ["gough_stewart", "par4", "five_bar", "prrrp", "cable_planar"])
def test_line_and_edge_jacobians_match_finite_differences(name: str) -> None:
    robot = load_robot(name)
    setup = default_camera_setup(robot)
    cam_T_base = inverse_pose(setup.base_T_cam)
    lm = LineModel(robot)
    R = robot.leg_radius_m
    for T in robot.sample_poses(np.random.default_rng(3), 3, spread=0.5):
        u, h, Mu, Mh = lm.jacobians(T)
        np.testing.assert_allclose(Mu, _fd(lambda X: lm.lines(X)[0], T, robot), atol=2e-6)
        np.testing.assert_allclose(Mh, _fd(lambda X: lm.lines(X)[1], T, robot), atol=2e-6)
        uc, hc = transform_lines(cam_T_base, u, h)
        Muc, Mhc = transform_line_jacobians(cam_T_base, Mu, Mh)
        edges, L = edge_jacobians(uc, hc, R, Muc, Mhc)

        def edges_at(X: np.ndarray) -> np.ndarray:
            return edges_from_lines(*transform_lines(cam_T_base, *lm.lines(X)), R)

        np.testing.assert_allclose(edges, edges_at(T), atol=1e-12)
        np.testing.assert_allclose(L, _fd(edges_at, T, robot), atol=5e-6)


def test_edges_satisfy_the_cylinder_constraints_and_give_the_line_back() -> None:
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    cam_T_base = inverse_pose(setup.base_T_cam)
    T = robot.home_T @ pose_from_rotvec([0.01, -0.02, 0.01], [0.05, 0.02, -0.1])
    u, h = transform_lines(cam_T_base, *robot.leg_lines(T))
    edges = edges_from_lines(u, h, robot.leg_radius_m)
    # paper 003 eqs 9–11: nᵀA = −R for points A of the axis, unit n, n ⊥ u
    seg = robot.leg_segments(T)
    for end in (0, 1):
        A = seg[:, end] @ cam_T_base[:3, :3].T + cam_T_base[:3, 3]
        np.testing.assert_allclose(np.einsum("nja,na->nj", edges, A), -robot.leg_radius_m, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(edges, axis=2), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("nja,na->nj", edges, u), 0.0, atol=1e-12)
    u2, h2 = lines_from_edges(edges, robot.leg_radius_m)  # eqs 8, 12–13
    np.testing.assert_allclose(u2, u, atol=1e-10)
    np.testing.assert_allclose(h2, h, atol=1e-10)


@pytest.mark.parametrize("seed", range(4))
def test_pose_interaction_matrix_is_the_derivative_of_s(seed: int) -> None:
    rng = np.random.default_rng(seed)
    T = pose_from_rotvec(rng.normal(0, 0.1, 3), rng.normal(0, 0.4, 3))
    target = pose_from_rotvec(rng.normal(0, 0.1, 3), rng.normal(0, 0.4, 3))
    s = pose_error(inverse_pose(T) @ target)
    cols = []
    for k in range(6):
        e = np.zeros(6)
        e[k] = EPS
        sp = pose_error(inverse_pose(T @ se3_exp(e)) @ target)
        sm = pose_error(inverse_pose(T @ se3_exp(-e)) @ target)
        cols.append((sp - sm) / (2 * EPS))
    np.testing.assert_allclose(pose_interaction(s), np.stack(cols, axis=1), atol=1e-6)


def test_fast_rotation_vector_matches_scipy_including_near_pi() -> None:
    rng = np.random.default_rng(0)
    for angle in (0.0, 1e-9, 0.3, 2.0, 3.1, np.pi - 1e-7):
        axis = rng.normal(size=3)
        rv = axis / np.linalg.norm(axis) * angle
        R = pose_from_rotvec(np.zeros(3), rv)[:3, :3]
        np.testing.assert_allclose(rotvec_fast(R), rv, atol=1e-7)


def test_fast_se3_exp_matches_the_kinematics_one() -> None:
    rng = np.random.default_rng(1)
    for scale in (0.0, 1e-9, 1e-3, 0.5, 2.5):
        x = rng.normal(size=6) * scale
        np.testing.assert_allclose(se3_exp_fast(x), se3_exp(x), atol=1e-14)


def test_image_frame_edge_interaction_matches_finite_differences() -> None:
    """Paper 001 eqs 29–32: ᶦᵐL = ᶦᵐJ_c ᶜL."""
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    cam_T_base = inverse_pose(setup.base_T_cam)
    K = setup.model.K
    lm = LineModel(robot)
    T = robot.home_T @ pose_from_rotvec([0.01, 0.02, -0.01], [0.03, -0.02, 0.1])
    u, h, Mu, Mh = lm.jacobians(T)
    uc, hc = transform_lines(cam_T_base, u, h)
    edges, L = edge_jacobians(uc, hc, robot.leg_radius_m, *transform_line_jacobians(cam_T_base, Mu, Mh))
    n_im, L_im = edges_to_image(K, edges, L)
    # eq 12 both ways and the pixel line through the edge
    back = n_im @ K
    np.testing.assert_allclose(back / np.linalg.norm(back, axis=-1, keepdims=True), edges, atol=1e-12)

    def im_at(X: np.ndarray) -> np.ndarray:
        return edges_to_image(
            K, edges_from_lines(*transform_lines(cam_T_base, *lm.lines(X)), robot.leg_radius_m)
        )[0]

    np.testing.assert_allclose(L_im, _fd(im_at, T, robot), atol=1e-6)


@pytest.mark.parametrize("name", ["five_bar", "prrrp"])
def test_paper_003_eq_33_rebuilds_the_end_effector_from_the_measured_lines(name: str) -> None:
    robot = load_robot(name)
    setup = default_camera_setup(robot)
    cam_T_base = inverse_pose(setup.base_T_cam)
    for T in robot.sample_poses(np.random.default_rng(5), 5):
        u, h = transform_lines(cam_T_base, *robot.leg_lines(T))
        edges = edges_from_lines(u, h, robot.leg_radius_m)  # what the camera sees
        um, hm = lines_from_edges(edges, robot.leg_radius_m)
        C_cam = intersect_two_lines(um[0], hm[0], um[1], hm[1])
        C = setup.base_T_cam[:3, :3] @ C_cam + setup.base_T_cam[:3, 3]
        np.testing.assert_allclose(C, T[:3, 3], atol=1e-9)
