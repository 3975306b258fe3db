"""The simulated self-calibration procedure of paper 000 §5.2: visit the 2^n stretched/tucked
configurations (each leg at its lower or upper limit), measure the platform pose, solve.

Truth model. The simulator's true robot has the TRUE joint centres (``--truth real``: the "real" joints
of ``../shared/data/real/hexapod_geometry.json``, mm → m) and TRUE leg lengths at the stops: a joint
sensor would read the nominal limit there, the leg is ``q0_i`` longer, with q0_i = lo_real_i − lo_nom_i
of the same file (the joint offsets, "a major source of modelling errors", paper 000 §5.1). The config
stays nominal: the methods start from it and must find the truth.

Measurement model. The camera measures base_T_platform; here the measurement is the true pose with
paper 000's pose-estimation noise (§5.3: 0.5 mm and 1 mrad per frame, per axis, Gaussian), and a still
configuration is measured ``frames`` times and averaged (translations by the mean, rotations by
scipy's ``Rotation.mean``). The true pose is the FK of the true geometry, reached by continuation from
home (small steps in joint space) so that it is the assembly mode the robot actually drives through.
A configuration whose FK fails or is singular along the way is skipped and named.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from jointfree.control.calibration.data import DifferentialRecording, LimitRecording
from jointfree.control.kinematics.base import ParallelRobot, inverse_pose, se3_exp, se3_log
from jointfree.control.kinematics.distance_leg import DistanceLegRobot
from jointfree.errors import CalibrationError, DataError

PAPER_POSE_NOISE = (5e-4, 1e-3)  # m, rad per frame (paper 000 §5.3)
DEFAULT_FRAMES = 600
REAL_DATA_DIR = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real"

Progress = Callable[[int, int, str], None]


@dataclass(frozen=True)
class Truth:
    """The simulator's true robot and its joint offsets (true leg length = sensor reading + q0)."""

    name: str
    robot: ParallelRobot
    joint_offsets_m: np.ndarray


def load_real_hexapod(path: Path | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A_nom, B_nom, A_real, B_real), (6, 3) each, m: the joint centres of hexapod_geometry.json."""
    data = _read_geometry(path)
    return (
        np.asarray(data["u_nom"], float).T / 1000,
        np.asarray(data["s_nom"], float).T / 1000,
        np.asarray(data["u_real"], float).T / 1000,
        np.asarray(data["s_real"], float).T / 1000,
    )


def real_joint_offsets(path: Path | None = None) -> np.ndarray:
    """q0_i = lo_real_i − lo_nom_i (6,), m."""
    data = _read_geometry(path)
    return (np.asarray(data["lo_real"], float) - np.asarray(data["lo_nom"], float)) / 1000


def _read_geometry(path: Path | None) -> dict[str, Any]:
    p = (REAL_DATA_DIR / "hexapod_geometry.json") if path is None else path
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        raise DataError(f"{p}: not found (--truth real needs ../shared/data/real/)") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"{p}: unreadable ({exc})") from None
    for key in ("u_nom", "s_nom", "u_real", "s_real", "lo_nom", "lo_real"):
        if key not in data:
            raise DataError(f"{p}: missing key {key!r}")
    if not isinstance(data, dict):
        raise DataError(f"{p}: expected a JSON object")
    return data


def make_truth(nominal: DistanceLegRobot, truth: str, geometry_path: Path | None = None) -> Truth:
    """``nominal``: the config itself; ``real``: the real hexapod (its nominal must match the config)."""
    if truth == "nominal":
        return Truth("nominal", nominal, np.zeros(nominal.n_legs))
    if truth != "real":
        raise CalibrationError(f"unknown truth {truth!r} (expected nominal or real)")
    A_nom, B_nom, A_real, B_real = load_real_hexapod(geometry_path)
    if (
        nominal.n_legs != 6
        or np.abs(nominal.base_joints_m - A_nom).max() > 1e-6
        or (np.abs(nominal.platform_joints_m - B_nom).max() > 1e-6)
    ):
        raise CalibrationError(
            f"{nominal.name}: --truth real is the real hexapod of hexapod_geometry.json; this robot's nominal "
            "joints are not that hexapod's nominal ones"
        )
    return Truth("real", nominal.with_joints(A_real, B_real), real_joint_offsets(geometry_path))


def limit_configurations(n_legs: int) -> list[np.ndarray]:
    """All 2^n (n,) bool vectors, True = upper limit; leg 1 varies slowest."""
    return [np.array(c, dtype=bool) for c in itertools.product((False, True), repeat=n_legs)]


def label(at_max: np.ndarray) -> str:
    return "".join("+" if v else "-" for v in at_max)


def true_pose_by_continuation(
    truth: ParallelRobot,
    q_from: np.ndarray,
    T_from: np.ndarray,
    q_to: np.ndarray,
    step_m: float = 0.002,
    cond_max: float = 1e6,
) -> np.ndarray:
    """FK of ``truth`` at ``q_to`` following the joint-space segment from (q_from, T_from); raises.

    ``step_m``: the largest joint step between FK solves (m, or rad for revolute joints); ``cond_max``:
    a D_inv condition number above it counts as meeting a singularity.
    """
    n_steps = max(1, int(np.ceil(np.abs(q_to - q_from).max() / step_m)))
    T = T_from
    for s in np.linspace(0.0, 1.0, n_steps + 1)[1:]:
        res = truth.fkm_solve(q_from + s * (q_to - q_from), T)
        # FK failing on a fine path means the path meets the workspace boundary (a singularity).
        if not res.converged:
            raise CalibrationError(
                f"meets a singularity or the workspace boundary at {100 * s:.0f} % of the way ({res.reason})"
            )
        if np.linalg.cond(truth.dinv(res.T)) > cond_max:
            raise CalibrationError(f"singular at {100 * s:.0f} % of the way")
        T = res.T
    return T


def measure_pose(
    T_true: np.ndarray, rng: np.random.Generator, pose_noise: tuple[float, float], frames: int
) -> np.ndarray:
    """The average of ``frames`` noisy measurements of a still pose (noise in the fixed frame)."""
    sigma_t, sigma_r = pose_noise
    t = T_true[:3, 3] + rng.normal(0.0, sigma_t, (frames, 3))
    rot = Rotation.from_rotvec(rng.normal(0.0, sigma_r, (frames, 3))) * Rotation.from_matrix(T_true[:3, :3])
    out = np.eye(4)
    out[:3, :3] = rot.mean().as_matrix()
    out[:3, 3] = t.mean(axis=0)
    return out


@dataclass(frozen=True)
class TrueConfigurations:
    """The reachable limit configurations of the true robot: true poses, legs at max, sensor readings."""

    poses: np.ndarray  # (m, 4, 4) true base_T_platform
    at_max: np.ndarray  # (m, n) bool
    labels: list[str]
    joint_values: np.ndarray  # (m, n) what a joint sensor reads: the nominal limits
    skipped: list[str]
    at_limit: np.ndarray | None = None  # (m, n) bool where a leg sat at a limit; None: all did


def _check_independent_legs(nominal: DistanceLegRobot) -> None:
    if nominal.n_legs != nominal.dof:
        raise CalibrationError(
            f"{nominal.name}: limit configurations need one independently driven leg per DOF; it has "
            f"{nominal.n_legs} legs for {nominal.dof} DOF (a redundant robot cannot put every leg at a chosen limit)"
        )


def true_limit_configurations(
    nominal: DistanceLegRobot, truth: Truth, *, progress: Progress | None = None
) -> TrueConfigurations:
    """Drive the true robot from home into each of the 2^n limit configurations (by continuation)."""
    _check_independent_legs(nominal)
    lim = nominal.joint_limits
    q_home_read = lim.mean(axis=1)
    T_home = true_pose_by_continuation(
        truth.robot, truth.robot.ikm(nominal.home_T), nominal.home_T, q_home_read + truth.joint_offsets_m
    )
    poses, at_max_rows, labels, readings, skipped = [], [], [], [], []
    configs = limit_configurations(nominal.n_legs)
    for k, at_max in enumerate(configs):
        name = label(at_max)
        if progress is not None:
            progress(k, len(configs), name)
        q_read = np.where(at_max, lim[:, 1], lim[:, 0])
        try:
            # Legs are driven from home into their stops: the true pose follows continuously.
            T_true = true_pose_by_continuation(
                truth.robot, q_home_read + truth.joint_offsets_m, T_home, q_read + truth.joint_offsets_m
            )
        except CalibrationError as exc:
            skipped.append(f"{name}: {exc}")
            continue
        poses.append(T_true)
        at_max_rows.append(at_max)
        labels.append(name)
        readings.append(q_read)
    if progress is not None:
        progress(len(configs), len(configs), "done")
    if not poses:
        raise CalibrationError("no limit configuration is reachable")
    return TrueConfigurations(np.stack(poses), np.stack(at_max_rows), labels, np.stack(readings), skipped)


def simulate_limit_recording(
    nominal: ParallelRobot,
    truth: Truth,
    rng: np.random.Generator,
    *,
    pose_noise: tuple[float, float] = PAPER_POSE_NOISE,
    frames: int = DEFAULT_FRAMES,
    progress: Progress | None = None,
    true_configurations: TrueConfigurations | None = None,
) -> LimitRecording:
    """Visit the 2^n limit configurations of the simulated robot and record measured poses.

    Joint values recorded are what a joint sensor would read: the nominal limits (the comparison
    method of eq 29 needs them; the joint-free methods never read them). ``true_configurations``
    reuses the (deterministic) true poses of an earlier call, e.g. to repeat the noise with other seeds.
    """
    if frames < 1:
        raise CalibrationError(f"frames must be >= 1, got {frames}")
    if true_configurations is not None:
        tc = true_configurations
    elif isinstance(nominal, DistanceLegRobot):
        tc = true_limit_configurations(nominal, truth, progress=progress)
    else:
        raise CalibrationError(
            f"{nominal.name}: pass its true configurations (the Par4's: par4.true_par4_configurations)"
        )
    poses = np.stack([measure_pose(T, rng, pose_noise, frames) for T in tc.poses])
    return LimitRecording(
        poses=poses,
        at_max=tc.at_max.copy(),
        labels=list(tc.labels),
        joint_values=tc.joint_values.copy(),
        skipped=list(tc.skipped),
        frames=frames,
        at_limit=None if tc.at_limit is None else tc.at_limit.copy(),
    )


def simulate_differential_recording(
    nominal: DistanceLegRobot,
    truth: Truth,
    rng: np.random.Generator,
    *,
    pose_noise: tuple[float, float] = PAPER_POSE_NOISE,
    frames: int = DEFAULT_FRAMES,
    joint_step_m: float = 0.005,
    duration_s: float = 1.0,
    progress: Progress | None = None,
    true_configurations: TrueConfigurations | None = None,
) -> DifferentialRecording:
    """Eq 18–19 data: in each limit configuration, move each leg in turn away from its stop at the same
    joint velocity (``joint_step_m`` in ``duration_s``), the others held, and measure the mean twist
    from the poses before and after (each averaged over ``frames``). The twist is attributed to the
    mid-point pose T_before·exp(τ̂/2), exact to second order in the step.
    """
    _check_independent_legs(nominal)
    tc = true_configurations or true_limit_configurations(nominal, truth, progress=progress)
    poses, twists, legs, dirs, labels, skipped = [], [], [], [], [], list(tc.skipped)
    for T0, at_max, name, q_read in zip(tc.poses, tc.at_max, tc.labels, tc.joint_values):
        q_true = q_read + truth.joint_offsets_m
        try:
            motions = []
            for i in range(nominal.n_legs):
                s = -1.0 if at_max[i] else 1.0  # away from the stop
                q1 = q_true.copy()
                q1[i] += s * joint_step_m
                motions.append((i, s, true_pose_by_continuation(truth.robot, q_true, T0, q1)))
        except CalibrationError as exc:
            skipped.append(f"{name}: {exc}")
            continue
        for i, s, T1 in motions:
            Tb = measure_pose(T0, rng, pose_noise, frames)
            Ta = measure_pose(T1, rng, pose_noise, frames)
            tw = se3_log(inverse_pose(Tb) @ Ta)
            poses.append(Tb @ se3_exp(0.5 * tw))
            twists.append(tw / duration_s)
            legs.append(i)
            dirs.append(s)
            labels.append(f"{name}:leg{i + 1}")
    if not poses:
        raise CalibrationError("no limit configuration is reachable")
    return DifferentialRecording(
        poses=np.stack(poses),
        twists=np.stack(twists),
        legs=np.array(legs),
        directions=np.array(dirs),
        labels=labels,
        skipped=skipped,
    )
