"""Rendered frames are accurate enough for sub-pixel vision: limb edges where the analytic projection
puts them (≤ 0.3 px, with and without lens distortion), and the pattern pose recovered by
cv2.findChessboardCorners + cv2.solvePnP within 0.2 mm / 0.5 mrad at the default distance."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from jointfree.control.kinematics.base import ParallelRobot, inverse_pose, se3_log
from jointfree.robots import load_robot
from jointfree.sim_backends.camera_render import Renderer, RenderOptions, plate_outline_for
from jointfree.vision.camera_model import CameraModel
from jointfree.vision.camera_setup import CameraSetup, default_camera_setup, load_camera_setup
from jointfree.vision.lines import limb_segments

FLAT = RenderOptions(background="plain", ambient=1.0, sensor_noise_dn=0.0)


def _renderer(robot: ParallelRobot, setup: CameraSetup, options: RenderOptions) -> Renderer:
    seg = robot.leg_segments(robot.home_T)
    inv = inverse_pose(robot.home_T)
    outline = plate_outline_for(setup, seg[:, 1] @ inv[:3, :3].T + inv[:3, 3], 0.03)
    return Renderer(setup, robot.leg_radius_m, outline, options, seed=1)


def _edge_offsets(
    image: np.ndarray,
    setup: CameraSetup,
    seg_cam: np.ndarray,
    radius: float,
    inside_dn: float,
    outside_dn: float,
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Independent sub-pixel edge measurement: for points of each analytic limb (distorted projection),
    read the image along the local normal (bilinear) and locate the edge by the area of the step
    (exact for a box-filtered step between two flat levels). Returns per edge (analytic px (k, 2),
    signed offsets (k,) px, positive outward, the rendered edge points (k, 2)); profiles disturbed by
    other objects are left out."""
    model = setup.model
    img = image.astype(np.float32)
    limbs = limb_segments(seg_cam[:, 0], seg_cam[:, 1], radius)  # (n, 2, 2, 3)
    lam = np.linspace(0.15, 0.85, 40)
    s = np.arange(-5.0, 5.0 + 1e-9, 0.25)
    out = []
    for i in range(len(seg_cam)):
        axis_px = model.project(seg_cam[i, 0] + lam[:, None] * (seg_cam[i, 1] - seg_cam[i, 0]))
        for j in range(2):
            a, b = limbs[i, j]
            P = a + lam[:, None] * (b - a)
            p = model.project(P)
            t = model.project(P + 1e-4 * (b - a)) - model.project(P - 1e-4 * (b - a))
            nrm = np.stack([-t[:, 1], t[:, 0]], 1)
            nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
            nrm *= np.sign(np.sum(nrm * (p - axis_px), axis=1))[:, None]  # outward
            xs = (p[:, None, 0] + s[None] * nrm[:, None, 0]).astype(np.float32)
            ys = (p[:, None, 1] + s[None] * nrm[:, None, 1]).astype(np.float32)
            prof = cv2.remap(
                img, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1000.0
            )
            clean = (np.abs(prof[:, :8] - inside_dn) < 0.5).all(1) & (
                np.abs(prof[:, -8:] - outside_dn) < 0.5
            ).all(1)
            frac = (prof - outside_dn) / (inside_dn - outside_dn)
            pos = s[0] + np.sum(frac[:, :-1] + frac[:, 1:], axis=1) * 0.5 * 0.25  # trapezoid area
            out.append((p[clean], pos[clean], (p + pos[:, None] * nrm)[clean]))
    return out


@pytest.mark.parametrize("distorted", [False, True])
def test_rendered_limb_edges_match_the_analytic_projection(distorted: bool) -> None:
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    if distorted:
        K = setup.model.K
        model = CameraModel(K, np.array([-0.15, 0.05, 0.0005, -0.0004, 0.0]), 1024, 768)
        setup = CameraSetup(model, setup.mount, setup.base_T_cam, setup.platform_T_pattern, setup.pattern)
    T = robot.home_T
    seg = robot.leg_segments(T)
    image = _renderer(robot, setup, FLAT).render_radiance(T, seg)
    cam_T_base = setup.cam_T_base(T)
    seg_cam = seg @ cam_T_base[:3, :3].T + cam_T_base[:3, 3]
    results = _edge_offsets(image, setup, seg_cam, robot.leg_radius_m, FLAT.leg_albedo_dn, FLAT.background_dn)
    measured = [r for r in results if len(r[1]) >= 10]
    assert len(measured) >= 8, "most of the 12 limb edges must be clear of other objects somewhere"
    worst = max(float(np.max(np.abs(off))) for _, off, _ in measured)
    assert worst < 0.3, f"a rendered edge point is {worst:.3f} px from the analytic limb"
    if not distorted:
        # Fit a line to each rendered edge; it must lie within 0.3 px of the analytic line over the edge.
        for p, _, q in measured:
            vx, vy, x0, y0 = (
                float(v) for v in cv2.fitLine(q.astype(np.float32), cv2.DIST_L2, 0, 1e-6, 1e-6).ravel()
            )
            dist_ends = np.abs((p[[0, -1], 0] - x0) * vy - (p[[0, -1], 1] - y0) * vx)
            assert float(dist_ends.max()) < 0.3, f"fitted edge {dist_ends.round(3)} px from the analytic one"


def _chessboard_pose(image: np.ndarray, setup: CameraSetup, true_cam_T_pattern: np.ndarray) -> np.ndarray:
    pat = setup.pattern
    ok, corners = cv2.findChessboardCorners(image, (pat.cols, pat.rows), flags=cv2.CALIB_CB_ADAPTIVE_THRESH)
    assert ok, "the rendered chessboard is not found by OpenCV"
    obj = pat.object_points()
    proj = setup.model.project(obj @ true_cam_T_pattern[:3, :3].T + true_cam_T_pattern[:3, 3])
    # cornerSubPix's window must stay well inside one square: a window reaching the neighbouring
    # corners biases it (here 11 px for 13 px squares tripled the rotation error).
    square_px = float(np.min(np.linalg.norm(np.diff(proj.reshape(pat.rows, pat.cols, 2), axis=1), axis=-1)))
    win = int(np.clip(0.3 * square_px, 2, 5))
    corners = cv2.cornerSubPix(
        image, corners, (win, win), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    ).reshape(-1, 2)
    if np.linalg.norm(corners[0] - proj[0]) > np.linalg.norm(corners[-1] - proj[0]):
        corners = corners[::-1]  # OpenCV may start from the other end of the board
    ok, rvec, tvec = cv2.solvePnP(obj, corners, setup.model.K, setup.model.dist, flags=cv2.SOLVEPNP_ITERATIVE)
    assert ok
    est = np.eye(4)
    est[:3, :3] = cv2.Rodrigues(rvec)[0]
    est[:3, 3] = tvec.ravel()
    return est


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_pattern_pose_from_a_rendered_frame_by_solvepnp(seed: int) -> None:
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    T = robot.home_T
    renderer = _renderer(robot, setup, RenderOptions(sensor_noise_dn=1.0))  # textured background, noise
    image = renderer.render(T, robot.leg_segments(T), np.random.default_rng(seed))
    true = setup.cam_T_pattern(T)
    est = _chessboard_pose(image, setup, true)
    err = se3_log(inverse_pose(true) @ est)
    dt_mm = 1e3 * float(np.linalg.norm(est[:3, 3] - true[:3, 3]))
    dr_mrad = 1e3 * float(np.linalg.norm(err[3:]))
    assert dt_mm < 0.2, f"translation error {dt_mm:.3f} mm at {np.linalg.norm(true[:3, 3]):.2f} m"
    assert dr_mrad < 0.5, f"rotation error {dr_mrad:.3f} mrad"


def test_apriltag_is_detected_with_its_id_and_corners() -> None:
    """cv2.aruco finds the tag with its id; its sub-pixel outer corners land within 0.3 px (measured
    0.18–0.25 px, all outwards: cornerSubPix on an L-shaped corner is biased, which a 4-point pose
    turns into ~3 mm of depth at 1 m — the chessboard is the accurate pattern)."""
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot, pattern_kind="apriltag")
    T = robot.home_T
    image = _renderer(robot, setup, RenderOptions()).render(
        T, robot.leg_segments(T), np.random.default_rng(0)
    )
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11), params)
    corners, ids, _ = det.detectMarkers(image)
    assert ids is not None and ids.ravel().tolist() == [setup.pattern.tag_id]
    true = setup.cam_T_pattern(T)
    obj = setup.pattern.object_points()
    proj = setup.model.project(obj @ true[:3, :3].T + true[:3, 3])
    err = np.linalg.norm(corners[0].reshape(4, 2) - proj, axis=1)
    assert float(err.max()) < 0.3, f"tag corners {err.round(3)} px from the analytic projection"


def test_renderer_limb_normals_are_the_vision_modules() -> None:
    from jointfree.sim_backends.camera_render import _limb_pair
    from jointfree.vision.lines import limb_normals

    rng = np.random.default_rng(0)
    for _ in range(20):
        P0 = rng.uniform(-0.5, 0.5, 3) + np.array([0.0, 0.0, 1.5])
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        h = np.cross(P0, u)
        hn = float(np.linalg.norm(h))
        mine = _limb_pair(*u, *(h / hn), 0.02 / hn)
        np.testing.assert_allclose(mine, limb_normals(u, h, 0.02), atol=1e-12)


@pytest.mark.parametrize("name", ["gough_stewart", "par4"])
def test_fast_leg_path_matches_the_general_per_pixel_path(name: str) -> None:
    """The undistorted camera draws legs from row spans with affine per-pixel quantities; the general
    path (kept for legs whose end hugs the near plane) evaluates every pixel from its ray. Two
    independent implementations of the same shading and box-filter coverage: over the middle 20–80 %
    of every leg (the ends are modelled differently) they agree to 0.05 DN (measured ≤ 0.01)."""
    robot = load_robot(name)
    setup = default_camera_setup(robot)
    T = robot.home_T
    seg = robot.leg_segments(T)
    fast = _renderer(robot, setup, FLAT)
    general = _renderer(robot, setup, FLAT)
    general._draw_leg_undistorted = lambda *a, **k: False
    general._reference_kernels = True  # the per-leg Python path (else the compiled frame draws every leg)
    for r in (fast, general):
        r._draw_plate = lambda *a, **k: None  # legs only
    a = fast.render_radiance(T, seg)
    b = general.render_radiance(T, seg)
    cam_T_base = setup.cam_T_base(T)
    seg_cam = seg @ cam_T_base[:3, :3].T + cam_T_base[:3, 3]
    H, W = a.shape
    vv, uu = np.mgrid[0:H, 0:W]
    middles = np.zeros((H, W), dtype=bool)
    for i in range(len(seg_cam)):
        p0, p1 = setup.model.project(seg_cam[i])
        e = (p1 - p0) / np.linalg.norm(p1 - p0)
        along = (uu - p0[0]) * e[0] + (vv - p0[1]) * e[1]
        across = np.abs((vv - p0[1]) * e[0] - (uu - p0[0]) * e[1])
        half_px = setup.model.fx * robot.leg_radius_m / float(seg_cam[i, :, 2].min())
        length = float(np.linalg.norm(p1 - p0))
        middles |= (along > 0.2 * length) & (along < 0.8 * length) & (across < half_px + 3.0)
    assert middles.sum() > 5000
    diff = np.abs(a - b)[middles]
    assert float(diff.max()) < 0.05, f"fast and general leg paths differ by {diff.max():.3f} DN"
    # Both draw something there: the leg, not only background.
    assert float(np.mean(a[middles] > FLAT.background_dn + 50)) > 0.5


def test_a_leg_in_front_hides_the_one_behind_whatever_their_mean_depths() -> None:
    """Paper 001 §8: where two legs cross in the image, the nearer one hides the other. Here leg A is
    nearer at the crossing but farther on average than leg B, so that drawing far-to-near by mean depth
    alone would paint B over A: the z-buffer must keep A in front there, and B visible elsewhere."""
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    assert setup.base_T_cam is not None
    opts = RenderOptions(background="plain", ambient=0.3, sensor_noise_dn=0.0, optics_blur_px=0.0)
    # Camera frame: A through the optical axis at 0.6 m, receding to 1.6 m; B across it at 0.8 m.
    a_cam = np.array([[-0.03, 0.0, 0.5], [0.3, 0.0, 1.6]])
    b_cam = np.array([[0.0, -0.15, 0.8], [0.0, 0.15, 0.8]])
    assert a_cam[:, 2].mean() > b_cam[:, 2].mean()

    def to_base(p: np.ndarray) -> np.ndarray:
        return p @ setup.base_T_cam[:3, :3].T + setup.base_T_cam[:3, 3]

    def render(*legs: np.ndarray) -> np.ndarray:
        r = Renderer(setup, 0.01, options=opts, seed=0)
        r._draw_plate = lambda *a, **k: None  # legs only
        return r.render_radiance(robot.home_T, np.array([to_base(leg) for leg in legs]))

    both, only_a, only_b = render(a_cam, b_cam), render(a_cam), render(b_cam)
    bg = opts.background_dn
    inside_a = only_a > bg + 1.0
    inside_b = only_b > bg + 1.0
    crossing = inside_a & inside_b
    assert crossing.sum() > 100, "the legs must cross in the image"
    # The test means something: A and B look different at the crossing.
    assert float(np.median(np.abs(only_a - only_b)[crossing])) > 5.0
    # Deep inside A (fully covered) at the crossing: A only; elsewhere on B: B.
    core_a = cv2.erode(inside_a.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert float(np.abs(both - only_a)[crossing & core_a].max()) < 0.5
    core_b = cv2.erode(inside_b.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool) & ~inside_a
    assert core_b.sum() > 100
    assert float(np.abs(both - only_b)[core_b].max()) < 0.5


@pytest.mark.parametrize("camera", ["default", "industrial_1024"])
def test_a_frame_does_not_depend_on_the_frames_before_it(camera: str) -> None:
    """The z-buffer persists between frames (only what the last frame drew is reset) and print textures
    are cached per scale: neither may leak, so pose A renders the same before and after pose B."""
    robot = load_robot("gough_stewart")
    setup = load_camera_setup(robot, camera)
    r = _renderer(robot, setup, RenderOptions(sensor_noise_dn=0.0))
    poses = robot.sample_poses(np.random.default_rng(5), 2, spread=0.6)
    first = r.render_radiance(poses[0], robot.leg_segments(poses[0])).copy()
    other = r.render_radiance(poses[1], robot.leg_segments(poses[1]))
    again = r.render_radiance(poses[0], robot.leg_segments(poses[0]))
    assert float(np.abs(other - first).max()) > 10.0  # the poses differ visibly
    np.testing.assert_array_equal(again, first)
