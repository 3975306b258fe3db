"""Issue 9 "Beyond": the identified model fed back into control, measured in closed loop.

For each plant effect set (the TRUTH: e.g. a 2 mm/s deadband on all legs, a 0.8 mm backlash on leg 4,
both, and none), the real chain identifies it: an excitation session of that plant is generated
(:func:`generator.generate_session`, camera noise 0.1 mm / 0.5 mrad), written to the lab CSV, read
back and diagnosed (:func:`report.diagnose`). A :class:`compensation.Compensator` is built from the
IDENTIFIED effects only, and reproduction a (hexapod pose servoing from paper 000 Table 1's start,
pose noise 0.5 mm / 1 mrad, 100 Hz) runs with and without it against the plant with the TRUE
effects, through ``run_closed_loop``'s command filter. Final errors are the mean over the last
0.5 s of the TRUE pose against the target.

Measured (see :func:`table`'s notes): compensation brings every plant back to the clean plant's
accuracy — a large gain where the effect stalls the loop (reproduction a's 7 mm/s friction at λ = 3,
backlash in orientation), a loss where a deadband had been filtering the camera noise near the target.

Delay compensation in the prediction is not done (the effect sets here have no delay; the
compensator lists a delay as ignored).

``python3 -m jointfree.control.diagnosis.closed_loop_gain`` prints the table.
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jointfree.control import reproductions as rep
from jointfree.control.diagnosis.compensation import Compensator
from jointfree.control.diagnosis.csv_input import read_diagnosis_csv
from jointfree.control.diagnosis.generator import generate_session, write_csv
from jointfree.control.diagnosis.report import diagnose
from jointfree.control.kinematics.base import ParallelRobot
from jointfree.control.laws import make_law
from jointfree.control.laws.kinematic_sim import GeometricFeatureCamera, KinematicPlant, run_closed_loop
from jointfree.robots import load_robot
from jointfree.sim_backends.effects import EffectSpec
from jointfree.vision.camera_setup import default_camera_setup

FINAL_WINDOW_S = 0.5
RATE_HZ = 100.0

# The plants of the experiment (the truth), by name: issue 9's realistic ranges (2 mm/s, 0.8 mm) and
# reproduction a's own friction (7 mm/s, set from paper 000's λ = 3 accuracy).
PLANTS: dict[str, list[EffectSpec]] = {
    "deadband 2 mm/s all": [EffectSpec("deadband", None, 0.002)],
    "deadband 7 mm/s all (rep. a)": [EffectSpec("deadband", None, rep.HEXAPOD_DEADBAND_M_S)],
    "backlash 0.8 mm leg 4": [EffectSpec("backlash", 4, 0.0008)],
    "db 2 mm/s + bl 0.8 mm leg 4": [EffectSpec("deadband", None, 0.002), EffectSpec("backlash", 4, 0.0008)],
    "db 7 mm/s + bl 0.8 mm leg 4": [
        EffectSpec("deadband", None, rep.HEXAPOD_DEADBAND_M_S),
        EffectSpec("backlash", 4, 0.0008),
    ],
    "clean": [],
}


def identify(
    robot: ParallelRobot, truth: Sequence[EffectSpec], *, seed: int = 0, duration_s: float = 25.0
) -> list[EffectSpec]:
    """Effects diagnosis finds in an excitation session of a plant with ``truth``: generate → CSV →
    read → diagnose → specs (the compensator never sees ``truth``)."""
    session = generate_session(robot, list(truth), np.random.default_rng(1000 + seed), duration_s=duration_s)
    with tempfile.TemporaryDirectory() as tmp:
        data = read_diagnosis_csv(write_csv(session, Path(tmp) / "session.csv"))
    return diagnose(data, robot).specs()


def servo_final_errors(
    robot: ParallelRobot,
    truth: Sequence[EffectSpec],
    compensate_with: Sequence[EffectSpec] | None,
    *,
    gain: float,
    seed: int,
    duration_s: float = 10.0,
) -> tuple[float, float]:
    """Reproduction a's pose servoing against a plant with ``truth``; the command goes through a
    :class:`Compensator` of ``compensate_with`` when given. Returns the mean (position m, orientation
    rad) error of the TRUE pose to the target over the last :data:`FINAL_WINDOW_S`."""
    setup = default_camera_setup(robot)
    start, target = robot.pose(rep.HEXAPOD_START), robot.pose(rep.HEXAPOD_TARGET)
    law = make_law("pose", robot, setup, target, gain=gain)
    plant = KinematicPlant(robot, start, effects=list(truth))
    cam = GeometricFeatureCamera(
        robot, setup, pose_noise=rep.HEXAPOD_POSE_NOISE, rng=np.random.default_rng(seed)
    )
    comp = (
        None if compensate_with is None else Compensator(list(compensate_with), robot.n_legs, 1.0 / RATE_HZ)
    )
    trace = run_closed_loop(
        law,
        plant,
        cam,
        duration_s=duration_s,
        rate_hz=RATE_HZ,
        command_filter=None if comp is None else comp.step,
    )
    return rep.Run("", trace, start, target, final_window_s=FINAL_WINDOW_S).final_errors


@dataclass
class Row:
    """One plant × gain, averaged over seeds: final errors without / with compensation."""

    plant: str
    identified: list[EffectSpec]
    gain: float
    pos_m: tuple[float, float]  # (without, with)
    rot_rad: tuple[float, float]
    per_seed_pos_m: list[tuple[float, float]]
    per_seed_rot_rad: list[tuple[float, float]]

    @property
    def pos_improvement(self) -> float:
        """1 − with / without, on the seed-mean position error."""
        return 1.0 - self.pos_m[1] / self.pos_m[0]

    @property
    def rot_improvement(self) -> float:
        return 1.0 - self.rot_rad[1] / self.rot_rad[0]


def experiment(
    plants: Sequence[str] = tuple(PLANTS),
    gains: Sequence[float] = (3.0, 8.0),
    seeds: Sequence[int] = (0, 1, 2),
    *,
    duration_s: float = 10.0,
    session_s: float = 25.0,
) -> list[Row]:
    """The table: every plant identified once (seed 0 session), then servoed per gain and seed."""
    robot = load_robot("gough_stewart")
    rows = []
    for name in plants:
        truth = PLANTS[name]
        found = identify(robot, truth, duration_s=session_s)
        for g in gains:
            ps, rs = [], []
            for seed in seeds:
                p0, r0 = servo_final_errors(robot, truth, None, gain=g, seed=seed, duration_s=duration_s)
                p1, r1 = servo_final_errors(robot, truth, found, gain=g, seed=seed, duration_s=duration_s)
                ps.append((p0, p1))
                rs.append((r0, r1))
            pm = (float(np.mean([a for a, _ in ps])), float(np.mean([b for _, b in ps])))
            rm = (float(np.mean([a for a, _ in rs])), float(np.mean([b for _, b in rs])))
            rows.append(Row(name, found, g, pm, rm, ps, rs))
    return rows


def _specs_text(specs: Sequence[EffectSpec]) -> str:
    if not specs:
        return "none"
    unit = {"deadband": (1e3, "mm/s"), "backlash": (1e3, "mm"), "gain": (1.0, ""), "delay": (1e3, "ms")}
    out = []
    for s in specs:
        k, u = unit.get(s.type, (1.0, ""))
        leg = "all" if s.actuator is None else f"leg {s.actuator}"
        out.append(f"{s.type} {leg} {s.value * k:.3g}{(' ' + u) if u else ''}")
    return ", ".join(out)


def table(rows: Sequence[Row], seeds: Sequence[int], duration_s: float = 10.0) -> str:
    lines = [
        "Issue 9 Beyond: identified effects fed back as command compensation, reproduction a (hexapod pose",
        f"servoing, paper 000 Table 1 start, pose noise 0.5 mm / 1 mrad, {RATE_HZ:g} Hz, {duration_s:g} s), TRUE pose vs target,",
        f"mean over the last {FINAL_WINDOW_S:g} s, mean of seeds {list(seeds)}. Compensator built from the IDENTIFIED effects",
        "(generate → CSV → diagnose); the plant has the TRUE ones. No delay compensation (no delay in these plants).",
        "",
        f"{'plant (truth)':28s} {'identified':46s} {'λ':>3s} | {'pos mm: without':>15s} {'with':>6s} {'gain':>6s} | "
        f"{'rot mrad: without':>17s} {'with':>6s} {'gain':>6s}",
    ]
    for r in rows:
        lines.append(
            f"{r.plant:28s} {_specs_text(r.identified):46s} {r.gain:3g} | {r.pos_m[0] * 1e3:15.3f} "
            f"{r.pos_m[1] * 1e3:6.3f} {r.pos_improvement * 100:5.0f}% | {r.rot_rad[0] * 1e3:17.3f} "
            f"{r.rot_rad[1] * 1e3:6.3f} {r.rot_improvement * 100:5.0f}%"
        )
    lines += [
        "",
        "Compensation brings every plant back to the clean plant's accuracy (last rows), which is the camera noise's.",
        "It wins where the effect stalls the loop: a deadband v0 stops a leg once λ·Δq < v0 (7 mm/s at λ = 3: ~2 mm",
        "left, as paper 000's 1.7 mm: λ·(camera noise) is too small to dither the legs through it), and backlash",
        "leaves the play's orientation error (both gains). It loses where the noise does dither the legs through a",
        "deadband (2 mm/s, or 7 mm/s at λ = 8): the deadband then swallows the small noise-driven commands near the",
        "target, better than the clean plant does, and compensation gives that jitter back. So: compensate backlash;",
        "compensate a deadband when v0 is well above λ times the joint noise (there it stalls the loop).",
    ]
    return "\n".join(lines)


def main() -> int:
    seeds = (0, 1, 2)
    print(table(experiment(seeds=seeds), seeds))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
