"""Conditioning monitor: slow down near a controller or robot singularity, then stop with a reason.

The condition number of the interaction matrix N (or L) measures how well the features determine
the twist. Leg-direction servoing has singularities of its own — those of its *hidden robot*
(paper 003 §4.1, five-bar: the proximal links A1B1 and A2B2 parallel), not the real robot's —
near which noise is amplified and the law may converge to another assembly mode of the hidden
robot. D_inv's condition number flags the real robot's own (Type 1/serial) singularities.

Between ``slow`` and ``stop`` the gain is scaled down smoothly (log-linear in the condition number,
from 1 to 0); at ``stop`` the law returns no motion and a ``stop_reason``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from jointfree.errors import ConfigError

STOP_CONTROLLER = "controller_singularity"
STOP_ROBOT = "robot_singularity"


@dataclass(frozen=True)
class ConditioningMonitor:
    """Thresholds on cond(N) (interaction) and cond(D_inv); ``None`` disables a check.

    Attributes:
        interaction_slow / interaction_stop: cond(N) where slowing starts / where the law stops.
        dinv_slow / dinv_stop: the same for cond(D_inv).
    """

    interaction_slow: float | None = 200.0
    interaction_stop: float | None = 2000.0
    dinv_slow: float | None = 200.0
    dinv_stop: float | None = 2000.0

    def __post_init__(self) -> None:
        for prefix in ("interaction", "dinv"):
            slow, stop = getattr(self, f"{prefix}_slow"), getattr(self, f"{prefix}_stop")
            if slow is not None and stop is not None and not (1.0 <= slow < stop):
                raise ConfigError(
                    "conditioning", prefix, f"need 1 ≤ slow < stop, got slow={slow}, stop={stop}"
                )

    @staticmethod
    def _factor(cond: float, slow: float | None, stop: float | None) -> float:
        if stop is not None and not cond < stop:  # also catches NaN and inf
            return 0.0
        if slow is None or cond <= slow:
            return 1.0
        if stop is None:
            return 1.0
        return max(0.0, 1.0 - math.log(cond / slow) / math.log(stop / slow))

    def assess(self, cond_interaction: float, cond_dinv: float) -> tuple[float, str | None, str]:
        """(gain factor in [0, 1], stop reason or None, message)."""
        slow_i, slow_d = self.interaction_slow, self.dinv_slow
        # the common case, every frame: both below their slow thresholds (slow < stop: checked at
        # construction) — what _factor gives, without its calls; NaN fails the comparisons
        if slow_i is not None and slow_d is not None and cond_interaction <= slow_i and cond_dinv <= slow_d:
            return 1.0, None, ""
        fi = self._factor(cond_interaction, self.interaction_slow, self.interaction_stop)
        fd = self._factor(cond_dinv, self.dinv_slow, self.dinv_stop)
        if fi == 0.0:
            return (
                0.0,
                STOP_CONTROLLER,
                (
                    f"interaction matrix condition number {cond_interaction:.3g} ≥ {self.interaction_stop:g}: "
                    "the features no longer determine the motion (controller singularity)"
                ),
            )
        if fd == 0.0:
            return (
                0.0,
                STOP_ROBOT,
                (f"D_inv condition number {cond_dinv:.3g} ≥ {self.dinv_stop:g}: robot singularity"),
            )
        return min(fi, fd), None, ""


NO_MONITOR = ConditioningMonitor(None, None, None, None)
