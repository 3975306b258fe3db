"""Sessions with a hidden actuator effect, for the tests that require diagnosis to find it.

The plant is the simulator's own definition of every effect: the commanded joint velocities run
through :func:`jointfree.sim_backends.effects.simulate_effects` at the plant's 1 kHz step, the true
joint positions are home plus that displacement, the true pose is the robot's FK of them, and the
measured pose is the true pose with camera noise (translation σ in m per axis, rotation σ in rad per
axis, applied in the mobile frame). Commands and camera run at different rates and phases.

The excitation (:func:`excitation`) is designed in joint space, independently per actuator, so that
every effect is visible on every actuator and no two actuators move alike: a random sequence of
dwells, slow segments (1.5–6 mm/s on the hexapod — across the deadband range) and fast ones
(10–30 mm/s), each of random sign, so there are many reversals; the sign is pulled back toward home
when the planned joint strays, and segments end before a joint leaves ±15 % of its stroke.
Redundantly actuated robots are excited in pose space.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from jointfree.control.kinematics.base import ParallelRobot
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
    actuator = None if common_ok and (not per or rng.random() < p_common) else int(rng.choice(per))
    lo, hi = RANGES[etype]
    value = float(rng.uniform(lo, hi))
    if etype == "gain":
        value = 1.0 + value * (1.0 if rng.random() < 0.5 else -1.0)
    return EffectSpec(etype, actuator, value)


def _segments(
    rng: np.random.Generator,
    k: int,
    dt: float,
    slow: tuple[float, float],
    fast: tuple[float, float],
    bound: float,
) -> np.ndarray:
    """One velocity profile (k,): dwells, slow and fast segments of random sign, staying within ±bound."""
    v = np.zeros(k)
    i = 0
    planned = 0.0  # the commanded integral, from the start
    while i < k:
        kind = rng.choice(["dwell", "slow", "fast", "fast"])
        seg_s = rng.uniform(0.15, 0.4) if kind == "dwell" else rng.uniform(0.2, 1.2)
        if kind == "dwell":
            speed = 0.0
        elif kind == "slow":
            speed = rng.uniform(*slow)
        else:
            speed = rng.uniform(*fast)
        sign = 1.0 if rng.random() < 0.5 else -1.0
        if abs(planned) > 0.5 * bound:
            sign = -float(np.sign(planned))
        m = max(1, round(seg_s / dt))
        if speed > 0:
            # Stop the segment before the planned value leaves ±bound.
            room = bound - sign * planned
            m = max(1, min(m, int(room / (speed * dt))))
        v[i : i + m] = sign * speed
        planned += sign * speed * min(m, k - i) * dt
        i += m
    return v


def excitation(
    robot: ParallelRobot,
    rng: np.random.Generator,
    duration_s: float,
    rate_hz: float,
    *,
    excursion: float = 0.15,
    speed_scale: float = 1.0,
    space: str = "auto",
) -> tuple[np.ndarray, np.ndarray]:
    """Joint-velocity commands (t (j,), qdot (j, n)) with reversals, slow and fast segments and dwells.

    A robot with as many actuators as degrees of freedom is excited in joint space, each joint
    independently within ±``excursion``·stroke of home (the hexapod's legs are nearly vertical:
    independent leg motions beyond about ±10 mm tilt the platform by tenths of a radian). Speeds are
    absolute (SI at the joint, times ``speed_scale``), because the effects' ranges are: a deadband of
    3 mm/s needs slow segments of that order whatever the stroke. A redundantly
    actuated robot (a cable robot: more cables than DOF) must move consistently, so it is excited in
    pose space — each twist component independently — and the commands are the IKM's increments
    along the planned pose.
    """
    n = robot.n_legs
    dt = 1.0 / rate_hz
    t = np.arange(round(duration_s * rate_hz)) * dt
    span = float(np.mean(robot.joint_limits[:, 1] - robot.joint_limits[:, 0]))
    slow = (1.5e-3 * speed_scale, 6e-3 * speed_scale)
    fast = (10e-3 * speed_scale, 30e-3 * speed_scale)
    qdot = np.zeros((t.size, n))
    if space not in ("auto", "joint", "pose"):
        raise ValueError(f"space must be auto, joint or pose, got {space!r}")
    if space == "joint" or (space == "auto" and n == robot.dof):
        for j in range(n):
            qdot[:, j] = _segments(rng, t.size, dt, slow, fast, excursion * span)
    else:
        half = robot.workspace_half_range()
        seg = robot.leg_segments(robot.home_T)
        radius = float(np.mean(np.linalg.norm(seg[:, 1] - robot.home_T[:3, 3], axis=1))) or 1.0
        nu = np.zeros((t.size, robot.dof))
        for a, axis in enumerate(robot.twist_axes):
            f = 1.0 if axis < 3 else 1.0 / radius  # rotation: the same speed at the joints' radius
            nu[:, a] = _segments(
                rng,
                t.size,
                dt,
                (slow[0] * f, slow[1] * f),
                (fast[0] * f, fast[1] * f),
                excursion * 2 * half[a],
            )
        # q̇ from IKM differences along the planned pose, so that the integral of the commands stays
        # consistent with one pose at every command time (D_inv·ν held over a step would drift).
        T = robot.home_T
        q_prev = robot.ikm(T)
        for i in range(t.size):
            T = robot.move(T, nu[i], dt)
            q_next = robot.ikm(T)
            qdot[i] = (q_next - q_prev) / dt
            q_prev = q_next
    qdot[-1] = 0.0
    return t, qdot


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
    cmd_step: float | None = None,
    speed_scale: float = 1.0,
    excursion: float = 0.15,
    space: str = "auto",
) -> Session:
    """Simulate a session of ``robot`` whose actuators have ``specs`` (see module docstring).

    ``truth`` (default ``robot``) is the geometry the plant really has — a geometric error when it
    differs; ``clock_offset_s`` is added to the camera's time stamps (a second clock); ``cmd_step``
    quantizes the commands (m/s) as a drive's integer velocity unit would — the plant runs on the
    quantized values, which are also what the CSV holds; ``speed_scale`` multiplies the
    excitation's speeds (e.g. for revolute joints, rad/s) and ``excursion`` bounds each joint to
    ±excursion·stroke around home; ``space`` is passed to :func:`excitation`.
    """
    truth = robot if truth is None else truth
    t_cmd, qdot = excitation(
        robot, rng, duration_s, cmd_rate_hz, speed_scale=speed_scale, excursion=excursion, space=space
    )
    if cmd_step is not None:
        qdot = np.round(qdot / cmd_step) * cmd_step
    phase = rng.uniform(0.0, 1.0 / cam_rate_hz)
    t_cam = np.arange(phase, t_cmd[-1], 1.0 / cam_rate_hz)
    t_all = np.union1d(t_cmd, t_cam)
    owner = np.clip(np.searchsorted(t_cmd, t_all, side="right") - 1, 0, t_cmd.size - 1)
    dq = simulate_effects(list(specs), t_all, qdot[owner], dt_s=1e-3)[np.searchsorted(t_all, t_cam)]
    q0 = truth.ikm(truth.home_T)
    Ts = np.zeros((t_cam.size, 4, 4))
    T = truth.home_T
    for i, dqi in enumerate(dq):
        res = truth.fkm_solve(q0 + dqi, T, tol=1e-10)
        if not res.converged:
            raise KinematicsError(f"generator: FK failed at t = {t_cam[i]:.3f} s ({res.reason})")
        T = Ts[i] = res.T
    R_true = Rotation.from_matrix(Ts[:, :3, :3])
    true_pose = np.hstack([Ts[:, :3, 3], R_true.as_rotvec()])
    # Camera noise: a small rotation in the mobile frame and a translation offset, per frame.
    rot_noise = rng.normal(0.0, sigma_r_rad, (t_cam.size, 3))
    t_noise = rng.normal(0.0, sigma_t_m, (t_cam.size, 3))
    # A robot with fewer DOF is measured with noise on its own components only (planar: x, y, rz).
    for a in range(6):
        if a not in robot.pose_axes:
            (t_noise if a < 3 else rot_noise)[:, a % 3] = 0.0
    R_meas = R_true * Rotation.from_rotvec(rot_noise)
    meas = np.hstack([Ts[:, :3, 3] + t_noise, R_meas.as_rotvec()])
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
