"""How the measured leg-direction error depends on the view: the camera moved closer, or framing fewer
legs (the measurement behind hil_tests/test_edge_tracker_rendered.py's table and
benchmarks/leg_direction_vs_view.py; both import it from here).

A study on the simulator's rendered frames (:mod:`jointfree.sim_backends.camera_render`, default
appearance), against the exact features of the geometric camera: tracker
(:class:`~jointfree.vision.edge_tracker.LegEdgeTracker`) → :func:`~jointfree.vision.limb_profile.refine_legs`
→ paper 003 eq 8. Frames and units as the project's: poses ``a_T_b`` 4×4, m, px.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from jointfree.control.kinematics.base import ParallelRobot
from jointfree.robots import load_robot
from jointfree.sim_backends.camera_geometric import true_features
from jointfree.sim_backends.camera_render import Renderer
from jointfree.vision.camera_model import CameraModel
from jointfree.vision.camera_setup import CameraSetup, default_camera_setup
from jointfree.vision.edge_tracker import LegEdgeTracker
from jointfree.vision.limb_profile import refine_legs
from jointfree.vision.lines import direction_from_edges, limb_segments

__all__ = [
    "FILL",
    "closer_setup",
    "edge_errors_px",
    "framed_setup",
    "fully_in_view",
    "measure_view",
    "nearest_legs",
    "view_poses",
]


def edge_errors_px(cam: CameraModel, ends: np.ndarray, edges: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(n, 2) px: the largest distance of each valid edge line from the true limb segment's two
    projected ends ``ends`` (n·2, 2, 2); NaN for an invalid edge."""
    line = cam.normal_to_pixel_line(np.where(valid[..., None], edges, np.nan).reshape(-1, 3))
    return np.abs(np.sum(ends * line[:, None, :2], -1) + line[:, None, 2]).max(axis=1).reshape(-1, 2)


def closer_setup(setup: CameraSetup, target_base: np.ndarray, factor: float) -> CameraSetup:
    """The eye-to-hand ``setup`` with its camera moved along the line to ``target_base`` (3,) (base
    frame, m) to ``factor`` × its distance, orientation kept (the target stays where it was in the
    image when it lies on the optical axis). factor 1: ``setup`` itself."""
    assert setup.base_T_cam is not None
    base_T_cam = np.array(setup.base_T_cam)
    base_T_cam[:3, 3] = target_base + factor * (base_T_cam[:3, 3] - target_base)
    return replace(setup, base_T_cam=base_T_cam, source=f"{setup.source}, {factor:g} × distance")


def fully_in_view(
    cam: CameraModel, seg_cam: np.ndarray, radius_m: float, margin_px: float = 3.0
) -> np.ndarray:
    """(n,) bool: both limb segments of each leg (axis ends ``seg_cam`` (n, 2, 3), camera frame, m) in
    front of the camera and inside the image by ``margin_px``."""
    limbs = limb_segments(seg_cam[:, 0], seg_cam[:, 1], radius_m)  # (n, 2 limbs, 2 ends, 3)
    front = np.asarray((limbs[..., 2] > 1e-3).all(axis=(1, 2)))
    px = cam.project(np.where(front[:, None, None, None], limbs, 1.0).reshape(-1, 3)).reshape(-1, 4, 2)
    inside = (
        (px[..., 0] >= margin_px - 0.5)
        & (px[..., 0] <= cam.width - 0.5 - margin_px)
        & (px[..., 1] >= margin_px - 0.5)
        & (px[..., 1] <= cam.height - 0.5 - margin_px)
    ).all(axis=1)
    return np.asarray(front & inside)


FILL = 0.9  # fraction of the half field of view the framed legs may fill (as the default view's)


def view_poses(robot: ParallelRobot, n_poses: int) -> list[np.ndarray]:
    """The poses of hil_tests/test_edge_tracker_rendered.py: home, then ``sample_poses(default_rng(1), ...)``; the first ``n_poses``."""
    return [robot.home_T, *robot.sample_poses(np.random.default_rng(1), 5)][:n_poses]


def framed_setup(
    robot: ParallelRobot, legs: list[int], poses: list[np.ndarray], pad_m: float
) -> tuple[CameraSetup, np.ndarray]:
    """The default setup with its camera orientation kept but moved so that it frames only the legs
    ``legs``: its optical axis through their centroid (base frame, over ``poses``), at the smallest
    distance where both limbs of each of those legs, padded by ``pad_m``, lie within FILL of the half
    field of view at every pose. Returns the setup and the centroid (3,)."""
    default = default_camera_setup(robot)
    assert default.base_T_cam is not None
    R_cam = np.array(default.base_T_cam)[:3, :3]
    seg = np.concatenate([robot.leg_segments(T)[legs] for T in poses])  # (k, 2, 3) base frame
    pts = limb_segments(seg[:, 0], seg[:, 1], robot.leg_radius_m).reshape(-1, 3)
    target = seg.reshape(-1, 3).mean(axis=0)
    a = (pts - target) @ R_cam  # camera-axis coordinates relative to the target
    m = default.model
    tx = FILL * min(m.cx + 0.5, m.width - 0.5 - m.cx) / m.fx
    ty = FILL * min(m.cy + 0.5, m.height - 0.5 - m.cy) / m.fy
    d = float(np.max(np.maximum((np.abs(a[:, 0]) + pad_m) / tx, (np.abs(a[:, 1]) + pad_m) / ty) - a[:, 2]))
    base_T_cam = np.array(default.base_T_cam)
    base_T_cam[:3, 3] = target - d * R_cam[:, 2]
    return replace(default, base_T_cam=base_T_cam, source=f"default, framing legs {legs}"), target


def nearest_legs(robot: ParallelRobot, n: int) -> list[int]:
    """The ``n`` legs whose home-pose midpoints are nearest the default camera (chosen by geometry only)."""
    setup = default_camera_setup(robot)
    assert setup.base_T_cam is not None
    mid = robot.leg_segments(robot.home_T).mean(axis=1)
    return sorted(np.argsort(np.linalg.norm(mid - setup.base_T_cam[:3, 3], axis=1))[:n].tolist())


def measure_view(
    name: str, n_framed: int | None = None, factor: float = 1.0, n_poses: int = 6
) -> dict[str, float]:
    """Tracker → refine_legs → eq 8 on the default appearance (1024×768, textured background, Lambert
    shading, 1 DN noise) on the first ``n_poses`` poses of :func:`view_poses`, seen by the default camera
    either moved along the line to the home legs' centroid to ``factor`` × its distance (``n_framed``
    None), or framing only the ``n_framed`` legs nearest it (:func:`framed_setup`, orientation kept).

    Returns counts (summed over the poses) and statistics over the refined legs whose two limbs are
    fully in view: ``in_view`` legs fully in view, ``both`` of them with both limbs tracked,
    ``refined`` of them refined; ``dir_median_mrad``/``dir_max_mrad``; ``edge_median_px``/
    ``edge_max_px``; ``h_over_r_median``/``h_over_r_max``: ‖h‖/R of those legs (distance of the
    camera centre from the leg axis over the radius, the factor eq 8 multiplies normal errors by);
    ``distance_m``: camera to the target; ``min_legs_per_pose``: fewest such refined legs in a pose.
    """
    robot = load_robot(name)
    poses = view_poses(robot, n_poses)
    if n_framed is None:
        target = robot.leg_segments(robot.home_T).reshape(-1, 3).mean(axis=0)
        setup = closer_setup(default_camera_setup(robot), target, factor)
        legs = list(range(robot.n_legs))
    else:
        legs = nearest_legs(robot, n_framed)
        setup, target = framed_setup(robot, legs, poses, 2.0 * robot.leg_radius_m)
    cam = setup.model
    R = robot.leg_radius_m
    renderer = Renderer(setup, R, seed=0)
    rng = np.random.default_rng(0)
    dirs, edges, hr, per_pose = [], [], [], []
    in_view = both_n = refined_n = 0
    for T in poses:
        seg = robot.leg_segments(T)
        img = renderer.render(T, seg, rng)
        truth = true_features(setup, R, seg, T)
        cam_T_base = setup.cam_T_base(T)
        seg_cam = seg @ cam_T_base[:3, :3].T + cam_T_base[:3, 3]
        cam_T_pattern = setup.cam_T_pattern(T)
        plate = np.column_stack([renderer.plate_outline, np.zeros(len(renderer.plate_outline))])
        plate_cam = [plate @ cam_T_pattern[:3, :3].T + cam_T_pattern[:3, 3]]
        meas = LegEdgeTracker(cam, R).track(img, 0.0, seg_cam, occluders_cam=plate_cam)
        assert meas.edges is not None and meas.edge_valid is not None
        ref = refine_legs(img, cam, meas.edges, meas.edge_valid, seg_cam, R, occluders_cam=plate_cam)
        full = fully_in_view(cam, seg_cam, R)
        both = meas.edge_valid.all(axis=1) & full
        ok = ref.refined & full
        in_view += int(full.sum())
        both_n += int(both.sum())
        refined_n += int(ok.sum())
        per_pose.append(int(ok.sum()))
        u = direction_from_edges(ref.edges[ok])
        dirs.append(np.arccos(np.clip(np.sum(u * truth.directions[0][ok], axis=1), -1.0, 1.0)))
        ends = cam.project(limb_segments(seg_cam[:, 0], seg_cam[:, 1], R).reshape(-1, 3)).reshape(-1, 2, 2)
        err = edge_errors_px(cam, ends, ref.edges, np.repeat(ok[:, None], 2, axis=1))
        edges.append(err[ok].ravel())
        axis = seg_cam[ok, 1] - seg_cam[ok, 0]
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        hr.append(np.linalg.norm(np.cross(seg_cam[ok, 0], axis), axis=1) / R)
    d, e, h = np.concatenate(dirs), np.concatenate(edges), np.concatenate(hr)
    nan = float("nan")
    return {
        "legs_framed": len(legs),
        "factor": factor,
        "distance_m": float(np.linalg.norm(np.asarray(setup.base_T_cam)[:3, 3] - target)),
        "in_view": in_view,
        "both": both_n,
        "refined": refined_n,
        "min_legs_per_pose": min(per_pose),
        "dir_median_mrad": float(np.median(d)) * 1e3 if d.size else nan,
        "dir_max_mrad": float(np.max(d)) * 1e3 if d.size else nan,
        "edge_median_px": float(np.median(e)) if e.size else nan,
        "edge_max_px": float(np.max(e)) if e.size else nan,
        "h_over_r_median": float(np.median(h)) if h.size else nan,
        "h_over_r_max": float(np.max(h)) if h.size else nan,
    }
