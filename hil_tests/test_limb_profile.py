"""The shaded-cylinder limb model of jointfree.vision.limb_profile: 1-D profiles with known edges, the
pixel box filter, and the refusals of refine_leg (the rendered frames: test_edge_tracker_rendered)."""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np
import pytest
import scipy.optimize

from jointfree.vision.camera_model import CameraModel
from jointfree.vision.limb_profile import LimbFitParams, box_coverage, profile_model, refine_leg, refine_legs

S_PX = np.arange(0.0, 40.0)


def _fit_edges(y: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Least-squares fit of the (point-sampled) profile model to ``y`` → (left, right) edges, px."""

    def res(x: np.ndarray) -> np.ndarray:
        return profile_model(S_PX, x[0], x[1], tuple(x[2:5]), tuple(x[5:9])) - y

    return np.asarray(scipy.optimize.least_squares(res, start, x_scale="jac").x[:2])


def _random_profile(rng: np.random.Generator) -> tuple[float, float, tuple, tuple]:  # type: ignore[type-arg]
    """Edges at random sub-pixel phases 8–22 px apart, a random light in the cross-section (one limb
    may be in the ambient-only shade), a background with its own level and slope on either side."""
    left = 10.0 + rng.uniform(0.0, 1.0)
    right = left + rng.uniform(8.0, 22.0)
    shading = (140.0, 60.0 * rng.uniform(0.5, 1.5), rng.uniform(-40.0, 40.0))
    bg = (55.0 + rng.uniform(-10, 10), rng.uniform(-2, 2), 55.0 + rng.uniform(-10, 10), rng.uniform(-2, 2))
    return left, right, shading, bg


def test_profile_model_recovers_known_edges_without_bias() -> None:
    """20 synthetic profiles (sampled Gaussian PSF σ 0.7 px), the fit started 0.1 px inside each limb:
    every edge found within 0.005 px (measured: 1e-7 px)."""
    rng = np.random.default_rng(0)
    for _ in range(20):
        left, right, shading, bg = _random_profile(rng)
        y = profile_model(S_PX, left, right, shading, bg)
        start = np.array([left + 0.1, right - 0.1, 150.0, 50.0, 0.0, 55.0, 0.0, 55.0, 0.0])
        found = _fit_edges(y, start)
        assert np.abs(found - [left, right]).max() < 0.005


def test_profile_model_with_noise_is_unbiased_on_average() -> None:
    """With 1 DN Gaussian noise the edges scatter but do not lean: the mean error of 40 fits of one
    profile is within 0.005 px (each fit's σ ≈ 0.02 px)."""
    rng = np.random.default_rng(1)
    left, right, shading, bg = 10.3, 24.8, (140.0, 60.0, 25.0), (55.0, 1.0, 60.0, -1.0)
    clean = profile_model(S_PX, left, right, shading, bg)
    start = np.array([left + 0.1, right - 0.1, 150.0, 50.0, 0.0, 55.0, 0.0, 55.0, 0.0])
    errs = np.array(
        [_fit_edges(clean + rng.normal(0.0, 1.0, clean.size), start) - [left, right] for _ in range(40)]
    )
    assert np.abs(errs.mean(axis=0)).max() < 0.005
    assert errs.std(axis=0).max() < 0.05


def test_point_sampled_shading_differs_from_an_integrating_pixel() -> None:
    """Why the model samples the shading at the pixel centre, like the project's renderer: fitted to
    profiles of an integrating pixel (the shading averaged over it: a physical sensor), the
    point-sampled model is off by up to ≈ 0.07 px — ten times the Par4's 1 mrad budget. So on a real
    camera the model must integrate (``supersample``), and the renderer's limb is not a physical one to
    that order. Fitting the integrating model to its own profiles is unbiased again."""
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(10):
        left, right, shading, bg = _random_profile(rng)
        y = profile_model(S_PX, left, right, shading, bg, supersample=64)
        start = np.array([left + 0.1, right - 0.1, 150.0, 50.0, 0.0, 55.0, 0.0, 55.0, 0.0])
        worst = max(worst, float(np.abs(_fit_edges(y, start) - [left, right]).max()))

        def res(x: np.ndarray, y: np.ndarray = y) -> np.ndarray:
            return profile_model(S_PX, x[0], x[1], tuple(x[2:5]), tuple(x[5:9]), supersample=64) - y

        same = scipy.optimize.least_squares(res, start, x_scale="jac").x[:2]
        assert np.abs(same - [left, right]).max() < 0.005
    assert worst > 0.02


@pytest.mark.parametrize("angle_deg", [0.0, 17.0, 45.0, 71.0])
def test_box_coverage_is_the_pixel_area_inside_the_line(angle_deg: float) -> None:
    """Against a 400×400 supersampled pixel square, for lines at several angles and distances."""
    a = np.radians(angle_deg)
    n = np.array([np.cos(a), np.sin(a)])
    g = (np.arange(400) + 0.5) / 400 - 0.5
    X, Y = np.meshgrid(g, g)
    for d in (-0.8, -0.3, 0.0, 0.2, 0.55, 0.9):
        # Inside: n·p < d (the pixel centre is at distance d inside the line).
        area = float(np.mean(X * n[0] + Y * n[1] < d))
        assert abs(float(box_coverage(np.array(d), abs(n[0]), abs(n[1]))) - area) < 5e-3


def _vertical_leg() -> tuple[CameraModel, np.ndarray, np.ndarray]:
    """A camera 1 m in front of a vertical leg (R 15 mm): the camera, the axis end points (2, 3) and
    the two limb normals (2, 3)."""
    from jointfree.vision.lines import limb_normals, plucker_from_points

    cam = CameraModel(np.array([[800.0, 0, 319.5], [0, 800.0, 239.5], [0, 0, 1]]), np.zeros(5), 640, 480)
    axis = np.array([[0.0, -0.2, 1.0], [0.0, 0.2, 1.0]])
    u, h = plucker_from_points(axis[None, 0], axis[None, 1])
    edges = limb_normals(u, h, 0.015)[0]
    return cam, axis, edges


def test_refine_leg_refuses_what_it_cannot_trust() -> None:
    """A missing limb, a distorted camera, a leg wholly masked: the tracker's lines come back, flagged."""
    cam, axis, edges = _vertical_leg()
    img = np.full((480, 640), 55, np.uint8)
    missing = edges.copy()
    missing[1] = 0.0
    r = refine_leg(img, cam, missing, axis, 0.015)
    assert not r.refined and "not measured" in r.reason[0]
    dist = CameraModel(cam.K, np.array([0.1, 0, 0, 0, 0]), 640, 480)
    r = refine_leg(img, dist, edges, axis, 0.015)
    assert not r.refined and "distorted" in r.reason[0]
    np.testing.assert_array_equal(r.edges, edges)
    r = refine_leg(img, cam, edges, axis, 0.015, excluded=np.ones((480, 640), bool))
    assert not r.refined and np.all(np.isnan(r.sigma_px))
    np.testing.assert_array_equal(r.edges, edges)


def test_a_card_over_a_leg_is_refused_not_fitted() -> None:
    """A card (not in the model) over 20 % of the hexapod's nearest leg: the tracker still reports the
    leg, but its pixels do not fit a shaded cylinder — the refinement leaves it unrefined (residual
    measured 10 DN), and the other refined legs stay right."""
    from jointfree.robots import load_robot
    from jointfree.sim_backends.camera_geometric import true_features
    from jointfree.sim_backends.camera_render import Renderer
    from jointfree.vision.camera_setup import default_camera_setup
    from jointfree.vision.edge_tracker import LegEdgeTracker
    from jointfree.vision.limb_profile import refine_legs
    from jointfree.vision.lines import direction_from_edges

    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    cam = setup.model
    T = robot.home_T
    seg = robot.leg_segments(T)
    cam_T_base = setup.cam_T_base(T)
    seg_cam = seg @ cam_T_base[:3, :3].T + cam_T_base[:3, 3]
    leg = int(np.argmin(seg_cam[:, :, 2].mean(axis=1)))
    img = Renderer(setup, robot.leg_radius_m, seed=0).render(
        T, seg, np.random.default_rng(3), occluded_legs={leg: 0.2}
    )
    meas = LegEdgeTracker(cam, robot.leg_radius_m).track(img, 0.0, seg_cam)
    assert meas.edges is not None and meas.edge_valid is not None and meas.edge_valid[leg].all()
    ref = refine_legs(img, cam, meas.edges, meas.edge_valid, seg_cam, robot.leg_radius_m)
    assert not ref.refined[leg] and "residual" in ref.reason[leg]
    np.testing.assert_array_equal(ref.edges[leg], meas.edges[leg])
    truth = true_features(setup, robot.leg_radius_m, seg, T)
    u = direction_from_edges(ref.edges[ref.refined])
    assert ref.refined.sum() >= 2
    assert np.arccos(np.clip(np.sum(u * truth.directions[0][ref.refined], axis=1), -1, 1)).max() < 2e-3


@lru_cache(maxsize=2)
def _rendered(name: str, n_poses: int) -> list[dict[str, Any]]:
    """Rendered frames (default appearance) of ``name`` at home and sampled poses with the tracker's
    edges, the true limb segments' projected ends (n·2, 2, 2) and what refine_legs needs."""
    from jointfree.robots import load_robot
    from jointfree.sim_backends.camera_render import Renderer
    from jointfree.vision.camera_setup import default_camera_setup
    from jointfree.vision.edge_tracker import LegEdgeTracker
    from jointfree.vision.lines import limb_segments

    robot = load_robot(name)
    setup = default_camera_setup(robot)
    cam = setup.model
    renderer = Renderer(setup, robot.leg_radius_m, seed=0)
    rng = np.random.default_rng(0)
    out = []
    sampled = robot.sample_poses(np.random.default_rng(1), n_poses - 1) if n_poses > 1 else []
    for T in [robot.home_T, *sampled]:
        seg = robot.leg_segments(T)
        img = renderer.render(T, seg, rng)
        cam_T_base = setup.cam_T_base(T)
        seg_cam = seg @ cam_T_base[:3, :3].T + cam_T_base[:3, 3]
        cam_T_pattern = setup.cam_T_pattern(T)
        plate = np.column_stack([renderer.plate_outline, np.zeros(len(renderer.plate_outline))])
        plate_cam = plate @ cam_T_pattern[:3, :3].T + cam_T_pattern[:3, 3]
        meas = LegEdgeTracker(cam, robot.leg_radius_m).track(img, 0.0, seg_cam, occluders_cam=[plate_cam])
        assert meas.edges is not None and meas.edge_valid is not None
        ends = cam.project(limb_segments(seg_cam[:, 0], seg_cam[:, 1], robot.leg_radius_m).reshape(-1, 3))
        out.append(
            {
                "cam": cam,
                "radius_m": robot.leg_radius_m,
                "img": img,
                "edges": meas.edges,
                "valid": meas.edge_valid,
                "seg_cam": seg_cam,
                "plate_cam": plate_cam,
                "ends": ends.reshape(-1, 2, 2),
            }
        )
    return out


def _line_errors_px(cam: CameraModel, ends: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(n, 2) px: each edge line's larger distance from its true limb segment's projected ends."""
    line = cam.normal_to_pixel_line(edges.reshape(-1, 3))
    return np.abs(np.sum(ends * line[:, None, :2], -1) + line[:, None, 2]).max(axis=1).reshape(-1, 2)


def _refine(f: dict[str, Any], edges: np.ndarray, valid: np.ndarray, params: LimbFitParams | None = None):  # type: ignore[no-untyped-def]
    return refine_legs(
        f["img"],
        f["cam"],
        edges,
        valid,
        f["seg_cam"],
        f["radius_m"],
        occluders_cam=[f["plate_cam"]],
        params=params,
    )


def test_reported_sigma_bounds_the_rendered_edge_errors() -> None:
    """Par4 (its thin legs and its long lever arms make the σ matter most), 6 rendered poses: every
    refined limb line is within 4 of its reported σ of the truth at the limb's projected ends (σ at the
    leg's farther end). 4σ: for ≈ 50 Gaussian errors, P(any beyond 4σ) ≈ 0.3 %; a σ that ignores a
    correlated model error (a short clear stretch: 0.10 px off at σ 0.013 px before it was refused)
    fails it. Measured: median |error|/σ 1.06, max 3.0 (hexapod: 0.96, 2.9)."""
    z = []
    for f in _rendered("par4", 6):
        ref = _refine(f, f["edges"], f["valid"])
        err = _line_errors_px(f["cam"], f["ends"], ref.edges)
        ok = ref.refined
        assert np.all(np.isfinite(ref.sigma_px[ok])) and np.all(ref.sigma_px[ok] > 0)
        z.extend((err[ok] / ref.sigma_px[ok]).ravel())
    assert len(z) >= 40
    assert max(z) < 4.0
    assert 0.5 < float(np.median(z)) < 2.0  # and not inflated into uselessness either


def _moved_edges(cam: CameraModel, edges: np.ndarray, leg: int, limb: int, move_px: float) -> np.ndarray:
    """``edges`` (n, 2, 3) with one limb's image line moved ``move_px`` along its normal, oriented as
    before."""
    out = edges.copy()
    line = cam.normal_to_pixel_line(edges[leg, limb][None])[0]
    line[2] -= move_px  # (a, b) unit: a move of move_px along (a, b)
    n = cam.pixel_line_to_normal(line[None])[0]
    out[leg, limb] = n * (1.0 if float(n @ edges[leg, limb]) >= 0 else -1.0)
    return out


@pytest.mark.parametrize(("move_px", "corrected"), [(0.2, True), (0.7, False)])
def test_a_start_off_by_a_fifth_is_corrected_and_off_by_0_7_px_refused(
    move_px: float, corrected: bool
) -> None:
    """The hexapod's nearest leg at home, one limb's starting line moved off the tracker's: 0.2 px off
    the fit comes back to the truth (within 0.02 px, as the unmoved start); 0.7 px off it is refused as
    a move from the tracker's line farther than ``max_shift_px`` (0.5 px), the input lines returned."""
    f = _rendered("gough_stewart", 1)[0]
    leg = int(np.argmin(f["seg_cam"][:, :, 2].mean(axis=1)))
    valid = np.zeros_like(f["valid"])
    valid[leg] = f["valid"][leg]
    assert valid[leg].all()
    edges = _moved_edges(f["cam"], f["edges"], leg, 0, move_px)
    start_err = _line_errors_px(f["cam"], f["ends"], edges)[leg, 0]
    assert start_err > move_px - 0.2  # really moved off
    ref = _refine(f, edges, valid)
    if corrected:
        assert bool(ref.refined[leg]), ref.reason[leg]
        assert float(_line_errors_px(f["cam"], f["ends"], ref.edges)[leg].max()) < 0.02
        assert float(ref.shift_px[leg, 0]) > 0.1
    else:
        assert not ref.refined[leg] and "moved" in ref.reason[leg], ref.reason[leg]
        np.testing.assert_array_equal(ref.edges[leg], edges[leg])


def test_an_uncertain_fit_is_refused() -> None:
    """The same leg, unmoved, with ``max_sigma_px`` below its reported σ: refused as uncertain; with the
    default bound it is refined (σ well under 0.02 px)."""
    f = _rendered("gough_stewart", 1)[0]
    leg = int(np.argmin(f["seg_cam"][:, :, 2].mean(axis=1)))
    valid = np.zeros_like(f["valid"])
    valid[leg] = f["valid"][leg]
    ok = _refine(f, f["edges"], valid)
    assert bool(ok.refined[leg]) and float(np.max(ok.sigma_px[leg])) < 0.02
    strict = LimbFitParams(max_sigma_px=0.5 * float(np.max(ok.sigma_px[leg])))
    ref = _refine(f, f["edges"], valid, strict)
    assert not ref.refined[leg] and "uncertain" in ref.reason[leg], ref.reason[leg]
    np.testing.assert_array_equal(ref.edges[leg], f["edges"][leg])


def test_the_fit_models_the_renderers_pixel_and_psf() -> None:
    """The fit relies on matching the camera: its box filter and its sampled PSF (the 3σ truncation)
    are those of jointfree.sim_backends.camera_render (kept apart: the renderer's are float32 with b
    floored at 0.005 for its speed, the fit's float64; they agree to that floor's 1e-3)."""
    import cv2

    from jointfree.sim_backends import camera_render
    from jointfree.vision.limb_profile import _psf_kernel

    for sigma in (0.2, 0.5, 0.7, 0.83, 1.0, 1.5, 2.4):
        k = _psf_kernel(sigma)
        assert len(k) == camera_render._psf_ksize(sigma)
        ks = camera_render._psf_ksize(sigma)
        np.testing.assert_allclose(k, cv2.getGaussianKernel(ks, sigma, cv2.CV_64F).ravel(), rtol=1e-12)
    d = np.linspace(-1.2, 1.2, 97)
    for angle_deg in (0.0, 0.2, 17.0, 45.0, 71.0, 90.0):
        a = np.radians(angle_deg)
        ca, cb = abs(np.cos(a)), abs(np.sin(a))
        ours = box_coverage(d, ca, cb)
        theirs = camera_render._box_coverage(d.astype(np.float32), np.float32(ca), np.float32(cb))
        np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-3)
