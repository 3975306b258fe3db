"""Pattern pose on rendered images with known truth (chessboard, AprilTag), the frame conventions of
paper 000 eqs 16–17, and clear behaviour when the pattern is absent."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jointfree.errors import CameraError, TrackingLost
from jointfree.vision.camera_model import CameraModel
from jointfree.vision.pattern_pose import (
    AprilTags,
    Chessboard,
    base_T_platform_from_pattern,
    estimate_pose,
    measure_pattern,
    pattern_from_spec,
    sensor_pose,
    solve_pose,
)

CAM = CameraModel.default(1024, 768, 60.0)


def _pose(rotvec: list[float] | np.ndarray, t: list[float] | np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def _warp_texture(texture: np.ndarray, plane_size_m: float, cam_T_plane: np.ndarray) -> np.ndarray:
    """Image of a square texture spanning [−s/2, s/2]² of a plane (pattern frame, x right, y down),
    by the exact homography of the pinhole camera, supersampled 4× for anti-aliasing."""
    n = texture.shape[0]
    s = plane_size_m
    # Texture pixel centre i (OpenCV: centres at integers) ↔ plane coordinate −s/2 + (i + 0.5)·s/n.
    A = np.array([[s / n, 0, -s / 2 + 0.5 * s / n], [0, s / n, -s / 2 + 0.5 * s / n], [0, 0, 1]])
    R, t = cam_T_plane[:3, :3], cam_T_plane[:3, 3]
    H_plane = CAM.K @ np.column_stack([R[:, 0], R[:, 1], t])
    # Image pixel u ↔ supersampled pixel b = up·(u + 0.5) − 0.5 (INTER_AREA averages up×up blocks back).
    up = 4
    S = np.array([[up, 0, 0.5 * up - 0.5], [0, up, 0.5 * up - 0.5], [0, 0, 1.0]])
    H = S @ H_plane @ A
    big = cv2.warpPerspective(
        texture, H, (CAM.width * up, CAM.height * up), flags=cv2.INTER_LINEAR, borderValue=200
    )
    return cv2.resize(big, (CAM.width, CAM.height), interpolation=cv2.INTER_AREA)


def _chessboard_texture(board: Chessboard, px_per_square: int = 40) -> tuple[np.ndarray, float]:
    """Texture with one white square of margin around the (cols+1)×(rows+1) squares."""
    nx, ny = board.cols + 1, board.rows + 1
    size = max(nx, ny) + 2
    tex = np.full((size * px_per_square, size * px_per_square), 230, np.uint8)
    ox = (size - nx) / 2.0
    oy = (size - ny) / 2.0
    for i in range(ny):
        for j in range(nx):
            if (i + j) % 2 == 0:
                y0, x0 = round((oy + i) * px_per_square), round((ox + j) * px_per_square)
                tex[y0 : y0 + px_per_square, x0 : x0 + px_per_square] = 25
    return tex, size * board.square_m


def test_chessboard_pose_matches_truth() -> None:
    board = Chessboard(8, 5, 0.03)
    tex, size_m = _chessboard_texture(board)
    truth = _pose([0.35, -0.25, 0.1], [0.03, -0.02, 0.7])
    img = _warp_texture(tex, size_m, truth)
    rng = np.random.default_rng(0)
    img = np.clip(img + rng.normal(0, 1.0, img.shape), 0, 255).astype(np.uint8)
    pose = estimate_pose(img, CAM, board)
    assert pose.n_points == 40
    assert pose.reprojection_error_px < 0.1  # measured 0.04 px
    err_t = np.linalg.norm(pose.cam_T_pattern[:3, 3] - truth[:3, 3])
    err_r = Rotation.from_matrix(pose.cam_T_pattern[:3, :3].T @ truth[:3, :3]).magnitude()
    assert err_t < 0.5e-3, f"{err_t * 1e3:.2f} mm"  # measured 0.09 mm
    assert err_r < 2e-3, f"{err_r * 1e3:.2f} mrad"  # measured 0.5 mrad
    assert pose.covariance is not None and pose.position_std_m is not None
    assert np.all(pose.position_std_m < 1e-3)
    m = pose.to_measurement(1.5)
    assert m.timestamp_s == 1.5 and m.reprojection_error_px == pose.reprojection_error_px
    assert m.cam_T_pattern is not None and m.is_finite()


def test_apriltag_pose_matches_truth() -> None:
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    cells, px_cell = 8, 40
    marker = cv2.aruco.generateImageMarker(dictionary, 7, cells * px_cell)
    tex = np.full(((cells + 4) * px_cell,) * 2, 255, np.uint8)
    tex[2 * px_cell : (cells + 2) * px_cell, 2 * px_cell : (cells + 2) * px_cell] = marker
    tag_size = 0.08
    truth = _pose([-0.3, 0.4, 0.2], [-0.05, 0.03, 0.6])
    img = _warp_texture(tex, tag_size * (cells + 4) / cells, truth)
    for pattern in (AprilTags(tag_size), AprilTags(tag_size, layout={7: np.eye(4)})):
        pose = estimate_pose(img, CAM, pattern)
        assert pose.ids == [7]
        err_t = np.linalg.norm(pose.cam_T_pattern[:3, 3] - truth[:3, 3])
        err_r = Rotation.from_matrix(pose.cam_T_pattern[:3, :3].T @ truth[:3, :3]).magnitude()
        assert err_t < 1.5e-3 and err_r < 5e-3, (err_t, err_r)  # measured 0.43 mm, 0.25 mrad
        assert pose.reprojection_error_px < 0.5


def test_absent_pattern_is_lost_never_guessed() -> None:
    blank = np.full((768, 1024), 128, np.uint8)
    with pytest.raises(TrackingLost, match="chessboard 8×5 not found"):
        estimate_pose(blank, CAM, Chessboard(8, 5, 0.03))
    with pytest.raises(TrackingLost, match="no AprilTag"):
        estimate_pose(blank, CAM, AprilTags(0.05))
    m = measure_pattern(blank, CAM, Chessboard(8, 5, 0.03), 2.0)
    assert m.cam_T_pattern is None and m.quality["pattern_lost"] == 1.0
    with pytest.raises(CameraError, match="image is 10×10"):
        estimate_pose(np.zeros((10, 10), np.uint8), CAM, Chessboard(8, 5, 0.03))
    with pytest.raises(TrackingLost, match="at least 4"):
        solve_pose(CAM, np.zeros((3, 3)), np.zeros((3, 2)))


def test_frame_conventions_eqs_16_17() -> None:
    rng = np.random.default_rng(1)
    base_T_platform = _pose(rng.normal(0, 0.2, 3), rng.normal(0, 0.1, 3))
    # Eye-to-hand: camera fixed in the base, pattern on the platform.
    base_T_cam = _pose([2.5, 0.1, -0.2], [0.4, -0.5, 1.2])
    platform_T_pattern = _pose([np.pi, 0, 0], [0, 0, 0.01])
    cam_T_pattern = np.linalg.inv(base_T_cam) @ base_T_platform @ platform_T_pattern
    np.testing.assert_allclose(sensor_pose(cam_T_pattern, "eye_to_hand"), cam_T_pattern)  # eq 16
    got = base_T_platform_from_pattern(
        cam_T_pattern, "eye_to_hand", base_T_cam=base_T_cam, platform_T_pattern=platform_T_pattern
    )
    np.testing.assert_allclose(got, base_T_platform, atol=1e-12)
    # Eye-in-hand: camera on the platform, pattern on the base.
    platform_T_cam = _pose([0.1, 0.2, 0.3], [0.0, 0.05, 0.1])
    base_T_pattern = _pose([0.0, 0.0, 0.5], [0.1, 0.1, 0.0])
    cam_T_pattern = np.linalg.inv(base_T_platform @ platform_T_cam) @ base_T_pattern
    np.testing.assert_allclose(
        sensor_pose(cam_T_pattern, "eye_in_hand"), np.linalg.inv(cam_T_pattern), atol=1e-12
    )  # eq 17
    got = base_T_platform_from_pattern(
        cam_T_pattern, "eye_in_hand", platform_T_cam=platform_T_cam, base_T_pattern=base_T_pattern
    )
    np.testing.assert_allclose(got, base_T_platform, atol=1e-12)
    with pytest.raises(ValueError, match="mount"):
        sensor_pose(cam_T_pattern, "on_the_ceiling")


def test_pattern_spec_of_the_camera_setup_is_understood() -> None:
    from jointfree.vision.camera_setup import PatternSpec

    spec = PatternSpec(kind="chessboard", cols=8, rows=5, square_m=0.012)
    pattern = pattern_from_spec(spec)
    assert isinstance(pattern, Chessboard)
    np.testing.assert_allclose(pattern.object_points(), spec.object_points())
    tag = pattern_from_spec(PatternSpec(kind="apriltag", tag_id=3, tag_size_m=0.05))
    assert isinstance(tag, AprilTags)
    np.testing.assert_allclose(
        tag.tag_object_points(), PatternSpec(kind="apriltag", tag_size_m=0.05).object_points()
    )
    with pytest.raises(CameraError):
        pattern_from_spec(PatternSpec(kind="none"))
