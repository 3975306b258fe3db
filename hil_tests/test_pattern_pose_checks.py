"""The chessboard refinement's checks compiled (vision.pattern_pose._board_checks_jit, issue 11)
decide as the numpy methods they replaced (``ChessboardTracker._reference_checks``): the same phase
and fraction of alternating squares, bit for bit, and the same ring-and-corners verdict — on the
board's corners, on grids shifted by a fraction of a square and by whole squares (the refusals),
perturbed corner by corner, half off the image, on a flat image and on a board under a card."""

from __future__ import annotations

import numpy as np
import pytest

from jointfree.robots import load_robot
from jointfree.sim_backends.camera_render import Renderer
from jointfree.vision.camera_setup import default_camera_setup
from jointfree.vision.pattern_pose import Chessboard, ChessboardTracker, detect_chessboard, pattern_from_spec


@pytest.fixture(scope="module")
def boards() -> list[tuple[np.ndarray, np.ndarray, Chessboard]]:
    """(image, detected corners, pattern) of hexapod and Par4 frames, one with a card over a leg."""
    out = []
    for name in ("gough_stewart", "par4"):
        robot = load_robot(name)
        setup = default_camera_setup(robot)
        pattern = pattern_from_spec(setup.pattern)
        assert isinstance(pattern, Chessboard)
        renderer = Renderer(setup, robot.leg_radius_m, seed=2)
        rng = np.random.default_rng(3)
        for k, T in enumerate([robot.home_T, *robot.sample_poses(np.random.default_rng(4), 3)]):
            img = renderer.render(T, robot.leg_segments(T), rng, occluded_legs={0: 0.8} if k == 1 else None)
            pts = detect_chessboard(img, pattern.cols, pattern.rows)
            if pts is not None:
                out.append((img, pts, pattern))
    assert len(out) >= 5
    return out


def _candidates(pts: np.ndarray, cols: int, rows: int, rng: np.random.Generator) -> list[np.ndarray]:
    g = pts.reshape(rows, cols, 2)
    along = float(np.median(np.linalg.norm(np.diff(g, axis=1), axis=2)))
    step_x = np.median(np.diff(g, axis=1).reshape(-1, 2), axis=0)
    step_y = np.median(np.diff(g, axis=0).reshape(-1, 2), axis=0)
    out = [pts, pts[::-1].copy()]
    for sx, sy in [(1, 0), (0, 1), (1, 1), (2, 0), (-1, 0), (0.5, 0.0), (0.25, 0.25)]:
        out.append(pts + sx * step_x + sy * step_y)
    for _ in range(12):
        out.append(pts + rng.normal(0.0, 0.05 * along, pts.shape))
    out.append(pts + np.array([-2000.0, 0.0]))  # off the image
    bad = pts.copy()
    bad[3] = np.nan
    out.append(bad)
    return out


def test_compiled_checks_decide_as_the_numpy_ones(boards) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(0)
    compared = refused = accepted = 0
    for img, pts, pattern in boards:
        compiled = ChessboardTracker(pattern.cols, pattern.rows)
        reference = ChessboardTracker(pattern.cols, pattern.rows)
        reference._reference_checks = True
        flat = np.full_like(img, 90)
        for image in (img, flat):
            for cand in _candidates(pts, pattern.cols, pattern.rows, rng):
                got = compiled._squares(image, cand)
                want = reference._squares(image, cand)
                assert got == want  # phase and fraction, bit for bit
                for phase in (1.0, -1.0):
                    if not np.all(np.isfinite(cand)):
                        continue  # the ring check is reached only with finite, refined corners
                    a = compiled._ring_and_corners_agree(image, cand, phase)
                    b = reference._ring_and_corners_agree(image, cand, phase)
                    assert a == b
                    compared += 1
                    accepted += int(a)
                    refused += int(not a)
    assert compared > 300 and accepted >= 5 and refused >= 100
