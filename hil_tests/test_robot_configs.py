"""Every robot config loads into its model, and every bad file fails with a ConfigError naming the file,
the key path and what was expected — before any model exists (so before anything can move)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from jointfree import ConfigError, load_robot
from jointfree.config import configs_dir
from jointfree.control.kinematics.distance_leg import DistanceLegRobot

HEXAPOD_A = [
    [0.3054001, 0.1111565, 0.0],
    [-0.0564357, 0.3200625, 0.0],
    [-0.2489644, 0.2089060, 0.0],
    [-0.2489644, -0.2089060, 0.0],
    [-0.0564357, -0.3200625, 0.0],
    [0.3054001, -0.1111565, 0.0],
]
HEXAPOD_B = [
    [0.0921597, 0.0844488, 0.0],
    [0.0270550, 0.1220370, 0.0],
    [-0.1192146, 0.0375882, 0.0],
    [-0.1192146, -0.0375882, 0.0],
    [0.0270550, -0.1220370, 0.0],
    [0.0921597, -0.0844488, 0.0],
]


def rows(m: list[list[float]]) -> str:
    return "[" + ", ".join("[" + ", ".join(repr(v) for v in r) + "]" for r in m) + "]"


def minimal(
    A: str | None = None, B: str | None = None, limits: str = "[0.555, 0.655]", extra: str = ""
) -> str:
    """The minimal distance-leg schema of issue 2, exactly."""
    return (
        'name = "x"\nkind = "gough_stewart"\n'
        + extra
        + "[geometry]\n"
        + f"base_joints = {A if A is not None else rows(HEXAPOD_A)}\n"
        + f"platform_joints = {B if B is not None else rows(HEXAPOD_B)}\n"
        + f"leg_length_limits = {limits}\n"
        + "leg_radius = 0.015\n"
    )


def write(tmp_path: Path, text: str, name: str = "x.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def error_of(path: Path) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_robot(path)
    return info.value


@pytest.mark.parametrize("name", sorted(p.stem for p in (configs_dir() / "robots").glob("*.toml")))
def test_every_shipped_robot_loads(name: str) -> None:
    robot = load_robot(name)
    assert robot.name == name
    assert robot.joint_limits.shape == (robot.n_legs, 2)
    assert robot.leg_radius_m > 0
    assert np.all(robot.within_limits(robot.ikm(robot.home_T)))


def test_minimal_schema_loads_as_a_hexapod(tmp_path: Path) -> None:
    robot = load_robot(write(tmp_path, minimal()))
    assert isinstance(robot, DistanceLegRobot)
    assert (robot.n_legs, robot.dof) == (6, 6)
    np.testing.assert_allclose(robot.base_joints_m, HEXAPOD_A)
    np.testing.assert_allclose(robot.ikm(robot.home_T), 0.605, atol=1e-12)


def test_shipped_hexapod_is_the_nominal_geometry_of_the_real_data(real_data_dir: Path) -> None:
    import json

    data = json.loads((real_data_dir / "hexapod_geometry.json").read_text())
    robot = load_robot("gough_stewart")
    assert isinstance(robot, DistanceLegRobot)
    np.testing.assert_allclose(robot.base_joints_m, np.array(data["u_nom"]).T / 1000, atol=1e-9)
    np.testing.assert_allclose(robot.platform_joints_m, np.array(data["s_nom"]).T / 1000, atol=1e-7)


def test_planar_flag_gives_a_planar_distance_leg_robot(tmp_path: Path) -> None:
    A = rows([[-1, -0.75, 0], [1, -0.75, 0], [1, 0.75, 0], [-1, 0.75, 0]])
    B = rows([[-0.15, -0.05, 0], [0.15, -0.05, 0], [0.15, 0.05, 0], [-0.15, 0.05, 0]])
    robot = load_robot(write(tmp_path, minimal(A, B, "[0.25, 1.9]", extra="planar = true\n")))
    assert robot.twist_axes == (0, 1, 5) and robot.n_legs == 4


CASES = [
    # (file text, key path, pattern of the expectation)
    (minimal(A=rows(HEXAPOD_A[:5])), "geometry.base_joints", r"expected 6 rows of 3 numbers, got 5"),
    (minimal(B=rows(HEXAPOD_B[:5])), "geometry.platform_joints", r"expected 6 rows of 3 numbers, got 5"),
    (
        minimal(A=rows(HEXAPOD_A[:5])[:-1] + ", [1.0, 2.0]]"),
        "geometry.base_joints",
        r"expected at least 6 rows of 3 numbers, row 5",
    ),
    (
        minimal(A=rows(HEXAPOD_A).replace("0.3054001", '"a"', 1)),
        "geometry.base_joints",
        r"not all finite numbers",
    ),
    (minimal(limits="[0.655, 0.555]"), "geometry.leg_length_limits", r"expected 0 < qmin < qmax"),
    (minimal(limits="[0.5]"), "geometry.leg_length_limits", r"expected 2 numbers, got 1"),
    (minimal(limits='"short"'), "geometry.leg_length_limits", r"expected 2 numbers"),
    (minimal() + "leg_radus = 0.01\n", "geometry.leg_radus", r"unknown key"),
    (minimal().replace('name = "x"\n', 'name = "x"\ncolour = "red"\n'), "colour", r"unknown key"),
    (
        minimal().replace('"gough_stewart"', '"delta"'),
        "kind",
        r"expected one of .*gough_stewart.*got 'delta'",
    ),
    (minimal().replace('name = "x"\n', ""), "name", r"missing \(required\)"),
    (minimal().replace("leg_radius = 0.015", "leg_radius = -0.015"), "geometry.leg_radius", r"positive"),
    (
        minimal().replace('kind = "gough_stewart"\n', 'kind = "gough_stewart"\nplanar = "no"\n'),
        "planar",
        r"true or false",
    ),
    (minimal(limits="[0.1, 0.2]"), "geometry", r"mid-stroke|outside leg_length_limits"),
    (minimal() + "[home]\npose = [0, 0, 0.9, 0, 0, 0]\n", "home.pose", r"outside leg_length_limits"),
    (minimal() + "[home]\npose = [0, 0, 0.6]\n", "home.pose", r"expected 6 numbers, got 3"),
    (minimal().replace("[geometry]", "[geometri]"), "geometry", r"missing \(required\)"),
]


@pytest.mark.parametrize(("text", "key", "pattern"), CASES)
def test_bad_distance_leg_file_names_file_key_and_expectation(
    tmp_path: Path, text: str, key: str, pattern: str
) -> None:
    path = write(tmp_path, text)
    err = error_of(path)
    assert err.source == str(path)
    assert err.key == key
    assert re.search(pattern, err.problem), err.problem
    assert str(err).startswith(f"{path}: {key}: ")


def test_issue_example_message_verbatim(tmp_path: Path) -> None:
    path = write(tmp_path, minimal(A=rows(HEXAPOD_A[:5])))
    assert f"{path}: geometry.base_joints: expected 6 rows of 3 numbers, got 5" in str(error_of(path))


def test_toml_syntax_error_and_missing_file(tmp_path: Path) -> None:
    bad = write(tmp_path, 'name = "x"\nkind = \n')
    assert "not valid TOML" in str(error_of(bad))
    err = error_of(tmp_path / "absent.toml")
    assert err.problem == "no such file"
    with pytest.raises(ConfigError, match="not a file and not a shipped robots config"):
        load_robot("no_such_robot")


FIVE_BAR = (configs_dir() / "robots" / "five_bar.toml").read_text()
PAR4 = (configs_dir() / "robots" / "par4.toml").read_text()
PRRRP = (configs_dir() / "robots" / "prrrp.toml").read_text()

FAMILY_CASES = [
    (
        FIVE_BAR.replace('working_modes = ["+", "-"]', 'working_modes = ["+"]'),
        "geometry.working_modes",
        r"expected 2 signs",
    ),
    (
        FIVE_BAR.replace('assembly_mode = "-"', 'assembly_mode = "up"'),
        "geometry.assembly_mode",
        r"expected one of \+, -",
    ),
    (
        FIVE_BAR.replace('assembly_mode = "-"', 'assembly_mode = "+"'),
        "home.pose",
        r"not in the configured assembly mode",
    ),
    (
        FIVE_BAR.replace("[0.6, 3.0]", "[3.0, 0.6]"),
        "geometry.joint_limits",
        r"expected lower < upper limit, got \[3.0, 0.6\] for joint 1",
    ),
    (
        FIVE_BAR.replace("distal_lengths = [0.35, 0.35]", "distal_lengths = [0.35, -0.35]"),
        "geometry.distal_lengths",
        r"positive",
    ),
    (FIVE_BAR.replace("pose = [0.0, 0.196]", "pose = [0.0, 0.9]"), "home.pose", r"not reachable"),
    (PAR4.replace("amplification = 3.0", "amplification = 0.0"), "geometry.amplification", r"non-zero"),
    (
        PAR4.replace("arm_length = 0.375", 'arm_length = "long"'),
        "geometry.arm_length",
        r"expected a finite number, got the string 'long'",
    ),
    (
        PAR4.replace("    [0.0, 0.06, 0.0],\n]", "]"),
        "geometry.nacelle_attachments",
        r"expected 4 rows of 3 numbers, got 3",
    ),
    (
        PAR4.replace("joint_limits = [-0.6, 1.2]", "joint_limits = [1.2, -0.6]"),
        "geometry.joint_limits",
        r"lower < upper",
    ),
    (PAR4.replace('elbow = "out"', 'elbow = "up"'), "geometry.elbow", r"expected one of out, in"),
    (
        PAR4.replace("pose = [0.1, 0.0, -0.75, 0.0]", "pose = [0.1, 0.0, -0.75, 3.0]"),
        "home.pose",
        r"not reachable",
    ),
    (
        PRRRP.replace("rail_direction = [1.0, 0.0]", "rail_direction = [0.0, 0.0]"),
        "geometry.rail_direction",
        r"non-zero",
    ),
    (
        PRRRP.replace("link_lengths = [0.35, 0.35]", "link_lengths = [0.35, 0.35, 0.3]"),
        "geometry.link_lengths",
        r"expected 2 numbers, got 3",
    ),
    (PRRRP + "\n[geometry2]\n", "geometry2", r"unknown key"),
]


@pytest.mark.parametrize(("text", "key", "pattern"), FAMILY_CASES)
def test_bad_family_file_names_file_key_and_expectation(
    tmp_path: Path, text: str, key: str, pattern: str
) -> None:
    path = write(tmp_path, text)
    err = error_of(path)
    assert (err.source, err.key) == (str(path), key), str(err)
    assert re.search(pattern, err.problem), err.problem


def test_sections_owned_by_other_parts_are_kept_raw(tmp_path: Path) -> None:
    robot = load_robot(write(tmp_path, minimal() + "[camera]\nwidth = 1024\n[control]\ngain = 2.0\n"))
    assert robot.sections == {"camera": {"width": 1024}, "control": {"gain": 2.0}}
