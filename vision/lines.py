"""Line geometry of cylindrical legs seen by a camera: binormalized Plücker lines and limb edges.

Everything here is in one frame (normally the camera frame ``cam``), metres, vectorized over legs: a
leg axis is a unit direction ``u`` (n, 3) and a moment ``h = P × u`` (n, 3) for any point P of the axis.

* Binormalized Plücker coordinates (paper 003 eq 1): (u, h̲, ‖h‖) with h̲ = h/‖h‖ the unit normal of the
  axis's interpretation plane and ‖h‖ its distance to the camera centre.
* The two limb edges of a cylinder of radius R (paper 003 eqs 6–7), as unit normals of their
  interpretation planes, n¹ = −cosθ h̲ − sinθ u × h̲ and n² = +cosθ h̲ − sinθ u × h̲ with sinθ = R/‖h‖.
  Both satisfy the edge constraints nᵀA = −R for every axis point A, nᵀn = 1, uᵀn = 0 (eqs 9–11): the
  axis lies on the negative side of each edge plane. Swapping the sign of u swaps the two edges.
* From two measured edges: the direction u = n¹ × n² / ‖·‖ (eq 8), the closest axis point to the camera
  D and the moment h = D × u (eqs 12–13).

Paper 003 prints eq 13 as D = (R/sinθ)(n¹ + n²)/‖n¹ + n²‖, but with eqs 6–7 as printed n¹ + n² =
−2 sinθ u × h̲ points *away* from the axis (and eqs 9 and 12 then fail); the consistent form, used here
and checked by the tests against eqs 9 and 12, is D = −(R/sinθ)(n¹ + n²)/‖n¹ + n²‖, with
R/sinθ = ‖h‖ = ‖D‖ recovered from the angle between the two edges (cosθ = ‖n¹ − n²‖/2).

The edge interaction matrices of the control laws (paper 001 eqs 27–32) live with the laws.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

if TYPE_CHECKING:  # annotations only: control imports this module and needs no OpenCV
    from jointfree.vision.camera_model import CameraModel


class BinormalizedLine(NamedTuple):
    """Paper 003 eq 1, vectorized: ``u`` (n, 3) unit direction, ``n`` (n, 3) unit interpretation-plane
    normal, ``distance_m`` (n,) ≥ 0 distance of the line to the origin, with distance_m · n = P × u."""

    u: np.ndarray
    n: np.ndarray
    distance_m: np.ndarray


def _vec3(a: Any, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.shape[-1:] != (3,):
        raise ValueError(f"{name}: expected shape (..., 3), got {arr.shape}")
    return arr


def cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product a × b of (..., 3) arrays (broadcasting) — ``np.cross`` without its axis
    handling, which costs more than the product itself on the few legs of a robot (these run every
    camera frame). The one array cross product of vision and control (control.laws imports it)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def cross3(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float]:
    """a × b of two single 3-vectors as Python floats: :func:`cross_rows` for the per-frame kernels
    that work on Python floats (control.laws.fastpath), where even one numpy call costs more."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _unit(v: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / np.linalg.norm(v, axis=-1, keepdims=True)


def plucker_from_points(P_start: Any, P_end: Any) -> tuple[np.ndarray, np.ndarray]:
    """Lines through two points each, (..., 3) → (u, h): unit direction from start to end, moment P × u."""
    a = _vec3(P_start, "P_start")
    b = _vec3(P_end, "P_end")
    u = _unit(b - a)
    return u, cross_rows(a, u)


def binormalized(u: Any, h: Any) -> BinormalizedLine:
    """(u, h) normalized Plücker coordinates → binormalized (u, h̲, ‖h‖) (paper 003 eq 1).

    A line through the origin has no interpretation plane: its n is NaN.
    """
    u_ = _unit(_vec3(u, "u"))
    h_ = _vec3(h, "h")
    d = np.linalg.norm(h_, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = np.where(d[..., None] > 0, h_ / d[..., None], np.nan)
    return BinormalizedLine(u_, n, d)


def transform_lines(a_T_b: Any, u_b: Any, h_b: Any) -> tuple[np.ndarray, np.ndarray]:
    """Plücker lines (u, h) (n, 3) given in frame b → the same lines in frame a (``a_T_b`` (4, 4)).

    u_a = R u_b, h_a = R h_b + t × (R u_b).
    """
    T = np.asarray(a_T_b, dtype=float)
    R, t = T[:3, :3], T[:3, 3]
    u_a = _vec3(u_b, "u_b") @ R.T
    h_a = _vec3(h_b, "h_b") @ R.T + cross_rows(t, u_a)
    return u_a, h_a


def limb_normals(u: Any, h: Any, radius_m: Any) -> np.ndarray:
    """Limb edges of cylinders (paper 003 eqs 6–7): axes (u (n, 3), h (n, 3)), radius (n,) or scalar,
    → (n, 2, 3) unit interpretation-plane normals [n¹, n²].

    The camera must be outside each cylinder (‖h‖ > R); a leg that contains the camera centre has no
    limbs and gets NaN rows.
    """
    u_ = _unit(_vec3(u, "u"))
    h_ = _vec3(h, "h")
    R = np.broadcast_to(np.asarray(radius_m, dtype=float), h_.shape[:-1])
    d = np.linalg.norm(h_, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        hn = h_ / d[..., None]
        sin_t = R / d
        cos_t = np.sqrt(1.0 - sin_t**2)  # = sqrt(h² − R²)/h
    w = cross_rows(u_, hn)
    n1 = -cos_t[..., None] * hn - sin_t[..., None] * w
    n2 = +cos_t[..., None] * hn - sin_t[..., None] * w
    out = np.stack([n1, n2], axis=-2)
    bad = ~(d > R)
    out[bad] = np.nan
    return out


def limb_normals_from_axis(point_m: Any, direction: Any, radius_m: Any) -> np.ndarray:
    """Same as :func:`limb_normals` from an axis point (n, 3) and direction (n, 3), same frame."""
    u = _unit(_vec3(direction, "direction"))
    return limb_normals(u, cross_rows(_vec3(point_m, "point_m"), u), radius_m)


def limb_segments(P_start: Any, P_end: Any, radius_m: Any) -> np.ndarray:
    """The two limb edges of finite cylinders as 3-D segments: axis segments [start, end] (n, 3) each
    → (n, 2, 2, 3) [edge j][start, end] points on the cylinder surface, m.

    Each limb line is the axis shifted by R n^j (the foot of the axis on the tangent plane, eq 9).
    """
    a = _vec3(P_start, "P_start")
    b = _vec3(P_end, "P_end")
    u, h = plucker_from_points(a, b)
    n = limb_normals(u, h, radius_m)  # (n, 2, 3)
    R = np.broadcast_to(np.asarray(radius_m, dtype=float), a.shape[:-1])[..., None, None]
    shift = R * n
    return np.stack([a[..., None, :] + shift, b[..., None, :] + shift], axis=-2)


def direction_from_edges(edges: Any) -> np.ndarray:
    """Leg directions from two edges (paper 003 eq 8): (n, 2, 3) → (n, 3) u = n¹ × n² / ‖·‖."""
    e = _vec3(edges, "edges")
    return _unit(cross_rows(e[..., 0, :], e[..., 1, :]))


def closest_point_from_edges(edges: Any, radius_m: Any) -> np.ndarray:
    """Closest point D of each leg axis to the camera centre from its two edges and radius (paper 003
    eq 13, sign made consistent with eqs 6–7, see module docstring): (n, 2, 3) → (n, 3), m.

    ‖D‖ = R / sinθ with cosθ = ‖n¹ − n²‖ / 2 (the half-angle between the two edge planes).
    """
    e = _unit(_vec3(edges, "edges"))
    n1, n2 = e[..., 0, :], e[..., 1, :]
    R = np.asarray(radius_m, dtype=float)
    cos_t = np.clip(np.linalg.norm(n1 - n2, axis=-1) / 2.0, 0.0, 1.0)
    sin_t = np.sqrt(1.0 - cos_t**2)
    s = n1 + n2
    with np.errstate(invalid="ignore", divide="ignore"):
        return -(R / sin_t)[..., None] * s / np.linalg.norm(s, axis=-1, keepdims=True)


def moment_from_edges(edges: Any, radius_m: Any) -> np.ndarray:
    """Plücker moments h = D × u of the leg axes from their edges (paper 003 eq 12): (n, 2, 3) → (n, 3), m."""
    return cross_rows(closest_point_from_edges(edges, radius_m), direction_from_edges(edges))


def lines_from_edges(edges: Any, radius_m: Any) -> tuple[np.ndarray, np.ndarray]:
    """(u, h) of each leg axis from its two edges: (n, 2, 3) → ((n, 3), (n, 3))."""
    u = direction_from_edges(edges)
    return u, cross_rows(closest_point_from_edges(edges, radius_m), u)


def edge_constraints(edges: Any, u: Any, axis_point_m: Any, radius_m: Any) -> np.ndarray:
    """Residuals of the edge constraints (paper 003 eqs 9–11), (n, 2, 3): for each edge j,
    [nᵀA + R, nᵀn − 1, uᵀn] — all zero for exact edges of the cylinder (u, A, R)."""
    e = _vec3(edges, "edges")
    u_ = _vec3(u, "u")[..., None, :]
    A = _vec3(axis_point_m, "axis_point_m")[..., None, :]
    R = np.asarray(radius_m, dtype=float)[..., None] if np.ndim(radius_m) else float(radius_m)
    return np.stack([np.sum(e * A, -1) + R, np.sum(e * e, -1) - 1.0, np.sum(e * u_, -1)], axis=-1)


def edges_to_pixel_lines(camera: CameraModel, edges: Any) -> np.ndarray:
    """Edge normals (..., 3) (camera frame) → pixel lines (..., 3) (a, b, c), (a, b) unit (paper 003 eq 5)."""
    return camera.normal_to_pixel_line(edges)


def edges_to_border_points(camera: CameraModel, edges: Any) -> np.ndarray:
    """Edge normals (..., 3) → (..., 2, 2) the two points where each edge line crosses the image border
    (undistorted pixels; NaN when the line misses the image) — paper 003 §5.1's measurement of an edge."""
    return camera.normal_to_border_points(edges)


def edges_from_border_points(camera: CameraModel, points_px: Any) -> np.ndarray:
    """Inverse of :func:`edges_to_border_points`: (..., 2, 2) pixel points → (..., 3) unit normals."""
    return camera.border_points_to_normal(points_px)


def align_sign(n: Any, reference: Any) -> np.ndarray:
    """Flip each normal (..., 3) so that it points the way of ``reference`` (n·ref ≥ 0): a line fitted
    to image points has no orientation of its own, the control laws need the model's."""
    n_ = np.asarray(n, dtype=float)
    s = np.sign(np.sum(n_ * np.asarray(reference, dtype=float), axis=-1, keepdims=True))
    return n_ * np.where(s == 0, 1.0, s)


def angle_between_normals(n_a: Any, n_b: Any) -> np.ndarray:
    """Angle (rad) between unit normals, (..., 3) each → (...,), sign-sensitive (0 for equal, π for opposite)."""
    a = _unit(np.asarray(n_a, dtype=float))
    b = _unit(np.asarray(n_b, dtype=float))
    return np.arctan2(np.linalg.norm(cross_rows(a, b), axis=-1), np.sum(a * b, axis=-1))


def line_distance_px(camera: CameraModel, n_a: Any, n_b: Any) -> np.ndarray:
    """Difference of two image lines in pixels: the largest distance, over their two border points,
    from each point of line a to line b (undistorted pixels), (..., 3) each → (...,). NaN if a misses the
    image. This is the "px equivalent" used to state edge accuracy."""
    pts = camera.normal_to_border_points(n_a)  # (..., 2, 2)
    lb = camera.normal_to_pixel_line(n_b)[..., None, :]
    d = np.abs(np.sum(pts * lb[..., :2], -1) + lb[..., 2])
    return np.max(d, axis=-1)
