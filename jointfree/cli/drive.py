"""``jointfree drive status|enable|disable|jog --node N``: commission one CiA 402 drive.

Every command talks to a single node through the same :class:`jointfree.drivers.canopen_bank.CanopenBank`
the control loop uses. ``status`` only reads (statusword, mode, error code, identity — never a position
or a velocity). ``enable`` proves the drive follows the state machine, holds it enabled at zero velocity
for ``--hold`` seconds, then disables it again: once the command exits no master heartbeat keeps it
safe. ``jog`` refuses to run without an explicit ``--duration``, refuses a velocity above the drive
type's ``limits.max_velocity``, and always ends with halt + disable (also on Ctrl-C or an error).
"""

from __future__ import annotations

import argparse
from typing import Any

from rich.console import Console
from rich.table import Table

from jointfree.cli.bus import add_bus_arguments, bus_kwargs
from jointfree.cli.common import print_json
from jointfree.clock import WallClock
from jointfree.drivers import cia402
from jointfree.drivers.canopen_bank import CanAxis, CanopenBank, load_drive_type
from jointfree.errors import ConfigError, JointfreeError

MAX_JOG_DURATION_S = 60.0
JOG_RATE_HZ = 50.0


def register(sub: argparse._SubParsersAction) -> None:
    drive = sub.add_parser("drive", help="commission one CiA 402 drive: status, enable, disable, jog")
    dsub = drive.add_subparsers(dest="drive_command", metavar="status|enable|disable|jog", required=True)

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--node", type=int, required=True, help="CANopen node id, 1…127")
        p.add_argument(
            "--drive", required=True, help="drive type: shipped name in configs/drives/ or a TOML path"
        )
        p.add_argument(
            "--eds-dir", action="append", default=[], help="extra folder to find the drive's EDS/DCF in"
        )
        add_bus_arguments(p)
        p.add_argument("--sdo-timeout", type=float, default=0.3, help="seconds per SDO answer (default 0.3)")
        p.add_argument("--json", action="store_true", help="print JSON")

    st = dsub.add_parser(
        "status", help="read state, mode, error code and identity (reads nothing that moves)"
    )
    common(st)
    st.set_defaults(func=_status)

    en = dsub.add_parser("enable", help="enable (state machine to OPERATION ENABLED), hold, disable again")
    common(en)
    en.add_argument("--reset-fault", action="store_true", help="reset a FAULT first (deliberately)")
    en.add_argument(
        "--hold", type=float, default=0.0, help="seconds to stay enabled at zero velocity (default 0)"
    )
    en.set_defaults(func=_enable)

    di = dsub.add_parser("disable", help="velocity 0 and disable voltage")
    common(di)
    di.set_defaults(func=_disable)

    jog = dsub.add_parser("jog", help="run at --velocity for --duration seconds (both required), then stop")
    common(jog)
    jog.add_argument("--velocity", type=float, required=True, help="joint velocity, m/s (prismatic) or rad/s")
    jog.add_argument(
        "--duration", type=float, required=True, help=f"seconds, 0 < S <= {MAX_JOG_DURATION_S:g}"
    )
    jog.add_argument("--reset-fault", action="store_true", help="reset a FAULT first (deliberately)")
    jog.set_defaults(func=_jog)


def _bank(args: argparse.Namespace, clock: WallClock) -> CanopenBank:
    if not 1 <= args.node <= 127:
        raise ConfigError("command line", "--node", f"expected a node id 1…127, got {args.node}")
    if not 0 < args.sdo_timeout <= 10:
        raise ConfigError(
            "command line", "--sdo-timeout", f"expected 0 < seconds <= 10, got {args.sdo_timeout}"
        )
    dt = load_drive_type(args.drive, eds_dirs=args.eds_dir)
    axis = CanAxis(node_id=args.node, drive=dt, scaling=dt.scaling, max_velocity_si=dt.max_velocity_si)
    return CanopenBank([axis], clock, sdo_timeout_s=args.sdo_timeout, **bus_kwargs(args))


def _report(args: argparse.Namespace, out: dict[str, Any], title: str) -> int:
    if args.json:
        print_json(out)
        return 0
    table = Table(title=title, show_header=False)
    table.add_column("key")
    table.add_column("value")
    for k, v in out.items():
        if isinstance(v, dict):
            v = ", ".join(f"{a}={b}" for a, b in v.items())
        table.add_row(k, str(v))
    Console().print(table)
    return 0


def _health_dict(bank: CanopenBank) -> dict[str, Any]:
    h = bank.health().to_dict()
    ax: dict[str, Any] = h["axes"][0]  # type: ignore[index]
    return {k: ax[k] for k in ("state", "fault", "fault_code", "nmt_state", "heartbeat_age_s", "last_emcy")}


def _status(args: argparse.Namespace) -> int:
    clock = WallClock()
    bank = _bank(args, clock)
    try:
        od = bank.axes[0].drive.eds
        sw = int(bank.sdo_read(0, cia402.STATUSWORD))
        bits = cia402.decode_statusword(sw)
        out: dict[str, Any] = {
            "node": args.node,
            "drive": bank.axes[0].drive.name,
            "eds": str(od),
            "statusword": f"0x{sw:04X}",
            "state": bits.state_name,
            "warning": bits.warning,
            "remote": bits.remote,
            "target_reached": bits.target_reached,
            "internal_limit_active": bits.internal_limit_active,
        }
        device_type = int(bank.sdo_read(0, 0x1000))
        out["device_type"] = f"0x{device_type:08X} (CiA {device_type & 0xFFFF})"
        odict = bank._axes[0].node.object_dictionary
        if cia402.MODES_OF_OPERATION_DISPLAY in odict:
            mode = int(bank.sdo_read(0, cia402.MODES_OF_OPERATION_DISPLAY))
            out["mode_display"] = mode
        if cia402.ERROR_CODE in odict:
            out["error_code"] = f"0x{int(bank.sdo_read(0, cia402.ERROR_CODE)):04X}"
        if 0x1001 in odict:
            out["error_register"] = f"0x{int(bank.sdo_read(0, 0x1001)):02X}"
        if 0x1018 in odict:
            ident = {}
            for sub, name in ((1, "vendor"), (2, "product"), (3, "revision"), (4, "serial")):
                if sub in odict[0x1018]:  # type: ignore[operator]
                    ident[name] = f"0x{int(bank.sdo_read(0, 0x1018, sub)):08X}"
            out["identity"] = ident
        return _report(args, out, f"node {args.node} ({bank.axes[0].drive.name})")
    finally:
        bank.close()


def _enable(args: argparse.Namespace) -> int:
    if not 0 <= args.hold <= MAX_JOG_DURATION_S:
        raise ConfigError("command line", "--hold", f"expected 0…{MAX_JOG_DURATION_S:g} s, got {args.hold}")
    clock = WallClock()
    bank = _bank(args, clock)
    try:
        try:
            bank.enable(reset_faults=args.reset_fault)
            enabled = _health_dict(bank)
            end = clock.now() + args.hold
            while clock.now() < end:
                bank.halt()  # zero velocity, keeps the master heartbeat going
                clock.sleep_until(min(end, clock.now() + 1.0 / JOG_RATE_HZ))
        finally:
            bank.disable()
        out = {
            "node": args.node,
            "enabled": enabled,
            "after_disable": _health_dict(bank),
            "held_s": args.hold,
        }
        return _report(args, out, f"node {args.node}: enabled, then disabled")
    finally:
        bank.close()


def _disable(args: argparse.Namespace) -> int:
    clock = WallClock()
    bank = _bank(args, clock)
    try:
        bank.configure()
        bank.disable()
        return _report(args, {"node": args.node, **_health_dict(bank)}, f"node {args.node}: disabled")
    finally:
        bank.close()


def _jog(args: argparse.Namespace) -> int:
    if not 0 < args.duration <= MAX_JOG_DURATION_S:
        raise ConfigError(
            "command line",
            "--duration",
            f"expected 0 < seconds <= {MAX_JOG_DURATION_S:g}, got {args.duration}",
        )
    dt = load_drive_type(args.drive, eds_dirs=args.eds_dir)
    cap = dt.max_velocity_si
    unit = dt.scaling.joint_unit
    if cap is None:
        raise ConfigError(
            dt.source, "limits.max_velocity", "missing: jog needs a velocity cap for this drive type"
        )
    if not abs(args.velocity) <= cap:
        raise ConfigError(
            "command line",
            "--velocity",
            f"|{args.velocity:g}| {unit} exceeds the cap {cap:g} {unit} of drive type {dt.name} (limits.max_velocity)",
        )
    clock = WallClock()
    bank = _bank(args, clock)
    cycles = 0
    try:
        try:
            bank.enable(reset_faults=args.reset_fault)
            import numpy as np

            q = np.array([args.velocity])
            t0 = clock.now()
            end = t0 + args.duration
            while clock.now() < end:
                bank.set_velocities(q)
                cycles += 1
                clock.sleep_until(min(end, t0 + cycles / JOG_RATE_HZ))
        finally:
            # Always stop, whatever happened (Ctrl-C, a fault): zero velocity, then power off.
            try:
                bank.halt()
            finally:
                bank.disable()
        out = {
            "node": args.node,
            "velocity": args.velocity,
            "unit": unit,
            "drive_raw": dt.scaling.joint_to_drive(args.velocity),
            "drive_unit": dt.scaling.unit,
            "duration_s": args.duration,
            "cycles": cycles,
            "after": _health_dict(bank),
        }
        return _report(args, out, f"node {args.node}: jogged")
    finally:
        bank.close()


__all__ = ["JointfreeError", "register"]
