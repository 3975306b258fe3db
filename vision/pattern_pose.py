"""Pose of a planar pattern in the camera frame: chessboard, circle grid, AprilTag (tag36h11).

Detection is OpenCV's (``findChessboardCornersSB`` / ``findChessboardCorners`` + ``cornerSubPix``,
``findCirclesGrid`` with a tunable blob detector, ``cv2.aruco.ArucoDetector``); the pose is
``cv2.solvePnP`` (IPPE for a plane, or iterative) refined by Levenberg–Marquardt
(``cv2.solvePnPRefineLM``), and comes with its RMS reprojection error and, from the Jacobian of the
reprojection (``cv2.projectPoints``), a first-order covariance of (rotation vector, translation).

Pattern frames follow :class:`jointfree.vision.camera_setup.PatternSpec` (OpenCV's convention, so that
``solvePnP`` gives ``cam_T_pattern`` directly): origin at the centre of the pattern, x to the right and y
down as a viewer facing the print reads it, z = x × y into the plate. An AprilTag's frame is the
same at the tag's centre, its corners in ``cv2.aruco`` order (top-left, top-right, bottom-right,
bottom-left of the printed tag).

Frame conventions of paper 000 eqs 16–17 (the sensor fixed frame f and mobile frame m):

* eye-to-hand: the camera is the fixed frame and the pattern the mobile one: ``f_T_m = cam_T_pattern``;
* eye-in-hand: the pattern is fixed and the camera moves with the platform: ``f_T_m = cam_T_pattern⁻¹``.

:func:`sensor_pose` implements both; :func:`base_T_platform_from_pattern` adds known mounting transforms.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeAlias

import cv2
import numpy as np

from jointfree.errors import CameraError, TrackingLost
from jointfree.numba_kernels import as_f64
from jointfree.vision.camera_model import CameraModel
from jointfree.vision.features import Measurement

MOUNTS = ("eye_to_hand", "eye_in_hand")


# -- pattern descriptions ---------------------------------------------------------------------
@dataclass(frozen=True)
class Chessboard:
    """``cols`` × ``rows`` inner corners (OpenCV ``patternSize``), squares of ``square_m`` m."""

    cols: int
    rows: int
    square_m: float

    def object_points(self) -> np.ndarray:
        """(cols·rows, 3) inner corners in the pattern frame, m, row by row (OpenCV's order). A new
        array each call (made once per board: the loop asks every frame)."""
        return _chessboard_points(self.cols, self.rows, self.square_m).copy()


@functools.lru_cache(maxsize=32)
def _chessboard_points(cols: int, rows: int, square_m: float) -> np.ndarray:
    j, i = np.meshgrid(np.arange(cols), np.arange(rows))
    x = (j.ravel() - (cols - 1) / 2.0) * square_m
    y = (i.ravel() - (rows - 1) / 2.0) * square_m
    return np.column_stack([x, y, np.zeros_like(x)])


@dataclass(frozen=True)
class CircleGrid:
    """``cols`` × ``rows`` circles ``spacing_m`` apart; ``asymmetric`` for OpenCV's staggered grid
    (then ``spacing_m`` is the distance between neighbours on a diagonal's half, OpenCV's convention:
    circle (i, j) at ((2j + i mod 2)·s, i·s))."""

    cols: int
    rows: int
    spacing_m: float
    asymmetric: bool = False
    dark_blobs: bool = True

    def object_points(self) -> np.ndarray:
        """(cols·rows, 3) circle centres in the pattern frame, m, in ``findCirclesGrid`` order."""
        j, i = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        x = (2 * j + i % 2).ravel() * self.spacing_m if self.asymmetric else j.ravel() * self.spacing_m
        y = i.ravel() * self.spacing_m
        pts = np.column_stack([x, y, np.zeros_like(x, dtype=float)]).astype(float)
        pts[:, :2] -= pts[:, :2].mean(axis=0)
        return pts


@dataclass(frozen=True)
class AprilTags:
    """AprilTags of one family (default tag36h11) of side ``tag_size_m`` (the black square, as
    ``cv2.aruco`` and ViSP measure it). ``layout`` maps tag id → pattern_T_tag (4, 4) for a multi-tag
    board; without it each tag is its own pattern (:func:`detect_apriltags` + :func:`tag_poses`)."""

    tag_size_m: float
    family: str = "DICT_APRILTAG_36h11"
    layout: dict[int, np.ndarray] = field(default_factory=dict)

    def tag_object_points(self) -> np.ndarray:
        """(4, 3) corners of one tag in its own frame, ``cv2.aruco`` order."""
        s = self.tag_size_m / 2.0
        return np.array([[-s, -s, 0.0], [s, -s, 0.0], [s, s, 0.0], [-s, s, 0.0]])


Pattern: TypeAlias = Chessboard | CircleGrid | AprilTags


def pattern_from_spec(spec: Any) -> Pattern:
    """A :class:`jointfree.vision.camera_setup.PatternSpec` (chessboard or apriltag) → a pattern here."""
    kind = getattr(spec, "kind", None)
    if kind == "chessboard":
        return Chessboard(int(spec.cols), int(spec.rows), float(spec.square_m))
    if kind == "apriltag":
        return AprilTags(float(spec.tag_size_m), layout={int(spec.tag_id): np.eye(4)})
    raise CameraError(f"pattern pose: no pattern to detect (kind {kind!r})")


# -- results ----------------------------------------------------------------------------------
@dataclass
class PatternPose:
    """A pattern pose and how good it is.

    Attributes:
        cam_T_pattern: (4, 4) pattern frame in the camera frame, m.
        reprojection_error_px: RMS distance between detected and reprojected points, px.
        n_points: points used.
        image_points: (k, 2) detected points, px.
        object_points: (k, 3) the same points in the pattern frame, m.
        covariance: (6, 6) first-order covariance of (rotation vector (rad), translation (m)) from the
            reprojection Jacobian and the residual variance, or None when under-determined.
        ids: tag ids used (AprilTags), else empty.
    """

    cam_T_pattern: np.ndarray
    reprojection_error_px: float
    n_points: int
    image_points: np.ndarray
    object_points: np.ndarray
    covariance: np.ndarray | None = None
    ids: list[int] = field(default_factory=list)

    @property
    def position_std_m(self) -> np.ndarray | None:
        """(3,) standard deviations of the translation, m (from :attr:`covariance`)."""
        return None if self.covariance is None else np.sqrt(np.diag(self.covariance)[3:])

    @property
    def rotation_std_rad(self) -> np.ndarray | None:
        """(3,) standard deviations of the rotation vector, rad."""
        return None if self.covariance is None else np.sqrt(np.diag(self.covariance)[:3])

    def to_measurement(self, timestamp_s: float) -> Measurement:
        q = {"pattern_points": float(self.n_points), "pattern_rms_px": self.reprojection_error_px}
        if self.covariance is not None:
            c = self.covariance
            # np.trace(c[3:, 3:]) summed as numpy does (from 0, in order), without its cost.
            q["pattern_pos_std_m"] = math.sqrt(0.0 + float(c[3, 3]) + float(c[4, 4]) + float(c[5, 5]))
        return Measurement(
            timestamp_s=float(timestamp_s),
            cam_T_pattern=self.cam_T_pattern.copy(),
            quality=q,
            reprojection_error_px=self.reprojection_error_px,
        )


# -- detection --------------------------------------------------------------------------------
def _grey(image: Any) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    elif img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim != 2 or img.size == 0:
        raise CameraError(f"pattern detection: expected a grey H×W image, got shape {img.shape}")
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    if not (img.flags.writeable and img.flags.c_contiguous):
        # The compiled board checks take one array layout: a read-only or strided frame (np.frombuffer,
        # a crop) would compile a second variant mid-run (seconds). A copy only for such frames.
        img = np.array(img, order="C") if not img.flags.writeable else np.ascontiguousarray(img)
    return img


def detect_chessboard(
    image: Any, cols: int, rows: int, *, sector_based: bool = False, locate: bool = False
) -> np.ndarray | None:
    """Inner corners (cols·rows, 2), px, or None when the board is not found.

    Default: ``findChessboardCorners`` (on a 2× enlarged image, then ``findChessboardCornersSB``, when
    the board is too small) then ``cornerSubPix`` (window sized to the squares, at most 23×23 px);
    ``sector_based`` uses
    ``findChessboardCornersSB`` (more robust to blur and lighting, its own sub-pixel refinement).
    ``locate``: first look in the image's likely board regions only (:func:`_board_regions`: compact
    clusters of corner-like texture), with the same detector as a tracker's region of interest — a
    board found there is as checked as one found in the whole image; when none holds the board, the
    whole image as above. A small board in a large image (a robot's platform seen whole: squares of
    8 px in 1024×768) costs ≈ 3 ms so instead of ≈ 30 ms (``findChessboardCorners`` on the whole
    image, its thresholds guessed for a board filling it).
    """
    img = _grey(image)
    size = (int(cols), int(rows))
    if locate and not sector_based:
        for x0, y0, x1, y1, square_px in _board_regions(img, size):
            # Squares under ≈ 20 px: the 2× enlarged crop first (the classic detector fails on them at
            # full size, slowly: ≈ 30 ms of attempts on a 1024×768 frame's board for nothing).
            found = _find_in_crop(img, x0, y0, x1, y1, size, enlarged_first=square_px < 20.0)
            if found is not None:
                return _refine_corners(img, found, int(cols), int(rows))
    if sector_based:
        ok, corners = cv2.findChessboardCornersSB(
            img, size, flags=cv2.CALIB_CB_EXHAUSTIVE + cv2.CALIB_CB_ACCURACY
        )
        return np.asarray(corners, dtype=float).reshape(-1, 2) if ok else None
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH + cv2.CALIB_CB_NORMALIZE_IMAGE
    ok, corners = cv2.findChessboardCorners(img, size, flags=flags)
    if not ok:
        # A board seen small (squares of a few px, as on a robot platform): the classic detector's
        # quad finding needs more pixels; look on a 2× enlarged image, then refine at full size.
        big = cv2.resize(img, None, fx=2.0, fy=2.0, interpolation=cv2.INTER_CUBIC)
        ok, corners = cv2.findChessboardCorners(big, size, flags=flags)
        if ok:
            corners = (corners.astype(np.float64) + 0.5) / 2.0 - 0.5  # pixel centres at integers
        else:
            ok, corners = cv2.findChessboardCornersSB(img, size, flags=cv2.CALIB_CB_EXHAUSTIVE)
            if not ok:
                return None
    return _refine_corners(img, corners, int(cols), int(rows))


# The board locator's scales (see _board_regions): the corner measure on the image halved (squares of
# ≥ 5 px stay resolved), pooled over blocks of _LOCATE_BLOCK_PX image pixels.
_LOCATE_BLOCK_PX = 8
_LOCATE_MAX_REGIONS = 2


def _board_regions(img: np.ndarray, size: tuple[int, int]) -> list[tuple[int, int, int, int, float]]:
    """Where a chessboard of ``size`` (cols, rows) inner corners likely is in ``img`` (H, W) uint8: up
    to ``_LOCATE_MAX_REGIONS`` boxes (x0, y0, x1, y1, half-open, px) with a rough square size (px: the
    cluster's area over the (cols + 1)·(rows + 1) printed squares), the likeliest first; a hint only (a
    board outside them is found by the whole-image search that follows).

    A chessboard is a compact cluster of corners — both gradient directions strong in a small
    window — where a leg's limb or an outline is an edge (one direction) and a wall's texture is weak:
    ``cv2.cornerMinEigenVal`` (the structure tensor's smaller eigenvalue) on the image halved by
    area, pooled over 8×8-px blocks, the blocks above 20 % of the strongest, closed over one block
    (squares up to ≈ 16 px join up), connected; the clusters of ≥ 4 blocks, by their summed measure,
    their box grown by 16 px and a quarter of its size (the outer squares, the margin). None that
    cover most of the image (the whole-image search is as cheap)."""
    h, w = img.shape
    b = _LOCATE_BLOCK_PX
    if h < 4 * b or w < 4 * b:
        return []
    half = cv2.resize(img, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    eig = cv2.cornerMinEigenVal(half, 3)
    blocks = cv2.resize(eig, (w // b, h // b), interpolation=cv2.INTER_AREA)
    top = float(blocks.max())
    if not top > 0.0:
        return []
    strong = (blocks > 0.2 * top).astype(np.uint8)
    mask = cv2.morphologyEx(strong, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return []
    strength = np.bincount(labels.ravel(), weights=blocks.ravel(), minlength=n)
    out: list[tuple[int, int, int, int, float]] = []
    n_squares = (size[0] + 1) * (size[1] + 1)
    for i in sorted(range(1, n), key=lambda k: -strength[k]):
        bx, by, bw, bh, area = (int(v) for v in stats[i])
        if area < 4:
            continue
        gx, gy = 16 + bw * b // 4, 16 + bh * b // 4
        x0, y0 = max(bx * b - gx, 0), max(by * b - gy, 0)
        x1, y1 = min((bx + bw) * b + gx, w), min((by + bh) * b + gy, h)
        if (x1 - x0) * (y1 - y0) > 0.5 * w * h:
            continue
        out.append((x0, y0, x1, y1, b * float(np.sqrt(area / n_squares))))
        if len(out) == _LOCATE_MAX_REGIONS:
            break
    return out


def _find_in_crop(
    img: np.ndarray,
    x0: int,
    y0: int,
    x1: int,
    y1: int,
    size: tuple[int, int],
    *,
    enlarged_first: bool = False,
) -> np.ndarray | None:
    """``findChessboardCorners`` on the crop x0:x1, y0:y1 of ``img``, and on the crop enlarged 2× when
    it fails (small squares, as :func:`detect_chessboard`; ``enlarged_first``: that one first) →
    (cols·rows, 2) float64 image px, unrefined, in the detector's order, or None (not found; a crop
    under 16 px)."""
    if x1 - x0 < 16 or y1 - y0 < 16:
        return None
    crop = img[y0:y1, x0:x1]
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH + cv2.CALIB_CB_NORMALIZE_IMAGE
    c = None
    for enlarged in (True, False) if enlarged_first else (False, True):
        if enlarged:
            # Small squares: the quad finder needs more pixels (as in detect_chessboard).
            big = cv2.resize(crop, None, fx=2.0, fy=2.0, interpolation=cv2.INTER_CUBIC)
            ok, corners = cv2.findChessboardCorners(big, size, flags=flags)
            if ok:
                c = (corners.reshape(-1, 2).astype(np.float64) + 0.5) / 2.0 - 0.5  # pixel centres at integers
                break
        else:
            ok, corners = cv2.findChessboardCorners(crop, size, flags=flags)
            if ok:
                c = corners.reshape(-1, 2).astype(np.float64)
                break
    if c is None:
        return None
    c += np.array([x0, y0], dtype=np.float64)
    return c


def _grid_spacing(corners: np.ndarray, cols: int, rows: int) -> float:
    """The board's corner spacing in the image, px: the smaller of the median distances between
    neighbours along the rows and along the columns of ``corners`` (cols·rows, 2)."""
    grid = np.asarray(corners, dtype=float).reshape(int(rows), int(cols), 2)
    # np.linalg.norm(np.diff(...), axis=2) as sqrt(dx² + dy²): the same values, fewer numpy calls.
    along = grid[:, 1:] - grid[:, :-1]
    across = grid[1:] - grid[:-1]
    return min(
        _median(np.sqrt(along[..., 0] ** 2 + along[..., 1] ** 2)),
        _median(np.sqrt(across[..., 0] ** 2 + across[..., 1] ** 2)),
    )


def _median(x: np.ndarray) -> float:
    """np.median of a small array, the same value (the mean of the two middle values for an even
    count), without np.median's ~20 µs of overhead."""
    s = np.sort(x, axis=None)
    n = s.size
    return float(s[n // 2]) if n % 2 else float((s[n // 2 - 1] + s[n // 2]) / 2.0)


# cornerSubPix's stop (the last step, px) when a tracker refines its prediction (see _refine_prediction).
_TRACK_SUBPIX_EPS_PX = 1e-3


def _subpix_half(spacing: float) -> int:
    """cornerSubPix's half window for a corner spacing, px: 40 % of it, in [2, 11]."""
    return int(min(max(math.floor(0.4 * spacing), 2), 11))  # np.clip(np.floor(·), 2, 11)'s value


def _refine_corners(img: np.ndarray, corners: Any, cols: int, rows: int) -> np.ndarray:
    """``cornerSubPix`` on the full image, window sized to the squares; (cols·rows, 2) px."""
    # The refinement window must stay inside one square: a window wider than the squares converges
    # onto the wrong saddle (boards seen small, as on a robot platform). Half-size = 40 % of the spacing.
    corners = np.asarray(corners)
    half = _subpix_half(_grid_spacing(corners, cols, rows))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    corners = cv2.cornerSubPix(img, corners.astype(np.float32), (half, half), (-1, -1), criteria)
    return np.asarray(corners, dtype=float).reshape(-1, 2)


def _bilinear(img: np.ndarray, pts: np.ndarray) -> np.ndarray | None:
    """Grey levels of ``img`` (H, W) at sub-pixel points ``pts`` (..., 2) (x, y) px, bilinear; shape
    ``pts.shape[:-1]``. None when a point is not finite or not inside the image (pixel centres)."""
    h, w = img.shape
    x, y = pts[..., 0], pts[..., 1]
    if not (
        np.all(np.isfinite(pts)) and x.min() >= 0 and y.min() >= 0 and x.max() <= w - 1 and y.max() <= h - 1
    ):
        return None
    x0 = np.minimum(np.floor(x).astype(np.intp), w - 2)
    y0 = np.minimum(np.floor(y).astype(np.intp), h - 2)
    fx, fy = x - x0, y - y0
    # Index first, then convert: only the few samples, not the whole image, become float.
    top = img[y0, x0] * (1.0 - fx) + img[y0, x0 + 1] * fx
    bottom = img[y0 + 1, x0] * (1.0 - fx) + img[y0 + 1, x0 + 1] * fx
    return np.asarray(top * (1.0 - fy) + bottom * fy)


@functools.lru_cache(maxsize=32)
def _square_tables(rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`ChessboardTracker._squares`' tables for ``rows`` × ``cols`` inner squares: the parity
    (−1)^(i+j) and the number of 4-neighbours of every square, (rows, cols) float64 (read-only)."""
    i, j = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    parity = np.where((i + j) % 2 == 0, 1.0, -1.0)
    n = np.zeros((rows, cols))
    n[1:] += 1
    n[:-1] += 1
    n[:, 1:] += 1
    n[:, :-1] += 1
    parity.flags.writeable = False
    n.flags.writeable = False
    return parity, n


@functools.lru_cache(maxsize=32)
def _ring_tables(rows: int, cols: int) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """Index tables of :meth:`ChessboardTracker._ring_and_corners_agree` for ``rows`` × ``cols`` inner
    corners, over the (rows+1)×(cols+1) printed squares listed row by row: the ring — (square,
    neighbour before, neighbour after, parity ±1, side 0–3: top, bottom, left, right) for every ring
    square but a side's two ends — and per corner (i, j) in corner order the parity (−1)^(i+j) of its
    up-left square."""
    w = cols + 1
    sq, before, after, parity, side = [], [], [], [], []
    lines = (
        [(0, j) for j in range(w)],
        [(rows, j) for j in range(w)],
        [(i, 0) for i in range(rows + 1)],
        [(i, cols) for i in range(rows + 1)],
    )
    for n, line in enumerate(lines):
        for m in range(1, len(line) - 1):
            (i, j), (ib, jb), (ia, ja) = line[m], line[m - 1], line[m + 1]
            sq.append(i * w + j)
            before.append(ib * w + jb)
            after.append(ia * w + ja)
            parity.append(1.0 if (i + j) % 2 == 0 else -1.0)
            side.append(n)
    ring = (np.array(sq), np.array(before), np.array(after), np.array(parity), np.array(side))
    ci, cj = np.divmod(np.arange(rows * cols), cols)
    return ring, np.where((ci + cj) % 2 == 0, 1.0, -1.0)


def _packed_ring_tables(rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_ring_tables` for the compiled checks, in two arrays (fewer arguments to pass each
    frame): the ring as one (5, m) int64 table — square, neighbour before, neighbour after, parity
    (±1), side — and the corners' parities (rows·cols,) float64."""
    ring, corner_light = _ring_tables(rows, cols)
    sq, before, after, parity, side = ring
    table = np.stack([sq, before, after, parity.astype(np.int64), side]).astype(np.int64)
    return np.ascontiguousarray(table), np.ascontiguousarray(corner_light, dtype=np.float64)


# -- the tracking path's kernels, compiled ------------------------------------------------------
# Three small kernels (numba, compiled on first use through jointfree.numba_kernels.njit_cached): on
# the tracking path a frame's own arithmetic is a few hundred operations on 40–80 corners, where each
# numpy call costs more than its arithmetic (≈ 60 numpy calls a frame before). Each computes the same
# float64 operations in the same order as the numpy lines it replaced, so the same values bit for bit
# (hil_tests/test_pattern_pose_fast_path.py runs the numpy path against it).
# Codes of _board_checks_jit (mode 2) and of _prediction_jit: why a refinement is refused.
_OK, _NOT_FINITE, _TOO_FAR, _SQUARES, _RING = 0, 1, 2, 3, 4


def _median_sorting(a: np.ndarray) -> float:
    """The median of the finite float64 values ``a`` (m ≥ 1,) as numpy's (the mean of the middle two
    for an even m), ``a`` sorted in place by insertion — a few tens of values, and numba's np.sort
    costs seconds of compile. Compiled and inlined into the kernels (:func:`_kernel`)."""
    m = a.shape[0]
    for k in range(1, m):
        x = a[k]
        q = k
        while q > 0 and a[q - 1] > x:
            a[q] = a[q - 1]
            q -= 1
        a[q] = x
    return a[m // 2] if m % 2 else (a[m // 2 - 1] + a[m // 2]) / 2.0


def _prediction_jit(
    prev: np.ndarray,
    motion: np.ndarray,
    scale: float,
    moving: bool,
    rows: int,
    cols: int,
    width: int,
    height: int,
    pred: np.ndarray,
    pred32: np.ndarray,
) -> tuple[float, int, int]:
    """The refinement's prediction and window (step 1 of :class:`ChessboardTracker` before its
    ``cornerSubPix``): ``prev`` (rows·cols, 2) float64 px, moved on by ``scale`` × ``motion`` (same
    shape) when ``moving``, written to ``pred`` (float64) and ``pred32`` (float32, cornerSubPix's
    input), both (rows·cols, 2) → (spacing px — :func:`_grid_spacing`'s value —, cornerSubPix's half
    window :func:`_subpix_half`, code): ``_OK``; ``_TOO_FAR`` the squares too small to check (spacing
    < 4 px) or the window leaving the ``width`` × ``height`` image; ``_NOT_FINITE`` a corner not finite
    or a grid under 2 × 2 (the caller then runs the numpy lines, which decide — or raise — as before).
    The medians by :func:`_median_sorting`."""
    n = rows * cols
    finite = rows >= 2 and cols >= 2
    for k in range(n):
        for d in range(2):
            v = prev[k, d] + scale * motion[k, d] if moving else prev[k, d]
            pred[k, d] = v
            pred32[k, d] = np.float32(v)
            if not np.isfinite(v):
                finite = False
    if not finite:
        return 0.0, 0, _NOT_FINITE
    spacing = 0.0
    for axis in range(2):
        # axis 0: along the rows (corner (i, j+1) − (i, j)); 1: across them ((i+1, j) − (i, j)).
        m = rows * (cols - 1) if axis == 0 else (rows - 1) * cols
        dist = np.empty(m)
        k = 0
        for i in range(rows if axis == 0 else rows - 1):
            for j in range(cols - 1 if axis == 0 else cols):
                a = i * cols + j
                b = a + 1 if axis == 0 else a + cols
                dx = pred[b, 0] - pred[a, 0]
                dy = pred[b, 1] - pred[a, 1]
                dist[k] = np.sqrt(dx * dx + dy * dy)
                k += 1
        med = _median_sorting(dist)
        if axis == 0 or med < spacing:  # min(along, across): the first unless the second is smaller
            spacing = med
    half = int(min(max(np.floor(0.4 * spacing), 2.0), 11.0))
    lo_x, lo_y, hi_x, hi_y = pred[0, 0], pred[0, 1], pred[0, 0], pred[0, 1]
    for k in range(1, n):
        lo_x, hi_x = min(lo_x, pred[k, 0]), max(hi_x, pred[k, 0])
        lo_y, hi_y = min(lo_y, pred[k, 1]), max(hi_y, pred[k, 1])
    if (
        spacing < 4.0
        or lo_x < half + 1
        or lo_y < half + 1
        or hi_x > width - half - 2
        or hi_y > height - half - 2
    ):
        return spacing, half, _TOO_FAR
    return spacing, half, _OK


def _board_checks_jit(
    mode: int,
    img: np.ndarray,
    pts: np.ndarray,
    pred: np.ndarray,
    rows: int,
    cols: int,
    phase: float,
    thr: float,
    max_step_px: float,
    ring: np.ndarray,
    corner_light: np.ndarray,
) -> tuple[int, float, float]:
    """The refinement's checks compiled (numba; ≈ 50 numpy calls a frame as numpy): ``img`` (H, W)
    uint8, ``pts`` (rows·cols, 2) float64 px, ``thr`` = half the least contrast, ``ring`` and
    ``corner_light`` the tables of :func:`_packed_ring_tables`. By ``mode``:

    * 0 — :meth:`ChessboardTracker._squares`: → (0, phase, fraction) of the inner squares;
    * 1 — :meth:`ChessboardTracker._ring_and_corners_agree` with the given ``phase`` (±1): → (``_OK``
      or ``_RING``, phase, 0);
    * 2 — step 1's verdict on refined corners ``pts`` from ``pred`` (same shape) against the tracked
      ``phase``: → (code, squares' phase, fraction): ``_NOT_FINITE`` a corner not finite,
      ``_TOO_FAR`` one moved more than ``max_step_px`` from its prediction, ``_SQUARES`` the squares'
      phase not the tracked one or under 90 % of them alternating, ``_RING`` the ring or a corner's
      quadrants disagree, else ``_OK``.

    The same float64 operations in the same order as the numpy methods (the squares' centres' four
    corners summed left to right, their neighbours up, down, left, right; the extrapolated grid, the
    ring's and quadrants' samples, the bilinear grey levels, the signed differences), so the same
    values and decisions."""
    h, w = img.shape
    n = rows * cols
    if mode == 2:
        step2 = 0.0
        for k in range(n):
            if not (np.isfinite(pts[k, 0]) and np.isfinite(pts[k, 1])):
                return _NOT_FINITE, 0.0, 0.0
            dx, dy = pts[k, 0] - pred[k, 0], pts[k, 1] - pred[k, 1]
            d2 = dx * dx + dy * dy
            if k == 0 or d2 > step2:
                step2 = d2
        if np.sqrt(step2) > max_step_px:
            return _TOO_FAR, 0.0, 0.0
    sq_phase, sq_good = 0.0, 0.0
    if mode != 1:
        # -- the inner squares alternate (ChessboardTracker._squares) --
        R, C = rows - 1, cols - 1
        usable = R >= 2 and C >= 2
        v = np.empty((max(R, 0), max(C, 0)))
        if usable:
            for i in range(R):
                for j in range(C):
                    a, b = i * cols + j, (i + 1) * cols + j
                    cx = 0.25 * (((pts[a, 0] + pts[b, 0]) + pts[a + 1, 0]) + pts[b + 1, 0])
                    cy = 0.25 * (((pts[a, 1] + pts[b, 1]) + pts[a + 1, 1]) + pts[b + 1, 1])
                    if not (np.isfinite(cx) and np.isfinite(cy)):
                        usable = False
                        break
                    x = min(max(np.int64(np.rint(cx)), 0), w - 1)
                    y = min(max(np.int64(np.rint(cy)), 0), h - 1)
                    v[i, j] = np.float64(img[y, x])
                if not usable:
                    break
        if usable:
            m = R * C
            signed = np.empty(m)
            for i in range(R):
                for j in range(C):
                    nb, cnt = 0.0, 0.0
                    if i > 0:
                        nb, cnt = nb + v[i - 1, j], cnt + 1.0
                    if i < R - 1:
                        nb, cnt = nb + v[i + 1, j], cnt + 1.0
                    if j > 0:
                        nb, cnt = nb + v[i, j - 1], cnt + 1.0
                    if j < C - 1:
                        nb, cnt = nb + v[i, j + 1], cnt + 1.0
                    par = 1.0 if (i + j) % 2 == 0 else -1.0
                    signed[i * C + j] = (v[i, j] - nb / cnt) * par
            med = _median_sorting(signed.copy())
            sq_phase = 1.0 if med > 0 else -1.0 if med < 0 else 0.0
            good = 0
            for k in range(m):
                if signed[k] * sq_phase > thr:
                    good += 1
            sq_good = good / m
        if mode == 0:
            return _OK, sq_phase, sq_good
        if sq_phase == 0.0 or sq_phase != phase or sq_good < 0.9:
            return _SQUARES, sq_phase, sq_good
    # -- the ring and every corner's quadrants (ChessboardTracker._ring_and_corners_agree) --
    R, C = rows, cols
    e = np.empty((R + 2, C + 2, 2))
    gp = np.empty((R + 2, C + 2, 2))
    for i in range(R):
        for j in range(C):
            for d in range(2):
                e[i + 1, j + 1, d] = pts[i * C + j, d]
                gp[i + 1, j + 1, d] = pts[i * C + j, d]
    for j in range(C):
        for d in range(2):
            e[0, j + 1, d] = 2.0 * pts[j, d] - pts[C + j, d]
            e[R + 1, j + 1, d] = 2.0 * pts[(R - 1) * C + j, d] - pts[(R - 2) * C + j, d]
            gp[0, j + 1, d] = pts[j, d]
            gp[R + 1, j + 1, d] = pts[(R - 1) * C + j, d]
    for i in range(R + 2):
        for d in range(2):
            e[i, 0, d] = 2.0 * e[i, 1, d] - e[i, 2, d]
            e[i, C + 1, d] = 2.0 * e[i, C, d] - e[i, C - 1, d]
            gp[i, 0, d] = gp[i, 1, d]
            gp[i, C + 1, d] = gp[i, C, d]
    centres = np.empty((R + 1, C + 1, 2))
    for i in range(R + 1):
        for j in range(C + 1):
            for d in range(2):
                centres[i, j, d] = 0.25 * (
                    ((e[i, j, d] + e[i + 1, j, d]) + e[i, j + 1, d]) + e[i + 1, j + 1, d]
                )
    n_sq = (R + 1) * (C + 1)
    ns = n_sq + 4 * R * C
    samples = np.empty((ns, 2))
    for i in range(R + 1):
        for j in range(C + 1):
            for d in range(2):
                q = ((gp[i, j, d] + gp[i + 1, j, d]) + gp[i, j + 1, d]) + gp[i + 1, j + 1, d]
                samples[i * (C + 1) + j, d] = ((q * 0.25) + centres[i, j, d]) * 0.5
    for quad in range(4):
        di, dj = quad // 2, quad % 2
        for i in range(R):
            for j in range(C):
                for d in range(2):
                    samples[n_sq + (quad * R + i) * C + j, d] = (
                        pts[i * C + j, d] + centres[i + di, j + dj, d]
                    ) * 0.5
    # _bilinear: every sample finite and inside the image, else no decision (refused).
    for k in range(ns):
        x, y = samples[k, 0], samples[k, 1]
        if not (np.isfinite(x) and np.isfinite(y)):
            return _RING, sq_phase, sq_good
        if x < 0 or y < 0 or x > w - 1 or y > h - 1:
            return _RING, sq_phase, sq_good
    s = np.empty(ns)
    for k in range(ns):
        x, y = samples[k, 0], samples[k, 1]
        x0 = min(np.int64(np.floor(x)), w - 2)
        y0 = min(np.int64(np.floor(y)), h - 2)
        fx, fy = x - x0, y - y0
        top = np.float64(img[y0, x0]) * (1.0 - fx) + np.float64(img[y0, x0 + 1]) * fx
        bottom = np.float64(img[y0 + 1, x0]) * (1.0 - fx) + np.float64(img[y0 + 1, x0 + 1]) * fx
        s[k] = top * (1.0 - fy) + bottom * fy
    agree = np.zeros(4)
    count = np.zeros(4)
    for k in range(ring.shape[1]):
        sgn = (s[ring[0, k]] - 0.5 * (s[ring[1, k]] + s[ring[2, k]])) * (phase * ring[3, k])
        side = ring[4, k]
        count[side] += 1.0
        if sgn > thr:
            agree[side] += 1.0
    for side in range(4):
        if agree[side] < 0.5 * count[side]:
            return _RING, sq_phase, sq_good
    rc = R * C
    for k in range(rc):
        f = phase * corner_light[k]
        q0, q1 = s[n_sq + k] * f, s[n_sq + rc + k] * f
        q2, q3 = s[n_sq + 2 * rc + k] * f, s[n_sq + 3 * rc + k] * f
        if not (min(q0, q3) - max(q1, q2) > thr):
            return _RING, sq_phase, sq_good
    return _OK, sq_phase, sq_good


# The largest sum _residuals_jit adds as numpy does (one block of numpy's pairwise summation, 128
# values: 2 × 64 residual components); more points are left to numpy.
_RESIDUALS_MAX_POINTS = 64


def _residuals_jit(
    proj: np.ndarray,
    img: np.ndarray,
    reject: bool,
    rot: np.ndarray,
    tvec: np.ndarray,
    bad: np.ndarray,
    T: np.ndarray,
) -> tuple[int, float, float, bool]:
    """:func:`solve_pose`'s residual statistics and pose matrix: ``proj`` (k, 1, 2) reprojected and
    ``img`` (k, 2) detected points, float64 px; ``rot`` (3, 3) and ``tvec`` (3, 1) the pose (from
    ``cv2.Rodrigues`` and the solver) → (code, Σ r², Σ of the squared residual components, finite),
    with ``T`` (4, 4) filled with the pose matrix ([R t; 0 0 0 1]; finite: every entry finite) and ``bad`` (k,) bool with the outliers: ``reject``, the points beyond 3 σ (σ = 1.4826 ×
    the median residual) and 0.5 px. code: the outliers' count, or −1 when a residual is not finite
    or k > ``_RESIDUALS_MAX_POINTS`` (the caller then runs the numpy lines; ``T`` is filled anyway).
    The sums as numpy adds ≤ 128 float64 (``r2.sum()``, ``np.sum(res**2)``: eight partial sums, then
    the rest in order), so the same values bit for bit."""
    finite = True
    for i in range(4):
        for j in range(4):
            if i == 3:
                T[i, j] = 1.0 if j == 3 else 0.0
            else:
                T[i, j] = rot[i, j] if j < 3 else tvec[i, 0]
                if not np.isfinite(T[i, j]):
                    finite = False
    k = img.shape[0]
    r2 = np.empty(k)
    sq = np.empty(2 * k)
    for i in range(k):
        bad[i] = False
    if k > _RESIDUALS_MAX_POINTS:
        return -1, 0.0, 0.0, finite
    for i in range(k):
        rx = proj[i, 0, 0] - img[i, 0]
        ry = proj[i, 0, 1] - img[i, 1]
        sq[2 * i] = rx * rx
        sq[2 * i + 1] = ry * ry
        r2[i] = rx * rx + ry * ry
        if not np.isfinite(r2[i]):
            return -1, 0.0, 0.0, finite
    n_bad = 0
    if reject:
        r = np.sqrt(r2)
        med = _median_sorting(r.copy())
        t = 3.0 * 1.4826 * med
        limit = t if t > 0.5 else 0.5  # max(0.5, t)
        for i in range(k):
            if r[i] > limit:
                bad[i] = True
                n_bad += 1
    sums = np.zeros(2)
    for which in range(2):
        a = r2 if which == 0 else sq
        n = k if which == 0 else 2 * k
        if n < 8:
            res = 0.0
            for i in range(n):
                res += a[i]
        else:
            r0, r1, r2_, r3 = a[0], a[1], a[2], a[3]
            r4, r5, r6, r7 = a[4], a[5], a[6], a[7]
            i = 8
            while i < n - (n % 8):
                r0, r1, r2_, r3 = r0 + a[i], r1 + a[i + 1], r2_ + a[i + 2], r3 + a[i + 3]
                r4, r5, r6, r7 = r4 + a[i + 4], r5 + a[i + 5], r6 + a[i + 6], r7 + a[i + 7]
                i += 8
            res = ((r0 + r1) + (r2_ + r3)) + ((r4 + r5) + (r6 + r7))
            while i < n:
                res += a[i]
                i += 1
        sums[which] = res
    return n_bad, sums[0], sums[1], finite


_KERNELS: dict[str, Any] = {}
_KERNEL_SOURCES: dict[str, Callable[..., Any]] = {
    "prediction": _prediction_jit,
    "checks": _board_checks_jit,
    "residuals": _residuals_jit,
}


def warm_tracking_kernels() -> None:
    """Compile (or load from numba's cache: ≈ 10 ms each) the tracking path's three kernels and run
    them once on a tiny input — idempotent. Called when a :class:`ChessboardTracker` is made; a loop
    that makes its tracker within its first frame (:func:`measure_pattern`) calls this before it starts
    (the simulated camera does, for the frames it renders), so that no frame pays it."""
    if len(_KERNELS) == len(_KERNEL_SOURCES):
        return
    img = np.zeros((8, 8), np.uint8)
    pts = np.zeros((9, 2))
    ring, corner_light = _packed_ring_tables(3, 3)
    _kernel("checks")(0, img, pts, pts, 3, 3, 1.0, 10.0, 1.0, ring, corner_light)
    _kernel("prediction")(pts, pts, 1.0, True, 3, 3, 8, 8, np.empty((9, 2)), np.empty((9, 2), np.float32))
    _kernel("residuals")(
        np.zeros((9, 1, 2)), pts, True, np.eye(3), np.zeros((3, 1)), np.empty(9, np.bool_), np.empty((4, 4))
    )


def _kernel(name: str) -> Any:
    """The compiled kernel ``prediction`` (:func:`_prediction_jit`), ``checks``
    (:func:`_board_checks_jit`) or ``residuals`` (:func:`_residuals_jit`), through
    :func:`jointfree.numba_kernels.njit_cached` on first use (numba imported then: only the tracking
    path needs it)."""
    fn = _KERNELS.get(name)
    if fn is None:
        import numba

        from jointfree.numba_kernels import njit_cached

        global _median_sorting
        if not isinstance(_median_sorting, numba.core.registry.CPUDispatcher):
            # The kernels call it: compiled too, and inlined (they resolve it at compile time).
            _median_sorting = njit_cached(inline="always", error_model="numpy")(_median_sorting)
        fn = njit_cached(error_model="numpy")(_KERNEL_SOURCES[name])
        _KERNELS[name] = fn
    return fn


class ChessboardTracker:
    """Chessboard detection along an image sequence, cheapest first:

    1. **refinement** (``refine``): the previous frame's corners moved on by their last frame-to-frame
       motion (constant velocity, scaled by the ratio of the frame intervals when timestamps are given;
       only while the corners were tracked — after a full-frame detection the prediction is the last
       corners) are refined by ``cornerSubPix`` on this frame directly — no detection — and kept only
       if they still are the board, every one of these holding:

       * every corner moved less than ``max_step`` of the corner spacing from its prediction (a corner
         that jumped to a neighbouring saddle moved about a spacing);
       * the inner squares alternate dark and light (at least ``min_contrast_dn`` / 2 from their
         neighbours' mean, on 90 % of them: not a texture, not a flat wall) with the phase the board
         had in the last frame (a grid one square off along a row or a column has the other phase);
       * the **ring** of printed squares just outside the corner grid (the board's outermost squares:
         (cols+1)×(rows+1) squares are printed, the inner corners see (cols−1)×(rows−1) of them;
         sampled a quarter square outside the grid) alternates with that phase on at least half of
         each of its four sides. A grid shifted by a whole number of squares with the same phase
         (diagonally, or two along a row) has one side of its ring on the white margin, not
         alternating. (A print without whole outer squares beyond the inner corners is refused —
         detected every frame, never refined wrongly);
       * at **every corner** the four quadrants (sampled half-way to the four adjacent squares'
         centres) alternate with that phase, the lighter pair at least ``min_contrast_dn`` / 2 above
         the darker: a corner covered by something (a leg over the plate) has no saddle for
         ``cornerSubPix`` to find, and its refined position would be a guess — the detection decides;
       * every sample lies inside the image.
    2. **region of interest**: ``findChessboardCorners`` on a crop around the previous corners (on a 2×
       enlarged crop when the squares are small — a full detection, so a board found there is as
       checked as one found in the whole frame);
    3. **the whole image** (:func:`detect_chessboard` with ``locate``: its likely board regions first,
       then all of it) when both fail.

    The corner order is kept from frame to frame (the detector may list a board from either end): a
    detection in the region of interest takes the order that moved least from the previous corners. A
    detection in the whole image (3, the previous corners lost or refused) is not tracked: for a board
    with ``cols + rows`` odd the squares' phase fixes its order absolutely (the reversed list has the
    other phase) and a detection whose phase is not the print's (``first_square_black``) is reversed;
    otherwise (or ``first_square_black=None``) the order nearer to the previous corners is taken. Corners are refined with
    ``cornerSubPix`` on the full image, same window, every way.

    Args:
        cols, rows: inner corners (OpenCV ``patternSize``).
        grow: the region of interest is the previous corners' box grown on each side by this fraction of
            its size plus two squares (the largest motion between frames it follows).
        refine: try step 1 (False: detection in the region of interest every frame).
        max_step: step 1's bound on a corner's correction, as a fraction of the corner spacing.
        min_contrast_dn: step 1's least difference between neighbouring squares, grey levels.
        first_square_black: the printed square diagonally outside corner 0 (the print's first square,
            pattern-frame corner (−x, −y)) is black — as :class:`~jointfree.vision.camera_setup.PatternSpec`
            and the renderer print it; None: unknown (the order then follows the previous frame only).

    Attributes:
        last: (cols·rows, 2) px, the previous frame's corners (None: none, the next frame is searched
            whole).
        lost: the last frame's board was not found (by any of the three), or its pose was refused
            (:func:`estimate_pose` resets the tracker then).
        roi_hits: frames found around the previous corners (step 1 or 2); refine_hits: by step 1.
    """

    # A prediction is scaled by at most this ratio of frame intervals (a few dropped frames); beyond,
    # the motion is too uncertain to extrapolate and the refinement's step check would refuse anyway.
    _MAX_DT_RATIO = 4.0

    def __init__(
        self,
        cols: int,
        rows: int,
        *,
        grow: float = 0.5,
        refine: bool = True,
        max_step: float = 0.3,
        min_contrast_dn: float = 20.0,
        first_square_black: bool | None = True,
    ) -> None:
        self.cols, self.rows = int(cols), int(rows)
        self.grow = float(grow)
        self.refine = bool(refine)
        self.max_step = float(max_step)
        self.min_contrast_dn = float(min_contrast_dn)
        # The print's phase in _squares' sign convention (+1: the squares of even i + j are the light
        # ones), or 0 when it does not fix the corner order (cols + rows even) or is unknown.
        odd = (self.cols + self.rows) % 2 == 1
        self._print_phase = (
            0.0 if first_square_black is None or not odd else (-1.0 if first_square_black else 1.0)
        )
        self.last: np.ndarray | None = None
        self.lost = False
        self.roi_hits = 0
        self.refine_hits = 0
        # The corners' last frame-to-frame motion (cols·rows, 2) px, the corners it led to (the motion
        # is used only while ``last`` is still those corners) and the frame interval it took, s (None:
        # no timestamps).
        self._motion: tuple[np.ndarray, np.ndarray, float | None] | None = None
        self._last_t: float | None = None
        # The phase of the squares' dark/light alternation in corner order (see _squares), of ``last``.
        self._phase = 0.0
        # The numpy checks instead of the compiled ones (the equivalence test only).
        self._reference_checks = False
        self._ring_tables = _packed_ring_tables(self.rows, self.cols)  # the compiled checks' tables
        warm_tracking_kernels()

    def reset(self) -> None:
        """Forget the previous corners (the next frame is searched whole)."""
        self.last = None
        self._motion = None
        self._last_t = None
        self._phase = 0.0

    def detect(self, image: Any, timestamp_s: float | None = None) -> np.ndarray | None:
        """Inner corners (cols·rows, 2), px, or None when the board is not found. ``timestamp_s``: the
        frame's time, s (scales the constant-velocity prediction to the frame interval)."""
        img = _grey(image)
        prev = self.last
        t = None if timestamp_s is None else float(timestamp_s)
        pts = None
        tracked = False  # found from the previous corners (step 1 or 2), so their motion means something
        if prev is not None:
            pts = self._refine_prediction(img, prev, t) if self.refine else None
            if pts is not None:
                self.refine_hits += 1
            else:
                pts = self._detect_roi(img)  # in the order nearer to ``prev`` (tracked from it)
                if pts is not None:
                    self._phase, _ = self._squares(img, pts)
            tracked = pts is not None
        if pts is None:
            pts = detect_chessboard(img, self.cols, self.rows, locate=True)
            if pts is not None:
                pts = self._oriented(img, pts, prev)
                self._phase, _ = self._squares(img, pts)  # a detection: the phase its corner order gives
        else:
            self.roi_hits += 1
        dt = None if t is None or self._last_t is None else t - self._last_t
        self._motion = (pts - prev, pts, dt) if tracked and pts is not None and prev is not None else None
        self.last = pts
        self._last_t = t if pts is not None else None
        self.lost = pts is None
        return pts

    def _oriented(self, img: np.ndarray, pts: np.ndarray, prev: np.ndarray | None) -> np.ndarray:
        """A detection's corners in the print's order (see the class): reversed when their phase is the
        print's opposite; without a print phase, the order nearer to ``prev``."""
        if self._print_phase != 0.0:
            phase, _ = self._squares(img, pts)
            return pts[::-1].copy() if phase == -self._print_phase else pts
        if prev is not None and np.sum((pts[::-1] - prev) ** 2) < np.sum((pts - prev) ** 2):
            return pts[::-1].copy()
        return pts

    def _motion_scale(self, prev: np.ndarray, t: float | None) -> tuple[np.ndarray | None, float]:
        """The corners' last motion (cols·rows, 2) px and its scale to this frame (the ratio of this
        frame interval to that motion's, 1 without timestamps) — (None, 1) when ``prev`` was not
        tracked (no motion to extrapolate)."""
        if self._motion is None or self._motion[1] is not prev:
            return None, 1.0
        motion, _, dt_prev = self._motion
        scale = 1.0
        if t is not None and self._last_t is not None and dt_prev is not None and dt_prev > 0.0:
            scale = min(max((t - self._last_t) / dt_prev, 0.0), self._MAX_DT_RATIO)  # np.clip's value
        return motion, scale

    def _prediction(self, prev: np.ndarray, t: float | None) -> np.ndarray:
        """Where the corners ``prev`` should be at ``t``: moved on by their last motion, scaled by the
        ratio of this frame interval to that motion's (1 without timestamps)."""
        motion, scale = self._motion_scale(prev, t)
        return prev if motion is None else prev + scale * motion

    def _refine_prediction(
        self, img: np.ndarray, prev: np.ndarray, t: float | None = None
    ) -> np.ndarray | None:
        """Step 1: cornerSubPix from the constant-velocity prediction, checked (see the class). The
        prediction, its window and the checks compiled (:func:`_prediction_jit`,
        :func:`_board_checks_jit`: the same values as the numpy lines they replaced)."""
        motion, scale = self._motion_scale(prev, t)
        h, w = img.shape
        n = self.rows * self.cols
        prev = as_f64(prev)
        pred = np.empty((n, 2))
        pred32 = np.empty((n, 2), np.float32)  # cornerSubPix's input (and output: it refines in place)
        spacing, half, code = _kernel("prediction")(
            prev,
            prev if motion is None else as_f64(motion),
            scale,
            motion is not None,
            self.rows,
            self.cols,
            w,
            h,
            pred,
            pred32,
        )
        if code == _NOT_FINITE:
            # A corner not finite (or a grid under 2 × 2): the numpy lines decide, or raise, as before.
            spacing = _grid_spacing(pred, self.cols, self.rows)
            half = _subpix_half(spacing)
            lo, hi = pred.min(axis=0).tolist(), pred.max(axis=0).tolist()
            far = lo[0] < half + 1 or lo[1] < half + 1 or hi[0] > w - half - 2 or hi[1] > h - half - 2
            code = _TOO_FAR if spacing < 4.0 or far else _OK
        if code != _OK:
            return None  # squares too small to check, or a window leaving the image
        # Stop at a step under 1e-3 px (a detection's refinement: 1e-4): cornerSubPix converges
        # geometrically (each step ≈ a third of the last on the simulator's boards), so this leaves
        # ≲ 1e-3 px — measured ≤ 9e-4 px against 1e-4's corners on the rendered pose-servo sequence,
        # ≈ 3 % of its 0.035 px reprojection RMS (the pose ≤ 8 µm apart, its σ ≈ 130 µm; the errors
        # against the truth not larger) — for ≈ 2 fewer of its ≈ 7 iterations (≈ 50 µs a frame).
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, _TRACK_SUBPIX_EPS_PX)
        got = cv2.cornerSubPix(img, pred32, (half, half), (-1, -1), criteria)
        pts = got.reshape(-1, 2).astype(np.float64)
        verdict, _, _ = self._board_checks(2, img, pts, pred, self._phase, self.max_step * spacing)
        return pts if verdict == _OK else None

    def _board_checks(
        self, mode: int, img: np.ndarray, pts: np.ndarray, pred: np.ndarray, phase: float, max_step_px: float
    ) -> tuple[int, float, float]:
        """:func:`_board_checks_jit` in ``mode`` on this board (its size, contrast and ring tables):
        ``img`` (H, W) uint8, ``pts`` and ``pred`` (cols·rows, 2) float64 px → (code, phase, fraction)."""
        ring, corner_light = self._ring_tables
        out: tuple[int, float, float] = _kernel("checks")(
            mode,
            np.ascontiguousarray(img),
            pts,
            pred,
            self.rows,
            self.cols,
            phase,
            0.5 * self.min_contrast_dn,
            max_step_px,
            ring,
            corner_light,
        )
        return out

    def _ring_and_corners_agree(self, img: np.ndarray, pts: np.ndarray, phase: float) -> bool:
        """The ring and per-corner checks of step 1 (see the class) for corners ``pts`` (cols·rows, 2)
        px and the tracked ``phase`` (±1). False at any doubt (a sample off the image). Compiled
        (:func:`_board_checks_jit`, mode 1); ``_reference_checks``: the numpy method it replaced."""
        if self._reference_checks:
            return self._ring_and_corners_agree_reference(img, pts, phase)
        pts = as_f64(pts)  # the kernel's one layout (a read-only array would compile another variant)
        verdict, _, _ = self._board_checks(1, img, pts, pts, float(phase), 0.0)
        return bool(verdict == _OK)

    def _ring_and_corners_agree_reference(self, img: np.ndarray, pts: np.ndarray, phase: float) -> bool:
        """:meth:`_ring_and_corners_agree` in numpy (the reference of the compiled check's test)."""
        R, C = self.rows, self.cols
        g = pts.reshape(R, C, 2)
        # The corner grid extended by one corner on each side (linear extrapolation: exact for an
        # affine view, ≪ a square off for the perspectives a board is tracked in).
        e = np.empty((R + 2, C + 2, 2))
        e[1:-1, 1:-1] = g
        e[0, 1:-1] = 2.0 * g[0] - g[1]
        e[-1, 1:-1] = 2.0 * g[-1] - g[-2]
        e[:, 0] = 2.0 * e[:, 1] - e[:, 2]
        e[:, -1] = 2.0 * e[:, -2] - e[:, -3]
        # The centres of all (R+1)×(C+1) printed squares, row by row.
        centres = 0.25 * (e[:-1, :-1] + e[1:, :-1] + e[:-1, 1:] + e[1:, 1:])
        samples = np.empty(((R + 1) * (C + 1) + 4 * R * C, 2))
        # The squares sampled first: the inner ones at their centres, the ring's half-way between
        # their centre and the corner grid (a quarter square outside it): a print whose outermost
        # squares are cut short (as OpenCV's sample board's last row) still shows them there, a grid
        # a square or two off shows the margin. (The mean of a square's corners clamped to the grid
        # is its centre inside, the nearest edge's midpoint or corner on the ring.)
        gp = np.empty_like(e)  # the grid padded by repeating its border (np.pad's "edge", cheaper)
        gp[1:-1, 1:-1] = g
        gp[0, 1:-1] = g[0]
        gp[-1, 1:-1] = g[-1]
        gp[:, 0] = gp[:, 1]
        gp[:, -1] = gp[:, -2]
        squares = samples[: (R + 1) * (C + 1)].reshape(R + 1, C + 1, 2)
        np.add(gp[:-1, :-1], gp[1:, :-1], out=squares)
        squares += gp[:-1, 1:]
        squares += gp[1:, 1:]
        squares *= 0.25
        squares += centres
        squares *= 0.5
        # Then per corner (i, j) its four quadrants, half-way to the centres of squares (i, j)
        # (up-left), (i, j+1), (i+1, j) and (i+1, j+1).
        quads = samples[(R + 1) * (C + 1) :].reshape(4, R, C, 2)
        for n, (di, dj) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
            np.add(g, centres[di : di + R, dj : dj + C], out=quads[n])
        quads *= 0.5
        s = _bilinear(img, samples)
        if s is None:
            return False
        ring, corner_light = _ring_tables(R, C)
        thr = 0.5 * self.min_contrast_dn
        # Ring: each square against the mean of its two ring neighbours, signed so that + agrees with
        # the phase (square (i, j) is light when phase·(−1)^(i+j) > 0; the inner square (a, b) is
        # square (a+1, b+1) here, same parity); at least half of each side must agree.
        signed = (s[ring[0]] - 0.5 * (s[ring[1]] + s[ring[2]])) * (phase * ring[3])
        agree = np.bincount(ring[4], weights=(signed > thr).astype(float), minlength=4)
        if np.any(agree < 0.5 * np.bincount(ring[4], minlength=4)):
            return False
        # Corners: the lighter diagonal pair of quadrants above the darker by thr (k = +1: up-left and
        # down-right are the light ones).
        q = s[(R + 1) * (C + 1) :].reshape(4, R * C) * (phase * corner_light)
        return bool(np.all(np.minimum(q[0], q[3]) - np.maximum(q[1], q[2]) > thr))

    def _squares(self, img: np.ndarray, pts: np.ndarray) -> tuple[float, float]:
        """How the inner squares between the corners ``pts`` (cols·rows, 2) alternate dark and light:
        (phase, fraction). The grey level at each square's centre (the mean of its four corners) minus
        the mean of its neighbours', times (−1)^(i + j) for square (i, j) in corner order, has one sign
        on a chessboard — the phase, ±1 (0: undetermined) — and is at least ``min_contrast_dn`` / 2 in
        magnitude; fraction: the squares where both hold (legs crossing the plate may spoil a few).
        Compiled (:func:`_board_checks_jit`, mode 0); ``_reference_checks``: the numpy method it replaced."""
        if self._reference_checks:
            return self._squares_reference(img, pts)
        pts = as_f64(pts)  # the kernel's one layout (a read-only array would compile another variant)
        _, phase, good = self._board_checks(0, img, pts, pts, 0.0, 0.0)
        return float(phase), float(good)

    def _squares_reference(self, img: np.ndarray, pts: np.ndarray) -> tuple[float, float]:
        """:meth:`_squares` in numpy (the reference of the compiled check's test)."""
        g = pts.reshape(self.rows, self.cols, 2)
        centres = 0.25 * (g[:-1, :-1] + g[1:, :-1] + g[:-1, 1:] + g[1:, 1:])  # (rows−1, cols−1, 2)
        if centres.shape[0] < 2 or centres.shape[1] < 2:
            return 0.0, 0.0
        h, w = img.shape
        if not np.all(np.isfinite(centres)):
            return 0.0, 0.0
        c = np.rint(centres).astype(np.intp)
        np.clip(c, 0, np.array([w - 1, h - 1]), out=c)
        v = img[c[..., 1], c[..., 0]].astype(float)
        parity, n = _square_tables(v.shape[0], v.shape[1])
        # Each square against the mean of its (up to 4) neighbours: + for the light class (the
        # neighbours summed in this order, as before: up, down, left, right).
        nb = np.zeros_like(v)
        nb[1:] += v[:-1]
        nb[:-1] += v[1:]
        nb[:, 1:] += v[:, :-1]
        nb[:, :-1] += v[:, 1:]
        signed = (v - nb / n) * parity
        med = _median(signed)
        sign = 1.0 if med > 0 else -1.0 if med < 0 else 0.0
        good = signed * sign > 0.5 * self.min_contrast_dn
        return sign, np.count_nonzero(good) / good.size  # np.mean's value

    def _detect_roi(self, img: np.ndarray) -> np.ndarray | None:
        assert self.last is not None
        size = (self.cols, self.rows)
        spacing = _grid_spacing(self.last, self.cols, self.rows)
        lo, hi = self.last.min(axis=0), self.last.max(axis=0)
        g = self.grow * (hi - lo) + 2.0 * spacing
        h, w = img.shape
        x0, y0 = (int(max(np.floor(v), 0)) for v in lo - g)
        x1, y1 = int(min(np.ceil(hi[0] + g[0]) + 1, w)), int(min(np.ceil(hi[1] + g[1]) + 1, h))
        c = _find_in_crop(img, x0, y0, x1, y1, size)
        if c is None:
            return None
        # Keep the previous frame's corner order: the board listed from the other end is the reversed
        # list; take the order that moved least.
        if np.sum((c[::-1] - self.last) ** 2) < np.sum((c - self.last) ** 2):
            c = c[::-1].copy()
        return _refine_corners(img, c.astype(np.float32), self.cols, self.rows)


def blob_detector_params(
    *, min_area_px: float = 20.0, max_area_px: float = 20000.0, dark_blobs: bool = True
) -> Any:
    """``cv2.SimpleBlobDetector_Params`` for dots: area range, circularity ≥ 0.6, convexity ≥ 0.8."""
    p = cv2.SimpleBlobDetector_Params()  # type: ignore[attr-defined]
    p.filterByArea = True
    p.minArea = float(min_area_px)
    p.maxArea = float(max_area_px)
    p.filterByCircularity = True
    p.minCircularity = 0.6
    p.filterByConvexity = True
    p.minConvexity = 0.8
    p.filterByInertia = True
    p.minInertiaRatio = 0.1
    p.filterByColor = True
    p.blobColor = 0 if dark_blobs else 255
    p.minThreshold = 10
    p.maxThreshold = 245
    p.thresholdStep = 10
    return p


def detect_circle_grid(image: Any, grid: CircleGrid, *, blob_params: Any = None) -> np.ndarray | None:
    """Circle centres (cols·rows, 2), px, or None. Tries the given (or default) blob detector, then the
    same with relaxed area limits, then with the clustering algorithm."""
    img = _grey(image)
    size = (int(grid.cols), int(grid.rows))
    base = cv2.CALIB_CB_ASYMMETRIC_GRID if grid.asymmetric else cv2.CALIB_CB_SYMMETRIC_GRID
    attempts = [blob_params or blob_detector_params(dark_blobs=grid.dark_blobs)]
    attempts.append(
        blob_detector_params(min_area_px=5.0, max_area_px=img.size / 4.0, dark_blobs=grid.dark_blobs)
    )
    for params in attempts:
        detector = cv2.SimpleBlobDetector_create(params)  # type: ignore[attr-defined]
        for flags in (base, base | cv2.CALIB_CB_CLUSTERING):
            ok, centers = cv2.findCirclesGrid(img, size, flags=flags, blobDetector=detector)
            if ok:
                return np.asarray(centers, dtype=float).reshape(-1, 2)
    return None


def detect_apriltags(image: Any, family: str = "DICT_APRILTAG_36h11") -> dict[int, np.ndarray]:
    """Tags found: id → (4, 2) corners, px (``cv2.aruco`` order), AprilTag corner refinement."""
    img = _grey(image)
    if not hasattr(cv2.aruco, family):
        raise CameraError(f"AprilTag detection: unknown cv2.aruco dictionary {family!r}")
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, family))
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
    detector = cv2.aruco.ArucoDetector(dictionary, params)
    corners, ids, _ = detector.detectMarkers(img)
    if ids is None:
        return {}
    return {int(i): np.asarray(c, dtype=float).reshape(4, 2) for i, c in zip(ids.ravel(), corners)}


# -- pose -------------------------------------------------------------------------------------
def _residuals_numpy(proj: np.ndarray, img: np.ndarray, reject: bool) -> tuple[int, float, float, np.ndarray]:
    """:func:`_residuals_jit` in numpy (its fallback: residuals not finite, or more than
    ``_RESIDUALS_MAX_POINTS`` points) → (outliers' count, Σ r², Σ of the squared residual
    components, outliers (k,) bool)."""
    res = proj.reshape(-1, 2) - img
    # Squared residual per point: np.sum(res**2, axis=1)'s values (a sum of two terms).
    r2 = res[:, 0] ** 2 + res[:, 1] ** 2
    bad = np.zeros(len(r2), dtype=bool)
    if reject:
        r = np.sqrt(r2)  # np.linalg.norm(res, axis=1)'s values
        bad = r > max(0.5, 3.0 * 1.4826 * _median(r))
    return int(np.count_nonzero(bad)), float(r2.sum()), float(np.sum(res**2)), bad


def solve_pose(
    camera: CameraModel,
    object_points: Any,
    image_points: Any,
    *,
    method: str = "ippe",
    ids: list[int] | None = None,
    reject_outliers: bool = True,
) -> PatternPose:
    """cam_T_pattern from k ≥ 4 correspondences (object (k, 3) m, image (k, 2) px of the real image).

    ``method``: ``ippe`` (planar; OpenCV's IPPE, then LM) or ``iterative`` (any 3-D layout; then LM).
    ``reject_outliers``: with more than 8 points, points off by > 3 σ and > 0.5 px are dropped once and
    the pose solved again (``n_points`` says how many were used).
    Raises :class:`TrackingLost` when the points are too few or the solver fails.
    """
    obj = np.asarray(object_points, dtype=float).reshape(-1, 3)
    # C-contiguous and writable (as_f64): the residuals' kernel's one layout (no second compile).
    img = as_f64(np.asarray(image_points, dtype=float).reshape(-1, 2))
    if len(obj) != len(img):
        raise ValueError(f"solve_pose: {len(obj)} object points but {len(img)} image points")
    if len(obj) < 4:
        raise TrackingLost(f"pattern pose: {len(obj)} points, at least 4 are needed")
    if method not in ("ippe", "iterative"):
        raise ValueError(f"solve_pose: method must be 'ippe' or 'iterative', got {method!r}")
    flag = cv2.SOLVEPNP_IPPE if method == "ippe" else cv2.SOLVEPNP_ITERATIVE
    # IPPE without distortion: no coefficients rather than zeros (the same solution bit for bit — the
    # undistortion of zeros is the identity — without its pass over the points, ≈ 7 µs).
    dist = None if method == "ippe" and not camera.has_distortion else camera.dist
    ok, rvec, tvec = cv2.solvePnP(obj, img, camera.K, dist, flags=flag)
    if not ok:
        raise TrackingLost("pattern pose: cv2.solvePnP found no solution")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, camera.K, camera.dist, rvec, tvec)
    proj, jac = cv2.projectPoints(obj, rvec, tvec, camera.K, camera.dist)
    reject = reject_outliers and len(obj) > 8
    # The pose matrix now (cv2.Rodrigues has no failure to raise; the checks on it come last, as before).
    rot = cv2.Rodrigues(rvec)[0]
    bad = np.empty(len(obj), dtype=bool)
    T = np.empty((4, 4))
    n_bad, sum_r2, sum_res2, finite = _kernel("residuals")(proj, img, reject, rot, tvec, bad, T)
    if n_bad < 0:
        # A residual not finite, or more points than the kernel adds as numpy does: the numpy lines.
        n_bad, sum_r2, sum_res2, bad = _residuals_numpy(proj, img, reject)
    if n_bad:
        # Corners displaced by something in front of the pattern (a leg crossing the plate) fit
        # badly: drop points beyond 3 σ (σ from the median residual) and 0.5 px, then solve again.
        if len(obj) - n_bad < max(4, len(obj) // 2):
            raise TrackingLost(
                f"pattern pose: {n_bad} of {len(obj)} points disagree with any pose (occluded?)"
            )
        keep = ~bad
        return solve_pose(camera, obj[keep], img[keep], method=method, ids=ids, reject_outliers=False)
    rms = math.sqrt(sum_r2 / len(obj))  # np.sqrt(np.mean(r2))'s value, without np.mean's cost
    cov = None
    dof = 2 * len(obj) - 6
    if dof > 0:
        J = jac[:, :6]  # d(projection)/d(rvec, tvec)
        sigma2 = sum_res2 / dof
        JtJ = J.T @ J
        # One SVD of the 6×6 JtJ for both its conditioning and its inverse: cv2.invert's DECOMP_SVD
        # returns the smallest singular value over the largest (1 / np.linalg.cond(JtJ), 0 when
        # singular) and the inverse from that SVD — np.linalg.svd then np.linalg.inv's values to
        # rounding (≈ 1e-16 relative × the condition number), a third of their cost (≈ 10 µs, not 33).
        inv_cond, JtJ_inv = cv2.invert(JtJ, flags=cv2.DECOMP_SVD)
        if inv_cond > 1e-12:
            JtJ_inv *= sigma2  # in place (cv2.invert's own output): JtJ_inv * sigma2's values
            cov = JtJ_inv
    if not finite or T[2, 3] <= 0:
        raise TrackingLost("pattern pose: the solution puts the pattern behind the camera")
    return PatternPose(T, rms, len(obj), img, obj, cov, list(ids or []))


def estimate_pose(
    image: Any,
    camera: CameraModel,
    pattern: Pattern,
    *,
    method: str = "ippe",
    tracker: ChessboardTracker | None = None,
    timestamp_s: float | None = None,
) -> PatternPose:
    """Detect ``pattern`` in ``image`` and return its pose; :class:`TrackingLost` when it is not found.

    For :class:`AprilTags` with a ``layout``, every visible tag of the layout contributes its four
    corners (one pose of the whole board); without a layout, the largest visible tag is used.
    ``tracker``: for a :class:`Chessboard` along a sequence, search around the previous corners first;
    when the corners it found give no pose (:class:`TrackingLost` from :func:`solve_pose`: too many
    outliers, the board behind the camera) it is reset and marked lost — its next frame is searched
    whole, never refined from refused corners. ``timestamp_s``: the frame's time, s, for the tracker.
    """
    _check_size(image, camera)
    if isinstance(pattern, Chessboard):
        if tracker is not None and (tracker.cols, tracker.rows) == (pattern.cols, pattern.rows):
            pts = tracker.detect(image, timestamp_s)
        else:
            tracker = None
            pts = detect_chessboard(image, pattern.cols, pattern.rows)
        if pts is None:
            raise TrackingLost(f"chessboard {pattern.cols}×{pattern.rows} not found in the image")
        try:
            return solve_pose(camera, pattern.object_points(), pts, method=method)
        except TrackingLost:
            if tracker is not None:
                tracker.reset()
                tracker.lost = True
            raise
    if isinstance(pattern, CircleGrid):
        pts = detect_circle_grid(image, pattern)
        if pts is None:
            raise TrackingLost(f"circle grid {pattern.cols}×{pattern.rows} not found in the image")
        return solve_pose(camera, pattern.object_points(), pts, method=method)
    tags = detect_apriltags(image, pattern.family)
    if pattern.layout:
        use = [i for i in sorted(tags) if i in pattern.layout]
        if not use:
            raise TrackingLost(
                f"none of the AprilTags {sorted(pattern.layout)} is visible (seen: {sorted(tags)})"
            )
        local = pattern.tag_object_points()
        obj = np.concatenate([local @ pattern.layout[i][:3, :3].T + pattern.layout[i][:3, 3] for i in use])
        img = np.concatenate([tags[i] for i in use])
        return solve_pose(camera, obj, img, method=method, ids=use)
    if not tags:
        raise TrackingLost("no AprilTag found in the image")
    best = max(tags, key=lambda i: cv2.contourArea(tags[i].astype(np.float32)))
    return solve_pose(camera, pattern.tag_object_points(), tags[best], method=method, ids=[best])


def tag_poses(
    image: Any, camera: CameraModel, tags: AprilTags, *, method: str = "ippe"
) -> dict[int, PatternPose]:
    """Every visible tag's own pose: id → cam_T_tag."""
    _check_size(image, camera)
    found = detect_apriltags(image, tags.family)
    local = tags.tag_object_points()
    return {i: solve_pose(camera, local, c, method=method, ids=[i]) for i, c in sorted(found.items())}


# Chessboard trackers of measure_pattern, one per (camera, pattern), with the last frame's timestamp.
_SEQUENCES: dict[tuple[int, Chessboard], tuple[ChessboardTracker, float]] = {}
_SEQUENCE_GAP_S = 1.0  # a timestamp going back, or a gap longer than this, starts a new sequence


def _sequence_tracker(camera: CameraModel, pattern: Chessboard, timestamp_s: float) -> ChessboardTracker:
    key = (id(camera), pattern)
    entry = _SEQUENCES.get(key)
    if entry is None or entry[0].last is None or not (0.0 < timestamp_s - entry[1] <= _SEQUENCE_GAP_S):
        if entry is None and len(_SEQUENCES) > 16:
            _SEQUENCES.clear()
        tracker = entry[0] if entry is not None else ChessboardTracker(pattern.cols, pattern.rows)
        tracker.reset()
    else:
        tracker = entry[0]
    _SEQUENCES[key] = (tracker, float(timestamp_s))
    return tracker


def measure_pattern(image: Any, camera: CameraModel, pattern: Pattern, timestamp_s: float) -> Measurement:
    """A :class:`Measurement` with ``cam_T_pattern`` (None when the pattern is not found — never a guess).

    Successive calls with the same camera and chessboard and increasing timestamps (at most
    ``_SEQUENCE_GAP_S`` apart) form a sequence: the board is searched around its previous corners
    first (:class:`ChessboardTracker`), the whole image only when that fails.
    """
    tracker = None
    if isinstance(pattern, Chessboard):
        tracker = _sequence_tracker(camera, pattern, float(timestamp_s))
    try:
        return estimate_pose(
            image, camera, pattern, tracker=tracker, timestamp_s=float(timestamp_s)
        ).to_measurement(timestamp_s)
    except TrackingLost:
        return Measurement(timestamp_s=float(timestamp_s), quality={"pattern_lost": 1.0})


def _check_size(image: Any, camera: CameraModel) -> None:
    shape = np.asarray(image).shape
    if shape[:2] != (camera.height, camera.width):
        raise CameraError(
            f"pattern pose: image is {shape[1] if len(shape) > 1 else '?'}×{shape[0]}, "
            f"the camera model is {camera.width}×{camera.height}"
        )


# -- frames (paper 000 eqs 16–17) -------------------------------------------------------------
def _inv(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def sensor_pose(cam_T_pattern: Any, mount: str) -> np.ndarray:
    """f_T_m of paper 000: eye-to-hand (eq 16) ``cam_T_pattern``; eye-in-hand (eq 17) its inverse
    ``pattern_T_cam`` (the pattern is then the fixed frame and the camera the mobile one)."""
    T = np.asarray(cam_T_pattern, dtype=float)
    if mount == "eye_to_hand":
        return T.copy()
    if mount == "eye_in_hand":
        return _inv(T)
    raise ValueError(f"sensor_pose: mount must be one of {MOUNTS}, got {mount!r}")


def base_T_platform_from_pattern(
    cam_T_pattern: Any,
    mount: str,
    *,
    base_T_cam: Any = None,
    platform_T_pattern: Any = None,
    platform_T_cam: Any = None,
    base_T_pattern: Any = None,
) -> np.ndarray:
    """The platform pose in the base frame from a pattern pose and the mount's fixed transforms.

    eye-to-hand: base_T_platform = base_T_cam · cam_T_pattern · platform_T_pattern⁻¹;
    eye-in-hand: base_T_platform = base_T_pattern · cam_T_pattern⁻¹ · platform_T_cam⁻¹.
    """
    T = np.asarray(cam_T_pattern, dtype=float)
    if mount == "eye_to_hand":
        if base_T_cam is None or platform_T_pattern is None:
            raise ValueError("eye_to_hand needs base_T_cam and platform_T_pattern")
        return np.asarray(base_T_cam, dtype=float) @ T @ _inv(np.asarray(platform_T_pattern, dtype=float))
    if mount == "eye_in_hand":
        if platform_T_cam is None or base_T_pattern is None:
            raise ValueError("eye_in_hand needs platform_T_cam and base_T_pattern")
        return (
            np.asarray(base_T_pattern, dtype=float) @ _inv(T) @ _inv(np.asarray(platform_T_cam, dtype=float))
        )
    raise ValueError(f"base_T_platform_from_pattern: mount must be one of {MOUNTS}, got {mount!r}")
