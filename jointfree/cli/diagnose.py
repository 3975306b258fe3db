"""``jointfree diagnose FILE --robot NAME|FILE``: where the nominal model departs from a recording, why,
and how much an extended model wins (issue 9).

FILE is a lab CSV (``t, qdot_cmd_1…n, x, y, z, rx, ry, rz``) or a session folder recorded by
``jointfree servo`` / ``jointfree sim`` (exported through the session's own CSV writer). ``--out``
writes the identified effects as a simulator effects file (``jointfree sim --effects FILE``).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from rich.console import Console
from rich.table import Table

from jointfree.cli.common import print_json
from jointfree.errors import ConfigError, DataError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "diagnose",
        help="replay a recording through the model: residuals, the effects that explain them, the gain",
        description=(
            "Replay the commands of a recording through the nominal model in joint space (measured joints "
            "= IKM of the measured poses), test the simulator's effects (delay, lag, gain, deadband, "
            "saturation, backlash; per actuator or common) and a geometric error, keep those that win on "
            "held-out time blocks, and report the held-out gain."
        ),
    )
    p.add_argument("file", metavar="FILE", help="diagnosis CSV, or a session folder")
    p.add_argument(
        "--robot",
        help="nominal model: shipped robot name or TOML path (default for a session: the controller's "
        "model it was recorded with, else its robot)",
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--plot", metavar="DIR", help="write residual plots (PNG) into DIR")
    p.add_argument("--out", metavar="FILE", help="write the identified effects as a simulator effects TOML")
    p.set_defaults(func=_run)


def _session_robot(folder: Path) -> tuple[str | None, str]:
    """The kinematic model to replay a session with (a robot file or name, None: unknown) and a line
    saying which one it is and why.

    The commands of a session were computed in the joint space of the CONTROLLER's model: a session
    recorded with ``jointfree sim --model FILE`` (config ``[model] same_as_robot = false``) is replayed
    with that file when it still exists. A model that was built in memory (``source = "in-memory, …"``)
    or whose file is gone cannot be loaded: the session's robot is used then, and the line says so —
    the residuals then also hold the difference between the two models."""
    from jointfree.control.session import read_session

    config = read_session(folder).config
    robot = config.get("robot")
    if isinstance(robot, str):
        return robot, f"the session's robot ({robot})"
    robot_spec: str | None = None
    if isinstance(robot, dict):
        src, name = robot.get("source"), robot.get("name")
        if isinstance(src, str) and src and Path(src).is_file():
            robot_spec = src
        elif isinstance(name, str):
            robot_spec = name
    used = f"the session's robot ({robot_spec})"
    model = config.get("model")
    if not isinstance(model, dict) or model.get("same_as_robot", True):
        return robot_spec, used
    model_src = model.get("source")
    if isinstance(model_src, str) and model_src and Path(model_src).is_file():
        return (
            model_src,
            f"the controller's model ({model_src}), in whose joint space the commands were computed",
        )
    return robot_spec, (
        f"{used}: the controller's model ({model.get('name')}, {model_src or 'no source'}) cannot be loaded, "
        "so the residuals also hold the difference between that model and the robot"
    )


def _run(args: argparse.Namespace) -> int:
    from jointfree.control.diagnosis.csv_input import read_diagnosis_csv
    from jointfree.control.diagnosis.report import diagnose
    from jointfree.robots import load_robot
    from jointfree.sim_backends.effects import write_effects

    path = Path(args.file)
    robot_name = args.robot
    if path.is_dir():
        from jointfree.control.session import session_to_diagnosis_csv

        if robot_name is None:
            robot_name, robot_used = _session_robot(path)
        else:
            robot_used = f"--robot {robot_name}"
        with tempfile.TemporaryDirectory(prefix="jointfree-diagnose-") as tmp:
            csv_path = Path(tmp) / "session.csv"
            session_to_diagnosis_csv(path, csv_path)
            data = read_diagnosis_csv(csv_path)
        data.source = str(path)
    else:
        if not path.exists():
            raise DataError(f"{path}: no such file or session folder")
        data = read_diagnosis_csv(path)
        robot_used = f"--robot {robot_name}"
    if robot_name is None:
        raise ConfigError("command line", "--robot", "required (the nominal model of the recorded robot)")
    robot = load_robot(robot_name)
    dg = diagnose(data, robot)

    written: list[str] = []
    if args.out:
        try:
            write_effects(args.out, dg.specs())
        except OSError as exc:
            raise DataError(f"{args.out}: cannot write the effects file: {exc}") from None
        written.append(str(args.out))
    if args.plot:
        from jointfree.control.diagnosis.plots import write_plots

        try:
            written += [str(p) for p in write_plots(dg, args.plot)]
        except OSError as exc:
            raise DataError(f"{args.plot}: cannot write the plots: {exc}") from None

    if args.json:
        out = dg.to_json()
        out["model_used"] = robot_used
        out["written"] = written
        print_json(out)
        return 0
    _print(dg, written, robot_used)
    return 0


def _fmt_value(e: dict) -> str:
    v, u = e["value"], e["unit"]
    if u == "s":
        return f"{v * 1e3:.2f} ms"
    if u == "m":
        return f"{v * 1e3:.4f} mm"
    if u == "m/s":
        return f"{v * 1e3:.3f} mm/s"
    if u == "rad":
        return f"{v * 1e3:.4f} mrad"
    if u == "rad/s":
        return f"{v * 1e3:.3f} mrad/s"
    return f"{v:.4f}"


def _print(dg, written: list[str], robot_used: str) -> None:  # type: ignore[no-untyped-def]
    console = Console()
    rp = dg.replay
    console.print(
        f"[bold]{rp.robot.name}[/bold] — {rp.source}: {rp.q_meas.shape[0]} poses over "
        f"{rp.t_pose_s[-1] - rp.t_pose_s[0]:.1f} s, {rp.n_windows} replay windows, {rp.n_folds} folds"
    )
    console.print(f"  model: {robot_used}")
    for note in rp.notes:
        console.print(f"  [yellow]data:[/yellow] {note}")
    table = Table(title="per actuator (held-out, per sample)")
    for col in ("actuator", "nominal [mm]", "extended [mm]", "camera noise [mm]", "above noise [mm]"):
        table.add_column(col, justify="right")
    for p in dg.per_actuator:
        table.add_row(
            str(p["actuator"]),
            f"{p['rms_before_m'] * 1e3:.4f}",
            f"{p['rms_after_m'] * 1e3:.4f}",
            f"{p['noise_m'] * 1e3:.4f}",
            f"{p['unexplained_above_noise_m'] * 1e3:.4f}",
        )
    console.print(table)
    if dg.effects:
        et = Table(title="identified effects")
        for col in ("effect", "actuator", "value", "95 % interval"):
            et.add_column(col)
        for e in dg.effects:
            lo, hi = e["ci95"]
            et.add_row(
                e["type"],
                "all" if e["actuator"] is None else str(e["actuator"]),
                _fmt_value(e),
                f"{_fmt_value({**e, 'value': lo})} … {_fmt_value({**e, 'value': hi})}",
            )
        console.print(et)
    else:
        console.print("identified effects: none — the nominal model explains the data")
    console.print(
        f"held-out RMS at the joints: nominal {dg.rms_before_m * 1e3:.4f} mm → extended "
        f"{dg.rms_after_m * 1e3:.4f} mm, gain {100 * dg.gain:.0f} %"
    )
    console.print(f"unexplained: {dg.unexplained}")
    for w in written:
        console.print(f"wrote {w}")
