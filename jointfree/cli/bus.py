"""``jointfree bus scan|monitor``: which CANopen nodes answer, and what the traffic on a bus (or in a log) means."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import can
import canopen
from rich.console import Console
from rich.table import Table

from jointfree.cli.common import print_json
from jointfree.config import configs_dir, load_toml
from jointfree.errors import BusError, ConfigError, JointfreeError


# -- shared with jointfree.cli.drive ---------------------------------------------------------
def add_bus_arguments(p: argparse.ArgumentParser, *, required: bool = True) -> None:
    p.add_argument(
        "--interface",
        required=required,
        help="python-can interface: socketcan, pcan, kvaser, slcan, remote, virtual…",
    )
    p.add_argument(
        "--channel", required=required, help="interface channel, e.g. can0, PCAN_USBBUS1, a virtual name"
    )
    p.add_argument("--bitrate", type=int, help="bit/s (interfaces that set it, e.g. pcan, kvaser, slcan)")


def bus_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    kw: dict[str, Any] = {"interface": args.interface, "channel": args.channel}
    if getattr(args, "bitrate", None):
        if args.bitrate <= 0:
            raise ConfigError(
                "command line", "--bitrate", f"expected a positive bit rate, got {args.bitrate}"
            )
        kw["bitrate"] = args.bitrate
    return kw


def open_network(kw: dict[str, Any]) -> canopen.Network:
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.1
    try:
        net.connect(**kw)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise BusError(f"cannot open CAN bus {kw}: {exc}") from None
    return net


# -- register ---------------------------------------------------------------------------------
def register(sub: argparse._SubParsersAction) -> None:
    bus = sub.add_parser("bus", help="CANopen bus commissioning: scan nodes, decode traffic")
    bsub = bus.add_subparsers(dest="bus_command", metavar="scan|monitor", required=True)

    scan = bsub.add_parser(
        "scan", help="which node ids answer; device type 0x1000, identity 0x1018, matching EDS"
    )
    add_bus_arguments(scan)
    scan.add_argument("--timeout", type=float, default=0.5, help="seconds to wait for answers (default 0.5)")
    scan.add_argument("--eds-dir", action="append", default=[], help="extra folder of EDS/DCF files to match")
    scan.add_argument("--json", action="store_true", help="print JSON")
    scan.set_defaults(func=_scan)

    mon = bsub.add_parser(
        "monitor", help="decode live or logged CANopen traffic (NMT, SYNC, PDO, SDO, EMCY, heartbeat)"
    )
    add_bus_arguments(mon, required=False)
    mon.add_argument(
        "--log", help="read this log instead of a bus (.asc .blf .csv .db .log .trc, candump text)"
    )
    mon.add_argument("--duration", type=float, help="live: stop after this many seconds")
    mon.add_argument("--count", type=int, help="stop after this many frames")
    mon.add_argument(
        "--save", help="live: also write the raw frames to this log file (python-can format by suffix)"
    )
    mon.add_argument(
        "--json", action="store_true", help="print JSON (one object with all frames and a summary)"
    )
    mon.set_defaults(func=_monitor)


# -- scan -------------------------------------------------------------------------------------
def _identity_of_dictionary(path: Path) -> dict[str, int | None]:
    od = canopen.import_od(str(path), 1)

    def val(index: int, sub: int | None) -> int | None:
        if index not in od:
            return None
        entry: Any = od[index]
        obj: Any = entry if sub is None else entry.get(sub) if hasattr(entry, "get") else None
        if obj is None or not hasattr(obj, "value"):
            return None
        v = obj.value if obj.value is not None else obj.default
        return int(v) if isinstance(v, int) else None

    return {"device_type": val(0x1000, None), "vendor": val(0x1018, 1), "product": val(0x1018, 2)}


def known_dictionaries(eds_dirs: list[str]) -> list[dict[str, Any]]:
    """Every EDS/DCF the scan can match: the shipped drive types' and the files in configs/eds/ and eds_dirs."""
    from jointfree.drivers.canopen_bank import resolve_eds

    seen: dict[Path, dict[str, Any]] = {}
    for toml in sorted((configs_dir() / "drives").glob("*.toml")):
        try:
            root = load_toml(toml)
            if root.data.get("protocol") != "canopen" or "eds" not in root.data:
                continue
            path = resolve_eds(str(root.data["eds"]), relative_to=toml.parent, eds_dirs=eds_dirs)
        except ConfigError:
            continue  # a drive type whose dictionary is not here cannot match
        seen.setdefault(path.resolve(), {"file": str(path), "drive_types": []})["drive_types"].append(
            toml.stem
        )
    for folder in [configs_dir() / "eds", *map(Path, eds_dirs)]:
        for path in sorted(
            [*folder.glob("*.eds"), *folder.glob("*.dcf"), *folder.glob("*.EDS"), *folder.glob("*.DCF")]
        ):
            seen.setdefault(path.resolve(), {"file": str(path), "drive_types": []})
    out = []
    for entry in seen.values():
        try:
            entry.update(_identity_of_dictionary(Path(entry["file"])))
        except Exception:  # an unreadable dictionary cannot match; the scan goes on
            continue
        out.append(entry)
    return out


def _upload_int(node: canopen.RemoteNode, index: int, sub: int) -> int | None:
    try:
        data = node.sdo.upload(index, sub)
    except (canopen.SdoAbortedError, canopen.SdoCommunicationError):
        return None
    return int.from_bytes(data[:4], "little")


def _scan(args: argparse.Namespace) -> int:
    if not 0 < args.timeout <= 30:
        raise ConfigError("command line", "--timeout", f"expected 0 < seconds <= 30, got {args.timeout}")
    kw = bus_kwargs(args)
    dictionaries = known_dictionaries(args.eds_dir)
    net = open_network(kw)
    nodes: list[dict[str, Any]] = []
    try:
        try:
            net.scanner.search()
        except can.CanError as exc:
            raise BusError(f"sending the scan requests failed: {exc}") from None
        time.sleep(args.timeout)  # answers arrive on the notifier thread
        for node_id in sorted(net.scanner.nodes):
            node = canopen.RemoteNode(node_id, canopen.ObjectDictionary())
            node.sdo.RESPONSE_TIMEOUT = max(0.05, args.timeout)
            net.add_node(node)
            device_type = _upload_int(node, 0x1000, 0)
            ident = {
                k: _upload_int(node, 0x1018, s)
                for k, s in (("vendor", 1), ("product", 2), ("revision", 3), ("serial", 4))
            }
            matches = [
                d
                for d in dictionaries
                if ident["vendor"] is not None
                and d["vendor"] == ident["vendor"]
                and d["product"] == ident["product"]
                and (d["device_type"] is None or device_type is None or d["device_type"] == device_type)
            ]
            nodes.append(
                {
                    "node": node_id,
                    "device_type": device_type,
                    "profile": None if device_type is None else device_type & 0xFFFF,
                    **ident,
                    "matches": [{"file": m["file"], "drive_types": m["drive_types"]} for m in matches],
                }
            )
    finally:
        net.disconnect()
    out = {"bus": kw, "nodes": nodes, "dictionaries_known": len(dictionaries)}
    if args.json:
        print_json(out)
        return 0 if nodes else 1
    console = Console()
    if not nodes:
        console.print(
            f"[yellow]no node answered on {kw['interface']}:{kw['channel']} within {args.timeout:g} s[/yellow]"
        )
        return 1
    table = Table(title=f"CANopen nodes on {kw['interface']}:{kw['channel']}")
    for col in (
        "node",
        "device type",
        "vendor",
        "product",
        "revision",
        "serial",
        "matching EDS / drive type",
    ):
        table.add_column(col)

    def hx(v: int | None) -> str:
        return "—" if v is None else f"0x{v:08X}"

    for n in nodes:
        prof = "" if n["profile"] is None else f" (CiA {n['profile']})"
        match = "; ".join(
            Path(m["file"]).name + (f" [{', '.join(m['drive_types'])}]" if m["drive_types"] else "")
            for m in n["matches"]
        )
        table.add_row(
            str(n["node"]),
            hx(n["device_type"]) + prof,
            hx(n["vendor"]),
            hx(n["product"]),
            hx(n["revision"]),
            hx(n["serial"]),
            match or "[yellow]none[/yellow]",
        )
    console.print(table)
    return 0


# -- monitor ----------------------------------------------------------------------------------
def _monitor(args: argparse.Namespace) -> int:
    from jointfree.drivers.can_monitor import CanopenDecoder, read_log

    if args.count is not None and args.count <= 0:
        raise ConfigError("command line", "--count", f"expected a positive count, got {args.count}")
    if args.duration is not None and args.duration <= 0:
        raise ConfigError("command line", "--duration", f"expected positive seconds, got {args.duration}")
    decoder = CanopenDecoder()
    console = Console(highlight=False)
    records: list[dict[str, Any]] = []
    n = 0

    def emit(d: Any) -> None:
        if args.json:
            records.append(d.to_dict())
            return
        ts = "" if d.timestamp_s is None else f"{d.timestamp_s:14.6f} "
        flag = f" [red]! {d.problem}[/red]" if d.problem else ""
        console.print(
            f"{ts}{d.direction:2} {d.can_id:03X} [{len(d.data)}] {d.data.hex(' '):23}  [bold]{d.service:12}[/bold] {d.text}{flag}"
        )

    if args.log:
        if args.interface or args.channel:
            raise ConfigError(
                "command line", "--log", "give either --log FILE or --interface/--channel, not both"
            )
        for frame in read_log(args.log):
            emit(
                decoder.decode(
                    frame.can_id,
                    frame.data,
                    frame.timestamp_s,
                    is_remote=frame.is_remote,
                    is_error=frame.is_error,
                    direction=frame.direction,
                )
            )
            n += 1
            if args.count and n >= args.count:
                break
    else:
        if not (args.interface and args.channel):
            raise ConfigError(
                "command line", "--interface", "give --interface and --channel for a live bus, or --log FILE"
            )
        if args.duration is None and args.count is None and args.json:
            raise ConfigError(
                "command line", "--duration", "a live --json capture needs --duration or --count to end"
            )
        kw = bus_kwargs(args)
        try:
            bus = can.Bus(**kw)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise BusError(f"cannot open CAN bus {kw}: {exc}") from None
        saver = can.Logger(args.save) if args.save else None
        start = time.monotonic()
        try:
            while True:
                remaining = None if args.duration is None else args.duration - (time.monotonic() - start)
                if remaining is not None and remaining <= 0:
                    break
                try:
                    msg = bus.recv(timeout=0.1 if remaining is None else min(0.1, remaining))
                except can.CanError as exc:
                    raise BusError(f"receiving from {kw['channel']}: {exc}") from None
                if msg is None:
                    continue
                if saver is not None:
                    saver(msg)
                emit(decoder.decode_message(msg))
                n += 1
                if args.count and n >= args.count:
                    break
        except KeyboardInterrupt:
            pass
        finally:
            if saver is not None:
                saver.stop()
            bus.shutdown()
    summary = decoder.summary()
    if args.json:
        print_json({"frames": records, "summary": summary})
        return 0
    rt = summary["sdo_round_trip_min_s"]
    extra = (
        ""
        if rt is None
        else f", SDO round trip {rt * 1e3:.2f}–{summary['sdo_round_trip_max_s'] * 1e3:.2f} ms"
    )
    console.print(f"{n} frames: " + ", ".join(f"{k} {v}" for k, v in summary["counts"].items()) + extra)
    return 0


__all__ = ["JointfreeError", "add_bus_arguments", "bus_kwargs", "open_network", "register"]
