"""The diagnosis as numbers: identified effects with intervals, the held-out gain, what stays unexplained.

``diagnose(data, robot)`` runs replay → selection and returns a :class:`Diagnosis`, whose
:meth:`Diagnosis.to_json` has the keys of issue 9 (``effects``, ``rms_before_m``, ``rms_after_m``,
``gain``, ``unexplained``) plus details (per-actuator statistics, what was dropped, the decisions).

How the gain is measured (said in the JSON as ``rms_definition``): held-out prediction error at the
joints — every sample is predicted by a model fitted without its time block — against the measured
joint positions averaged over :data:`BIN_S` bins (the camera's white noise averages out there, the
effects, which last as long as a motion segment, do not), over the actuators the identified effects
act on (all of them when an effect is common or nothing was found): an effect on one leg of six must
not be diluted by five legs that were right already. gain = 1 − rms_after / rms_before.
"""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from typing import Any

import numpy as np

from jointfree.control.diagnosis.candidates import GEOMETRIC, UNITS
from jointfree.control.diagnosis.csv_input import DiagnosisData
from jointfree.control.diagnosis.replay import Replay, build_replay
from jointfree.control.diagnosis.selection import FinalModel, jackknife_ci, select
from jointfree.control.kinematics.base import ParallelRobot
from jointfree.sim_backends.effects import EffectSpec

BIN_S = 0.1


@dataclass
class Diagnosis:
    """Everything a user (or a test) needs: the replay, the chosen model and the summary numbers."""

    replay: Replay
    model: FinalModel
    effects: list[dict[str, Any]]
    rms_before_m: float
    rms_after_m: float
    gain: float
    unexplained: str
    per_actuator: list[dict[str, Any]]
    scored_actuators: list[int]

    def specs(self) -> list[EffectSpec]:
        """The identified simulator effects, for ``write_effects``."""
        return self.model.specs()

    def to_json(self) -> dict[str, Any]:
        return {
            "effects": self.effects,
            "rms_before_m": self.rms_before_m,
            "rms_after_m": self.rms_after_m,
            "gain": self.gain,
            "unexplained": self.unexplained,
            "rms_definition": (
                f"held-out (time-block cross-validated) joint prediction error against the measured joints "
                f"averaged over {BIN_S} s bins, RMS over actuators {[j + 1 for j in self.scored_actuators]}"
            ),
            "robot": self.replay.robot.name,
            "source": self.replay.source,
            "poses_used": int(self.replay.q_meas.shape[0]),
            "duration_s": float(self.replay.t_pose_s[-1] - self.replay.t_pose_s[0]),
            "windows": self.replay.n_windows,
            "folds": self.replay.n_folds,
            "per_actuator": self.per_actuator,
            "dropped": self.replay.notes,
            "decisions": self.model.log,
        }


def _bins(replay: Replay) -> np.ndarray:
    """(k,) bin index of each pose: BIN_S-long pieces of each replay window."""
    t = replay.t_pose_s
    w = replay.window
    starts = np.full(replay.n_windows, np.inf)
    np.minimum.at(starts, w, t)
    piece = np.floor((t - starts[w]) / BIN_S).astype(int)
    _, idx = np.unique(w * 100000 + piece, return_inverse=True)
    return np.asarray(idx)


def binned_rms(replay: Replay, resid: np.ndarray, cols: list[int]) -> float:
    """RMS over ``cols`` of the per-bin mean of ``resid`` (k, n), each bin weighted by its samples."""
    b = _bins(replay)
    counts = np.bincount(b).astype(float)
    total = 0.0
    for j in cols:
        means = np.bincount(b, weights=resid[:, j]) / counts
        total += float(np.sum(counts * means**2))
    return float(np.sqrt(total / (counts.sum() * len(cols))))


def noise_floor(replay: Replay, resid: np.ndarray) -> np.ndarray:
    """Per-actuator camera noise (n,), m: robust scatter of sample-to-sample residual differences / √2."""
    same = replay.window[1:] == replay.window[:-1]
    d = np.diff(resid, axis=0)[same]
    mad = np.median(np.abs(d - np.median(d, axis=0)), axis=0)
    return np.asarray(1.4826 * mad / np.sqrt(2.0))


def _reversal_share(replay: Replay, resid: np.ndarray, j: int, horizon_s: float = 0.3) -> float:
    """Share of actuator j's squared residual within ``horizon_s`` after a command reversal, over the
    share of samples there (1 = no concentration)."""
    c = replay.c_sim[:, j]
    s = np.sign(c)
    nz = np.flatnonzero(s != 0)
    if nz.size < 2:
        return 1.0
    rev = nz[1:][s[nz[1:]] != s[nz[:-1]]]
    t_rev = replay.t_sim_s[rev]
    if t_rev.size == 0:
        return 1.0
    idx = np.searchsorted(t_rev, replay.t_pose_s, side="right") - 1
    near = (idx >= 0) & (replay.t_pose_s - t_rev[np.maximum(idx, 0)] < horizon_s)
    if not np.any(near) or np.all(near):
        return 1.0
    e = resid[:, j] ** 2
    return float((e[near].sum() / e.sum()) / near.mean())


REVOLUTE_KINDS = ("five_bar", "par4")
"""Robot kinds whose actuated joints are angles (rad); the others' are lengths (m)."""


def unit_of(etype: str, robot: ParallelRobot) -> str:
    """SI unit of an effect's value on ``robot``'s joints: s, 1, m or rad, m/s or rad/s."""
    unit = UNITS[etype]
    return unit.replace("m", "rad") if robot.kind in REVOLUTE_KINDS and unit.startswith("m") else unit


def _effect_entries(model: FinalModel, robot: ParallelRobot) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    for (t, v), folds in zip(model.common, model.common_folds):
        out.append(
            {
                "type": t,
                "actuator": None,
                "value": v,
                "unit": unit_of(t, robot),
                "ci95": list(jackknife_ci(v, folds)),
            }
        )
    for j in sorted(model.per):
        types, values = model.per[j]
        for i, (t, v) in enumerate(zip(types, values)):
            ci = jackknife_ci(float(v), model.per_folds[j][:, i])
            out.append(
                {"type": t, "actuator": j + 1, "value": float(v), "unit": unit_of(t, robot), "ci95": list(ci)}
            )
    for j in model.geometric:
        v = model.geometric_rms_m[j]
        out.append(
            {
                "type": GEOMETRIC,
                "actuator": j + 1,
                "value": v,
                "unit": unit_of(GEOMETRIC, robot),
                "ci95": list(jackknife_ci(v, model.geometric_folds[j])),
                "note": "RMS joint error linear in the pose (a geometric error): recalibrate, not a sim effect",
                "slopes_per_pose_component": model.g[j].ravel().tolist(),
            }
        )
    return out


def summarize(replay: Replay, model: FinalModel) -> Diagnosis:
    """Numbers and words of a fitted model (module docstring)."""
    n = replay.n
    effects = _effect_entries(model, replay.robot)
    touched = sorted({e["actuator"] - 1 for e in effects if e["actuator"] is not None})
    scored = list(range(n)) if (model.common or not touched) else touched
    before = binned_rms(replay, model.heldout_before, scored)
    after = binned_rms(replay, model.heldout_after, scored)
    gain = 1.0 - after / before if before > 0 and effects else 0.0
    noise = noise_floor(replay, model.heldout_after)
    per: list[dict[str, Any]] = []
    excess_lines: list[str] = []
    for j in range(n):
        raw_before = float(np.sqrt(np.mean(model.heldout_before[:, j] ** 2)))
        raw_after = float(np.sqrt(np.mean(model.heldout_after[:, j] ** 2)))
        excess = float(np.sqrt(max(raw_after**2 - noise[j] ** 2, 0.0)))
        per.append(
            {
                "actuator": j + 1,
                "rms_before_m": raw_before,
                "rms_after_m": raw_after,
                "binned_rms_before_m": binned_rms(replay, model.heldout_before, [j]),
                "binned_rms_after_m": binned_rms(replay, model.heldout_after, [j]),
                "noise_m": float(noise[j]),
                "unexplained_above_noise_m": excess,
            }
        )
        if excess > 0.5 * noise[j]:
            where = _reversal_share(replay, model.heldout_after, j)
            hint = (
                "concentrated after direction reversals"
                if where > 1.5
                else "spread over the motion, not tied to reversals"
            )
            excess_lines.append(f"actuator {j + 1}: {excess * 1e3:.3f} mm RMS above the noise ({hint})")
    noise_mm = float(np.median(noise)) * 1e3
    if excess_lines:
        unexplained = (
            "residual above the camera noise (≈"
            + f"{noise_mm:.3f} mm per sample) remains: "
            + "; ".join(excess_lines)
            + ". The effect vocabulary does not explain it: look at the plots."
        )
    else:
        unexplained = (
            f"nothing above the camera noise: after the extended model the residual is "
            f"{np.median([p['rms_after_m'] for p in per]) * 1e3:.3f} mm RMS per sample against "
            f"{noise_mm:.3f} mm of noise estimated from sample-to-sample scatter"
        )
    return Diagnosis(replay, model, effects, before, after, gain, unexplained, per, scored)


def diagnose(data: DiagnosisData, robot: ParallelRobot) -> Diagnosis:
    """Replay ``data`` on ``robot``, select the effects the held-out data supports, summarize."""
    with _one_blas_thread():
        replay = build_replay(data, robot)
        return summarize(replay, select(replay))


def _one_blas_thread() -> AbstractContextManager[object]:
    """Single-threaded BLAS while fitting, when threadpoolctl is installed.

    The fits make thousands of small BLAS calls on ~10⁴-long vectors (inside scipy's least squares);
    a multi-threaded OpenBLAS on a busy machine spends most of its time spinning there (measured: a
    1-parameter fit 22 ms with one thread, 400 ms with the default on a loaded 2-core machine).
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return nullcontext()
    return threadpool_limits(limits=1, user_api="blas")
