"""FK reports non-convergence as a KinematicsError instead of returning a wrong pose."""

from __future__ import annotations

import numpy as np
import pytest

from jointfree import KinematicsError, load_robot

IMPOSSIBLE = {
    # 3 m more on one leg than at home: no pose stretches one leg that far with the others unchanged.
    "gough_stewart": lambda q: q + np.array([3.0, 0, 0, 0, 0, 0]),
    "cable_planar": lambda q: q + np.array([3.0, 0, 0, 0]),
    # B_1 = (−0.575, 0), B_2 = (0.575, 0): 1.15 m apart, the distal links (2 × 0.35 m) cannot meet.
    "five_bar": lambda q: np.array([np.pi, 0.0]),
    # carriages 1.2 m apart on the rail, links 2 × 0.35 m.
    "prrrp": lambda q: np.array([-0.6, 0.6]),
    # Joint coordinates are not wrapped: 50 rad is no arm angle the IKM ever produces.
    "par4": lambda q: q + np.array([50.0, 0, 0, 0]),
}


@pytest.mark.parametrize("name", sorted(IMPOSSIBLE))
def test_impossible_joint_values_raise(name: str) -> None:
    robot = load_robot(name)
    bad = IMPOSSIBLE[name](robot.ikm(robot.home_T))
    res = robot.fkm_solve(bad)
    assert not res.converged and res.reason
    with pytest.raises(KinematicsError, match="did not converge"):
        robot.fkm(bad)


def test_wrong_joint_count_and_non_finite_values_raise() -> None:
    robot = load_robot("gough_stewart")
    with pytest.raises(KinematicsError, match="expected 6 joint values, got 5"):
        robot.fkm(np.full(5, 0.6))
    with pytest.raises(KinematicsError, match="finite"):
        robot.fkm(np.array([0.6, 0.6, np.nan, 0.6, 0.6, 0.6]))


def test_hexapod_legs_too_short_to_reach_the_platform() -> None:
    robot = load_robot("gough_stewart")
    # |A_i − B_i| ≥ 0.2 m for every leg whatever the pose: 5 cm legs close no chain.
    with pytest.raises(KinematicsError):
        robot.fkm(np.full(6, 0.05))


def test_redundant_robot_rejects_inconsistent_lengths_but_accepts_consistent_ones() -> None:
    robot = load_robot("cable_planar")
    T = robot.sample_poses(np.random.default_rng(5), 1)[0]
    q = robot.ikm(T)
    np.testing.assert_allclose(robot.fkm(q), T, atol=1e-9)
    q_bad = q.copy()
    q_bad[2] += 0.05  # 5 cm of cable no pose explains
    res = robot.fkm_solve(q_bad)
    assert not res.converged and "inconsistent" in res.reason


def test_converged_result_is_never_wrong() -> None:
    """Whatever the guess, a pose fkm returns reproduces q (it may be another assembly mode, never junk)."""
    robot = load_robot("gough_stewart")
    rng = np.random.default_rng(11)
    q = robot.ikm(robot.sample_poses(rng, 1)[0])
    for T_guess in robot.sample_poses(rng, 30, spread=2.0):
        res = robot.fkm_solve(q, T_guess)
        if res.converged:
            np.testing.assert_allclose(robot.ikm(res.T), q, atol=1e-9)
