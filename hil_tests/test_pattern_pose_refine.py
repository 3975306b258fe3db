"""Chessboard tracking by refinement (vision.pattern_pose.ChessboardTracker, issue 11): along a rendered
sequence the previous corners, moved on by their last motion (scaled to the frame interval), are
refined by cornerSubPix alone — no detection — to the corners the detection in a region of interest
finds, and the same pose; a prediction that is not the board (a grid a square or two off, diagonally
too; corners on the background; no board; corners under an occluder) is refused and the detection
takes over; ``lost`` says when nothing was found or the pose refused the corners; a full-frame
detection takes the print's corner order."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jointfree.errors import TrackingLost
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


def _shifted(g: np.ndarray, di: int, dj: int) -> np.ndarray:
    """The corner grid ``g`` (rows, cols, 2) moved by ``di`` squares down its columns and ``dj`` along
    its rows (|di|, |dj| ≤ 2): the grid linearly extrapolated by two corners on each side, then the
    window ``di``, ``dj`` off — most of the moved corners sit on real saddles of the board."""
    e = g
    for _ in range(2):
        e = np.concatenate([2 * e[:1] - e[1:2], e, 2 * e[-1:] - e[-2:-1]], axis=0)
        e = np.concatenate([2 * e[:, :1] - e[:, 1:2], e, 2 * e[:, -1:] - e[:, -2:-1]], axis=1)
    rows, cols = g.shape[:2]
    return e[2 + di : 2 + di + rows, 2 + dj : 2 + dj + cols]


@pytest.mark.parametrize("shift", [(0, 1), (1, 0), (1, 1), (1, -1), (-1, -1), (0, 2), (2, 0)])
def test_a_grid_one_square_off_is_refused(sequence, shift: tuple[int, int]) -> None:  # type: ignore[no-untyped-def]
    """The previous corners a whole number of squares off (down the columns, along the rows): most of
    them sit on real saddles, so cornerSubPix barely moves them. One square along a row or a column
    flips the squares' phase; diagonally or two squares keep it, but one side of the ring of printed
    squares outside the corner grid then lies on the white margin (measured before the ring check:
    (1, ±1) accepted with a 20 mm pose error at 0.13 px RMS, (0, 2) with 29 mm). Refused, and the
    detection finds the board where it is."""
    _, pattern, _, images = sequence
    full = detect_chessboard(images[0], pattern.cols, pattern.rows)
    assert full is not None
    tracker = ChessboardTracker(pattern.cols, pattern.rows)
    assert tracker.detect(images[0]) is not None
    g = tracker.last.reshape(pattern.rows, pattern.cols, 2)  # type: ignore[union-attr]
    moved = _shifted(g, *shift).reshape(-1, 2)
    # (Before the ring check, (1, 1), (−1, −1) and (0, 2) built this way were accepted here.)
    assert tracker._refine_prediction(images[0], moved) is None
    tracker.last = moved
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


def test_a_refused_pose_resets_the_tracker(sequence, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    """Corners found but no pose from them (solve_pose raises TrackingLost: outliers, the board behind
    the camera): the tracker forgets them and says lost, so the next frame is searched whole instead
    of refined from corners the pose refused."""
    setup, pattern, _, images = sequence
    tracker = ChessboardTracker(pattern.cols, pattern.rows)
    estimate_pose(images[0], setup.model, pattern, tracker=tracker)
    assert tracker.last is not None and not tracker.lost

    def refuse(*args: object, **kwargs: object) -> None:
        raise TrackingLost("pattern pose: the solution puts the pattern behind the camera")

    monkeypatch.setattr(pattern_pose, "solve_pose", refuse)
    with pytest.raises(TrackingLost):
        estimate_pose(images[1], setup.model, pattern, tracker=tracker)
    assert tracker.refine_hits == 1  # the corners were found (refined) ...
    assert tracker.lost and tracker.last is None  # ... and dropped with the pose
    monkeypatch.undo()
    hits = (tracker.refine_hits, tracker.roi_hits)
    pose = estimate_pose(images[2], setup.model, pattern, tracker=tracker)
    assert (tracker.refine_hits, tracker.roi_hits) == hits and not tracker.lost  # searched whole
    assert pose.n_points == pattern.cols * pattern.rows
    # measure_pattern's sequence: the same, the measurement says lost.
    pattern_pose._SEQUENCES.clear()
    assert measure_pattern(images[0], setup.model, pattern, 1.0).cam_T_pattern is not None
    monkeypatch.setattr(pattern_pose, "solve_pose", refuse)
    m = measure_pattern(images[1], setup.model, pattern, 1.0 + 1 / 30)
    assert m.cam_T_pattern is None and m.quality.get("pattern_lost") == 1.0
    ((seq_tracker, _),) = pattern_pose._SEQUENCES.values()
    assert seq_tracker.lost and seq_tracker.last is None


@pytest.mark.parametrize("width", [1.2, 0.5])
@pytest.mark.parametrize("level", [90.0, 20.0, 235.0])
def test_corners_under_an_occluder_are_not_refined(sequence, width: float, level: float) -> None:  # type: ignore[no-untyped-def]
    """A bar (a leg over the plate, grey, black or white, 1.2 or 0.5 squares wide) over one column of
    corners: those corners have no saddle, cornerSubPix keeps the prediction or is pulled by the bar's
    edges (measured before the per-corner check: accepted with corners 3 px off). Refused; whatever
    the detection then finds (here, measured: nothing) is its own."""
    _, pattern, _, images = sequence
    tracker = ChessboardTracker(pattern.cols, pattern.rows)
    base = tracker.detect(images[0])
    assert base is not None
    g = base.reshape(pattern.rows, pattern.cols, 2)
    spacing = float(np.linalg.norm(g[0, 1] - g[0, 0]))
    x = g[:, 3, 0].mean()
    occluded = images[0].copy()
    half = 0.5 * width * spacing
    occluded[:, round(x - half) : round(x + half) + 1] = level
    for offset_px in (0.4, 1.0):
        prediction = base + np.array([offset_px, 0.0])
        # The same prediction on the clear image is refined (the check refuses the bar, not the offset).
        assert tracker._refine_prediction(images[0], prediction) is not None
        assert tracker._refine_prediction(occluded, prediction) is None


def test_the_prediction_follows_the_frame_interval(sequence) -> None:  # type: ignore[no-untyped-def]
    """A board moving 5 px a frame (0.4 of a square: beyond the refinement's step bound when not
    predicted), a frame dropped: the constant-velocity prediction scaled by Δt/Δt_prev lands on the
    board and is refined; without timestamps the unscaled one misses it (the region of interest
    finds it)."""
    _, pattern, _, images = sequence
    shifts_px = [0, 5, 10, 20]  # frame 3 (15 px) dropped
    times_s = [0.0, 1 / 30, 2 / 30, 4 / 30]
    frames = [np.roll(images[0], s, axis=1) for s in shifts_px]
    base = detect_chessboard(images[0], pattern.cols, pattern.rows)
    assert base is not None
    for timed in (True, False):
        tracker = ChessboardTracker(pattern.cols, pattern.rows)
        for img, s, t in zip(frames, shifts_px, times_s):
            got = tracker.detect(img, t if timed else None)
            assert got is not None and np.max(np.abs(got - base - np.array([s, 0.0]))) < 0.15
        # frame 1: no motion yet, from the region; frame 2 refined; frame 4 refined only when scaled.
        assert tracker.roi_hits == 3
        assert tracker.refine_hits == (2 if timed else 1)


def test_no_motion_is_kept_across_a_full_frame_detection(sequence) -> None:  # type: ignore[no-untyped-def]
    """The previous corners far from the board: the whole image finds it — that jump is not a motion
    to extrapolate, and the next (same) frame is refined from the corners found."""
    _, pattern, _, images = sequence
    tracker = ChessboardTracker(pattern.cols, pattern.rows)
    assert tracker.detect(images[0], 0.0) is not None
    far = tracker.last + np.array([300.0, 0.0])  # type: ignore[operator]
    tracker.last = far
    assert tracker.detect(images[0], 1 / 30) is not None and tracker.roi_hits == 0
    assert tracker.detect(images[0], 2 / 30) is not None
    assert tracker.refine_hits == 1


def test_a_full_frame_detection_takes_the_prints_order(sequence, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    """An 8×5 board (cols + rows odd): the reversed corner list has the other phase, so the print's
    phase (first square black) fixes the order of a detection listed from the other end."""
    _, pattern, _, images = sequence
    assert (pattern.cols + pattern.rows) % 2 == 1
    full = detect_chessboard(images[0], pattern.cols, pattern.rows)
    assert full is not None
    monkeypatch.setattr(pattern_pose, "detect_chessboard", lambda *a, **k: full[::-1].copy())
    tracker = ChessboardTracker(pattern.cols, pattern.rows)
    got = tracker.detect(images[0])
    assert got is not None and np.max(np.abs(got - full)) < 1e-9
    # Unknown print: the detector's order is kept (no previous corners to follow).
    unknown = ChessboardTracker(pattern.cols, pattern.rows, first_square_black=None)
    got = unknown.detect(images[0])
    assert got is not None and np.max(np.abs(got - full[::-1])) < 1e-9


def test_refinement_stop_leaves_the_corners_within_a_thousandth_of_a_pixel(  # type: ignore[no-untyped-def]
    sequence, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The tracker's cornerSubPix stops at a step under _TRACK_SUBPIX_EPS_PX (1e-3 px, issue 11: ≈ 2
    # fewer iterations); the same refinement run to a detection's 1e-4 px finds corners at most a
    # couple of thousandths of a pixel away (cornerSubPix converges geometrically) — ≪ the corners'
    # noise (the reprojection RMS, ≈ 0.03 px) — and the same pose to a few µm.
    setup, pattern, _, images = sequence
    assert pattern_pose._TRACK_SUBPIX_EPS_PX == 1e-3
    runs = {}
    for eps in (1e-3, 1e-4):
        monkeypatch.setattr(pattern_pose, "_TRACK_SUBPIX_EPS_PX", eps)
        tracker = ChessboardTracker(pattern.cols, pattern.rows)
        runs[eps] = [estimate_pose(img, setup.model, pattern, tracker=tracker) for img in images]
        assert tracker.refine_hits == len(images) - 1
    rms = np.mean([p.reprojection_error_px for p in runs[1e-4]])
    moved = 0.0
    for loose, tight in zip(runs[1e-3], runs[1e-4]):
        d = float(np.max(np.abs(loose.image_points - tight.image_points)))
        moved = max(moved, d)
        assert d < 3e-3
        assert np.linalg.norm(loose.cam_T_pattern[:3, 3] - tight.cam_T_pattern[:3, 3]) < 2e-5
    assert 0.0 < moved < 0.1 * rms  # (0: the stop would not have been exercised)
