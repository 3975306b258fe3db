"""``jointfree sim``: the whole joint-free loop on the simulator — and ``sim serve`` / ``sim render``.

``jointfree sim [options]`` runs camera → vision → law → CANopen drives on the virtual clock: a simulated
camera (rendered images by default, or geometric features) looks at a plant with actuator friction, the
production CiA 402 bank talks to simulated drives on a python-can virtual channel, the supervisor watches.
With no option it is the README's main job: the hexapod, pose servoing, rendered camera, friction, a live
progress line, a summary and plots. ``--inject KIND@T[:ARG]`` injects faults (issue 10). ``--model FILE``
puts another kinematic model in the controller (e.g. a calibrated robot file) while the world keeps
``--robot`` and its ``--truth``: ``jointfree sim --truth real --model calibrated.toml --law leg-edge``.

``jointfree sim serve …`` runs plant, drives and camera as a server process (loopback only) and
``jointfree sim render …`` writes one rendered frame; both belong to the simulator
(:mod:`jointfree.sim_backends.serve`, :mod:`jointfree.sim_backends.render_cli`).

Exit codes: 0 converged or ran to its end, 1 stopped for a safety reason, 2 bad input.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import importlib
import re
import sys
from pathlib import Path
from typing import Any

from jointfree.cli.common import parse_floats, print_json
from jointfree.errors import ConfigError

# Pose lists such as "-0.01,0,0.6" start with '-': let argparse take them as values, not options.
_NEGATIVE_LIST = re.compile(r"^-\.?\d[\d.,eE+\-]*$")


def _allow_negative_lists(p: argparse.ArgumentParser) -> None:
    p._negative_number_matcher = _NEGATIVE_LIST


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim",
        help="run the joint-free loop on the simulator (also: sim serve, sim render)",
        description=__doc__.split("\n\n")[1] if __doc__ else None,
    )
    _allow_negative_lists(p)
    add_sim_arguments(p)
    p.set_defaults(func=_run)
    actions = p.add_subparsers(dest="sim_action", metavar="[serve|render]")
    for name, module_name, adder, runner, help_text in (
        (
            "serve",
            "jointfree.sim_backends.serve",
            "add_serve_arguments",
            "run_serve",
            "serve plant, drives and camera to another process (127.0.0.1)",
        ),
        (
            "render",
            "jointfree.sim_backends.render_cli",
            "add_render_arguments",
            "run_render",
            "write one rendered camera frame",
        ),
    ):
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:
                continue  # that part of the simulator is not built yet
            raise
        sp = actions.add_parser(name, help=help_text)
        _allow_negative_lists(sp)
        getattr(module, adder)(sp)
        sp.set_defaults(func=getattr(module, runner))


def add_sim_arguments(p: argparse.ArgumentParser) -> None:
    from jointfree.control.runner import FAULT_KINDS, LAW_NAMES

    p.add_argument(
        "--robot",
        default="gough_stewart",
        help="the simulated robot: shipped name or TOML path (default: the hexapod); its joint limits are "
        "the plant's hard stops, its drives are simulated, the camera is placed for it",
    )
    p.add_argument(
        "--model",
        metavar="FILE",
        help="the controller's kinematic model, a robot name or TOML file — e.g. the calibrated file of "
        "`jointfree calibrate --out FILE` — while the world keeps --robot (and --truth); default: --robot",
    )
    p.add_argument(
        "--truth",
        metavar="TRUTH",
        help="the plant's TRUE geometry: nominal (default), real (the hexapod of "
        "shared/data/real/hexapod_geometry.json) or a robot TOML of the same kind; the true platform "
        "starts at --start",
    )
    p.add_argument("--law", default="pose", choices=LAW_NAMES, help="visual-servo law (default: pose)")
    p.add_argument(
        "--start", metavar="P", help="start pose components in the fixed frame, m and rad (comma list)"
    )
    p.add_argument("--target", metavar="P", help="target pose components (default: home)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--gain", type=float, metavar="G", help="constant gain λ, 1/s")
    g.add_argument("--adaptive", metavar="L0,LINF,K", help="adaptive gain λ∞ + (λ0 − λ∞)·exp(−k‖e‖)")
    p.add_argument(
        "--duration",
        type=float,
        default=10.0,
        metavar="S",
        help="longest run, s of simulated time (default 10)",
    )
    p.add_argument(
        "--camera",
        default="rendered",
        choices=("geometric", "rendered"),
        help="simulated camera (default rendered)",
    )
    p.add_argument(
        "--noise-px",
        type=float,
        default=0.0,
        metavar="N",
        help="geometric camera: round each leg edge's two image-border intersections to an N-px grid "
        "(paper 003 §5.1; 1 = the paper's 1 px rounding)",
    )
    p.add_argument("--pose-noise", metavar="M,RAD", help="pattern-pose noise σ (geometric camera), m and rad")
    p.add_argument(
        "--effects", metavar="FILE", help="actuator effects TOML (default: friction, a 0.2 mm/s deadband)"
    )
    p.add_argument("--seed", type=int, default=0, help="random seed: the same seed gives the same run")
    p.add_argument("--json", action="store_true", help="print the summary as JSON (no live line)")
    p.add_argument("--log", metavar="DIR", help="session folder (default: ./sessions/sim-<time>)")
    p.add_argument(
        "--plot", metavar="DIR", help="write figures into DIR (default without --json: <session>/plots)"
    )
    p.add_argument(
        "--inject",
        action="append",
        metavar="KIND@T[:ARG]",
        help="inject a fault at T s (repeatable); kinds: " + ", ".join(FAULT_KINDS),
    )


def sim_config_from_args(args: argparse.Namespace) -> Any:
    """The :class:`jointfree.control.runner.SimConfig` of the command line (validated)."""
    from jointfree.control.runner import SimConfig, parse_injections

    pose_noise = None
    if args.pose_noise:
        v = parse_floats(args.pose_noise, "--pose-noise", 2)
        if (v < 0).any():
            raise ConfigError("command line", "--pose-noise", f"expected σ ≥ 0, got {args.pose_noise!r}")
        pose_noise = (float(v[0]), float(v[1]))
    for name, value in (("--duration", args.duration), ("--noise-px", args.noise_px)):
        if not (value == value) or value < 0 or value == float("inf"):
            raise ConfigError("command line", name, f"expected a finite number ≥ 0, got {value}")
    if args.duration <= 0:
        raise ConfigError(
            "command line", "--duration", f"expected a positive number of seconds, got {args.duration}"
        )
    if args.gain is not None and not (0 < args.gain < float("inf")):
        raise ConfigError("command line", "--gain", f"expected a positive finite gain, got {args.gain}")
    return SimConfig(
        robot=args.robot,
        law=args.law,
        start=args.start,
        target=args.target,
        gain=args.gain,
        adaptive=args.adaptive,
        duration_s=float(args.duration),
        camera=args.camera,
        noise_px=float(args.noise_px),
        pose_noise=pose_noise,
        effects=args.effects,
        seed=int(args.seed),
        inject=parse_injections(args.inject),
        model=args.model,
        truth=args.truth,
    )


def default_session_dir(prefix: str) -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S-%f")
    return Path("sessions") / f"{prefix}-{stamp}"


def _run(args: argparse.Namespace) -> int:
    from jointfree.cli.report import plot_session, print_summary
    from jointfree.control.runner import run_sim
    from jointfree.control.session import read_session

    cfg = sim_config_from_args(args)
    session_dir = Path(args.log) if args.log else default_session_dir("sim")
    progress = None if args.json else LiveLine()
    try:
        outcome = run_sim(cfg, session_dir=session_dir, on_cycle=progress.update if progress else None)
    finally:
        if progress is not None:
            progress.close()
    summary = outcome.summary
    plot_dir = Path(args.plot) if args.plot else (None if args.json else session_dir / "plots")
    if plot_dir is not None:
        summary["plots"] = plot_session(read_session(session_dir), plot_dir)
    if args.json:
        print_json(summary)
    else:
        print_summary(summary, title=f"jointfree sim — session {session_dir}")
    if outcome.exit_code == 1:
        print(
            f"jointfree sim: stopped for a safety reason: {summary.get('stop_reason')}: {summary.get('stop_message')}",
            file=sys.stderr,
        )
    return outcome.exit_code


class LiveLine:
    """A rich live progress line: time, errors, gain, condition number, state."""

    def __init__(self) -> None:
        from rich.console import Console
        from rich.live import Live

        self.console = Console(stderr=True)
        self.live = Live("", console=self.console, refresh_per_second=8, transient=False)
        self.live.start()
        self.n = 0

    def update(self, rec: dict[str, Any]) -> None:
        self.n += 1
        if self.n % 5 and rec.get("state") == "running":
            return  # the terminal does not need every cycle
        pos = rec.get("position_error_m")
        rot = rec.get("orientation_error_rad")
        cond = rec.get("cond_law")
        gain = rec.get("gain")
        parts = [f"t={rec['t']:6.2f} s"]
        parts.append(f"pos err {pos * 1000:8.3f} mm" if isinstance(pos, float) else "pos err        —")
        parts.append(f"rot err {rot * 1000:7.2f} mrad" if isinstance(rot, float) else "rot err       —")
        if isinstance(gain, float):
            parts.append(f"λ={gain:5.2f}")
        if isinstance(cond, float):
            parts.append(f"cond={cond:7.1f}")
        state = rec.get("state")
        parts.append(
            f"[red]{rec.get('stop_reason')}[/red]" if state == "stopped" else "[green]running[/green]"
        )
        self.live.update("  ".join(parts))

    def close(self) -> None:
        self.live.stop()
