"""The geometric and the rendered camera agree: the project's image pipeline (LegEdgeTracker,
chessboard + solvePnP) run on a rendered frame measures the features the geometric camera gives for
the same frame (mode "both"), with the default appearance (shaded legs, textured background, lens
blur, sensor noise). Legs that another leg partly hides are left out: their occluder lies inside the
tracker's search band."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from jointfree.clock import VirtualClock
from jointfree.control.kinematics.base import inverse_pose, se3_log
from jointfree.robots import load_robot
from jointfree.sim_backends.camera_geometric import true_features
from jointfree.sim_backends.camera_render import RenderOptions
from jointfree.sim_backends.sim_camera import SimCamera, SimCameraConfig
from jointfree.vision.camera_setup import default_camera_setup
from jointfree.vision.edge_tracker import LegEdgeTracker
from jointfree.vision.lines import angle_between_normals, limb_segments


@pytest.mark.parametrize(
    ("name", "components", "options"),
    [
        ("gough_stewart", [0.01, -0.01, 0.57, 0.02, -0.01, 0.05], RenderOptions()),
        ("five_bar", [0.02, 0.18], RenderOptions()),
        ("par4", [0.12, 0.02, -0.74, 0.1], RenderOptions()),
    ],
)
def test_rendered_frame_measures_the_geometric_features(
    name: str, components: list[float], options: RenderOptions
) -> None:
    robot = load_robot(name)
    T = robot.pose(components)
    clock = VirtualClock()
    setup = default_camera_setup(robot)
    cam = SimCamera(
        robot, setup, lambda: (clock.now(), T), clock, SimCameraConfig(mode="both", render=options)
    )
    frame = cam.read(0.0)
    assert frame is not None and frame.image is not None and frame.measurement is not None
    geo = frame.measurement
    assert geo.edges is not None and geo.edge_valid is not None and geo.directions is not None
    cTb = setup.cam_T_base(T)
    seg_cam = robot.leg_segments(T) @ cTb[:3, :3].T + cTb[:3, 3]
    tracker = LegEdgeTracker(setup.model, robot.leg_radius_m)
    img = tracker.track(frame.image, frame.timestamp_s, seg_cam)
    assert img.edges is not None and img.edge_valid is not None and img.directions is not None
    # Compare edges that nothing hides (visible over their whole length), over each edge's own extent.
    vis = true_features(
        setup, robot.leg_radius_m, robot.leg_segments(T), T, cam.plate_outline
    ).visible_fraction[0]
    # A leg with one edge partly hidden has its occluder right beside the other edge, inside the
    # tracker's search band: compare only legs whose two edges are both in the clear.
    clear = geo.edge_valid & (vis == 1.0)
    clear &= clear.all(axis=1, keepdims=True)
    assert clear.sum() >= robot.n_legs  # at least half of the edges are in the clear
    assert (clear & img.edge_valid).sum() == clear.sum(), "the tracker lost an edge that is in plain view"
    limbs = limb_segments(seg_cam[:, 0], seg_cam[:, 1], robot.leg_radius_m)
    worst = 0.0
    for i, j in zip(*np.nonzero(clear)):
        a, b = limbs[i, j]
        px = setup.model.project(np.array([a + 0.15 * (b - a), a + 0.85 * (b - a)]))
        line = setup.model.normal_to_pixel_line(img.edges[i, j])
        worst = max(worst, float(np.abs(px @ line[:2] + line[2]).max()))
    assert worst < 0.3, f"rendered-and-tracked edge {worst:.3f} px from the geometric one"
    both = clear.all(axis=1)
    ang = angle_between_normals(geo.directions[both], img.directions[both])
    # The leg direction (paper 003 eq 8) amplifies edge errors by 1/sinθ = ‖h‖/R (45 to 150 here): the
    # directions must agree as well as edges 0.3 px apart allow, no better.
    assert geo.moments is not None
    amplification = np.linalg.norm(geo.moments[both], axis=1) / robot.leg_radius_m
    bound = 2.0 * (0.3 / setup.model.fx) * amplification
    assert np.all(ang < bound), (ang, bound)
    # The pattern pose: chessboard corners + solvePnP against the geometric camera's cam_T_pattern.
    pat = setup.pattern
    ok, corners = cv2.findChessboardCorners(
        frame.image, (pat.cols, pat.rows), flags=cv2.CALIB_CB_ADAPTIVE_THRESH
    )
    assert ok and geo.cam_T_pattern is not None
    obj = pat.object_points()
    proj = setup.model.project(obj @ geo.cam_T_pattern[:3, :3].T + geo.cam_T_pattern[:3, 3])
    # The refinement window must stay inside one square (the five-bar's squares are ~6 px).
    square_px = float(np.min(np.linalg.norm(np.diff(proj.reshape(pat.rows, pat.cols, 2), axis=1), axis=-1)))
    win = int(np.clip(square_px * 0.3, 2, 5))
    corners = cv2.cornerSubPix(
        frame.image,
        corners,
        (win, win),
        (-1, -1),
        (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4),
    ).reshape(-1, 2)
    if np.linalg.norm(corners[0] - proj[0]) > np.linalg.norm(corners[-1] - proj[0]):
        corners = corners[::-1]
    cerr = np.linalg.norm(corners - proj, axis=1)
    # A leg may cross the board (Par4's forearms end on the nacelle): corners under it are off, the rest agree.
    assert float(np.median(cerr)) < 0.15 and float(np.mean(cerr < 0.3)) >= 0.9, np.round(cerr, 2)
    if name == "gough_stewart":  # the platform large enough for a pose at the default distance
        ok, rvec, tvec = cv2.solvePnP(obj, corners, setup.model.K, setup.model.dist)
        est = np.eye(4)
        est[:3, :3], est[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
        err = se3_log(inverse_pose(geo.cam_T_pattern) @ est)
        assert 1e3 * np.linalg.norm(est[:3, 3] - geo.cam_T_pattern[:3, 3]) < 0.2
        assert 1e3 * np.linalg.norm(err[3:]) < 0.5
