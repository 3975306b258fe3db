"""Cylinder limb edges (paper 003 eqs 6–7) satisfy the edge constraints (eqs 9–11), and the leg direction,
closest point and moment recovered from the two edges (eqs 8, 12–13) equal the axis they came from.
The limbs are also checked against an independent construction: the tangent planes through the camera
centre found by projecting sampled surface points."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from jointfree.vision.camera_model import CameraModel
from jointfree.vision.lines import (
    align_sign,
    angle_between_normals,
    binormalized,
    closest_point_from_edges,
    direction_from_edges,
    edge_constraints,
    edges_from_border_points,
    edges_to_border_points,
    limb_normals,
    limb_normals_from_axis,
    limb_segments,
    line_distance_px,
    lines_from_edges,
    moment_from_edges,
    plucker_from_points,
    transform_lines,
)


def _legs(rng: np.random.Generator, n: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random leg axes in front of a camera: points A (n, 3), directions u (n, 3), radii (n,)."""
    A = np.column_stack([rng.uniform(-0.4, 0.4, (n, 2)), rng.uniform(0.6, 2.0, n)])
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return A, u, rng.uniform(0.005, 0.05, n)


def test_limbs_satisfy_edge_constraints_eqs_9_to_11() -> None:
    A, u, R = _legs(np.random.default_rng(0))
    edges = limb_normals_from_axis(A, u, R)
    assert edges.shape == (12, 2, 3)
    res = edge_constraints(edges, u, A, R)
    np.testing.assert_allclose(res, 0.0, atol=1e-12)
    # Any other axis point satisfies eq 9 too.
    res2 = edge_constraints(edges, u, A + 0.7 * u, R)
    np.testing.assert_allclose(res2[..., 0], 0.0, atol=1e-12)


def test_direction_point_and_moment_from_edges_eqs_8_12_13() -> None:
    A, u, R = _legs(np.random.default_rng(1))
    u_, h = u, np.cross(A, u)
    edges = limb_normals(u_, h, R)
    np.testing.assert_allclose(direction_from_edges(edges), u, atol=1e-12)
    D = closest_point_from_edges(edges, R)
    D_true = np.cross(u, h)  # the foot of the origin on the axis
    np.testing.assert_allclose(D, D_true, atol=1e-10)
    np.testing.assert_allclose(moment_from_edges(edges, R), h, atol=1e-10)
    u2, h2 = lines_from_edges(edges, R)
    np.testing.assert_allclose(u2, u, atol=1e-12)
    np.testing.assert_allclose(h2, h, atol=1e-10)


def test_limb_planes_are_tangent_to_the_cylinder_independent_check() -> None:
    """Sample the cylinder surface; the limb planes must touch it (min signed distance 0) without cutting it."""
    A, u, R = _legs(np.random.default_rng(2), 5)
    edges = limb_normals_from_axis(A, u, R)
    for i in range(5):
        a = np.cross(u[i], [1.0, 0.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(u[i], a)
        phi = np.linspace(0, 2 * np.pi, 20001)
        ring = A[i] + R[i] * (np.outer(np.cos(phi), a) + np.outer(np.sin(phi), b))
        for j in range(2):
            s = ring @ edges[i, j]
            assert s.max() < 1e-9  # whole cylinder on the negative side (eq 9)
            assert abs(s.max()) < 1e-6  # and touching the plane


def test_reversing_the_axis_swaps_the_edges() -> None:
    A, u, R = _legs(np.random.default_rng(3), 4)
    e = limb_normals_from_axis(A, u, R)
    e_rev = limb_normals_from_axis(A, -u, R)
    np.testing.assert_allclose(e_rev[:, 0], e[:, 1], atol=1e-12)
    np.testing.assert_allclose(e_rev[:, 1], e[:, 0], atol=1e-12)


def test_camera_inside_cylinder_gives_nan_not_garbage() -> None:
    e = limb_normals_from_axis([[0.0, 0.01, 0.005], [0.0, 0.5, 1.0]], [[1.0, 0.0, 0.0]] * 2, 0.02)
    assert np.all(np.isnan(e[0])) and np.all(np.isfinite(e[1]))


def test_binormalized_and_transform() -> None:
    rng = np.random.default_rng(4)
    P, Q = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    u, h = plucker_from_points(P, Q)
    line = binormalized(u, h)
    np.testing.assert_allclose(line.distance_m[:, None] * line.n, np.cross(P, u), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(line.n, axis=1), 1.0)
    # Transform: same as transforming the points.
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    T[:3, 3] = [0.1, -0.4, 1.2]
    u_a, h_a = transform_lines(T, u, h)
    Pa, Qa = P @ T[:3, :3].T + T[:3, 3], Q @ T[:3, :3].T + T[:3, 3]
    u_ref, h_ref = plucker_from_points(Pa, Qa)
    np.testing.assert_allclose(u_a, u_ref, atol=1e-12)
    np.testing.assert_allclose(h_a, h_ref, atol=1e-12)


def test_limb_segments_project_onto_limb_lines() -> None:
    cam = CameraModel.default()
    A, u, R = _legs(np.random.default_rng(5), 6)
    B = A + 0.3 * u
    seg = limb_segments(A, B, R)  # (n, 2, 2, 3)
    edges = limb_normals_from_axis(A, u, R)
    np.testing.assert_allclose(np.einsum("nejk,nek->nej", seg, edges), 0.0, atol=1e-12)
    assert cam.project(seg.reshape(-1, 3)).shape == (24, 2)


def test_border_points_round_trip_and_px_distance() -> None:
    cam = CameraModel.default()
    A = np.array([[0.05, 0.0, 1.0]])
    u = np.array([[0.0, 1.0, 0.0]])
    e = limb_normals_from_axis(A, u, 0.02)[0]  # two near-vertical lines
    pts = edges_to_border_points(cam, e)
    np.testing.assert_allclose(edges_from_border_points(cam, pts), e, atol=1e-12)
    # Shift a line by 1 px: the px-equivalent distance is 1.
    shifted = pts.copy()
    shifted[0, :, 0] += 1.0
    e_shift = edges_from_border_points(cam, shifted)
    assert abs(line_distance_px(cam, e_shift[0], e[0]) - 1.0) < 1e-6
    assert angle_between_normals(e[0], e[0]) < 1e-12
    assert abs(angle_between_normals(e[0], -e[0]) - np.pi) < 1e-12
    np.testing.assert_allclose(align_sign(-e, e), e)


@settings(max_examples=200, deadline=None)
@given(
    x=st.floats(-1, 1),
    y=st.floats(-1, 1),
    z=st.floats(0.3, 3),
    ux=st.floats(-1, 1),
    uy=st.floats(-1, 1),
    uz=st.floats(-1, 1),
    R=st.floats(0.001, 0.1),
)
def test_edges_to_line_round_trip_property(
    x: float, y: float, z: float, ux: float, uy: float, uz: float, R: float
) -> None:
    u = np.array([ux, uy, uz])
    A = np.array([x, y, z])
    if np.linalg.norm(u) < 1e-3:
        return
    u = u / np.linalg.norm(u)
    h = np.cross(A, u)
    if np.linalg.norm(h) < 2 * R:  # camera (nearly) inside the cylinder: no limbs
        return
    e = limb_normals(u[None], h[None], R)
    u2, h2 = lines_from_edges(e, R)
    assert np.allclose(u2[0], u, atol=1e-8)
    assert np.allclose(h2[0], h, atol=1e-6 * max(1.0, float(np.linalg.norm(h)) / R))
