"""The compiled (numba) per-frame kernels of the moving-edge tracker and of the loop's vision give the
results of the numpy implementation they replace (issue 11).

Proves, on rendered hexapod frames (a converging servo and a wide sweep where edges are lost, found
again by LSD and hidden by the plate) and on a synthetic image with a per-edge search limit: the same
edges to 1e-9 in normalized coordinates, the same valid/lost flags and reasons, inlier masks, learned
polarities and blur choices as the numpy path (``EdgeTracker.use_kernels = False``, which distorted
cameras still use); and, piece by piece, the visibility masks, the measurability test, the limb-pair
check, the model edges and the Measurement's leg lines against the numpy code they replaced."""

from __future__ import annotations

import types
from typing import Any

import numpy as np
import pytest

from jointfree.control.runner import RenderedLegVision, default_start_target
from jointfree.robots import load_robot
from jointfree.sim_backends.sim_camera import make_sim_camera
from jointfree.vision import edge_tracker as et
from jointfree.vision.camera_model import CameraModel
from jointfree.vision.camera_setup import load_camera_setup
from jointfree.vision.lines import (
    align_sign,
    limb_normals,
    limb_segments,
    lines_from_edges,
    plucker_from_points,
)

TOL = 1e-9  # normalized coordinates (≈ 1e-6 px)


@pytest.fixture(scope="module")
def hexapod() -> Any:
    robot = load_robot("gough_stewart")
    return robot, load_camera_setup(robot)


@pytest.fixture(scope="module")
def frames(hexapod: Any) -> list[tuple[np.ndarray, Any]]:
    """(true pose, rendered frame): a sweep from far beyond the start to past the target (legs move
    behind the plate and across each other), then back in larger steps (the tracker loses edges)."""
    from jointfree.clock import VirtualClock

    robot, setup = hexapod
    start, target = default_start_target(robot)
    alphas = list(np.linspace(1.3, -0.5, 16)) + list(np.linspace(-0.5, 1.3, 6))
    poses = [robot.pose(target + a * (start - target)) for a in alphas]
    clock = VirtualClock()
    state = {"T": poses[0]}
    cam = make_sim_camera(
        robot, lambda: (clock.now(), state["T"]), clock, setup=setup, mode="rendered", fps=30.0
    )
    out = []
    for k, T in enumerate(poses):
        clock.set(k / 30.0)
        state["T"] = T
        out.append((T, cam.read(0.0)))
    return out


def _compare_results(a: et.EdgeTrackResult, b: et.EdgeTrackResult, where: str) -> None:
    assert np.array_equal(a.valid, b.valid), where
    assert a.reason == b.reason, where
    assert np.array_equal(a.n_sites, b.n_sites) and np.array_equal(a.n_inliers, b.n_inliers), where
    assert np.array_equal(a.inlier_mask, b.inlier_mask), where
    for name in ("normals", "residual_px", "jump_px", "inlier_ratio", "candidates_px"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape, (where, name)
        assert np.array_equal(np.isnan(x), np.isnan(y)), (where, name)
        fin = np.isfinite(x)
        assert np.array_equal(fin, np.isfinite(y)), (where, name)
        tol = TOL if name == "normals" else 1e-7  # px-valued fields: 1e-7 px
        assert np.allclose(x[fin], y[fin], rtol=0.0, atol=tol), (where, name, np.max(np.abs(x[fin] - y[fin])))


def test_loop_vision_kernels_equal_the_numpy_path(hexapod: Any, frames: list[tuple[np.ndarray, Any]]) -> None:
    robot, setup = hexapod
    rng = np.random.default_rng(3)
    laws = [types.SimpleNamespace(_T_est=None), types.SimpleNamespace(_T_est=None)]
    fast = RenderedLegVision(robot, setup, [laws[0]], frames[0][0])
    slow = RenderedLegVision(robot, setup, [laws[1]], frames[0][0])
    slow.tracker.use_kernels = False
    results: dict[str, et.EdgeTrackResult] = {}
    for name, v in (("fast", fast), ("slow", slow)):
        for method in ("track", "reacquire"):
            orig = getattr(v.tracker, method)

            def wrap(*a: Any, _o: Any = orig, _n: str = name, **k: Any) -> Any:
                r = _o(*a, **k)
                results[_n] = r
                return r

            setattr(v.tracker, method, wrap)
    lost = 0
    for k, (T, frame) in enumerate(frames):
        T_est = T.copy()
        T_est[:3, 3] += rng.normal(0.0, 0.002, 3)  # the law's estimate, a little off
        for law in laws:
            law._T_est = T_est if k % 5 else None  # sometimes no estimate: the initial guess
        ma, mb = fast(frame), slow(frame)
        _compare_results(results["fast"], results["slow"], f"frame {k}")
        assert np.array_equal(ma.edge_valid, mb.edge_valid), k
        for name in ("edges", "directions", "moments"):
            assert np.allclose(getattr(ma, name), getattr(mb, name), rtol=0.0, atol=1e-9), (k, name)
        assert np.array_equal(fast.tracker._polarity, slow.tracker._polarity), k
        assert np.array_equal(fast.tracker._blur_edge, slow.tracker._blur_edge), k
        lost += int((~ma.edge_valid).sum())
    assert fast.tracker.lsd_runs == slow.tracker.lsd_runs > 0  # re-acquisitions compared too
    # The sweep did exercise lost edges (hidden, out of range) and edges tracked on every frame.
    assert lost > 0 and lost < 12 * len(frames)


def test_leg_tracker_with_search_limit_and_other_tuning_equals_the_numpy_path(
    hexapod: Any, frames: Any
) -> None:
    """LegEdgeTracker (per-edge search limits, a second pass from the model) and a non-default tuning
    (smoothed derivative, no polarity learning), on a uint8 and a float32 image."""
    robot, setup = hexapod
    cam = setup.model
    T, frame = frames[8]
    cam_T_base = np.linalg.inv(setup.base_T_cam)
    seg = robot.leg_segments(T) @ cam_T_base[:3, :3].T + cam_T_base[:3, 3]
    for params in (et.EdgeTrackerParams(), et.EdgeTrackerParams(smooth_across=True, learn_polarity=False)):
        for image in (frame.image, frame.image.astype(np.float32)):
            a = et.LegEdgeTracker(cam, robot.leg_radius_m, params)
            b = et.LegEdgeTracker(cam, robot.leg_radius_m, params)
            b.tracker.use_kernels = False
            for step in range(3):
                ma = a.track(image, 0.0, seg if step == 0 else None)
                mb = b.track(image, 0.0, seg if step == 0 else None)
                assert a.last_result is not None and b.last_result is not None
                _compare_results(a.last_result, b.last_result, f"{params} step {step}")
                assert np.array_equal(ma.edge_valid, mb.edge_valid)
                assert np.allclose(ma.edges, mb.edges, rtol=0.0, atol=TOL)
            assert a.last_result.valid.sum() >= 6


def _reference_measurable(
    site_mask: np.ndarray, params: et.EdgeTrackerParams, in_image: np.ndarray
) -> np.ndarray:
    """measurable_edges before issue 11 (numpy)."""
    vis = np.asarray(site_mask, dtype=bool)
    m, K = vis.shape
    inside = np.asarray(in_image, dtype=bool).reshape(m, K)
    vis = vis & inside
    t = np.broadcast_to(np.arange(K, dtype=float), (m, K))
    with np.errstate(invalid="ignore", divide="ignore"):
        span = np.where(inside.any(axis=1), et._span(vis, t) / et._span(inside, t), 0.0)
    return np.asarray((vis.sum(axis=1) >= params.min_inliers) & (span >= params.min_extent_ratio))


def _reference_limb_pairs_bad(
    normals: np.ndarray, valid: np.ndarray, pred: np.ndarray, ext: np.ndarray, scale: float
) -> np.ndarray:
    """The legs LegEdgeTracker._check_limb_pairs refused before issue 11 (numpy)."""
    n = pred.shape[0]
    out = np.zeros(n, bool)
    both = valid.all(axis=1) & np.all(np.isfinite(ext), axis=(1, 2, 3))
    idx = np.flatnonzero(both)
    if not idx.size:
        return out
    L = normals[idx] / np.linalg.norm(normals[idx, :, :2], axis=-1, keepdims=True)
    P = pred[idx] / np.linalg.norm(pred[idx, :, :2], axis=-1, keepdims=True)
    mid = ext[idx].mean(axis=2)
    on_m = mid - (np.sum(L[..., :2] * mid, -1) + L[..., 2])[..., None] * L[..., :2]
    on_p = mid - (np.sum(P[..., :2] * mid, -1) + P[..., 2])[..., None] * P[..., :2]
    Lk, Pk = L[:, ::-1], P[:, ::-1]
    seps = (np.sum(Lk[..., :2] * on_m, -1) + Lk[..., 2]) * scale
    pseps = (np.sum(Pk[..., :2] * on_p, -1) + Pk[..., 2]) * scale
    ok = (seps < 0).all(axis=1) & (
        (np.abs(seps) >= 0.5 * np.abs(pseps) - 2.0) & (np.abs(seps) <= 1.5 * np.abs(pseps) + 2.0)
    ).all(axis=1)
    out[idx[~ok]] = True
    return out


def test_geometry_kernels_equal_their_numpy_versions(hexapod: Any) -> None:
    robot, setup = hexapod
    cam = setup.model
    vision = RenderedLegVision(robot, setup, [], robot.home_T)
    tracker = et.EdgeTracker(cam)
    start, target = default_start_target(robot)
    rng = np.random.default_rng(7)
    hidden = 0
    refused = 0
    for _ in range(60):
        q = target + rng.uniform(-1.5, 1.5) * (start - target) + rng.normal(0.0, 0.01, len(target))
        T = robot.pose(q)
        normals, ext, seg = vision._model_edges(T)
        # Model edges: lines.limb_normals / limb_segments, divided by the depth.
        u, h = plucker_from_points(seg[:, 0], seg[:, 1])
        assert np.allclose(normals, limb_normals(u, h, robot.leg_radius_m), rtol=0.0, atol=1e-15)
        ls = limb_segments(seg[:, 0], seg[:, 1], robot.leg_radius_m)
        assert np.allclose(ext, ls[..., :2] / ls[..., 2:3], rtol=0.0, atol=1e-15)
        # Visibility: nearer legs and the plate.
        cTp = setup.cam_T_pattern(T)
        plate = vision.plate_pattern @ cTp[:3, :3].T + cTp[:3, 3]
        for trim in (0.0, 0.08):
            g = et._site_geometry(cam, normals, ext, seg, trim, 32)
            ref_legs, ref_behind = et._legs_hide(g), et._polygons_hide(g, [plate])
            legs, behind = et._hidden_kernel(cam, normals, ext, seg, trim, 32, [plate])
            assert np.array_equal(legs, ref_legs) and np.array_equal(behind, ref_behind)
            mask = et.visible_site_mask(cam, seg, normals, ext, trim=trim, occluders_cam=[plate])
            assert np.array_equal(mask, ref_legs & ~ref_behind)
            hidden += int((~mask).sum())
        # Measurability (the sites inside the image as the tracker places them).
        inside = tracker.sites_in_image(normals.reshape(-1, 3), ext.reshape(-1, 2, 2))
        slow = et.EdgeTracker(cam)
        slow.use_kernels = False
        ref_inside = slow.sites_in_image(normals.reshape(-1, 3), ext.reshape(-1, 2, 2))
        assert np.array_equal(inside, ref_inside)
        assert np.array_equal(
            et.measurable_edges(mask, tracker.params, inside),
            _reference_measurable(mask, tracker.params, inside),
        )
        # Limb pairs: the model edges with noise, some swapped, some flagged lost.
        meas = normals + rng.normal(0.0, 2e-3, normals.shape)
        swap = rng.random(len(meas)) < 0.2  # limb 2 locked onto limb 1
        meas[swap, 1] = meas[swap, 0]
        valid = rng.random((len(meas), 2)) > 0.1
        _, _, bad = et._kernel("limb_pairs")(meas, valid, normals, ext, cam.pixel_scale)
        ref_bad = _reference_limb_pairs_bad(meas, valid, normals, ext, cam.pixel_scale)
        assert np.array_equal(bad, ref_bad)
        refused += int(bad.sum())
        # The Measurement's features, and the prediction from the last edges.
        edges, u_m, h_m = et.leg_lines(meas, valid, robot.leg_radius_m)
        both = valid.all(axis=1)
        ref_u, ref_h = lines_from_edges(np.where(both[:, None, None], meas, normals), robot.leg_radius_m)
        assert np.array_equal(edges, np.where(valid[..., None], meas, 0.0))
        assert np.allclose(u_m, np.where(both[:, None], np.nan_to_num(ref_u), 0.0), rtol=0.0, atol=1e-12)
        assert np.allclose(h_m, np.where(both[:, None], np.nan_to_num(ref_h), 0.0), rtol=0.0, atol=1e-12)
        flipped = np.where(rng.random((len(meas), 2, 1)) < 0.5, -meas, meas)
        assert np.array_equal(
            et.predict_edges(flipped, valid, normals),
            np.where(valid[..., None], align_sign(flipped, normals), normals),
        )
    assert hidden > 0 and refused > 0  # both branches exercised


def test_distorted_camera_keeps_the_numpy_path() -> None:
    cam = CameraModel.default(1024, 768, 60.0, dist=np.array([-0.12, 0.05, 0.0005, -0.0004, 0.0]))
    assert not et.EdgeTracker(cam)._kernels_apply()
    assert et.EdgeTracker(CameraModel.default())._kernels_apply()
    assert not et.EdgeTracker(
        CameraModel.default(), et.EdgeTrackerParams(candidates_per_site=2)
    )._kernels_apply()


def test_tracker_options_and_missing_predictions_equal_the_numpy_path(hexapod: Any, frames: Any) -> None:
    """EdgeTracker.track itself: rows without a prediction (NaN), no site mask, a scalar search
    limit, a search range overridden for one call, a prediction a few px off — both paths alike."""
    robot, setup = hexapod
    cam = setup.model
    vision = RenderedLegVision(robot, setup, [], frames[4][0])
    normals, ext, _ = vision._model_edges(frames[4][0])
    pred = normals.reshape(-1, 3).copy()
    pred[:, 2] += 1.5 / cam.pixel_scale  # 1.5 px off
    pred[3] = np.nan
    ext = ext.reshape(-1, 2, 2).copy()
    ext[7] = np.nan
    image = frames[4][1].image
    fast, slow = et.EdgeTracker(cam), et.EdgeTracker(cam)
    slow.use_kernels = False
    calls: list[dict[str, Any]] = [
        {},
        {"limit_px": 3.0},
        {"search_px": 5},
        {"site_mask": np.ones((12, 32), bool)},
    ]
    for kwargs in calls * 2:  # twice: the second round with learned polarities and blurs
        a = fast.track(image, pred, ext, **kwargs)
        b = slow.track(image, pred, ext, **kwargs)
        _compare_results(a, b, str(kwargs))
        assert not a.valid[3] and a.reason[3] == "no prediction" and not a.valid[7]
        assert a.valid.sum() >= 6
