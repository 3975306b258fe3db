"""Property test (hypothesis) over random distance-leg geometries written in the minimal schema:
the file loads, FK inverts the IKM and D_inv equals finite differences of the IKM."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from jointfree import load_robot


def geometry_file(seed: int, n_legs: int, planar: bool) -> str:
    rng = np.random.default_rng(seed)
    ang_a = np.sort(rng.uniform(0, 2 * np.pi, n_legs))
    ang_b = ang_a + rng.uniform(-0.6, 0.6, n_legs)
    ra, rb = rng.uniform(0.25, 0.6), rng.uniform(0.05, 0.2)
    A = np.stack([ra * np.cos(ang_a), ra * np.sin(ang_a), np.zeros(n_legs)], axis=1)
    B = np.stack([rb * np.cos(ang_b), rb * np.sin(ang_b), np.zeros(n_legs)], axis=1)
    if not planar:
        A[:, 2] = rng.uniform(-0.02, 0.02, n_legs)
        B[:, 2] = rng.uniform(-0.02, 0.02, n_legs)
    height = 0.0 if planar else rng.uniform(0.3, 0.8)
    q_home = np.linalg.norm(B + np.array([0.0, 0.0, height]) - A, axis=1)
    lo, hi = float(q_home.min()) - 0.05, float(q_home.max()) + 0.05

    def rows(m: np.ndarray) -> str:
        return "[" + ", ".join("[" + ", ".join(f"{v:.9f}" for v in r) + "]" for r in m) + "]"

    home = "[0.0, 0.0, 0.0]" if planar else f"[0.0, 0.0, {height:.9f}, 0.0, 0.0, 0.0]"
    return (
        f'name = "random{seed}"\nkind = "gough_stewart"\nplanar = {"true" if planar else "false"}\n'
        f"[geometry]\nbase_joints = {rows(A)}\nplatform_joints = {rows(B)}\n"
        f"leg_length_limits = [{lo:.9f}, {hi:.9f}]\nleg_radius = 0.01\n[home]\npose = {home}\n"
    )


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    n_legs=st.integers(6, 9),
    planar=st.booleans(),
)
# Near-singular 3-leg planar geometry (cond 4.6e3): FK from home lands on another assembly mode 1.9 mm away.
@example(seed=0, n_legs=6, planar=True)
def test_random_geometries_roundtrip_and_differentiate(seed: int, n_legs: int, planar: bool) -> None:
    if planar:
        n_legs -= 3  # 3–6 legs for 3 DOF
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "random.toml"
        path.write_text(geometry_file(seed, n_legs, planar))
        robot = load_robot(path)
    assert robot.n_legs == n_legs and robot.dof == (3 if planar else 6)
    rng = np.random.default_rng(seed)
    T = robot.move(robot.home_T, rng.uniform(-1, 1, robot.dof) * 0.01)
    D = robot.dinv(T)
    if np.linalg.cond(D) > 1e5:
        return  # a random geometry may be (near) singular: nothing to differentiate there
    q = robot.ikm(T)
    T_fk = robot.fkm(q, robot.home_T)
    # FK always inverts the IKM. A non-redundant robot has several assembly modes, and near a singularity
    # they come close to each other: there, FK from home may rightly find another one, so the pose is
    # compared only where the geometry is well conditioned.
    np.testing.assert_allclose(robot.ikm(T_fk), q, atol=1e-9)
    if np.linalg.cond(D) < 1e3:
        np.testing.assert_allclose(T_fk, T, atol=1e-9)
    h = 1e-6
    D_fd = np.zeros_like(D)
    for k in range(robot.dof):
        e = np.zeros(robot.dof)
        e[k] = h
        D_fd[:, k] = (robot.ikm(robot.move(T, e)) - robot.ikm(robot.move(T, -e))) / (2 * h)
    assert np.abs(D_fd - D).max() <= 1e-6 * np.abs(D).max()
