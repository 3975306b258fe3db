"""Intrinsic calibration recovers known intrinsics from synthetic views, the CLI writes a camera file the
camera model reads back, and bad input is a clear error naming what is wrong."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jointfree.errors import CalibrationError, ConfigError
from jointfree.vision import calibrate_cli
from jointfree.vision.calibration import calibrate_images, calibrate_points
from jointfree.vision.camera_model import CameraModel
from jointfree.vision.pattern_pose import Chessboard

TRUE = CameraModel(
    np.array([[700.0, 0.0, 322.0], [0.0, 702.0, 238.0], [0.0, 0.0, 1.0]]),
    np.array([-0.21, 0.09, 0.001, -0.0007, 0.0]),
    640,
    480,
)
BOARD = Chessboard(9, 6, 0.025)


def _views(rng: np.random.Generator, n: int = 12, noise_px: float = 0.1) -> list[np.ndarray]:
    obj = BOARD.object_points()
    views: list[np.ndarray] = []
    while len(views) < n:
        R = Rotation.from_rotvec(rng.normal(0, 0.35, 3)).as_matrix()
        t = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.04, 0.04), rng.uniform(0.3, 0.5)])
        px = TRUE.project(obj @ R.T + t)
        if TRUE.in_image(px, 5).all():
            views.append(px + rng.normal(0, noise_px, px.shape))
    return views


def test_synthetic_calibration_recovers_intrinsics() -> None:
    views = _views(np.random.default_rng(0))
    res = calibrate_points([BOARD.object_points()] * len(views), views, (640, 480))
    assert res.rms_px < 0.15  # the injected 0.1 px noise
    cam = res.camera
    assert abs(cam.fx - 700) < 2 and abs(cam.fy - 702) < 2
    assert abs(cam.cx - 322) < 2 and abs(cam.cy - 238) < 2
    # Distortion: compare its effect, not the coefficients (they trade off), where the views saw it.
    grid = np.concatenate(views)
    xy = TRUE.normalize(grid)
    # (0.7 px measured: a 0.4 px principal-point error trades off against the view poses)
    assert np.max(np.linalg.norm(cam.denormalize(xy) - grid, axis=1)) < 1.0
    assert res.n_views == 12 and len(res.per_view_rms_px) == 12
    assert res.std["fx"] > 0


def test_too_few_views_is_refused() -> None:
    views = _views(np.random.default_rng(1), 2)
    with pytest.raises(CalibrationError, match="at least 3 views"):
        calibrate_points([BOARD.object_points()] * 2, views, (640, 480))


def _render_board(path: Path, rng: np.random.Generator) -> None:
    """A rendered chessboard photo (ideal camera), for the file-based path."""
    obj = BOARD.object_points()
    R = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
    t = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.02, 0.02), rng.uniform(0.35, 0.45)])
    img = np.full((480, 640), 230, np.uint8)
    s = BOARD.square_m
    for i in range(-1, BOARD.rows):
        for j in range(-1, BOARD.cols):
            if (i + j) % 2:
                continue
            x0 = obj[0, 0] + j * s
            y0 = obj[0, 1] + i * s
            quad = np.array([[x0, y0, 0], [x0 + s, y0, 0], [x0 + s, y0 + s, 0], [x0, y0 + s, 0]])
            px = TRUE.project(quad @ R.T + t)
            cv2.fillConvexPoly(img, np.round(px * 16).astype(np.int32), 20, cv2.LINE_AA, shift=4)
    cv2.imwrite(str(path), img)


def test_cli_json_and_out_file_round_trip(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(2)
    for k in range(6):
        _render_board(tmp_path / f"v{k}.png", rng)
    (tmp_path / "blank.png").write_bytes(
        cv2.imencode(".png", np.full((480, 640), 128, np.uint8))[1].tobytes()
    )
    parser = argparse.ArgumentParser()
    calibrate_cli.add_arguments(parser)
    out = tmp_path / "cam.toml"
    args = parser.parse_args(
        [
            str(tmp_path / "*.png"),
            "--pattern",
            "chessboard",
            "--size",
            "9x6",
            "--square",
            "0.025",
            "--out",
            str(out),
            "--json",
        ]
    )
    assert calibrate_cli.run(args) == 0
    data = json.loads(capsys.readouterr().out)
    for key in ("fx", "fy", "cx", "cy", "dist", "rms_px", "per_view_rms_px", "n_views"):
        assert key in data
    assert data["n_views"] == 6 and len(data["per_view_rms_px"]) == 6
    assert [r["view"].endswith("blank.png") for r in data["rejected"]] == [True]
    cam = CameraModel.from_file(str(out))
    assert abs(cam.fx - data["fx"]) < 1e-9 and cam.width == 640
    assert data["rms_px"] < 0.5


def test_cli_rich_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(3)
    for k in range(4):
        _render_board(tmp_path / f"v{k}.png", rng)
    parser = argparse.ArgumentParser()
    calibrate_cli.add_arguments(parser)
    assert calibrate_cli.run(parser.parse_args([str(tmp_path / "*.png"), "--size", "9x6"])) == 0
    assert "RMS" in capsys.readouterr().out


def test_bad_inputs_are_clear_errors(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    calibrate_cli.add_arguments(parser)
    with pytest.raises(ConfigError, match="--size"):
        calibrate_cli.run(parser.parse_args(["x.png", "--size", "nine"]))
    with pytest.raises(CalibrationError, match="no file matches"):
        calibrate_cli.run(parser.parse_args([str(tmp_path / "*.jpg"), "--size", "9x6"]))
    with pytest.raises(CalibrationError, match="could be read"):
        calibrate_images([tmp_path / "missing.png"], BOARD)
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((100, 100), 128, np.uint8))
    with pytest.raises(CalibrationError, match=r"chessboard 9×6 found in 0 of 1 images"):
        calibrate_images([blank], BOARD)
    (tmp_path / "junk.png").write_text("not an image")
    with pytest.raises(CalibrationError, match="could be read"):
        calibrate_images([tmp_path / "junk.png"], BOARD)


def test_cli_is_reachable_from_jointfree_main(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Through the real entry point, when the camera command group (drivers) registers it."""
    from jointfree.cli import build_parser, main

    try:
        build_parser().parse_args(["camera", "calibrate", "x.png", "--size", "9x6"])
    except SystemExit:
        pytest.skip("jointfree.cli.camera does not register `camera calibrate` yet")
    assert main(["camera", "calibrate", str(tmp_path / "nothing*.png"), "--size", "9x6"]) == 2
    assert "no file matches" in capsys.readouterr().err
