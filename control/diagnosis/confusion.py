"""Hide effects in generated sessions, diagnose them, and count what was found: the confusion matrix.

``python3 -m jointfree.control.diagnosis.confusion --seeds 30`` runs ``seeds`` single-effect trials
plus clean and two-effect ones, prints the matrix (rows: the hidden effect, columns: what diagnosis
named) and the pass rate of the issue-9 criteria. The tests use :func:`run_trial` and :func:`judge`
for the same criteria:

- exactly the hidden effects are named, with their actuator (1-based, or all);
- each value within 20 % — for a gain, 20 % of its departure from 1 (|k̂ − k| ≤ 0.2·|k − 1|), since
  "within 20 % of 0.97" would accept any gain at all;
- the held-out gain (see :mod:`.report`) at least 50 %; a clean session names nothing.
"""

from __future__ import annotations

import argparse
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jointfree.control.diagnosis.csv_input import read_diagnosis_csv
from jointfree.control.diagnosis.generator import generate_session, random_effect, write_csv
from jointfree.control.diagnosis.report import Diagnosis, diagnose
from jointfree.control.kinematics.base import ParallelRobot
from jointfree.robots import load_robot
from jointfree.sim_backends.effects import EffectSpec

KINDS = ("clean", "single", "double")


@dataclass
class Trial:
    """One generated session and its diagnosis."""

    seed: int
    kind: str
    hidden: list[EffectSpec]
    found: list[tuple[str, int | None, float]]
    gain: float
    ok: bool
    why: str


def hidden_effects(kind: str, seed: int, n_actuators: int) -> list[EffectSpec]:
    """The effects a trial hides: none, one, or two of different types on different actuators."""
    rng = np.random.default_rng(10_000 + seed)
    if kind == "clean":
        return []
    first = random_effect(rng, n_actuators)
    if kind == "single":
        return [first]
    # Two at once: another type, on other actuators (a common first effect leaves the second per-actuator).
    second = random_effect(
        rng,
        n_actuators,
        exclude_types=[first.type],
        exclude_actuators=[None] if first.actuator is None else [None, first.actuator],
    )
    return [first, second]


def judge(hidden: Sequence[EffectSpec], dg: Diagnosis) -> tuple[bool, str]:
    """The issue-9 criteria (module docstring): (passed, why not)."""
    found = {(e["type"], e["actuator"]): float(e["value"]) for e in dg.effects}
    want = {(s.type, s.actuator): s.value for s in hidden}
    if set(found) != set(want):
        return False, f"named {sorted(found, key=str)} instead of {sorted(want, key=str)}"
    for key, v in want.items():
        got = found[key]
        err = abs(got - v) / (abs(v - 1.0) if key[0] == "gain" else abs(v))
        if err > 0.2:
            return False, f"{key[0]} on {key[1]}: {got:.5g} vs {v:.5g} ({100 * err:.0f} % off)"
    if want and dg.gain < 0.5:
        return False, f"gain {dg.gain:.2f} < 0.5"
    return True, ""


def run_trial(
    seed: int,
    kind: str,
    robot: ParallelRobot | None = None,
    *,
    duration_s: float = 30.0,
    folder: Path | None = None,
) -> tuple[Trial, Diagnosis]:
    """Generate a session (seeded), write it as CSV, read it back, diagnose it, judge it."""
    robot = load_robot("gough_stewart") if robot is None else robot
    hidden = hidden_effects(kind, seed, robot.n_legs)
    session = generate_session(robot, hidden, np.random.default_rng(seed), duration_s=duration_s)
    with tempfile.TemporaryDirectory(prefix="jointfree-confusion-") as tmp:
        path = write_csv(session, (folder or Path(tmp)) / f"{kind}_{seed}.csv")
        dg = diagnose(read_diagnosis_csv(path), robot)
    ok, why = judge(hidden, dg)
    found = [(e["type"], e["actuator"], float(e["value"])) for e in dg.effects]
    return Trial(seed, kind, hidden, found, dg.gain, ok, why), dg


def _label(etype: str, actuator: int | None) -> str:
    return f"{etype}{'(all)' if actuator is None else ''}"


def confusion_table(trials: Sequence[Trial]) -> str:
    """Rows: each hidden effect (type, '(all)' when common; 'none' for clean sessions); columns: the
    effect types named for it. A named effect counts under its type when it sits on the hidden
    actuator(s), under ``wrong-actuator`` otherwise; a hidden effect not named counts under ``none``."""
    cols = [
        "none",
        "delay",
        "lag",
        "gain",
        "deadband",
        "saturation",
        "backlash",
        "geometric",
        "wrong-actuator",
    ]
    rows: dict[str, dict[str, int]] = {}
    for tr in trials:
        if not tr.hidden:
            r = rows.setdefault("none", dict.fromkeys(cols, 0))
            if not tr.found:
                r["none"] += 1
            for t, _, _ in tr.found:
                r[t] += 1
            continue
        for h in tr.hidden:
            r = rows.setdefault(_label(h.type, h.actuator), dict.fromkeys(cols, 0))
            same_act = [f for f in tr.found if f[1] == h.actuator]
            match = [f for f in same_act if f[0] == h.type]
            if match:
                r[h.type] += 1
            elif same_act:
                r[same_act[0][0]] += 1
            elif any(f[0] == h.type for f in tr.found):
                r["wrong-actuator"] += 1
            else:
                r["none"] += 1
    order = ["none"] + [
        _label(t, a) for t in ("delay", "lag", "gain", "deadband", "backlash") for a in (1, None)
    ]
    width = max(len(k) for k in [*order, "hidden \\ named"]) + 1
    lines = ["hidden \\ named".ljust(width) + " ".join(c.rjust(len(c)) for c in cols)]
    for key in order:
        if key in rows:
            lines.append(key.ljust(width) + " ".join(str(rows[key][c]).rjust(len(c)) for c in cols))
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Confusion matrix of the hidden-effect diagnosis (issue 9).")
    ap.add_argument("--seeds", type=int, default=30, help="single-effect trials")
    ap.add_argument("--clean", type=int, default=5, help="clean trials")
    ap.add_argument("--double", type=int, default=8, help="two-effect trials")
    ap.add_argument("--first", type=int, default=0, help="first seed (trials use first … first + count − 1)")
    ap.add_argument("--duration", type=float, default=30.0, help="session length, s")
    ap.add_argument("--robot", default="gough_stewart")
    args = ap.parse_args(argv)
    robot = load_robot(args.robot)
    trials: list[Trial] = []
    for kind, count in (("clean", args.clean), ("single", args.seeds), ("double", args.double)):
        for seed in range(args.first, args.first + count):
            tr, _ = run_trial(seed, kind, robot, duration_s=args.duration)
            trials.append(tr)
            hid = ", ".join(f"{s.type}@{s.actuator or 'all'}={s.value:.4g}" for s in tr.hidden) or "none"
            fnd = ", ".join(f"{t}@{a or 'all'}={v:.4g}" for t, a, v in tr.found) or "none"
            print(
                f"{kind:6s} seed {seed:3d}: hidden {hid:40s} named {fnd:45s} gain {tr.gain:5.2f} "
                f"{'ok' if tr.ok else 'FAIL ' + tr.why}",
                flush=True,
            )
    print()
    print(confusion_table(trials))
    passed = sum(t.ok for t in trials)
    print(f"\n{passed}/{len(trials)} trials meet every criterion (name, actuator, value ±20 %, gain ≥ 50 %)")
    return 0 if passed == len(trials) else 1


if __name__ == "__main__":
    raise SystemExit(main())
