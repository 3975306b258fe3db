"""Write a calibrated robot TOML that ``jointfree.load_robot`` reads (the control loop's model).

The file keeps the nominal robot's kind, planar flag, leg radius and the raw sections other parts own
(``[camera]``, ``[control]``, ``[drives]``); it replaces the joint centres by the identified ones and,
where the method identified them, the leg lengths at the limits (per leg). For the Par4 it writes the
model completed from the identified sphere centres (:func:`jointfree.control.calibration.par4.calibrated_par4`:
motor azimuths, attachments, per-arm stop angles as joint limits, forearm length; the rest nominal). Written with a small TOML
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
from jointfree.control.kinematics.par4 import Par4Robot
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


def par4_robot_toml(robot: Par4Robot, provenance: str) -> str:
    """The TOML text of a Par4 model (motors on one base circle at z = 0, as the file format has them)."""
    radius = np.linalg.norm(robot.motor_points_m[:, :2], axis=1)
    on_circle = robot.motor_points_m - radius.mean() * np.stack(
        [np.cos(robot.motor_angles_rad), np.sin(robot.motor_angles_rad), np.zeros(4)], axis=1
    )
    if np.abs(on_circle).max() > 1e-9:
        raise CalibrationError(
            f"{robot.name}: the Par4 file format puts the motors on one base circle at z = 0; these are not"
        )
    lines = [f"# {line}" for line in provenance.splitlines()]
    lines += [
        f"name = {_value(robot.name)}",
        f"kind = {_value(robot.kind)}",
        "",
        "[geometry]",
        f"base_radius = {_value(float(radius.mean()))}",
        "# ψ_i, deg (identified: the horizontal direction of the chord between the stop centres)",
        f"motor_angles_deg = {_value([float(v) for v in np.degrees(robot.motor_angles_rad)])}",
        f"arm_length = {_value(robot.arm_length_m)}",
        "# inverse-variance mean of the identified per-arm forearm lengths",
        f"forearm_length = {_value(robot.forearm_length_m)}",
        f"forearm_width = {_value(robot.forearm_width_m)}",
        f"nacelle_rod = {_value([float(v) for v in robot.rod_m])}",
        "# c_i, m: they absorb the identified A_0i − c_i (only that difference is observable)",
        f"nacelle_attachments = {_rows(robot.attachments_m)}",
        f"amplification = {_value(robot.amplification)}",
        f"nacelle_angle_limit_deg = {_value(float(np.degrees(robot.nacelle_angle_limit_rad)))}",
        f"elbow = {_value('out' if robot.elbow == -1 else 'in')}",
        "# per arm [lower stop, upper stop], rad: the identified geometric stop angles",
        f"joint_limits = {_rows(robot.joint_limits)}",
        f"leg_radius = {_value(robot.leg_radius_m)}",
        "",
        "[home]",
        f"pose = {_value([float(v) for v in robot.components(robot.home_T)])}",
    ]
    for name, table in robot.sections.items():
        _table(lines, name, table)
    return "\n".join(lines) + "\n"


def write_calibrated_robot(
    path: str | Path, result: CalibrationResult, nominal: ParallelRobot, provenance: str
) -> ParallelRobot:
    """Write the calibrated robot file and return it loaded back (proof that the loop can load it)."""
    from jointfree.robots import load_robot

    if isinstance(nominal, Par4Robot):
        from jointfree.control.calibration.par4 import calibrated_par4

        text = par4_robot_toml(calibrated_par4(result, nominal), provenance)
    elif isinstance(nominal, DistanceLegRobot):
        text = calibrated_robot_toml(result, nominal, provenance)
    else:
        raise CalibrationError(
            f"{nominal.name}: calibrated files are written for distance-leg robots and the Par4"
        )
    p = Path(path)
    try:
        p.write_text(text)
    except OSError as exc:
        raise CalibrationError(f"{p}: cannot write ({exc})") from None
    try:
        return load_robot(p)
    except ConfigError as exc:
        raise CalibrationError(f"the calibrated robot does not load: {exc}") from None
