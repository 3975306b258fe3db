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
    recording: LimitRecording | DifferentialRecording, nominal: DistanceLegRobot, method: str
) -> CalibrationResult:
    """Dispatch to the method's function (see :mod:`methods`)."""
    if method == "differential":
        if not isinstance(recording, DifferentialRecording):
            raise CalibrationError("differential: needs a differential recording (twists), not limit poses")
        return calibrate_differential(recording, nominal)
    if method not in LIMIT_METHODS:
        raise CalibrationError(f"unknown method {method!r} (expected one of {', '.join(METHODS)})")
    if not isinstance(recording, LimitRecording):
        raise CalibrationError(f"{method}: needs a limit recording")
    return LIMIT_METHODS[method](recording, nominal)


def run_calibration(
    nominal: ParallelRobot,
    method: str,
    *,
    sim: bool = True,
    truth: str = "real",
    pose_noise: tuple[float, float] = PAPER_POSE_NOISE,
    frames: int = DEFAULT_FRAMES,
    seed: int = 0,
    data_path: Path | None = None,
    drivers: bool = False,
    record_path: Path | None = None,
    out_path: Path | None = None,
    progress: Progress | None = None,
) -> CalibrationRun:
    """Record (simulated, or read from ``data_path``), solve with ``method``, and report.

    The report holds the keys of issue 8 (``method``, ``n_configurations``, ``residual_rms``, ``legs``
    and, in simulation, ``max_error_vs_truth_m``) and more (skipped configurations, conditioning, the
    error of the nominal model for comparison, where the calibrated file went).
    """
    if not isinstance(nominal, DistanceLegRobot):
        raise CalibrationError(
            f"{nominal.name} ({nominal.kind}): self-calibration is implemented for distance-leg robots "
            "(hexapod, cable robots)"
        )
    if method not in METHODS:
        raise CalibrationError(f"unknown method {method!r} (expected one of {', '.join(METHODS)})")
    if frames < 1:
        raise CalibrationError(f"--frames must be >= 1, got {frames}")
    if min(pose_noise) < 0:
        raise CalibrationError(f"--pose-noise must be >= 0, got {list(pose_noise)}")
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
        )
        if any(forbidden.values()):
            raise CalibrationError(
                f"a position/velocity actual value was read during calibration: {forbidden}"
            )
        # The simulator's plant: true joints, stops at the nominal limit lengths (no joint offsets).
        truth_model = Truth(f"{truth} (HIL plant)", true_robot, np.zeros(nominal.n_legs))
    elif sim:
        truth_model = make_truth(nominal, truth)
        rng = np.random.default_rng(seed)
        if method == "differential":
            recording = simulate_differential_recording(
                nominal, truth_model, rng, pose_noise=pose_noise, frames=frames, progress=progress
            )
        else:
            recording = simulate_limit_recording(
                nominal, truth_model, rng, pose_noise=pose_noise, frames=frames, progress=progress
            )
    else:
        raise CalibrationError(
            "calibrating real hardware is not wired yet (it needs the robot's drives and a live camera "
            "pose): use --sim, --sim --drivers (through the CANopen bank on the simulator) or --data FILE"
        )
    if record_path is not None and isinstance(recording, LimitRecording):
        recording.save(record_path)
    result = solve(recording, nominal, method)
    report: dict[str, Any] = {
        "method": method,
        "robot": nominal.name,
        "n_configurations": result.n_configurations,
        "skipped": result.skipped,
        "residual_rms": result.residual_rms,
        "residual_unit": result.residual_unit,
        "legs": result.legs_json(),
        "condition_max": float(np.max(result.condition)),
        "max_std_m": float(max(result.base_std_m.max(), result.platform_std_m.max())),
    }
    if sim and data_path is None:
        assert truth_model is not None
        report.update(
            sim=True, drivers=drivers, truth=truth, seed=seed, frames=frames, pose_noise=list(pose_noise)
        )
        tA, tB = truth_model.robot.base_joints_m, truth_model.robot.platform_joints_m
        eA, eB = result.errors_vs(tA, tB)
        report["max_error_vs_truth_m"] = float(max(eA.max(), eB.max()))
        report["nominal_max_error_vs_truth_m"] = float(
            max(
                np.linalg.norm(nominal.base_joints_m - tA, axis=1).max(),
                np.linalg.norm(nominal.platform_joints_m - tB, axis=1).max(),
            )
        )
        z = np.concatenate(
            [
                (np.abs(result.base_joints_m - tA) / result.base_std_m).ravel(),
                (np.abs(result.platform_joints_m - tB) / result.platform_std_m).ravel(),
            ]
        )
        report["max_error_in_std"] = float(z.max())
        for row, ea, eb in zip(report["legs"], eA, eB):
            row["A_error_vs_truth_m"] = float(ea)
            row["B_error_vs_truth_m"] = float(eb)
    if out_path is not None:
        provenance = (
            f"{nominal.name} calibrated by `jointfree calibrate --method {method}` from "
            f"{result.n_configurations} configurations"
            + (
                f" (simulated, truth {truth}, seed {seed}, {frames} frames per pose)"
                if sim and data_path is None
                else ""
            )
            + f".\nResidual RMS {result.residual_rms:.3g} {result.residual_unit}; largest joint-centre std "
            f"{report['max_std_m'] * 1e3:.3f} mm."
        )
        write_calibrated_robot(out_path, result, nominal, provenance)
        report["out"] = str(out_path)
    return CalibrationRun(result, recording, truth_model, report)
