"""The geometric camera measures exactly what the geometry says (checked against independent
formulas), and its noise models do what they claim: paper 003 §5.1 border rounding, pixel noise,
pose noise; lost legs are flagged, never NaN."""

from __future__ import annotations

import time

import numpy as np
import pytest

from jointfree.control.kinematics.base import inverse_pose, se3_log
from jointfree.robots import load_robot
from jointfree.sim_backends.camera_geometric import (
    GeometricNoise,
    _lines_from_edges,
    edges_batch,
    measure,
    measure_batch,
    true_features,
)
from jointfree.vision.camera_model import CameraModel
from jointfree.vision.camera_setup import CameraSetup, PatternSpec, default_camera_setup
from jointfree.vision.lines import edge_constraints, limb_normals, lines_from_edges, transform_lines

ROBOTS = ["gough_stewart", "par4", "five_bar", "prrrp", "cable_planar"]


@pytest.mark.parametrize("name", ROBOTS)
def test_exact_features_agree_with_independent_geometry(name: str) -> None:
    robot = load_robot(name)
    setup = default_camera_setup(robot)
    T = robot.sample_poses(np.random.default_rng(4), 1, spread=0.5)[0]
    m = measure(setup, robot.leg_radius_m, robot.leg_segments(T), T, 1.5)
    assert m.timestamp_s == 1.5 and m.is_finite()
    assert (
        m.edge_valid is not None
        and m.edges is not None
        and m.directions is not None
        and m.moments is not None
    )
    # Leg lines: the robot's own Plücker lines (base frame) moved into the camera frame.
    u_b, h_b = robot.leg_lines(T)
    u_c, h_c = transform_lines(setup.cam_T_base(T), u_b, h_b)
    both = m.edge_valid.all(axis=1)
    assert both.any()
    np.testing.assert_allclose(m.directions[both], u_c[both], atol=1e-12)
    np.testing.assert_allclose(m.moments[both], h_c[both], atol=1e-12)
    # Edges: the vision module's limb normals, and the edge constraints (paper 003 eqs 9–11).
    np.testing.assert_allclose(m.edges[both], limb_normals(u_c, h_c, robot.leg_radius_m)[both], atol=1e-12)
    A = robot.leg_segments(T)[:, 0] @ setup.cam_T_base(T)[:3, :3].T + setup.cam_T_base(T)[:3, 3]
    res = edge_constraints(m.edges, u_c, A, robot.leg_radius_m)
    assert np.abs(res[both]).max() < 1e-12
    # The pattern pose is the setup's transform chain.
    assert m.cam_T_pattern is not None
    np.testing.assert_allclose(m.cam_T_pattern, setup.cam_T_pattern(T), atol=1e-12)


def test_fast_paths_equal_the_vision_module() -> None:
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    poses = robot.sample_poses(np.random.default_rng(0), 50)
    segs = np.stack([robot.leg_segments(T) for T in poses])
    batch = measure_batch(setup, robot.leg_radius_m, segs, poses)
    ref = edges_batch(setup, robot.leg_radius_m, segs, setup.cam_T_base(np.eye(4)))  # lines.limb_normals
    np.testing.assert_allclose(batch.edges[batch.edge_valid], ref[batch.edge_valid], atol=1e-12)
    u1, h1 = _lines_from_edges(ref, robot.leg_radius_m)
    u2, h2 = lines_from_edges(ref, robot.leg_radius_m)
    np.testing.assert_allclose(u1, u2, atol=1e-10)
    np.testing.assert_allclose(h1, h2, atol=1e-10)
    for k in (0, 17, 49):
        single = measure(setup, robot.leg_radius_m, segs[k], poses[k], 0.0)
        np.testing.assert_allclose(single.edges, batch.edges[k], atol=1e-12)
        np.testing.assert_array_equal(single.edge_valid, batch.edge_valid[k])


def test_border_rounding_of_paper_003_section_5_1() -> None:
    robot = load_robot("five_bar")
    setup = default_camera_setup(robot)
    model = setup.model
    poses = robot.sample_poses(np.random.default_rng(1), 200)
    segs = np.stack([robot.leg_segments(T) for T in poses])
    exact = measure_batch(setup, robot.leg_radius_m, segs, poses)
    noisy = measure_batch(setup, robot.leg_radius_m, segs, poses, GeometricNoise(border_round_px=1.0))
    v = exact.edge_valid & noisy.edge_valid
    pts_exact = model.normal_to_border_points(exact.edges[v])  # (m, 2, 2)
    pts_noisy = model.normal_to_border_points(noisy.edges[v])
    # Each rebuilt edge passes through the two rounded border points of the exact edge.
    rounded = np.floor(pts_exact + 0.5)
    lines = model.normal_to_pixel_line(noisy.edges[v])
    d = np.abs(np.sum(rounded * lines[:, None, :2], -1) + lines[:, None, 2])
    assert d.max() < 1e-6
    # The error is the rounding's: the exact border points are at most √2/2 px from the rebuilt line
    # (half a pixel per coordinate), and it is not zero.
    shift = np.abs(np.sum(pts_exact * lines[:, None, :2], -1) + lines[:, None, 2])
    assert shift.max() <= np.sqrt(0.5) + 1e-9 and shift.mean() > 0.05
    assert np.all(np.isfinite(pts_noisy))
    # Orientation is kept (a law needs oriented normals).
    assert np.all(np.sum(noisy.edges[v] * exact.edges[v], -1) > 0.99)
    # Directions and moments are re-extracted from the noisy edges, so they are noisy too.
    both = exact.leg_valid & noisy.leg_valid
    ang = np.arccos(np.clip(np.sum(noisy.directions[both] * exact.directions[both], -1), -1, 1))
    assert 0 < np.median(ang) < 0.05


def test_pixel_and_pose_noise_have_the_configured_spread() -> None:
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    k = 4000
    poses = np.broadcast_to(robot.home_T, (k, 4, 4)).copy()
    segs = np.broadcast_to(robot.leg_segments(robot.home_T), (k, 6, 2, 3)).copy()
    noise = GeometricNoise(pose_noise_m=0.0002, pose_noise_rad=0.0005, pixel_noise_px=0.3)
    b = measure_batch(
        setup, robot.leg_radius_m, segs, poses, noise, np.random.default_rng(7), occlusion=False
    )
    err = np.array(
        [se3_log(inverse_pose(setup.cam_T_pattern(robot.home_T)) @ T) for T in b.cam_T_pattern[:500]]
    )
    assert np.std(err[:, :3]) == pytest.approx(0.0002, rel=0.15)
    assert np.std(err[:, 3:]) == pytest.approx(0.0005, rel=0.15)
    # Pixel noise on the border points: the edge line moves by ~σ at the border points.
    exact_edge = true_features(setup, robot.leg_radius_m, segs[0], poses[0]).edges[0, 0, 0]  # leg 1, edge 1
    exact_pts = setup.model.normal_to_border_points(exact_edge)  # (2, 2)
    lines = setup.model.normal_to_pixel_line(b.edges[:, 0, 0])  # the noisy edge over all frames
    d = np.sum(exact_pts[None, :, :] * lines[:, None, :2], -1) + lines[:, None, 2]
    assert np.std(d) == pytest.approx(0.3, rel=0.15)


def test_same_seed_same_noise_and_different_seed_different_noise() -> None:
    robot = load_robot("par4")
    setup = default_camera_setup(robot)
    seg, T = robot.leg_segments(robot.home_T), robot.home_T
    noise = GeometricNoise(0.001, 0.001, 0.5, 1.0)
    a = measure(setup, robot.leg_radius_m, seg, T, 0.0, noise, np.random.default_rng(3))
    b = measure(setup, robot.leg_radius_m, seg, T, 0.0, noise, np.random.default_rng(3))
    c = measure(setup, robot.leg_radius_m, seg, T, 0.0, noise, np.random.default_rng(4))
    assert a.edges is not None and b.edges is not None and c.edges is not None
    np.testing.assert_array_equal(a.edges, b.edges)
    np.testing.assert_array_equal(a.cam_T_pattern, b.cam_T_pattern)
    assert not np.array_equal(a.edges, c.edges)


def _axis_camera() -> CameraSetup:
    """A camera at the base origin looking along +z (base frame = camera frame)."""
    pattern_T = np.eye(4)
    pattern_T[2, 3] = 1.0
    return CameraSetup(
        CameraModel.default(1024, 768, 60.0), "eye_to_hand", np.eye(4), pattern_T, PatternSpec()
    )


def test_a_leg_behind_another_is_lost_and_lost_legs_are_flagged_with_zeros() -> None:
    setup = _axis_camera()
    # Two vertical legs (image y), the far one exactly behind the near one, a third one free.
    seg = np.array(
        [
            [[0.0, -0.2, 1.0], [0.0, 0.2, 1.0]],
            [[0.0, -0.4, 2.0], [0.0, 0.4, 2.0]],
            [[0.3, -0.2, 1.0], [0.3, 0.2, 1.0]],
        ]
    )
    f = true_features(setup, 0.01, seg, np.eye(4))
    assert f.edge_valid[0].tolist() == [[True, True], [False, False], [True, True]]
    assert f.visible_fraction[0, 1].max() < 0.3
    m = measure(setup, 0.01, seg, np.eye(4), 0.0, occluded_legs=(2,))
    assert m.edge_valid is not None and m.edges is not None and m.directions is not None
    assert m.edge_valid.tolist() == [[True, True], [False, False], [False, False]]
    assert np.all(m.edges[1:] == 0) and np.all(m.directions[1:] == 0) and m.is_finite()
    # Out of view and behind the camera are lost too.
    out = true_features(
        setup, 0.01, np.array([[[5.0, 0, 1.0], [5.0, 0.1, 1.0]], [[0, 0, -1.0], [0, 0.1, -1.0]]]), np.eye(4)
    )
    assert not out.edge_valid.any()


def test_pattern_seen_from_behind_is_not_measured() -> None:
    setup = _axis_camera()
    flipped = np.diag([1.0, -1.0, -1.0, 1.0])  # pattern z towards the camera: its back is seen
    flipped[2, 3] = 1.0
    s2 = CameraSetup(setup.model, "eye_to_hand", np.eye(4), flipped, PatternSpec())
    seg = np.array([[[0.3, -0.2, 1.0], [0.3, 0.2, 1.0]]])
    assert measure(setup, 0.01, seg, np.eye(4), 0.0).cam_T_pattern is not None
    assert measure(s2, 0.01, seg, np.eye(4), 0.0).cam_T_pattern is None


def test_geometric_camera_speed_is_reported() -> None:
    """Not a timed assertion: prints the measured rate (the benchmark issue reports it)."""
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    poses = robot.sample_poses(np.random.default_rng(0), 1000)
    segs = np.stack([robot.leg_segments(T) for T in poses])
    noise = GeometricNoise(0.0001, 0.0002, 0.1, 1.0)
    t0 = time.perf_counter()
    b = measure_batch(setup, robot.leg_radius_m, segs, poses, noise)
    batch_rate = len(poses) / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    for k in range(200):
        measure(setup, robot.leg_radius_m, segs[k], poses[k], 0.0, noise)
    single_rate = 200 / (time.perf_counter() - t0)
    print(f"geometric camera: {batch_rate:.0f} frames/s batched, {single_rate:.0f} frames/s one by one")
    assert b.edges.shape == (1000, 6, 2, 3)


def test_the_plate_hides_the_legs_behind_it() -> None:
    setup = _axis_camera()  # pattern plane at z = 1 m, facing the camera
    outline = np.array([[-0.1, -0.1], [0.1, -0.1], [0.1, 0.1], [-0.1, 0.1]])
    seg = np.array([[[0.0, -0.05, 1.5], [0.0, 0.05, 1.5]], [[0.3, -0.05, 1.5], [0.3, 0.05, 1.5]]])
    free = true_features(setup, 0.005, seg, np.eye(4))
    hidden = true_features(setup, 0.005, seg, np.eye(4), outline)
    assert free.edge_valid[0].all()
    assert hidden.edge_valid[0].tolist() == [[False, False], [True, True]]
