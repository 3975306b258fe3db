"""D_inv equals central finite differences of the IKM under T(t+dt) = T·exp(ν̂·dt) (≤ 1e-6 relative)."""

from __future__ import annotations

import numpy as np
import pytest

from jointfree import load_robot
from jointfree.config import configs_dir
from jointfree.control.kinematics.base import ParallelRobot
from jointfree.control.kinematics.distance_leg import DistanceLegRobot

SHIPPED = sorted(p.stem for p in (configs_dir() / "robots").glob("*.toml"))


def finite_difference_dinv(robot: ParallelRobot, T: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """(n, dof): ∂IKM(T·exp(ν̂))/∂ν by central differences along each controlled twist axis."""
    D = np.zeros((robot.n_legs, robot.dof))
    for k in range(robot.dof):
        step = np.zeros(robot.dof)
        step[k] = h
        D[:, k] = (robot.ikm(robot.move(T, step)) - robot.ikm(robot.move(T, -step))) / (2 * h)
    return D


@pytest.mark.parametrize("name", SHIPPED)
def test_dinv_matches_finite_differences(name: str) -> None:
    robot = load_robot(name)
    rng = np.random.default_rng(7)
    checked = 0
    worst = 0.0
    for T in robot.sample_poses(rng, 300):
        D = robot.dinv(T)
        if np.linalg.cond(D) > 1e4:
            continue  # next to a singularity finite differences measure curvature, not D_inv
        D_fd = finite_difference_dinv(robot, T)
        worst = max(worst, float(np.abs(D_fd - D).max() / np.abs(D).max()))
        checked += 1
    assert checked >= 250, f"{name}: only {checked} well-conditioned poses"
    assert worst <= 1e-6, f"{name}: worst relative D_inv error {worst:.3g}"


def test_hexapod_dinv_rows_are_paper_000_eq_26() -> None:
    """Rows [u_iᵀ, (B_i × u_i)ᵀ] with u_i the leg direction in the mobile frame (eqs 26–27)."""
    robot = load_robot("gough_stewart")
    T = robot.sample_poses(np.random.default_rng(1), 1)[0]
    assert isinstance(robot, DistanceLegRobot)
    A, B = robot.base_joints_m, robot.platform_joints_m
    R, t = T[:3, :3], T[:3, 3]
    u_m = B - (A - t) @ R  # mB_i − mR_f fA_i − mt_f, eq 27 numerator
    u_m /= np.linalg.norm(u_m, axis=1, keepdims=True)
    np.testing.assert_allclose(robot.dinv(T), np.hstack([u_m, np.cross(B, u_m)]), atol=1e-12)


def test_par4_dinv_controls_the_tool_rotation_through_the_amplification() -> None:
    """A pure tool rotation ω_z moves the arms of chains 1, 2 only (the rod part), scaled by 1/κ."""
    robot = load_robot("par4")
    D = robot.dinv(robot.home_T)
    assert np.all(np.abs(D[2:, 3]) < 1e-12)
    assert np.all(np.abs(D[:2, 3]) > 1e-3)
