"""The moving-edge tracker on synthetic images with exact truth: anti-aliased shaded cylinders rendered
by ray casting at sub-pixel precision (4×4 supersampling) over a textured background.

Proves: limb edges within 0.3 px of the truth at 1024×768 (with and without lens distortion), leg
directions (eq 8) and moments (eqs 12–13) close to the truth, survival of partial occlusion, a lost
flag (never a wrong line) under full occlusion or a far-off prediction, and LSD re-acquisition."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from jointfree.errors import CameraError
from jointfree.vision.camera_model import CameraModel
from jointfree.vision.edge_tracker import (
    EdgeTracker,
    EdgeTrackerParams,
    LegEdgeTracker,
    measurable_edges,
    visible_site_mask,
)
from jointfree.vision.lines import angle_between_normals, limb_normals, line_distance_px, plucker_from_points

SS = 4  # supersampling per axis


def render(
    cam: CameraModel,
    segments: np.ndarray,
    radius_m: float,
    rng: np.random.Generator,
    *,
    noise: float = 1.0,
    occluders_px: list[tuple[int, int, int, int]] | None = None,
    shade: float = 60.0,
) -> np.ndarray:
    """Grey uint8 image of cylinders (axis segments (n, 2, 3), camera frame) — each pixel the mean of
    SS×SS ray casts through the (distorted) camera; the nearest cylinder hides the ones behind it."""
    H, W = cam.height, cam.width
    vv, uu = np.mgrid[0:H, 0:W].astype(float)
    img = 170.0 + 35.0 * np.sin(uu / 41.0) * np.cos(vv / 29.0) + 0.04 * (uu - W / 2)
    for seg in segments:
        # Bounding box of the leg's projection (plus the radius), in pixels.
        px = cam.project(seg)
        r_px = radius_m * cam.fx / seg[:, 2].min() + 4
        u0, v0 = np.floor(np.maximum(px.min(0) - r_px, 0)).astype(int)
        u1, v1 = np.ceil(np.minimum(px.max(0) + r_px, [W - 1, H - 1])).astype(int)
        sub = (np.arange(SS) + 0.5) / SS - 0.5
        us = (np.arange(u0, u1 + 1)[:, None] + sub[None, :]).reshape(-1)
        vs = (np.arange(v0, v1 + 1)[:, None] + sub[None, :]).reshape(-1)
        U, V = np.meshgrid(us, vs)
        xy = cam.normalize(np.column_stack([U.ravel(), V.ravel()]))
        r = np.column_stack([xy, np.ones(len(xy))])  # rays (not unit)
        A, B = seg
        L = np.linalg.norm(B - A)
        u = (B - A) / L
        # Closest approach between the ray t·r and the axis A + s·u.
        w0 = -A
        a, b, c = np.sum(r * r, 1), r @ u, 1.0
        d, e = r @ w0, u @ w0
        den = a * c - b * b
        t = (b * e - c * d) / den
        s = (a * e - b * d) / den
        dist = np.linalg.norm(t[:, None] * r - (A + s[:, None] * u), axis=1)
        inside = (dist < radius_m) & (s >= 0) & (s <= L)
        shading = 55.0 + shade * np.sqrt(np.clip(1.0 - (dist / radius_m) ** 2, 0.0, 1.0))
        patch = img[v0 : v1 + 1, u0 : u1 + 1]
        flat = np.repeat(np.repeat(patch, SS, 0), SS, 1).ravel()
        hi = np.where(inside, shading, flat).reshape(len(vs), len(us))
        img[v0 : v1 + 1, u0 : u1 + 1] = hi.reshape(v1 - v0 + 1, SS, u1 - u0 + 1, SS).mean(axis=(1, 3))
    for uo0, vo0, uo1, vo1 in occluders_px or []:
        img[vo0:vo1, uo0:uo1] = 120.0 + 30.0 * np.sin(uu[vo0:vo1, uo0:uo1] / 7.0)
    img += rng.normal(0.0, noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _legs() -> np.ndarray:
    """Four leg axes (n, 2, 3) in the camera frame, ~1 m away, spread over the image, one nearly
    horizontal, one oblique, like hexapod legs."""
    return np.array(
        [
            [[-0.35, -0.25, 1.1], [-0.25, 0.25, 0.95]],
            [[0.05, -0.3, 1.2], [0.12, 0.28, 1.0]],
            [[0.3, 0.2, 0.9], [0.42, -0.25, 1.05]],
            [[-0.3, 0.36, 1.05], [0.25, 0.39, 1.15]],
        ]
    )


RADIUS = 0.02


def _truth(segments: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    u, h = plucker_from_points(segments[:, 0], segments[:, 1])
    return limb_normals(u, h, RADIUS), u, h


def _check_accuracy(cam: CameraModel, meas_edges: np.ndarray, true_edges: np.ndarray) -> float:
    err = line_distance_px(cam, meas_edges.reshape(-1, 3), true_edges.reshape(-1, 3))
    return float(np.max(err))


@pytest.mark.parametrize(
    ("distorted", "shade", "max_dir_mrad"), [(False, 60.0, 3.0), (True, 60.0, 10.0), (False, 0.0, 3.0)]
)
def test_limb_edges_within_0_3_px_at_1024x768(distorted: bool, shade: float, max_dir_mrad: float) -> None:
    dist = np.array([-0.12, 0.05, 0.0005, -0.0004, 0.0]) if distorted else None
    cam = CameraModel.default(1024, 768, 60.0, dist=dist)
    legs = _legs()
    img = render(cam, legs, RADIUS, np.random.default_rng(1), shade=shade)
    true_edges, u, h = _truth(legs)
    tracker = LegEdgeTracker(cam, RADIUS)
    # Start from a model that is slightly wrong (3 mm, 5 mrad), as a real first prediction is.
    rot = np.array([[1, -0.005, 0], [0.005, 1, 0], [0, 0, 1]])
    model = legs @ rot.T + np.array([0.003, -0.002, 0.0])
    meas = tracker.track(img, 0.0, model)
    assert meas.edge_valid is not None and meas.edge_valid.all(), tracker.last_result
    assert meas.edges is not None and meas.directions is not None and meas.moments is not None
    err_px = _check_accuracy(cam, meas.edges, true_edges)
    assert err_px < 0.3, f"edge error {err_px:.3f} px"
    # Orientation follows the model's (paper 003 eqs 6–7), so the law's n × n* makes sense.
    assert (np.sum(meas.edges * true_edges, axis=-1) > 0.99).all()
    ang = np.arccos(np.clip(np.sum(meas.directions * u, axis=1), -1, 1))
    # Eq 8 amplifies edge errors by 1/sinθ = ‖h‖/R ≈ 50 for these legs (R = 0.02 m at ~1 m). The
    # step-model sub-pixel fit keeps edges within ~0.1 px despite the shading; measured ≤ 2 mrad without
    # distortion, ≤ 8 mrad with it (a ±0.13 px error that depends on the sub-pixel phase of the samples
    # does not average out along the curved image). A known limit, stated, not hidden.
    assert ang.max() < max_dir_mrad * 1e-3, f"direction error {ang.max() * 1e3:.2f} mrad"
    rel_h = np.linalg.norm(meas.moments - h, axis=1) / np.linalg.norm(h, axis=1)
    assert rel_h.max() < 0.01  # measured ≤ 0.16 %


def test_second_frame_from_last_measurement_is_as_accurate() -> None:
    cam = CameraModel.default()
    legs = _legs()
    rng = np.random.default_rng(2)
    tracker = LegEdgeTracker(cam, RADIUS)
    tracker.track(render(cam, legs, RADIUS, rng), 0.0, legs)
    moved = legs + np.array([0.004, 0.002, 0.0])  # ~3 px of motion
    meas = tracker.track(render(cam, moved, RADIUS, rng), 0.04)
    assert meas.edge_valid is not None and meas.edge_valid.all()
    assert meas.edges is not None
    assert _check_accuracy(cam, meas.edges, _truth(moved)[0]) < 0.3


def test_partial_occlusion_is_survived() -> None:
    cam = CameraModel.default()
    legs = _legs()[:2]
    true_edges = _truth(legs)[0]
    # Hide the middle third of leg 2 under a textured block.
    px = cam.project(legs[1])
    mid = px.mean(0)
    occ = (int(mid[0]) - 60, int(mid[1]) - 90, int(mid[0]) + 60, int(mid[1]) + 90)
    img = render(cam, legs, RADIUS, np.random.default_rng(3), occluders_px=[occ])
    meas = LegEdgeTracker(cam, RADIUS).track(img, 0.0, legs)
    assert meas.edge_valid is not None and meas.edge_valid.all()
    assert meas.edges is not None
    assert _check_accuracy(cam, meas.edges, true_edges) < 0.3


def test_full_occlusion_gives_lost_not_a_wrong_line() -> None:
    cam = CameraModel.default()
    legs = _legs()[:2]
    px = cam.project(legs[1])
    lo, hi = px.min(0) - 60, px.max(0) + 60
    occ = (int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1]))
    img = render(cam, legs, RADIUS, np.random.default_rng(4), occluders_px=[occ])
    meas = LegEdgeTracker(cam, RADIUS).track(img, 0.0, legs)
    assert meas.edge_valid is not None and meas.edges is not None
    assert meas.edge_valid[0].all()
    assert not meas.edge_valid[1].any()
    assert np.all(meas.edges[1] == 0.0)  # zeros, flagged: never a NaN, never a guess
    assert meas.is_finite()


def test_prediction_beyond_search_range_is_lost_then_reacquired_with_lsd() -> None:
    cam = CameraModel.default()
    legs = _legs()[:1]
    img = render(cam, legs, RADIUS, np.random.default_rng(5))
    true_edges = _truth(legs)[0]
    # The prediction is ~14 px off, beyond the ±8 px search of the moving edges (the leg is ~40 px wide).
    far = legs + np.array([0.0155, 0.0, 0.0])  # 0.0155 m at ~1 m, f ≈ 887 px
    plain = LegEdgeTracker(cam, RADIUS, reacquire=False).track(img, 0.0, far)
    assert plain.edge_valid is not None and not plain.edge_valid.any()
    meas = LegEdgeTracker(cam, RADIUS, reacquire=True).track(img, 0.0, far)
    assert meas.edge_valid is not None and meas.edge_valid.all()
    assert meas.edges is not None
    assert _check_accuracy(cam, meas.edges, true_edges) < 0.3


def test_prediction_off_by_more_than_half_the_leg_is_lost_not_swapped() -> None:
    """22 px off: one predicted edge is nearer the *other* limb. The LSD fallback then sees that limb
    first; the leg-level check (each limb on the inner side of the other, at the predicted width)
    must refuse the pair rather than report one limb twice."""
    cam = CameraModel.default()
    legs = _legs()[:1]
    img = render(cam, legs, RADIUS, np.random.default_rng(5))
    true_edges = _truth(legs)[0]
    far = legs + np.array([0.0225, 0.0, 0.0])
    tracker = LegEdgeTracker(cam, RADIUS, reacquire=True)
    meas = tracker.track(img, 0.0, far)
    assert meas.edge_valid is not None and meas.edges is not None
    for j in np.flatnonzero(meas.edge_valid[0]):
        assert line_distance_px(cam, meas.edges[0, j], true_edges[0, j]) < 0.3  # right, or lost
    if not meas.edge_valid.all():
        assert tracker.last_result is not None
        assert any("inconsistent" in r or "re-acquired" in r for r in tracker.last_result.reason)


def test_jump_is_refused() -> None:
    """A line fitted far from its prediction is not accepted, even when it is well supported."""
    cam = CameraModel.default()
    legs = _legs()[:1]
    img = render(cam, legs, RADIUS, np.random.default_rng(6))
    true_edges = _truth(legs)[0][0, 0]
    pts = cam.normal_to_border_points(true_edges)
    shifted = cam.border_points_to_normal(pts + np.array([5.0, 0.0]))
    strict = EdgeTracker(cam, EdgeTrackerParams(max_jump_px=2.0))
    res = strict.track(img, shifted[None])
    assert not res.valid[0] and "jumped" in res.reason[0]
    ok = EdgeTracker(cam).track(img, shifted[None])
    assert ok.valid[0]
    assert line_distance_px(cam, ok.normals[0], true_edges) < 0.3
    assert angle_between_normals(ok.normals[0], true_edges) < 1e-3


def test_bad_image_is_a_clear_error() -> None:
    cam = CameraModel.default()
    tracker = EdgeTracker(cam)
    with pytest.raises(CameraError, match="image is 10×10"):
        tracker.track(np.zeros((10, 10), np.uint8), np.array([[1.0, 0.0, 0.0]]))
    with pytest.raises(CameraError, match="no prediction yet"):
        LegEdgeTracker(cam, RADIUS).track(np.zeros((768, 1024), np.uint8), 0.0)


def test_same_seed_same_result() -> None:
    cam = CameraModel.default()
    legs = _legs()
    img = render(cam, legs, RADIUS, np.random.default_rng(7))
    a = LegEdgeTracker(cam, RADIUS).track(img, 0.0, legs)
    b = LegEdgeTracker(cam, RADIUS).track(img, 0.0, legs)
    assert a.edges is not None and b.edges is not None
    np.testing.assert_array_equal(a.edges, b.edges)


def test_lsd_fallback_is_rate_limited_for_an_edge_that_stays_hidden() -> None:
    cam = CameraModel.default()
    legs = _legs()[:2]
    px = cam.project(legs[1])
    lo, hi = px.min(0) - 60, px.max(0) + 60
    img = render(
        cam,
        legs,
        RADIUS,
        np.random.default_rng(8),
        occluders_px=[(int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1]))],
    )
    tracker = LegEdgeTracker(cam, RADIUS, reacquire_every=10)
    calls: list[int] = []
    original = tracker.tracker.detect_segments

    def counting(image: np.ndarray, roi: Any = None) -> np.ndarray:
        calls.append(1)
        return original(image, roi)

    tracker.tracker.detect_segments = counting
    for k in range(25):
        meas = tracker.track(img, k / 30.0, legs if k == 0 else None)
        assert meas.edge_valid is not None and meas.edge_valid[0].all() and not meas.edge_valid[1].any()
    assert len(calls) == 3  # frames 0, 10, 20


def test_plain_tracker_backs_off_lsd_per_edge_and_searches_only_a_box() -> None:
    """The loop's way (``reacquire`` every frame for the edges lost last frame): an edge LSD failed to
    find is not searched again for ``reacquire_every`` frames, and LSD runs on a box around the due
    edges' predicted extents, not on the whole frame; the visible leg is tracked throughout."""
    cam = CameraModel.default()
    legs = _legs()[:2]
    px = cam.project(legs[1])
    lo, hi = px.min(0) - 60, px.max(0) + 60
    img = render(
        cam,
        legs,
        RADIUS,
        np.random.default_rng(8),
        occluders_px=[(int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1]))],
    )
    edges, ext = LegEdgeTracker(cam, RADIUS).predict_from_segments(legs)
    pred, ext = edges.reshape(-1, 3), ext.reshape(-1, 2, 2)
    tracker = EdgeTracker(cam)
    rois: list[Any] = []
    original = tracker.detect_segments

    def counting(image: np.ndarray, roi: Any = None) -> np.ndarray:
        rois.append(roi)
        return original(image, roi)

    tracker.detect_segments = counting
    lost = np.ones(4, bool)
    for _ in range(25):
        res = tracker.reacquire(img, pred, ext, lost)
        assert res.valid[:2].all() and not res.valid[2:].any()
        lost = ~res.valid
    assert len(rois) == 3  # calls 0, 11, 22: once per reacquire_every frames, not every frame
    for roi in rois[1:]:  # only the hidden leg is due: a box around it, well inside the frame
        assert roi is not None
        x0, y0, x1, y1 = roi
        assert (x1 - x0) * (y1 - y0) < 0.25 * cam.width * cam.height
        assert x0 <= lo[0] + 60 and x1 >= hi[0] - 60 and y0 <= lo[1] + 60 and y1 >= hi[1] - 60


def test_reacquire_in_a_box_is_as_accurate_as_full_frame() -> None:
    cam = CameraModel.default()
    legs = _legs()[:1]
    img = render(cam, legs, RADIUS, np.random.default_rng(5))
    true_edges = _truth(legs)[0].reshape(-1, 3)
    far = legs + np.array([0.0155, 0.0, 0.0])  # ~14 px off: beyond the moving-edge search
    edges, ext = LegEdgeTracker(cam, RADIUS).predict_from_segments(far)
    tracker = EdgeTracker(cam)
    assert not tracker.track(img, edges.reshape(-1, 3), ext.reshape(-1, 2, 2)).valid.any()
    res = tracker.reacquire(img, edges.reshape(-1, 3), ext.reshape(-1, 2, 2))
    assert res.valid.all()
    for j in range(2):
        assert line_distance_px(cam, res.normals[j], true_edges[j]) < 0.3
    # The box holds the segments the full frame has near the leg.
    roi = tracker._lsd_roi(edges.reshape(-1, 3), ext.reshape(-1, 2, 2), np.ones(2, bool), 40.0)
    assert roi is not None
    boxed = tracker.detect_segments(img, roi)
    assert boxed.size and np.all(boxed[..., 0] >= roi[0]) and np.all(boxed[..., 1] >= roi[1])
    assert tracker.detect_segments(img, (0, 0, 4, 4)).shape == (0, 2, 2)


def test_inlier_ratio_counts_only_the_sites_predicted_visible() -> None:
    """An edge whose middle is hidden by a nearer leg (mask from the model) is measured on its
    visible ends: 12 of 32 sites visible would fail a ratio counted over all sites (0.375 < 0.4)."""
    cam = CameraModel.default()
    legs = _legs()[:1]
    img = render(cam, legs, RADIUS, np.random.default_rng(9))
    true_edges = _truth(legs)[0].reshape(-1, 3)
    edges, ext = LegEdgeTracker(cam, RADIUS).predict_from_segments(legs)
    K = EdgeTrackerParams().sites_per_edge
    mask = np.ones((2, K), bool)
    mask[:, 6:26] = False  # 20 of 32 sites hidden, in the middle
    res = EdgeTracker(cam).track(img, edges.reshape(-1, 3), ext.reshape(-1, 2, 2), site_mask=mask)
    assert res.valid.all(), res.reason
    assert np.all(res.n_inliers <= 12) and np.all(res.inlier_ratio > 0.9)
    for j in range(2):
        assert line_distance_px(cam, res.normals[j], true_edges[j]) < 0.3
    # Mostly hidden at one end: too short an extent, lost (not fitted on a short piece).
    mask[:] = False
    mask[:, :10] = True
    res = EdgeTracker(cam).track(img, edges.reshape(-1, 3), ext.reshape(-1, 2, 2), site_mask=mask)
    assert not res.valid.any() and all("span" in r for r in res.reason)


def test_visible_site_mask_hides_sites_behind_a_nearer_leg_and_a_plate() -> None:
    """The mask a caller of the plain EdgeTracker passes as ``site_mask``: the same as the leg
    tracker's own, sites of the far leg behind a crossing nearer leg hidden, and all sites behind a
    plate in front."""
    cam = CameraModel.default()
    far = np.array([[[-0.2, 0.0, 1.2], [0.2, 0.0, 1.2]]])  # horizontal, 1.2 m
    near = np.array([[[0.0, -0.2, 0.9], [0.0, 0.2, 0.9]]])  # vertical, 0.9 m, crossing it
    legs = np.concatenate([far, near])
    lt = LegEdgeTracker(cam, RADIUS, trim=0.0)
    edges, ext = lt.predict_from_segments(legs)
    mask = visible_site_mask(cam, legs, edges, ext)
    lt.initialize(legs)
    own, _ = lt._hidden_masks(None)
    assert own is not None
    np.testing.assert_array_equal(mask, own)
    assert mask[2:].all()  # the near leg is not hidden
    hidden = ~mask[:2]
    assert hidden.sum(axis=1).min() >= 2 and hidden.sum(axis=1).max() <= 12  # the crossing only
    K = hidden.shape[1]
    assert not hidden[:, : K // 4].any() and not hidden[:, -K // 4 :].any()
    plate = np.array([[-0.5, -0.5, 0.5], [0.5, -0.5, 0.5], [0.5, 0.5, 0.5], [-0.5, 0.5, 0.5]])
    assert not visible_site_mask(cam, legs, edges, ext, occluders_cam=[plate]).any()
    behind = plate + np.array([0.0, 0.0, 1.5])  # a plate behind the legs hides nothing
    np.testing.assert_array_equal(visible_site_mask(cam, legs, edges, ext, occluders_cam=[behind]), mask)


def test_edge_partly_off_the_frame_and_partly_masked_is_reacquired() -> None:
    """A leg running off the bottom of the frame, its prediction beyond the moving-edge search, its
    visible sites only the first 12 of the ~16 inside the image: track can still validate it (12/16
    of what it sees), so it is measurable and LSD runs for it — judged over all 32 sites it would be
    called out of sight and never searched."""
    cam = CameraModel.default()
    leg = np.array([[[0.0, -0.1, 1.0], [0.05, 0.9, 1.0]]])
    img = render(cam, leg, RADIUS, np.random.default_rng(11))
    far = leg + np.array([0.0155, 0.0, 0.0])  # ~14 px off
    edges, ext = LegEdgeTracker(cam, RADIUS).predict_from_segments(far)
    pred, ext = edges.reshape(-1, 3), ext.reshape(-1, 2, 2)
    tracker = EdgeTracker(cam)
    inside = tracker.sites_in_image(pred, ext)
    assert inside.sum(axis=1).min() > 12 and inside.sum(axis=1).max() < 24  # about half off the frame
    mask = inside & (np.cumsum(inside, axis=1) <= 12)  # the rest hidden too (e.g. by the plate)
    assert not measurable_edges(mask, tracker.params).any()  # the old test: out of sight
    assert measurable_edges(mask, tracker.params, inside).all()
    res = tracker.reacquire(img, pred, ext, site_mask=mask)
    assert tracker.lsd_runs == 1
    assert res.valid.all(), res.reason
    true_edges = _truth(leg)[0].reshape(-1, 3)
    assert np.all(line_distance_px(cam, res.normals, true_edges) < 0.3)


def test_reacquired_edge_is_tracked_with_the_mask_of_its_new_line() -> None:
    """``site_mask_at``: the sites of an edge LSD found moved with its line, so their mask is made
    again there (here: the mask of the stale prediction hides every site, the new line's none)."""
    cam = CameraModel.default()
    legs = _legs()[:1]
    img = render(cam, legs, RADIUS, np.random.default_rng(5))
    far = legs + np.array([0.0155, 0.0, 0.0])
    edges, ext = LegEdgeTracker(cam, RADIUS).predict_from_segments(far)
    pred, ext = edges.reshape(-1, 3), ext.reshape(-1, 2, 2)
    K = EdgeTrackerParams().sites_per_edge
    stale, clear = np.zeros((2, K), bool), np.ones((2, K), bool)
    plain = EdgeTracker(cam).reacquire(img, pred, ext, site_mask=stale, sight_mask=clear)
    assert not plain.valid.any()
    seen: list[np.ndarray] = []

    def mask_at(p: np.ndarray) -> np.ndarray:
        seen.append(p)
        return clear

    res = EdgeTracker(cam).reacquire(img, pred, ext, site_mask=stale, sight_mask=clear, site_mask_at=mask_at)
    assert len(seen) == 1 and np.all(line_distance_px(cam, seen[0], pred) > 5.0)  # the LSD lines
    assert res.valid.all(), res.reason
    for j in range(2):
        assert line_distance_px(cam, res.normals[j], _truth(legs)[0].reshape(-1, 3)[j]) < 0.3


def test_leg_hidden_at_start_is_found_again_from_the_current_model() -> None:
    """Leg B starts wholly behind a nearer leg A (hidden: no sites, no LSD); then it moves out (30 px).
    Given the model at the current pose (``model_segments_cam``), the lost B is predicted from it and
    its sites are visible there: measured at once, no LSD. Without it the occlusion mask is built on the
    start's depths: it still keeps B's search off A, but does not stop LSD for B, whose lines found on
    A's silhouette stay masked — B is lost, never reported on A's limbs."""
    R = 0.01
    cam = CameraModel.default()
    A = np.array([[0.0, -0.25, 0.9], [0.0, 0.25, 0.9]])
    B = np.array([[0.0, -0.3, 1.2], [0.0, 0.3, 1.2]])  # thinner in the image, inside A's silhouette
    start = np.stack([A, B])
    moved = np.stack([A, B + np.array([0.04, 0.0, 0.0])])
    img0 = render(cam, start, R, np.random.default_rng(1))
    img1 = render(cam, moved, R, np.random.default_rng(2))
    u, h = plucker_from_points(moved[:, 0], moved[:, 1])
    true_edges = limb_normals(u, h, R)
    for follow in (True, False):
        tracker = LegEdgeTracker(cam, R, reacquire_every=3)
        m = tracker.track(img0, 0.0, start)
        assert m.edge_valid is not None and m.edge_valid.tolist() == [[True, True], [False, False]]
        assert tracker.tracker.lsd_runs == 0  # B predicted hidden: out of sight, not lost
        for k in range(1, 6):
            m = tracker.track(img1, k / 30.0, model_segments_cam=moved if follow else None)
            assert m.edge_valid is not None and m.edges is not None and m.edge_valid[0].all()
            if follow:
                assert m.edge_valid[1].all()
            err = line_distance_px(cam, m.edges[m.edge_valid], true_edges[m.edge_valid])
            assert np.all(err < 0.3)  # whatever is reported is right
        if follow:
            assert tracker.tracker.lsd_runs == 0
        else:
            assert not m.edge_valid[1].any() and tracker.tracker.lsd_runs == 2  # frames 1 and 4
