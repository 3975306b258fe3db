"""Where the camera is and what it looks at: intrinsics, mount, extrinsics and the pattern.

A :class:`CameraSetup` is everything the simulated camera (and the pose-based laws) need to relate the
robot to the image:

* ``model``: the :class:`~jointfree.vision.camera_model.CameraModel` (K, distortion, image size);
* ``mount``: ``"eye_to_hand"`` (camera fixed in the base frame, pattern on the platform — the default,
  as in papers 000 and 001) or ``"eye_in_hand"`` (camera on the platform, pattern on the base, paper
  000 Fig. 2);
* the fixed transforms of that mount: ``base_T_cam`` and ``platform_T_pattern`` (eye-to-hand), or
  ``platform_T_cam`` and ``base_T_pattern`` (eye-in-hand);
* ``pattern``: a :class:`PatternSpec` — a chessboard or an AprilTag (tag36h11) printed on a plate.

Pattern frame (OpenCV's convention, so that ``cv2.solvePnP`` on :meth:`PatternSpec.object_points` gives
``cam_T_pattern`` directly): origin at the centre of the printed pattern, x to the right and y down as a
viewer facing the print reads it, z = x × y into the plate. The default eye-to-hand pattern lies on the
platform's +z face: ``platform_T_pattern`` = rotation of π about x (pattern x = platform x, pattern
y = −platform y), so a camera above the platform sees its printed face.

Config (a robot file's ``[camera]`` table, or a whole ``configs/cameras/<name>.toml`` file)::

    mount = "eye_to_hand"          # or "eye_in_hand"
    fov_deg = 60.0                 # used only without [intrinsics]: an ideal 1024×768 camera
    [intrinsics]                   # optional: width, height, fx, fy, cx, cy, skew, dist (CameraModel)
    [extrinsics]                   # optional: default = a view of all legs computed from the robot
    position = [0.9, -0.9, 1.1]    # look-at (base frame for eye-to-hand, platform frame for eye-in-hand)
    target = [0.0, 0.0, 0.3]
    up = [0.0, 0.0, 1.0]
    # or: pose = [x, y, z, rx, ry, rz] (base_T_cam / platform_T_cam, m and rotation vector in rad)
    [pattern]                      # optional: default chessboard sized to the platform
    kind = "chessboard"            # "chessboard" | "apriltag" | "none"
    cols = 8                       # inner corners per row
    rows = 5                       # inner corners per column
    square = 0.012                 # m
    tag_id = 0                     # apriltag: tag36h11 id
    tag_size = 0.08                # apriltag: side of the black square, m
    pose = [0, 0, 0, 3.14159, 0, 0]  # platform_T_pattern / base_T_pattern
    [sim]                          # left to jointfree.sim_backends.sim_camera (effects, noise, rendering)

Every key is checked: a typo is a :class:`~jointfree.errors.ConfigError` naming the file and key.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from jointfree.config import Section, load_toml, resolve_config
from jointfree.control.kinematics.base import ParallelRobot, inverse_pose, pose_from_rotvec
from jointfree.errors import ConfigError, KinematicsError
from jointfree.vision.camera_model import CameraModel

MOUNTS = ("eye_to_hand", "eye_in_hand")
PATTERN_KINDS = ("chessboard", "apriltag", "none")
DEFAULT_WIDTH = 1024
DEFAULT_HEIGHT = 768
DEFAULT_FOV_DEG = 60.0
# Oblique view of spatial robots: elevation of the line of sight above the horizontal. 45° sees the
# platform's top face (and its pattern) at 45° and the nearly vertical legs at 0.7 of their length.
DEFAULT_ELEVATION_DEG = 45.0
# Fraction of the half field of view the robot may fill (the rest is a margin for the workspace).
FILL = 0.9
# Tables of a camera config owned by other parts (kept raw, validated by their owner).
EXTRA_TABLES = ("sim",)


def _rot_x_pi() -> np.ndarray:
    T = np.eye(4)
    T[1, 1] = T[2, 2] = -1.0
    return T


@dataclass(frozen=True)
class PatternSpec:
    """A planar pattern printed on a plate (white margin around it).

    Attributes:
        kind: ``chessboard``, ``apriltag`` or ``none``.
        cols, rows: chessboard inner corners per row / per column (OpenCV's ``patternSize = (cols, rows)``).
        square_m: chessboard square side, m.
        tag_id: AprilTag (tag36h11) id.
        tag_size_m: AprilTag black square side (the size ``cv2.aruco``/ViSP use), m.
    """

    kind: str = "chessboard"
    cols: int = 8
    rows: int = 5
    square_m: float = 0.012
    tag_id: int = 0
    tag_size_m: float = 0.08

    def __post_init__(self) -> None:
        if self.kind not in PATTERN_KINDS:
            raise ValueError(f"PatternSpec: kind must be one of {PATTERN_KINDS}, got {self.kind!r}")

    @property
    def tag_cells(self) -> int:
        """Cells across an AprilTag 36h11 marker including its black border (6 data + 2 border)."""
        return 8

    def object_points(self) -> np.ndarray:
        """(k, 3) feature points in the pattern frame, m, in the order OpenCV reports them.

        Chessboard: the cols×rows inner corners, row by row (``cv2.findChessboardCorners`` order for an
        unrotated view). AprilTag: its 4 outer corners, ``cv2.aruco`` order (top-left, top-right,
        bottom-right, bottom-left). ``none``: empty.
        """
        if self.kind == "chessboard":
            j, i = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
            x = (j.ravel() - (self.cols - 1) / 2.0) * self.square_m
            y = (i.ravel() - (self.rows - 1) / 2.0) * self.square_m
            return np.column_stack([x, y, np.zeros_like(x)])
        if self.kind == "apriltag":
            s = self.tag_size_m / 2.0
            return np.array([[-s, -s, 0.0], [s, -s, 0.0], [s, s, 0.0], [-s, s, 0.0]])
        return np.zeros((0, 3))

    def half_extent_m(self) -> tuple[float, float]:
        """Half width and half height of the printed area including its white margin, m."""
        if self.kind == "chessboard":
            # (cols+1)×(rows+1) squares plus one square of white margin on each side.
            return (self.cols + 3) * self.square_m / 2.0, (self.rows + 3) * self.square_m / 2.0
        if self.kind == "apriltag":
            # One white cell of quiet zone on each side (what a detector needs).
            h = self.tag_size_m * (self.tag_cells + 2) / self.tag_cells / 2.0
            return h, h
        return 0.0, 0.0


@dataclass(frozen=True, eq=False)
class CameraSetup:
    """Camera intrinsics, mount, fixed transforms and pattern (see module docstring for frames).

    Attributes:
        model: intrinsics and image size.
        mount: ``eye_to_hand`` or ``eye_in_hand``.
        base_T_cam: (4, 4) camera in the base frame (eye-to-hand), else None.
        platform_T_pattern: (4, 4) pattern on the platform (eye-to-hand), else None.
        platform_T_cam: (4, 4) camera on the platform (eye-in-hand), else None.
        base_T_pattern: (4, 4) pattern on the base (eye-in-hand), else None.
        pattern: the pattern printed at ``*_T_pattern``.
        source: where the setup came from (a file, ``robot.toml: camera`` or ``default``).
        extra: raw tables for other readers (``sim``), validated by them.
    """

    model: CameraModel
    mount: str
    base_T_cam: np.ndarray | None
    platform_T_pattern: np.ndarray | None
    pattern: PatternSpec
    platform_T_cam: np.ndarray | None = None
    base_T_pattern: np.ndarray | None = None
    source: str = "default"
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.mount not in MOUNTS:
            raise ValueError(f"CameraSetup: mount must be one of {MOUNTS}, got {self.mount!r}")
        need = (
            ("base_T_cam", "platform_T_pattern")
            if self.mount == "eye_to_hand"
            else ("platform_T_cam", "base_T_pattern")
        )
        for name in need:
            T = getattr(self, name)
            if T is None or np.shape(T) != (4, 4) or not np.all(np.isfinite(T)):
                raise ValueError(f"CameraSetup ({self.mount}): {name} must be a finite (4, 4) pose")
            R = np.asarray(T)[:3, :3]
            if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
                raise ValueError(f"CameraSetup ({self.mount}): {name} rotation is not a rotation matrix")

    # -- transforms at a platform pose ---------------------------------------------------------
    def cam_T_base(self, base_T_platform: np.ndarray) -> np.ndarray:
        """(4, 4) base frame in the camera frame at the platform pose ``base_T_platform`` (4, 4)."""
        if self.mount == "eye_to_hand":
            assert self.base_T_cam is not None
            return inverse_pose(self.base_T_cam)
        assert self.platform_T_cam is not None
        return inverse_pose(base_T_platform @ self.platform_T_cam)

    def base_T_pattern_at(self, base_T_platform: np.ndarray) -> np.ndarray:
        """(4, 4) the pattern in the base frame at the platform pose ``base_T_platform``."""
        if self.mount == "eye_to_hand":
            assert self.platform_T_pattern is not None
            return base_T_platform @ self.platform_T_pattern
        assert self.base_T_pattern is not None
        return np.array(self.base_T_pattern)

    def cam_T_pattern(self, base_T_platform: np.ndarray) -> np.ndarray:
        """(4, 4) the pattern in the camera frame at ``base_T_platform`` — what solvePnP measures."""
        return self.cam_T_base(base_T_platform) @ self.base_T_pattern_at(base_T_platform)

    def describe(self) -> dict[str, Any]:
        """A JSON-ready summary (for ``jointfree sim render --json`` and logs)."""
        T = self.base_T_cam if self.mount == "eye_to_hand" else self.platform_T_cam
        P = self.platform_T_pattern if self.mount == "eye_to_hand" else self.base_T_pattern
        return {
            "source": self.source,
            "mount": self.mount,
            "intrinsics": self.model.to_toml_dict(),
            "camera_pose": None if T is None else np.asarray(T).tolist(),
            "pattern_pose": None if P is None else np.asarray(P).tolist(),
            "pattern": {
                "kind": self.pattern.kind,
                "cols": self.pattern.cols,
                "rows": self.pattern.rows,
                "square_m": self.pattern.square_m,
                "tag_id": self.pattern.tag_id,
                "tag_size_m": self.pattern.tag_size_m,
            },
        }


# -- look-at --------------------------------------------------------------------------------
def look_at(position: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(4, 4) pose of a camera (OpenCV axes: z forward, x right, y down) at ``position`` looking at
    ``target`` with ``up`` roughly up in the image; all (3,) in the same frame, m.

    Raises ValueError when position = target or the line of sight is parallel to ``up``.
    """
    p = np.asarray(position, dtype=float)
    z = np.asarray(target, dtype=float) - p
    nz = float(np.linalg.norm(z))
    if nz < 1e-9:
        raise ValueError("look_at: position and target coincide")
    z /= nz
    x = np.cross(z, np.asarray(up, dtype=float))
    nx = float(np.linalg.norm(x))
    if nx < 1e-9:
        raise ValueError("look_at: the line of sight is parallel to 'up'")
    x /= nx
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, p
    return T


# -- defaults computed from the robot -------------------------------------------------------
def _platform_points(robot: ParallelRobot) -> np.ndarray:
    """Platform-end leg points in the platform frame at home, (n, 3)."""
    seg = robot.leg_segments(robot.home_T)
    inv = inverse_pose(robot.home_T)
    return seg[:, 1] @ inv[:3, :3].T + inv[:3, 3]


def _fit_print(
    pts: np.ndarray, half_units: tuple[float, float], clearance_m: float
) -> tuple[float, np.ndarray]:
    """Unit size u and centre (2,) of a print of half sizes u·half_units (m) on a platform whose leg ends
    are ``pts`` (k, 2): centred on their bounding box, 80 % of the box, then shrunk until no leg end
    lies within ``clearance_m`` of the print (no leg ends on it). u = 0 for a point-like platform."""
    if len(pts) < 2:
        return 0.0, pts.mean(axis=0) if len(pts) else np.zeros(2)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre = (lo + hi) / 2.0
    ext = hi - lo
    unit = min(0.8 * ext[0] / (2 * half_units[0]), 0.8 * ext[1] / (2 * half_units[1]))
    rel = np.abs(pts - centre)
    while unit > 0:
        inside = (rel[:, 0] < unit * half_units[0] + clearance_m) & (
            rel[:, 1] < unit * half_units[1] + clearance_m
        )
        if not inside.any():
            break
        unit -= 0.0005
    return max(unit, 0.0), centre


def default_pattern(robot: ParallelRobot, kind: str = "chessboard") -> tuple[PatternSpec, np.ndarray]:
    """A pattern sized to the platform and its pose on the platform's +z face (``platform_T_pattern``).

    The printed area (with its white margin) is centred on the bounding box of the platform-end leg
    points, 80 % of its size, and shrunk until no leg ends within a leg radius of the print; a
    platform that is a point (the five-bar's end effector C) carries a 6 mm-square board. For planar
    robots the plate sits 1.5 leg radii above the leg axes so that it is not buried in the legs.
    """
    pts = _platform_points(robot)[:, :2]
    clearance = robot.leg_radius_m
    cols, rows = 8, 5
    if kind == "chessboard":
        # Half sizes of the printed area are (cols + 3)/2 and (rows + 3)/2 squares.
        sq, centre = _fit_print(pts, ((cols + 3) / 2.0, (rows + 3) / 2.0), clearance)
        sq = float(np.clip(np.floor(sq * 2000.0) / 2000.0, 0.006, 0.03))  # half-millimetre steps
        spec = PatternSpec("chessboard", cols, rows, sq)
    elif kind == "apriltag":
        # The print is 10 cells: 8 of marker and a white cell on each side.
        cell, centre = _fit_print(pts, (5.0, 5.0), clearance)
        size = float(np.clip(np.floor(8.0 * cell * 1000.0) / 1000.0, 0.04, 0.15))
        spec = PatternSpec("apriltag", tag_size_m=size)
    else:
        spec = PatternSpec("none")
        centre = pts.mean(axis=0) if len(pts) else np.zeros(2)
    T = _rot_x_pi()
    T[:2, 3] = centre
    if robot.planar:
        T[2, 3] = 1.5 * robot.leg_radius_m
    return spec, T


def _leg_points(robot: ParallelRobot, n_samples: int = 24) -> np.ndarray:
    """Leg segment end points (k, 3), base frame, at home and at sampled poses around it."""
    poses = [robot.home_T]
    # A robot whose sampler fails still gets a view of its home pose.
    with contextlib.suppress(KinematicsError):
        poses.extend(robot.sample_poses(np.random.default_rng(0), n_samples, spread=0.5))
    return np.concatenate([robot.leg_segments(T).reshape(-1, 3) for T in poses])


def _fit_distance(
    R_cam: np.ndarray, target: np.ndarray, pts: np.ndarray, model: CameraModel, pad_m: float
) -> float:
    """Smallest distance along the line of sight at which every point (k, 3), padded by ``pad_m``,
    projects inside FILL of the half field of view (camera rotation ``R_cam`` (3, 3) in the base frame)."""
    a = (pts - target) @ R_cam  # camera-axis coordinates relative to the target
    tx = FILL * min(model.cx + 0.5, model.width - 0.5 - model.cx) / model.fx
    ty = FILL * min(model.cy + 0.5, model.height - 0.5 - model.cy) / model.fy
    need = np.maximum((np.abs(a[:, 0]) + pad_m) / tx, (np.abs(a[:, 1]) + pad_m) / ty) - a[:, 2] + pad_m
    return float(np.max(need))


def _min_leg_separation_px(
    base_T_cam: np.ndarray, segs: np.ndarray, model: CameraModel, radius: float
) -> float:
    """Smallest image gap (px) between the middle 70 % of any two legs' silhouettes (negative = overlap)."""
    cam_T_base = inverse_pose(base_T_cam)
    a = segs[:, 0] + 0.15 * (segs[:, 1] - segs[:, 0])
    b = segs[:, 0] + 0.85 * (segs[:, 1] - segs[:, 0])
    pts = np.concatenate([a, b]) @ cam_T_base[:3, :3].T + cam_T_base[:3, 3]
    if np.any(pts[:, 2] <= 0):
        return -np.inf
    px = model.project(pts)
    n = len(segs)
    p0, p1 = px[:n], px[n:]
    width = model.fx * radius / pts[:, 2]
    half = np.maximum(width[:n], width[n:])
    best = np.inf
    for i in range(n):
        for j in range(i + 1, n):
            d = _segment_distance_2d(p0[i], p1[i], p0[j], p1[j])
            best = min(best, d - half[i] - half[j])
    return float(best)


def _segment_distance_2d(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray) -> float:
    """Distance between two 2-D segments (0 when they cross)."""

    def cross(o: np.ndarray, p: np.ndarray, q: np.ndarray) -> float:
        return float((p[0] - o[0]) * (q[1] - o[1]) - (p[1] - o[1]) * (q[0] - o[0]))

    if cross(a0, a1, b0) * cross(a0, a1, b1) < 0 and cross(b0, b1, a0) * cross(b0, b1, a1) < 0:
        return 0.0

    def point_seg(p: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> float:
        d = s1 - s0
        t = float(np.clip(np.dot(p - s0, d) / max(float(np.dot(d, d)), 1e-18), 0.0, 1.0))
        return float(np.linalg.norm(p - (s0 + t * d)))

    return min(point_seg(a0, b0, b1), point_seg(a1, b0, b1), point_seg(b0, a0, a1), point_seg(b1, a0, a1))


def default_camera_setup(
    robot: ParallelRobot,
    *,
    width: int = DEFAULT_WIDTH,
    height: int = DEFAULT_HEIGHT,
    fov_deg: float = DEFAULT_FOV_DEG,
    mount: str = "eye_to_hand",
    pattern_kind: str = "chessboard",
    model: CameraModel | None = None,
) -> CameraSetup:
    """A camera that sees all legs of ``robot`` (at home and around it) — computed from its geometry.

    Eye-to-hand, spatial robots: an oblique look-at from 45° above the horizontal at the centroid of the
    legs, from the azimuth (of 24) where the legs overlap least in the image (paper 001 §8: a leg in
    front hides the one behind), at the distance where every leg end point of the home pose and of 24
    sampled poses fits in 90 % of the field of view. Planar robots: the camera looks down the z axis
    (image x = base x, image y = −base y). Eye-in-hand (spatial robots only): a camera under the platform
    looking down at a pattern fixed in the base frame (on the base plane, or on a table 0.4 m below a
    hanging platform), sized to fill about half of the view at home.
    """
    if model is None:
        model = CameraModel.default(width, height, fov_deg)
    pattern, platform_T_pattern = default_pattern(robot, pattern_kind)
    segs_home = robot.leg_segments(robot.home_T)
    pts = _leg_points(robot)
    # The plate (pattern + margin) must be in view too.
    hx, hy = pattern.half_extent_m()
    corners_pat = np.array([[-hx, -hy, 0.0], [hx, -hy, 0.0], [hx, hy, 0.0], [-hx, hy, 0.0]])
    bTp = robot.home_T @ platform_T_pattern
    pts = np.concatenate([pts, corners_pat @ bTp[:3, :3].T + bTp[:3, 3]])
    target = pts.mean(axis=0)
    pad = 2.0 * robot.leg_radius_m

    if mount == "eye_in_hand":
        if robot.planar:
            raise ConfigError(
                "default camera",
                "mount",
                f"{robot.name} is planar: give [extrinsics] and [pattern] pose for eye_in_hand",
            )
        # Camera 2 cm under the platform origin looking down (−z of the platform).
        platform_T_cam = _rot_x_pi()
        platform_T_cam[2, 3] = -0.02
        base_T_cam = robot.home_T @ platform_T_cam
        # The pattern lies on the base plane z = 0 under a platform above it; under a hanging platform
        # (Par4: the nacelle hangs below the motors) on a table 0.4 m below the camera at home.
        floor_z = 0.0 if base_T_cam[2, 3] > 0.05 else float(base_T_cam[2, 3]) - 0.4
        height_m = float(base_T_cam[2, 3]) - floor_z
        view = 2.0 * height_m * math.tan(math.radians(fov_deg) / 2.0) * height / width
        sq = float(np.clip(np.floor(0.5 * view / (pattern.rows + 3) * 1000.0) / 1000.0, 0.005, 0.05))
        tag = float(np.floor(0.5 * view * 1000.0) / 1000.0)
        base_pattern = PatternSpec(pattern.kind, pattern.cols, pattern.rows, sq, pattern.tag_id, tag)
        base_T_pattern = _rot_x_pi()  # printed face up (+z of the base)
        base_T_pattern[:3, 3] = [base_T_cam[0, 3], base_T_cam[1, 3], floor_z]
        return CameraSetup(
            model, "eye_in_hand", None, None, base_pattern, platform_T_cam, base_T_pattern, source="default"
        )
    if mount != "eye_to_hand":
        raise ConfigError("default camera", "mount", f"expected one of {', '.join(MOUNTS)}, got {mount!r}")

    if robot.planar:
        R = _rot_x_pi()[:3, :3]  # z_cam = −z_base, x_cam = x_base
        d = _fit_distance(R, target, pts, model, pad)
        # Look from above the highest point: the plate sits above the legs.
        base_T_cam = np.eye(4)
        base_T_cam[:3, :3] = R
        base_T_cam[:3, 3] = target + np.array([0.0, 0.0, d])
        return CameraSetup(model, "eye_to_hand", base_T_cam, platform_T_pattern, pattern, source="default")

    elev = math.radians(DEFAULT_ELEVATION_DEG)
    candidates: list[tuple[float, int, np.ndarray]] = []
    for k in range(24):
        az = -math.pi / 2 + k * 2.0 * math.pi / 24  # k = 0: in front (camera on the −y side)
        back = np.array([math.cos(elev) * math.cos(az), math.cos(elev) * math.sin(az), math.sin(elev)])
        R = look_at(target + back, target, np.array([0.0, 0.0, 1.0]))[:3, :3]
        d = _fit_distance(R, target, pts, model, pad)
        T = look_at(target + d * back, target, np.array([0.0, 0.0, 1.0]))
        candidates.append((_min_leg_separation_px(T, segs_home, model, robot.leg_radius_m), k, T))
    # Legs as far apart as possible; among views within 3 px of the best (symmetric robots have several),
    # the one nearest the front, so that a small change of geometry does not swing the camera around.
    best_sep = max(c[0] for c in candidates)
    good = [c for c in candidates if c[0] >= best_sep - 3.0]
    chosen = min(good, key=lambda c: min(c[1], 24 - c[1]))
    return CameraSetup(model, "eye_to_hand", chosen[2], platform_T_pattern, pattern, source="default")


# -- parsing --------------------------------------------------------------------------------
def _pose_or_look_at(sec: Section) -> np.ndarray | None:
    has_pose = sec.has("pose")
    has_look = sec.has("position") or sec.has("target")
    if has_pose and has_look:
        raise sec.error("pose", "give either pose or position/target (look-at), not both")
    if has_pose:
        v = sec.vector("pose", 6)
        return pose_from_rotvec(v[:3], v[3:])
    if has_look:
        position = sec.vector("position", 3)
        target = sec.vector("target", 3)
        up = sec.vector("up", 3, [0.0, 0.0, 1.0])
        try:
            return look_at(position, target, up)
        except ValueError as exc:
            raise sec.error("position", str(exc)) from None
    return None


def camera_setup_from_section(root: Section, robot: ParallelRobot) -> CameraSetup:
    """Parse a camera table (see module docstring); what it leaves out is the robot's default."""
    mount = root.string("mount", "eye_to_hand", choices=MOUNTS)
    if root.has("fov_deg") and root.has("intrinsics"):
        raise root.error("fov_deg", "give either fov_deg (an ideal camera) or [intrinsics], not both")
    fov = root.number("fov_deg", DEFAULT_FOV_DEG, min_value=1.0, max_value=170.0)
    model = None
    if root.has("intrinsics"):
        model = CameraModel.from_section(root.section("intrinsics"))
    pat_kind = "chessboard"
    pat_sec = root.section("pattern") if root.has("pattern") else None
    if pat_sec is not None:
        pat_kind = pat_sec.string("kind", "chessboard", choices=PATTERN_KINDS)
    try:
        default = default_camera_setup(robot, fov_deg=fov, mount=mount, pattern_kind=pat_kind, model=model)
    except ConfigError as exc:
        raise root.error("mount", exc.problem) from None
    camera_pose = default.base_T_cam if mount == "eye_to_hand" else default.platform_T_cam
    if root.has("extrinsics"):
        ext = root.section("extrinsics")
        given = _pose_or_look_at(ext)
        ext.finish()
        if given is not None:
            camera_pose = given
    pattern = default.pattern
    pattern_pose = default.platform_T_pattern if mount == "eye_to_hand" else default.base_T_pattern
    if pat_sec is not None:
        d = pattern
        pattern = PatternSpec(
            kind=pat_kind,
            cols=pat_sec.integer("cols", d.cols, min_value=2, max_value=64),
            rows=pat_sec.integer("rows", d.rows, min_value=2, max_value=64),
            square_m=pat_sec.number("square", d.square_m, positive=True, max_value=1.0),
            tag_id=pat_sec.integer("tag_id", d.tag_id, min_value=0, max_value=586),
            tag_size_m=pat_sec.number("tag_size", d.tag_size_m, positive=True, max_value=2.0),
        )
        if pat_sec.has("pose"):
            v = pat_sec.vector("pose", 6)
            pattern_pose = pose_from_rotvec(v[:3], v[3:])
        pat_sec.finish()
    extra = {name: root.section(name).data for name in EXTRA_TABLES if root.has(name)}
    root.finish()
    src = root.source + (f": {root.path}" if root.path else "")
    if mount == "eye_to_hand":
        return CameraSetup(
            model or default.model, mount, camera_pose, pattern_pose, pattern, source=src, extra=extra
        )
    return CameraSetup(
        model or default.model, mount, None, None, pattern, camera_pose, pattern_pose, source=src, extra=extra
    )


def load_camera_setup(robot: ParallelRobot, camera: str | Path | None = None) -> CameraSetup:
    """The camera setup for ``robot``: ``camera`` (a shipped ``configs/cameras`` name or a TOML path) if
    given, else the robot file's ``[camera]`` table if it has one, else :func:`default_camera_setup`."""
    if camera is not None:
        return camera_setup_from_section(load_toml(resolve_config(camera, "cameras")), robot)
    raw = getattr(robot, "sections", {}).get("camera")
    if raw is not None:
        return camera_setup_from_section(
            Section(raw, source=robot.source or robot.name, path="camera"), robot
        )
    return default_camera_setup(robot)
