"""On ViSP's real cylinder sequence (a 0.04 m-radius cardboard tube, 30 frames, 640×480): from the CAD
model and the object pose given for frame 0, the leg-edge tracker finds both limb lines in frame 0 and
follows them through every frame without a loss or a jump."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jointfree.vision.camera_model import CameraModel
from jointfree.vision.edge_tracker import EdgeTrackerParams, LegEdgeTracker
from jointfree.vision.lines import line_distance_px

DATA = Path(__file__).resolve().parents[1].parent / "shared/data/real/visp/cylinder_sequence"
pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason=f"real data not present: {DATA}")

RADIUS_M = 0.04


def _model() -> tuple[CameraModel, np.ndarray]:
    """Intrinsics of camera.xml and the tube axis (2, 3) in the camera frame of frame 0, from the .cao
    model (points 8 and 9) and cube.0.pos (t in m, θu in rad)."""
    xml = (DATA / "camera.xml").read_text()

    def tag(name: str) -> float:
        return float(xml.split(f"<{name}>")[1].split("<")[0])

    K = np.array([[tag("px"), 0.0, tag("u0")], [0.0, tag("py"), tag("v0")], [0.0, 0.0, 1.0]])
    cam = CameraModel(K, np.zeros(5), 640, 480)
    lines = [ln.split("#")[0].split() for ln in (DATA / "cube_and_cylinder.cao").read_text().splitlines()]
    pts = [list(map(float, ln)) for ln in lines if len(ln) == 3]
    # The cylinder line "8 9 0.04" is the last 3-field line; points are the first 10.
    obj_pts = np.array(pts[:10])
    cyl = [ln for ln in lines if len(ln) == 3 and ln[2] == "0.04"]
    assert cyl, "cylinder entry not found in the .cao model"
    i, j = int(cyl[0][0]), int(cyl[0][1])
    pos = np.loadtxt(DATA / "cube.0.pos")
    R = Rotation.from_rotvec(pos[3:]).as_matrix()
    axis_cam = obj_pts[[i, j]] @ R.T + pos[:3]
    return cam, axis_cam


def _frames() -> list[np.ndarray]:
    files = sorted(DATA.glob("image*.pgm"))
    assert len(files) == 30
    frames = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    assert all(f is not None for f in frames)
    return [np.asarray(f) for f in frames]


def test_model_puts_the_tube_in_view() -> None:
    cam, axis = _model()
    assert 0.3 < axis[:, 2].min() < 1.0  # the tube stands ~0.5 m in front of the camera
    assert cam.in_image(cam.project(axis)).all()


def test_both_limbs_found_in_frame0_and_followed_through_30_frames() -> None:
    cam, axis = _model()
    frames = _frames()
    tracker = LegEdgeTracker(cam, RADIUS_M, EdgeTrackerParams(search_px=10), reacquire=False)
    model_edges, _ = tracker.predict_from_segments(axis[None])
    prev = None
    jumps, shift_from_model = [], []
    for k, img in enumerate(frames):
        meas = tracker.track(img, k / 30.0, axis[None] if k == 0 else None)
        res = tracker.last_result
        assert res is not None
        assert meas.edge_valid is not None and meas.edge_valid.all(), f"frame {k}: lost {res.reason}"
        assert meas.edges is not None and meas.directions is not None
        assert (res.inlier_ratio >= 0.8).all(), f"frame {k}: inlier ratio {res.inlier_ratio}"
        assert (res.residual_px < 0.5).all(), f"frame {k}: residual {res.residual_px} px"
        edges = meas.edges[0]
        if k == 0:
            # The model prediction is a few px off (the README: residual distortion of 1–5 px).
            shift_from_model = [float(line_distance_px(cam, edges[j], model_edges[0, j])) for j in range(2)]
        if prev is not None:
            jumps.append(max(float(line_distance_px(cam, edges[j], prev[j])) for j in range(2)))
        prev = edges
    assert max(shift_from_model) < 8.0, shift_from_model
    # The camera barely moves in this sequence: a frame-to-frame jump over 1 px would be a tracking error.
    assert max(jumps) < 1.0, f"largest frame-to-frame jump {max(jumps):.2f} px"


def test_limb_radius_consistency_in_frame0() -> None:
    """The distance of the recovered axis (eqs 12–13 with R = 0.04 m) matches the model's within 10 %."""
    cam, axis = _model()
    tracker = LegEdgeTracker(cam, RADIUS_M, EdgeTrackerParams(search_px=10), reacquire=False)
    meas = tracker.track(_frames()[0], 0.0, axis[None])
    assert meas.moments is not None and meas.directions is not None
    u_model = (axis[1] - axis[0]) / np.linalg.norm(axis[1] - axis[0])
    h_model = np.cross(axis[0], u_model)
    ang = np.arccos(np.clip(abs(meas.directions[0] @ u_model), -1, 1))
    assert ang < 0.03, f"direction {ang * 1e3:.1f} mrad from the model"
    assert abs(np.linalg.norm(meas.moments[0]) / np.linalg.norm(h_model) - 1.0) < 0.1
