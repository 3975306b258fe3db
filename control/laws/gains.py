"""Control gains λ of the visual-servo laws: constant, or adaptive in the error norm.

Adaptive (paper 000 §5.3): λ(‖e‖) = λ∞ + (λ0 − λ∞)·exp(−k‖e‖) — high near convergence (to beat
actuator friction), low far away (to keep the initial velocities, and the risk of losing the
features, small). Paper 000 used λ0 = 8, λ∞ = 0.8, k = 200 on the pose error norm ‖ᵐs‖.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from jointfree.errors import ConfigError


class Gain(Protocol):
    """λ as a function of the error norm (unit of the law's error)."""

    def __call__(self, error_norm: float) -> float: ...

    def describe(self) -> str: ...


@dataclass(frozen=True)
class ConstantGain:
    """λ, constant, 1/s."""

    value: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.value) and self.value > 0):
            raise ConfigError("gain", "lambda", f"must be a finite number > 0, got {self.value}")

    def __call__(self, error_norm: float) -> float:
        return self.value

    def describe(self) -> str:
        return f"λ={self.value:g}"


@dataclass(frozen=True)
class AdaptiveGain:
    """λ(‖e‖) = λ∞ + (λ0 − λ∞)·exp(−k‖e‖); λ0 at zero error, λ∞ far away, 1/s; k in 1/(error unit)."""

    lambda_0: float
    lambda_inf: float
    k: float

    def __post_init__(self) -> None:
        for key, v in (("lambda_0", self.lambda_0), ("lambda_inf", self.lambda_inf)):
            if not (math.isfinite(v) and v > 0):
                raise ConfigError("gain", key, f"must be a finite number > 0, got {v}")
        if not (math.isfinite(self.k) and self.k >= 0):
            raise ConfigError("gain", "k", f"must be a finite number ≥ 0, got {self.k}")

    def __call__(self, error_norm: float) -> float:
        return self.lambda_inf + (self.lambda_0 - self.lambda_inf) * math.exp(-self.k * error_norm)

    def describe(self) -> str:
        return f"λ={self.lambda_inf:g}+({self.lambda_0:g}−{self.lambda_inf:g})·exp(−{self.k:g}‖e‖)"


def parse_gain(gain: float | None = None, adaptive: str | tuple[float, float, float] | None = None) -> Gain:
    """The CLI's ``--gain G`` or ``--adaptive L0,LINF,K`` as a :class:`Gain` (default λ = 1)."""
    if gain is not None and adaptive is not None:
        raise ConfigError("gain", "--gain/--adaptive", "give one of them, not both")
    if adaptive is not None:
        if isinstance(adaptive, str):
            parts = adaptive.split(",")
            try:
                values = tuple(float(p) for p in parts)
            except ValueError:
                raise ConfigError(
                    "gain", "--adaptive", f"expected L0,LINF,K numbers, got {adaptive!r}"
                ) from None
        else:
            values = tuple(float(p) for p in adaptive)
        if len(values) != 3:
            raise ConfigError("gain", "--adaptive", f"expected three numbers L0,LINF,K, got {len(values)}")
        return AdaptiveGain(*values)
    return ConstantGain(1.0 if gain is None else float(gain))
