"""Edges the model predicts hidden are out of sight, not lost: the full-frame re-acquisition (LSD) is
not run for them, while an edge that should be visible and is not found still gets it.

On the simulator's rendered hexapod frames (1024×768): a card (not in the model) hides a leg wholly.
Told nothing, the tracker searches the leg again with LSD (and reports it lost, never wrong); told
that the leg is hidden (its sites masked, as the platform plate is by the loop), it runs no LSD at
all. The loop's own vision (``RenderedLegVision``) on a move where the plate hides a back leg runs no
LSD after the first frame either.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("jointfree.sim_backends.camera_render", reason="the renderer is not built yet")

from jointfree.control.runner import RenderedLegVision
from jointfree.drivers.camera import Frame
from jointfree.robots import load_robot
from jointfree.sim_backends.camera_render import Renderer
from jointfree.vision.camera_setup import default_camera_setup
from jointfree.vision.edge_tracker import EdgeTrackerParams, LegEdgeTracker, measurable_edges


def test_measurable_edges_needs_enough_visible_sites_spanning_the_edge() -> None:
    p = EdgeTrackerParams()  # min_inliers 8, min_extent_ratio 0.4, 32 sites
    K = p.sites_per_edge
    mask = np.zeros((4, K), bool)
    mask[0] = True  # wholly visible
    mask[1, :6] = True  # too few sites
    mask[2, :10] = True  # enough sites, but a short piece of the edge (span 9/31 < 0.4)
    mask[3, ::3] = True  # sparse, but spread over the whole edge
    assert measurable_edges(mask, p).tolist() == [True, False, False, True]
    # Judged like track's extent check, against the sites inside the image: an edge whose last 16
    # sites are off the frame (and masked too) spans 11/15 of what track can see, not 11/31; sites
    # the mask leaves visible off the frame do not count.
    inside = np.zeros((2, K), bool)
    inside[:, :16] = True
    part = np.zeros((2, K), bool)
    part[0, :12] = True
    part[1, 11:] = True  # 5 sites in the image, 16 off it
    assert measurable_edges(part, p).tolist() == [False, True]
    assert measurable_edges(part, p, inside).tolist() == [True, False]


def _card_polygon(P0: np.ndarray, P1: np.ndarray, radius_m: float, fraction: float) -> np.ndarray:
    """(4, 3) the card the renderer puts in front of the leg P0→P1 (camera frame) for
    ``occluded_legs={leg: fraction}``: at 80 % of the leg's distance, three leg widths wide."""
    a = 0.8 * (P0 + (0.5 - fraction / 2) * (P1 - P0))
    b = 0.8 * (P0 + (0.5 + fraction / 2) * (P1 - P0))
    side = np.cross(b - a, (a + b) / 2)
    side *= 3.0 * 0.8 * radius_m / np.linalg.norm(side)
    return np.array([a - side, b - side, b + side, a + side])


def test_no_lsd_for_an_edge_the_model_predicts_hidden() -> None:
    """A card hides the nearest leg wholly. Not told, the tracker searches the leg with LSD (once per
    ``reacquire_every`` frames) and reports it lost; told (the card as an occluder), it runs no LSD."""
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    cam = setup.model
    T = robot.home_T
    seg = robot.leg_segments(T)
    cam_T_base = setup.cam_T_base(T)
    seg_cam = seg @ cam_T_base[:3, :3].T + cam_T_base[:3, 3]
    leg = int(np.argmin(seg_cam[:, :, 2].mean(axis=1)))  # the nearest leg: nothing else hides it
    renderer = Renderer(setup, robot.leg_radius_m, seed=0)
    img = renderer.render(T, seg, np.random.default_rng(4), occluded_legs={leg: 1.1})
    card = _card_polygon(seg_cam[leg, 0], seg_cam[leg, 1], robot.leg_radius_m, 1.1)
    # The platform plate hides a back leg: the model knows it, as the loop's vision does.
    cam_T_pattern = setup.cam_T_pattern(T)
    plate = np.column_stack([renderer.plate_outline, np.zeros(len(renderer.plate_outline))])
    plate_cam = plate @ cam_T_pattern[:3, :3].T + cam_T_pattern[:3, 3]

    for occluders, lsd_runs in (([plate_cam], 2), ([plate_cam, card], 0)):
        tracker = LegEdgeTracker(cam, robot.leg_radius_m, reacquire_every=10)
        for k in range(12):
            m = tracker.track(img, k / 30.0, seg_cam if k == 0 else None, occluders_cam=occluders)
            assert m.edge_valid is not None
            assert not m.edge_valid[leg].any()  # lost, never the card's straight border instead
            assert int(m.edge_valid.sum()) >= 8
        assert tracker.tracker.lsd_runs == lsd_runs  # not told: frames 0 and 10; told: never


def test_loop_vision_runs_no_lsd_for_legs_behind_the_plate() -> None:
    """A short move of the hexapod in which the plate hides (most of) a back leg: after the first
    frame, whatever the loop's vision cannot see it predicts hidden and does not re-acquire."""
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    renderer = Renderer(setup, robot.leg_radius_m, seed=0)
    start = robot.components(robot.home_T)
    goal = start + np.array([0.01, -0.01, 0.005, 0.01, -0.01, 0.02])
    poses = [robot.pose(start + a * (goal - start)) for a in np.linspace(0.0, 1.0, 8)]
    vision = RenderedLegVision(robot, setup, [], poses[0])
    rng = np.random.default_rng(2)
    lsd_after_first = 0
    for k, T in enumerate(poses):
        img = renderer.render(T, robot.leg_segments(T), rng)
        before = vision.tracker.lsd_runs
        vision.T_guess = T  # the pose estimate a converged law would give
        m = vision(Frame(seq=k, timestamp_s=k / 30.0, image=img))
        assert m.edge_valid is not None
        if k:
            lsd_after_first += vision.tracker.lsd_runs - before
        # Some edges are out of sight behind the plate; the others are tracked.
        assert 8 <= int(m.edge_valid.sum()) < 12
    assert lsd_after_first == 0
