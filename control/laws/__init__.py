"""Visual-servo laws: measurement → twist → q̇ through D_inv (see base.py for the interface).

``make_law(name, robot, camera, base_T_target, **options)`` builds one by its CLI name:
``pose`` (paper 000), ``leg-direction`` (Andreff 2005 / paper 003 case 1), ``leg-edge`` (paper 001),
``line`` (paper 003 case 2).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from jointfree.control.kinematics.base import ParallelRobot
from jointfree.control.laws.base import CameraExtrinsics, Law, LawOutput
from jointfree.control.laws.conditioning import ConditioningMonitor
from jointfree.control.laws.gains import AdaptiveGain, ConstantGain, parse_gain
from jointfree.control.laws.legs import LegDirectionLaw, LegEdgeLaw, PluckerLineLaw
from jointfree.control.laws.limits import Limits
from jointfree.control.laws.pose_servo import PoseServoLaw
from jointfree.errors import ConfigError

LAWS: dict[str, type[Law]] = {
    "pose": PoseServoLaw,
    "leg-direction": LegDirectionLaw,
    "leg-edge": LegEdgeLaw,
    "line": PluckerLineLaw,
}


def make_law(name: str, robot: ParallelRobot, camera: Any, base_T_target: np.ndarray, **options: Any) -> Law:
    """A law by name; ``options`` go to its constructor (gain, limits, monitor, legs, initial_guess_T…)."""
    try:
        cls = LAWS[name]
    except KeyError:
        raise ConfigError("law", "--law", f"unknown law {name!r} (known: {', '.join(LAWS)})") from None
    return cls(robot, camera, base_T_target, **options)


__all__ = [
    "LAWS",
    "AdaptiveGain",
    "CameraExtrinsics",
    "ConditioningMonitor",
    "ConstantGain",
    "Law",
    "LawOutput",
    "LegDirectionLaw",
    "LegEdgeLaw",
    "Limits",
    "PluckerLineLaw",
    "PoseServoLaw",
    "make_law",
    "parse_gain",
]
