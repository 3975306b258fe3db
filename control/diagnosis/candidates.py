"""Candidate extensions of the nominal model and their fits (scipy least squares).

A candidate is a list of effect types acting on a set of actuators: one column (a per-actuator effect)
or all of them with one shared value (a common effect). Its parameters are fitted by
:func:`scipy.optimize.least_squares` on the windowed joint residual of :mod:`.replay`, the effects
simulated by the simulator's own :func:`jointfree.sim_backends.effects.simulate_effects` — one
definition of each effect in the project.

Besides the simulator's vocabulary there is a **geometric** candidate: the nominal IKM is wrong by a
joint error that varies with the pose, ``q_true_i ≈ IKM_i(T) + g_iᵀ x_i(T)`` with regressors x_i of
:func:`geometric_regressors` (distance-leg robots: the first-order effect of moving leg i's two joint
centres; other kinds: linear in the pose components), fitted in closed form by linear least squares
(variable projection when combined with effects). It is what a
wrong joint centre or leg offset looks like to the replay; it is reported, not written to a simulator
effects file (geometry is the calibration's job: ``jointfree calibrate``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import uniform_filter1d
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from jointfree.control.diagnosis.replay import Replay
from jointfree.sim_backends.effects import EffectSpec

EFFECT_CANDIDATES = ("delay", "lag", "gain", "deadband", "saturation", "backlash")
GEOMETRIC = "geometric"

UNITS = {
    "delay": "s",
    "lag": "s",
    "gain": "1",
    "deadband": "m/s",
    "saturation": "m/s",
    "backlash": "m",
    GEOMETRIC: "m",
}


@dataclass(frozen=True)
class Scale:
    """How one effect's value maps to the solver's variable x (value = offset + unit·x) and its bounds."""

    offset: float
    unit: float
    lo: float
    hi: float
    grid: tuple[float, ...]  # starting points tried before the local solve, in values


def scale_for(etype: str, replay: Replay, cols: Sequence[int]) -> Scale:
    """Solver scaling, bounds and start grid of ``etype`` on the actuators ``cols``, from the data."""
    c = replay.c_sim[:, list(cols)]
    cmax = float(np.max(np.abs(c))) or 1.0
    qspan = float(np.max(np.ptp(replay.q_meas[:, list(cols)], axis=0))) or 1.0
    if etype in ("delay", "lag"):
        return Scale(0.0, 0.01, 0.0, 0.3, (0.005, 0.02, 0.05, 0.1, 0.2))
    if etype == "gain":
        return Scale(1.0, 0.01, 0.5, 1.5, (0.9, 0.97, 1.03, 1.1))
    if etype == "deadband":
        return Scale(0.0, 0.01 * cmax, 0.0, 0.8 * cmax, tuple(f * cmax for f in (0.01, 0.04, 0.1, 0.25)))
    if etype == "saturation":
        return Scale(0.0, 0.01 * cmax, 0.05 * cmax, cmax, tuple(f * cmax for f in (0.3, 0.6, 0.85, 0.99)))
    if etype == "backlash":
        return Scale(0.0, 0.01 * qspan, 0.0, 0.3 * qspan, tuple(f * qspan for f in (0.005, 0.02, 0.06, 0.15)))
    raise ValueError(f"no scaling for effect type {etype!r}")


def geometric_regressors(replay: Replay, j: int, smooth_s: float = 0.25) -> np.ndarray:
    """Regressors (k, p) of actuator ``j``'s geometric error, window-demeaned.

    - Distance-leg robots (hexapod, cable robots): the first-order change of the leg length
      q_j = |R·B_j + t − A_j| when its joint centres move, ∂q_j/∂A_j = −u_j and ∂q_j/∂B_j = Rᵀu_j
      (u_j the unit leg vector, fixed frame): 6 parameters per leg, exact in the pose to first
      order in the error (a constant leg-length offset is the window offset already).
    - Other kinds: a joint error linear in the pose components (dof parameters).

    Built from poses smoothed over ``smooth_s``: the measured pose carries the camera noise that is
    also in q_meas = IKM(pose), and regressing on the raw pose would "explain" that noise (errors in
    variables) so that the geometric candidate won on clean data.
    """
    dt = float(np.median(np.diff(replay.t_pose_s)))
    size = max(1, round(smooth_s / dt) | 1)
    comps = uniform_filter1d(replay.components, size=size, axis=0, mode="nearest")
    robot = replay.robot
    A = getattr(robot, "base_joints_m", None)
    B = getattr(robot, "platform_joints_m", None)
    if A is None or B is None:
        return replay.demean(comps - comps.mean(axis=0))
    full = np.zeros((comps.shape[0], 6))
    full[:, list(robot.pose_axes)] = comps
    R = Rotation.from_rotvec(full[:, 3:]).as_matrix()  # (k, 3, 3)
    L = np.einsum("kab,b->ka", R, B[j]) + full[:, :3] - A[j]
    u = L / np.linalg.norm(L, axis=1, keepdims=True)
    u_platform = np.einsum("kba,kb->ka", R, u)  # Rᵀu
    X = np.hstack([-u, u_platform])
    keep = np.ptp(X, axis=0) > 1e-9  # a planar robot's z columns are constant: no information
    return replay.demean(X[:, keep] - X[:, keep].mean(axis=0))


def specs_for(
    types: Sequence[str], values: Sequence[float] | np.ndarray, actuator: int | None = None
) -> list[EffectSpec]:
    """EffectSpecs of ``types`` with ``values`` on one 1-based ``actuator`` or all (None)."""
    return [EffectSpec(t, actuator, float(v)) for t, v in zip(types, values)]


@dataclass
class Fit:
    """A fitted candidate on the columns ``cols``: values per type, the geometric slopes, the SSE."""

    cols: tuple[int, ...]
    types: tuple[str, ...]
    values: np.ndarray
    geometric: bool
    g: np.ndarray | None  # (dof, len(cols)) slopes of the geometric correction, or None
    sse: float
    nfev: int


class CandidateModel:
    """Residual of a candidate on the columns ``cols``, given effects already fixed elsewhere.

    ``fixed`` are specs (1-based actuators, or None for all) held at their values while this
    candidate's parameters are fitted: e.g. per-actuator effects when a common one is tried.
    """

    def __init__(
        self,
        replay: Replay,
        cols: Sequence[int],
        types: Sequence[str],
        *,
        geometric: bool = False,
        fixed: Sequence[EffectSpec] = (),
    ) -> None:
        self.replay = replay
        self.cols = tuple(int(c) for c in cols)
        self.types = tuple(types)
        self.geometric = geometric
        self.fixed = list(fixed)
        self.scales = [scale_for(t, replay, self.cols) for t in self.types]
        if geometric:
            if len(self.cols) != 1:
                raise ValueError("a geometric correction is per actuator: give one column")
            self.X = geometric_regressors(replay, self.cols[0])
        self._cache: dict[tuple[float, ...], np.ndarray] = {}

    # -- value ↔ solver variable ------------------------------------------------------------------
    def to_x(self, values: Sequence[float]) -> np.ndarray:
        return np.array([(v - s.offset) / s.unit for v, s in zip(values, self.scales)])

    def to_values(self, x: np.ndarray) -> np.ndarray:
        return np.array([s.offset + s.unit * xi for xi, s in zip(x, self.scales)])

    def specs(self, values: Sequence[float] | np.ndarray) -> list[EffectSpec]:
        """All specs this candidate simulates (fixed ones first), actuators 1-based on the full robot."""
        mine: list[EffectSpec] = []
        if len(self.cols) == 1:
            mine = specs_for(self.types, values, self.cols[0] + 1)
        else:
            mine = specs_for(self.types, values, None)
        return [*self.fixed, *mine]

    # -- residuals --------------------------------------------------------------------------------
    def raw_residual(self, values: Sequence[float] | np.ndarray) -> np.ndarray:
        """Windowed residual (k, len(cols)) of the effects alone (no geometric correction)."""
        key = tuple(float(v) for v in values)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        q = self.replay.simulate(self.specs(values), self.cols)
        r = self.replay.residual(q, self.cols)
        if len(self._cache) > 256:
            self._cache.clear()
        self._cache[key] = r
        return r

    def geometric_slopes(self, r: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Slopes g (dof, len(cols)) minimising |r + X g| over the samples in ``mask``."""
        g, *_ = np.linalg.lstsq(self.X[mask], -r[mask], rcond=None)
        return np.asarray(g)

    def residual(
        self, values: Sequence[float] | np.ndarray, mask: np.ndarray, g: np.ndarray | None = None
    ) -> np.ndarray:
        """Residual (k, len(cols)) with the geometric correction fitted on ``mask`` (or the given g)."""
        r = self.raw_residual(values)
        if self.geometric:
            if g is None:
                g = self.geometric_slopes(r, mask)
            r = r + self.X @ g
        return r

    # -- fitting ----------------------------------------------------------------------------------
    def fit(self, mask: np.ndarray, start: Sequence[float | None] | None = None) -> Fit:
        """Least-squares fit on the samples in ``mask`` (see :meth:`fit_or_skip`)."""
        fit = self.fit_or_skip(mask, start)
        assert fit is not None  # no give-up threshold, so always a fit
        return fit

    def fit_or_skip(
        self,
        mask: np.ndarray,
        start: Sequence[float | None] | None = None,
        *,
        give_up_above: float | None = None,
    ) -> Fit | None:
        """Least-squares fit on the samples in ``mask`` (bool (k,)).

        ``start`` gives a starting value per type; a None (or no ``start``) is found by a coarse grid
        first, since delay and backlash objectives have local minima far from the answer. With
        ``give_up_above``, a grid whose best squared error is not below it returns None without the
        local solve (a screening shortcut: such a candidate cannot win).
        """
        nfev = 0
        if not self.types:
            r = self.raw_residual([])
            g = self.geometric_slopes(r, mask) if self.geometric else None
            rr = self.residual([], mask, g)
            return Fit(self.cols, self.types, np.zeros(0), self.geometric, g, float(np.sum(rr[mask] ** 2)), 0)
        given: list[float | None] = list(start) if start is not None else [None] * len(self.types)
        if any(v is None for v in given):
            filled, n_grid, grid_sse = self._grid_start(mask, given)
            given = list(filled)
            nfev += n_grid
            if give_up_above is not None and grid_sse >= give_up_above:
                return None
        lo = np.array([(s.lo - s.offset) / s.unit for s in self.scales])
        hi = np.array([(s.hi - s.offset) / s.unit for s in self.scales])
        x0 = np.clip(
            self.to_x([float(v) for v in given if v is not None]),
            lo + 1e-6 * (hi - lo),
            hi - 1e-6 * (hi - lo),
        )

        def fun(x: np.ndarray) -> np.ndarray:
            return self.residual(self.to_values(x), mask)[mask].ravel()

        sol = least_squares(fun, x0, bounds=(lo, hi), diff_step=1e-3, xtol=1e-4, ftol=1e-6)
        values = self.to_values(sol.x)
        r = self.raw_residual(values)
        g = self.geometric_slopes(r, mask) if self.geometric else None
        rr = self.residual(values, mask, g)
        return Fit(
            self.cols,
            self.types,
            values,
            self.geometric,
            g,
            float(np.sum(rr[mask] ** 2)),
            nfev + int(sol.nfev),
        )

    def _grid_start(self, mask: np.ndarray, given: list[float | None]) -> tuple[list[float], int, float]:
        """Fill the None entries of ``given`` from each type's grid, one type at a time.

        Returns the start, the number of evaluations and the squared error at the start.
        """
        best = [s.grid[0] if v is None else float(v) for v, s in zip(given, self.scales)]
        n = 0
        best_sse = np.inf
        for i, s in enumerate(self.scales):
            if given[i] is not None:
                continue
            scores = []
            for v in s.grid:
                trial = list(best)
                trial[i] = v
                scores.append(float(np.sum(self.residual(trial, mask)[mask] ** 2)))
                n += 1
            best[i] = s.grid[int(np.argmin(scores))]
            best_sse = min(scores)
        return best, n, best_sse
