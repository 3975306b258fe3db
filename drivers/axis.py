"""Per-axis scaling between a joint's SI velocity and a drive's integer velocity unit.

The control loop speaks SI at the joint (m/s for a prismatic leg, rad/s for a revolute joint); a drive
takes an integer in its own unit (r/min, 0.1 r/min, encoder counts/s…) at the *motor*. Between the two
sit a sign (mounting direction), a gear ratio (motor revolutions per output revolution) and, for a
prismatic leg, a screw lead (metres of travel per screw revolution)::

    motor_rev_per_s = sign · gear_ratio · v_joint / lead_m            (prismatic, v in m/s)
    motor_rev_per_s = sign · gear_ratio · ω_joint / (2π)             (revolute, ω in rad/s)
    raw             = round(motor_rev_per_s · units_per_rev_per_s)

The simulated drives use the same class to turn what they receive back into joint velocity, so the
simulator and the machine agree on units by construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from jointfree.config import Section
from jointfree.errors import ConfigError, DriveFault

# Drive velocity units → how many raw units one motor revolution per second is.
# "counts/s" needs the encoder resolution and is handled separately.
VELOCITY_UNITS: dict[str, float] = {
    "rev/s": 1.0,
    "rpm": 60.0,
    "0.1rpm": 600.0,
    "0.01rpm": 6000.0,
    "0.001rpm": 60000.0,
}
ALL_UNITS = (*VELOCITY_UNITS, "counts/s")

# Raw range of a signed 32-bit target velocity (CiA 402 0x60FF is INTEGER32).
INT32_RANGE = (-(2**31), 2**31 - 1)
INT16_RANGE = (-(2**15), 2**15 - 1)


@dataclass(frozen=True)
class AxisScaling:
    """Joint SI velocity ↔ drive raw velocity for one axis.

    Attributes:
        sign: +1 or −1, the mounting direction (a positive joint velocity is a positive motor turn when +1).
        gear_ratio: motor revolutions per output revolution (output = screw for a prismatic leg), > 0.
        lead_m: screw lead, m of joint travel per screw revolution (prismatic); None for a revolute joint.
        unit: the drive's velocity unit, one of :data:`ALL_UNITS`.
        counts_per_rev: encoder counts per motor revolution, required for ``unit="counts/s"`` (the drive's
            own velocity scaling, not an encoder this project reads).
        raw_range: (min, max) the drive accepts, e.g. :data:`INT32_RANGE` or :data:`INT16_RANGE`.
    """

    sign: int = 1
    gear_ratio: float = 1.0
    lead_m: float | None = None
    unit: str = "rpm"
    counts_per_rev: int | None = None
    raw_range: tuple[int, int] = INT32_RANGE

    def __post_init__(self) -> None:
        # Checked here too (not only in from_section) so code that builds one directly cannot get a
        # silently wrong scale.
        if self.sign not in (1, -1):
            raise ConfigError("AxisScaling", "sign", f"expected 1 or -1, got {self.sign!r}")
        if not (math.isfinite(self.gear_ratio) and self.gear_ratio > 0):
            raise ConfigError(
                "AxisScaling", "gear_ratio", f"expected a positive number, got {self.gear_ratio!r}"
            )
        if self.lead_m is not None and not (math.isfinite(self.lead_m) and self.lead_m > 0):
            raise ConfigError("AxisScaling", "lead_m", f"expected a positive number, got {self.lead_m!r}")
        if self.unit not in ALL_UNITS:
            raise ConfigError(
                "AxisScaling", "unit", f"expected one of {', '.join(ALL_UNITS)}, got {self.unit!r}"
            )
        if self.unit == "counts/s" and (self.counts_per_rev is None or self.counts_per_rev <= 0):
            raise ConfigError("AxisScaling", "counts_per_rev", "required (> 0) for unit counts/s")
        lo, hi = self.raw_range
        if not lo < 0 < hi:
            raise ConfigError(
                "AxisScaling", "raw_range", f"expected (negative, positive), got {self.raw_range}"
            )

    # -- derived -------------------------------------------------------------------------------
    @property
    def prismatic(self) -> bool:
        return self.lead_m is not None

    @property
    def joint_unit(self) -> str:
        return "m/s" if self.prismatic else "rad/s"

    @property
    def raw_per_motor_rev_s(self) -> float:
        """Raw drive units per motor revolution per second."""
        if self.unit == "counts/s":
            assert self.counts_per_rev is not None
            return float(self.counts_per_rev)
        return VELOCITY_UNITS[self.unit]

    @property
    def raw_per_joint_si(self) -> float:
        """Raw units per 1 m/s (prismatic) or 1 rad/s (revolute) of joint velocity, sign included."""
        output_rev_per_si = 1.0 / self.lead_m if self.lead_m is not None else 1.0 / (2.0 * math.pi)
        return self.sign * self.gear_ratio * output_rev_per_si * self.raw_per_motor_rev_s

    @property
    def quantum_si(self) -> float:
        """Joint velocity of one raw unit, m/s or rad/s (the command's resolution), > 0."""
        return 1.0 / abs(self.raw_per_joint_si)

    @property
    def max_joint_si(self) -> float:
        """Largest joint velocity magnitude the raw range can express, m/s or rad/s."""
        return min(-self.raw_range[0], self.raw_range[1]) * self.quantum_si

    # -- conversions ---------------------------------------------------------------------------
    def joint_to_drive(self, v_si: float) -> int:
        """Joint velocity (m/s or rad/s) → raw drive velocity (int, rounded to nearest).

        Raises :class:`DriveFault` for a non-finite value or one outside ``raw_range``: a command the
        drive cannot take is refused, never clipped silently (the supervisor scales, not the driver).
        """
        v = float(v_si)
        if not math.isfinite(v):
            raise DriveFault(f"refused velocity command {v_si!r} {self.joint_unit}: not a finite number")
        raw = round(v * self.raw_per_joint_si)
        lo, hi = self.raw_range
        if not lo <= raw <= hi:
            raise DriveFault(
                f"refused velocity command {v:g} {self.joint_unit}: {raw} {self.unit} is outside the "
                f"drive's range [{lo}, {hi}]"
            )
        return int(raw)

    def drive_to_joint(self, raw: int | float) -> float:
        """Raw drive velocity → joint velocity, m/s (prismatic) or rad/s (revolute)."""
        return float(raw) / self.raw_per_joint_si

    # -- config --------------------------------------------------------------------------------
    @classmethod
    def from_section(
        cls,
        sec: Section,
        *,
        defaults: AxisScaling | None = None,
        raw_range: tuple[int, int] | None = None,
    ) -> AxisScaling:
        """Read ``sign``, ``gear_ratio``, ``lead_m`` (or ``joint = "revolute"``), ``velocity_unit``,
        ``counts_per_rev`` from a config table; missing keys fall back to ``defaults`` (a drive type's).

        Does not call ``sec.finish()``: the caller owns the table and may read more keys from it.
        """
        d = defaults or cls()
        sign = sec.integer("sign", d.sign)
        if sign not in (1, -1):
            raise sec.error("sign", f"expected 1 or -1, got {sign}")
        gear = sec.number("gear_ratio", d.gear_ratio, positive=True)
        # A lead implies a prismatic joint; "joint" is needed only to turn a drive type's prismatic
        # default into a revolute axis.
        joint_default = "prismatic" if (d.prismatic or sec.has("lead_m")) else "revolute"
        joint = sec.string("joint", joint_default, choices=("prismatic", "revolute"))
        lead: float | None
        if joint == "prismatic":
            if not sec.has("lead_m") and d.lead_m is None:
                raise sec.error("lead_m", "missing (required for a prismatic joint: screw lead, m/rev)")
            lead = sec.number("lead_m", d.lead_m, positive=True)
        else:
            if sec.has("lead_m"):
                raise sec.error("lead_m", "a revolute joint has no screw lead (remove lead_m or set joint)")
            lead = None
        unit = sec.string("velocity_unit", d.unit, choices=ALL_UNITS)
        cpr: int | None = d.counts_per_rev
        if sec.has("counts_per_rev") or unit == "counts/s":
            if cpr is None and not sec.has("counts_per_rev"):
                raise sec.error("counts_per_rev", "missing (required for velocity_unit counts/s)")
            cpr = sec.integer("counts_per_rev", cpr, min_value=1)
        return cls(
            sign=sign,
            gear_ratio=gear,
            lead_m=lead,
            unit=unit,
            counts_per_rev=cpr,
            raw_range=raw_range or d.raw_range,
        )
