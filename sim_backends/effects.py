"""Actuator imperfections between the commanded joint velocity and the joint's real motion.

Six effects, each per actuator (``actuator`` 1-based) or common to all (``actuator = None``), applied in
this fixed order to the commanded joint velocity c (SI: m/s or rad/s):

==============  ==========  ===================================================================
type            value       meaning
==============  ==========  ===================================================================
``delay``       d (s)       v(t) = c(t − d)
``lag``         τ (s)       τ·dv/dt + v = c
``gain``        k (1)       v = k·c
``deadband``    v0 (m/s)    v = sign(c)·max(|c| − v0, 0)  (Coulomb friction in a velocity drive)
``saturation``  s (m/s)     v = clip(c, −s, s)
``backlash``    b (m, rad)  the joint follows the motor (∫v) with a total play b, moving only while
                            |motor − joint| > b/2
==============  ==========  ===================================================================

Several specs of one type on one actuator compose as the same effect applied twice: delays add, gains
multiply, deadbands add, the smallest saturation wins, backlash plays add (the play operator's
semigroup property), and lags cascade (two first-order filters in series).

Discrete semantics (shared by the stepwise :class:`ActuatorEffects` and the batch
:func:`simulate_effects`, so they agree to rounding): time advances in steps of ``dt``; the command
holds constant over a step (zero-order hold) and every velocity stage outputs the *average* velocity
over the step, so the displacement at step boundaries is exact for delay (also a fractional number of
steps), lag (exact ZOH discretisation), gain and — since the motor position is piecewise linear —
backlash. Only deadband/saturation after a lag act on the step average (an O(dt) approximation).
Motor and joint start together at 0 with the play centred, so the first motion in either direction
loses b/2 before the joint engages, and each later reversal loses b.

TOML form (``configs/effects/*.toml``)::

    [[effect]]
    type = "backlash"
    actuator = 4        # 1-based; omit for all actuators
    value = 0.0008      # m (prismatic) or rad
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jointfree.config import load_toml
from jointfree.errors import ConfigError
from jointfree.numba_kernels import as_f64, lazy_njit

EFFECT_TYPES: tuple[str, ...] = ("delay", "lag", "gain", "deadband", "saturation", "backlash")
"""The effect types, in the order they are applied."""

DEFAULT_DT_S = 1e-3
"""Step of the batch simulation when none is given: the plant's 1 kHz."""

# Per type: (lowest allowed value, whether the bound is exclusive, unit for messages).
_BOUNDS: dict[str, tuple[float | None, bool, str]] = {
    "delay": (0.0, False, "s"),
    "lag": (0.0, False, "s"),
    "gain": (None, False, ""),
    "deadband": (0.0, False, "m/s or rad/s"),
    "saturation": (0.0, True, "m/s or rad/s"),
    "backlash": (0.0, False, "m or rad"),
}


@dataclass(frozen=True)
class EffectSpec:
    """One effect: its ``type`` (see :data:`EFFECT_TYPES`), the 1-based ``actuator`` (None = all) and ``value``."""

    type: str
    actuator: int | None
    value: float

    def __post_init__(self) -> None:
        where = f"effect {self.type!r}" + (f" on actuator {self.actuator}" if self.actuator else "")
        if self.type not in EFFECT_TYPES:
            raise ConfigError(
                "effects", "type", f"unknown effect {self.type!r} (known: {', '.join(EFFECT_TYPES)})"
            )
        if self.actuator is not None and (
            isinstance(self.actuator, bool) or not isinstance(self.actuator, int) or self.actuator < 1
        ):
            raise ConfigError(
                "effects", "actuator", f"{where}: actuator must be an integer >= 1 (1-based) or None"
            )
        v = self.value
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError("effects", "value", f"{where}: value must be a finite number, got {v!r}")
        low, exclusive, unit = _BOUNDS[self.type]
        if low is not None and (v <= low if exclusive else v < low):
            raise ConfigError(
                "effects",
                "value",
                f"{where}: value must be {'>' if exclusive else '>='} {low} {unit}, got {v}",
            )
        object.__setattr__(self, "value", float(v))


# -- files -------------------------------------------------------------------------------------------


def load_effects(path: str | Path) -> list[EffectSpec]:
    """Read ``[[effect]]`` tables from a TOML file. Any problem raises ConfigError naming file and key."""
    root = load_toml(path)
    specs: list[EffectSpec] = []
    for sec in root.sections("effect"):
        etype = sec.string("type", choices=EFFECT_TYPES)
        actuator: int | None = sec.integer("actuator", min_value=1) if sec.has("actuator") else None
        low, exclusive, _unit = _BOUNDS[etype]
        if low is not None and exclusive:
            value = sec.number("value", positive=True)
        else:
            value = sec.number("value", min_value=low)
        sec.finish()
        specs.append(EffectSpec(etype, actuator, value))
    root.finish()
    return specs


def write_effects(path: str | Path, specs: Iterable[EffectSpec]) -> None:
    """Write specs as ``[[effect]]`` tables that :func:`load_effects` reads back identically."""
    lines = ["# Actuator effects (jointfree.sim_backends.effects). Order of application is fixed:", ""]
    lines[0] += " " + ", ".join(EFFECT_TYPES)
    for s in specs:
        lines.append("[[effect]]")
        lines.append(f'type = "{s.type}"')
        if s.actuator is not None:
            lines.append(f"actuator = {s.actuator}")
        lines.append(f"value = {float(s.value)!r}")
        lines.append("")
    Path(path).write_text("\n".join(lines), encoding="utf-8")


# -- per-actuator parameters ------------------------------------------------------------------------


@dataclass(frozen=True)
class EffectParams:
    """Specs collapsed into per-actuator parameters, each shape (n,); ``lag_s`` is (n_lag_stages, n)."""

    delay_s: np.ndarray
    lag_s: np.ndarray
    gain: np.ndarray
    deadband: np.ndarray
    saturation: np.ndarray
    backlash: np.ndarray

    @classmethod
    def from_specs(cls, specs: Sequence[EffectSpec], n_actuators: int) -> EffectParams:
        if n_actuators < 1:
            raise ConfigError("effects", "", f"need at least one actuator, got {n_actuators}")
        delay = np.zeros(n_actuators)
        gain = np.ones(n_actuators)
        deadband = np.zeros(n_actuators)
        saturation = np.full(n_actuators, np.inf)
        backlash = np.zeros(n_actuators)
        lags: list[list[float]] = [[] for _ in range(n_actuators)]
        for i, s in enumerate(specs):
            if s.actuator is not None and s.actuator > n_actuators:
                raise ConfigError(
                    "effects",
                    f"effect[{i}].actuator",
                    f"actuator {s.actuator} does not exist: the robot has {n_actuators} (1-based)",
                )
            idx = list(range(n_actuators)) if s.actuator is None else [s.actuator - 1]
            for j in idx:
                if s.type == "delay":
                    delay[j] += s.value
                elif s.type == "lag":
                    if s.value > 0:
                        lags[j].append(s.value)
                elif s.type == "gain":
                    gain[j] *= s.value
                elif s.type == "deadband":
                    deadband[j] += s.value
                elif s.type == "saturation":
                    saturation[j] = min(saturation[j], s.value)
                else:
                    backlash[j] += s.value
        n_stages = max((len(x) for x in lags), default=0)
        lag = np.zeros((n_stages, n_actuators))
        for j, taus in enumerate(lags):
            lag[: len(taus), j] = taus
        return cls(delay, lag, gain, deadband, saturation, backlash)


def _lag_coefficients(tau_s: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation of τ·ẋ + x = u over dt: x⁺ = a·x + (1−a)·u; step mean = β·x + (1−β)·u.

    τ = 0 (no lag) gives a = β = 0: the output is the input.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.where(tau_s > 0, np.exp(-dt_s / np.where(tau_s > 0, tau_s, 1.0)), 0.0)
        beta = np.where(tau_s > 0, tau_s / dt_s * (1.0 - a), 0.0)
    return a, beta


def _deadband(c: np.ndarray, v0: np.ndarray) -> np.ndarray:
    return np.sign(c) * np.maximum(np.abs(c) - v0, 0.0)


def _run_steps(
    c: np.ndarray,
    k: int,
    dt: float,
    hist: np.ndarray,
    head: int,
    delay_m: np.ndarray,
    delay_f: np.ndarray,
    has_delay: bool,
    lag_a: np.ndarray,
    lag_beta: np.ndarray,
    lag_x: np.ndarray,
    gain: np.ndarray,
    deadband: np.ndarray,
    saturation: np.ndarray,
    has_pointwise: bool,
    half_play: np.ndarray,
    has_backlash: bool,
    motor: np.ndarray,
    joint: np.ndarray,
    q: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    qdot_out: np.ndarray,
) -> int:
    """k steps of :meth:`ActuatorEffects.step` and of the fast loop plant's hard stops, compiled (numba,
    :func:`_steps_kernel`): the same scalar operations in the same order as the numpy step, so the
    results are bit-identical (hil_tests check it), without numpy's per-call overhead on 6-vectors
    (~0.1 ms per 33-step frame).

    Args (n actuators, k steps, L the delay ring's length, S lag stages; float64 unless said):
        c: (k, n) commands, one per step, or (1, n) held over the k steps, m/s or rad/s.
        k: the number of steps. dt: the step, s.
        hist: (L, n) the delay ring, updated; head: its newest row. delay_m: (n,) int64 whole steps,
            delay_f: (n,) the fraction. lag_a, lag_beta, lag_x: (S, n) lag coefficients and states
            (updated). gain, deadband, saturation: (n,). half_play: (n,) b/2, m or rad.
        motor, joint: (n,) motor and joint displacements, updated.
        q: (n,) joint positions, integrated by v·dt (updated); lo, hi: (n,) its hard stops (±inf:
            none): a joint past one is clipped to it and held there (:meth:`ActuatorEffects.hold_joint`,
            displacements counted from q − joint at the start).
        qdot_out: (k, n) written with each step's mean joint velocity (what ``step`` returns).

    Returns:
        the delay ring's new head.
    """
    n = c.shape[1]
    held = c.shape[0] == 1
    L = hist.shape[0]
    n_stages = lag_a.shape[0]
    origin = np.empty(n)  # the joints' displacements count from here (hold_joint)
    for j in range(n):  # by elements: an array expression costs numba compile time
        origin[j] = q[j] - joint[j]
    v = np.empty(n)
    for i in range(k):
        ic = 0 if held else i
        if has_delay:
            head = (head + 1) % L
            for j in range(n):
                hist[head, j] = c[ic, j]
            for j in range(n):
                f = delay_f[j]
                vj = (1.0 - f) * hist[(head - delay_m[j]) % L, j]
                v[j] = vj + f * hist[(head - delay_m[j] - 1) % L, j]
        else:
            for j in range(n):
                v[j] = c[ic, j]
        for st in range(n_stages):
            for j in range(n):
                x = lag_x[st, j]
                out = lag_beta[st, j] * x + (1.0 - lag_beta[st, j]) * v[j]
                lag_x[st, j] = lag_a[st, j] * x + (1.0 - lag_a[st, j]) * v[j]
                v[j] = out
        if has_pointwise:
            for j in range(n):
                g = gain[j] * v[j]
                sgn = 1.0 if g > 0.0 else (-1.0 if g < 0.0 else 0.0)
                db = sgn * max(abs(g) - deadband[j], 0.0)
                v[j] = min(max(db, -saturation[j]), saturation[j])
        stopped = False
        for j in range(n):
            m = motor[j] + v[j] * dt
            motor[j] = m
            y = min(max(joint[j], m - half_play[j]), m + half_play[j]) if has_backlash else m  # the play
            qd = (y - joint[j]) / dt
            joint[j] = y
            qdot_out[i, j] = qd
            qj = q[j] + qd * dt
            if qj < lo[j] or qj > hi[j]:
                stopped = True
            q[j] = qj
        if stopped:  # the hard stops hold their joints, and the motors within the play
            for j in range(n):
                if q[j] < lo[j] or q[j] > hi[j]:
                    qj = min(max(q[j], lo[j]), hi[j])
                    q[j] = qj
                    y = qj - origin[j]
                    joint[j] = y
                    motor[j] = min(max(motor[j], y - half_play[j]), y + half_play[j])
    return head


#: :func:`_run_steps` compiled on first use (:func:`jointfree.numba_kernels.lazy_njit`)
_steps_kernel = lazy_njit(_run_steps)


# -- stepwise (the plant) -----------------------------------------------------------------------------


class ActuatorEffects:
    """Stepwise effects for a fixed-step plant.

    ``step(cmd)`` takes the commanded joint velocities (n,) held over the next ``dt_s`` and returns the
    joint's mean velocity over that step (n,), i.e. joint displacement increment / dt — the plant adds
    ``v·dt`` to the joint positions and the result is exact (see the module docstring).
    """

    def __init__(self, specs: Sequence[EffectSpec], n_actuators: int, dt_s: float = DEFAULT_DT_S) -> None:
        if not (dt_s > 0 and math.isfinite(dt_s)):
            raise ConfigError("effects", "dt", f"step must be a positive number of seconds, got {dt_s}")
        self.specs = list(specs)
        self.n = n_actuators
        self.dt_s = float(dt_s)
        self.params = p = EffectParams.from_specs(self.specs, n_actuators)
        steps = p.delay_s / self.dt_s
        self._delay_m = np.floor(steps + 1e-9).astype(int)
        self._delay_f = np.clip(steps - self._delay_m, 0.0, 1.0)
        self._delay_f[self._delay_f < 1e-9] = 0.0
        self._hist_len = int(self._delay_m.max()) + 2
        self._hist = np.zeros((self._hist_len, n_actuators))  # ring buffer of commands, newest at _head
        self._head = 0
        self._lag_a, self._lag_beta = _lag_coefficients(p.lag_s, self.dt_s)
        self._lag_x = np.zeros_like(p.lag_s)
        self._cols = np.arange(n_actuators)
        self._has_delay = bool(np.any(p.delay_s > 0))
        self._has_pointwise = bool(
            np.any(p.gain != 1.0) or np.any(p.deadband > 0) or np.any(np.isfinite(p.saturation))
        )
        self._has_backlash = bool(np.any(p.backlash > 0))
        self._half_play = np.ascontiguousarray(0.5 * p.backlash, dtype=float)
        self._lag_x = np.ascontiguousarray(self._lag_x, dtype=float)
        self._scratch = np.empty((0, n_actuators))
        self._delay_m = np.ascontiguousarray(self._delay_m, dtype=np.int64)
        self._lag_a = np.ascontiguousarray(self._lag_a, dtype=float)
        self._lag_beta = np.ascontiguousarray(self._lag_beta, dtype=float)
        self.motor_m = np.zeros(n_actuators)
        """Motor-side position (∫ of the velocity entering backlash), m or rad, from 0."""
        self.joint_m = np.zeros(n_actuators)
        """Joint-side position (after backlash), m or rad, from 0."""

    def reset(self) -> None:
        """Back to rest: no command history, filters at 0, play centred."""
        self._hist[:] = 0.0
        self._lag_x[:] = 0.0
        self.motor_m[:] = 0.0
        self.joint_m[:] = 0.0

    def hold_joint(self, mask: np.ndarray, joint_m: np.ndarray) -> None:
        """A hard stop holds the joints where ``mask`` (n,) is True at displacements ``joint_m`` (n,).

        The motor is geared to the joint through the play, so it cannot get further than b/2 from the
        blocked joint either; its position is clipped accordingly (the velocity stages keep their state,
        as a real velocity loop keeps demanding while the motor stalls).
        """
        m = np.asarray(mask, dtype=bool).reshape(self.n)
        j = np.asarray(joint_m, dtype=float).reshape(self.n)
        half = 0.5 * self.params.backlash
        self.joint_m = np.where(m, j, self.joint_m)
        self.motor_m = np.where(m, np.clip(self.motor_m, j - half, j + half), self.motor_m)

    def step(self, qdot_cmd: np.ndarray) -> np.ndarray:
        """Advance by dt with the commanded joint velocities (n,) → mean joint velocity over the step (n,)."""
        c = np.asarray(qdot_cmd, dtype=float).reshape(self.n)
        p = self.params
        if self._has_delay:
            # delay: mean over the step of the delayed ZOH command, (1−f)·c[i−m] + f·c[i−m−1]
            self._head = (self._head + 1) % self._hist_len
            self._hist[self._head] = c
            cols = self._cols
            v = (1.0 - self._delay_f) * self._hist[(self._head - self._delay_m) % self._hist_len, cols]
            v = v + self._delay_f * self._hist[(self._head - self._delay_m - 1) % self._hist_len, cols]
        else:
            v = c
        for k in range(p.lag_s.shape[0]):
            x = self._lag_x[k]
            out = self._lag_beta[k] * x + (1.0 - self._lag_beta[k]) * v
            self._lag_x[k] = self._lag_a[k] * x + (1.0 - self._lag_a[k]) * v
            v = out
        if self._has_pointwise:
            v = np.clip(_deadband(p.gain * v, p.deadband), -p.saturation, p.saturation)
        self.motor_m = self.motor_m + v * self.dt_s
        if not self._has_backlash:
            qdot = (self.motor_m - self.joint_m) / self.dt_s  # = v, but keeps joint_m exactly ∫ like motor_m
            self.joint_m = self.motor_m.copy()
            return qdot
        half = 0.5 * p.backlash
        new_joint = np.clip(self.joint_m, self.motor_m - half, self.motor_m + half)
        qdot = (new_joint - self.joint_m) / self.dt_s
        self.joint_m = new_joint
        return qdot

    def snapshot(self) -> tuple[np.ndarray, ...]:
        """The whole internal state (copies), for :meth:`restore`."""
        return (
            self._hist.copy(),
            np.array(self._head),
            self._lag_x.copy(),
            self.motor_m.copy(),
            self.joint_m.copy(),
        )

    def restore(self, state: tuple[np.ndarray, ...]) -> None:
        """Back to a state taken by :meth:`snapshot`."""
        hist, head, lag_x, motor, joint = state
        self._hist, self._head, self._lag_x = hist.copy(), int(head), lag_x.copy()
        self.motor_m, self.joint_m = motor.copy(), joint.copy()

    def step_many(self, qdot_cmd: np.ndarray, k: int) -> np.ndarray:
        """``k`` steps with commands (n,) held or (k, n) one per step → mean joint velocity of each step (k, n).

        Bit-identical to ``k`` calls of :meth:`step` (the same operations, compiled: :func:`_run_steps`);
        non-finite commands take the :meth:`step` calls themselves.
        """
        c = np.asarray(qdot_cmd, dtype=float)
        c = c.reshape(1, self.n) if c.ndim == 1 else c.reshape(k, self.n)
        if not _finite(c):
            return np.array([self.step(ci) for ci in np.broadcast_to(c, (k, self.n))]).reshape(k, self.n)
        inf = np.full(self.n, np.inf)
        qdot = np.empty((k, self.n))
        self._run(c, k, np.zeros(self.n), -inf, inf, qdot)
        return qdot

    def advance_with_stops(
        self, qdot_cmd: np.ndarray, k: int, q: np.ndarray, lo: np.ndarray, hi: np.ndarray
    ) -> np.ndarray | None:
        """``k`` steps with the command (n,) held, integrating joint positions ``q`` (n,) with hard stops
        at ``lo``, ``hi`` (n,) → the new joint positions (n,), m or rad.

        The fast loop plant's stepwise loop (``KinematicPlant.advance``: q += step()·dt; a joint past
        a stop is clipped to it and held there by :meth:`hold_joint`, its displacement counted from
        q − joint at the start) in one compiled call, bit-identical to it. None, with nothing changed,
        for non-finite commands: that loop is the one to run them.
        """
        c = np.asarray(qdot_cmd, dtype=float).reshape(1, self.n)
        if not _finite(c):
            return None
        q_new = np.array(q, dtype=float)
        self._run(c, k, q_new, lo, hi, self._qdot_scratch(k))
        return q_new

    def _qdot_scratch(self, k: int) -> np.ndarray:
        """A (k, n) array for the per-step velocities nobody reads (advance_with_stops), kept."""
        if self._scratch.shape[0] < k:
            self._scratch = np.empty((k, self.n))
        return self._scratch[:k]

    def _run(
        self, c: np.ndarray, k: int, q: np.ndarray, lo: np.ndarray, hi: np.ndarray, qdot: np.ndarray
    ) -> None:
        """The compiled steps (:func:`_run_steps`) on commands (k, n) or (1, n) held, from joints q
        (n,) (changed in place) with stops lo, hi (n,), per-step velocities into qdot (k, n). The
        motor and joint displacements become new arrays (as :meth:`step` makes them)."""
        motor, joint = self.motor_m.astype(float), self.joint_m.astype(float)
        p = self.params
        # as_f64: C-contiguous writable float64, the kernel's one compiled variant (a read-only
        # command or stop array would otherwise compile a second one, seconds, mid-run)
        self._head = _steps_kernel()(
            as_f64(c),
            k,
            self.dt_s,
            self._hist,
            self._head,
            self._delay_m,
            self._delay_f,
            self._has_delay,
            self._lag_a,
            self._lag_beta,
            self._lag_x,
            as_f64(p.gain),
            as_f64(p.deadband),
            as_f64(p.saturation),
            self._has_pointwise,
            self._half_play,
            self._has_backlash,
            motor,
            joint,
            q,
            as_f64(lo),
            as_f64(hi),
            qdot,
        )
        self.motor_m, self.joint_m = motor, joint


def _finite(c: np.ndarray) -> bool:
    """True when every command is finite — one dot product: NaN and inf reach it (and a sum of squares
    that overflows from finite values only sends the caller to its stepwise fallback)."""
    flat = c.reshape(-1)
    return math.isfinite(float(np.dot(flat, flat)))


# -- batch (diagnosis, tests) -------------------------------------------------------------------------


def _play_operator(x: np.ndarray, b: float) -> np.ndarray:
    """Backlash (play operator) of a sampled piecewise-linear motor position x (N,) with total play b.

    y starts at x[0]; on each monotone run y = max(y_start, x − b/2) (rising) or min(y_start, x + b/2)
    (falling), exact at the samples. The Python loop runs once per reversal, the rest is vectorised.
    """
    y = np.empty_like(x)
    if x.size == 0:
        return y
    half = 0.5 * b
    dx = np.diff(x)
    sgn = np.sign(dx)
    # Carry the last nonzero direction through flat samples, so a pause is not a reversal.
    nz = np.flatnonzero(sgn)
    if nz.size == 0:
        y[:] = x[0]
        return y
    idx = np.maximum.accumulate(np.where(sgn != 0, np.arange(sgn.size), -1))
    direction = np.where(idx >= 0, sgn[np.maximum(idx, 0)], sgn[nz[0]])
    # Segment boundaries: sample indices where the direction changes.
    change = np.flatnonzero(direction[1:] != direction[:-1]) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [direction.size]])
    y[0] = x[0]
    y_start = x[0]
    for s, e in zip(starts, ends):
        seg = x[s + 1 : e + 1]
        if direction[s] > 0:
            y[s + 1 : e + 1] = np.maximum(y_start, seg - half)
        else:
            y[s + 1 : e + 1] = np.minimum(y_start, seg + half)
        y_start = y[e]
    return y


def simulate_effects(
    specs: Sequence[EffectSpec],
    t_s: np.ndarray,
    qdot_cmd: np.ndarray,
    *,
    dt_s: float | None = None,
) -> np.ndarray:
    """Joint displacement from 0 at the sample times, (k, n), for ZOH commanded velocities (k, n).

    ``qdot_cmd[i]`` holds over [t_s[i], t_s[i+1]). The effects run on a uniform internal grid of step
    ``dt_s`` (default :data:`DEFAULT_DT_S`, the plant's step) starting at ``t_s[0]`` — exactly the
    stepwise :class:`ActuatorEffects`. When every sample time lies on that grid (lock-step runs: a
    20 ms cycle on a 1 ms plant) the result is exactly the stepwise one at the samples. Otherwise
    (wall-clock data) each internal step gets the mean of the ZOH command over it and the joint position
    is interpolated back to ``t_s``; the error is local, at most |Δc|·dt/4 per command change.

    Args:
        specs: the effects.
        t_s: (k,) strictly increasing sample times, s.
        qdot_cmd: (k, n) commanded joint velocities, m/s or rad/s.
        dt_s: internal step, s.

    Returns:
        q: (k, n) joint displacement, m or rad, q[0] = 0.
    """
    t = np.asarray(t_s, dtype=float).reshape(-1)
    c_in = np.asarray(qdot_cmd, dtype=float)
    if c_in.ndim == 1:
        c_in = c_in[:, None]
    if c_in.ndim != 2 or c_in.shape[0] != t.size:
        raise ValueError(f"qdot_cmd must be (k, n) with k = len(t_s) = {t.size}, got shape {c_in.shape}")
    k, n = c_in.shape
    if k == 0:
        return np.zeros((0, n))
    if not np.all(np.isfinite(t)) or not np.all(np.isfinite(c_in)):
        raise ValueError("t_s and qdot_cmd must be finite")
    if k > 1 and np.any(np.diff(t) <= 0):
        raise ValueError("t_s must be strictly increasing")
    dt = DEFAULT_DT_S if dt_s is None else float(dt_s)
    if not dt > 0:
        raise ValueError(f"dt_s must be positive, got {dt}")
    if k == 1:
        return np.zeros((1, n))
    p = EffectParams.from_specs(specs, n)

    span = t[-1] - t[0]
    n_steps = max(1, math.ceil(span / dt - 1e-6))
    grid = t[0] + dt * np.arange(n_steps + 1)  # step boundaries
    pos = (t - t[0]) / dt
    sample_idx = np.rint(pos).astype(int)
    on_grid = bool(np.all(np.abs(pos - sample_idx) < 1e-6)) and sample_idx[-1] == n_steps
    if on_grid:
        # Every sample falls on the grid (a lock-step run): the ZOH command is exact per step.
        owner = np.searchsorted(sample_idx, np.arange(n_steps), side="right") - 1
        c = c_in[owner]
    else:
        # Mean of the ZOH command over each internal step, from its exact piecewise-linear integral.
        cum = np.vstack([np.zeros((1, n)), np.cumsum(c_in[:-1] * np.diff(t)[:, None], axis=0)])
        ext_t = np.append(t, grid[-1] + dt)  # the last command holds past t[-1]
        ext_cum = np.vstack([cum, cum[-1] + c_in[-1] * (ext_t[-1] - t[-1])])
        C = np.column_stack([np.interp(grid, ext_t, ext_cum[:, j]) for j in range(n)])
        c = np.diff(C, axis=0) / dt

    N = c.shape[0]
    # delay: v[i] = (1−f)·c[i−m] + f·c[i−m−1], zeros before the start
    v = np.empty_like(c)
    steps = p.delay_s / dt
    m_all = np.floor(steps + 1e-9).astype(int)
    f_all = np.clip(steps - m_all, 0.0, 1.0)
    f_all[f_all < 1e-9] = 0.0
    for j in range(n):
        m, f = int(m_all[j]), float(f_all[j])
        padded = np.concatenate([np.zeros(m + 1), c[:, j]])
        cur = padded[1 : 1 + N]  # c[i − m]
        prev = padded[0:N]  # c[i − m − 1]
        v[:, j] = (1.0 - f) * cur + f * prev
    # lag: exact ZOH state recursion by lfilter, then the step mean (scipy.signal imported here: it
    # takes seconds to import and only the batch needs it)
    from scipy.signal import lfilter

    a_all, beta_all = _lag_coefficients(p.lag_s, dt)
    for stage in range(p.lag_s.shape[0]):
        for j in range(n):
            if p.lag_s[stage, j] <= 0:
                continue
            a, beta = float(a_all[stage, j]), float(beta_all[stage, j])
            # x[i] = state at the start of step i: x[0] = 0, x[i+1] = a·x[i] + (1−a)·u[i]
            x_next = lfilter([1.0 - a], [1.0, -a], v[:, j])
            x = np.concatenate([[0.0], x_next[:-1]])
            v[:, j] = beta * x + (1.0 - beta) * v[:, j]
    v = np.clip(_deadband(p.gain * v, p.deadband), -p.saturation, p.saturation)
    motor = np.vstack([np.zeros((1, n)), np.cumsum(v * dt, axis=0)])  # at grid points
    joint = motor.copy()
    for j in range(n):
        if p.backlash[j] > 0:
            joint[:, j] = _play_operator(motor[:, j], float(p.backlash[j]))
    if on_grid:
        return joint[sample_idx]
    return np.column_stack([np.interp(t, grid, joint[:, j]) for j in range(n)])
