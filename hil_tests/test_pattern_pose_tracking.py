"""Chessboard tracking along a rendered image sequence (vision.pattern_pose.ChessboardTracker and
measure_pattern's sequences): the board is found in a region of interest around its previous corners,
as accurately as by the full-frame detection, in the same corner order, and the full-frame detection
takes over whenever the region does not hold the board."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pytest.importorskip("jointfree.sim_backends.camera_render", reason="the renderer is not built yet")

from jointfree.robots import load_robot
from jointfree.sim_backends.camera_render import Renderer
from jointfree.vision import pattern_pose
from jointfree.vision.camera_setup import default_camera_setup
from jointfree.vision.pattern_pose import (
    Chessboard,
    ChessboardTracker,
    detect_chessboard,
    estimate_pose,
    measure_pattern,
    pattern_from_spec,
)


@pytest.fixture(scope="module")
def sequence() -> tuple[object, Chessboard, list[np.ndarray], list[np.ndarray]]:
    """Hexapod frames along a small motion from home (a few mm and mrad per frame)."""
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    renderer = Renderer(setup, robot.leg_radius_m, seed=0)
    pattern = pattern_from_spec(setup.pattern)
    assert isinstance(pattern, Chessboard)
    rng = np.random.default_rng(0)
    poses, images = [], []
    for k in range(6):
        T = robot.home_T.copy()
        T[:3, 3] += np.array([0.004, -0.003, 0.002]) * k
        T[:3, :3] = Rotation.from_rotvec([0.0, 0.004 * k, 0.006 * k]).as_matrix() @ T[:3, :3]
        poses.append(T)
        images.append(renderer.render(T, robot.leg_segments(T), rng))
    return setup, pattern, poses, images


def test_tracked_corners_match_full_detection(sequence) -> None:  # type: ignore[no-untyped-def]
    setup, pattern, poses, images = sequence
    tracker = ChessboardTracker(pattern.cols, pattern.rows)
    for k, img in enumerate(images):
        full = detect_chessboard(img, pattern.cols, pattern.rows)
        assert full is not None
        got = tracker.detect(img)
        assert got is not None
        # Same corners, same order (measured ≤ 0.1 px: cornerSubPix from another start).
        assert np.max(np.abs(got - full)) < 0.15, k
        pose = estimate_pose(img, setup.model, pattern, tracker=ChessboardTracker(pattern.cols, pattern.rows))
        truth = setup.cam_T_pattern(poses[k])
        assert np.linalg.norm(pose.cam_T_pattern[:3, 3] - truth[:3, 3]) < 1e-3
    assert tracker.roi_hits == len(images) - 1  # every frame after the first from the region


def test_corner_order_is_kept_and_full_detection_takes_over(sequence) -> None:  # type: ignore[no-untyped-def]
    _, pattern, _, images = sequence
    full = detect_chessboard(images[1], pattern.cols, pattern.rows)
    assert full is not None
    tracker = ChessboardTracker(pattern.cols, pattern.rows)
    assert tracker.detect(images[0]) is not None
    # The previous frame listed the board from the other end: that order is kept.
    assert tracker.last is not None
    tracker.last = tracker.last[::-1].copy()
    got = tracker.detect(images[1])
    assert got is not None and np.max(np.abs(got[::-1] - full)) < 0.15
    # Previous corners far from the board: the region misses it, the full frame finds it.
    tracker.last = got - np.array([400.0, 0.0]) if got[:, 0].min() > 450 else got + np.array([400.0, 0.0])
    hits = tracker.roi_hits
    again = tracker.detect(images[1])
    assert again is not None and tracker.roi_hits == hits
    assert np.max(np.abs(again - full)) < 0.15
    # No board at all: None, and the next frame is searched whole.
    assert tracker.detect(np.full_like(images[1], 128)) is None and tracker.last is None


def test_measure_pattern_tracks_along_increasing_timestamps(sequence) -> None:  # type: ignore[no-untyped-def]
    setup, pattern, poses, images = sequence
    pattern_pose._SEQUENCES.clear()
    for k, img in enumerate(images):
        m = measure_pattern(img, setup.model, pattern, 10.0 + k / 30.0)
        assert m.cam_T_pattern is not None
        truth = setup.cam_T_pattern(poses[k])
        assert np.linalg.norm(m.cam_T_pattern[:3, 3] - truth[:3, 3]) < 1e-3
    ((tracker, _),) = pattern_pose._SEQUENCES.values()
    assert tracker.roi_hits == len(images) - 1
    # A timestamp going back starts a new sequence: searched whole.
    assert measure_pattern(images[0], setup.model, pattern, 0.0).cam_T_pattern is not None
    assert tracker.roi_hits == len(images) - 1
