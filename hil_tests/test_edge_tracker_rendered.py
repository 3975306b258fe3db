"""The leg-edge tracker on the simulator's rendered frames (jointfree.sim_backends.camera_render) of the
hexapod and the Par4 at 1024×768, against the exact features of the geometric camera.

Edge accuracy is measured in pixels over each edge's visible extent: the distance between the tracked
and the true limb line at the two projected ends of the limb segment. Measured (6 poses each, default
appearance = textured background, Lambert shading, 1 DN noise): hexapod ≤ 0.22 px, Par4 ≤ 0.36 px
(its legs are only ~10 px wide); flat-shaded Par4 ≤ 0.07 px.

Leg directions from eq 8 amplify edge errors by 1/sinθ = ‖h‖/R: ≈ 45–65 for the hexapod's default
view and ≈ 55–210 for the Par4's (R = 0.01 m legs far from the camera), so the 1 mrad target of the
issue is out of reach at these views for any edge detector (Par4: it would need ≈ 0.005 px edges).
That target is kept below as a strict xfail with the measured numbers, not hidden.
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
    reason="1 mrad needs ≈0.02 px (hexapod) / 0.005 px (Par4) edges at the default views; measured max 15 / 80 mrad, median 3.4 / 19 mrad",
)
@pytest.mark.parametrize("name", ["gough_stewart", "par4"])
def test_rendered_leg_directions_within_1_mrad(name: str) -> None:
    worst = max(float(np.nanmax(f["dir_rad"])) for f in _run(name, None))
    assert worst < 1e-3, f"{name}: direction error {worst * 1e3:.1f} mrad"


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
