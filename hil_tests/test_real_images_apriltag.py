"""On ViSP's real AprilTag image (12 tag36h11 tags): corners within 0.5 px of ViSP's ground truth and
tag poses within 5 mm (ViSP's own test tolerances)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jointfree.vision.camera_model import CameraModel
from jointfree.vision.pattern_pose import AprilTags, detect_apriltags, tag_poses

DATA = Path(__file__).resolve().parents[1].parent / "shared/data/real/visp/apriltag"
pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason=f"real data not present: {DATA}")

CAM = CameraModel(
    np.array([[615.1674805, 0.0, 312.1889954], [0.0, 615.1675415, 243.4373779], [0.0, 0.0, 1.0]]),
    np.zeros(5),
    640,
    480,
)
TAG_SIZE_M = 0.053
# ViSP's tag frame is ours (OpenCV's: x right, y down, z into the tag) turned by π about y (its z points
# out of the tag, towards the camera): R_visp = R_ours · diag(−1, 1, −1). Measured constant on all 12 tags.
VISP_FROM_OURS = np.diag([-1.0, 1.0, -1.0])


def _blocks(path: Path, width: int) -> dict[int, np.ndarray]:
    tokens = path.read_text().split()
    out, i = {}, 0
    while i < len(tokens):
        tag_id = int(tokens[i].rsplit("_", 1)[-1])
        out[tag_id] = np.array(tokens[i + 1 : i + 1 + width], dtype=float)
        i += 1 + width
    return out


def test_corners_within_half_a_pixel_of_ground_truth() -> None:
    img = cv2.imread(str(DATA / "AprilTag.pgm"), cv2.IMREAD_GRAYSCALE)
    truth = {
        k: v.reshape(4, 2)[:, ::-1] for k, v in _blocks(DATA / "ground_truth_detection.txt", 8).items()
    }  # (v, u) → (u, v)
    tags = detect_apriltags(img)
    assert sorted(tags) == sorted(truth) == list(range(8, 20))
    worst = 0.0
    for tag_id, corners in tags.items():
        d = np.linalg.norm(corners[:, None, :] - truth[tag_id][None, :, :], axis=2)
        # ViSP lists the corners in another order (a fixed permutation); match each to its nearest.
        assert len(set(d.argmin(axis=1))) == 4
        worst = max(worst, float(d.min(axis=1).max()))
    assert worst < 0.5, f"worst corner {worst:.3f} px"  # measured 0.35 px


def test_tag_poses_within_5_mm_of_ground_truth() -> None:
    img = cv2.imread(str(DATA / "AprilTag.pgm"), cv2.IMREAD_GRAYSCALE)
    truth = _blocks(DATA / "ground_truth_pose.txt", 6)
    poses = tag_poses(img, CAM, AprilTags(TAG_SIZE_M))
    assert sorted(poses) == sorted(truth)
    worst_t, worst_r = 0.0, 0.0
    for tag_id, pose in poses.items():
        t_err = float(np.linalg.norm(pose.cam_T_pattern[:3, 3] - truth[tag_id][:3]))
        R_visp = Rotation.from_rotvec(truth[tag_id][3:]).as_matrix()
        r_err = float(
            Rotation.from_matrix((pose.cam_T_pattern[:3, :3] @ VISP_FROM_OURS).T @ R_visp).magnitude()
        )
        worst_t, worst_r = max(worst_t, t_err), max(worst_r, r_err)
        assert pose.reprojection_error_px < 1.0
        assert pose.covariance is not None and pose.position_std_m is not None
    assert worst_t < 0.005, f"worst position error {worst_t * 1e3:.2f} mm"  # measured 3.3 mm
    assert worst_r < 0.02, f"worst rotation error {worst_r * 1e3:.1f} mrad"
