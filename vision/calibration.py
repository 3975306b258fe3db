"""Camera intrinsic calibration from views of a chessboard or a circle grid (``cv2.calibrateCamera``).

The result is a :class:`~jointfree.vision.camera_model.CameraModel` (K and OpenCV's 5 distortion
coefficients k1 k2 p1 p2 k3) with its RMS reprojection error overall and per view, the standard
deviations OpenCV estimates for the intrinsics, and the views that were refused and why. It is written
as a camera TOML (``[intrinsics]`` table, see :meth:`CameraModel.from_file`) that the rest of the project
reads.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeAlias

import cv2
import numpy as np

from jointfree.errors import CalibrationError
from jointfree.vision.camera_model import CameraModel
from jointfree.vision.pattern_pose import Chessboard, CircleGrid, detect_chessboard, detect_circle_grid

CalibrationPattern: TypeAlias = Chessboard | CircleGrid
MIN_VIEWS = 3


@dataclass
class CalibrationResult:
    """Intrinsics and how well they fit.

    Attributes:
        camera: the calibrated model.
        rms_px: RMS reprojection error over all points, px.
        per_view_rms_px: RMS reprojection error of each used view, px.
        views: names of the used views (file names or indices).
        rejected: (view, reason) for every view left out.
        std: standard deviations of fx, fy, cx, cy (px) and k1, k2, p1, p2, k3 (OpenCV's estimate).
        cam_T_pattern: (n_views, 4, 4) the pattern pose of each used view.
    """

    camera: CameraModel
    rms_px: float
    per_view_rms_px: list[float]
    views: list[str]
    rejected: list[tuple[str, str]] = field(default_factory=list)
    std: dict[str, float] = field(default_factory=dict)
    cam_T_pattern: np.ndarray | None = None

    @property
    def n_views(self) -> int:
        return len(self.views)

    def to_json_dict(self) -> dict[str, Any]:
        cam = self.camera
        return {
            "fx": cam.fx,
            "fy": cam.fy,
            "cx": cam.cx,
            "cy": cam.cy,
            "dist": [float(v) for v in cam.dist],
            "width": cam.width,
            "height": cam.height,
            "rms_px": self.rms_px,
            "per_view_rms_px": list(self.per_view_rms_px),
            "n_views": self.n_views,
            "views": list(self.views),
            "rejected": [{"view": v, "reason": r} for v, r in self.rejected],
            "std": dict(self.std),
        }

    def to_toml(self) -> str:
        """A camera config: a comment header with the fit quality, then the ``[intrinsics]`` table."""
        head = [
            "# Camera intrinsics from `jointfree camera calibrate` (cv2.calibrateCamera).",
            f"# {self.n_views} views, RMS reprojection error {self.rms_px:.4f} px "
            f"(worst view {max(self.per_view_rms_px):.4f} px).",
        ]
        if self.std:
            head.append(
                "# std: "
                + ", ".join(f"{k} {v:.4g}" for k, v in self.std.items() if k in ("fx", "fy", "cx", "cy"))
            )
        return "\n".join(head) + "\n" + self.camera.to_toml("intrinsics")

    def write_toml(self, path: str | Path) -> Path:
        p = Path(path)
        try:
            p.write_text(self.to_toml())
        except OSError as exc:
            raise CalibrationError(f"cannot write the camera file {p}: {exc}") from None
        return p


def calibrate_points(
    object_points: Sequence[np.ndarray],
    image_points: Sequence[np.ndarray],
    image_size: tuple[int, int],
    *,
    views: Sequence[str] | None = None,
    flags: int = 0,
) -> CalibrationResult:
    """Calibrate from per-view correspondences: object (k_i, 3) m, image (k_i, 2) px; ``image_size``
    (width, height) px. Raises :class:`CalibrationError` with fewer than 3 views or a failed solve."""
    n = len(object_points)
    if n != len(image_points):
        raise CalibrationError(f"{n} object point sets but {len(image_points)} image point sets")
    if n < MIN_VIEWS:
        raise CalibrationError(f"calibration needs at least {MIN_VIEWS} views with the pattern, got {n}")
    obj = [np.asarray(o, dtype=np.float32).reshape(-1, 3) for o in object_points]
    img = [np.asarray(i, dtype=np.float32).reshape(-1, 2) for i in image_points]
    w, h = int(image_size[0]), int(image_size[1])
    try:
        rms, K, dist, rvecs, tvecs, std_in, _std_ex, per_view = cv2.calibrateCameraExtended(  # type: ignore[call-overload]
            obj, img, (w, h), None, None, flags=flags
        )
    except cv2.error as exc:
        raise CalibrationError(
            f"cv2.calibrateCamera failed: {exc.msg.strip() if hasattr(exc, 'msg') else exc}"
        ) from None
    dist = np.asarray(dist, dtype=float).ravel()
    dist5 = np.zeros(5)
    dist5[: min(5, dist.size)] = dist[:5]
    if not (math.isfinite(rms) and np.all(np.isfinite(K)) and np.all(np.isfinite(dist5))):
        raise CalibrationError("cv2.calibrateCamera returned a non-finite solution (degenerate views?)")
    camera = CameraModel(K, dist5, w, h)
    s = np.asarray(std_in, dtype=float).ravel()
    names = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
    std = {k: float(v) for k, v in zip(names, s[: len(names)]) if math.isfinite(float(v))}
    poses = np.stack([_pose(r, t) for r, t in zip(rvecs, tvecs)])
    return CalibrationResult(
        camera=camera,
        rms_px=float(rms),
        per_view_rms_px=[float(v) for v in np.asarray(per_view).ravel()],
        views=list(views) if views is not None else [str(i) for i in range(n)],
        std=std,
        cam_T_pattern=poses,
    )


def _pose(rvec: Any, tvec: Any) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=float).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, dtype=float).reshape(3)
    return T


def detect_views(
    images: Sequence[str | Path], pattern: CalibrationPattern
) -> tuple[list[np.ndarray], list[str], list[tuple[str, str]], tuple[int, int]]:
    """Read and detect: (image points per found view, their names, rejected (name, reason), (w, h)).

    Raises :class:`CalibrationError` when no image can be read or the sizes differ.
    """
    found: list[np.ndarray] = []
    names: list[str] = []
    rejected: list[tuple[str, str]] = []
    size: tuple[int, int] | None = None
    if not images:
        raise CalibrationError("no images given")
    for path in images:
        name = str(path)
        if not Path(path).is_file():
            rejected.append((name, "no such file"))
            continue
        img = cv2.imread(name, cv2.IMREAD_GRAYSCALE)
        if img is None:
            rejected.append((name, "not an image OpenCV can read"))
            continue
        this = (img.shape[1], img.shape[0])
        if size is None:
            size = this
        elif this != size:
            raise CalibrationError(
                f"{name} is {this[0]}×{this[1]} but the first image is {size[0]}×{size[1]}"
            )
        if isinstance(pattern, Chessboard):
            pts = detect_chessboard(img, pattern.cols, pattern.rows)
        else:
            pts = detect_circle_grid(img, pattern)
        if pts is None:
            rejected.append((name, f"{_describe(pattern)} not found"))
            continue
        found.append(pts)
        names.append(name)
    if size is None:
        reasons = "; ".join(f"{n}: {r}" for n, r in rejected[:3])
        raise CalibrationError(f"none of the {len(images)} images could be read ({reasons})")
    return found, names, rejected, size


def _describe(pattern: CalibrationPattern) -> str:
    if isinstance(pattern, Chessboard):
        return f"chessboard {pattern.cols}×{pattern.rows}"
    kind = "asymmetric circle grid" if pattern.asymmetric else "circle grid"
    return f"{kind} {pattern.cols}×{pattern.rows}"


def calibrate_images(
    images: Sequence[str | Path], pattern: CalibrationPattern, *, flags: int = 0
) -> CalibrationResult:
    """Detect ``pattern`` in each image file and calibrate. Views without the pattern are reported in
    ``rejected``; fewer than 3 usable views is a :class:`CalibrationError` naming why."""
    found, names, rejected, size = detect_views(images, pattern)
    if len(found) < MIN_VIEWS:
        why = f"{_describe(pattern)} found in {len(found)} of {len(images)} images"
        if rejected:
            why += (
                " ("
                + "; ".join(f"{Path(n).name}: {r}" for n, r in rejected[:4])
                + (" …" if len(rejected) > 4 else "")
                + ")"
            )
        raise CalibrationError(f"calibration needs at least {MIN_VIEWS} views with the pattern: {why}")
    obj = pattern.object_points()
    res = calibrate_points([obj] * len(found), found, size, views=names, flags=flags)
    res.rejected = rejected
    return res


@dataclass
class LeaveOneOut:
    """Intrinsics stability: each view left out in turn.

    Attributes:
        max_delta: largest change of fx, fy, cx, cy (px) and of k1..k3 against the full calibration.
        rms_px: RMS of each leave-one-out calibration.
        worst_view: the view whose removal changes the intrinsics most (by max |Δ| of fx, fy, cx, cy).
    """

    max_delta: dict[str, float]
    rms_px: list[float]
    worst_view: str


def leave_one_out(
    image_points: Sequence[np.ndarray],
    object_points: np.ndarray,
    image_size: tuple[int, int],
    views: Sequence[str],
    full: CalibrationResult,
    *,
    flags: int = 0,
) -> LeaveOneOut:
    """Recalibrate without each view and measure how far the intrinsics move."""
    keys = ("fx", "fy", "cx", "cy")
    ref = np.array([full.camera.fx, full.camera.fy, full.camera.cx, full.camera.cy])
    deltas, rmss, dist_d = [], [], []
    for k in range(len(image_points)):
        pts = [p for i, p in enumerate(image_points) if i != k]
        r = calibrate_points([object_points] * len(pts), pts, image_size, flags=flags)
        vals = np.array([r.camera.fx, r.camera.fy, r.camera.cx, r.camera.cy])
        deltas.append(np.abs(vals - ref))
        dist_d.append(np.abs(r.camera.dist - full.camera.dist))
        rmss.append(r.rms_px)
    D = np.array(deltas)
    out = {k: float(D[:, i].max()) for i, k in enumerate(keys)}
    Dd = np.array(dist_d)
    out.update({k: float(Dd[:, i].max()) for i, k in enumerate(("k1", "k2", "p1", "p2", "k3"))})
    worst = int(np.argmax(D.max(axis=1)))
    return LeaveOneOut(out, rmss, str(views[worst]))
