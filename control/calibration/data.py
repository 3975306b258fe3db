"""Recorded calibration data: measured platform poses at known leg conditions, and the result type.

A :class:`LimitRecording` is what the procedure of paper 000 §5.2 records: for each visited configuration
the measured pose ``base_T_platform`` (camera-derived, fixed frame = the robot base frame of the model)
and, per leg, whether it sat at its lower or its upper joint limit. Joint values are present only where
a sensor gives them (the simulator), for the comparison method of eq 29. A recording may also hold
configurations where some legs sit at a limit and the others anywhere between (``at_limit``): the
Par4 needs them, since few of its 2^4 all-at-a-limit configurations are reachable; the limit methods
then use, for each leg, only the configurations where that leg sat at a limit.

A :class:`DifferentialRecording` is what the differential method (eq 19) needs: for one leg moved at a
repeatable joint velocity, the measured pose and the measured mobile-frame twist.

Shapes: m configurations, n legs. Units: m, rad, s.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from jointfree.errors import DataError


@dataclass
class LimitRecording:
    """Poses with every leg at one of its limits.

    Attributes:
        poses: (m, 4, 4) measured base_T_platform, one per configuration.
        at_max: (m, n) bool, True where leg i sat at its upper limit (False: lower limit).
        labels: m names, e.g. ``"+-+--+"`` (leg 1 first; + upper, − lower limit).
        joint_values: (m, n) joint sensor readings (m), or None where no sensor exists.
        skipped: names of configurations that could not be reached, with the reason.
        frames: camera frames averaged per pose.
        at_limit: (m, n) bool, True where leg i sat at one of its limits (``at_max`` says which); False
            where it was anywhere between (its ``at_max`` entry is then meaningless). None: every leg of
            every configuration sat at a limit.
    """

    poses: np.ndarray
    at_max: np.ndarray
    labels: list[str]
    joint_values: np.ndarray | None = None
    skipped: list[str] = field(default_factory=list)
    frames: int = 1
    at_limit: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.poses = np.asarray(self.poses, dtype=float)
        self.at_max = np.asarray(self.at_max, dtype=bool)
        m = self.poses.shape[0]
        if self.poses.shape != (m, 4, 4) or self.at_max.ndim != 2 or self.at_max.shape[0] != m:
            raise DataError(
                f"limit recording: expected poses (m, 4, 4) and at_max (m, n), got {self.poses.shape} "
                f"and {self.at_max.shape}"
            )
        if len(self.labels) != m:
            raise DataError(f"limit recording: {len(self.labels)} labels for {m} poses")
        if self.joint_values is not None:
            self.joint_values = np.asarray(self.joint_values, dtype=float)
            if self.joint_values.shape != self.at_max.shape:
                raise DataError(
                    f"limit recording: joint_values shape {self.joint_values.shape} != {self.at_max.shape}"
                )
        if not np.all(np.isfinite(self.poses)):
            raise DataError("limit recording: poses contain non-finite values")
        if self.at_limit is not None:
            self.at_limit = np.asarray(self.at_limit, dtype=bool)
            if self.at_limit.shape != self.at_max.shape:
                raise DataError(
                    f"limit recording: at_limit shape {self.at_limit.shape} != at_max {self.at_max.shape}"
                )
            if not np.all(self.at_limit.any(axis=1)):
                raise DataError("limit recording: a configuration has no leg at a limit")

    @property
    def limit_mask(self) -> np.ndarray:
        """(m, n) bool: where leg i sat at a limit (all True when ``at_limit`` is None)."""
        return np.ones(self.at_max.shape, dtype=bool) if self.at_limit is None else self.at_limit

    @property
    def n_configurations(self) -> int:
        return int(self.poses.shape[0])

    @property
    def n_legs(self) -> int:
        return int(self.at_max.shape[1])

    def to_json(self) -> dict[str, Any]:
        return {
            "kind": "limit_recording",
            "poses": self.poses.tolist(),
            "at_max": self.at_max.astype(int).tolist(),
            "labels": self.labels,
            "joint_values": None if self.joint_values is None else self.joint_values.tolist(),
            "skipped": self.skipped,
            "frames": self.frames,
            "at_limit": None if self.at_limit is None else self.at_limit.astype(int).tolist(),
        }

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json()) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> LimitRecording:
        """Read a recording written by :meth:`save`; a malformed file is a DataError naming it."""
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except FileNotFoundError:
            raise DataError(f"{p}: no such file") from None
        except (OSError, json.JSONDecodeError) as exc:
            raise DataError(f"{p}: not a JSON recording ({exc})") from None
        if not isinstance(data, dict) or data.get("kind") != "limit_recording":
            raise DataError(f'{p}: expected a JSON object with "kind": "limit_recording"')
        try:
            jv = data.get("joint_values")
            al = data.get("at_limit")
            return cls(
                poses=np.asarray(data["poses"], dtype=float),
                at_max=np.asarray(data["at_max"], dtype=bool),
                labels=[str(v) for v in data["labels"]],
                joint_values=None if jv is None else np.asarray(jv, dtype=float),
                skipped=[str(v) for v in data.get("skipped", [])],
                frames=int(data.get("frames", 1)),
                at_limit=None if al is None else np.asarray(al, dtype=bool),
            )
        except KeyError as exc:
            raise DataError(f"{p}: missing key {exc}") from None
        except (TypeError, ValueError) as exc:
            raise DataError(f"{p}: malformed recording ({exc})") from None


@dataclass
class DifferentialRecording:
    """Twists measured while one leg at a time moves at a repeatable joint velocity (paper 000 eq 18–19).

    Attributes:
        poses: (k, 4, 4) base_T_platform at the middle of each motion.
        twists: (k, 6) measured mobile-frame twists (v, ω), m/s and rad/s.
        legs: (k,) 0-based index of the leg that moved.
        directions: (k,) ±1, the sign of the commanded joint velocity (away from the limit).
        labels: k names.
    """

    poses: np.ndarray
    twists: np.ndarray
    legs: np.ndarray
    directions: np.ndarray
    labels: list[str]
    skipped: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.poses = np.asarray(self.poses, dtype=float)
        self.twists = np.asarray(self.twists, dtype=float)
        self.legs = np.asarray(self.legs, dtype=int)
        self.directions = np.asarray(self.directions, dtype=float)
        k = self.poses.shape[0]
        if (
            self.poses.shape != (k, 4, 4)
            or self.twists.shape != (k, 6)
            or self.legs.shape != (k,)
            or self.directions.shape != (k,)
            or len(self.labels) != k
        ):
            raise DataError("differential recording: inconsistent shapes")

    @property
    def n_configurations(self) -> int:
        return len({lab.split(":")[0] for lab in self.labels})


@dataclass
class CalibrationResult:
    """Identified joint centres with their standard deviations.

    Attributes:
        method: ``joint-values``, ``rough-limits``, ``pairs`` or ``differential``.
        base_joints_m, platform_joints_m: (n, 3) A_i (fixed frame) and B_i (mobile frame).
        base_std_m, platform_std_m: (n, 3) one-sigma standard deviations from the Jacobian (rough-limits:
            with the assumed limits' stated uncertainty added, ``extra["model_bias"]``).
        n_configurations: configurations used.
        residual_rms: RMS residual in ``residual_unit`` (leg length in m for the limit methods).
        condition: (n,) condition number of each leg's column-scaled Jacobian.
        limit_lengths_m: (n, 2) identified leg lengths at the lower/upper limit, or None.
        joint_offsets_m: (n,) identified joint offsets q0_i (joint-values method), or None.
        extra: method-specific values (e.g. the differential method's joint velocity).
        per_leg: optional per-leg extra entries of the JSON (e.g. the Par4's forearm length), merged
            into :meth:`legs_json`'s rows.
        meaning: what A and B are for this robot family (the JSON's ``A_meaning`` / ``B_meaning``).
    """

    method: str
    base_joints_m: np.ndarray
    platform_joints_m: np.ndarray
    base_std_m: np.ndarray
    platform_std_m: np.ndarray
    n_configurations: int
    residual_rms: float
    residual_unit: str
    condition: np.ndarray
    limit_lengths_m: np.ndarray | None = None
    joint_offsets_m: np.ndarray | None = None
    skipped: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)
    per_leg: list[dict[str, Any]] = field(default_factory=list)
    meaning: dict[str, str] = field(
        default_factory=lambda: {
            "A": "base joint centre A_i, fixed frame, m",
            "B": "platform joint centre B_i, mobile frame, m",
        }
    )

    def legs_json(self) -> list[dict[str, Any]]:
        """The per-leg list of the CLI's JSON: ``{"leg": i (1-based), "A", "B", "A_std_m", "B_std_m"}``."""
        out = []
        for i in range(self.base_joints_m.shape[0]):
            row: dict[str, Any] = {
                "leg": i + 1,
                "A": self.base_joints_m[i].tolist(),
                "B": self.platform_joints_m[i].tolist(),
                "A_std_m": self.base_std_m[i].tolist(),
                "B_std_m": self.platform_std_m[i].tolist(),
                "condition": float(self.condition[i]),
            }
            if self.limit_lengths_m is not None:
                row["limit_lengths_m"] = self.limit_lengths_m[i].tolist()
            if self.joint_offsets_m is not None:
                row["joint_offset_m"] = float(self.joint_offsets_m[i])
            if self.per_leg:
                row.update(self.per_leg[i])
            out.append(row)
        return out

    def errors_vs(
        self, base_joints_m: np.ndarray, platform_joints_m: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Distances (n,) between identified and given A_i, and between identified and given B_i, m."""
        return (
            np.linalg.norm(self.base_joints_m - base_joints_m, axis=1),
            np.linalg.norm(self.platform_joints_m - platform_joints_m, axis=1),
        )
