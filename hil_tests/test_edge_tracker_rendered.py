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
mrad median). So the 1 mrad target is kept below as a strict xfail with the measured numbers.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("jointfree.sim_backends.camera_render", reason="the renderer is not built yet")

from jointfree.robots import load_robot
from jointfree.sim_backends.camera_geometric import true_features
from jointfree.sim_backends.camera_render import Renderer, RenderOptions
from jointfree.vision.camera_setup import default_camera_setup
from jointfree.vision.edge_tracker import LegEdgeTracker
from jointfree.vision.lines import limb_segments

FLAT = RenderOptions(background="plain", ambient=1.0, sensor_noise_dn=0.0)


def _run(name: str, options: RenderOptions | None, n_poses: int = 6) -> list[dict[str, np.ndarray]]:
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
        line = cam.normal_to_pixel_line(
            np.where(meas.edge_valid[..., None], meas.edges, np.nan).reshape(-1, 3)
        )
        err = np.abs(np.sum(ends * line[:, None, :2], -1) + line[:, None, 2]).max(axis=1).reshape(-1, 2)
        both = meas.edge_valid.all(axis=1)
        ang = np.arccos(np.clip(np.sum(meas.directions * truth.directions[0], axis=1), -1.0, 1.0))
        out.append(
            {
                "valid": meas.edge_valid,
                "visible": truth.visible_fraction[0],
                "err_px": err,
                "dir_rad": np.where(both, ang, np.nan),
                "edges": meas.edges,
                "true_edges": truth.edges[0],
            }
        )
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
    reason="1 mrad needs ≈0.02 px (hexapod) / 0.005 px (Par4) edges at the default views; measured median 3.6 / 21 mrad, max 13 / 78 mrad",
)
@pytest.mark.parametrize("name", ["gough_stewart", "par4"])
def test_rendered_leg_directions_within_1_mrad(name: str) -> None:
    worst = max(float(np.nanmax(f["dir_rad"])) for f in _run(name, None))
    assert worst < 1e-3, f"{name}: direction error {worst * 1e3:.1f} mrad"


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
