"""Pinhole camera with OpenCV's lens distortion, and the line conversions leg servoing needs.

Frames and coordinates (all arrays float64):

* ``cam``: the camera frame, metres, z along the optical axis (OpenCV convention: x right, y down).
* normalized coordinates ``xy``: the undistorted image point (x/z, y/z) of a camera-frame point.
* pixel coordinates ``px``: (u, v) in the real (distorted) image, OpenCV convention (the centre of the
  top-left pixel is (0, 0)).

A line in the image is stored as the unit normal ``n`` of its interpretation plane (the plane through
the camera centre and the line), in the camera frame: a point with normalized coordinates (x, y) lies on
it when n·(x, y, 1) = 0. This is at the same time the line's equation in normalized image coordinates,
the conditioned representation that paper 003 §2.1 recommends for numerics (coordinates of order 1
instead of hundreds of pixels). ``pixel_line`` (a, b, c) with a·u + b·v + c = 0 is the same line in the
pixel frame of the *undistorted* image, related by paper 001 eq 12 / paper 003 eq 5:
``l_px ∝ K⁻ᵀ n`` and ``n ∝ Kᵀ l_px``. With lens distortion a straight 3-D line is curved in the real image;
:meth:`CameraModel.sample_line_px` gives the curved image of a line, pixel by pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from jointfree.config import Section
from jointfree.errors import ConfigError

# Undistortion iterates to convergence (OpenCV's default is a fixed 5 iterations, visibly wrong towards
# the corners of a strongly distorted image).
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-12)


def _as_points(a: Any, dim: int, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.ndim == 1 and arr.shape[0] == dim:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"{name}: expected shape (k, {dim}), got {arr.shape}")
    return arr


def _unit_rows(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / norm


@dataclass(frozen=True, eq=False)
class CameraModel:
    """Intrinsics of one camera: ``K`` (3, 3) pinhole matrix (px), ``dist`` (5,) OpenCV distortion
    coefficients (k1, k2, p1, p2, k3), image ``width`` × ``height`` (px).

    Immutable: the arrays are copied and made read-only, so a model can be shared between threads.
    """

    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        K = np.array(self.K, dtype=float)
        dist = np.array(self.dist, dtype=float).reshape(-1)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"CameraModel: K must be a finite (3, 3) matrix, got shape {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
            raise ValueError("CameraModel: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
        if dist.shape == (4,):
            dist = np.append(dist, 0.0)
        if dist.shape != (5,) or not np.all(np.isfinite(dist)):
            raise ValueError(f"CameraModel: dist must be 5 finite numbers (k1 k2 p1 p2 k3), got {dist.shape}")
        if int(self.width) < 1 or int(self.height) < 1:
            raise ValueError(f"CameraModel: image size must be positive, got {self.width}×{self.height}")
        K.setflags(write=False)
        dist.setflags(write=False)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        K_inv = np.linalg.inv(K)
        K_inv.setflags(write=False)
        object.__setattr__(self, "_K_inv", K_inv)
        object.__setattr__(self, "_distorted", bool(np.any(dist != 0.0)))

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def default(
        cls, width: int = 1024, height: int = 768, fov_deg: float = 60.0, dist: Any = None
    ) -> CameraModel:
        """An ideal camera of horizontal field of view ``fov_deg`` (square pixels, centred principal point)."""
        if not 0.0 < fov_deg < 180.0:
            raise ValueError(f"CameraModel.default: fov_deg must be in (0, 180), got {fov_deg}")
        f = 0.5 * width / math.tan(math.radians(fov_deg) / 2.0)
        K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
        return cls(K, np.zeros(5) if dist is None else dist, width, height)

    @classmethod
    def from_section(cls, section: Section, *, finish: bool = True) -> CameraModel:
        """Read intrinsics from a config table.

        Keys: ``width``, ``height`` (px, integers), ``fx``, ``fy``, ``cx``, ``cy`` (px), optional ``skew``
        (px, default 0) and ``dist`` (5 numbers k1 k2 p1 p2 k3, default zeros). With ``finish`` the
        table must hold nothing else (a typo is an error); pass ``finish=False`` when the caller reads
        more keys from the same table.
        """
        width = section.integer("width", min_value=1)
        height = section.integer("height", min_value=1)
        fx = section.number("fx", positive=True)
        fy = section.number("fy", positive=True)
        cx = section.number("cx")
        cy = section.number("cy")
        skew = section.number("skew", 0.0)
        if section.has("dist") and isinstance(section.data["dist"], list) and len(section.data["dist"]) == 4:
            dist = np.append(section.vector("dist", 4), 0.0)
        else:
            dist = section.vector("dist", 5, [0.0] * 5)
        if not (-width <= cx <= 2 * width and -height <= cy <= 2 * height):
            raise section.error(
                "cx", f"principal point ({cx}, {cy}) is far outside the {width}×{height} image"
            )
        if finish:
            section.finish()
        return cls(np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), dist, width, height)

    @classmethod
    def from_file(cls, path: str, table: str = "intrinsics") -> CameraModel:
        """Read the ``[intrinsics]`` table (or ``table``) of a camera TOML file (e.g. written by
        ``jointfree camera calibrate --out``). Other tables of the file are left to their readers."""
        from jointfree.config import load_toml

        root = load_toml(path)
        if not root.has(table):
            raise ConfigError(path, table, "missing (required): the camera intrinsics table")
        return cls.from_section(root.section(table, required=True))

    def to_toml_dict(self) -> dict[str, Any]:
        """The keys :meth:`from_section` reads (plain Python numbers, ready for a TOML writer)."""
        d: dict[str, Any] = {
            "width": self.width,
            "height": self.height,
            "fx": float(self.K[0, 0]),
            "fy": float(self.K[1, 1]),
            "cx": float(self.K[0, 2]),
            "cy": float(self.K[1, 2]),
        }
        if self.K[0, 1] != 0.0:
            d["skew"] = float(self.K[0, 1])
        d["dist"] = [float(v) for v in self.dist]
        return d

    def to_toml(self, table: str = "intrinsics") -> str:
        """The intrinsics as a TOML table text (``[intrinsics]`` by default)."""
        lines = [f"[{table}]"]
        for key, value in self.to_toml_dict().items():
            if isinstance(value, list):
                lines.append(f"{key} = [{', '.join(repr(float(v)) for v in value)}]")
            elif isinstance(value, int):
                lines.append(f"{key} = {value}")
            else:
                lines.append(f"{key} = {float(value)!r}")
        return "\n".join(lines) + "\n"

    def with_size(self, width: int, height: int) -> CameraModel:
        """The same camera at another resolution (K scaled, distortion unchanged: it is in normalized units)."""
        sx, sy = width / self.width, height / self.height
        S = np.diag([sx, sy, 1.0])
        K = S @ self.K
        # Pixel centres: u' + 0.5 = s (u + 0.5).
        K[0, 2] = sx * (self.K[0, 2] + 0.5) - 0.5
        K[1, 2] = sy * (self.K[1, 2] + 0.5) - 0.5
        return CameraModel(K, self.dist, width, height)

    # -- accessors ----------------------------------------------------------------------------
    @property
    def K_inv(self) -> np.ndarray:
        """(3, 3) inverse of K."""
        return self._K_inv  # type: ignore[attr-defined]

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def has_distortion(self) -> bool:
        return self._distorted  # type: ignore[attr-defined]

    @property
    def pixel_scale(self) -> float:
        """Pixels per unit of normalized coordinate (geometric mean of fx and fy): converts a
        normalized-coordinate distance into an approximate pixel distance."""
        return math.sqrt(self.fx * self.fy)

    def __repr__(self) -> str:
        return (
            f"CameraModel({self.width}×{self.height}, fx={self.fx:.2f}, fy={self.fy:.2f}, "
            f"cx={self.cx:.2f}, cy={self.cy:.2f}, dist={np.round(self.dist, 6).tolist()})"
        )

    # -- points -------------------------------------------------------------------------------
    def distort(self, xy: Any) -> np.ndarray:
        """(k, 2) undistorted normalized → (k, 2) distorted normalized coordinates (OpenCV's model)."""
        p = _as_points(xy, 2, "xy")
        if not self.has_distortion:
            return p.copy()
        k1, k2, p1, p2, k3 = self.dist
        x, y = p[:, 0], p[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.stack([xd, yd], axis=1)

    def denormalize(self, xy: Any) -> np.ndarray:
        """(k, 2) normalized (undistorted) coordinates → (k, 2) pixels of the real (distorted) image."""
        d = self.distort(xy)
        K = self.K
        u = K[0, 0] * d[:, 0] + K[0, 1] * d[:, 1] + K[0, 2]
        v = K[1, 1] * d[:, 1] + K[1, 2]
        return np.stack([u, v], axis=1)

    def project(self, points_cam: Any) -> np.ndarray:
        """(k, 3) points in the camera frame (m) → (k, 2) pixels, as ``cv2.projectPoints`` with zero pose.

        Points at or behind the camera plane (z ≤ 0) have no image: their row is NaN.
        """
        P = _as_points(points_cam, 3, "points_cam")
        z = P[:, 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            xy = P[:, :2] / z[:, None]
        xy[~(z > 0)] = np.nan
        return self.denormalize(xy)

    def normalize(self, px: Any) -> np.ndarray:
        """(k, 2) pixels of the real image → (k, 2) undistorted normalized coordinates
        (``cv2.undistortPoints``, iterated to convergence)."""
        p = _as_points(px, 2, "px")
        if not self.has_distortion:
            K_inv = self.K_inv
            x = K_inv[0, 0] * p[:, 0] + K_inv[0, 1] * p[:, 1] + K_inv[0, 2]
            y = K_inv[1, 1] * p[:, 1] + K_inv[1, 2]
            return np.stack([x, y], axis=1)
        if p.shape[0] == 0:
            return p.copy()
        out = cv2.undistortPoints(
            p.reshape(-1, 1, 2), self.K, self.dist, criteria=_UNDISTORT_CRITERIA
        ).reshape(-1, 2)
        return np.asarray(out, dtype=float)

    def rays(self, px: Any) -> np.ndarray:
        """(k, 2) pixels → (k, 3) unit viewing rays in the camera frame."""
        xy = self.normalize(px)
        return _unit_rows(np.column_stack([xy, np.ones(len(xy))]))

    def in_image(self, px: Any, margin_px: float = 0.0) -> np.ndarray:
        """(k,) bool: the pixel lies inside the image, at least ``margin_px`` from its border (NaN → False)."""
        p = _as_points(px, 2, "px")
        u, v = p[:, 0], p[:, 1]
        lo = -0.5 + margin_px
        with np.errstate(invalid="ignore"):
            return (
                (u >= lo)
                & (v >= lo)
                & (u <= self.width - 0.5 - margin_px)
                & (v <= self.height - 0.5 - margin_px)
            )

    # -- lines --------------------------------------------------------------------------------
    def normal_to_pixel_line(self, n_cam: Any) -> np.ndarray:
        """(…, 3) interpretation-plane normals (camera frame) → (…, 3) pixel lines (a, b, c) of the
        undistorted image, a·u + b·v + c = 0, scaled so that (a, b) is a unit vector (c is then the
        signed distance of the pixel origin in px). Paper 003 eq 5: l ∝ K⁻ᵀ n, same orientation."""
        n = np.asarray(n_cam, dtype=float)
        lp = n @ self.K_inv  # row-vector form of K⁻ᵀ n
        with np.errstate(invalid="ignore", divide="ignore"):
            return lp / np.linalg.norm(lp[..., :2], axis=-1, keepdims=True)

    def pixel_line_to_normal(self, line_px: Any) -> np.ndarray:
        """(…, 3) pixel lines (a, b, c) of the undistorted image → (…, 3) unit interpretation-plane
        normals in the camera frame. Paper 003 eq 5: n = Kᵀ l / ‖Kᵀ l‖ (orientation kept)."""
        line = np.asarray(line_px, dtype=float)
        return _unit_rows(line @ self.K)

    @staticmethod
    def normalized_line_to_normal(line_xy: Any) -> np.ndarray:
        """(…, 3) line (a, b, c) in normalized coordinates → (…, 3) unit normal: the same vector, unit."""
        return _unit_rows(np.asarray(line_xy, dtype=float))

    @staticmethod
    def normal_through(xy1: Any, xy2: Any) -> np.ndarray:
        """(k, 3) unit normals of the lines through normalized points ``xy1`` and ``xy2`` (each (k, 2)),
        oriented so that n = (x1, y1, 1) × (x2, y2, 1) / ‖·‖."""
        a = _as_points(xy1, 2, "xy1")
        b = _as_points(xy2, 2, "xy2")
        ha = np.column_stack([a, np.ones(len(a))])
        hb = np.column_stack([b, np.ones(len(b))])
        return _unit_rows(np.cross(ha, hb))

    def normal_through_pixels(self, px1: Any, px2: Any) -> np.ndarray:
        """(k, 3) unit normals of the lines through real-image pixels ``px1`` and ``px2`` (undistorted first)."""
        return self.normal_through(self.normalize(px1), self.normalize(px2))

    def conditioning_matrix(self) -> np.ndarray:
        """(3, 3) T mapping homogeneous pixels to paper 003 §2.1's conditioned pixel frame: origin at the
        image centre, unit = half the image diagonal, so coordinates lie in about [−1, 1]."""
        s = 0.5 * math.hypot(self.width, self.height)
        c_u, c_v = (self.width - 1) / 2.0, (self.height - 1) / 2.0
        return np.array([[1.0 / s, 0.0, -c_u / s], [0.0, 1.0 / s, -c_v / s], [0.0, 0.0, 1.0]])

    def normal_to_border_points(self, n_cam: Any) -> np.ndarray:
        """(…, 3) normals → (…, 2, 2) the two pixels where the (undistorted) image line crosses the
        image border (paper 003 §5.1: an edge is measured by these two points). Rows are NaN for a line
        that misses the image. The two points are ordered along the direction ``n × z``."""
        line = self.normal_to_pixel_line(n_cam)
        return line_border_points(line, self.width, self.height)

    def border_points_to_normal(self, pts_px: Any) -> np.ndarray:
        """(…, 2, 2) two pixel points of each line (undistorted image) → (…, 3) unit normals, the
        inverse of :meth:`normal_to_border_points` (same orientation)."""
        p = np.asarray(pts_px, dtype=float)
        ones = np.ones((*p.shape[:-1], 1))
        h = np.concatenate([p, ones], axis=-1) @ self.K_inv.T  # normalized homogeneous points
        return _unit_rows(np.cross(h[..., 0, :], h[..., 1, :]))

    def sample_line_px(self, n_cam: Any, count: int, margin_px: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Points of the real (distorted) image of the line with normal ``n_cam`` (3,).

        Samples ``count`` points evenly along the undistorted line's visible chord (its segment inside
        the image), then distorts them. Returns (px (m, 2), xy (m, 2)): pixels inside the image and
        their normalized coordinates, m ≤ count (points the distortion pushes out are dropped).
        """
        n = np.asarray(n_cam, dtype=float).reshape(3)
        ends = self.normal_to_border_points(n)
        if not np.all(np.isfinite(ends)):
            return np.zeros((0, 2)), np.zeros((0, 2))
        t = (np.arange(count) + 0.5) / count
        pts = ends[0] + t[:, None] * (ends[1] - ends[0])
        h = np.column_stack([pts, np.ones(count)]) @ self.K_inv.T
        xy = h[:, :2] / h[:, 2:3]
        px = self.denormalize(xy)
        keep = self.in_image(px, margin_px)
        return px[keep], xy[keep]


def line_border_points(line_px: Any, width: int, height: int) -> np.ndarray:
    """(…, 3) pixel lines (a, b, c) → (…, 2, 2) their entry and exit points on the border of the
    ``width`` × ``height`` image rectangle [−0.5, w−0.5] × [−0.5, h−0.5]; NaN for a line missing it.

    The points are ordered along the line direction (b, −a) (that is n × z for a line from a normal n).
    """
    line = np.asarray(line_px, dtype=float)
    shape = line.shape[:-1]
    L = line.reshape(-1, 3)
    a, b, c = L[:, 0], L[:, 1], L[:, 2]
    lo_u, hi_u, lo_v, hi_v = -0.5, width - 0.5, -0.5, height - 0.5
    # A point on the line (closest to the image centre) and the line direction.
    norm2 = a * a + b * b
    uc, vc = (lo_u + hi_u) / 2.0, (lo_v + hi_v) / 2.0
    with np.errstate(invalid="ignore", divide="ignore"):
        dist = (a * uc + b * vc + c) / norm2
        p0u, p0v = uc - a * dist, vc - b * dist
        du, dv = b / np.sqrt(norm2), -a / np.sqrt(norm2)
        # Liang–Barsky clipping of the infinite line p0 + t d against the rectangle.
        t_lo = np.full(len(L), -np.inf)
        t_hi = np.full(len(L), np.inf)
        for d, p, lo, hi in ((du, p0u, lo_u, hi_u), (dv, p0v, lo_v, hi_v)):
            par = np.abs(d) < 1e-15
            t1 = (lo - p) / np.where(par, 1.0, d)
            t2 = (hi - p) / np.where(par, 1.0, d)
            tmin = np.where(par, np.where((p >= lo) & (p <= hi), -np.inf, np.inf), np.minimum(t1, t2))
            tmax = np.where(par, np.where((p >= lo) & (p <= hi), np.inf, -np.inf), np.maximum(t1, t2))
            t_lo = np.maximum(t_lo, tmin)
            t_hi = np.minimum(t_hi, tmax)
        out = np.stack(
            [
                np.stack([p0u + t_lo * du, p0v + t_lo * dv], -1),
                np.stack([p0u + t_hi * du, p0v + t_hi * dv], -1),
            ],
            axis=1,
        )
    miss = ~(t_hi > t_lo) | ~np.isfinite(t_lo) | ~np.isfinite(t_hi)
    out[miss] = np.nan
    return out.reshape((*shape, 2, 2))
