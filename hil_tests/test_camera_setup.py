"""Camera placement: the computed default sees every leg of every shipped robot at 1024×768 (at home
and around it), a camera config or a robot's [camera] table is read with every key checked, and the
eye-in-hand chain is consistent."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from jointfree.config import Section, load_toml
from jointfree.control.kinematics.base import inverse_pose
from jointfree.errors import ConfigError
from jointfree.robots import load_robot
from jointfree.sim_backends.camera_geometric import true_features_batch
from jointfree.vision.camera_setup import (
    camera_setup_from_section,
    default_camera_setup,
    load_camera_setup,
    look_at,
)

ROBOTS = ["gough_stewart", "par4", "five_bar", "prrrp", "cable_planar"]


@pytest.mark.parametrize("name", ROBOTS)
def test_default_camera_sees_all_legs_and_the_pattern(name: str) -> None:
    robot = load_robot(name)
    setup = default_camera_setup(robot)
    assert (setup.model.width, setup.model.height) == (1024, 768) and setup.mount == "eye_to_hand"
    poses = np.concatenate(
        [robot.home_T[None], robot.sample_poses(np.random.default_rng(11), 20, spread=0.5)]
    )
    segs = np.stack([robot.leg_segments(T) for T in poses])
    f = true_features_batch(setup, robot.leg_radius_m, segs, poses, occlusion=False)
    assert f.edge_valid.all(), "every leg edge in view at home and at sampled poses"
    assert f.pattern_visible[0]
    # Each leg's whole axis segment projects inside the image at home.
    px = setup.model.project(
        (segs[0].reshape(-1, 3) @ setup.cam_T_base(robot.home_T)[:3, :3].T)
        + setup.cam_T_base(robot.home_T)[:3, 3]
    )
    assert setup.model.in_image(px).all()
    if robot.planar:
        # Looking down the z axis: the optical axis is −z of the base, image x along base x.
        np.testing.assert_allclose(setup.base_T_cam[:3, 2], [0, 0, -1], atol=1e-12)
        np.testing.assert_allclose(setup.base_T_cam[:3, 0], [1, 0, 0], atol=1e-12)
    else:
        # Oblique: the line of sight goes down at 45°.
        assert setup.base_T_cam[2, 2] == pytest.approx(-np.sqrt(0.5), abs=1e-9)


def test_look_at_builds_an_opencv_camera_frame() -> None:
    T = look_at(np.array([0.0, -1.0, 0.0]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(T[:3, 2], [0, 1, 0], atol=1e-12)  # z forward
    np.testing.assert_allclose(T[:3, 0], [1, 0, 0], atol=1e-12)  # x right
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)  # y down
    with pytest.raises(ValueError, match="parallel"):
        look_at(np.array([0, 0, 1.0]), np.zeros(3), np.array([0, 0, 1.0]))


def test_camera_table_overrides_and_defaults(tmp_path: Path) -> None:
    robot = load_robot("gough_stewart")
    p = tmp_path / "cam.toml"
    p.write_text(
        """
mount = "eye_to_hand"
[intrinsics]
width = 800
height = 600
fx = 700.0
fy = 700.0
cx = 399.5
cy = 299.5
dist = [-0.1, 0.01, 0.0, 0.0, 0.0]
[extrinsics]
position = [0.0, -1.2, 1.2]
target = [0.0, 0.0, 0.3]
[pattern]
kind = "apriltag"
tag_id = 7
tag_size = 0.1
pose = [0.0, 0.0, 0.0, 3.141592653589793, 0.0, 0.0]
[sim]
fps = 50.0
"""
    )
    s = load_camera_setup(robot, str(p))
    assert (s.model.width, s.model.fx, s.model.dist[0]) == (800, 700.0, -0.1)
    np.testing.assert_allclose(s.base_T_cam[:3, 3], [0.0, -1.2, 1.2])
    assert s.pattern.kind == "apriltag" and s.pattern.tag_id == 7 and s.pattern.tag_size_m == 0.1
    assert dict(s.extra["sim"]) == {"fps": 50.0}
    # The same table inside a robot file's [camera] section.
    s2 = camera_setup_from_section(
        Section({"mount": "eye_to_hand", "fov_deg": 50.0}, source="robot.toml", path="camera"), robot
    )
    assert s2.model.fx == pytest.approx(0.5 * 1024 / np.tan(np.radians(25.0)))
    assert s2.source == "robot.toml: camera"


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ('mount = "eye_on_hand"', "mount"),
        ("fov = 50.0", "fov"),
        ("[extrinsics]\npose = [0, 0, 1]", "extrinsics.pose"),
        (
            "[extrinsics]\npose = [0, 0, 1, 0, 0, 0]\nposition = [1, 1, 1]\ntarget = [0, 0, 0]",
            "extrinsics.pose",
        ),
        ('[pattern]\nkind = "qr"', "pattern.kind"),
        ("[pattern]\ncols = 1", "pattern.cols"),
        ("[pattern]\nsquare = -0.01", "pattern.square"),
        ("[intrinsics]\nwidth = 640", "intrinsics.height"),
    ],
)
def test_bad_camera_config_names_file_and_key(tmp_path: Path, text: str, key: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(text + "\n")
    with pytest.raises(ConfigError) as exc:
        load_camera_setup(load_robot("gough_stewart"), str(p))
    assert exc.value.key == key and str(p) in str(exc.value)


def test_eye_in_hand_chain_is_consistent() -> None:
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot, mount="eye_in_hand", pattern_kind="apriltag")
    T = robot.sample_poses(np.random.default_rng(2), 1, spread=0.3)[0]
    cam_T_pattern = setup.cam_T_pattern(T)
    assert setup.platform_T_cam is not None and setup.base_T_pattern is not None
    np.testing.assert_allclose(
        cam_T_pattern, inverse_pose(T @ setup.platform_T_cam) @ setup.base_T_pattern, atol=1e-12
    )
    # The camera looks down at the tag: the tag is in front, its printed face towards the camera.
    assert cam_T_pattern[2, 3] > 0.3 and cam_T_pattern[2, 2] > 0.9
    with pytest.raises(ConfigError, match="planar"):
        default_camera_setup(load_robot("five_bar"), mount="eye_in_hand")


def test_shipped_camera_files_parse_for_every_robot() -> None:
    from jointfree.config import configs_dir

    files = sorted((configs_dir() / "cameras").glob("*.toml"))
    assert len(files) >= 3
    for f in files:
        mount = load_toml(f).data.get("mount", "eye_to_hand")
        for name in ROBOTS:
            robot = load_robot(name)
            if mount == "eye_in_hand" and robot.planar:
                continue
            s = load_camera_setup(robot, f.stem)
            assert s.mount == mount


def test_fov_and_intrinsics_together_are_refused(tmp_path: Path) -> None:
    p = tmp_path / "both.toml"
    p.write_text(
        "fov_deg = 50.0\n[intrinsics]\nwidth = 640\nheight = 480\nfx = 500.0\nfy = 500.0\ncx = 319.5\ncy = 239.5\n"
    )
    with pytest.raises(ConfigError, match="not both"):
        load_camera_setup(load_robot("gough_stewart"), str(p))
