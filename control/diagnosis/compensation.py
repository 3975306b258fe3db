"""Feeding an identified model back into the command ("Beyond" of issue 9) — the command side only.

:class:`Compensator` turns the joint velocities a law asks for into the ones to send so that an
actuator with the identified ``gain``, ``deadband`` and ``backlash`` moves as asked:

- gain k and deadband v0: send (c + v0·sign(c)) / k (a moving command only: zero stays zero, so a
  halted robot stays halted);
- backlash b: the compensator keeps a model of each play (gap = motor − output, in [−b/2, b/2],
  centred at the start); when a command needs the gap on the other side (a reversal, or the first
  motion), the command carries an extra velocity (at most b / ``take_up_s``) in the new direction until
  the modelled output has caught up with the asked ∫q̇. A reversal before the play was fully crossed
  (dither) owes only what was crossed.

Delay and lag cannot be undone in a velocity command (that needs prediction in the law: the
prediction side is the control loop's); saturation is a limit, not something to invert. Those specs
are ignored here and listed in :attr:`Compensator.ignored`.

It is stateful (it keeps a model of each joint's motor, play and output), one
``step(qdot)`` per control period. In the kinematic closed loop it is plugged in as
``run_closed_loop(..., command_filter=comp.step)`` (measured there by
:mod:`jointfree.control.diagnosis.closed_loop_gain`); :func:`open_loop_error` measures what it brings
open loop against a plant with the effect.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from jointfree.sim_backends.effects import EffectParams, EffectSpec, simulate_effects

COMPENSATED = ("gain", "deadband", "backlash")


class Compensator:
    """Inverse of the identified gain, deadband and backlash on the commanded joint velocities."""

    def __init__(
        self,
        specs: Sequence[EffectSpec],
        n_actuators: int,
        period_s: float,
        *,
        take_up_s: float | None = None,
    ) -> None:
        used = [s for s in specs if s.type in COMPENSATED]
        self.ignored = [s for s in specs if s.type not in COMPENSATED]
        p = EffectParams.from_specs(used, n_actuators)
        self.gain = p.gain
        self.deadband = p.deadband
        self.backlash = p.backlash
        self.period_s = float(period_s)
        self.take_up_s = float(take_up_s if take_up_s is not None else 2 * period_s)
        # Model of each joint (m or rad, from the start): the motor position and the asked output ∫qdot;
        # the play is centred at the start (as the simulator's play operator), so an output on the asked
        # one needs the motor at asked ± b/2 on the side of the motion. Tracking this, rather than
        # assuming a full crossing at each reversal, keeps noise-driven dither (reversing before the play
        # is crossed) from being over-compensated.
        self._motor = np.zeros(n_actuators)
        self._asked = np.zeros(n_actuators)

    def step(self, qdot: np.ndarray) -> np.ndarray:
        """Commands to send (n,) for the asked joint velocities ``qdot`` (n,), held over one period."""
        c = np.asarray(qdot, dtype=float)
        s = np.sign(c)
        moving = s != 0
        half = 0.5 * self.backlash
        dt = self.period_s
        self._asked = self._asked + c * dt
        # Motor position that puts the modelled output on the asked one, with the play on the side of
        # the motion; the extra speed to get there is bounded by b / take_up_s, never against c.
        need_v = (self._asked + s * half - self._motor) / dt
        extra_v = np.where(moving, np.clip(s * (need_v - c), 0.0, self.backlash / self.take_up_s), 0.0)
        self._motor = self._motor + (c + s * extra_v) * dt
        # The plant's motor runs at deadband(k·c'): for c + extra out of it, k·c' = c + sign·(v0 + extra).
        return np.asarray(np.where(moving, (c + s * (self.deadband + extra_v)) / self.gain, 0.0))


def open_loop_error(
    specs: Sequence[EffectSpec], t_s: np.ndarray, qdot_asked: np.ndarray, *, compensate: bool
) -> float:
    """RMS (m or rad) of the joint's departure from the asked motion ∫qdot_asked, through a plant with
    ``specs`` (the simulator's own effects), with or without the compensator.

    Each window of 2 s is compared up to its own offset, as diagnosis does: what matters is whether the
    joint moves by what was asked, not where it started.
    """
    t = np.asarray(t_s, dtype=float)
    c = np.asarray(qdot_asked, dtype=float)
    dt = float(np.median(np.diff(t)))
    sent = c
    if compensate:
        comp = Compensator(specs, c.shape[1], dt)
        sent = np.vstack([comp.step(row) for row in c])
    q = simulate_effects(list(specs), t, sent, dt_s=min(dt, 1e-3))
    asked = np.vstack([np.zeros((1, c.shape[1])), np.cumsum(c[:-1] * np.diff(t)[:, None], axis=0)])
    err = q - asked
    window = np.floor((t - t[0]) / 2.0).astype(int)
    for w in np.unique(window):
        sel = window == w
        err[sel] -= err[sel].mean(axis=0)
    return float(np.sqrt(np.mean(err**2)))
