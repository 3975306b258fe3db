"""Velocity and acceleration limits that scale the whole command, keeping its direction.

Clipping each joint separately would change the direction of the twist the law asked for (the
platform would leave the screw path of pose servoing, paper 000 §5.3). Here one scale factor
s ∈ [0, 1] multiplies both the twist and the joint velocities, so ``qdot = D_inv·twist`` still holds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from jointfree.errors import ConfigError


@dataclass(frozen=True)
class Limits:
    """Limits of one command (``None`` = no limit).

    Attributes:
        max_joint_velocity: |q̇_i| bound, m/s or rad/s: a scalar for every joint or one per joint (n,).
        max_linear_velocity_m_s: ‖(vx, vy, vz)‖ bound of the twist, m/s.
        max_angular_velocity_rad_s: ‖(ωx, ωy, ωz)‖ bound of the twist, rad/s.
        max_joint_acceleration: |q̈_i| bound between two commands, m/s² or rad/s² (scalar or (n,)); the
            law's first frame after a reset then commands zero (no period to ramp over yet).
    """

    max_joint_velocity: float | np.ndarray | None = None
    max_linear_velocity_m_s: float | None = None
    max_angular_velocity_rad_s: float | None = None
    max_joint_acceleration: float | np.ndarray | None = None

    def __post_init__(self) -> None:
        for key in ("max_joint_velocity", "max_joint_acceleration"):
            v = getattr(self, key)
            if v is not None and not (np.all(np.isfinite(v)) and np.all(np.asarray(v) > 0)):
                raise ConfigError("limits", key, f"must be > 0 and finite, got {v}")
        for key in ("max_linear_velocity_m_s", "max_angular_velocity_rad_s"):
            v = getattr(self, key)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ConfigError("limits", key, f"must be > 0 and finite, got {v}")

    def velocity_scale(self, qdot: np.ndarray, twist_full: np.ndarray) -> float:
        """Largest s ≤ 1 with s·q̇ and s·twist inside the velocity limits. ``twist_full`` (6,) mobile frame."""
        s = 1.0
        if self.max_joint_velocity is not None:
            peak = np.max(np.abs(qdot) / np.asarray(self.max_joint_velocity, dtype=float))
            if peak > 1.0:
                s = min(s, 1.0 / float(peak))
        if self.max_linear_velocity_m_s is not None:
            v = float(np.linalg.norm(twist_full[:3]))
            if v > self.max_linear_velocity_m_s:
                s = min(s, self.max_linear_velocity_m_s / v)
        if self.max_angular_velocity_rad_s is not None:
            w = float(np.linalg.norm(twist_full[3:]))
            if w > self.max_angular_velocity_rad_s:
                s = min(s, self.max_angular_velocity_rad_s / w)
        return s

    def acceleration_scale(self, qdot: np.ndarray, qdot_prev: np.ndarray, dt_s: float) -> float:
        """s ∈ [0, 1] keeping |s·q̇ − q̇_prev| ≤ a_max·dt for every joint, the largest such s.

        When no s satisfies every joint (the previous command pointed elsewhere), the s that
        minimizes the worst violation is returned, so the command still changes as slowly as it can.
        """
        if self.max_joint_acceleration is None:
            return 1.0
        if dt_s <= 0:
            return 0.0
        a = np.broadcast_to(np.asarray(self.max_joint_acceleration, dtype=float) * dt_s, qdot.shape)
        lo, hi = 0.0, 1.0
        for c, p, ai in zip(qdot, qdot_prev, a):
            if abs(c) < 1e-15:
                if abs(p) > ai:
                    lo, hi = 1.0, 0.0  # infeasible whatever s: fall through to the minimax choice
                continue
            b1, b2 = (p - ai) / c, (p + ai) / c
            lo, hi = max(lo, min(b1, b2)), min(hi, max(b1, b2))
        if lo <= hi:
            return float(hi)
        # Minimax of max_i |s c_i − p_i| − a_i over [0, 1]: a convex piecewise-linear function,
        # so its minimum lies at an end point or at a crossing of two lines; a fine grid is enough here.
        grid = np.linspace(0.0, 1.0, 201)
        viol = np.max(np.abs(np.outer(grid, qdot) - qdot_prev) - a, axis=1)
        return float(grid[int(np.argmin(viol))])
