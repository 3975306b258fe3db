"""Config-reading helpers shared by the robot families (joint limits, home pose checks)."""

from __future__ import annotations

import numpy as np

from jointfree.config import Section
from jointfree.control.kinematics.base import ParallelRobot
from jointfree.errors import KinematicsError


def read_joint_limits(geo: Section, name: str, n: int) -> np.ndarray:
    """``[[lo, hi], …]`` (n rows) or one ``[lo, hi]`` for every joint, lo < hi. Returns (n, 2)."""
    value = geo.data.get(name)
    if isinstance(value, list) and value and not isinstance(value[0], list):
        lim = np.tile(geo.vector(name, 2), (n, 1))
    else:
        lim = geo.matrix(name, n, 2)
    bad = np.nonzero(lim[:, 0] >= lim[:, 1])[0]
    if bad.size:
        i = int(bad[0])
        raise geo.error(name, f"expected lower < upper limit, got {lim[i].tolist()} for joint {i + 1}")
    return lim


def sign_choice(sec: Section, name: str, default: str) -> int:
    """A ``"+"``/``"-"`` key as ±1."""
    return 1 if sec.string(name, default, choices=("+", "-")) == "+" else -1


def sign_list(sec: Section, name: str, n: int, default: list[str]) -> tuple[int, ...]:
    """A list of n ``"+"``/``"-"`` as ±1 each."""
    value = sec.raw(name, default)
    if not isinstance(value, list) or len(value) != n or not all(v in ("+", "-") for v in value):
        example = ", ".join('"+"' for _ in range(n))
        raise sec.error(name, f"expected {n} signs like [{example}], got {value!r}")
    return tuple(1 if v == "+" else -1 for v in value)


def check_home(root: Section, robot: ParallelRobot, home_given: bool) -> None:
    """Home must be reachable, non-singular and inside the joint limits (a ConfigError otherwise)."""
    key = "home.pose" if home_given else "geometry"
    try:
        q = robot.ikm(robot.home_T)
        D = robot.dinv(robot.home_T)
    except KinematicsError as exc:
        raise root.error(key, f"home pose is not reachable: {exc}") from None
    if not np.all(robot.within_limits(q)):
        raise root.error(key, f"home pose puts joints outside joint_limits: {np.round(q, 4).tolist()}")
    if np.linalg.cond(D) > 1e8:
        raise root.error(key, "home pose is singular (D_inv is rank deficient)")
