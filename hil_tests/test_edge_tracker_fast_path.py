"""The compiled (numba) per-frame kernels of the moving-edge tracker and of the loop's vision give the
results of the numpy implementation they replace (issue 11).

Proves, on rendered hexapod frames (a converging servo and a wide sweep where edges are lost, found
again by LSD and hidden by the plate) and on a synthetic image with a per-edge search limit: the same
edges to 1e-9 in normalized coordinates, the same valid/lost flags and reasons, inlier masks, learned
polarities and blur choices as the numpy path (``EdgeTracker.use_kernels = False``, which distorted
cameras still use); and, piece by piece, the visibility masks, the measurability test, the limb-pair
check, the model edges and the Measurement's leg lines against the numpy code they replaced (the
visibility references live here). Also: building the loop's vision compiles (or loads) every kernel
and tracking then compiles none, read-only inputs compile no second variant, model edges behind the
camera have no extent, and a non-finite float image is refused."""

from __future__ import annotations

import types
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import pytest

from jointfree.control.runner import RenderedLegVision, default_start_target
from jointfree.robots import load_robot
from jointfree.sim_backends.sim_camera import frames_at_poses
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
    robot, setup = hexapod
    start, target = default_start_target(robot)
    alphas = list(np.linspace(1.3, -0.5, 16)) + list(np.linspace(-0.5, 1.3, 6))
    poses = [robot.pose(target + a * (start - target)) for a in alphas]
    return list(zip(poses, frames_at_poses(robot, setup, poses, mode="rendered", fps=30.0)))


# -- numpy references of the visibility kernel (edge_kernels.visible), as before issue 11 ----------------


def site_points(normals: Any, extents_xy: Any, K: int) -> np.ndarray:
    """(Reference, numpy: the layout of the visibility kernel.) Where :meth:`EdgeTracker.track` puts its K sites: the extents (m, 2, 2) slid onto the lines
    (m, 3), normalized coordinates → (m, K, 2)."""
    n = np.asarray(normals, dtype=float).reshape(-1, 3)
    ends = np.asarray(extents_xy, dtype=float).reshape(-1, 2, 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        nn = n / np.linalg.norm(n[:, :2], axis=1, keepdims=True)
    d = np.einsum("mek,mk->me", ends, nn[:, :2]) + nn[:, None, 2]
    return et._sites_on(ends - d[..., None] * nn[:, None, :2], K)


@dataclass(frozen=True)
class _SiteGeometry:
    """What the occlusion tests need of n legs' 2·K sites per leg (limb 1's K sites, then limb 2's).

    Attributes:
        edges: (n, 2, 3) limb normals (camera frame) the sites lie on.
        segments: (n, 2, 3) leg axis segments, camera frame, m.
        xy: (n, 2K, 2) the sites, normalized coordinates (:func:`site_points`).
        z_m: (n, 2K) depth of each site's own leg there, m (interpolated along the axis, trim included).
        margin: how far outside an occluder's outline a site still counts as hidden, normalized
            units (the step window and a bit: the search reads that far across the edge).
    """

    edges: np.ndarray
    segments: np.ndarray
    xy: np.ndarray
    z_m: np.ndarray
    margin: float


def _site_geometry(
    camera: CameraModel,
    edges: np.ndarray,
    extents: np.ndarray,
    segments: np.ndarray,
    trim: float,
    K: int,
) -> _SiteGeometry:
    """The sites of ``edges`` (n, 2, 3) over ``extents`` (n, 2, 2, 2), with their legs' depths from
    ``segments`` (n, 2, 3)."""
    n = edges.shape[0]
    xy = site_points(edges.reshape(-1, 3), extents.reshape(-1, 2, 2), K).reshape(n, 2 * K, 2)
    # Where along its own leg axis (0 … 1, trim included) each site of the leg's two edges sits.
    t_site = np.tile(trim + (1.0 - 2.0 * trim) * ((np.arange(K) + 0.5) / K), 2)
    z0, dz = segments[:, 0, 2:3], segments[:, 1, 2:3] - segments[:, 0, 2:3]
    return _SiteGeometry(edges, segments, xy, z0 + t_site[None, :] * dz, (et._WIN + 2) / camera.pixel_scale)


def _legs_hide(g: _SiteGeometry) -> np.ndarray:
    """(n·2, K) sites not hidden behind a nearer leg (paper 001 §8: a leg in front hides the one
    behind). A site is hidden when it lies inside another leg's predicted silhouette grown by the
    margin, within that leg's length, and that leg is nearer there."""
    n = g.edges.shape[0]
    seg = g.segments
    with np.errstate(invalid="ignore", divide="ignore"):
        L = g.edges / np.linalg.norm(g.edges[..., :2], axis=-1, keepdims=True)  # (n, 2, 3)
        a = seg[:, 0, :2] / seg[:, 0, 2:3]  # axis ends, normalized (n, 2)
        b = seg[:, 1, :2] / seg[:, 1, 2:3]
    ab = b - a
    ab2 = np.maximum(np.sum(ab * ab, axis=1), 1e-12)
    z0, dz = seg[:, 0, 2], seg[:, 1, 2] - seg[:, 0, 2]
    # All pairs at once, one product: site s of leg i against leg j's two limbs and its axis,
    # laid out (i·s, [limb 1 | limb 2 | axis] × j).
    W = np.concatenate([L[:, 0, :2], L[:, 1, :2], ab / ab2[:, None]], axis=0).T  # (2, 3n)
    off = np.concatenate([L[:, 0, 2], L[:, 1, 2], -np.sum(a * ab, axis=1) / ab2])  # (3n,)
    q = (g.xy.reshape(-1, 2) @ W + off).reshape(n, -1, 3, n)
    s1, s2, t = q[:, :, 0], q[:, :, 1], q[:, :, 2]  # (i, s, j)
    inside = (s1 < g.margin) & (s2 < g.margin) & (t > -0.05) & (t < 1.05)
    z_j = z0 + np.clip(t, 0.0, 1.0) * dz
    nearer = inside & (z_j < g.z_m[:, :, None])
    nearer[np.arange(n), :, np.arange(n)] = False  # a leg does not hide itself
    return ~nearer.any(axis=2).reshape(n * 2, -1)


def _polygons_hide(g: _SiteGeometry, polygons: Any) -> np.ndarray:
    """(n·2, K) sites that fall inside one of the planar convex ``polygons`` (camera frame; grown by
    the margin) where the polygon is nearer than the leg."""
    n = g.edges.shape[0]
    flat = g.xy.reshape(-1, 2)
    z_leg = g.z_m.reshape(-1)
    hidden = np.zeros(len(flat), bool)
    for poly in polygons:
        V = np.asarray(poly, dtype=float).reshape(-1, 3)
        if len(V) < 3 or not (V[:, 2] > 1e-6).all():
            continue
        v2 = V[:, :2] / V[:, 2:3]
        hull = cv2.convexHull(v2.astype(np.float32)).reshape(-1, 2).astype(float)
        if len(hull) < 3:
            continue
        # Inside the hull grown by the margin: on the inner side of every edge. cv2.convexHull
        # returns the vertices in order; the sign of the area tells which way round.
        e = np.roll(hull, -1, axis=0) - hull
        area2 = float(np.sum(hull[:, 0] * np.roll(hull[:, 1], -1) - np.roll(hull[:, 0], -1) * hull[:, 1]))
        nrm = np.stack([e[:, 1], -e[:, 0]], axis=1) * (1.0 if area2 > 0 else -1.0)  # outward normals
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        inside = ((flat @ nrm.T - np.sum(nrm * hull, axis=1)) < g.margin).all(axis=1)
        # Depth of the polygon's plane along each site's ray (x, y, 1).
        e1, e2 = V[1] - V[0], V[2] - V[0]
        pn = np.array(
            [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]]
        )
        with np.errstate(invalid="ignore", divide="ignore"):
            z_poly = (pn @ V[0]) / (flat @ pn[:2] + pn[2])
        hidden |= inside & (z_poly > 0) & (z_poly < z_leg)
    return hidden.reshape(n * 2, -1)


def _compare_results(a: et.EdgeTrackResult, b: et.EdgeTrackResult, where: str) -> None:
    assert np.array_equal(a.valid, b.valid), where
    assert a.reason == b.reason, where
    assert np.array_equal(a.n_sites, b.n_sites) and np.array_equal(a.n_inliers, b.n_inliers), where
    # A lost edge's RANSAC may settle a near-tie (equal scores to rounding) either way: its inliers and
    # its jump are compared only where the edge is valid (where they matter).
    v = a.valid
    assert np.array_equal(a.inlier_mask[v], b.inlier_mask[v]), where
    for name in ("normals", "residual_px", "jump_px", "inlier_ratio", "candidates_px"):
        x, y = getattr(a, name), getattr(b, name)
        if name == "jump_px":
            x, y = x[v], y[v]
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
    one_call: list[bool] = []  # per frame of the fast vision: tracked in one call (track_leg_frame)
    track_leg_frame = fast.tracker.track_leg_frame

    def spy(*a: Any) -> Any:
        lf = track_leg_frame(*a)
        one_call.append(lf.result is not None)
        return lf

    fast.tracker.track_leg_frame = spy  # type: ignore[method-assign]
    lost = 0
    for k, (T, frame) in enumerate(frames):
        T_est = T.copy()
        T_est[:3, 3] += rng.normal(0.0, 0.002, 3)  # the law's estimate, a little off
        for law in laws:
            law._T_est = T_est if k % 5 else None  # sometimes no estimate: the initial guess
        ma, mb = fast(frame), slow(frame)
        # The result of the frame, leg checks applied (the one-call path's or track()'s/reacquire()'s).
        _compare_results(fast.last_result, slow.last_result, f"frame {k}")
        assert np.array_equal(ma.edge_valid, mb.edge_valid), k
        for name in ("edges", "directions", "moments"):
            assert np.allclose(getattr(ma, name), getattr(mb, name), rtol=0.0, atol=1e-9), (k, name)
        assert np.array_equal(fast.tracker._polarity, slow.tracker._polarity), k
        assert np.array_equal(fast.tracker._blur_edge, slow.tracker._blur_edge), k
        lost += int((~ma.edge_valid).sum())
    assert fast.tracker.lsd_runs == slow.tracker.lsd_runs > 0  # re-acquisitions compared too
    # Most frames took the one-call path; the others (edges to re-acquire) were compared too.
    assert len(one_call) == len(frames) and len(frames) // 2 < sum(one_call) < len(frames)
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
            g = _site_geometry(cam, normals, ext, seg, trim, 32)
            ref_legs, ref_behind = _legs_hide(g), _polygons_hide(g, [plate])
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


# -- compiled before the loop, one variant each (warm_kernels, as_f64 at the call sites) -------------
def _signatures() -> dict[str, int]:
    return {name: len(et._kernel(name).signatures) for name in et.KERNEL_NAMES}


def _read_only(a: Any) -> np.ndarray:
    out = np.array(a)
    out.setflags(write=False)
    return out


_FRESH_PROCESS = """
import json, types
from jointfree.control.runner import RenderedLegVision
from jointfree.robots import load_robot
from jointfree.vision import edge_tracker as et
from jointfree.vision.camera_setup import load_camera_setup
robot = load_robot("gough_stewart")
setup = load_camera_setup(robot)
before = {name: len(et._kernel(name).signatures) for name in et.KERNEL_NAMES}
RenderedLegVision(robot, setup, [types.SimpleNamespace(_T_est=None)], robot.home_T)
after = {name: len(et._kernel(name).signatures) for name in et.KERNEL_NAMES}
print(json.dumps([before, after]))
"""


def test_the_loop_vision_compiles_every_kernel_when_built_and_none_while_tracking(
    hexapod: Any, frames: list[tuple[np.ndarray, Any]]
) -> None:
    import json
    import subprocess
    import sys

    # In a fresh process (no kernel used yet): building the vision compiles (or loads) every kernel.
    out = subprocess.run(
        [sys.executable, "-c", _FRESH_PROCESS], capture_output=True, text=True, check=True, timeout=600
    )
    before, after = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(after) == set(et.KERNEL_NAMES)
    assert all(n == 0 for n in before.values()) and all(n >= 1 for n in after.values()), (before, after)
    # Here: the vision's frames (the first re-acquires every edge with LSD; later ones track, lose,
    # find) compile nothing more.
    robot, setup = hexapod
    law = types.SimpleNamespace(_T_est=None)
    vision = RenderedLegVision(robot, setup, [law], frames[0][0])
    built = _signatures()
    assert all(n >= 1 for n in built.values()), built
    valid = 0
    for k, (T, frame) in enumerate(frames[:8]):
        law._T_est = T if k % 3 else None
        valid += int(vision(frame).edge_valid.sum())
    assert valid > 0 and vision.tracker.lsd_runs > 0
    assert _signatures() == built  # no kernel compiled inside a control cycle


def test_read_only_inputs_compile_no_second_variant_and_give_the_same_results(
    hexapod: Any, frames: list[tuple[np.ndarray, Any]]
) -> None:
    robot, setup = hexapod
    cam = setup.model
    T, frame = frames[5]
    vision = RenderedLegVision(robot, setup, [], T)  # warms every kernel
    _, _, seg = vision._model_edges(T)
    cTp = setup.cam_T_pattern(T)
    plate = vision.plate_pattern @ cTp[:3, :3].T + cTp[:3, 3]
    n = robot.n_legs
    R = np.full(n, robot.leg_radius_m)

    def run(f: Any) -> list[Any]:
        """Every public entry point of the kernels, on inputs passed through ``f``."""
        edges, xy = et.model_limb_edges(f(seg), f(R))
        valid = np.ones((n, 2), bool)
        valid[1, 0] = False
        pred = et.predict_edges(f(edges), f(valid), f(edges))
        mask = et.visible_site_mask(cam, f(seg), f(pred), f(xy), occluders_cam=[f(plate)])
        tracker = et.EdgeTracker(cam)
        flat_pred, flat_ext = f(pred.reshape(-1, 3)), f(xy.reshape(-1, 2, 2))
        inside = tracker.sites_in_image(flat_pred, flat_ext)
        meas = et.measurable_edges(f(mask), tracker.params, f(inside))
        res = tracker.track(
            f(frame.image), flat_pred, flat_ext, site_mask=f(mask), limit_px=f(np.full(2 * n, 4.0))
        )
        legs = et.LegEdgeTracker(cam, f(R))
        legs.check(res, f(pred), f(xy), f(valid))
        lines = et.leg_lines(f(res.normals.reshape(n, 2, 3)), f(res.valid.reshape(n, 2)), f(R))
        m = legs.track(f(frame.image), 0.0, f(seg))
        return [edges, xy, pred, mask, inside, meas, res.normals, res.valid, *lines, m.edges, m.directions]

    before = _signatures()
    ref = run(np.array)
    got = run(_read_only)
    assert _signatures() == before  # read-only arrays met the kernels as writable copies
    for a, b in zip(ref, got, strict=True):
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    assert ref[7].sum() >= 6  # the frame was really tracked


def test_model_edges_behind_the_camera_have_no_extent_like_the_model_prediction(hexapod: Any) -> None:
    _, setup = hexapod
    seg = np.array([[[0.0, 0.0, 0.5], [0.0, 0.1, 0.5]], [[0.05, 0.0, 0.3], [0.05, 0.0, -0.2]]])
    R = np.full(2, 0.01)
    edges, xy = et.model_limb_edges(seg, R)
    legs = et.LegEdgeTracker(setup.model, R, trim=0.0)
    ref_edges, ref_xy = legs.predict_from_segments(seg)
    assert np.allclose(edges, ref_edges, rtol=0.0, atol=1e-15)
    assert np.array_equal(np.isnan(xy), np.isnan(ref_xy))
    assert np.isfinite(xy[0]).all() and np.isnan(xy[1, :, 1]).all() and np.isfinite(xy[1, :, 0]).all()
    assert np.allclose(xy[np.isfinite(xy)], ref_xy[np.isfinite(ref_xy)], rtol=0.0, atol=1e-15)


def test_leg_tracker_features_are_the_loop_visions_leg_lines(hexapod: Any, frames: Any) -> None:
    """LegEdgeTracker.track's Measurement uses leg_lines as RenderedLegVision does (finite, zeros for
    legs with a lost edge)."""
    robot, setup = hexapod
    T, frame = frames[8]
    cam_T_base = np.linalg.inv(setup.base_T_cam)
    seg = robot.leg_segments(T) @ cam_T_base[:3, :3].T + cam_T_base[:3, 3]
    legs = et.LegEdgeTracker(setup.model, robot.leg_radius_m)
    m = legs.track(frame.image, 0.0, seg)
    assert legs.last_result is not None
    n = robot.n_legs
    edges, u, h = et.leg_lines(legs.last_result.normals.reshape(n, 2, 3), m.edge_valid, robot.leg_radius_m)
    assert np.array_equal(m.edges, edges) and np.array_equal(m.directions, u) and np.array_equal(m.moments, h)
    assert m.is_finite() and m.edge_valid.all(axis=1).sum() >= 3


def test_non_finite_float_images_are_refused_with_a_clear_error(hexapod: Any, frames: Any) -> None:
    from jointfree.errors import CameraError

    robot, setup = hexapod
    image = frames[0][1].image.astype(np.float32)
    image[10, 20] = np.nan
    tracker = et.EdgeTracker(setup.model)
    normals, ext, _ = RenderedLegVision(robot, setup, [], frames[0][0])._model_edges(frames[0][0])
    with pytest.raises(CameraError, match="non-finite"):
        tracker.track(image, normals.reshape(-1, 3), ext.reshape(-1, 2, 2))
