"""The compiled kernels of the leg laws (control/laws/kernels.py) beyond what the equivalence tests cover.

test_laws_fast_path_equivalence.py checks every law against a straightforward implementation and the
camera model against ``interaction.LineModel``; test_laws_speed_paths_kernels.py the fused features
against the line Jacobians and the small solvers against numpy. Here: the estimate's fused
Gauss–Newton step against its two parts, the kernels' failure codes against the Python models'
errors and fall-backs, that one compiled variant of each kernel serves every robot and law (CI
compiles once per process), and that leg directions from edges-only measurements compute the lines once.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import types
from typing import Any

import numpy as np
import pytest
from numba.core.registry import CPUDispatcher

from jointfree.control.kinematics.base import inverse_pose, pose_from_rotvec
from jointfree.control.laws import LAWS, make_law
from jointfree.control.laws import kernels as kern
from jointfree.control.laws.fastpath import (
    _CHOLESKY_COND_MAX,
    _DIRECT_SOLVE_EIG_RATIO,
    CameraLegModel,
    gn_move,
    gn_step,
    gram_cond,
    lsq_twist,
    matrix_cond,
    move,
)
from jointfree.control.laws.kinematic_sim import GeometricFeatureCamera
from jointfree.errors import JointfreeError, KinematicsError
from jointfree.robots import load_robot
from jointfree.vision.camera_setup import default_camera_setup

ROBOTS = ("gough_stewart", "par4", "five_bar", "prrrp", "cable_planar")


def _gn_move(
    T: np.ndarray, J: np.ndarray, r: np.ndarray, axes: tuple[int, ...]
) -> tuple[int, np.ndarray, float]:
    return kern.gn_move(
        T, J, r, np.asarray(axes, dtype=np.int64), 0.1, _CHOLESKY_COND_MAX, _DIRECT_SOLVE_EIG_RATIO
    )


@pytest.mark.parametrize("axes", [(0, 1), (0, 1, 5), (0, 1, 2, 5), (0, 1, 2, 3, 4, 5)])
def test_gn_move_is_move_of_the_damped_pseudo_inverse_step(axes: tuple[int, ...]) -> None:
    rng = np.random.default_rng(len(axes))
    dof = len(axes)
    for scale in (1e-4, 1e-2, 1.0):  # undamped, undamped, damped to 0.1
        T = pose_from_rotvec(rng.normal(size=3), rng.normal(size=3))
        J = rng.normal(size=(4 * dof, dof))
        r = rng.normal(size=4 * dof) * scale
        step = np.linalg.pinv(J) @ r
        norm = float(np.linalg.norm(step))
        want = move(T, step * min(1.0, 0.1 / norm), axes)
        status, got, got_norm = _gn_move(T, J, r, axes)
        assert status == kern.OK
        assert got_norm == pytest.approx(norm, rel=1e-12)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)
        np.testing.assert_allclose(gn_step(J, r), step, rtol=1e-10, atol=1e-15)


def test_gn_move_hands_rank_deficient_steps_to_the_eigen_path() -> None:
    rng = np.random.default_rng(3)
    T = np.eye(4)
    for dof, axes in ((2, (0, 1)), (6, (0, 1, 2, 3, 4, 5))):
        J = rng.normal(size=(12, dof))
        J[:, -1] = J[:, 0]  # two equal columns: JᵀJ singular
        r = rng.normal(size=12)
        status, T_out, norm = _gn_move(T, J, r, axes)
        assert status == kern.NEEDS_EIGEN_PATH and math.isnan(norm)
        np.testing.assert_array_equal(T_out, T)
        # gn_step then gives the pseudo-inverse's answer (the rank cut)
        np.testing.assert_allclose(gn_step(J, r), np.linalg.pinv(J) @ r, rtol=1e-8, atol=1e-12)


def test_lsq_and_gram_cond_take_the_old_paths_on_non_finite_matrices() -> None:
    """NaN never reaches numba's LAPACK (which would raise): the Python paths answer, as before."""
    N = np.ones((12, 6))
    N[3, 2] = np.nan
    x, cond = lsq_twist(N, np.ones(12))
    assert not np.any(x) and cond == math.inf  # the eigen path's answer when λmax is not > 0
    assert kern.gram_cond(N, 1e-5)[0] == kern.NEEDS_EIGEN_PATH
    D = np.eye(6)
    D[0, 0] = np.inf
    np.testing.assert_equal(gram_cond(D), matrix_cond(D))  # the singular values' answer, whatever it is


def test_a_non_finite_pose_raises_the_models_error() -> None:
    robot = load_robot("gough_stewart")
    model = CameraLegModel(robot, inverse_pose(default_camera_setup(robot).base_T_cam), np.arange(6))
    T = robot.home_T.copy()
    T[0, 3] = np.nan
    for kind in ("directions", "lines", "edges"):
        with pytest.raises(KinematicsError, match="non-finite pose"):
            model.features(T, kind)  # type: ignore[arg-type]


def test_a_camera_on_a_leg_axis_has_no_limb_edges_but_lines() -> None:
    robot = load_robot("gough_stewart")
    T = robot.home_T
    A = robot.base_joints_m[0]
    B = T[:3, :3] @ robot.platform_joints_m[0] + T[:3, 3]
    base_T_cam = np.eye(4)
    base_T_cam[:3, 3] = A - 0.5 * (B - A)  # on the axis of leg 1, below its base joint
    model = CameraLegModel(robot, inverse_pose(base_T_cam), np.arange(6))
    s, _ = model.features(T, "lines")
    assert np.all(np.isfinite(s)) and np.linalg.norm(s[3:6]) < 1e-12  # leg 1's moment about the camera
    with pytest.raises(KinematicsError, match="no limb edges"):
        model.features(T, "edges")


def _read_only(a: np.ndarray) -> np.ndarray:
    out = np.array(a, dtype=float)
    out.flags.writeable = False
    return out


def test_one_compiled_variant_of_each_kernel_serves_every_robot_and_law() -> None:
    for name in ROBOTS:
        robot = load_robot(name)
        setup = default_camera_setup(robot)
        cam = GeometricFeatureCamera(robot, setup)
        start = robot.move(robot.home_T, 0.03 * robot.workspace_half_range())
        for law_name in LAWS:
            try:
                opts = {} if law_name == "pose" else {"initial_guess_T": start}
                law = make_law(law_name, robot, setup, robot.home_T, gain=2.0, **opts)
            except JointfreeError:  # a law that cannot control this robot
                continue
            outs = [law.compute(cam.measure(start, 0.04 * k)) for k in range(3)]
            assert all(o.stop_reason is None for o in outs), [o.stop_message for o in outs]
            # read-only inputs (numba types them apart: they would compile a second variant)
            law.set_target(_read_only(robot.home_T))
            out = law.compute(cam.measure(_read_only(start), 0.2))
            assert out.stop_reason is None, out.stop_message
    compiled = {
        getattr(kern, n).py_func.__name__: len(getattr(kern, n).signatures)
        for n in dir(kern)
        if isinstance(getattr(kern, n), CPUDispatcher)
    }
    direct = (
        "distance_features",
        "par4_pose_features",
        "planar_pose_features",
        "distance_law",
        "par4_law",
        "planar_law",
        "gn_move",
        "lsq_solve",
        "gram_cond",
    )
    for n in direct:
        assert compiled[n] == 1, compiled
    # the state-input kernels run only where the compiled IKM fails (the Python model then raises)
    for n in ("par4_features", "planar_features"):
        assert compiled[n] <= 1, compiled
    # the fallback's exponential too (warmed by the leg laws; its one variant)
    assert compiled["se3_move"] == 1, compiled


def test_the_estimate_fallback_step_is_the_pseudo_inverse_step() -> None:
    """fastpath.gn_move on a rank-deficient J: the eigen path (pinv's rank cut), damped, then moved."""
    rng = np.random.default_rng(5)
    axes = np.arange(6, dtype=np.int64)
    T = pose_from_rotvec(rng.normal(size=3) * 0.1, rng.normal(size=3) * 0.1)
    J = rng.normal(size=(12, 6))
    J[:, 5] = J[:, 0]
    for scale in (1e-3, 10.0):  # undamped, damped
        r = rng.normal(size=12) * scale
        step = np.linalg.pinv(J) @ r
        norm = float(np.linalg.norm(step))
        T_next, got_norm = gn_move(T, J, r, axes)
        assert got_norm == pytest.approx(norm, rel=1e-8)
        np.testing.assert_allclose(T_next, move(T, step * min(1.0, 0.1 / norm), axes), atol=1e-12)


_NO_CACHE_SCRIPT = """
import warnings
import numpy as np
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    from jointfree.control.laws import kernels
    from jointfree.control.kinematics import fk_kernel
    from jointfree.numba_kernels import NumbaCacheWarning, njit_cached

    @njit_cached
    def twice(x):
        return 2.0 * x

    assert twice(1.5) == 3.0
    T = kernels.se3_move(np.eye(4), np.array([0.1, 0.0, 0.0]), np.array([0, 1, 5], dtype=np.int64))
    assert abs(T[0, 3] - 0.1) < 1e-15
    assert not kernels.se3_move.stats.cache_hits  # compiled here, no cache
ours = [w for w in caught if issubclass(w.category, NumbaCacheWarning)]
assert len(ours) == 1, [str(w.message) for w in caught]
assert "no writable cache directory" in str(ours[0].message)
print("ok")
"""


def test_kernels_work_without_a_writable_numba_cache() -> None:
    """A read-only install with no writable cache directory: numba refuses cache=True (RuntimeError at
    decoration); njit_cached compiles without the cache, with one warning."""
    env = dict(os.environ)
    env["NUMBA_CACHE_LOCATOR_CLASSES"] = "UserProvidedCacheLocator"
    env["NUMBA_CACHE_DIR"] = "/proc/jointfree-no-cache"  # never writable
    done = subprocess.run(
        [sys.executable, "-c", _NO_CACHE_SCRIPT], env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip() == "ok"


def test_leg_directions_from_edges_only_compute_the_lines_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """Edges-only measurements (the tracker's): the directions and the lines the pose estimate fits
    come from one ``lines_from_edges``, and the command is the one of the lines computed afresh."""
    import dataclasses

    import jointfree.control.laws.legs as legs_module

    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    cam = GeometricFeatureCamera(robot, setup)
    start = robot.move(robot.home_T, 0.03 * robot.workspace_half_range())
    frames = [
        dataclasses.replace(
            cam.measure(robot.move(start, k * np.full(6, 1e-3)), 0.04 * k), directions=None, moments=None
        )
        for k in range(3)
    ]
    cached = make_law("leg-direction", robot, setup, robot.home_T, gain=2.0, initial_guess_T=start)
    fresh = make_law("leg-direction", robot, setup, robot.home_T, gain=2.0, initial_guess_T=start)
    measured = fresh.measured_flat

    def without_cache(m: object) -> tuple[np.ndarray, np.ndarray | None]:
        out = measured(m)  # type: ignore[arg-type]
        fresh._edge_lines = None  # estimator_features computes the lines itself
        return out

    monkeypatch.setattr(fresh, "measured_flat", without_cache)
    calls: list[int] = []
    real = legs_module.lines_from_edges

    def counting(*args: object, **kwargs: object) -> tuple[np.ndarray, np.ndarray]:
        calls.append(1)
        return real(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(legs_module, "lines_from_edges", counting)
    for m in frames:
        calls.clear()
        a = cached.compute(m)
        assert len(calls) == 1
        b = fresh.compute(m)
        assert len(calls) == 3
        assert a.stop_reason is None and b.stop_reason is None
        np.testing.assert_array_equal(a.qdot, b.qdot)
        np.testing.assert_array_equal(a.base_T_platform, b.base_T_platform)


def _fresh_chains(robot: Any, T: np.ndarray) -> Any:
    """Par4Robot.chains without its memo (the computation itself)."""
    return robot._chains(
        T[:3].tolist(),
        robot.motor_points_m.tolist(),
        robot.attachments_m.tolist(),
        robot.motor_angles_rad.tolist(),
        robot.rod_m.tolist(),
    )


def test_par4_chains_memo_is_never_stale() -> None:
    robot = load_robot("par4")
    T = robot.move(robot.home_T, 0.05 * robot.workspace_half_range())
    first = robot.chains(T)
    assert robot.chains(T.copy()) is first  # the same pose by value: the memo
    assert first == _fresh_chains(robot, T)
    robot.motor_points_m[0, 0] += 1e-3  # mutated in place (same array): not the memo's geometry
    moved = robot.chains(T)
    assert moved == _fresh_chains(robot, T) and moved != first
    robot.arm_length_m += 1e-3  # a scalar of the geometry
    assert robot.chains(T) == _fresh_chains(robot, T)
    bad = T.copy()
    bad[0, 3] = np.nan
    robot.chains(T)
    with pytest.raises(KinematicsError, match="non-finite"):
        robot.chains(bad)
    with pytest.raises(KinematicsError, match="non-finite"):
        robot.chains(bad)  # again: NaN never equals the memo's key


def test_par4_leg_laws_give_the_same_qdot_with_and_without_the_chains_memo() -> None:
    robot = load_robot("par4")
    setup = default_camera_setup(robot)
    cam = GeometricFeatureCamera(robot, setup)
    start = robot.move(robot.home_T, 0.03 * robot.workspace_half_range())
    poses = [robot.move(start, 0.004 * k * robot.workspace_half_range()) for k in range(6)]
    for law_name in ("leg-direction", "leg-edge", "line"):
        outs = []
        for memo in (True, False):
            r = load_robot("par4")
            if not memo:
                r.chains = types.MethodType(_fresh_chains, r)  # type: ignore[method-assign]
            law = make_law(law_name, r, setup, robot.home_T, gain=2.0, initial_guess_T=start)
            outs.append([law.compute(cam.measure(T, 0.04 * k)).qdot for k, T in enumerate(poses)])
        np.testing.assert_array_equal(np.array(outs[0]), np.array(outs[1]))
        assert np.any(np.array(outs[0]) != 0.0)
