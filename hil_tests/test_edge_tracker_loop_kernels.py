"""The per-frame shortcuts of the loop's vision (issue 11, session 4) give the results of the code they
replaced.

Proves: the profile sampler :func:`edge_kernels.sample_u8` reads an 8-bit image bit for bit as
``cv2.remap`` of the search maps (inside the image, across its borders, at half-pixel positions, on a
rendered frame), and only the sites and rows asked for; the fused leg-level checks
(:meth:`LegEdgeTracker._leg_checks`, :func:`edge_kernels.leg_checks`) flag and word exactly what the
three numpy checks they replaced did (residual outliers, inconsistent limb pairs, lonely edges), on
tracked rendered frames and on perturbed copies of them; the loop vision's own visibility
(:meth:`RenderedLegVision._visible_sites`) is :func:`visible_site_mask` of the plate; and the sites
kept between :meth:`EdgeTracker.sites_in_image` and :meth:`EdgeTracker.track` are not changed by
either; the loop vision's one call per frame (:meth:`EdgeTracker.track_leg_frame`,
``edge_kernels.loop_frame``) gives bit for bit what the kernels called one by one give (prediction,
tracking, leg checks, features, learned polarities and blurs, the RANSAC draws left for the next
frame), and frames it leaves to ``reacquire``/``track`` are tracked as before; its per-frame geometry
(``edge_kernels.frame_geometry``: leg segments, camera and plate transforms, the plate's hull without
cv2) is numpy's (bit for bit where OpenBLAS fuses its products, as on this x86-64 with FMA; within an
ulp elsewhere — the one-call comparison above is then exact only here) and hides the same sites, the
plate seen from behind, edge-on or behind the camera included; and the reasons it words only when read
are those of their own frame, read late, copied or pickled."""

from __future__ import annotations

import copy
import types
from typing import Any

import cv2
import numpy as np
import pytest

from jointfree.control.runner import RenderedLegVision, default_start_target
from jointfree.robots import load_robot
from jointfree.sim_backends.sim_camera import frames_at_poses
from jointfree.vision import edge_kernels as ek
from jointfree.vision import edge_tracker as et
from jointfree.vision.camera_setup import load_camera_setup


@pytest.fixture(scope="module")
def hexapod() -> Any:
    robot = load_robot("gough_stewart")
    return robot, load_camera_setup(robot)


@pytest.fixture(scope="module")
def frames(hexapod: Any) -> list[tuple[np.ndarray, Any]]:
    """(true pose, rendered frame) along a sweep that moves legs behind the plate and loses edges."""
    robot, setup = hexapod
    start, target = default_start_target(robot)
    alphas = list(np.linspace(1.3, -0.5, 10)) + list(np.linspace(-0.5, 1.3, 4))
    poses = [robot.pose(target + a * (start - target)) for a in alphas]
    return list(zip(poses, frames_at_poses(robot, setup, poses, mode="rendered", fps=30.0)))


# -- the profile sampler ------------------------------------------------------------------------


def _remap_reference(img: np.ndarray, px: Any, nrm: Any, tan: Any, ok: Any, steps32: Any) -> np.ndarray:
    """The tracker's sampling before: the maps, then cv2.remap (bilinear, border replicated)."""
    mx, my = ek.maps(px, nrm, tan, ok, steps32, et._OFFS32)
    out: np.ndarray = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out


def _random_sites(rng: np.random.Generator, M: int, W: int, H: int, margin: float) -> tuple[np.ndarray, ...]:
    px = np.column_stack([rng.uniform(-margin, W + margin, M), rng.uniform(-margin, H + margin, M)])
    px[: M // 4] = np.round(px[: M // 4] * 2.0) / 2.0  # half-pixel positions: rounding ties
    a = rng.uniform(0.0, 2.0 * np.pi, M)
    a[:8] = np.arange(8) * (np.pi / 4)  # axis-aligned and diagonal normals
    nrm = np.column_stack([np.cos(a), np.sin(a)])
    tan = np.column_stack([-nrm[:, 1], nrm[:, 0]])
    return px, nrm, tan


def test_sampler_reads_the_image_bit_for_bit_as_cv2_remap(frames: Any) -> None:
    rng = np.random.default_rng(11)
    tracker = et.EdgeTracker(load_camera_setup(load_robot("gough_stewart")).model)
    steps32 = tracker._steps32
    S = len(steps32)
    noise = rng.integers(0, 256, (768, 1024), dtype=np.uint8)
    images = [cv2.GaussianBlur(noise, (5, 5), 1.0), noise, np.ascontiguousarray(frames[3][1].image)]
    compared = 0
    for img in images:
        H, W = img.shape
        for margin in (40.0, -30.0):  # sites across the borders (replicated), then well inside
            px, nrm, tan = _random_sites(rng, 384, W, H, margin)
            ok = rng.random(384) < 0.8
            got = ek.sample_u8(img, px, nrm, tan, ok, steps32, et._OFFS32, 0, S)
            ref = _remap_reference(img, px, nrm, tan, ok, steps32)
            cols = np.tile(ok, 3)
            assert np.array_equal(got[:, cols], ref[:, cols])
            assert not got[:, ~cols].any()  # sites not searched: nothing read
            compared += int(cols.sum()) * S
            # Only the rows asked for (the search's): the others stay zero, these are the same.
            part = ek.sample_u8(img, px, nrm, tan, ok, steps32, et._OFFS32, tracker._row0, tracker._row1)
            rows = np.arange(S)
            inside = (rows >= tracker._row0) & (rows < tracker._row1)
            assert np.array_equal(part[inside], got[inside]) and not part[~inside].any()
    assert compared > 50_000


def test_the_search_never_reads_the_rows_the_sampler_leaves_out(hexapod: Any, frames: Any) -> None:
    """The tracker samples rows _row0 … _row1 − 1 only: full rows give the same edges (smoothed
    derivative too, whose stencil is the widest)."""
    robot, setup = hexapod
    T, frame = frames[2]
    vision = RenderedLegVision(robot, setup, [], T)
    model_n, ext, seg = vision._model_edges(T)
    mask = vision._visible_sites(T, seg, model_n.reshape(-1, 3), ext.reshape(-1, 2, 2))
    for smooth in (False, True):
        params = et.EdgeTrackerParams(smooth_across=smooth)
        short, full = et.EdgeTracker(setup.model, params), et.EdgeTracker(setup.model, params)
        full._row0, full._row1 = 0, len(full._steps32)
        a = short.track(frame.image, model_n.reshape(-1, 3), ext.reshape(-1, 2, 2), site_mask=mask)
        b = full.track(frame.image, model_n.reshape(-1, 3), ext.reshape(-1, 2, 2), site_mask=mask)
        assert a.valid.sum() >= 6
        assert np.array_equal(a.valid, b.valid) and a.reason == b.reason
        assert np.array_equal(a.normals, b.normals, equal_nan=True)
        assert np.array_equal(a.candidates_px, b.candidates_px, equal_nan=True)


# -- the leg-level checks -------------------------------------------------------------------------


def _reference_checks(
    res: et.EdgeTrackResult,
    pred: np.ndarray,
    ext: np.ndarray,
    confirmed: np.ndarray | None,
    scale: float,
    lonely_px: float = 1.5,
) -> None:
    """LegEdgeTracker's three checks before session 4 (numpy and Python), in place on ``res``."""
    # 1. residual outliers
    ok = np.flatnonzero(res.valid)
    if ok.size >= 3:
        r = sorted(res.residual_px[ok].tolist())
        h = len(r) // 2
        med = r[h] if len(r) % 2 else (r[h - 1] + r[h]) / 2.0
        limit = max(0.25, 4.0 * med)
        for i in ok[res.residual_px[ok] > limit]:
            et._invalidate(
                res, int(i), f"residual {res.residual_px[i]:.2f} px, > 4× the frame's median {med:.2f} px"
            )
    # 2. limb pairs
    n = pred.shape[0]
    seps, pseps, bad = ek.limb_pairs.py_func(
        np.asarray(res.normals, float).reshape(n, 2, 3), res.valid.reshape(n, 2), pred, ext, scale
    )
    for i in np.flatnonzero(bad):
        why = (
            f"limbs of leg {i + 1} inconsistent (separation {seps[i, 0]:.1f}/{seps[i, 1]:.1f} px, "
            f"predicted {pseps[i, 0]:.1f}/{pseps[i, 1]:.1f} px)"
        )
        et._invalidate(res, 2 * int(i), why)
        et._invalidate(res, 2 * int(i) + 1, why)
    # 3. lonely edges
    valid = res.valid.reshape(n, 2)
    conf = confirmed if confirmed is not None else np.zeros((n, 2), bool)
    for i, j in zip(*np.nonzero(valid & ~valid[:, ::-1]), strict=True):
        k = 2 * int(i) + int(j)
        if not (conf[i, j] and res.jump_px[k] <= lonely_px):
            why = "the leg's other limb is lost" + (
                "" if conf[i, j] else " and this edge is not a continuation of its last measurement"
            )
            et._invalidate(res, k, f"unconfirmed: {why}")


def _variants(res: et.EdgeTrackResult, n: int, rng: np.random.Generator) -> list[et.EdgeTrackResult]:
    """The tracked result and copies made to fail each check (and to pass some)."""
    out = [res]
    ok = np.flatnonzero(res.valid)
    if ok.size:
        bad_fit = copy.deepcopy(res)  # one edge fitting far worse than the others
        bad_fit.residual_px[ok[0]] = 0.9
        out.append(bad_fit)
        swapped = copy.deepcopy(res)  # limb 1 of a leg locked onto its limb 2
        i = int(ok[0]) // 2
        swapped.normals[2 * i] = swapped.normals[2 * i + 1]
        swapped.valid[2 * i : 2 * i + 2] = True
        swapped.residual_px[2 * i : 2 * i + 2] = 0.1
        out.append(swapped)
        lonely = copy.deepcopy(res)  # other limbs lost; jumps both sides of the limit
        for k in ok[::3]:
            et._invalidate(lonely, int(k) ^ 1, "lost for the test")
        lonely.jump_px[:] = rng.uniform(0.0, 3.0, len(lonely.jump_px))
        out.append(lonely)
    few = copy.deepcopy(res)  # fewer than three valid edges: no residual test
    for k in ok[2:]:
        et._invalidate(few, int(k), "lost for the test")
    if len(ok) >= 2:
        few.residual_px[ok[1]] = 5.0
    out.append(few)
    return out


def test_fused_leg_checks_decide_and_word_as_the_three_checks_they_replaced(
    hexapod: Any, frames: Any
) -> None:
    robot, setup = hexapod
    law = types.SimpleNamespace(_T_est=None)
    vision = RenderedLegVision(robot, setup, [law], frames[0][0])
    n = robot.n_legs
    rng = np.random.default_rng(5)
    results: list[Any] = []
    orig = vision.legs.check

    def spy(res: Any, pred: Any, ext: Any, confirmed: Any = None) -> None:
        results.append(
            (
                copy.deepcopy(res),
                np.array(pred),
                np.array(ext),
                None if confirmed is None else np.array(confirmed),
            )
        )
        orig(res, pred, ext, confirmed)

    vision.legs.check = spy  # type: ignore[method-assign]
    for T, frame in frames:
        law._T_est = T
        vision(frame)
    invalidated = set()
    for res0, pred, ext, confirmed in results:
        for conf in (confirmed, None, np.ones((n, 2), bool)):
            for res in _variants(res0, n, rng):
                a, b = copy.deepcopy(res), copy.deepcopy(res)
                orig(a, pred, ext, conf)
                _reference_checks(b, pred, ext, conf, setup.model.pixel_scale)
                assert np.array_equal(a.valid, b.valid)
                assert a.reason == b.reason
                assert np.array_equal(a.normals, b.normals, equal_nan=True)
                assert np.array_equal(a.residual_px, b.residual_px, equal_nan=True)
                invalidated |= {
                    r.split(" ")[0]
                    for r, v0, v1 in zip(a.reason, res.valid, a.valid, strict=True)
                    if v0 and not v1
                }
    # Every check did refuse something along the way.
    assert {"residual", "limbs", "unconfirmed:"} <= invalidated, invalidated


# -- the loop vision's visibility and its kept sites ------------------------------------------------


def test_loop_visibility_is_the_plate_and_legs_mask_and_kept_sites_stay_unchanged(
    hexapod: Any, frames: Any
) -> None:
    robot, setup = hexapod
    vision = RenderedLegVision(robot, setup, [], frames[0][0])
    tracker = vision.tracker
    hidden = 0
    for T, frame in frames:
        model_n, ext, seg = vision._model_edges(T)
        fp, fe = model_n.reshape(-1, 3), ext.reshape(-1, 2, 2)
        mask = vision._visible_sites(T, seg, fp, fe)
        cTp = setup.cam_T_pattern(T)
        plate = vision.plate_pattern @ cTp[:3, :3].T + cTp[:3, 3]
        ref = et.visible_site_mask(setup.model, seg, fp, fe, occluders_cam=[plate])
        assert np.array_equal(mask, ref)
        hidden += int((~mask).sum())
        # sites_in_image keeps its sites for track: neither changes them, and a fresh tracker agrees.
        inside = tracker.sites_in_image(fp, fe)
        inside[:] = False  # the caller's own copy
        kept = [a.copy() for a in tracker._sites(fp, fe)]
        res = tracker.track(frame.image, fp, fe, site_mask=mask)
        assert all(np.array_equal(a, b) for a, b in zip(kept, tracker._sites(fp, fe), strict=True))
        fresh = et.EdgeTracker(setup.model)
        assert np.array_equal(fresh.sites_in_image(fp, fe), kept[4])
    assert hidden > 0  # the plate and nearer legs did hide sites
    assert res.valid.any()


# -- the loop vision's one call per frame ------------------------------------------------------------


def test_one_call_frame_is_bit_identical_to_the_kernels_one_by_one(hexapod: Any, frames: Any) -> None:
    robot, setup = hexapod
    rng = np.random.default_rng(3)
    laws = [types.SimpleNamespace(_T_est=None), types.SimpleNamespace(_T_est=None)]
    fused = RenderedLegVision(robot, setup, [laws[0]], frames[0][0])
    steps = RenderedLegVision(robot, setup, [laws[1]], frames[0][0])
    # The kernels one by one: the vision's other branch (model edges, prediction, visibility, then
    # EdgeTracker.track / reacquire and LegEdgeTracker.check), still compiled.
    steps.tracker.frame_kernel_applies = lambda image: False  # type: ignore[method-assign]
    assert steps.tracker._kernels_apply()
    one_call: list[bool] = []
    track_leg_frame = fused.tracker.track_leg_frame

    def spy(*a: Any) -> Any:
        lf = track_leg_frame(*a)
        one_call.append(lf.result is not None)
        return lf

    fused.tracker.track_leg_frame = spy  # type: ignore[method-assign]
    for k, (T, frame) in enumerate(frames * 2):  # twice: a second pass with learned state
        T_est = T.copy()
        T_est[:3, 3] += rng.normal(0.0, 0.002, 3)
        for law in laws:
            law._T_est = T_est if k % 4 else None
        ma, mb = fused(frame), steps(frame)
        for name in ("edges", "directions", "moments", "edge_valid"):
            assert np.array_equal(getattr(ma, name), getattr(mb, name)), (k, name)
        a, b = fused.last_result, steps.last_result
        assert a.reason == b.reason, k
        for name in ("normals", "valid", "n_sites", "n_inliers", "inlier_ratio", "residual_px", "jump_px"):
            assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), (k, name)
        assert np.array_equal(a.inlier_mask, b.inlier_mask), k
        assert np.array_equal(a.candidates_px, b.candidates_px, equal_nan=True), k
        assert np.array_equal(fused.last, steps.last) and np.array_equal(fused.last_valid, steps.last_valid)
        assert np.array_equal(fused.tracker._polarity, steps.tracker._polarity), k
        assert np.array_equal(fused.tracker._blur_edge, steps.tracker._blur_edge), k
        assert fused.tracker._blur_age == steps.tracker._blur_age, k
        assert fused.tracker._frame == steps.tracker._frame, k
        assert fused.tracker.lsd_runs == steps.tracker.lsd_runs, k
    # The generators are at the same point of their streams (draws given back were drawn again).
    assert np.array_equal(fused.tracker._draws(12, 32), steps.tracker._draws(12, 32))
    # Both branches of the one call: tracked, and left to reacquire()/track().
    assert steps.tracker.lsd_runs > 0 and 0 < sum(one_call) < len(one_call)


def test_draws_given_back_are_drawn_again_in_order() -> None:
    tracker = et.EdgeTracker(load_camera_setup(load_robot("gough_stewart")).model)
    ref = np.random.default_rng(tracker.params.seed).random(12 * 32 * 4)
    a = tracker._draws(12, 32)
    tracker._give_back(a)
    b = tracker._draws(6, 32)  # fewer than given back
    c = tracker._draws(12, 32)  # the rest and new ones
    d = tracker._draws(6, 32)
    got = np.concatenate([b.ravel(), c.ravel(), d.ravel()])
    assert np.array_equal(got, ref[: got.size])


# -- the loop vision's per-frame geometry and its lazily worded reasons (issue 11, session 5) -------


def _numpy_geometry(vision: Any, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]]:
    """What the loop vision computed before edge_kernels.frame_geometry: numpy and cv2.convexHull."""
    seg_cam, plate_cam = vision._segments_and_plate(T)
    return seg_cam, plate_cam, et._polygon_arrays([plate_cam])


def _same_hull(a: np.ndarray, b: np.ndarray) -> bool:
    """The same closed polygon, same orientation, from any start vertex (all visible() reads)."""
    return len(a) == len(b) and (
        len(a) == 0 or any(np.allclose(np.roll(a, r, axis=0), b, rtol=0, atol=1e-7) for r in range(len(a)))
    )


def test_frame_geometry_is_the_numpy_geometry_and_hides_the_same_sites(hexapod: Any, frames: Any) -> None:
    robot, setup = hexapod
    vision = RenderedLegVision(robot, setup, [], frames[0][0])
    assert vision._geometry is not None  # a distance-leg robot: the compiled geometry
    geometry, args = vision._geometry
    start, target = default_start_target(robot)
    rng = np.random.default_rng(5)
    poses = [T for T, _ in frames] + [
        robot.pose(target + rng.uniform(-1.5, 1.5) * (start - target) + rng.normal(0.0, 0.02, len(target)))
        for _ in range(200)
    ]
    hidden = 0
    for T in poses:
        seg, plate, (hulls, starts, planes) = geometry(T, *args)
        seg_ref, plate_ref, (hulls_ref, starts_ref, planes_ref) = _numpy_geometry(vision, T)
        # numpy's arithmetic: bit for bit where OpenBLAS fuses its products (x86-64 with FMA), else
        # within an ulp.
        for got, ref in ((seg, seg_ref), (plate, plate_ref), (planes, planes_ref)):
            np.testing.assert_allclose(got, ref, rtol=1e-15, atol=1e-15)
        assert np.array_equal(starts, starts_ref) and _same_hull(hulls, hulls_ref)
        normals, xy = et.model_limb_edges(seg_ref, vision.radius_m)
        vis = et._kernel("visible")
        got_m = vis(
            normals, xy, seg_ref, vision.n_sites, 0.0, vision.visibility_margin, hulls, starts, planes
        )
        ref_m = vis(
            normals,
            xy,
            seg_ref,
            vision.n_sites,
            0.0,
            vision.visibility_margin,
            hulls_ref,
            starts_ref,
            planes_ref,
        )
        assert np.array_equal(got_m[0], ref_m[0]) and np.array_equal(got_m[1], ref_m[1])
        hidden += int(ref_m[1].sum())
    assert hidden > 0  # the plate did hide sites


def test_frame_geometry_plate_seen_from_behind_edge_on_or_behind_the_camera() -> None:
    """The plate's hull in cv2's order when its projection is mirrored; cv2's own hull (or none) when
    it is edge-on or not in front of the camera — as _polygon_arrays gives them."""
    square = np.array(
        [[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.1, 0.1, 0.0], [-0.1, 0.1, 0.0], [0.0, 0.05, 0.0]]
    )
    order = et.plate_hull_order(square)
    assert sorted(order.tolist()) == [0, 1, 2, 3]  # the inner vertex is not on the hull
    joints = np.zeros((2, 3))
    flip = np.diag([1.0, -1.0, -1.0, 1.0])  # seen from its other side
    edge_on = np.array([[1.0, 0, 0, 0], [0, 0, -1.0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]])  # the plane y = 0
    cases = {"front": np.eye(4), "behind": flip, "edge_on": edge_on}
    for name, R in cases.items():
        for z in (1.0, -1.0):  # in front of the camera, behind it
            cam_T_base = R.copy()
            cam_T_base[2, 3] = z
            _, plate, got = et.leg_frame_geometry(
                np.eye(4), joints, joints, cam_T_base, np.eye(4), square, order
            )
            plate_ref = square @ cam_T_base[:3, :3].T + cam_T_base[:3, 3]
            np.testing.assert_allclose(plate, plate_ref, rtol=1e-15, atol=1e-15)
            ref = et._polygon_arrays([plate_ref])
            assert np.array_equal(got[1], ref[1]) and np.array_equal(got[2], ref[2]), (name, z)
            assert _same_hull(got[0], ref[0]), (name, z)
            assert (len(ref[0]) == 4) == (z > 0 and name != "edge_on"), (name, z)


def test_reasons_worded_when_read_are_those_of_their_frame(hexapod: Any, frames: Any) -> None:
    robot, setup = hexapod
    kept = RenderedLegVision(robot, setup, [], frames[0][0])
    now = RenderedLegVision(robot, setup, [], frames[0][0])
    results, words = [], []
    for _, frame in frames * 2:
        kept(frame)
        now(frame)
        results.append(kept.last_result)
        words.append(list(now.last_result.reason))  # read at once
    lazy = [r for r in results if isinstance(r, et._FrameTrackResult)]
    assert lazy and any(any(w) for w in words)  # the one-call path, with lost edges to word
    # Read after every later frame was tracked: each frame's own reasons.
    assert [r.reason for r in results] == words
    # A copy (pickle, deepcopy) carries the words; setting them replaces them.
    import pickle

    kept(frames[3][1])  # a result not yet read
    r = kept.last_result
    r2 = pickle.loads(pickle.dumps(r))
    now(frames[3][1])
    assert r2.reason == now.last_result.reason == copy.deepcopy(r).reason
    r.reason = ["x"] * len(r.valid)
    assert r.reason == ["x"] * len(r.valid)
