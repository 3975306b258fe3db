"""One calibration run: choose the method, (simulate and) record, solve, compare with the truth, report.

The CLI (``jointfree calibrate``) is a thin shell around :func:`run_calibration`; tests call it directly.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from jointfree.control.calibration.data import CalibrationResult, DifferentialRecording, LimitRecording
from jointfree.control.calibration.methods import (
    METHODS,
    calibrate_differential,
    calibrate_joint_values,
    calibrate_pairs,
    calibrate_rough_limits,
)
from jointfree.control.calibration.par4 import (
    DEFAULT_LEVELS,
    PAR4_LIMIT_METHODS,
    PAR4_METHODS,
    make_par4_truth,
    sphere_centres,
    true_par4_configurations,
)
from jointfree.control.calibration.procedure import (
    DEFAULT_FRAMES,
    PAPER_POSE_NOISE,
    Progress,
    Truth,
    make_truth,
    simulate_differential_recording,
    simulate_limit_recording,
)
from jointfree.control.calibration.robot_file import write_calibrated_robot
from jointfree.control.kinematics.base import ParallelRobot
from jointfree.control.kinematics.distance_leg import DistanceLegRobot
from jointfree.control.kinematics.par4 import Par4Robot
from jointfree.errors import CalibrationError

LIMIT_METHODS: dict[str, Callable[[LimitRecording, DistanceLegRobot], CalibrationResult]] = {
    "pairs": calibrate_pairs,
    "rough-limits": calibrate_rough_limits,
    "joint-values": calibrate_joint_values,
}


@dataclass
class CalibrationRun:
    """What one run produced: the result, the recording, the truth (simulation) and the JSON report."""

    result: CalibrationResult
    recording: LimitRecording | DifferentialRecording
    truth: Truth | None
    report: dict[str, Any] = field(default_factory=dict)


def solve(
    recording: LimitRecording | DifferentialRecording,
    nominal: ParallelRobot,
    method: str,
    *,
    rough_limit_std: float | None = None,
) -> CalibrationResult:
    """Dispatch to the method's function (see :mod:`methods`, and :mod:`par4` for the Par4).

    ``rough_limit_std``: for ``rough-limits`` only, the prior σ of the assumed limits (m for distance
    legs, rad for the Par4's stop angles); None = the method's default."""
    prior: dict[str, float] = {}
    if rough_limit_std is not None and method == "rough-limits":
        key = "stop_std_rad" if isinstance(nominal, Par4Robot) else "limit_std_m"
        prior[key] = float(rough_limit_std)
    if isinstance(nominal, Par4Robot):
        if method not in PAR4_METHODS:
            raise CalibrationError(
                f"{method}: not available for the Par4 (expected one of {', '.join(PAR4_METHODS)})"
            )
        if not isinstance(recording, LimitRecording):
            raise CalibrationError(f"{method}: needs a limit recording")
        return PAR4_LIMIT_METHODS[method](recording, nominal, **prior)
    if not isinstance(nominal, DistanceLegRobot):
        raise CalibrationError(_unsupported(nominal))
    if method == "differential":
        if not isinstance(recording, DifferentialRecording):
            raise CalibrationError("differential: needs a differential recording (twists), not limit poses")
        return calibrate_differential(recording, nominal)
    if method not in LIMIT_METHODS:
        raise CalibrationError(f"unknown method {method!r} (expected one of {', '.join(METHODS)})")
    if not isinstance(recording, LimitRecording):
        raise CalibrationError(f"{method}: needs a limit recording")
    if "limit_std_m" in prior:
        return calibrate_rough_limits(recording, nominal, limit_std_m=prior["limit_std_m"])
    return LIMIT_METHODS[method](recording, nominal)


def _unsupported(nominal: ParallelRobot) -> str:
    return (
        f"{nominal.name} ({nominal.kind}): self-calibration is implemented for distance-leg robots "
        "(hexapod, cable robots) and the Par4"
    )


def default_truth(nominal: ParallelRobot) -> str:
    """``real`` (the measured hexapod) for distance-leg robots, ``perturbed`` for the Par4 (none measured)."""
    return "perturbed" if isinstance(nominal, Par4Robot) else "real"


def _check_arguments(
    nominal: ParallelRobot, method: str, frames: int, pose_noise: tuple[float, float], levels: int
) -> None:
    if not isinstance(nominal, (DistanceLegRobot, Par4Robot)):
        raise CalibrationError(_unsupported(nominal))
    allowed = PAR4_METHODS if isinstance(nominal, Par4Robot) else METHODS
    if method not in allowed:
        raise CalibrationError(
            f"{nominal.name}: method {method!r} not available (expected one of {', '.join(allowed)})"
        )
    if frames < 1:
        raise CalibrationError(f"--frames must be >= 1, got {frames}")
    if min(pose_noise) < 0:
        raise CalibrationError(f"--pose-noise must be >= 0, got {list(pose_noise)}")
    if levels < 2:
        raise CalibrationError(f"--levels must be >= 2 (the two stops), got {levels}")


def _simulate(
    nominal: ParallelRobot,
    method: str,
    truth: str,
    rng: np.random.Generator,
    pose_noise: tuple[float, float],
    frames: int,
    levels: int,
    progress: Progress | None,
) -> tuple[LimitRecording | DifferentialRecording, Truth]:
    """The simulated procedure (no drivers): the true robot, its configurations, measured poses."""
    if isinstance(nominal, Par4Robot):
        truth_model = make_par4_truth(nominal, truth)
        tc = true_par4_configurations(nominal, truth_model, levels=levels, progress=progress)
        rec = simulate_limit_recording(
            nominal, truth_model, rng, pose_noise=pose_noise, frames=frames, true_configurations=tc
        )
        return rec, truth_model
    assert isinstance(nominal, DistanceLegRobot)
    truth_model = make_truth(nominal, truth)
    if method == "differential":
        return simulate_differential_recording(
            nominal, truth_model, rng, pose_noise=pose_noise, frames=frames, progress=progress
        ), truth_model
    return simulate_limit_recording(
        nominal, truth_model, rng, pose_noise=pose_noise, frames=frames, progress=progress
    ), truth_model


def true_parameters(nominal: ParallelRobot, robot: ParallelRobot) -> tuple[np.ndarray, np.ndarray]:
    """The (A, B) (n, 3) each that a calibration result estimates, of ``robot`` (nominal or truth).

    Distance-leg robots: the joint centres A_i (fixed frame), B_i (mobile frame). Par4: the sphere
    centres d_lo, d_hi (fixed frame) at the stops of ``nominal`` (the plant's stops, in ``robot``'s
    joint coordinate).
    """
    if isinstance(nominal, Par4Robot):
        assert isinstance(robot, Par4Robot)
        c = sphere_centres(robot)
        return c[:, 0], c[:, 1]
    assert isinstance(robot, DistanceLegRobot)
    return robot.base_joints_m, robot.platform_joints_m


def truth_report(result: CalibrationResult, nominal: ParallelRobot, truth: Truth) -> dict[str, Any]:
    """Errors vs the simulator's truth: the largest, the nominal model's, in reported std, per leg."""
    tA, tB = true_parameters(nominal, truth.robot)
    nA, nB = true_parameters(nominal, nominal)
    eA, eB = result.errors_vs(tA, tB)
    z = np.concatenate(
        [
            (np.abs(result.base_joints_m - tA) / result.base_std_m).ravel(),
            (np.abs(result.platform_joints_m - tB) / result.platform_std_m).ravel(),
        ]
    )
    out: dict[str, Any] = {
        "max_error_vs_truth_m": float(max(eA.max(), eB.max())),
        "nominal_max_error_vs_truth_m": float(
            max(np.linalg.norm(nA - tA, axis=1).max(), np.linalg.norm(nB - tB, axis=1).max())
        ),
        "max_error_in_std": float(z.max()),
        "leg_errors": [(float(a), float(b)) for a, b in zip(eA, eB)],
    }
    if isinstance(truth.robot, Par4Robot):
        L = np.asarray(result.extra["forearm_lengths_m"], dtype=float)
        out["forearm_length_max_error_vs_truth_m"] = float(np.abs(L - truth.robot.forearm_length_m).max())
    return out


def run_calibration(
    nominal: ParallelRobot,
    method: str,
    *,
    sim: bool = True,
    truth: str | None = None,
    pose_noise: tuple[float, float] = PAPER_POSE_NOISE,
    frames: int = DEFAULT_FRAMES,
    seed: int = 0,
    data_path: Path | None = None,
    drivers: bool = False,
    record_path: Path | None = None,
    out_path: Path | None = None,
    progress: Progress | None = None,
    levels: int = DEFAULT_LEVELS,
    rough_limit_std: float | None = None,
) -> CalibrationRun:
    """Record (simulated, or read from ``data_path``), solve with ``method``, and report.

    The report holds the keys of issue 8 (``method``, ``n_configurations``, ``residual_rms``, ``legs``
    and, in simulation, ``max_error_vs_truth_m``) and more (skipped configurations, conditioning, the
    error of the nominal model for comparison, where the calibrated file went; for the Par4 what A and B
    mean, ``A_meaning`` / ``B_meaning``). ``truth`` defaults to :func:`default_truth`; ``levels`` is the
    Par4 procedure's joint values per arm (see :func:`~jointfree.control.calibration.par4.true_par4_configurations`);
    ``rough_limit_std`` the rough limits' prior σ (see :func:`solve`).
    """
    _check_arguments(nominal, method, frames, pose_noise, levels)
    if rough_limit_std is not None and not (rough_limit_std >= 0 and np.isfinite(rough_limit_std)):
        raise CalibrationError(f"--rough-limit-std must be a finite number >= 0, got {rough_limit_std}")
    truth = default_truth(nominal) if truth is None else truth
    is_par4 = isinstance(nominal, Par4Robot)
    truth_model: Truth | None = None
    recording: LimitRecording | DifferentialRecording
    if data_path is not None:
        if method == "differential":
            raise CalibrationError("differential: recorded twist data files are not supported; use --sim")
        recording = LimitRecording.load(data_path)
    elif sim and drivers:
        if method in ("differential", "joint-values"):
            raise CalibrationError(
                f"{method}: not available through the drivers (it needs "
                + (
                    "repeatable twist measurements"
                    if method == "differential"
                    else "joint values, which are never read"
                )
                + "); use pairs or rough-limits, or --sim without --drivers"
            )
        from jointfree.control.calibration.drive_procedure import record_in_hil_world

        recording, true_robot, forbidden = record_in_hil_world(
            nominal,
            truth=truth,
            rng=np.random.default_rng(seed),
            pose_noise=pose_noise,
            frames=frames,
            progress=progress,
            levels=levels,
        )
        if any(forbidden.values()):
            raise CalibrationError(
                f"a position/velocity actual value was read during calibration: {forbidden}"
            )
        # The simulator's plant: true joints, stops at the nominal limit lengths (no joint offsets).
        truth_model = Truth(f"{truth} (HIL plant)", true_robot, np.zeros(nominal.n_legs))
    elif sim:
        recording, truth_model = _simulate(
            nominal, method, truth, np.random.default_rng(seed), pose_noise, frames, levels, progress
        )
    else:
        raise CalibrationError(
            "calibrating real hardware is not wired yet (it needs the robot's drives and a live camera "
            "pose): use --sim, --sim --drivers (through the CANopen bank on the simulator) or --data FILE"
        )
    if record_path is not None and isinstance(recording, LimitRecording):
        recording.save(record_path)
    result = solve(recording, nominal, method, rough_limit_std=rough_limit_std)
    report: dict[str, Any] = {
        "method": method,
        "robot": nominal.name,
        "n_configurations": result.n_configurations,
        "skipped": result.skipped,
        "residual_rms": result.residual_rms,
        "residual_unit": result.residual_unit,
        "A_meaning": result.meaning["A"],
        "B_meaning": result.meaning["B"],
        "legs": result.legs_json(),
        "condition_max": float(np.max(result.condition)),
        "max_std_m": float(max(result.base_std_m.max(), result.platform_std_m.max())),
    }
    if "model_bias" in result.extra:
        # rough-limits: do the data contradict the assumed limits (and by how much)?
        report["model_bias"] = result.extra["model_bias"]
    if is_par4 and isinstance(recording, LimitRecording):
        if data_path is None:
            report["levels"] = levels
        # Which of the 2^4 configurations with every arm at a stop were visited (the rest are skipped).
        report["all_at_a_stop"] = [lab for lab in recording.labels if set(lab) <= {"+", "-"}]
    if sim and data_path is None:
        assert truth_model is not None
        report.update(
            sim=True, drivers=drivers, truth=truth, seed=seed, frames=frames, pose_noise=list(pose_noise)
        )
        report["truth_name"] = truth_model.name
        errors = truth_report(result, nominal, truth_model)
        for row, (ea, eb) in zip(report["legs"], errors.pop("leg_errors")):
            row["A_error_vs_truth_m"] = ea
            row["B_error_vs_truth_m"] = eb
        report.update(errors)
    if out_path is not None:
        provenance = (
            f"{nominal.name} calibrated by `jointfree calibrate --method {method}` from "
            f"{result.n_configurations} configurations"
            + (
                f" (simulated, truth {truth}, seed {seed}, {frames} frames per pose)"
                if sim and data_path is None
                else ""
            )
            + f".\nResidual RMS {result.residual_rms:.3g} {result.residual_unit}; largest "
            + ("sphere-centre" if is_par4 else "joint-centre")
            + f" std {report['max_std_m'] * 1e3:.3f} mm."
        )
        write_calibrated_robot(out_path, result, nominal, provenance)
        report["out"] = str(out_path)
    return CalibrationRun(result, recording, truth_model, report)
