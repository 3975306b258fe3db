"""Pattern pose (vision.pattern_pose) on the simulator's rendered frames, against the true cam_T_pattern:
the chessboard on the hexapod's and the Par4's platform at 1024×768, eye-to-hand, and back to the
platform pose through paper 000 eq 16 and the mounting transforms."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pytest.importorskip("jointfree.sim_backends.camera_render", reason="the renderer is not built yet")

from jointfree.errors import TrackingLost
from jointfree.robots import load_robot
from jointfree.sim_backends.camera_render import Renderer
from jointfree.vision.camera_setup import default_camera_setup
from jointfree.vision.pattern_pose import base_T_platform_from_pattern, estimate_pose, pattern_from_spec


@pytest.mark.parametrize("name", ["gough_stewart", "par4"])
def test_rendered_chessboard_pose_matches_truth(name: str) -> None:
    robot = load_robot(name)
    setup = default_camera_setup(robot)
    renderer = Renderer(setup, robot.leg_radius_m, seed=0)
    pattern = pattern_from_spec(setup.pattern)
    rng = np.random.default_rng(0)
    found = 0
    for k, T in enumerate([robot.home_T, *robot.sample_poses(np.random.default_rng(2), 3)]):
        img = renderer.render(T, robot.leg_segments(T), rng)
        try:
            pose = estimate_pose(img, setup.model, pattern)
        except TrackingLost:
            # A leg in front of the plate can hide corners: lost, never guessed. Home must be seen.
            assert k > 0, f"{name}: the pattern is not found at home"
            continue
        found += 1
        truth = setup.cam_T_pattern(T)
        err_t = float(np.linalg.norm(pose.cam_T_pattern[:3, 3] - truth[:3, 3]))
        err_r = float(Rotation.from_matrix(pose.cam_T_pattern[:3, :3].T @ truth[:3, :3]).magnitude())
        assert pose.reprojection_error_px < 0.3  # measured ≤ 0.08 px (after dropping occluded corners)
        assert pose.position_std_m is not None
        # The error agrees with the reported covariance (Par4's board is 2 m away: σz ≈ 1.6 mm) ...
        assert err_t < 4.0 * float(np.linalg.norm(pose.position_std_m)) + 0.2e-3, (err_t, pose.position_std_m)
        # ... and is sub-millimetre at the hexapod's 0.97 m (measured ≤ 0.71 mm, ≤ 1.2 mrad).
        if name == "gough_stewart":
            assert err_t < 1e-3, f"{name}: {err_t * 1e3:.2f} mm"
        assert pose.rotation_std_rad is not None
        assert err_r < 4.0 * float(np.linalg.norm(pose.rotation_std_rad)) + 1e-3, (
            err_r,
            pose.rotation_std_rad,
        )
        if name == "gough_stewart":
            assert err_r < 5e-3, f"{name}: {err_r * 1e3:.2f} mrad"
        assert setup.base_T_cam is not None and setup.platform_T_pattern is not None
        base_T_platform = base_T_platform_from_pattern(
            pose.cam_T_pattern,
            "eye_to_hand",
            base_T_cam=setup.base_T_cam,
            platform_T_pattern=setup.platform_T_pattern,
        )
        assert (
            np.linalg.norm(base_T_platform[:3, 3] - T[:3, 3])
            < 4.0 * float(np.linalg.norm(pose.position_std_m)) + 1e-3
        )
    assert found >= 2
