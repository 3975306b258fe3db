"""Write a calibrated robot TOML that ``jointfree.load_robot`` reads (the control loop's model).

The file keeps the nominal robot's kind, planar flag, leg radius and the raw sections other parts own
(``[camera]``, ``[control]``, ``[drives]``); it replaces the joint centres by the identified ones and,
where the method identified them, the leg lengths at the limits (per leg). Written with a small TOML
emitter (numbers, strings, booleans, lists and tables: all a robot file holds), then read back
through ``load_robot`` so that a file that would not load is never left behind.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from jointfree.control.calibration.data import CalibrationResult
from jointfree.control.kinematics.base import ParallelRobot
from jointfree.control.kinematics.distance_leg import DistanceLegRobot
from jointfree.errors import CalibrationError, ConfigError


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if not math.isfinite(f):
            raise CalibrationError(f"cannot write the non-finite number {f} to TOML")
        return repr(f)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, np.ndarray):
        return _value(v.tolist())
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise CalibrationError(f"cannot write {type(v).__name__} to TOML")


def _rows(m: np.ndarray) -> str:
    return "[\n" + "".join(f"    {_value([float(x) for x in r])},\n" for r in m) + "]"


def _table(lines: list[str], name: str, table: dict[str, Any]) -> None:
    scalars = {k: v for k, v in table.items() if not isinstance(v, dict)}
    subs = {k: v for k, v in table.items() if isinstance(v, dict)}
    lines.append(f"\n[{name}]")
    for k, v in scalars.items():
        lines.append(f"{k} = {_value(v)}")
    for k, v in subs.items():
        _table(lines, f"{name}.{k}", v)


def calibrated_robot_toml(result: CalibrationResult, nominal: DistanceLegRobot, provenance: str) -> str:
    """The TOML text of the calibrated robot (``provenance``: comment lines saying how it was made)."""
    lines = [f"# {line}" for line in provenance.splitlines()]
    lines += [
        f"name = {_value(nominal.name + '_calibrated')}",
        f"kind = {_value(nominal.kind)}",
        f"planar = {_value(nominal.planar)}",
        "",
        "[geometry]",
        "# A_i, fixed frame, m (identified)",
        f"base_joints = {_rows(result.base_joints_m)}",
        "# B_i, mobile frame, m (identified)",
        f"platform_joints = {_rows(result.platform_joints_m)}",
    ]
    limits = result.limit_lengths_m if result.limit_lengths_m is not None else nominal.joint_limits
    lines.append("# per leg [length at the lower limit, length at the upper limit], m")
    lines.append(f"leg_length_limits = {_rows(limits)}")
    lines.append(f"leg_radius = {_value(nominal.leg_radius_m)}")
    for name, table in nominal.sections.items():
        _table(lines, name, table)
    return "\n".join(lines) + "\n"


def write_calibrated_robot(
    path: str | Path, result: CalibrationResult, nominal: ParallelRobot, provenance: str
) -> ParallelRobot:
    """Write the calibrated robot file and return it loaded back (proof that the loop can load it)."""
    from jointfree.robots import load_robot

    if not isinstance(nominal, DistanceLegRobot):
        raise CalibrationError(f"{nominal.name}: calibrated files are written for distance-leg robots")
    p = Path(path)
    text = calibrated_robot_toml(result, nominal, provenance)
    try:
        p.write_text(text)
    except OSError as exc:
        raise CalibrationError(f"{p}: cannot write ({exc})") from None
    try:
        return load_robot(p)
    except ConfigError as exc:
        raise CalibrationError(f"the calibrated robot does not load: {exc}") from None
