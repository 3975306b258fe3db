"""Sessions with a hidden actuator effect, for the tests that require diagnosis to find it.

The plant is the simulator's own definition of every effect: the commanded joint velocities run
through :func:`jointfree.sim_backends.effects.simulate_effects` at the plant's 1 kHz step, the true
joint positions are home plus that displacement, the true pose is the robot's FK of them, and the
measured pose is the true pose with camera noise (translation σ in m per axis, rotation σ in rad per
axis, applied in the mobile frame). Commands and camera run at different rates and phases.

The excitation is designed in joint space, independently per actuator, so that every effect is
visible on every actuator and no two actuators move alike: a random sequence of dwells, slow segments
(1.5–6 mm/s on the hexapod — across the deadband range) and fast ones (10–30 mm/s), each of random
sign, so there are many reversals; the sign is pulled back toward mid-stroke when the planned joint
strays from home, and segments end before a joint leaves ±10 % of its stroke. Speeds scale with the stroke for other robots.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from jointfree.control.kinematics.base import ParallelRobot, rotvec_from_pose
from jointfree.errors import KinematicsError
from jointfree.sim_backends.effects import EffectSpec, simulate_effects

# Realistic ranges of issue 9, SI. Gain excludes ±3 % around 1: a 0.5 % gain error moves a joint
# 0.1 mm over a 20 mm stroke, under the camera noise, and no test could honestly require finding it.
RANGES: dict[str, tuple[float, float]] = {
    "delay": (0.010, 0.080),
    "lag": (0.020, 0.100),
    "gain": (0.03, 0.10),  # |k − 1|, sign drawn separately
    "deadband": (0.0005, 0.003),
    "backlash": (0.0002, 0.0015),
}

HEXAPOD_STROKE_M = 0.1
"""The stroke the excitation speeds are designed for; other robots scale by their own stroke."""


@dataclass
class Session:
    """A generated recording (what the CSV holds) and its truth.

    Attributes:
        t_cmd_s: (j,) command times, s. qdot_cmd: (j, n) commands, m/s or rad/s (ZOH).
        t_pose_s: (k,) camera times as written (clock offset included), s.
        pose: (k, 6) measured pose components x, y, z, rx, ry, rz, m and rad.
        true_pose: (k, 6) the plant's true pose, same layout.
        specs: the hidden effects.
    """

    t_cmd_s: np.ndarray
    qdot_cmd: np.ndarray
    t_pose_s: np.ndarray
    pose: np.ndarray
    true_pose: np.ndarray
    specs: list[EffectSpec]


def random_effect(
    rng: np.random.Generator,
    n_actuators: int,
    *,
    types: Sequence[str] = tuple(RANGES),
    p_common: float = 0.25,
    exclude_actuators: Sequence[int | None] = (),
    exclude_types: Sequence[str] = (),
) -> EffectSpec:
    """One effect drawn from :data:`RANGES`: a type, an actuator (1-based) or all (None), a magnitude."""
    choices = [t for t in types if t not in exclude_types]
    etype = str(rng.choice(choices))
    candidates: list[int | None] = [None, *range(1, n_actuators + 1)]
    candidates = [a for a in candidates if a not in exclude_actuators]
    common_ok = None in candidates
    per = [a for a in candidates if a is not None]
    actuator: int | None
    if common_ok and (not per or rng.random() < p_common):
        actuator = None
    else:
        actuator = int(rng.choice(per))
    lo, hi = RANGES[etype]
    value = float(rng.uniform(lo, hi))
    if etype == "gain":
        value = 1.0 + value * (1.0 if rng.random() < 0.5 else -1.0)
    return EffectSpec(etype, actuator, value)


def excitation(
    robot: ParallelRobot,
    rng: np.random.Generator,
    duration_s: float,
    rate_hz: float,
    *,
    excursion: float = 0.1,
) -> tuple[np.ndarray, np.ndarray]:
    """Joint-velocity commands (t (j,), qdot (j, n)) with reversals, slow and fast segments and dwells.

    Each planned joint stays within ±``excursion``·stroke of home: the hexapod's legs are nearly
    vertical, so independent leg motions of more than about ±10 mm tilt the platform by tenths of a
    radian and approach singular poses.
    """
    n = robot.n_legs
    dt = 1.0 / rate_hz
    t = np.arange(int(round(duration_s * rate_hz))) * dt
    span = float(np.mean(robot.joint_limits[:, 1] - robot.joint_limits[:, 0]))
    scale = span / HEXAPOD_STROKE_M
    bound = excursion * span
    qdot = np.zeros((t.size, n))
    for j in range(n):
        i = 0
        planned = 0.0  # displacement from home of the commanded integral
        while i < t.size:
            kind = rng.choice(["dwell", "slow", "fast", "fast"])
            seg_s = rng.uniform(0.15, 0.4) if kind == "dwell" else rng.uniform(0.2, 1.2)
            if kind == "dwell":
                speed = 0.0
            elif kind == "slow":
                speed = rng.uniform(1.5e-3, 6e-3) * scale
            else:
                speed = rng.uniform(10e-3, 30e-3) * scale
            sign = 1.0 if rng.random() < 0.5 else -1.0
            if abs(planned) > 0.5 * bound:
                sign = -float(np.sign(planned))
            m = max(1, int(round(seg_s * rate_hz)))
            if speed > 0:
                # Stop the segment before the planned joint leaves ±bound around home.
                room = bound - sign * planned
                m = max(1, min(m, int(room / (speed * dt))))
            qdot[i : i + m, j] = sign * speed
            planned += sign * speed * m * dt
            i += m
    qdot[-1] = 0.0
    return t, qdot


def _noisy(rng: np.random.Generator, T: np.ndarray, sigma_t_m: float, sigma_r_rad: float) -> np.ndarray:
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ Rotation.from_rotvec(rng.normal(0.0, sigma_r_rad, 3)).as_matrix()
    out[:3, 3] = T[:3, 3] + rng.normal(0.0, sigma_t_m, 3)
    return out


def generate_session(
    robot: ParallelRobot,
    specs: Sequence[EffectSpec],
    rng: np.random.Generator,
    *,
    duration_s: float = 30.0,
    cmd_rate_hz: float = 200.0,
    cam_rate_hz: float = 100.0,
    sigma_t_m: float = 1e-4,
    sigma_r_rad: float = 5e-4,
    clock_offset_s: float = 0.0,
    truth: ParallelRobot | None = None,
) -> Session:
    """Simulate a session of ``robot`` whose actuators have ``specs`` (see module docstring).

    ``truth`` (default ``robot``) is the geometry the plant really has — a geometric error when it
    differs; ``clock_offset_s`` is added to the camera's time stamps (a second clock).
    """
    truth = robot if truth is None else truth
    t_cmd, qdot = excitation(robot, rng, duration_s, cmd_rate_hz)
    phase = rng.uniform(0.0, 1.0 / cam_rate_hz)
    t_cam = np.arange(phase, t_cmd[-1], 1.0 / cam_rate_hz)
    t_all = np.union1d(t_cmd, t_cam)
    owner = np.clip(np.searchsorted(t_cmd, t_all, side="right") - 1, 0, t_cmd.size - 1)
    dq = simulate_effects(list(specs), t_all, qdot[owner], dt_s=1e-3)[np.searchsorted(t_all, t_cam)]
    q0 = truth.ikm(truth.home_T)
    true_pose = np.zeros((t_cam.size, 6))
    meas = np.zeros((t_cam.size, 6))
    T = truth.home_T
    for i, dqi in enumerate(dq):
        res = truth.fkm_solve(q0 + dqi, T)
        if not res.converged:
            raise KinematicsError(f"generator: FK failed at t = {t_cam[i]:.3f} s ({res.reason})")
        T = res.T
        true_pose[i] = np.concatenate([T[:3, 3], rotvec_from_pose(T)])
        Tm = _noisy(rng, T, sigma_t_m, sigma_r_rad)
        if robot.planar:
            # A planar camera measurement: noise only in x, y and the rotation about z.
            Tm = robot.pose(robot.components(Tm))
        meas[i] = np.concatenate([Tm[:3, 3], rotvec_from_pose(Tm)])
    return Session(t_cmd, qdot, t_cam + clock_offset_s, meas, true_pose, list(specs))


def write_csv(session: Session, path: str | Path, *, digits: int = 9) -> Path:
    """Write the session in the lab CSV format: one row per command time and per camera time."""
    n = session.qdot_cmd.shape[1]
    header = ["t", *[f"qdot_cmd_{i}" for i in range(1, n + 1)], "x", "y", "z", "rx", "ry", "rz"]
    rows: dict[float, list[str]] = {}

    def row(t: float) -> list[str]:
        key = round(float(t), digits)
        if key not in rows:
            rows[key] = [f"{key:.{digits}f}"] + [""] * (n + 6)
        return rows[key]

    for t, c in zip(session.t_cmd_s, session.qdot_cmd):
        row(t)[1 : 1 + n] = [f"{v:.9g}" for v in c]
    for t, p in zip(session.t_pose_s, session.pose):
        row(t)[1 + n :] = [f"{v:.9g}" for v in p]
    out = Path(path)
    with out.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for key in sorted(rows):
            w.writerow(rows[key])
    return out
