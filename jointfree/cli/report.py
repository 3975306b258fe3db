"""``jointfree report SESSION [--plot DIR] [--json] [--csv FILE]``: read a recorded session back.

Prints the run's summary (or, for a session a crash cut short, what the cycles say), and with ``--plot``
writes figures like the papers': the errors vs time (paper 000 Figs 6, 8, 9: translation error on top,
rotation error below), the commanded joint velocities, and the platform's Cartesian trajectory (the
screw path of pose servoing). ``--csv`` exports the session in the diagnosis CSV of issue 9.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from jointfree.cli.common import print_json
from jointfree.control.session import Session, read_session, session_to_diagnosis_csv, summarize_cycles
from jointfree.errors import DataError

SUMMARY_ORDER = (
    "robot",
    "law",
    "converged",
    "final_position_error_m",
    "final_orientation_error_rad",
    "time_to_converge_s",
    "cycles",
    "max_condition_number",
    "stop_reason",
    "stop_message",
    "fault_time_s",
    "stop_time_s",
    "stop_latency_s",
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report",
        help="summarize a recorded session and plot it",
        description="Read a session folder (config.toml, cycles.jsonl, can.log, summary.json) back.",
    )
    p.add_argument("session", help="session folder (written by jointfree sim/servo --log DIR)")
    p.add_argument("--plot", metavar="DIR", help="write the figures (PNG) into DIR")
    p.add_argument("--csv", metavar="FILE", help="also export the diagnosis CSV (t, qdot_cmd_1..n, x..rz)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_run)


def session_summary(session: Session) -> dict[str, Any]:
    """The summary of a session: summary.json when the run finished, else rebuilt from its cycles."""
    rebuilt = summarize_cycles(session)
    out: dict[str, Any] = dict(session.summary) if session.summary is not None else {}
    if session.summary is None:
        out.update(rebuilt)
        robot = session.config.get("robot", {})
        law = session.config.get("law", {})
        out["robot"] = robot.get("name") if isinstance(robot, dict) else robot
        out["law"] = law.get("name") if isinstance(law, dict) else law
        out["complete"] = False
    else:
        out.setdefault("complete", True)
    out["cycles_logged"] = len(session.cycles)
    out["can_frames_logged"] = sum(1 for _ in session.can_messages())
    out["notes"] = session.notes
    return out


def _run(args: argparse.Namespace) -> int:
    session = read_session(args.session)
    summary = session_summary(session)
    written: list[str] = []
    if args.plot:
        written = plot_session(session, Path(args.plot))
        summary["plots"] = written
    if args.csv:
        summary["csv_rows"] = session_to_diagnosis_csv(session.folder, args.csv)
    if args.json:
        print_json(summary)
        return 0
    print_summary(summary, title=f"session {session.folder}")
    return 0


def print_summary(summary: dict[str, Any], *, title: str) -> None:
    """A rich table of the summary's main keys (then any other keys)."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title, show_header=False)
    table.add_column("key", style="bold")
    table.add_column("value")
    keys = [k for k in SUMMARY_ORDER if k in summary] + [
        k for k in summary if k not in SUMMARY_ORDER and k not in ("notes", "plots", "events")
    ]
    for k in keys:
        table.add_row(k, _fmt(summary[k]))
    console = Console()
    console.print(table)
    for note in summary.get("notes", []) or []:
        console.print(f"[yellow]note:[/yellow] {note}")
    for p in summary.get("plots", []) or []:
        console.print(f"plot: {p}")


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, list) and len(v) > 8:
        return f"[{len(v)} items]"
    return str(v)


# --------------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------------
def plot_session(session: Session, out_dir: Path) -> list[str]:
    """Write errors.png, joint_velocities.png and trajectory.png into ``out_dir``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not session.cycles:
        raise DataError(f"{session.folder}: no cycles to plot")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"{out_dir}: cannot create the plot folder: {exc}") from None
    t = session.column("t")
    t = t - t[0]
    stop_t = next(
        (c["t"] - session.cycles[0]["t"] for c in session.cycles if c.get("state") == "stopped"), None
    )
    robot = session.config.get("robot", {})
    law = session.config.get("law", {})
    label = f"{robot.get('name', '?') if isinstance(robot, dict) else robot} — {law.get('name', '?') if isinstance(law, dict) else law}"
    paths: list[str] = []

    def mark_stop(ax: Any) -> None:
        if stop_t is not None:
            ax.axvline(stop_t, color="red", lw=0.8, ls="--", label="stop")

    # Errors vs time (paper 000 Figs 6, 8, 9): translation (m) on top, rotation (rad) below.
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    pos, rot = session.column("position_error_m"), session.column("orientation_error_rad")
    tpos, trot = session.column("true_position_error_m"), session.column("true_orientation_error_rad")
    ax1.plot(t, pos, label="measured")
    ax2.plot(t, rot, label="measured")
    if np.any(np.isfinite(tpos)):
        ax1.plot(t, tpos, lw=0.8, label="true (simulator)")
        ax2.plot(t, trot, lw=0.8, label="true (simulator)")
    ax1.set_ylabel("position error (m)")
    ax2.set_ylabel("orientation error (rad)")
    ax2.set_xlabel("time (s)")
    for ax in (ax1, ax2):
        mark_stop(ax)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    ax1.set_title(f"errors — {label}")
    fig.tight_layout()
    paths.append(_save(fig, out_dir / "errors.png"))
    plt.close(fig)

    # Commanded joint velocities.
    qd = session.column("qdot_cmd")
    fig, ax = plt.subplots(figsize=(7, 4))
    if qd.ndim == 2:
        for i in range(qd.shape[1]):
            ax.plot(t, qd[:, i], lw=1.0, label=f"q̇{i + 1}")
    mark_stop(ax)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("commanded joint velocity (m/s or rad/s)")
    ax.set_title(f"joint velocities — {label}")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8, ncol=2)
    fig.tight_layout()
    paths.append(_save(fig, out_dir / "joint_velocities.png"))
    plt.close(fig)

    # Cartesian trajectory of the platform (measured, and the truth in simulation).
    pose = session.column("pose")
    true_pose = session.column("true_pose")
    fig = plt.figure(figsize=(6.5, 5.5))
    planar = (
        pose.ndim == 2 and np.all(np.nan_to_num(pose[:, 2]) == 0) and np.all(np.nan_to_num(pose[:, 3:5]) == 0)
    )
    if planar:
        ax = fig.add_subplot(111)
        for P, name, style in ((pose, "measured", "-"), (true_pose, "true", ":")):
            if P.ndim == 2 and np.any(np.isfinite(P)):
                ax.plot(P[:, 0], P[:, 1], style, label=name)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal", adjustable="datalim")
    else:
        ax = fig.add_subplot(111, projection="3d")
        for P, name, style in ((pose, "measured", "-"), (true_pose, "true", ":")):
            if P.ndim == 2 and np.any(np.isfinite(P)):
                ax.plot(P[:, 0], P[:, 1], P[:, 2], style, label=name)
        ok = pose.ndim == 2 and np.any(np.all(np.isfinite(pose[:, :3]), axis=1))
        if ok:
            finite = pose[np.all(np.isfinite(pose[:, :3]), axis=1)]
            ax.scatter(*finite[0, :3], color="green", label="start")
            ax.scatter(*finite[-1, :3], color="red", label="end")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
    ax.set_title(f"platform trajectory — {label}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(_save(fig, out_dir / "trajectory.png"))
    plt.close(fig)
    return paths


def _save(fig: Any, path: Path) -> str:
    try:
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise DataError(f"{path}: cannot write the figure: {exc}") from None
    return str(path)
