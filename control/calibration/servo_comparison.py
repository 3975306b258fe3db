"""Does calibration pay off? The same servo task on the same TRUE plant, once with the nominal robot
model in the controller and once with the self-calibrated one (issue 8, acceptance item 4d).

The simulator's truth is the "real" hexapod of ``../shared/data/real/hexapod_geometry.json`` (its joint
centres are up to about 6 mm from the nominal ones). The hexapod is first self-calibrated from camera
poses alone (``pairs`` method, paper 000's pose noise 0.5 mm / 1 mrad per frame, the default number
of frames per configuration) into a temporary calibrated robot TOML — exactly what
``jointfree calibrate --sim --truth real --method pairs --out FILE`` writes. Then each task (start,
target, seed) runs twice through the whole closed loop — simulated CiA 402 drives on a python-can
virtual channel, the production :class:`~jointfree.drivers.canopen_bank.CanopenBank`, the geometric
simulated camera, :class:`~jointfree.control.loop.ServoLoop` — with only the controller's model
changed. Everything else is identical in the two runs: the plant (true geometry, nominal hard stops,
friction deadband), the true start pose, the camera (the nominal robot's default eye-to-hand setup:
the camera does not move because the leg model changed) and its noise (same seed, frame by frame).

Each run is one :func:`jointfree.control.runner.run_sim` with ``SimConfig.model`` set to the model
under test: the world (plant stops, true start joints — the TRUE robot's IKM of the start — and the
camera placement) stays that of the nominal robot file with ``truth="real"``, whatever the model.

What the model decides:

* **leg-edge / leg-direction servoing** (papers 001, 003): the desired features are predicted from
  the target pose through the model (``LegLaw._desired``); the loop drives the MEASURED (true)
  features onto them, so the robot lands where the TRUE robot shows the model's target features —
  off the target by about the model's geometry error. This is where calibration must show.
* **pose servoing** (paper 000): the desired feature is the pattern pose at the target and the
  measured one is the pattern pose (camera extrinsics, no leg geometry); the model enters only
  through D_inv, i.e. the path. With an eye-to-hand camera measuring the pattern pose, its final
  accuracy does not depend on the leg geometry — measured here, not assumed.

Final errors are measured against the simulator's TRUTH (true platform pose vs target): the final
cycle's, and the mean true pose over the last ``tail_s`` of the run (the noise-free landing point; the
per-frame noise moves the final cycle by a fraction of a millimetre).

``python3 -m jointfree.control.calibration.servo_comparison`` prints the table.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from jointfree.control.kinematics.base import ParallelRobot
from jointfree.control.kinematics.distance_leg import DistanceLegRobot
from jointfree.errors import ConfigError, JointfreeError

#: laws compared by default: the two where the model sets where the robot lands, and pose servoing
DEFAULT_LAWS = ("leg-edge", "leg-direction", "pose")
#: λ per law: the runner's defaults (paper 000's λ = 3 for pose servoing; leg laws converge at λ = 2)
DEFAULT_GAINS = {"pose": 3.0, "leg-edge": 2.0, "leg-direction": 2.0, "line": 2.0}
#: friction of the velocity drives (the runner's default plant): a deadband, m/s
DEFAULT_DEADBAND_M_S = 2e-4
#: border-point noise of the geometric camera's leg edges, px (paper 003 §5's order of magnitude)
DEFAULT_NOISE_PX = 0.1


@dataclass(frozen=True)
class ServoTask:
    """One task: start and target pose components (x, y, z m; rx, ry, rz rad, rotation vector) and the
    seed of the camera noise (the same in the nominal and the calibrated run)."""

    name: str
    start: tuple[float, ...]
    target: tuple[float, ...]
    seed: int


#: Default tasks, all inside the nominal stops with ≥ 5 mm of stroke left for the nominal, the
#: calibrated and the true geometry. "paper": paper 000 Table 1's initial errors (94 mm, 0.31 rad),
#: the runner's default pair; the others move along other directions of the workspace.
DEFAULT_TASKS = (
    ServoTask(
        "paper",
        (-0.026, 0.039, 0.559, 0.104, 0.051, 0.104),
        (0.013, -0.046, 0.569, -0.104, -0.051, -0.104),
        seed=1,
    ),
    ServoTask(
        "reverse",
        (0.013, -0.046, 0.569, -0.104, -0.051, -0.104),
        (-0.026, 0.039, 0.559, 0.104, 0.051, 0.104),
        seed=2,
    ),
    ServoTask(
        "lift-turn",
        (0.0, 0.0, 0.545, 0.0, 0.0, 0.0),
        (0.02, 0.015, 0.585, 0.05, -0.06, 0.12),
        seed=3,
    ),
)


@dataclass(frozen=True)
class Landing:
    """Where one run ended, against the simulator's truth.

    Attributes:
        law, model, task: what ran (model ``"nominal"`` or ``"calibrated"``).
        final_position_error_m / final_orientation_error_rad: true pose of the last cycle vs target.
        landing_position_error_m / landing_orientation_error_rad: the mean true pose over the last
            ``tail_s`` vs target (the landing point without the per-frame noise).
        measured_position_error_m / measured_orientation_error_rad: the last cycle's error as the
            CONTROLLER saw it (the law's own pose estimate — through the model for the leg laws).
        converged: the loop's convergence test on that measured pose was met (what the controller
            believes; compare with the true errors).
        ran_to_end: the run lasted its whole duration (no supervisor stop); if not, the landing is
            where it stopped.
        stop_reason / stop_message: why the loop ended (``duration`` or a supervisor stop).
        cycles: control cycles run.
    """

    law: str
    model: str
    task: str
    final_position_error_m: float
    final_orientation_error_rad: float
    landing_position_error_m: float
    landing_orientation_error_rad: float
    measured_position_error_m: float | None
    measured_orientation_error_rad: float | None
    converged: bool
    ran_to_end: bool
    stop_reason: str | None
    stop_message: str | None
    cycles: int


@dataclass
class Comparison:
    """The calibration's own figures and every landing (see :func:`compare`)."""

    calibration: dict[str, Any]
    landings: list[Landing] = field(default_factory=list)

    def landing(self, law: str, model: str, task: str) -> Landing:
        for r in self.landings:
            if (r.law, r.model, r.task) == (law, model, task):
                return r
        raise KeyError((law, model, task))

    def worst(self, law: str, model: str, what: str = "landing_position_error_m") -> float:
        """The largest ``what`` of ``law`` with ``model`` over the tasks."""
        return max(float(getattr(r, what)) for r in self.landings if (r.law, r.model) == (law, model))

    def to_json(self) -> dict[str, Any]:
        return {
            "calibration": self.calibration,
            "landings": [r.__dict__ for r in self.landings],
        }


# --------------------------------------------------------------------------------------------------
# Calibration
# --------------------------------------------------------------------------------------------------
def calibrate_to_file(
    nominal: DistanceLegRobot,
    out_path: Path,
    *,
    seed: int = 0,
    frames: int | None = None,
    pose_noise: tuple[float, float] | None = None,
) -> tuple[ParallelRobot, dict[str, Any]]:
    """Self-calibrate the simulated hexapod with ``--truth real`` (pairs method) into ``out_path``.

    ``frames``/``pose_noise`` default to the calibration's defaults (600 frames per configuration,
    paper 000's 0.5 mm / 1 mrad per frame). Returns the calibrated robot as ``load_robot`` reads it
    back, and the calibration report (``max_error_vs_truth_m``, ``nominal_max_error_vs_truth_m``, …).
    """
    from jointfree.control.calibration.procedure import DEFAULT_FRAMES, PAPER_POSE_NOISE
    from jointfree.control.calibration.run import run_calibration
    from jointfree.robots import load_robot

    run = run_calibration(
        nominal,
        "pairs",
        sim=True,
        truth="real",
        pose_noise=PAPER_POSE_NOISE if pose_noise is None else pose_noise,
        frames=DEFAULT_FRAMES if frames is None else frames,
        seed=seed,
        out_path=out_path,
    )
    return load_robot(out_path), run.report


# --------------------------------------------------------------------------------------------------
# One closed-loop run: world from the nominal robot + truth, controller from the model under test
# --------------------------------------------------------------------------------------------------
def _check_inside(robot: ParallelRobot, T: np.ndarray, what: str, margin_m: float) -> np.ndarray:
    """Joint values of ``robot`` at ``T`` (n,), ConfigError when outside its limits minus ``margin_m``."""
    from jointfree.control.runner import joints_inside

    return joints_inside(robot, T, section="servo comparison", option=what, whose=robot.name, margin=margin_m)


def _mean_pose(poses: Sequence[np.ndarray]) -> np.ndarray:
    """The mean of poses (k, 4, 4): mean translation, chordal mean rotation (scipy)."""
    P = np.asarray(poses, dtype=float)
    out = np.eye(4)
    out[:3, :3] = Rotation.from_matrix(P[:, :3, :3]).mean().as_matrix()
    out[:3, 3] = P[:, :3, 3].mean(axis=0)
    return out


def servo_landing(
    model: ParallelRobot,
    law_name: str,
    start_T: np.ndarray,
    target_T: np.ndarray,
    *,
    world_robot: ParallelRobot,
    truth: str | ParallelRobot = "real",
    duration_s: float = 6.0,
    tail_s: float = 0.5,
    seed: int = 0,
    pose_noise: tuple[float, float] = (5e-4, 1e-3),
    noise_px: float = DEFAULT_NOISE_PX,
    gain: float | None = None,
    deadband_m_s: float = DEFAULT_DEADBAND_M_S,
    model_label: str = "model",
    task_label: str = "task",
) -> Landing:
    """Servo from ``start_T`` to ``target_T`` (base_T_platform, 4×4) with ``model`` in the controller.

    One :func:`jointfree.control.runner.run_sim`: the world (plant, drives, bus, camera placement) is
    built from ``world_robot`` (the nominal robot file: hard stops) with ``truth`` as its true geometry,
    and the true robot starts exactly at ``start_T``; ``SimConfig.model`` puts ``model`` in the
    controller (law, supervisor, the loop's pose estimate). The camera is geometric with ``pose_noise``
    (σ per frame, m and rad, on the pattern pose) and ``noise_px`` (σ on each edge border point),
    seeded with ``seed``. The law ``law_name`` has gain ``gain`` (default :data:`DEFAULT_GAINS`). The
    loop runs the whole ``duration_s`` (no stop on convergence: both runs are measured at the same
    time). Raises a JointfreeError naming the problem.
    """
    from jointfree.control.loop import pose_errors
    from jointfree.control.runner import SimConfig, run_sim
    from jointfree.sim_backends.effects import EffectSpec

    if not (math.isfinite(duration_s) and duration_s > tail_s > 0):
        raise ConfigError(
            "servo comparison", "duration_s", f"need duration_s > tail_s > 0, got {duration_s}, {tail_s}"
        )
    tail: list[np.ndarray] = []
    last: list[np.ndarray] = []
    t_tail = duration_s - tail_s

    def on_cycle(rec: dict[str, Any]) -> None:
        if rec.get("true_pose") is None:
            return
        c = np.asarray(rec["true_pose"], dtype=float)  # x, y, z, rotation vector (loop.six_components)
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(c[3:]).as_matrix()
        T[:3, 3] = c[:3]
        last[:] = [T]
        if rec.get("t") is not None and rec["t"] >= t_tail - 1e-9:
            tail.append(T)

    cfg = SimConfig(
        robot=world_robot,
        model=model,
        truth=truth,
        law=law_name,
        start=world_robot.components(start_T),
        target=world_robot.components(target_T),
        gain=DEFAULT_GAINS.get(law_name, 2.0) if gain is None else float(gain),
        duration_s=duration_s,
        camera="geometric",
        pose_noise=pose_noise,
        pixel_noise_px=noise_px,
        effects=[EffectSpec("deadband", None, float(deadband_m_s))] if deadband_m_s > 0 else "none",
        seed=seed,
        converge_hold_s=None,
        tail_s=0.0,
    )
    result = run_sim(cfg, on_cycle=on_cycle).result
    stop = result.stop
    if result.final_true_position_error_m is None or result.final_true_orientation_error_rad is None:
        raise ConfigError("servo comparison", law_name, "the loop ran no cycle (no true pose recorded)")
    ran_to_end = stop is not None and stop.reason == "duration"
    if not tail:  # stopped early: the landing is where it stopped
        tail = last
    land_pos, land_rot = pose_errors(_mean_pose(tail), target_T)
    return Landing(
        law=law_name,
        model=model_label,
        task=task_label,
        final_position_error_m=float(result.final_true_position_error_m),
        final_orientation_error_rad=float(result.final_true_orientation_error_rad),
        landing_position_error_m=float(land_pos),
        landing_orientation_error_rad=float(land_rot),
        measured_position_error_m=result.final_position_error_m,
        measured_orientation_error_rad=result.final_orientation_error_rad,
        converged=bool(result.converged),
        ran_to_end=ran_to_end,
        stop_reason=stop.reason if stop is not None else None,
        stop_message=stop.message if stop is not None else None,
        cycles=int(result.cycles),
    )


# --------------------------------------------------------------------------------------------------
# The comparison
# --------------------------------------------------------------------------------------------------
def compare(
    *,
    laws: Sequence[str] = DEFAULT_LAWS,
    tasks: Sequence[ServoTask] = DEFAULT_TASKS,
    calibration_seed: int = 0,
    frames: int | None = None,
    duration_s: float = 6.0,
    tail_s: float = 0.5,
    pose_noise: tuple[float, float] = (5e-4, 1e-3),
    noise_px: float = DEFAULT_NOISE_PX,
    calibrated_path: Path | None = None,
) -> Comparison:
    """Calibrate (into ``calibrated_path``, default a temporary file) and run every law × task twice.

    ``pose_noise`` is the calibration's per-frame pose noise and the servo camera's pattern-pose noise.
    Raises a JointfreeError naming the problem (real data missing, a task outside the workspace, …).
    """
    from jointfree.control.laws import LAWS
    from jointfree.robots import load_robot

    unknown = [name for name in laws if name not in LAWS]
    if unknown or not laws:
        raise ConfigError(
            "servo comparison", "laws", f"unknown law(s) {unknown or laws!r} (known: {', '.join(LAWS)})"
        )
    if not tasks:
        raise ConfigError("servo comparison", "tasks", "no task given")
    nominal = load_robot("gough_stewart")
    if not isinstance(nominal, DistanceLegRobot):
        raise ConfigError("gough_stewart", "kind", "the shipped hexapod is not a distance-leg robot")
    with tempfile.TemporaryDirectory(prefix="jointfree-servo-cmp-") as tmp:
        path = calibrated_path if calibrated_path is not None else Path(tmp) / "gough_stewart_calibrated.toml"
        calibrated, report = calibrate_to_file(
            nominal, path, seed=calibration_seed, frames=frames, pose_noise=pose_noise
        )
    from jointfree.sim_backends.plant import truth_robot

    true_robot, _ = truth_robot(nominal, "real")
    out = Comparison(
        calibration={
            "method": report["method"],
            "n_configurations": report["n_configurations"],
            "frames": report.get("frames"),
            "pose_noise": report.get("pose_noise"),
            "max_error_vs_truth_m": report["max_error_vs_truth_m"],
            "nominal_max_error_vs_truth_m": report["nominal_max_error_vs_truth_m"],
        }
    )
    models = (("nominal", nominal), ("calibrated", calibrated))
    for task in tasks:
        start_T, target_T = nominal.pose(task.start), nominal.pose(task.target)
        for what, T in (("start", start_T), ("target", target_T)):
            for _, robot in (*models, ("true", true_robot)):
                _check_inside(robot, T, f"task {task.name} {what}", 0.005)
        for law_name in laws:
            for label, model in models:
                out.landings.append(
                    servo_landing(
                        model,
                        law_name,
                        start_T,
                        target_T,
                        world_robot=nominal,
                        truth="real",
                        duration_s=duration_s,
                        tail_s=tail_s,
                        seed=task.seed,
                        pose_noise=pose_noise,
                        noise_px=noise_px,
                        model_label=label,
                        task_label=task.name,
                    )
                )
    return out


def format_table(cmp: Comparison) -> str:
    """The comparison as text: one row per law × task, nominal vs calibrated, and the ratio.

    A run the supervisor stopped early shows its stop reason (its landing is where it stopped) and no
    ratio. "believed" is the controller's own final error estimate for that run.
    """
    c = cmp.calibration
    lines = [
        f"calibration: {c['method']} from {c['n_configurations']} configurations, "
        f"{c['frames']} frames each, pose noise {c['pose_noise']} (m, rad) per frame; largest joint-centre "
        f"error vs truth: nominal {c['nominal_max_error_vs_truth_m'] * 1e3:.2f} mm, calibrated "
        f"{c['max_error_vs_truth_m'] * 1e3:.3f} mm",
        "landing = mean TRUE pose over the run's last 0.5 s vs target (mm, mrad); final = last cycle's true "
        "pose; believed = the controller's own final estimate",
        f"{'law':<14}{'task':<10}{'nominal landing':>20}{'calibrated landing':>20}{'ratio pos':>10}"
        f"{'ratio rot':>10}{'nominal final':>20}{'calibrated final':>20}"
        f"{'nominal believed':>20}{'calibrated believed':>20}",
    ]

    def pair(p: float | None, r: float | None) -> str:
        if p is None or r is None:
            return "—"
        return f"{p * 1e3:7.3f} {r * 1e3:8.3f}"

    laws = list(dict.fromkeys(r.law for r in cmp.landings))
    tasks = list(dict.fromkeys(r.task for r in cmp.landings))
    notes: list[str] = []
    for law in laws:
        for task in tasks:
            n, k = cmp.landing(law, "nominal", task), cmp.landing(law, "calibrated", task)
            if n.ran_to_end and k.ran_to_end:
                rp = f"{n.landing_position_error_m / max(k.landing_position_error_m, 1e-12):10.1f}"
                rr = f"{n.landing_orientation_error_rad / max(k.landing_orientation_error_rad, 1e-12):10.1f}"
            else:
                rp = rr = f"{'—':>10}"
            for r in (n, k):
                if not r.ran_to_end:
                    notes.append(
                        f"  {law} {task} {r.model}: stopped after {r.cycles} cycles ({r.stop_reason}: "
                        f"{r.stop_message})"
                    )
            lines.append(
                f"{law:<14}{task:<10}"
                f"{pair(n.landing_position_error_m, n.landing_orientation_error_rad):>20}"
                f"{pair(k.landing_position_error_m, k.landing_orientation_error_rad):>20}{rp}{rr}"
                f"{pair(n.final_position_error_m, n.final_orientation_error_rad):>20}"
                f"{pair(k.final_position_error_m, k.final_orientation_error_rad):>20}"
                f"{pair(n.measured_position_error_m, n.measured_orientation_error_rad):>20}"
                f"{pair(k.measured_position_error_m, k.measured_orientation_error_rad):>20}"
            )
    if notes:
        lines += ["stopped early (landing = where it stopped):", *notes]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """``python3 -m jointfree.control.calibration.servo_comparison [--laws …] [--json]``."""
    import json

    p = argparse.ArgumentParser(
        prog="python3 -m jointfree.control.calibration.servo_comparison",
        description="Servo the 'real' simulated hexapod with the nominal and the self-calibrated model.",
    )
    p.add_argument(
        "--laws", default=",".join(DEFAULT_LAWS), help="comma-separated laws (default: %(default)s)"
    )
    p.add_argument("--duration", type=float, default=6.0, help="seconds per run (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="calibration seed (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="print JSON instead of the table")
    args = p.parse_args(argv)
    try:
        cmp = compare(
            laws=[s.strip() for s in args.laws.split(",") if s.strip()],
            duration_s=args.duration,
            calibration_seed=args.seed,
        )
    except JointfreeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(cmp.to_json(), indent=1) if args.json else format_table(cmp))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
