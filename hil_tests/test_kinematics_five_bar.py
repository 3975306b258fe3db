"""Five-bar (paper 003 §3.1) and PRRRP: eq 16 holds for the IKM of eq 17, modes and singularity measures."""

from __future__ import annotations

import contextlib
from dataclasses import replace

import numpy as np
import pytest

from jointfree import load_robot
from jointfree.control.kinematics.five_bar import FiveBarRobot
from jointfree.control.kinematics.prrrp import PrrrpRobot
from jointfree.errors import KinematicsError


def five_bar() -> FiveBarRobot:
    robot = load_robot("five_bar")
    assert isinstance(robot, FiveBarRobot)
    return robot


def test_paper_003_geometry_is_shipped() -> None:
    robot = five_bar()
    np.testing.assert_allclose(robot.proximal_lengths_m, [0.3, 0.3])
    np.testing.assert_allclose(robot.distal_lengths_m, [0.35, 0.35])
    np.testing.assert_allclose(robot.base_points_m, [[-0.275, 0.0], [0.275, 0.0]])
    np.testing.assert_allclose(robot.components(robot.home_T), [0.0, 0.196])  # paper 003 §5.1 start


def test_ikm_satisfies_eq16_in_every_working_mode() -> None:
    base = five_bar()
    rng = np.random.default_rng(16)
    points = rng.uniform([-0.25, 0.0], [0.25, 0.35], size=(500, 2))
    for modes in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        robot = replace(base, working_modes=modes)
        solved = 0
        for C in points:
            try:
                q = robot.ikm_point(C)
            except KinematicsError:
                continue
            np.testing.assert_allclose(robot.eq16_residuals(C, q), 0.0, atol=1e-12)
            solved += 1
        assert solved > 300


def test_working_modes_give_distinct_elbows() -> None:
    base = five_bar()
    C = np.array([0.0, 0.196])
    q_pm = replace(base, working_modes=(1, -1)).ikm_point(C)
    q_mp = replace(base, working_modes=(-1, 1)).ikm_point(C)
    assert np.all(np.abs(q_pm - q_mp) > 0.1)
    # The shipped modes put both elbows outward (B_1 left of A_1, B_2 right of A_2).
    B = base.proximal_points(base.ikm_point(C))
    assert B[0, 0] < -0.275 and B[1, 0] > 0.275


def test_unreachable_point_is_a_kinematics_error() -> None:
    with pytest.raises(KinematicsError, match="out of reach"):
        five_bar().ikm(five_bar().pose([0.0, 0.9]))


def test_the_other_assembly_mode_is_outside_the_workspace() -> None:
    """Both circle intersections share q: the IKM rejects the pose on the other side of B_1B_2."""
    robot = five_bar()
    q = robot.ikm(robot.home_T)
    other = replace(robot, assembly_mode=-robot.assembly_mode)
    T_other = other.fkm_solve(q).T
    assert np.linalg.norm(T_other[:2, 3] - robot.home_T[:2, 3]) > 0.05
    with pytest.raises(KinematicsError, match="assembly mode"):
        robot.ikm(T_other)


def test_type1_measure_vanishes_with_a_stretched_leg() -> None:
    robot = five_bar()
    # C on the circle of radius l1 + l2 around A_1: leg 1 fully stretched.
    ang = np.radians(30.0)
    C = robot.base_points_m[0] + 0.65 * (1 - 1e-9) * np.array([np.cos(ang), np.sin(ang)])
    measures = []
    for assembly in (1, -1):
        with contextlib.suppress(KinematicsError):  # C is in one of the two assembly modes
            measures.append(replace(robot, assembly_mode=assembly).type1_measure(robot.pose(C)))
    assert measures and min(measures) < 1e-3
    assert robot.type1_measure(robot.home_T) > 0.3


def test_type2_measure_vanishes_when_b1_b2_c_align() -> None:
    robot = five_bar()
    good = robot.type2_measure(robot.home_T)
    # Move C up towards the elbow line: the distal links become aligned.
    values = []
    for y in np.linspace(0.196, 0.33, 60):
        try:
            values.append(robot.type2_measure(robot.pose([0.0, y])))
        except KinematicsError:
            break
    assert good > 0.4
    assert min(values) < 0.05


def test_prrrp_ikm_places_the_carriages_on_the_rails() -> None:
    robot = load_robot("prrrp")
    assert isinstance(robot, PrrrpRobot)
    for T in robot.sample_poses(np.random.default_rng(2), 200):
        q = robot.ikm(T)
        B = robot.proximal_points(q)
        np.testing.assert_allclose(np.linalg.norm(T[:2, 3] - B, axis=1), robot.distal_lengths_m, atol=1e-12)
        assert q[0] < q[1]  # working modes: carriage 1 left of C, carriage 2 right of it


def test_prrrp_leg_directions_alone_do_not_fix_the_pose_but_lines_do() -> None:
    """Paper 003 §1: sliding both carriages along the rails keeps u_1, u_2 but moves the lines."""
    robot = load_robot("prrrp")
    T = robot.home_T
    T2 = robot.pose(robot.components(T) + np.array([0.05, 0.0]))
    u1, h1 = robot.leg_lines(T)
    u2, h2 = robot.leg_lines(T2)
    np.testing.assert_allclose(u1, u2, atol=1e-12)
    assert np.abs(h1 - h2).max() > 1e-3
