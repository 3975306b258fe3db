"""Calibration on real images: OpenCV's 13 chessboard views (RMS < 0.5 px, intrinsics stable when any one
view is left out) and ViSP's 4 views of a 6×6 dot grid (circle-grid calibration succeeds on all 4)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from jointfree.vision.calibration import calibrate_images, calibrate_points, detect_views, leave_one_out
from jointfree.vision.pattern_pose import Chessboard, CircleGrid

REAL = Path(__file__).resolve().parents[1].parent / "shared/data/real"
CHESS = REAL / "opencv_chessboard"
DOTS = REAL / "visp/dot_grid"


@pytest.mark.skipif(not CHESS.is_dir(), reason=f"real data not present: {CHESS}")
def test_opencv_chessboard_calibration_and_leave_one_out_stability() -> None:
    files = sorted(CHESS.glob("left*.jpg"))
    assert len(files) == 13
    board = Chessboard(9, 6, 0.025)
    found, names, rejected, size = detect_views(files, board)
    assert not rejected, rejected  # the board is found in every view
    full = calibrate_points([board.object_points()] * len(found), found, size, views=names)
    assert full.rms_px < 0.5, full.rms_px  # measured 0.409 px
    assert full.n_views == 13
    # Principal point near the image centre, square pixels.
    assert abs(full.camera.cx - 320) < 40 and abs(full.camera.cy - 240) < 30
    assert abs(full.camera.fx / full.camera.fy - 1.0) < 0.01
    loo = leave_one_out(found, board.object_points(), size, names, full)
    # Measured: |Δfx|, |Δfy| ≤ 1.95 px (0.36 %), |Δcx| ≤ 0.95 px, |Δcy| ≤ 1.82 px; each within ~2σ of
    # OpenCV's own standard deviation estimate (≈ 1 px).
    for key in ("fx", "fy", "cx", "cy"):
        assert loo.max_delta[key] < 3.0, (key, loo.max_delta[key], loo.worst_view)
        assert loo.max_delta[key] < 3.0 * full.std[key] + 0.5
    assert max(loo.rms_px) < 0.5


@pytest.mark.skipif(not DOTS.is_dir(), reason=f"real data not present: {DOTS}")
def test_visp_dot_grid_circle_calibration_uses_all_four_views() -> None:
    files = sorted(DOTS.glob("*.pgm"))
    assert len(files) == 4
    # The printed spacing is not certain (README); intrinsics do not depend on it.
    res = calibrate_images(files, CircleGrid(6, 6, 0.03, asymmetric=False))
    assert res.n_views == 4 and not res.rejected
    assert res.rms_px < 0.5, res.rms_px  # measured 0.335 px
    cam = res.camera
    assert 400 < cam.fx < 800 and abs(cam.fx / cam.fy - 1.0) < 0.03
    assert np.all(np.isfinite(cam.dist))
