"""The leg-edge tracker on the simulator's rendered frames (jointfree.sim_backends.camera_render) of the
hexapod and the Par4 at 1024×768, against the exact features of the geometric camera.

Edge accuracy is measured in pixels over each edge's visible extent: the distance between the tracked
and the true limb line at the two projected ends of the limb segment. Measured (6 poses each, default
appearance = textured background, Lambert shading, 1 DN noise): hexapod median 0.066 / max 0.18 px,
Par4 median 0.16 / max 0.24 px (its legs are only 8–12 px wide); flat-shaded (no shading, plain
background, no noise): median 0.003 px for both, max 0.20 px (hexapod, a half-hidden edge) and
0.024 px (Par4).

Leg directions from eq 8 amplify edge errors by 1/sinθ = ‖h‖/R: ≈ 45–65 for the hexapod's default
view and ≈ 30–220 for the Par4's (R = 0.01 m legs far from the camera). In image terms the depth tilt
of a leg comes from the taper between its two limbs, so its error is about (edge error) × f /
(leg width × leg length, px): 1 mrad needs ≈ 0.02 px edges on the hexapod and ≈ 0.005 px on the Par4.
Measured: hexapod median 3.6 / max 13 mrad, Par4 median 21 / max 78 mrad; even flat-shaded (edges at
0.003 px) the Par4 reaches 7 mrad, which is the geometry, not the tracker. With Lambert shading the
edge error is a bias (each limb found ≈ 0.03 px (hexapod) / 0.12 px (Par4) off, from the steep
brightness rise just inside a shaded limb): a limb-shading term in the sub-pixel model is nearly
collinear with the edge offset over a ±4 px window, and trading it for the offset made the fit worse,
not better. Closer views help the hexapod only partly (the same tracker at 0.4–0.6 of the default
distance, most legs cut by the image border: median 0.5–1.4 mrad, max 5–11 mrad; Par4 still 6–8
mrad median).

The shaded-cylinder refinement (jointfree.vision.limb_profile.refine_legs: both limbs, the Lambert +
ambient shading between them and the background on either side fitted at once to every pixel of the
leg, through the pixel's box filter and the lens PSF) removes the bias. Default appearance, 6 poses,
legs refined / legs with both limbs, tracker → refined over the refined legs: hexapod 31/33, directions median 3.7 → 0.30 mrad, max 12.7 → 2.0
mrad, edges median 0.066 → 0.004 px, max 0.18 → 0.021 px; Par4 22/23 (one leg's clear stretch too short), directions median 21 → 1.0
mrad, max 78 → 2.8 mrad, edges median 0.16 → 0.0045 px, max 0.24 → 0.017 px. What limits it: the 1 DN
read noise and the textured background (its finest octave varies over 4 px, faster than the
background model's knots): noise-free but textured, hexapod median 0.20 / max 1.1 mrad, Par4 0.94 /
2.0 mrad; plain background without noise, hexapod 0.08 / 0.39 mrad (edges max 0.0044 px), Par4 0.19
/ 0.86 mrad; flat-shaded, hexapod 0.07 / 0.17 mrad (edges max 0.003 px), Par4 0.15 / 0.70 mrad. So the 1 mrad target is kept below as a strict xfail with the measured
numbers: met in the median for the hexapod only, and in the maximum for neither on the default
appearance.

The error as a function of the view (benchmarks/leg_direction_vs_view.py, :func:`measure_view`: same 6
poses, default appearance, 1024×768; statistics over the refined legs with both limbs fully in view;
counts summed over the poses; ‖h‖/R = camera-to-axis distance / leg radius, median/max):

==============  ======  =======  ===========  ===========  ===============  =========
robot, view     dist m  refined  min / pose   dir med/max  edge med/max px  ‖h‖/R
==============  ======  =======  ===========  ===========  ===============  =========
hexapod ×1      1.17    31/33    4            0.30 / 2.01  0.0039 / 0.021   56 / 66
hexapod ×0.85   1.00    32/33    3            0.25 / 1.72  0.0038 / 0.019   45 / 56
hexapod ×0.7    0.82    25/27    1            0.19 / 0.71  0.0037 / 0.014   38 / 46
hexapod 4 legs  1.01    34/35    4            0.30 / 1.13  0.0032 / 0.016   52 / 62
hexapod 3 legs  0.98    28/32    2            0.33 / 1.86  0.0039 / 0.017   54 / 64
hexapod 2 legs  0.94    33/33    5            0.28 / 1.67  0.0033 / 0.026   53 / 64
hexapod 1 leg   0.94    21/22    2            0.37 / 1.29  0.0032 / 0.022   57 / 66
Par4 ×1         1.91    22/23    3            1.03 / 2.81  0.0045 / 0.017   185 / 222
Par4 ×0.85      1.63    23/24    3            0.56 / 1.69  0.0039 / 0.043   161 / 195
Par4 ×0.7       1.34    18/18    2            0.56 / 2.50  0.0028 / 0.019   139 / 168
Par4 4 legs     1.86    22/23    3            0.73 / 2.76  0.0034 / 0.025   177 / 214
Par4 3 legs     1.64    21/23    3            0.54 / 4.85  0.0037 / 0.023   165 / 203
Par4 2 legs     1.30    17/17    2            0.70 / 1.77  0.0042 / 0.029   116 / 162
Par4 1 leg      1.07    7/8      0            0.51 / 0.77  0.0057 / 0.024   32 / 141
==============  ======  =======  ===========  ===========  ===============  =========

"×f": the default camera moved along the line to the home legs' centroid to f of its distance,
orientation kept (at ×0.5 no leg is wholly in view any more); "k legs": the same orientation, the
camera moved to frame only the k legs nearest it (:func:`framed_setup`, over all 6 poses, 90 % of the
half field of view). Framing fewer legs barely brings the camera closer: the legs are 0.6 m
(hexapod) / 0.83 m (Par4) long, and a whole leg must stay in a 60° field of view at every pose, so
‖h‖/R hardly falls. Only the hexapod at ×0.7 meets 1 mrad, with a single wholly visible leg in one of
the poses; no view with at least 2 whole legs meets it for the Par4 (only its single-leg framing does,
with a pose where that leg leaves the image). So the 1 mrad target stays a strict xfail at the
default view; the ×0.7 hexapod view is kept as a measured guard.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

pytest.importorskip("jointfree.sim_backends.camera_render", reason="the renderer is not built yet")

from jointfree.robots import load_robot
from jointfree.sim_backends.camera_geometric import true_features
from jointfree.sim_backends.camera_render import Renderer, RenderOptions
from jointfree.vision.camera_setup import default_camera_setup
from jointfree.vision.edge_tracker import LegEdgeTracker
from jointfree.vision.limb_profile import LimbFitParams, refine_legs
from jointfree.vision.lines import direction_from_edges, limb_segments
from jointfree.vision.view_conditioning import closer_setup, framed_setup, measure_view, nearest_legs
from jointfree.vision.view_conditioning import edge_errors_px as _edge_errors
from jointfree.vision.view_conditioning import fully_in_view as _fully_in_view
from jointfree.vision.view_conditioning import view_poses as _poses

FLAT = RenderOptions(background="plain", ambient=1.0, sensor_noise_dn=0.0)


@lru_cache(maxsize=8)
def _run(
    name: str,
    options: RenderOptions | None,
    n_poses: int = 6,
    refine: bool = False,
    params: LimbFitParams | None = None,
) -> list[dict[str, np.ndarray]]:
    """Track the legs in ``n_poses`` rendered frames (cached: several tests share a run); ``refine``:
    also refine every leg with both limbs by the shaded-cylinder fit (jointfree.vision.limb_profile)."""
    robot = load_robot(name)
    setup = default_camera_setup(robot)
    cam = setup.model
    renderer = Renderer(setup, robot.leg_radius_m, options=options, seed=0)
    rng = np.random.default_rng(0)
    out = []
    for T in [robot.home_T, *robot.sample_poses(np.random.default_rng(1), n_poses - 1)]:
        seg = robot.leg_segments(T)
        img = renderer.render(T, seg, rng)
        truth = true_features(setup, robot.leg_radius_m, seg, T)
        cam_T_base = setup.cam_T_base(T)
        seg_cam = seg @ cam_T_base[:3, :3].T + cam_T_base[:3, 3]
        # The platform plate at its (here: true) pose may hide the tops of the back legs.
        cam_T_pattern = setup.cam_T_pattern(T)
        plate = np.column_stack([renderer.plate_outline, np.zeros(len(renderer.plate_outline))])
        plate_cam = plate @ cam_T_pattern[:3, :3].T + cam_T_pattern[:3, 3]
        meas = LegEdgeTracker(cam, robot.leg_radius_m).track(img, 0.0, seg_cam, occluders_cam=[plate_cam])
        assert meas.edges is not None and meas.edge_valid is not None and meas.directions is not None
        ends = cam.project(limb_segments(seg_cam[:, 0], seg_cam[:, 1], robot.leg_radius_m).reshape(-1, 3))
        ends = ends.reshape(-1, 2, 2)  # (n·2 edges, 2 ends, 2)
        err = _edge_errors(cam, ends, meas.edges, meas.edge_valid)
        both = meas.edge_valid.all(axis=1)
        ang = np.arccos(np.clip(np.sum(meas.directions * truth.directions[0], axis=1), -1.0, 1.0))
        frame = {
            "valid": meas.edge_valid,
            "visible": truth.visible_fraction[0],
            "err_px": err,
            "dir_rad": np.where(both, ang, np.nan),
            "edges": meas.edges,
            "true_edges": truth.edges[0],
        }
        if refine:
            # Tracker → refinement → directions (eq 8) of the legs the fit refined; NaN elsewhere.
            ref = refine_legs(
                img,
                cam,
                meas.edges,
                meas.edge_valid,
                seg_cam,
                robot.leg_radius_m,
                occluders_cam=[plate_cam],
                params=params,
            )
            ok = ref.refined
            u = direction_from_edges(np.where(ok[:, None, None], ref.edges, meas.edges))
            ang_ref = np.arccos(np.clip(np.sum(u * truth.directions[0], axis=1), -1.0, 1.0))
            frame["refined"] = ok
            frame["psf_sigma_px"] = ref.psf_sigma_px
            frame["both"] = both
            frame["ref_edges"] = ref.edges
            frame["ref_err_px"] = np.where(
                ok[:, None], _edge_errors(cam, ends, ref.edges, meas.edge_valid), np.nan
            )
            frame["ref_dir_rad"] = np.where(ok, ang_ref, np.nan)
            frame["tracker_dir_rad_of_refined"] = np.where(ok, ang, np.nan)
        out.append(frame)
    return out


@pytest.mark.parametrize(
    ("name", "options", "max_px"), [("gough_stewart", None, 0.3), ("par4", None, 0.35), ("par4", FLAT, 0.15)]
)
def test_rendered_leg_edges_are_accurate_and_none_is_silently_wrong(
    name: str, options: RenderOptions | None, max_px: float
) -> None:
    frames = _run(name, options)
    for k, frame in enumerate(frames):
        valid = frame["valid"]
        # Every edge reported valid is where the truth is, and oriented like it...
        worst = float(np.nanmax(np.where(valid, frame["err_px"], np.nan)))
        assert worst < max_px, f"{name} pose {k}: edge error {worst:.3f} px over the visible extent"
        dots = np.sum(frame["edges"] * frame["true_edges"], axis=-1)
        assert (dots[valid] > 0.999).all()
    # ...and nearly every fully visible edge is found. Refused on purpose: an edge that fits much worse
    # than the others (the geometric truth ignores the plate, which can hide a leg end), and, in a
    # first frame from the model, an edge whose leg's other limb is hidden (nothing to cross-check it
    # with). Measured: 61 of 65 (hexapod), 47 of 48 (Par4).
    seen = sum(int((f["visible"] > 0.999).sum()) for f in frames)
    found = sum(int((f["valid"] & (f["visible"] > 0.999)).sum()) for f in frames)
    assert found >= 0.9 * seen, f"{name}: found {found} of {seen} fully visible edges"


@pytest.mark.xfail(
    strict=True,
    reason="tracker + shaded-cylinder refinement, default appearance: max 2.0 (hexapod) / 2.8 (Par4) mrad. "
    "Par4: below what the pixels hold — its Cramér–Rao bound at 1 DN is up to 1.08–1.16 mrad even with the "
    "scene known (hil_tests/test_render_fisher.py); hexapod: bound ≤ 0.36 mrad, the refinement's own loss",
)
@pytest.mark.parametrize("name", ["gough_stewart", "par4"])
def test_rendered_leg_directions_within_1_mrad(name: str) -> None:
    """The target of issue 6: every leg's direction within 1 mrad, from the tracker's edges refined by
    the shaded-cylinder fit (tracker → jointfree.vision.limb_profile.refine_legs → eq 8)."""
    worst = max(float(np.nanmax(f["ref_dir_rad"])) for f in _run(name, None, refine=True))
    assert worst < 1e-3, f"{name}: direction error {worst * 1e3:.1f} mrad"


@pytest.mark.parametrize(
    ("name", "median_mrad", "max_mrad", "max_px"),
    [("gough_stewart", 0.5, 3.0, 0.04), ("par4", 2.0, 6.0, 0.15)],
)
def test_refined_leg_directions_and_edges_as_measured(
    name: str, median_mrad: float, max_mrad: float, max_px: float
) -> None:
    """The shaded-cylinder refinement on the default appearance (textured background, Lambert shading,
    1 DN noise), 6 poses. Measured (legs refined / legs with both limbs tracked): hexapod 31/33,
    directions median 3.7 → 0.30 mrad, max 12.7 → 2.0 mrad, edges median 0.066 → 0.004 px, max 0.18
    → 0.021 px; Par4 22/23, directions median 21 → 1.0 mrad, max 78 → 2.8 mrad, edges median 0.16 →
    0.0045 px, max 0.24 → 0.017 px (the leg with a 50 px clear stretch is now refused as too short). The hexapod's
    legs not refined: half hidden by the plate or a neighbouring leg (a clear stretch under half the
    leg)."""
    frames = _run(name, None, refine=True)
    refined = sum(int(f["refined"].sum()) for f in frames)
    both = sum(int(f["both"].sum()) for f in frames)
    assert refined >= 0.85 * both, f"{name}: refined {refined} of {both} legs"
    dirs = np.concatenate([f["ref_dir_rad"] for f in frames])
    before = np.concatenate([f["tracker_dir_rad_of_refined"] for f in frames])
    assert float(np.nanmedian(dirs)) < median_mrad * 1e-3
    assert float(np.nanmax(dirs)) < max_mrad * 1e-3
    assert float(np.nanmedian(dirs)) < 0.2 * float(np.nanmedian(before))  # the refinement's own gain
    err = np.concatenate([f["ref_err_px"].ravel() for f in frames])
    assert float(np.nanmax(err)) < max_px
    assert float(np.nanmedian(err)) < 0.01
    # Oriented as the tracker's (the control laws use oriented normals).
    for f in frames:
        ok = f["refined"]
        assert (np.sum(f["ref_edges"][ok] * f["true_edges"][ok], axis=-1) > 0.999).all()


def test_refined_leg_directions_without_noise_on_a_plain_background() -> None:
    """With the shading kept but a plain background and no read noise, the refinement leaves only the
    8-bit rounding: measured hexapod median 0.08 / max 0.39 mrad (edges max 0.0044 px), Par4 median 0.19
    / max 0.86 mrad — the 1 mrad target holds, so the model itself is not what limits the default case."""
    options = RenderOptions(background="plain", sensor_noise_dn=0.0)
    for name in ("gough_stewart", "par4"):
        frames = _run(name, options, refine=True)
        dirs = np.concatenate([f["ref_dir_rad"] for f in frames])
        assert np.isfinite(dirs).sum() >= 0.85 * sum(int(f["both"].sum()) for f in frames)
        assert float(np.nanmax(dirs)) < 1e-3, f"{name}: {np.nanmax(dirs) * 1e3:.2f} mrad"


@pytest.mark.parametrize(
    ("name", "options", "median_mrad", "max_mrad"),
    [("gough_stewart", None, 5.0, 20.0), ("gough_stewart", FLAT, 1.0, 20.0), ("par4", None, 30.0, 100.0)],
)
def test_rendered_leg_directions_as_measured(
    name: str, options: RenderOptions | None, median_mrad: float, max_mrad: float
) -> None:
    """What the tracker reaches on directions (eq 8), as a guard against regressions: measured hexapod
    median 3.6 / max 13 mrad; flat-shaded hexapod median 0.6 mrad (unbiased edges: the 1 mrad target
    holds in the median; the worst legs are half hidden by the plate); Par4 median 21 / max 78 mrad."""
    dirs = np.concatenate([f["dir_rad"] for f in _run(name, options)])
    assert np.isfinite(dirs).sum() >= 0.8 * dirs.size  # most legs have both limbs
    assert float(np.nanmedian(dirs)) < median_mrad * 1e-3
    assert float(np.nanmax(dirs)) < max_mrad * 1e-3


@pytest.mark.parametrize("fraction", [0.4, 1.1])
def test_card_in_front_of_a_leg_partly_or_wholly(fraction: float) -> None:
    """A card (not in the model) hides the middle of the hexapod's nearest leg: with 40 % hidden its
    edges are still right; with the whole leg hidden they are lost — not replaced by the card's own
    straight border, which runs parallel to the leg. Every edge reported anywhere is right."""
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    cam = setup.model
    renderer = Renderer(setup, robot.leg_radius_m, seed=0)
    T = robot.home_T
    seg = robot.leg_segments(T)
    cam_T_base = setup.cam_T_base(T)
    seg_cam = seg @ cam_T_base[:3, :3].T + cam_T_base[:3, 3]
    leg = int(np.argmin(seg_cam[:, :, 2].mean(axis=1)))  # the nearest leg: nothing else hides it
    img = renderer.render(T, seg, np.random.default_rng(3), occluded_legs={leg: fraction})
    clear = renderer.render(T, seg, np.random.default_rng(3))
    baseline = LegEdgeTracker(cam, robot.leg_radius_m).track(clear, 0.0, seg_cam)
    meas = LegEdgeTracker(cam, robot.leg_radius_m).track(img, 0.0, seg_cam)
    assert meas.edges is not None and meas.edge_valid is not None
    ends = cam.project(limb_segments(seg_cam[:, 0], seg_cam[:, 1], robot.leg_radius_m).reshape(-1, 3))
    line = cam.normal_to_pixel_line(np.where(meas.edge_valid[..., None], meas.edges, np.nan).reshape(-1, 3))
    err = np.abs(np.sum(ends.reshape(-1, 2, 2) * line[:, None, :2], -1) + line[:, None, 2]).max(axis=1)
    err = err.reshape(-1, 2)
    if fraction < 1.0:
        assert meas.edge_valid[leg].all(), "a leg 40 % hidden must still be tracked"
    else:
        assert not meas.edge_valid[leg].any(), "a wholly hidden leg must be lost"
    assert np.nanmax(np.where(meas.edge_valid, err, np.nan)) < 0.3
    others = [i for i in range(robot.n_legs) if i != leg]
    assert baseline.edge_valid is not None
    # The card (three leg widths, nearer than the leg) may also cover a neighbouring leg in the image.
    assert meas.edge_valid[others].sum() >= baseline.edge_valid[others].sum() - 2


def test_sequence_tracked_from_its_own_measurements() -> None:
    """A 16-frame move of the hexapod (the platform travels ~3 px per frame in the image): only the
    first frame comes from the model, the others from the last measurement. No edge is ever wrong and
    the legs stay tracked."""
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    cam = setup.model
    renderer = Renderer(setup, robot.leg_radius_m, seed=0)
    start = robot.components(robot.home_T)
    goal = start + np.array([0.02, -0.015, 0.01, 0.03, -0.02, 0.04])
    tracker = LegEdgeTracker(cam, robot.leg_radius_m)
    rng = np.random.default_rng(5)
    found = []
    for k, a in enumerate(np.linspace(0.0, 1.0, 16)):
        T = robot.pose(start + a * (goal - start))
        seg = robot.leg_segments(T)
        cam_T_base = setup.cam_T_base(T)
        seg_cam = seg @ cam_T_base[:3, :3].T + cam_T_base[:3, 3]
        cam_T_pattern = setup.cam_T_pattern(T)
        plate = np.column_stack([renderer.plate_outline, np.zeros(len(renderer.plate_outline))])
        plate_cam = plate @ cam_T_pattern[:3, :3].T + cam_T_pattern[:3, 3]
        img = renderer.render(T, seg, rng)
        meas = tracker.track(img, k / 30.0, seg_cam if k == 0 else None, occluders_cam=[plate_cam])
        assert meas.edges is not None and meas.edge_valid is not None
        ends = cam.project(limb_segments(seg_cam[:, 0], seg_cam[:, 1], robot.leg_radius_m).reshape(-1, 3))
        line = cam.normal_to_pixel_line(
            np.where(meas.edge_valid[..., None], meas.edges, np.nan).reshape(-1, 3)
        )
        err = np.abs(np.sum(ends.reshape(-1, 2, 2) * line[:, None, :2], -1) + line[:, None, 2]).max(axis=1)
        if meas.edge_valid.any():
            assert np.nanmax(err) < 0.3, f"frame {k}: edge error {np.nanmax(err):.3f} px"
        found.append(int(meas.edge_valid.sum()))
    assert min(found) >= 10, (
        f"edges found per frame: {found}"
    )  # measured: 12 → 10 (a back leg goes behind the plate)


def test_refinement_fits_the_psf_when_its_calibration_is_off() -> None:
    """The PSF's σ matters: set 0.1 px off (0.6 or 0.8 for the renderer's 0.7), the Par4's directions
    fall back to median 4–6 mrad. With ``fit_psf`` the σ is fitted per leg: from a start of 0.85 px it
    comes back within 0.01 px of 0.7 (measured 0.697–0.701) and the directions are as with the true σ
    (measured on 6 poses: median 1.0–1.2, max 4.6 mrad whether started at 0.6, 0.7 or 0.8)."""
    frames = _run("par4", None, 3, True, LimbFitParams(fit_psf=True, psf_sigma_px=0.85))
    sig = np.concatenate([f["psf_sigma_px"][f["refined"]] for f in frames])
    assert sig.size >= 10
    assert np.abs(sig - 0.7).max() < 0.01
    dirs = np.concatenate([f["ref_dir_rad"] for f in frames])
    assert float(np.nanmedian(dirs)) < 2e-3
    assert float(np.nanmax(dirs)) < 6e-3


# -- the direction error as a function of the view: jointfree.vision.view_conditioning --------------
def test_closer_views_keep_the_legs_and_lower_the_hexapod_direction_error() -> None:
    """The view geometry behind the module docstring's table, and the hexapod at 0.7 of the default
    distance (camera 0.82 m from the home legs' centroid, default orientation, ‖h‖/R median 38 / max 46
    against 56 / 66 at the default view), default appearance, 6 poses. Measured: 25 of 27 legs with
    both limbs wholly in view refined (one pose keeps 1), directions median 0.19 / max 0.71 mrad, edges
    median 0.0037 / max 0.014 px. The 1 mrad target holds here for every refined leg wholly in view;
    the test is not the target's (one pose keeps a single whole leg)."""
    robot = load_robot("gough_stewart")
    default = default_camera_setup(robot)
    assert default.base_T_cam is not None
    target = robot.leg_segments(robot.home_T).reshape(-1, 3).mean(axis=0)
    near = closer_setup(default, target, 0.7)
    assert near.base_T_cam is not None
    assert np.allclose(near.base_T_cam[:3, :3], default.base_T_cam[:3, :3])
    assert np.isclose(
        np.linalg.norm(near.base_T_cam[:3, 3] - target),
        0.7 * np.linalg.norm(default.base_T_cam[:3, 3] - target),
    )
    # Framing a pair of legs: both limbs of both, at every pose, inside the image.
    poses = _poses(robot, 6)
    legs = nearest_legs(robot, 2)
    framed, _ = framed_setup(robot, legs, poses, 2.0 * robot.leg_radius_m)
    assert framed.base_T_cam is not None
    for T in poses:
        cT = framed.cam_T_base(T)
        assert _fully_in_view(
            framed.model, robot.leg_segments(T)[legs] @ cT[:3, :3].T + cT[:3, 3], robot.leg_radius_m
        ).all()
    row = measure_view("gough_stewart", None, 0.7)
    assert row["refined"] >= 0.85 * row["both"] and row["refined"] >= 20
    assert row["h_over_r_max"] < 50  # the closer view's geometry (default: 66)
    assert row["dir_median_mrad"] < 0.25
    assert row["dir_max_mrad"] < 1.0
    assert row["edge_max_px"] < 0.03
