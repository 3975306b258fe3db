"""Joint-space replay: measured joint positions (closed-form IKM of the measured poses) against the
integral of the commands, over short horizons so that nothing drifts.

The state of a parallel robot is its pose, so each measured pose gives the joint positions directly:
``q_meas = robot.ikm(base_T_platform)``. The nominal model says the joints moved by the integral of the
commanded velocities (zero-order hold); an extended model runs the commands through
:func:`jointfree.sim_backends.effects.simulate_effects` first. Their difference ``q_meas − q_sim``
would drift over a long run (a 1 % gain error over 10 s of motion is millimetres), so the residual is
taken over *windows* of a few seconds: inside each window an unknown constant joint offset is removed
(the window mean, per actuator). That offset is a nuisance shared by every model, so comparisons
between models are fair.

Windows also carry the held-out structure: they are grouped into ``n_folds`` contiguous time blocks
for cross-validation (see :mod:`jointfree.control.diagnosis.selection`).
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import median_filter
from scipy.spatial.transform import Rotation

from jointfree.control.diagnosis.csv_input import DiagnosisData
from jointfree.control.kinematics.base import AXIS_NAMES, ParallelRobot
from jointfree.errors import DataError, KinematicsError
from jointfree.sim_backends.effects import EffectSpec, simulate_effects

WINDOW_S = 2.0
"""Default replay horizon, s: long enough to see a 3 % gain, short enough that nothing drifts."""

GAP_FACTOR = 5.0
"""A pose gap longer than this many median camera periods ends a window."""

MIN_WINDOW_SAMPLES = 8


@dataclass
class Replay:
    """A recording prepared for replay on one robot.

    Attributes:
        robot: the nominal model.
        source: the data's file, for messages.
        t_pose_s: (k,) times of the kept poses, s (on the command clock).
        q_meas: (k, n) joint positions from the IKM of the measured poses, m or rad.
        components: (k, dof) pose components of the kept poses (geometric candidate), m and rad.
        window: (k,) window index of each kept pose, 0 … n_windows − 1.
        fold: (n_windows,) time-block fold of each window, 0 … n_folds − 1.
        t_sim_s: (m,) simulation time grid (commands and pose times merged), s.
        c_sim: (m, n) commanded velocities held on that grid, m/s or rad/s.
        pose_index: (k,) index of each kept pose in ``t_sim_s``.
        dt_sim_s: internal step of :func:`simulate_effects`, s.
        notes: what was dropped or adjusted, one sentence each.
    """

    robot: ParallelRobot
    source: str
    t_pose_s: np.ndarray
    q_meas: np.ndarray
    components: np.ndarray
    window: np.ndarray
    fold: np.ndarray
    t_sim_s: np.ndarray
    c_sim: np.ndarray
    pose_index: np.ndarray
    dt_sim_s: float
    n_folds: int
    notes: list[str] = field(default_factory=list)

    @property
    def n(self) -> int:
        return int(self.q_meas.shape[1])

    @property
    def n_windows(self) -> int:
        return int(self.fold.size)

    @property
    def sample_fold(self) -> np.ndarray:
        """(k,) fold of each kept pose."""
        return self.fold[self.window]

    def commands_at_poses(self) -> np.ndarray:
        """(k, n) the command holding at each kept pose, m/s or rad/s."""
        return self.c_sim[self.pose_index]

    def simulate(self, specs: Sequence[EffectSpec], cols: Sequence[int] | None = None) -> np.ndarray:
        """Joint displacement (k, len(cols)) at the kept poses predicted from the commands and ``specs``.

        ``cols`` are 0-based actuators; specs are then per column: a spec naming actuator ``a``
        (1-based) applies to column ``cols.index(a − 1)`` only, a common spec to all of them.
        """
        cols = list(range(self.n)) if cols is None else list(cols)
        local: list[EffectSpec] = []
        for s in specs:
            if s.actuator is None:
                local.append(s)
            elif s.actuator - 1 in cols:
                local.append(EffectSpec(s.type, cols.index(s.actuator - 1) + 1, s.value))
        q = simulate_effects(local, self.t_sim_s, self.c_sim[:, cols], dt_s=self.dt_sim_s)
        return q[self.pose_index]

    def residual(self, q_sim: np.ndarray, cols: Sequence[int] | None = None) -> np.ndarray:
        """Windowed residual (k, len(cols)): q_meas − q_sim with each window's mean removed."""
        cols = list(range(self.n)) if cols is None else list(cols)
        return self.demean(self.q_meas[:, cols] - q_sim)

    def demean(self, x: np.ndarray) -> np.ndarray:
        """Remove each window's mean from the rows of ``x`` (k, m)."""
        counts = np.bincount(self.window, minlength=self.n_windows).astype(float)
        out = np.empty_like(x, dtype=float)
        for j in range(x.shape[1]):
            means = np.bincount(self.window, weights=x[:, j], minlength=self.n_windows) / counts
            out[:, j] = x[:, j] - means[self.window]
        return out


def _poses_to_joints(
    data: DiagnosisData, robot: ParallelRobot, notes: list[str]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """IKM of every measured pose; poses the nominal model cannot reach are dropped and named."""
    pose = data.pose.copy()
    free = [a for a in range(6) if a not in robot.pose_axes]
    if free:
        # A robot with fewer than 6 DOF (planar, Schönflies): the components it cannot have are the
        # camera's noise (or a planar file's zeros) — the pose is projected onto the robot's own.
        off = np.abs(pose[:, free]).max(axis=0)
        names = ", ".join(AXIS_NAMES[a] for a in free)
        if np.any(off > 1e-6):
            notes.append(f"{robot.name} has no {names}: measured values up to {off.max():.3g} projected away")
        pose[:, free] = 0.0
    q = np.full((pose.shape[0], robot.n_legs), np.nan)
    # The components are the pose's own (x, y, z, rotation vector) restricted to the robot's axes.
    comps = pose[:, list(robot.pose_axes)].copy()
    R = Rotation.from_rotvec(pose[:, 3:]).as_matrix()
    T = np.eye(4)
    for i in range(pose.shape[0]):
        T[:3, :3] = R[i]
        T[:3, 3] = pose[i, :3]
        # A pose the nominal model cannot reach stays NaN and is dropped below, with its line.
        with contextlib.suppress(KinematicsError):
            q[i] = robot.ikm(T)
    ok = np.all(np.isfinite(q), axis=1)
    if not np.all(ok):
        lines = data.pose_line[~ok]
        notes.append(
            f"dropped {int(np.sum(~ok))} poses the nominal IKM cannot reach (first at line {int(lines[0])})"
        )
    return data.t_pose_s[ok], q[ok], comps[ok], data.pose_line[ok]


def _glitches(t: np.ndarray, q: np.ndarray, qdot_max: np.ndarray) -> np.ndarray:
    """Boolean (k,) poses that jump away from their neighbours (a vision glitch, not motion).

    A 5-sample running median follows motion (on a ramp it equals the sample, at a reversal it is one
    sample's motion away); a glitch sits far from it: more than 10 robust noise scales plus two
    samples' worth of the fastest command.
    """
    if q.shape[0] < 7:
        return np.zeros(q.shape[0], dtype=bool)
    med = median_filter(q, size=(5, 1), mode="nearest")
    d = q - med
    sigma = 1.4826 * np.median(np.abs(d - np.median(d, axis=0)), axis=0)
    dt = float(np.median(np.diff(t)))
    thresh = 10.0 * sigma + 2.0 * qdot_max * dt + 1e-12
    return np.any(np.abs(d) > thresh, axis=1)


def velocity_xcorr(
    t: np.ndarray, q: np.ndarray, t_cmd: np.ndarray, c: np.ndarray, max_s: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """Normalised cross-correlation of commanded and measured joint velocity vs lag, per actuator.

    Both are resampled at the median camera period; the measured velocity is the gradient of
    q (k, n). Returns lags (L,) in s — positive: the motion follows the command — and the
    correlation (L, n) in [−1, 1].
    """
    n = q.shape[1]
    if t.size < 20:
        return np.zeros(1), np.zeros((1, n))
    dt = float(np.median(np.diff(t)))
    grid = np.arange(t[0], t[-1], dt)
    if grid.size < 20:
        return np.zeros(1), np.zeros((1, n))
    v_meas = np.column_stack([np.gradient(np.interp(grid, t, q[:, j]), dt) for j in range(n)])
    idx = np.clip(np.searchsorted(t_cmd, grid, side="right") - 1, 0, t_cmd.size - 1)
    v_cmd = c[idx]
    v_meas -= v_meas.mean(axis=0)
    v_cmd = v_cmd - v_cmd.mean(axis=0)
    n_lag = min(int(max_s / dt), grid.size // 4)
    lags = np.arange(-n_lag, n_lag + 1)
    corr = np.zeros((lags.size, n))
    for i, L in enumerate(lags):
        if L >= 0:
            a, b = v_cmd[: grid.size - L], v_meas[L:]
        else:
            a, b = v_cmd[-L:], v_meas[: grid.size + L]
        denom = np.sqrt(np.sum(a**2, axis=0) * np.sum(b**2, axis=0))
        corr[i] = np.sum(a * b, axis=0) / np.where(denom > 0, denom, 1.0)
    return lags * dt, corr


def _clock_lead(t: np.ndarray, q: np.ndarray, t_cmd: np.ndarray, c: np.ndarray) -> float:
    """Lag (s) of the measured joint motion behind the commands, from the pooled correlation peak.

    Positive: motion follows the command (a delay). Negative: the poses lead the commands, which no
    actuator can do — the two streams are on different clocks.
    """
    lags, corr = velocity_xcorr(t, q, t_cmd, c)
    return float(lags[int(np.argmax(corr.sum(axis=1)))])


def build_replay(
    data: DiagnosisData,
    robot: ParallelRobot,
    *,
    window_s: float = WINDOW_S,
    n_folds: int = 5,
) -> Replay:
    """Prepare ``data`` for replay on ``robot``: IKM, glitches, clocks, windows and folds.

    Raises DataError when the data does not fit the robot or too little of it is usable.
    """
    if data.n_actuators != robot.n_legs:
        raise DataError(
            f"{data.source}: line 1, columns qdot_cmd_1…qdot_cmd_{data.n_actuators}: {data.n_actuators} "
            f"actuators, but robot {robot.name!r} has {robot.n_legs}"
        )
    notes = list(data.notes)
    t, q, comps, lines = _poses_to_joints(data, robot, notes)
    t_cmd, c = data.t_cmd_s, data.qdot_cmd
    if t.size < 2 * MIN_WINDOW_SAMPLES:
        raise DataError(f"{data.source}: only {t.size} poses the robot's IKM can reach, too few to replay")

    # Glitches first: their jumps would spoil the clock check below.
    qdot_max = np.max(np.abs(c), axis=0)
    glitch = _glitches(t, q, qdot_max)
    if np.any(glitch):
        first = ", ".join(str(int(x)) for x in lines[glitch][:5])
        notes.append(
            f"dropped {int(np.sum(glitch))} pose glitches (jumps away from their neighbours; lines {first}"
            + ("…" if np.sum(glitch) > 5 else "")
            + ")"
        )
    t, q, comps, lines = t[~glitch], q[~glitch], comps[~glitch], lines[~glitch]

    # Clocks: poses that lead the commands are a clock offset; shift them onto the command clock.
    lead = _clock_lead(t, q, t_cmd, c)
    dt_pose = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    if lead < -1.5 * dt_pose:
        t = t - lead
        notes.append(
            f"the measured motion leads the commands by {-lead:.3f} s, which no actuator can do: the two "
            f"streams are on different clocks; pose times shifted by +{-lead:.3f} s"
        )

    # Before the first command the state of the actuators is unknown: those poses are not replayed.
    early = t < t_cmd[0]
    if np.any(early):
        notes.append(f"dropped {int(np.sum(early))} poses before the first command (t < {t_cmd[0]:.3f} s)")
    t, q, comps, lines = t[~early], q[~early], comps[~early], lines[~early]

    if t.size < 2 * MIN_WINDOW_SAMPLES:
        raise DataError(f"{data.source}: only {t.size} usable poses, too few to replay")

    # Command gaps: zero-order hold carries on through them, as the format says; say where.
    dc = np.diff(t_cmd)
    if dc.size:
        med_c = float(np.median(dc))
        big = np.flatnonzero(dc > max(GAP_FACTOR * med_c, 0.05))
        if big.size:
            notes.append(
                f"{big.size} gaps in the commands (longest {dc[big].max():.3f} s at t = "
                f"{t_cmd[big[np.argmax(dc[big])]]:.3f} s): the last command was held through them"
            )

    # Excitation: an actuator that never moves, or never reverses, hides some effects; say so.
    for j in range(c.shape[1]):
        s_j = np.sign(c[:, j])
        nz = s_j[s_j != 0]
        if nz.size == 0:
            notes.append(f"actuator {j + 1} is never commanded: nothing about its effects can be learned")
        elif np.all(nz == nz[0]):
            notes.append(f"actuator {j + 1} never reverses: a backlash on it cannot be seen")

    # Windows: cut at pose gaps and every window_s.
    dt_pose = float(np.median(np.diff(t)))
    gap = np.diff(t) > GAP_FACTOR * dt_pose
    if np.any(gap):
        notes.append(
            f"{int(np.sum(gap))} gaps in the measured poses (longest {np.diff(t)[gap].max():.3f} s): "
            "replay windows restart after each"
        )
    window = np.zeros(t.size, dtype=int)
    w = 0
    start = t[0]
    for i in range(1, t.size):
        if gap[i - 1] or t[i] - start >= window_s:
            w += 1
            start = t[i]
        window[i] = w
    counts = np.bincount(window)
    small = counts[window] < MIN_WINDOW_SAMPLES
    if np.any(small):
        notes.append(
            f"dropped {int(np.sum(small))} poses in windows of fewer than {MIN_WINDOW_SAMPLES} samples"
        )
        t, q, comps, window = t[~small], q[~small], comps[~small], window[~small]
        _, window = np.unique(window, return_inverse=True)
    n_windows = int(window.max()) + 1
    k_folds = max(2, min(n_folds, n_windows))
    if n_windows < 2:
        raise DataError(f"{data.source}: the usable poses span less than two replay windows of {window_s} s")
    fold = (np.arange(n_windows) * k_folds) // n_windows

    # Simulation grid: the command times and the pose times, commands held (ZOH) between them.
    t_sim = np.union1d(t_cmd, t)
    owner = np.clip(np.searchsorted(t_cmd, t_sim, side="right") - 1, 0, t_cmd.size - 1)
    c_sim = c[owner]
    c_sim[t_sim < t_cmd[0]] = 0.0
    pose_index = np.searchsorted(t_sim, t)
    med_c = float(np.median(dc)) if dc.size else 0.005
    dt_sim = float(np.clip(med_c, 1e-3, 5e-3))
    return Replay(
        robot=robot,
        source=data.source,
        t_pose_s=t,
        q_meas=q,
        components=comps,
        window=window,
        fold=fold,
        t_sim_s=t_sim,
        c_sim=c_sim,
        pose_index=pose_index,
        dt_sim_s=dt_sim,
        n_folds=k_folds,
        notes=notes,
    )
