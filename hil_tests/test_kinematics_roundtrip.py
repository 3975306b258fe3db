"""FK∘IKM is the identity on ≥ 1000 random poses of every shipped robot's workspace (≤ 1e-9 m)."""

from __future__ import annotations

import numpy as np
import pytest

from jointfree import load_robot
from jointfree.config import configs_dir

SHIPPED = sorted(p.stem for p in (configs_dir() / "robots").glob("*.toml"))
N_POSES = 1000


def test_all_five_families_are_shipped() -> None:
    assert {"gough_stewart", "par4", "five_bar", "prrrp", "cable_planar"} <= set(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_fk_inverts_ikm_on_random_poses(name: str) -> None:
    robot = load_robot(name)
    rng = np.random.default_rng(20261213)
    poses = robot.sample_poses(rng, N_POSES)
    worst_m = 0.0
    worst_rot = 0.0
    for T in poses:
        q = robot.ikm(T)
        # Newton starts from home, not from the answer: the solver has to find the pose.
        T_fk = robot.fkm(q, robot.home_T)
        worst_m = max(worst_m, float(np.linalg.norm(T_fk[:3, 3] - T[:3, 3])))
        worst_rot = max(worst_rot, float(np.abs(T_fk[:3, :3] - T[:3, :3]).max()))
    assert worst_m <= 1e-9, f"{name}: worst position error {worst_m:.3g} m"
    assert worst_rot <= 1e-9, f"{name}: worst rotation entry error {worst_rot:.3g}"


@pytest.mark.parametrize("name", SHIPPED)
def test_poses_keep_the_robot_dof(name: str) -> None:
    """Planar robots: identity rotation about x, y and z = 0; pose() and components() round-trip."""
    robot = load_robot(name)
    rng = np.random.default_rng(3)
    for T in robot.sample_poses(rng, 20):
        c = robot.components(T)
        assert c.shape == (robot.dof,)
        np.testing.assert_allclose(robot.pose(c), T, atol=1e-12)
        if robot.planar:
            assert T[2, 3] == 0.0
            np.testing.assert_allclose(T[2, :3], [0.0, 0.0, 1.0], atol=1e-15)
        q = robot.ikm(T)
        assert q.shape == (robot.n_legs,)
        assert robot.dinv(T).shape == (robot.n_legs, robot.dof)
        seg = robot.leg_segments(T)
        assert seg.shape == (robot.n_legs, 2, 3)
        u, h = robot.leg_lines(T)
        np.testing.assert_allclose(np.linalg.norm(u, axis=1), 1.0, atol=1e-12)
        np.testing.assert_allclose(np.einsum("ij,ij->i", u, h), 0.0, atol=1e-12)
