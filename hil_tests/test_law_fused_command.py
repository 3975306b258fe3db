"""The leg laws' one-call command (``LegLaw._fast_command``: the law kernels ``distance_law``,
``par4_law`` and ``planar_law`` of control/laws/kernels.py) against the law's general path — the
separate calls it fuses (``Law.compute``'s finiteness check, ``LegLaw._step`` with its pose estimate,
``robot.dinv_compiled``, ``fastpath.twist_and_conds``), which is the reference: the same law with the
one-call path switched off (``_fast_family = None``).

On the bench's measurements (``jointfree bench --only laws``: geometric camera, converging path,
ping-pong order) and on variations the bench does not reach: lost edges and legs, a subset of the
legs, a cold start after a reset, velocity limits with an adaptive gain, read-only arrays, and the
stops (NaN, too few legs, a measurement the model cannot fit), where the one-call path must hand over
to the general path and say exactly what it says. q̇ and the twist agree to 1e-12 of their scale
(the error and interaction are formed per 3×3 block in the kernel, by BLAS on the block-diagonal
matrix in the general path: rounding differs in the last bits).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pytest
from numba.core.registry import CPUDispatcher

from jointfree.bench_suite import _converging_path, _ping_pong, _sim_frames
from jointfree.control.laws import kernels as kern
from jointfree.control.laws import make_law
from jointfree.control.laws.base import LawOutput
from jointfree.control.laws.gains import AdaptiveGain
from jointfree.control.laws.legs import LegLaw, _finite_args
from jointfree.control.laws.limits import Limits
from jointfree.errors import JointfreeError
from jointfree.robots import load_robot
from jointfree.vision.camera_setup import load_camera_setup
from jointfree.vision.features import Measurement

ROBOTS = ("gough_stewart", "par4", "five_bar", "prrrp", "cable_planar")
LEG_LAWS = ("leg-direction", "leg-edge", "line")
LAW_KERNELS = ("distance_law", "par4_law", "planar_law")

_cache: dict[str, tuple[Any, Any, list[np.ndarray], list[Measurement]]] = {}


def _bench_inputs(name: str) -> tuple[Any, Any, list[np.ndarray], list[Measurement]]:
    """(robot, camera setup, poses, measurements) as the bench's law benchmark builds them."""
    if name not in _cache:
        robot = load_robot(name)
        setup = load_camera_setup(robot)
        poses = _converging_path(robot, 30)
        meas = [f.measurement for f in _sim_frames(robot, setup, poses, mode="geometric")]
        _cache[name] = (robot, setup, poses, meas)
    return _cache[name]


def _pair(law_name: str, name: str, **opts: Any) -> tuple[LegLaw, LegLaw] | None:
    """(law with the one-call path, the same law on its general path), or None when refused."""
    robot, setup, poses, _ = _bench_inputs(name)
    kw: dict[str, Any] = {"gain": 2.0, "initial_guess_T": poses[0], **opts}
    try:
        fused = make_law(law_name, robot, setup, robot.home_T, **kw)
        general = make_law(law_name, robot, setup, robot.home_T, **kw)
    except JointfreeError:  # a law that cannot control this robot (paper 003 §1)
        return None
    assert isinstance(fused, LegLaw) and isinstance(general, LegLaw)
    assert fused._fast_family is not None, f"{name}/{law_name}: no one-call path"
    general._fast_family = None
    return fused, general


def _count_fused(law: LegLaw) -> list[int]:
    """Count the frames the one-call path served (it returns a result, not None)."""
    served = [0]
    inner = law._fast_command

    def counted(m: Measurement) -> Any:
        out = inner(m)
        served[0] += out is not None
        return out

    law._fast_command = counted  # type: ignore[method-assign]
    return served


def _assert_same(a: LawOutput, b: LawOutput, where: str) -> None:
    assert a.stop_reason == b.stop_reason, (where, a.stop_message, b.stop_message)
    assert a.stop_message == b.stop_message, where
    for field in ("qdot", "twist", "error"):
        x, y = getattr(a, field), getattr(b, field)
        assert x.shape == y.shape, (where, field)
        scale = max(float(np.max(np.abs(y))) if y.size else 0.0, 1e-300)
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-12 * scale, err_msg=f"{where} {field}")
    for field in ("error_norm", "gain", "cond_interaction", "cond_dinv", "limit_scale", "slowdown"):
        x, y = getattr(a, field), getattr(b, field)
        assert x == pytest.approx(y, rel=1e-9, nan_ok=True), (where, field, x, y)
    if b.base_T_platform is None:
        assert a.base_T_platform is None, where
    else:
        np.testing.assert_allclose(a.base_T_platform, b.base_T_platform, rtol=0, atol=1e-13, err_msg=where)


def _run_both(
    fused: LegLaw, general: LegLaw, meas: Sequence[Measurement], n: int, where: str
) -> tuple[int, list[LawOutput]]:
    """Both laws over ``n`` frames of ``meas`` in the bench's ping-pong order; (frames the one-call
    path served, the outputs)."""
    served = _count_fused(fused)
    order = _ping_pong(len(meas))
    outs = []
    for k in range(n):
        m = meas[next(order)]
        a, b = fused.compute(m), general.compute(m)
        _assert_same(a, b, f"{where} frame {k}")
        outs.append(a)
    return served[0], outs


@pytest.mark.parametrize("name", ROBOTS)
def test_the_one_call_command_is_the_general_path_on_the_bench_measurements(name: str) -> None:
    _, _, _, meas = _bench_inputs(name)
    for law_name in LEG_LAWS:
        pair = _pair(law_name, name)
        if pair is None:
            continue
        served, outs = _run_both(*pair, meas, 80, f"{name}/{law_name}")
        assert all(o.stop_reason is None for o in outs), [o.stop_message for o in outs if o.stop_reason]
        assert served == 80, f"{name}/{law_name}: the one-call path served {served} of 80 frames"
        assert any(float(np.max(np.abs(o.qdot))) > 0 for o in outs)


def _lose(m: Measurement, edges_lost: Sequence[tuple[int, int]]) -> Measurement:
    """``m`` with edges (leg, j) lost as the tracker reports them: invalid, zero normals, and the leg's
    direction and moment zero."""
    assert m.edges is not None and m.directions is not None and m.moments is not None
    edges, valid = m.edges.copy(), np.ones(m.edges.shape[:2], dtype=bool)
    u, h = m.directions.copy(), m.moments.copy()
    for leg, j in edges_lost:
        valid[leg, j] = False
        edges[leg, j] = 0.0
        u[leg] = 0.0
        h[leg] = 0.0
    return dataclasses.replace(m, edges=edges, edge_valid=valid, directions=u, moments=h)


@pytest.mark.parametrize("name", ROBOTS)
def test_lost_edges_and_legs_give_the_general_paths_command_or_stop(name: str) -> None:
    robot, _, _, meas = _bench_inputs(name)
    n = robot.n_legs
    patterns: list[list[tuple[int, int]]] = [[(0, 0)], [(n - 1, 0), (n - 1, 1)]]
    if n > 2:
        patterns.append([(1, 0), (1, 1), (2, 1)])
    patterns.append([(i, j) for i in range(n) for j in range(2)])  # everything lost: tracking stop
    for law_name in LEG_LAWS:
        pair = _pair(law_name, name)
        if pair is None:
            continue
        for lost in patterns:
            frames = [_lose(m, lost) for m in meas[:12]]
            served, outs = _run_both(*pair, frames, 16, f"{name}/{law_name} lost {lost}")
            if len(lost) == 2 * n:
                assert all(o.stop_reason == "tracking_lost" for o in outs)
                continue
            # the one-call path serves every frame whose least squares take the direct solves: cond(N)
            # < 1000 (kernels.lsq_solve) and cond(D_inv) < 316 (kernels.gram_cond); beyond, with legs
            # hidden near the leg-edge law's slow threshold, the general path's eigen solve runs
            direct = sum(
                o.stop_reason is None and o.cond_interaction < 900 and o.cond_dinv < 300 for o in outs
            )
            assert served >= direct, f"{name}/{law_name} lost {lost}: served {served}, direct {direct}"


@pytest.mark.parametrize("name", ["gough_stewart", "par4", "cable_planar"])
def test_a_subset_of_legs_and_a_cold_start_after_reset(name: str) -> None:
    robot, _, _, meas = _bench_inputs(name)
    legs = [i for i in range(robot.n_legs) if i != 1]
    for law_name in LEG_LAWS:
        pair = _pair(law_name, name, legs=legs)
        if pair is None:
            continue
        fused, general = pair
        served, _ = _run_both(fused, general, meas, 20, f"{name}/{law_name} legs {legs}")
        assert served == 20
        fused.reset()
        general.reset()
        assert fused._T_est is None
        served, _ = _run_both(fused, general, meas[::-1], 10, f"{name}/{law_name} after reset")
        assert served == 10
        # a new target: the kernel's constants (desired features, their skew blocks) follow
        target = robot.move(robot.home_T, 0.02 * robot.workspace_half_range())
        fused.set_target(target)
        general.set_target(target)
        served, _ = _run_both(fused, general, meas, 10, f"{name}/{law_name} new target")
        assert served == 10


@pytest.mark.parametrize("name", ["gough_stewart", "par4", "five_bar"])
def test_limits_and_an_adaptive_gain_act_on_the_one_call_command_as_on_the_general_one(name: str) -> None:
    _, _, _, meas = _bench_inputs(name)
    limits = Limits(max_joint_velocity=0.002, max_joint_acceleration=0.05)
    gain = AdaptiveGain(lambda_0=4.0, lambda_inf=1.0, k=30.0)
    for law_name in LEG_LAWS:
        pair = _pair(law_name, name, limits=limits, gain=gain)
        if pair is None:
            continue
        served, outs = _run_both(*pair, meas, 30, f"{name}/{law_name} limited")
        assert served == 30
        assert any(0.0 < o.limit_scale < 1.0 for o in outs)  # the limits acted


def _read_only(m: Measurement) -> Measurement:
    def ro(a: np.ndarray | None) -> np.ndarray | None:
        if a is None:
            return None
        out = np.array(a)
        out.flags.writeable = False
        return out

    return dataclasses.replace(
        m,
        cam_T_pattern=ro(m.cam_T_pattern),
        edges=ro(m.edges),
        edge_valid=ro(m.edge_valid),
        directions=ro(m.directions),
        moments=ro(m.moments),
    )


def test_read_only_and_foreign_measurement_arrays_compile_no_second_variant() -> None:
    for name in ROBOTS:
        _, _, _, meas = _bench_inputs(name)
        for law_name in LEG_LAWS:
            pair = _pair(law_name, name)
            if pair is None:
                continue
            frames = [_read_only(m) for m in meas[:6]]
            # Fortran-ordered edges, float32 directions: other layouts, still the same answers
            frames += [
                dataclasses.replace(
                    m, edges=np.asfortranarray(m.edges), directions=m.directions.astype(np.float32)
                )
                for m in meas[6:10]
                if m.edges is not None and m.directions is not None
            ]
            served, _ = _run_both(*pair, frames, 10, f"{name}/{law_name} read-only")
            assert served == 10
    for n in LAW_KERNELS:
        assert len(getattr(kern, n).signatures) == 1, (n, getattr(kern, n).signatures)


def _stops(name: str, law_name: str, bad: Callable[[Measurement], Measurement], *reasons: str) -> None:
    pair = _pair(law_name, name)
    if pair is None:
        return
    fused, general = pair
    _, _, _, meas = _bench_inputs(name)
    for m in meas[:3]:  # warm estimates
        _assert_same(fused.compute(m), general.compute(m), "warm-up")
    T_before = None if fused._T_est is None else fused._T_est.copy()
    a, b = fused.compute(bad(meas[3])), general.compute(bad(meas[3]))
    _assert_same(a, b, f"{name}/{law_name} {reasons}")
    assert a.stop_reason in reasons, (a.stop_reason, a.stop_message)
    if reasons == ("bad_measurement",):  # refused before the estimate: the estimate is kept
        assert T_before is not None and fused._T_est is not None
        np.testing.assert_array_equal(fused._T_est, T_before)
    # and the next good frame: the same command again
    _assert_same(fused.compute(meas[4]), general.compute(meas[4]), f"{name}/{law_name} after {reasons}")


def _nan_in(field: str) -> Callable[[Measurement], Measurement]:
    def bad(m: Measurement) -> Measurement:
        a = np.array(getattr(m, field), dtype=float)
        a.reshape(-1)[1] = np.nan
        return dataclasses.replace(m, **{field: a})

    return bad


def _far(m: Measurement) -> Measurement:
    """The edges of another robot: no pose of this one fits them."""
    assert m.edges is not None
    rng = np.random.default_rng(3)
    e = rng.normal(size=m.edges.shape)
    e /= np.linalg.norm(e, axis=-1, keepdims=True)
    u = rng.normal(size=(m.edges.shape[0], 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    return dataclasses.replace(m, edges=e, directions=u, moments=rng.normal(size=u.shape))


@pytest.mark.parametrize("name", ["gough_stewart", "par4", "five_bar"])
def test_stops_are_the_general_paths_stops(name: str) -> None:
    for law_name in LEG_LAWS:
        # a NaN in a field the law does not even read: Law.compute's check still stops it
        _stops(name, law_name, _nan_in("cam_T_pattern"), "bad_measurement")
        _stops(name, law_name, _nan_in("edges"), "bad_measurement")
        # the model fits no pose (or the fit leaves the model's workspace on the way)
        _stops(name, law_name, _far, "pose_estimate_failed", "kinematics")


def test_the_law_kernels_are_compiled_when_the_law_is_built() -> None:
    """Before the first control cycle (the runners build the laws before they enable the drives)."""
    for name, kernel in (("gough_stewart", "distance_law"), ("par4", "par4_law"), ("five_bar", "planar_law")):
        pair = _pair("leg-edge", name)
        assert pair is not None
        dispatcher = getattr(kern, kernel)
        assert isinstance(dispatcher, CPUDispatcher)
        assert len(dispatcher.signatures) == 1, (kernel, dispatcher.signatures)


@pytest.mark.parametrize("name", ROBOTS)
def test_the_common_measurements_shortcut_gives_the_general_inputs(name: str) -> None:
    """Each law's shortcut to the kernel's inputs (``_fast_inputs`` on float64, all-legs
    measurements) gives exactly what ``measured_flat`` and ``estimator_features`` give (LegLaw's)."""
    robot, _, _, meas = _bench_inputs(name)
    frames = [
        meas[0],
        _lose(meas[1], [(0, 0)]),
        _lose(meas[2], [(robot.n_legs - 1, 0), (robot.n_legs - 1, 1)]),
    ]
    frames.append(dataclasses.replace(meas[3], edge_valid=None))
    for law_name in LEG_LAWS:
        pair = _pair(law_name, name)
        if pair is None:
            continue
        law = pair[0]
        assert law._lean_inputs, f"{name}/{law_name}: no shortcut"
        for m in frames:
            finite = _finite_args(m)
            assert finite is not None
            lean = law._fast_inputs(m, finite)
            general = LegLaw._fast_inputs(law, m, finite)
            assert lean is not None and general is not None
            assert lean[0] == general[0]
            for a, b in zip(lean[1:], general[1:]):
                assert a.dtype == b.dtype and a.flags.c_contiguous and a.flags.writeable
                np.testing.assert_array_equal(a, b)
