"""Which extensions the data supports: forward selection judged on held-out time blocks.

Method (per actuator first, since the simulator's effects act on each actuator independently):

1. Start from the nominal model. For every candidate not yet in the model (each effect type of the
   simulator's vocabulary, and the geometric correction), fit it jointly with what is already there
   on all the data. A candidate whose coarse start grid does not bring half of :data:`MIN_GAIN`, or
   whose fitted in-sample error is not :data:`MIN_GAIN` lower, cannot win out of sample and is
   skipped (this keeps the run fast: on clean data almost nothing is cross-validated).
2. Cross-validate the survivors over time blocks: each of the K folds (contiguous blocks of replay
   windows) is predicted by the candidate fitted on the other K − 1. The candidate with the lowest
   held-out error wins the round if it beats the current model by :data:`MIN_GAIN` overall and in at
   least K − 1 of the K folds. The geometric candidate has dof parameters per actuator where an
   effect has one, so it must beat the best effect by a further :data:`MIN_GAIN` to be preferred.
3. Repeat until no candidate wins (at most :data:`MAX_EFFECTS` per actuator). Clean data thus keeps
   the nominal model; several real effects are found one after the other.
4. An effect type found on at least half of the actuators is tried as one **common** effect (one
   value for all, ``actuator = None``); it replaces the per-actuator ones when its held-out error
   over all actuators is no worse than theirs by more than :data:`COMMON_SLACK` — fewer parameters,
   same prediction.

Confidence intervals: the K fold estimates are delete-one-block jackknife replicates, so
ci95 = value ± t(0.975, K−1)·√((K−1)/K·Σ(θ_k − θ̄)²), honest about the correlation of the samples.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.stats import t as student_t

from jointfree.control.diagnosis.candidates import (
    EFFECT_CANDIDATES,
    CandidateModel,
    Fit,
    geometric_regressors,
)
from jointfree.control.diagnosis.replay import Replay
from jointfree.sim_backends.effects import EffectSpec

MIN_GAIN = 0.02
"""Relative held-out improvement a candidate must bring to be kept (2 % of the squared error)."""

COMMON_SLACK = 0.01
"""A common effect may predict this much worse (relative) than per-actuator ones and still replace them."""

MAX_EFFECTS = 3


@dataclass
class CrossValidation:
    """Held-out behaviour of one fitted candidate.

    Attributes:
        sse: total held-out squared error over all folds.
        fold_sse: (K,) held-out squared error per fold.
        fold_values: (K, p) parameter values fitted without each fold (jackknife replicates).
        fold_g: per fold the geometric slopes (dof, m) or None.
        heldout: (k, m) residual of each sample predicted by the fit that did not see its fold.
    """

    sse: float
    fold_sse: np.ndarray
    fold_values: np.ndarray
    fold_g: list[np.ndarray | None]
    heldout: np.ndarray


@dataclass
class ModelChoice:
    """What was kept for a set of actuators, with its fit and held-out behaviour."""

    model: CandidateModel
    fit: Fit
    cv: CrossValidation

    @property
    def types(self) -> tuple[str, ...]:
        return self.model.types


@dataclass
class FinalModel:
    """The extended model: common effects, per-actuator effects and geometric corrections.

    Attributes:
        common: (type, value) of each effect common to all actuators.
        per: actuator (0-based) → (types, values) of its own effects.
        geometric: actuators (0-based) with a geometric correction; ``g`` their slopes (dof,).
        common_folds / per_folds: jackknife replicates of every value, (K,) each.
        geometric_rms_m / geometric_folds: size of each geometric correction (RMS over the data, m)
            and its replicates.
        heldout_before: (k, n) held-out residual of the nominal model (no parameter: its residual).
        heldout_after: (k, n) held-out residual of the extended model, every parameter refitted
            without the predicted fold.
    """

    common: list[tuple[str, float]]
    per: dict[int, tuple[tuple[str, ...], np.ndarray]]
    geometric: list[int]
    g: dict[int, np.ndarray]
    common_folds: list[np.ndarray]
    per_folds: dict[int, np.ndarray]
    geometric_rms_m: dict[int, float]
    geometric_folds: dict[int, np.ndarray]
    heldout_before: np.ndarray
    heldout_after: np.ndarray
    log: list[str] = field(default_factory=list)

    def specs(self) -> list[EffectSpec]:
        """The identified simulator effects (geometric corrections are not effects)."""
        out = [EffectSpec(t, None, float(v)) for t, v in self.common]
        for j in sorted(self.per):
            types, values = self.per[j]
            out += [EffectSpec(t, j + 1, float(v)) for t, v in zip(types, values)]
        return out


def cross_validate(model: CandidateModel, full: Fit) -> CrossValidation:
    """Refit ``model`` without each fold (warm start at ``full``) and predict that fold."""
    rp = model.replay
    sfold = rp.sample_fold
    K = rp.n_folds
    heldout = np.zeros((rp.q_meas.shape[0], len(model.cols)))
    fold_sse = np.zeros(K)
    fold_values = np.zeros((K, len(model.types)))
    fold_g: list[np.ndarray | None] = []
    for f in range(K):
        train = sfold != f
        test = ~train
        fit = model.fit(train, start=list(full.values)) if model.types else model.fit(train)
        r = model.residual(fit.values, train, fit.g)
        heldout[test] = r[test]
        fold_sse[f] = float(np.sum(r[test] ** 2))
        fold_values[f] = fit.values
        fold_g.append(fit.g)
    return CrossValidation(float(fold_sse.sum()), fold_sse, fold_values, fold_g, heldout)


def jackknife_ci(value: float, replicates: np.ndarray) -> tuple[float, float]:
    """95 % interval from delete-one-block jackknife replicates (K,)."""
    K = replicates.size
    if K < 2:
        return (value, value)
    se = float(np.sqrt((K - 1) / K * np.sum((replicates - replicates.mean()) ** 2)))
    half = float(student_t.ppf(0.975, K - 1)) * se
    return (value - half, value + half)


def _choice(model: CandidateModel, start: list[float | None] | None = None) -> ModelChoice:
    mask = np.ones(model.replay.q_meas.shape[0], dtype=bool)
    fit = model.fit(mask, start)
    return ModelChoice(model, fit, cross_validate(model, fit))


def _wins(new: CrossValidation, cur: CrossValidation, margin: float) -> bool:
    K = new.fold_sse.size
    better_folds = int(np.sum(new.fold_sse < cur.fold_sse))
    return new.sse < (1.0 - margin) * cur.sse and better_folds >= K - 1


def select_actuator(replay: Replay, j: int, log: list[str]) -> ModelChoice:
    """Forward selection of effects (and the geometric correction) on actuator ``j`` (0-based)."""
    all_mask = np.ones(replay.q_meas.shape[0], dtype=bool)
    current = _choice(CandidateModel(replay, [j], []))
    for _ in range(MAX_EFFECTS):
        tried: list[ModelChoice] = []
        options: list[tuple[tuple[str, ...], bool]] = [
            ((*current.types, t), current.model.geometric)
            for t in EFFECT_CANDIDATES
            if t not in current.types
        ]
        if not current.model.geometric:
            options.append((current.types, True))
        for types, geo in options:
            model = CandidateModel(replay, [j], types, geometric=geo)
            start: list[float | None] = [*current.fit.values.tolist(), None][: len(types)]
            # A grid that does not even bring half the required gain is not solved further.
            fit = model.fit_or_skip(all_mask, start, give_up_above=(1.0 - 0.5 * MIN_GAIN) * current.fit.sse)
            if fit is None or fit.sse > (1.0 - MIN_GAIN) * current.fit.sse:
                continue  # cannot win out of sample
            tried.append(ModelChoice(model, fit, cross_validate(model, fit)))
        if not tried:
            break
        effects = [c for c in tried if c.model.geometric == current.model.geometric]
        geometric = [c for c in tried if c.model.geometric != current.model.geometric]
        best = min(effects, key=lambda c: c.cv.sse) if effects else None
        if geometric and (best is None or geometric[0].cv.sse < (1.0 - MIN_GAIN) * best.cv.sse):
            best = geometric[0]
        assert best is not None
        if not _wins(best.cv, current.cv, MIN_GAIN):
            log.append(
                f"actuator {j + 1}: best next candidate {_name(best)} improves held-out error by "
                f"{100 * (1 - best.cv.sse / current.cv.sse):.1f} % — not kept"
            )
            break
        log.append(
            f"actuator {j + 1}: kept {_name(best)} (held-out error −{100 * (1 - best.cv.sse / current.cv.sse):.1f} %)"
        )
        current = best
    return _refine(replay, j, current, log)


def _refine(replay: Replay, j: int, current: ModelChoice, log: list[str]) -> ModelChoice:
    """Undo the greed of forward selection on actuator ``j``.

    Forward selection can take a wrong first step that a later one hides: with a backlash and a delay
    on one leg, a lag fits the first round best, then the backlash joins it. So, until nothing changes:
    **swap** each kept effect for each other type (kept if the held-out error drops), then **drop**
    each kept part (an effect or the geometric correction) that no longer brings :data:`MIN_GAIN`.
    """
    all_mask = np.ones(replay.q_meas.shape[0], dtype=bool)
    for _ in range(2 * MAX_EFFECTS):
        changed = False
        for i in range(len(current.types)):
            for t in EFFECT_CANDIDATES:
                if t in current.types:
                    continue
                types = list(current.types)
                types[i] = t
                start: list[float | None] = list(current.fit.values.tolist())
                start[i] = None
                model = CandidateModel(replay, [j], types, geometric=current.model.geometric)
                fit = model.fit(all_mask, start)
                if fit.sse >= current.fit.sse:
                    continue
                cand = ModelChoice(model, fit, cross_validate(model, fit))
                if cand.cv.sse < current.cv.sse:
                    log.append(f"actuator {j + 1}: swapped {current.types[i]} for {t}: {_name(cand)}")
                    current, changed = cand, True
                    break
            if changed:
                break
        if changed:
            continue
        parts = [(i, False) for i in range(len(current.types))]
        if current.model.geometric:
            parts.append((-1, True))
        for i, is_geo in parts:
            types = list(current.types) if is_geo else [t for k, t in enumerate(current.types) if k != i]
            values = (
                current.fit.values.tolist()
                if is_geo
                else [v for k, v in enumerate(current.fit.values) if k != i]
            )
            geo = False if is_geo else current.model.geometric
            model = CandidateModel(replay, [j], types, geometric=geo)
            fit = model.fit(all_mask, values) if types else model.fit(all_mask)
            cand = ModelChoice(model, fit, cross_validate(model, fit))
            if current.cv.sse > (1.0 - MIN_GAIN) * cand.cv.sse:
                what = "geometric" if is_geo else current.types[i]
                log.append(f"actuator {j + 1}: dropped {what}, it no longer pays: {_name(cand)}")
                current, changed = cand, True
                break
        if not changed:
            break
    return current


def _name(c: ModelChoice) -> str:
    parts = [f"{t}={v:.4g}" for t, v in zip(c.model.types, c.fit.values)]
    if c.model.geometric:
        parts.append("geometric")
    return "+".join(parts) or "nominal"


def select(replay: Replay) -> FinalModel:
    """Run the whole selection (module docstring) on a prepared replay, then fit and cross-validate
    the chosen model as one."""
    n = replay.n
    log: list[str] = []
    per = {j: select_actuator(replay, j, log) for j in range(n)}
    per_types = {j: ch.types for j, ch in per.items()}
    per_values = {j: ch.fit.values.copy() for j, ch in per.items()}
    geometric = [j for j, ch in per.items() if ch.model.geometric]
    common: list[tuple[str, float]] = []

    counts: dict[str, int] = {}
    for types in per_types.values():
        for t in types:
            counts[t] = counts.get(t, 0) + 1
    # Held-out error of the current structure: the per-actuator selections' own cross-validation
    # until a common effect is kept, then that structure's.
    cur_sse = float(sum(ch.cv.sse for ch in per.values()))
    cur_final: FinalModel | None = None
    for etype, cnt in sorted(counts.items(), key=lambda kv: -kv[1]):
        if n < 2 or cnt < max(2, (n + 1) // 2):
            continue
        trial_types = {j: tuple(t for t in ts if t != etype) for j, ts in per_types.items()}
        trial_values = {
            j: np.array([v for t, v in zip(per_types[j], per_values[j]) if t != etype]) for j in per_types
        }
        start = float(
            np.median([v for j in per_types for t, v in zip(per_types[j], per_values[j]) if t == etype])
        )
        trial = _final(replay, [*common, (etype, start)], trial_types, trial_values, geometric, log=None)
        new_sse = float(np.sum(trial.heldout_after**2))
        if new_sse <= (1.0 + COMMON_SLACK) * cur_sse:
            value = dict(trial.common)[etype]
            log.append(
                f"common {etype}={value:.4g} on all actuators replaces the per-actuator ones "
                f"(held-out error {new_sse / cur_sse:.3f}× theirs, {cnt - 1} parameters fewer)"
            )
            common = trial.common
            per_types = trial_types
            per_values = {j: trial.per[j][1] if j in trial.per else np.zeros(0) for j in per_types}
            cur_sse, cur_final = new_sse, trial
        else:
            log.append(
                f"common {etype} not kept: held-out error {new_sse / cur_sse:.3f}× the per-actuator ones"
            )
    if cur_final is not None:
        cur_final.log = log
        return cur_final
    return _final(replay, common, per_types, per_values, geometric, log=log)


def _fit_structure(
    replay: Replay,
    mask: np.ndarray,
    common: list[tuple[str, float]],
    per_types: dict[int, tuple[str, ...]],
    per_values: dict[int, np.ndarray],
    geometric: list[int],
) -> tuple[list[tuple[str, float]], dict[int, np.ndarray], dict[int, np.ndarray | None], np.ndarray]:
    """One alternation on ``mask``: common values (per-actuator fixed), then each actuator's own.

    Returns the common values, per-actuator values, geometric slopes and the residual (k, n) with
    the geometric corrections fitted on ``mask``.
    """
    n = replay.n
    if common:
        fixed = [
            EffectSpec(t, j + 1, float(v)) for j in per_types for t, v in zip(per_types[j], per_values[j])
        ]
        cm = CandidateModel(replay, list(range(n)), [t for t, _ in common], fixed=fixed)
        cfit = cm.fit(mask, start=[v for _, v in common])
        common = list(zip([t for t, _ in common], cfit.values.tolist()))
    cspecs = [EffectSpec(t, None, float(v)) for t, v in common]
    values: dict[int, np.ndarray] = {}
    gs: dict[int, np.ndarray | None] = {}
    resid = np.zeros_like(replay.q_meas)
    for j in range(n):
        m = CandidateModel(replay, [j], per_types[j], geometric=j in geometric, fixed=cspecs)
        fit = m.fit(mask, start=list(per_values[j])) if per_types[j] else m.fit(mask)
        values[j] = fit.values
        gs[j] = fit.g
        resid[:, j] = m.residual(fit.values, mask, fit.g)[:, 0]
    return common, values, gs, resid


def _final(
    replay: Replay,
    common: list[tuple[str, float]],
    per_types: dict[int, tuple[str, ...]],
    per_values: dict[int, np.ndarray],
    geometric: list[int],
    *,
    log: list[str] | None,
) -> FinalModel:
    """Fit the model on all data, then refit it without each fold to predict that fold."""
    all_mask = np.ones(replay.q_meas.shape[0], dtype=bool)
    common, values, gs, _ = _fit_structure(replay, all_mask, common, per_types, per_values, geometric)
    X = {j: geometric_regressors(replay, j) for j in geometric}
    K = replay.n_folds
    sfold = replay.sample_fold
    after = np.zeros_like(replay.q_meas)
    c_folds = [np.zeros(K) for _ in common]
    p_folds = {j: np.zeros((K, len(per_types[j]))) for j in per_types}
    g_folds = {j: np.zeros(K) for j in geometric}
    for f in range(K):
        train = sfold != f
        fc, fv, fg, r = _fit_structure(replay, train, common, per_types, values, geometric)
        after[~train] = r[~train]
        for i, (_, v) in enumerate(fc):
            c_folds[i][f] = v
        for j in per_types:
            p_folds[j][f] = fv[j]
        for j in geometric:
            g_folds[j][f] = float(np.sqrt(np.mean((X[j] @ np.asarray(fg[j])) ** 2)))
    geo_rms = {j: float(np.sqrt(np.mean((X[j] @ np.asarray(gs[j])) ** 2))) for j in geometric}
    before = replay.residual(replay.simulate([]))
    return FinalModel(
        common=common,
        per={j: (per_types[j], values[j]) for j in per_types if per_types[j]},
        geometric=list(geometric),
        g={j: np.asarray(gs[j]) for j in geometric},
        common_folds=c_folds,
        per_folds={j: p_folds[j] for j in per_types if per_types[j]},
        geometric_rms_m=geo_rms,
        geometric_folds=g_folds,
        heldout_before=before,
        heldout_after=after,
        log=log if log is not None else [],
    )
