"""solve_pose's covariance and conditioning test (issue 11: one ``cv2.invert`` SVD instead of
``np.linalg.svd`` then ``np.linalg.inv``) give the numpy formulas' values: cov = (JᵀJ)⁻¹ σ², σ² the
residual sum of squares over 2k − 6, J the reprojection Jacobian in (rvec, tvec) at the solution,
refused (None) when cond(JᵀJ) ≥ 1e12; the RMS is sqrt(mean of the squared residuals), exactly."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from jointfree.vision.camera_model import CameraModel
from jointfree.vision.pattern_pose import Chessboard, solve_pose

CAM = CameraModel.default(1024, 768, 60.0)


def _numpy_reference(obj: np.ndarray, img: np.ndarray, T: np.ndarray) -> tuple[float, np.ndarray | None]:
    """(RMS px, covariance or None) by the numpy formulas solve_pose used before, at pose T."""
    rvec = cv2.Rodrigues(T[:3, :3])[0]
    proj, jac = cv2.projectPoints(obj, rvec, T[:3, 3], CAM.K, CAM.dist)
    res = proj.reshape(-1, 2) - img
    rms = float(np.sqrt(np.mean(np.sum(res**2, axis=1))))
    J = jac[:, :6]
    JtJ = J.T @ J
    sv = np.linalg.svd(JtJ, compute_uv=False)
    if not (sv[-1] > 0.0 and sv[0] / sv[-1] < 1e12):
        return rms, None
    return rms, np.linalg.inv(JtJ) * (float(np.sum(res**2)) / (2 * len(obj) - 6))


def test_covariance_and_rms_are_the_numpy_formulas_values() -> None:
    board = Chessboard(8, 5, 0.03)
    obj = board.object_points()
    rng = np.random.default_rng(3)
    for _ in range(40):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(rng.uniform(-0.5, 0.5, 3)).as_matrix()
        T[:3, 3] = [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.4, 2.0)]
        px = cv2.projectPoints(obj, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], CAM.K, CAM.dist)[0].reshape(-1, 2)
        img = px + rng.normal(0.0, 0.05, px.shape)
        pose = solve_pose(CAM, obj, img, reject_outliers=False)
        rms, cov = _numpy_reference(obj, img, pose.cam_T_pattern)
        assert pose.covariance is not None and cov is not None
        # The same pose, so the same residuals: the RMS to rounding of the pose's round trip through
        # its matrix; the covariance to rounding × cond(JᵀJ) (measured ≤ 1e-13 relative).
        assert abs(pose.reprojection_error_px - rms) <= 1e-9 * rms
        np.testing.assert_allclose(pose.covariance, cov, rtol=1e-9, atol=1e-9 * np.abs(cov).max())
        assert np.all(np.linalg.eigvalsh(0.5 * (pose.covariance + pose.covariance.T)) > 0)


def test_cv2_invert_svd_returns_the_inverse_condition_number() -> None:
    # solve_pose's refusal test: cv2.invert(JᵀJ, DECOMP_SVD)'s ratio > 1e-12 ⇔ np.linalg.cond < 1e12.
    # A planar board (well conditioned) and collinear points (the rotation about their line
    # unobservable: JᵀJ singular, refused both ways).
    rv, t = np.array([0.1, 0.2, 0.0]), np.array([0.0, 0.0, 1.0])
    board = Chessboard(8, 5, 0.03).object_points()
    line = np.array([[x, 0.0, 0.0] for x in np.linspace(-0.1, 0.1, 8)])
    for obj, refused in ((board, False), (line, True)):
        J = cv2.projectPoints(obj, rv, t, CAM.K, CAM.dist)[1][:, :6]
        JtJ = J.T @ J
        ratio, _ = cv2.invert(JtJ, flags=cv2.DECOMP_SVD)
        sv = np.linalg.svd(JtJ, compute_uv=False)
        assert (not ratio > 1e-12) == refused == (not (sv[-1] > 0.0 and sv[0] / sv[-1] < 1e12))
        if not refused:
            assert abs(ratio - sv[-1] / sv[0]) <= 1e-12 * ratio


def test_ippe_without_coefficients_is_ippe_with_zero_distortion() -> None:
    # solve_pose passes no distortion to IPPE for an undistorted camera: the same pose, bit for bit, as
    # the zero coefficients it passed before (then the same LM refinement).
    board = Chessboard(8, 5, 0.03)
    obj = board.object_points()
    rng = np.random.default_rng(5)
    assert not CAM.has_distortion
    for _ in range(40):
        rv = rng.uniform(-0.5, 0.5, 3)
        t = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.4, 2.0)])
        img = cv2.projectPoints(obj, rv, t, CAM.K, CAM.dist)[0].reshape(-1, 2) + rng.normal(
            0.0, 0.05, (40, 2)
        )
        _, r0, t0 = cv2.solvePnP(obj, img, CAM.K, np.zeros(5), flags=cv2.SOLVEPNP_IPPE)
        r1, t1 = cv2.solvePnPRefineLM(obj, img, CAM.K, CAM.dist, r0, t0)
        pose = solve_pose(CAM, obj, img, reject_outliers=False)
        assert np.array_equal(pose.cam_T_pattern[:3, :3], cv2.Rodrigues(r1.reshape(3))[0])
        assert np.array_equal(pose.cam_T_pattern[:3, 3], t1.reshape(3))
