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

import math
from typing import Any

import numpy as np

from jointfree.control.kinematics.base import ParallelRobot, inverse_pose, pack
from jointfree.control.laws.base import STOP_TRACKING, Law, Step, StepFailure
from jointfree.control.laws.conditioning import ConditioningMonitor
from jointfree.control.laws.gains import Gain
from jointfree.control.laws.interaction import pose_error, rotvec_fast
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
        s, L = pose_error_and_interaction(T_hat, self._target_list)
        if self._all_axes:
            return Step(error=s, N=L, base_T_platform=T_hat, square=True)
        return Step(error=s[self._axes], N=L[self._ix], base_T_platform=T_hat, square=True)

    def set_target(self, base_T_target: np.ndarray) -> None:
        super().set_target(base_T_target)
        self._target_list = self.base_T_target[:3].tolist()
        self._ix = np.ix_(self._axes, self._axes)
        self._all_axes = self._axes == [0, 1, 2, 3, 4, 5]


def pose_error_and_interaction(
    base_T_platform: np.ndarray, target: list[list[float]]
) -> tuple[np.ndarray, np.ndarray]:
    """(s (6,), L (6, 6)) of :func:`.interaction.pose_error` / ``pose_interaction`` for ᵐT_m* = T̂⁻¹·T*,
    on Python floats (``target``: the top 3×4 of T* as nested lists); scipy only near θ = π."""
    (a00, a01, a02, a03), (a10, a11, a12, a13), (a20, a21, a22, a23), _ = base_T_platform.tolist()
    (b00, b01, b02, b03), (b10, b11, b12, b13), (b20, b21, b22, b23) = target
    # ᵐT_m* = [Aᵀ B, Aᵀ(b − a)]
    c00 = a00 * b00 + a10 * b10 + a20 * b20
    c11 = a01 * b01 + a11 * b11 + a21 * b21
    c22 = a02 * b02 + a12 * b12 + a22 * b22
    c01 = a00 * b01 + a10 * b11 + a20 * b21
    c10 = a01 * b00 + a11 * b10 + a21 * b20
    c02 = a00 * b02 + a10 * b12 + a20 * b22
    c20 = a02 * b00 + a12 * b10 + a22 * b20
    c12 = a01 * b02 + a11 * b12 + a21 * b22
    c21 = a02 * b01 + a12 * b11 + a22 * b21
    d0, d1, d2 = b03 - a03, b13 - a13, b23 - a23
    t0 = a00 * d0 + a10 * d1 + a20 * d2
    t1 = a01 * d0 + a11 * d1 + a21 * d2
    t2 = a02 * d0 + a12 * d1 + a22 * d2
    cos = (c00 + c11 + c22 - 1.0) / 2.0
    if cos < -0.99:  # near θ = π the closed form is ill-posed (as interaction.rotvec_fast)
        R = np.array([[c00, c01, c02], [c10, c11, c12], [c20, c21, c22]])
        r0, r1, r2 = rotvec_fast(R).tolist()
    else:
        theta = math.acos(min(1.0, cos))
        k = 0.5 if theta < 1e-6 else theta / (2.0 * math.sin(theta))
        r0, r1, r2 = k * (c21 - c12), k * (c02 - c20), k * (c10 - c01)
    # L = [[−I, [t]×], [0, −L_ω]], L_ω = I − W/2 + coef W² (interaction.inverse_left_jacobian_so3)
    th2 = r0 * r0 + r1 * r1 + r2 * r2
    theta = math.sqrt(th2)
    if theta < 1e-8:
        coef = 1.0 / 12.0
    else:
        coef = 1.0 / th2 - (1.0 + math.cos(theta)) / (2.0 * theta * math.sin(theta))
    # W² = r rᵀ − θ² I
    w00, w11, w22 = r0 * r0 - th2, r1 * r1 - th2, r2 * r2 - th2
    w01, w02, w12 = r0 * r1, r0 * r2, r1 * r2
    sL = pack(
        (
            t0, t1, t2, r0, r1, r2,
            -1.0, 0.0, 0.0, 0.0, -t2, t1,
            0.0, -1.0, 0.0, t2, 0.0, -t0,
            0.0, 0.0, -1.0, -t1, t0, 0.0,
            0.0, 0.0, 0.0, -1.0 - coef * w00, -0.5 * r2 - coef * w01, 0.5 * r1 - coef * w02,
            0.0, 0.0, 0.0, 0.5 * r2 - coef * w01, -1.0 - coef * w11, -0.5 * r0 - coef * w12,
            0.0, 0.0, 0.0, -0.5 * r1 - coef * w02, 0.5 * r0 - coef * w12, -1.0 - coef * w22,
        )
    )  # fmt: skip
    return sL[:6], sL[6:].reshape(6, 6)
