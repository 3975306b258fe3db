"""Chessboard tracking by refinement (vision.pattern_pose.ChessboardTracker, issue 11): along a rendered
sequence the previous corners, moved on by their last motion, are refined by cornerSubPix alone — no
detection — to the corners the detection in a region of interest finds, and the same pose; a
prediction that is not the board (a grid one square off, corners on the background, no board) is
refused and the detection takes over; ``lost`` says when nothing was found."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jointfree.robots import load_robot
from jointfree.sim_backends.camera_render import Renderer
from jointfree.vision.camera_setup import default_camera_setup
from jointfree.vision.pattern_pose import (
    Chessboard,
    ChessboardTracker,
    detect_chessboard,
    estimate_pose,
    pattern_from_spec,
)


@pytest.fixture(scope="module")
def sequence() -> tuple[object, Chessboard, list[np.ndarray], list[np.ndarray]]:
    """Hexapod frames along a smooth motion from home (a few mm and mrad per frame, accelerating)."""
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    renderer = Renderer(setup, robot.leg_radius_m, seed=1)
    pattern = pattern_from_spec(setup.pattern)
    assert isinstance(pattern, Chessboard)
    rng = np.random.default_rng(1)
    poses, images = [], []
    for k in range(10):
        s = 0.1 * k * k  # accelerating: the constant-velocity prediction is not exact
        T = robot.home_T.copy()
        T[:3, 3] += np.array([0.003, -0.002, 0.0015]) * s
        T[:3, :3] = Rotation.from_rotvec([0.0, 0.003 * s, -0.004 * s]).as_matrix() @ T[:3, :3]
        poses.append(T)
        images.append(renderer.render(T, robot.leg_segments(T), rng))
    return setup, pattern, poses, images


def test_refinement_finds_the_detected_corners_and_pose(sequence) -> None:  # type: ignore[no-untyped-def]
    setup, pattern, poses, images = sequence
    refining = ChessboardTracker(pattern.cols, pattern.rows)
    detecting = ChessboardTracker(pattern.cols, pattern.rows, refine=False)
    for k, img in enumerate(images):
        got = estimate_pose(img, setup.model, pattern, tracker=refining)
        want = estimate_pose(img, setup.model, pattern, tracker=detecting)
        assert refining.lost is False
        # cornerSubPix from another start: the same saddles (measured ≤ 0.01 px).
        assert np.max(np.abs(got.image_points - want.image_points)) < 0.05, k
        truth = setup.cam_T_pattern(poses[k])
        assert np.linalg.norm(got.cam_T_pattern[:3, 3] - truth[:3, 3]) < 1e-3
        assert np.linalg.norm(got.cam_T_pattern[:3, 3] - want.cam_T_pattern[:3, 3]) < 5e-5
        assert abs(got.reprojection_error_px - want.reprojection_error_px) < 0.02
    assert refining.refine_hits == len(images) - 1  # every frame after the first without a detection
    assert refining.roi_hits == detecting.roi_hits == len(images) - 1
    assert detecting.refine_hits == 0


@pytest.mark.parametrize("axis", [1, 0])
def test_a_grid_one_square_off_is_refused(sequence, axis: int) -> None:  # type: ignore[no-untyped-def]
    """The previous corners one square off along a row (axis 1) or a column (axis 0): most of them sit
    on real saddles, so cornerSubPix barely moves them — the squares' phase gives them away, and the
    detection finds the board where it is."""
    _, pattern, _, images = sequence
    full = detect_chessboard(images[0], pattern.cols, pattern.rows)
    assert full is not None
    tracker = ChessboardTracker(pattern.cols, pattern.rows)
    assert tracker.detect(images[0]) is not None
    g = tracker.last.reshape(pattern.rows, pattern.cols, 2)  # type: ignore[union-attr]
    step = np.diff(g, axis=axis).take([-1], axis=axis)
    tracker.last = np.concatenate(
        [g.take(range(1, g.shape[axis]), axis=axis), g.take([-1], axis=axis) + step], axis=axis
    ).reshape(-1, 2)
    got = tracker.detect(images[0])
    assert tracker.refine_hits == 0
    assert got is not None and np.max(np.abs(got - full)) < 0.15


def test_corners_off_the_board_or_no_board_are_refused(sequence) -> None:  # type: ignore[no-untyped-def]
    _, pattern, _, images = sequence
    full = detect_chessboard(images[1], pattern.cols, pattern.rows)
    assert full is not None
    tracker = ChessboardTracker(pattern.cols, pattern.rows)
    assert tracker.detect(images[0]) is not None and not tracker.lost
    # The previous corners on the background, far from the board.
    last = tracker.last
    assert last is not None
    tracker.last = last - np.array([350.0, 0.0]) if last[:, 0].min() > 400 else last + np.array([350.0, 0.0])
    got = tracker.detect(images[1])
    assert tracker.refine_hits == 0
    assert got is not None and np.max(np.abs(got - full)) < 0.15
    # No board at all: lost, and the next frame is searched whole.
    assert tracker.detect(np.full_like(images[1], 128)) is None
    assert tracker.lost and tracker.last is None
    assert tracker.detect(images[2]) is not None and not tracker.lost
