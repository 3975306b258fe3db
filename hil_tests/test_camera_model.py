"""CameraModel agrees with OpenCV (projectPoints / undistortPoints), converts lines between the pixel
and camera frames as paper 003 eq 5 says, and round-trips through its TOML config."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from jointfree.config import Section, load_toml
from jointfree.errors import ConfigError
from jointfree.vision.camera_model import CameraModel, line_border_points

DIST = np.array([-0.25, 0.08, 0.0012, -0.0008, -0.01])


def _cam(dist: np.ndarray = DIST) -> CameraModel:
    K = np.array([[810.0, 0.0, 515.3], [0.0, 805.0, 381.7], [0.0, 0.0, 1.0]])
    return CameraModel(K, dist, 1024, 768)


def _points(rng: np.random.Generator, k: int = 200) -> np.ndarray:
    z = rng.uniform(0.5, 3.0, k)
    xy = rng.uniform(-0.55, 0.55, (k, 2)) * z[:, None]
    return np.column_stack([xy, z])


def test_project_matches_cv2_project_points() -> None:
    cam = _cam()
    P = _points(np.random.default_rng(0))
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), cam.K, cam.dist)
    np.testing.assert_allclose(cam.project(P), ref.reshape(-1, 2), atol=1e-9)


def test_normalize_inverts_project_to_1e_8_px() -> None:
    cam = _cam()
    P = _points(np.random.default_rng(1))
    px = cam.project(P)
    xy = cam.normalize(px)
    np.testing.assert_allclose(xy, P[:, :2] / P[:, 2:], atol=1e-8)
    np.testing.assert_allclose(cam.denormalize(xy), px, atol=1e-6)


def test_points_behind_camera_have_no_image() -> None:
    px = _cam().project([[0.1, 0.0, -1.0], [0.1, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert np.all(np.isnan(px[:2])) and np.all(np.isfinite(px[2]))
    assert _cam().in_image(px).tolist() == [False, False, True]


def test_in_image_bounds() -> None:
    cam = _cam()
    px = np.array([[0, 0], [1023, 767], [-0.6, 10], [10, 767.6], [1023.4, 767.4]])
    assert cam.in_image(px).tolist() == [True, True, False, False, True]
    assert cam.in_image(px, margin_px=2).tolist() == [False, False, False, False, False]


def test_pixel_line_normal_round_trip_eq5() -> None:
    cam = _cam(np.zeros(5))
    rng = np.random.default_rng(2)
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    line = cam.normal_to_pixel_line(n)
    np.testing.assert_allclose(np.linalg.norm(line[:, :2], axis=1), 1.0)
    back = cam.pixel_line_to_normal(line)
    np.testing.assert_allclose(back, n, atol=1e-12)  # orientation kept, not just up to sign
    # Eq 5 literally: pixel line ∝ K^-T n.
    ref = (np.linalg.inv(cam.K).T @ n.T).T
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    np.testing.assert_allclose(line / np.linalg.norm(line, axis=1, keepdims=True), ref, atol=1e-12)


def test_pixels_of_a_3d_line_lie_on_its_pixel_line() -> None:
    cam = _cam(np.zeros(5))
    P0, u = np.array([0.1, -0.05, 1.5]), np.array([0.3, 0.9, 0.2])
    u /= np.linalg.norm(u)
    n = np.cross(P0, u)
    n /= np.linalg.norm(n)
    pts = P0 + np.linspace(-0.3, 0.3, 7)[:, None] * u
    px = cam.project(pts)
    line = cam.normal_to_pixel_line(n)
    np.testing.assert_allclose(px @ line[:2] + line[2], 0.0, atol=1e-9)
    n2 = cam.normal_through_pixels(px[0], px[-1])[0]
    assert abs(abs(n2 @ n) - 1.0) < 1e-12


def test_border_points_lie_on_line_and_border() -> None:
    cam = _cam(np.zeros(5))
    n = np.array([[0.9, 0.1, 0.05], [0.0, 1.0, 0.1], [1.0, 0.0, 5.0]])  # the last misses the image
    pts = cam.normal_to_border_points(n)
    line = cam.normal_to_pixel_line(n)
    for i in range(2):
        r = pts[i] @ line[i, :2] + line[i, 2]
        np.testing.assert_allclose(r, 0.0, atol=1e-9)
        on_border = np.isclose(pts[i, :, 0], -0.5) | np.isclose(pts[i, :, 0], 1023.5)
        on_border |= np.isclose(pts[i, :, 1], -0.5) | np.isclose(pts[i, :, 1], 767.5)
        assert on_border.all()
    assert np.all(np.isnan(pts[2]))
    back = cam.border_points_to_normal(pts[:2])
    np.testing.assert_allclose(back, n[:2] / np.linalg.norm(n[:2], axis=1, keepdims=True), atol=1e-12)


def test_line_border_points_axis_aligned() -> None:
    pts = line_border_points(np.array([0.0, 1.0, -100.0]), 200, 150)  # v = 100, horizontal
    np.testing.assert_allclose(sorted(pts[:, 0]), [-0.5, 199.5])
    np.testing.assert_allclose(pts[:, 1], 100.0)


def test_sample_line_follows_the_distorted_image_of_the_line() -> None:
    cam = _cam()
    P0, u = np.array([0.3, -0.2, 1.2]), np.array([0.2, 1.0, 0.1])
    n = np.cross(P0, u)
    n /= np.linalg.norm(n)
    px, xy = cam.sample_line_px(n, 40)
    assert len(px) > 30
    np.testing.assert_allclose(np.column_stack([xy, np.ones(len(xy))]) @ n, 0.0, atol=1e-12)
    np.testing.assert_allclose(cam.normalize(px), xy, atol=1e-9)


def test_default_camera_fov() -> None:
    cam = CameraModel.default(1024, 768, fov_deg=60.0)
    assert cam.width == 1024 and cam.height == 768
    edge = cam.project([[np.tan(np.radians(30.0)), 0.0, 1.0]])[0]
    assert abs(edge[0] - 1023.5) < 0.51  # the last pixel's outer border


def test_toml_round_trip(tmp_path: Path) -> None:
    cam = _cam()
    path = tmp_path / "cam.toml"
    path.write_text(cam.to_toml())
    back = CameraModel.from_file(str(path))
    np.testing.assert_array_equal(back.K, cam.K)
    np.testing.assert_array_equal(back.dist, cam.dist)
    assert (back.width, back.height) == (1024, 768)
    root = load_toml(path)
    back2 = CameraModel.from_section(root.section("intrinsics"))
    np.testing.assert_array_equal(back2.K, cam.K)


def test_config_errors_name_the_key() -> None:
    base = CameraModel.default().to_toml_dict()
    bad = dict(base, fx=-1.0)
    with pytest.raises(ConfigError, match=r"cam.toml: fx: expected a positive number"):
        CameraModel.from_section(Section(bad, source="cam.toml", path=""))
    with pytest.raises(ConfigError, match=r"unknown key"):
        CameraModel.from_section(Section(dict(base, fxx=1.0), source="cam.toml", path=""))
    with pytest.raises(ConfigError, match=r"dist: expected 5 numbers"):
        CameraModel.from_section(Section(dict(base, dist=[0.0, 1.0]), source="cam.toml", path=""))
    with pytest.raises(ConfigError, match=r"no such file"):
        CameraModel.from_file("/nonexistent/cam.toml")


def test_file_without_intrinsics_table_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("width = 3\n")
    with pytest.raises(ConfigError, match=r"intrinsics: missing"):
        CameraModel.from_file(str(path))


def test_bad_construction_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="K must be"):
        CameraModel(np.eye(2), np.zeros(5), 10, 10)
    with pytest.raises(ValueError, match="dist must be"):
        CameraModel(np.eye(3), np.zeros(3), 10, 10)


def test_model_is_immutable() -> None:
    cam = _cam()
    with pytest.raises(ValueError):
        cam.K[0, 0] = 1.0
