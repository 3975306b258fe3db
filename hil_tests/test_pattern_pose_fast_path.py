"""The chessboard tracking path compiled (vision.pattern_pose, issue 11: the prediction and its window,
the refinement's checks and solve_pose's residual statistics and pose matrix in three numba kernels)
gives what the numpy path it replaced gave, bit for bit: the same corners (cornerSubPix's inputs,
window and criteria unchanged), the same pose, RMS and covariance, the same acceptance or refusal of
every refinement, the same tracker state and the same TrackingLost reasons — along a rendered
sequence of a moving hexapod with frames where tracking is lost (a blank frame, a jump, a bar over
the board, a dropped frame), along the real chessboard views of OpenCV's sample (with and without
lens distortion), and for solve_pose's outlier rejection, its refusal and its numpy fallbacks.

The numpy path is kept here only (``_numpy_refine_prediction``, ``_numpy_solve_pose``: the module's
code before the kernels), run with the tracker's numpy checks (``_reference_checks``)."""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jointfree.errors import TrackingLost
from jointfree.robots import load_robot
from jointfree.sim_backends.camera_render import Renderer
from jointfree.vision import pattern_pose
from jointfree.vision.camera_model import CameraModel
from jointfree.vision.camera_setup import default_camera_setup
from jointfree.vision.pattern_pose import (
    Chessboard,
    ChessboardTracker,
    PatternPose,
    estimate_pose,
    measure_pattern,
    pattern_from_spec,
    solve_pose,
)

CHESS = Path(__file__).resolve().parents[1].parent / "shared/data/real/opencv_chessboard"


# -- the numpy path (the module's code before the kernels) --------------------------------------
def _numpy_refine_prediction(
    self: ChessboardTracker, img: np.ndarray, prev: np.ndarray, t: float | None = None
) -> np.ndarray | None:
    pred = self._prediction(prev, t)
    h, w = img.shape
    spacing = pattern_pose._grid_spacing(pred, self.cols, self.rows)
    half = pattern_pose._subpix_half(spacing)
    lo, hi = pred.min(axis=0).tolist(), pred.max(axis=0).tolist()
    if spacing < 4.0 or lo[0] < half + 1 or lo[1] < half + 1 or hi[0] > w - half - 2 or hi[1] > h - half - 2:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, pattern_pose._TRACK_SUBPIX_EPS_PX)
    got = cv2.cornerSubPix(img, pred.astype(np.float32), (half, half), (-1, -1), criteria)
    pts = np.asarray(got, dtype=float).reshape(-1, 2)
    if not np.isfinite(pts).all():
        return None
    d = pts - pred
    step = math.sqrt(float((d[:, 0] ** 2 + d[:, 1] ** 2).max()))
    if step > self.max_step * spacing:
        return None
    phase, good = self._squares(img, pts)
    if phase == 0.0 or phase != self._phase or good < 0.9:
        return None
    if not self._ring_and_corners_agree(img, pts, phase):
        return None
    return pts


class _NumpyTracker(ChessboardTracker):
    """The tracker as it was: the numpy refinement and checks."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._reference_checks = True

    _refine_prediction = _numpy_refine_prediction  # type: ignore[assignment]


def _numpy_solve_pose(
    camera: CameraModel,
    object_points: Any,
    image_points: Any,
    *,
    method: str = "ippe",
    ids: list[int] | None = None,
    reject_outliers: bool = True,
) -> PatternPose:
    obj = np.asarray(object_points, dtype=float).reshape(-1, 3)
    img = np.asarray(image_points, dtype=float).reshape(-1, 2)
    if len(obj) != len(img):
        raise ValueError(f"solve_pose: {len(obj)} object points but {len(img)} image points")
    if len(obj) < 4:
        raise TrackingLost(f"pattern pose: {len(obj)} points, at least 4 are needed")
    flag = cv2.SOLVEPNP_IPPE if method == "ippe" else cv2.SOLVEPNP_ITERATIVE
    dist = None if method == "ippe" and not camera.has_distortion else camera.dist
    ok, rvec, tvec = cv2.solvePnP(obj, img, camera.K, dist, flags=flag)
    if not ok:
        raise TrackingLost("pattern pose: cv2.solvePnP found no solution")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, camera.K, camera.dist, rvec, tvec)
    proj, jac = cv2.projectPoints(obj, rvec, tvec, camera.K, camera.dist)
    res = proj.reshape(-1, 2) - img
    r2 = res[:, 0] ** 2 + res[:, 1] ** 2
    if reject_outliers and len(obj) > 8:
        r = np.sqrt(r2)
        bad = r > max(0.5, 3.0 * 1.4826 * pattern_pose._median(r))
        if bad.any():
            if np.count_nonzero(~bad) < max(4, len(obj) // 2):
                raise TrackingLost(
                    f"pattern pose: {np.count_nonzero(bad)} of {len(obj)} points disagree with any pose (occluded?)"
                )
            return _numpy_solve_pose(
                camera, obj[~bad], img[~bad], method=method, ids=ids, reject_outliers=False
            )
    rms = math.sqrt(float(r2.sum()) / len(r2))
    cov = None
    dof = 2 * len(obj) - 6
    if dof > 0:
        J = jac[:, :6]
        sigma2 = float(np.sum(res**2)) / dof
        inv_cond, JtJ_inv = cv2.invert(J.T @ J, flags=cv2.DECOMP_SVD)
        if inv_cond > 1e-12:
            cov = JtJ_inv * sigma2
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=float).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, dtype=float).reshape(3)
    if not np.all(np.isfinite(T)) or T[2, 3] <= 0:
        raise TrackingLost("pattern pose: the solution puts the pattern behind the camera")
    return PatternPose(T, rms, len(obj), img, obj, cov, list(ids or []))


@contextmanager
def _numpy_path(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """estimate_pose / measure_pattern through the numpy path."""
    with monkeypatch.context() as m:
        m.setattr(pattern_pose, "solve_pose", _numpy_solve_pose)
        m.setattr(pattern_pose, "ChessboardTracker", _NumpyTracker)
        yield


# -- comparison -------------------------------------------------------------------------------
def _outcome(fn: Any, *args: Any, **kwargs: Any) -> tuple[str, Any]:
    """("pose", fn(...)) or ("lost", the TrackingLost reason)."""
    try:
        return "pose", fn(*args, **kwargs)
    except TrackingLost as exc:
        return "lost", str(exc)


def _assert_same_pose(a: PatternPose, b: PatternPose) -> None:
    assert np.array_equal(a.image_points, b.image_points)
    assert np.array_equal(a.object_points, b.object_points)
    assert np.array_equal(a.cam_T_pattern, b.cam_T_pattern)
    assert a.reprojection_error_px == b.reprojection_error_px
    assert a.n_points == b.n_points and a.ids == b.ids
    assert (a.covariance is None) == (b.covariance is None)
    if a.covariance is not None:
        assert np.array_equal(a.covariance, b.covariance)


def _assert_same_tracker(a: ChessboardTracker, b: ChessboardTracker) -> None:
    assert (a.lost, a.roi_hits, a.refine_hits, a._phase, a._last_t) == (
        b.lost,
        b.roi_hits,
        b.refine_hits,
        b._phase,
        b._last_t,
    )
    assert (a.last is None) == (b.last is None)
    if a.last is not None:
        assert np.array_equal(a.last, b.last)


def _run_both(
    frames: list[tuple[np.ndarray, float]],
    camera: CameraModel,
    pattern: Chessboard,
    monkeypatch: pytest.MonkeyPatch,
) -> dict[str, int]:
    """Every frame through a compiled and a numpy tracker (estimate_pose): the same outcome, pose and
    tracker state after each; → how often each path of the tracker was taken (the coverage)."""
    fast = ChessboardTracker(pattern.cols, pattern.rows)
    slow = _NumpyTracker(pattern.cols, pattern.rows)
    seen = {"refined": 0, "refused": 0, "lost": 0, "pose": 0}
    for img, t in frames:
        before = fast.refine_hits
        had_prev = fast.last is not None
        got = _outcome(estimate_pose, img, camera, pattern, tracker=fast, timestamp_s=t)
        with _numpy_path(monkeypatch):
            want = _outcome(estimate_pose, img, camera, pattern, tracker=slow, timestamp_s=t)
        assert got[0] == want[0]
        if got[0] == "pose":
            _assert_same_pose(got[1], want[1])
        else:
            assert got[1] == want[1]
        _assert_same_tracker(fast, slow)
        seen[got[0]] += 1
        if had_prev:
            seen["refined" if fast.refine_hits > before else "refused"] += 1
    return seen


# -- a rendered sequence of a moving hexapod ---------------------------------------------------
@pytest.fixture(scope="module")
def hexapod_frames() -> tuple[CameraModel, Chessboard, list[tuple[np.ndarray, float]]]:
    """A hexapod moving smoothly (accelerating: the prediction is not exact), at 30 fps, with a
    dropped frame, a blank frame (lost), a jump of the board (the refinement refused), a bar over a
    column of corners (refused), and the motion going on."""
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    renderer = Renderer(setup, robot.leg_radius_m, seed=3)
    pattern = pattern_from_spec(setup.pattern)
    assert isinstance(pattern, Chessboard)
    rng = np.random.default_rng(5)
    frames: list[tuple[np.ndarray, float]] = []
    for k in range(16):
        if k == 6:
            continue  # a dropped frame: the prediction is scaled by the frame interval
        s = 0.08 * k * k
        T = robot.home_T.copy()
        T[:3, 3] += np.array([0.003, -0.002, 0.0015]) * s
        T[:3, :3] = Rotation.from_rotvec([0.0, 0.003 * s, -0.004 * s]).as_matrix() @ T[:3, :3]
        frames.append((renderer.render(T, robot.leg_segments(T), rng), k / 30.0))
    img8, t8 = frames[8]
    blank = np.full_like(img8, 128)
    jumped = np.roll(frames[9][0], 60, axis=1)
    barred = frames[11][0].copy()
    barred[:, 500:508] = 30  # a dark bar across the middle of the image (over the board's corners)
    seq = [*frames[:8], (blank, t8), *frames[8:10], (jumped, frames[9][1] + 0.01)]
    seq += [frames[10], (barred, frames[10][1] + 0.01), *frames[11:]]
    return setup.model, pattern, seq


def test_the_tracking_path_equals_the_numpy_path_on_a_rendered_sequence(hexapod_frames, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    camera, pattern, frames = hexapod_frames
    seen = _run_both(frames, camera, pattern, monkeypatch)
    # Exercised: refinements accepted and refused, a lost frame, poses.
    assert seen["refined"] >= 8 and seen["refused"] >= 2 and seen["lost"] >= 1, seen


def test_measure_pattern_equals_the_numpy_path(hexapod_frames, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """The loop's call (measure_pattern's sequences): the same Measurements, bit for bit."""
    camera, pattern, frames = hexapod_frames
    out: dict[str, list[Any]] = {}
    for name in ("fast", "numpy"):
        pattern_pose._SEQUENCES.clear()
        if name == "numpy":
            with _numpy_path(monkeypatch):
                out[name] = [measure_pattern(img, camera, pattern, 10.0 + t) for img, t in frames]
        else:
            out[name] = [measure_pattern(img, camera, pattern, 10.0 + t) for img, t in frames]
    pattern_pose._SEQUENCES.clear()
    lost = 0
    for a, b in zip(out["fast"], out["numpy"]):
        assert a.quality == b.quality and a.reprojection_error_px == b.reprojection_error_px
        assert (a.cam_T_pattern is None) == (b.cam_T_pattern is None)
        if a.cam_T_pattern is None:
            lost += 1
        else:
            assert np.array_equal(a.cam_T_pattern, b.cam_T_pattern)
    assert 1 <= lost < len(frames) // 2


# -- the real chessboard views -----------------------------------------------------------------
@pytest.mark.skipif(not CHESS.is_dir(), reason=f"real data not present: {CHESS}")
@pytest.mark.parametrize("distorted", [True, False])
def test_the_tracking_path_equals_the_numpy_path_on_real_views(monkeypatch, distorted: bool) -> None:  # type: ignore[no-untyped-def]
    """OpenCV's 13 real views of a 9×6 board, each shifted by a few pixels over 4 frames (the
    refinement follows), a view change between (refused: the detection takes over, or lost), and a
    blank frame; a camera with the sample's lens distortion (the solvers' distortion path) and one
    without."""
    files = sorted(CHESS.glob("left*.jpg"))
    assert files
    K = np.array([[536.0, 0.0, 342.0], [0.0, 536.0, 235.0], [0.0, 0.0, 1.0]])
    dist = np.array([-0.265, -0.0467, 0.0018, -0.0003, 0.252]) if distorted else np.zeros(5)
    camera = CameraModel(K, dist, 640, 480)
    pattern = Chessboard(9, 6, 0.025)
    frames: list[tuple[np.ndarray, float]] = []
    t = 0.0
    for n, f in enumerate(files):
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        assert img is not None and img.shape == (480, 640)
        for k in range(4):
            frames.append((np.ascontiguousarray(np.roll(img, (k * k, 2 * k), axis=(0, 1))), t))
            t += 1 / 30
        if n == 5:
            frames.append((np.full_like(img, 200), t))
            t += 1 / 30
    seen = _run_both(frames, camera, pattern, monkeypatch)
    assert seen["refined"] >= 13 and seen["refused"] >= 5 and seen["pose"] >= 40, seen


# -- solve_pose alone ---------------------------------------------------------------------------
def _board_view(
    cols: int, rows: int, rng: np.random.Generator, noise_px: float
) -> tuple[CameraModel, np.ndarray, np.ndarray]:
    camera = CameraModel.default()
    obj = Chessboard(cols, rows, 0.015).object_points()
    rvec = Rotation.from_rotvec(rng.normal(0.0, 0.3, 3)).as_rotvec()
    tvec = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), rng.uniform(0.3, 0.9)])
    img, _ = cv2.projectPoints(obj, rvec, tvec, camera.K, camera.dist)
    return camera, obj, img.reshape(-1, 2) + rng.normal(0.0, noise_px, (len(obj), 2))


@pytest.mark.parametrize("size", [(8, 5), (9, 6), (2, 2), (3, 3), (10, 7)])
def test_solve_pose_equals_the_numpy_path_with_outliers_and_refusals(size: tuple[int, int]) -> None:
    """Clean views, views with displaced corners (the outliers dropped, solved again), with too many
    (refused), noise-free (σ² = 0), and boards of 4, 9 and 70 points (70: more than the kernel adds,
    the numpy lines)."""
    rng = np.random.default_rng(sum(size))
    cols, rows = size
    outcomes = set()
    for trial in range(30):
        camera, obj, img = _board_view(cols, rows, rng, 0.0 if trial == 0 else 0.05)
        if trial % 3 == 1:
            img[rng.choice(len(img), max(1, len(img) // 10), replace=False)] += rng.normal(0.0, 3.0, 2)
        if trial % 10 == 2:
            img[: len(img) // 2 + 1] += rng.normal(0.0, 6.0, (len(img) // 2 + 1, 2))
        for reject in (True, False):
            got = _outcome(solve_pose, camera, obj, img, reject_outliers=reject)
            want = _outcome(_numpy_solve_pose, camera, obj, img, reject_outliers=reject)
            assert got[0] == want[0]
            if got[0] == "pose":
                _assert_same_pose(got[1], want[1])
                outcomes.add("dropped" if got[1].n_points < len(obj) else "pose")
            else:
                assert got[1] == want[1]
                outcomes.add("lost")
    if cols * rows > 8:
        assert {"pose", "dropped"} <= outcomes, outcomes


def test_the_residual_kernel_sums_and_flags_as_numpy() -> None:
    """_residuals_jit against its numpy lines: the same sums (numpy's pairwise order, every length
    the kernel takes), outliers and pose matrix; −1 (the numpy lines) beyond 64 points or on a
    non-finite residual."""
    kernel = pattern_pose._kernel("residuals")
    rng = np.random.default_rng(11)
    rot, tvec = Rotation.random(random_state=1).as_matrix(), np.array([[0.1], [-0.2], [0.7]])
    for k in [*range(4, 66), 100]:
        for reject in (True, False):
            img = rng.uniform(0.0, 1000.0, (k, 2))
            proj = (img + rng.normal(0.0, 0.2, (k, 2)) * 10.0 ** rng.uniform(-3, 1, (k, 1))).reshape(k, 1, 2)
            bad = np.empty(k, dtype=bool)
            T = np.empty((4, 4))
            code, s_r2, s_res2, finite = kernel(proj, img, reject, rot, tvec, bad, T)
            assert finite and np.array_equal(T[:3, :3], rot) and np.array_equal(T[:3, 3], tvec[:, 0])
            assert np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0])
            n_bad, w_r2, w_res2, w_bad = pattern_pose._residuals_numpy(proj, img, reject)
            if k > pattern_pose._RESIDUALS_MAX_POINTS:
                assert code == -1
                continue
            assert (code, s_r2, s_res2) == (n_bad, w_r2, w_res2)
            assert np.array_equal(bad, w_bad)
    proj[3, 0, 1] = np.nan
    assert kernel(proj[:20], img[:20].copy(), True, rot, tvec, np.empty(20, bool), T)[0] == -1
    rot[1, 1] = np.inf
    assert kernel(proj[:8], img[:8].copy(), True, rot, tvec, np.empty(8, bool), T)[3] is False


def test_the_prediction_kernel_equals_the_numpy_lines() -> None:
    """_prediction_jit against the numpy lines: the same prediction (float64 and float32), spacing,
    window and verdict, on grids of every shape near and across the image's borders, small and
    large; a non-finite corner or a grid under 2 × 2 left to the numpy lines."""
    kernel = pattern_pose._kernel("prediction")
    rng = np.random.default_rng(2)
    verdicts = set()
    for trial in range(400):
        cols, rows = int(rng.integers(2, 11)), int(rng.integers(2, 8))
        w, h = 640, 480
        spacing = 10.0 ** rng.uniform(0.3, 1.7)
        g = np.stack(np.meshgrid(np.arange(cols), np.arange(rows)), axis=-1).reshape(-1, 2) * spacing
        prev = g + rng.uniform(-50.0, 700.0, 2) + rng.normal(0.0, 0.05 * spacing, g.shape)
        motion = rng.normal(0.0, 2.0, prev.shape)
        scale = float(rng.uniform(0.0, 4.0))
        moving = bool(trial % 2)
        pred, pred32 = np.empty_like(prev), np.empty(prev.shape, np.float32)
        got_spacing, got_half, code = kernel(prev, motion, scale, moving, rows, cols, w, h, pred, pred32)
        want = prev + scale * motion if moving else prev
        assert np.array_equal(pred, want) and np.array_equal(pred32, want.astype(np.float32))
        want_spacing = pattern_pose._grid_spacing(want, cols, rows)
        half = pattern_pose._subpix_half(want_spacing)
        lo, hi = want.min(axis=0), want.max(axis=0)
        far = lo[0] < half + 1 or lo[1] < half + 1 or hi[0] > w - half - 2 or hi[1] > h - half - 2
        assert (got_spacing, got_half) == (want_spacing, half)
        assert code == (pattern_pose._TOO_FAR if want_spacing < 4.0 or far else pattern_pose._OK)
        verdicts.add(code)
    assert verdicts == {pattern_pose._OK, pattern_pose._TOO_FAR}
    prev[2, 1] = np.nan
    args = (
        prev,
        motion,
        1.0,
        True,
        rows,
        cols,
        640,
        480,
        np.empty_like(prev),
        np.empty(prev.shape, np.float32),
    )
    assert kernel(*args)[2] == pattern_pose._NOT_FINITE
    one_row = np.zeros((5, 2))
    args = (
        one_row,
        one_row,
        1.0,
        False,
        1,
        5,
        640,
        480,
        np.empty_like(one_row),
        np.empty((5, 2), np.float32),
    )
    assert kernel(*args)[2] == pattern_pose._NOT_FINITE


def test_a_read_only_or_strided_frame_is_tracked_alike_without_a_second_compile(hexapod_frames) -> None:  # type: ignore[no-untyped-def]
    """Frames from np.frombuffer (read-only) or a crop's view (strided) are copied once, not compiled for:
    the tracker's kernels keep one signature each and find the same corners."""
    _camera, pattern, frames = hexapod_frames
    plain, odd = ChessboardTracker(pattern.cols, pattern.rows), ChessboardTracker(pattern.cols, pattern.rows)
    for k, (img, t) in enumerate(frames[:6]):
        want = plain.detect(img, t)
        if k % 2:
            other = np.frombuffer(img.tobytes(), np.uint8).reshape(img.shape)  # read-only
            assert not other.flags.writeable
        else:
            wide = np.zeros((img.shape[0], 2 * img.shape[1]), np.uint8)
            wide[:, ::2] = img
            other = wide[:, ::2]  # a strided view
            assert not other.flags.c_contiguous
        got = odd.detect(other, t)
        assert (want is None) == (got is None)
        if want is not None:
            assert np.array_equal(want, got)
    assert plain.refine_hits >= 3
    assert all(len(k.signatures) == 1 for k in pattern_pose._KERNELS.values()), {
        name: len(k.signatures) for name, k in pattern_pose._KERNELS.items()
    }
