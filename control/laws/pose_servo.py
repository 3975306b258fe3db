"""3D pose servoing (paper 000 eqs 10–17): the platform pose measured from a pattern, servoed to a target.

s = (ᵐt_m*, θu) of ᵐT_m* = T̂⁻¹·T*, the target frame seen from the current one; ṡ = L(s)·τ (eq 12);
τ = −λ L⁻¹ s (eq 13); q̇ = D_inv(T̂)·τ (eq 15). With the error expressed in the current frame, ω = λθu
keeps a fixed axis and ᵐt_m* decays exponentially in the rotating frame: translation and rotation are
decoupled and the path is a screw (paper 000 §5.3, Fig. 6).

The mobile frame m is the platform frame (the robot model's D_inv is written there); the pattern pose
is turned into the platform pose with the camera extrinsics — eye-to-hand (eq 16):
T̂ = base_T_cam·cam_T_pattern·pattern_T_platform; eye-in-hand (eq 17): T̂ = base_T_pattern·
(cam_T_pattern)⁻¹·cam_T_platform. Robots with fewer than six degrees of freedom servo the components
of s over ``robot.twist_axes`` with the matching block of L.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from jointfree.control.kinematics.base import ParallelRobot, inverse_pose
from jointfree.control.laws.base import STOP_TRACKING, Law, Step, StepFailure
from jointfree.control.laws.conditioning import ConditioningMonitor
from jointfree.control.laws.gains import Gain
from jointfree.control.laws.interaction import pose_error, pose_interaction
from jointfree.control.laws.limits import Limits
from jointfree.vision.features import Measurement


class PoseServoLaw(Law):
    """Position-based (3D pose) visual servoing; desired feature: the pattern pose at the target (4, 4)."""

    name = "pose"
    required_features = "pose"

    def __init__(
        self,
        robot: ParallelRobot,
        camera: Any,
        base_T_target: np.ndarray,
        *,
        gain: Gain | float | None = None,
        limits: Limits | None = None,
        monitor: ConditioningMonitor | None = None,
    ) -> None:
        self._axes = list(robot.twist_axes)
        super().__init__(robot, camera, base_T_target, gain=gain, limits=limits, monitor=monitor)

    def _desired(self, base_T_target: np.ndarray) -> np.ndarray:
        return self.camera.cam_T_pattern_from_platform(base_T_target)

    def error_of(self, base_T_platform: np.ndarray) -> np.ndarray:
        """s (6,) for a platform pose, m and rad."""
        return pose_error(inverse_pose(base_T_platform) @ self.base_T_target)

    def _step(self, measurement: Measurement) -> Step:
        if measurement.cam_T_pattern is None:
            raise StepFailure(STOP_TRACKING, "the measurement has no pattern pose")
        cam_T_pattern = np.asarray(measurement.cam_T_pattern, dtype=float)
        if cam_T_pattern.shape != (4, 4):
            raise StepFailure(
                "bad_measurement", f"cam_T_pattern has shape {cam_T_pattern.shape}, expected (4, 4)"
            )
        T_hat = self.camera.base_T_platform_from_pattern(cam_T_pattern)
        s = self.error_of(T_hat)
        L = pose_interaction(s)
        ax = self._axes
        return Step(error=s[ax], N=L[np.ix_(ax, ax)], base_T_platform=T_hat, square=True)
