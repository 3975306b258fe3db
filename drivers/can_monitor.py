"""Decoding CANopen traffic (live or logged) into readable records: NMT, SYNC, EMCY, TIME, PDO, SDO,
heartbeat / node guarding, LSS.

:class:`CanopenDecoder` is stateful on purpose: it learns PDO mappings from the SDO writes it sees (a
master configuring 0x1600/0x1A00 explains the PDOs that follow), starts from the CiA 402 predefined
mapping (TPDO1 = statusword, RPDO1 = controlword [+ target velocity, as this project maps it]), and pairs
SDO requests with their answers to report round-trip times. Malformed frames are decoded as far as
they go and flagged (``problem``), never raised: a monitor must survive any traffic.

Expedited SDO answers carry garbage in their unused bytes on real drives (see
``../shared/data/real/can_traces/``); only the bytes the command specifier declares valid are decoded.

Logs: every format python-can's :class:`can.LogReader` reads (.asc .blf .csv .db .log .trc .mf4), plus the
two text forms found in bug reports — ``candump`` screen output (``(0.000) TX 603 [8] 40 41 60 …`` or
``can0 603 [8] 40 41 …``, with optional ``-> notes``) and a CSV with ``can_id`` and ``data_hex`` columns.
"""

from __future__ import annotations

import csv
import re
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
from canopen.emcy import EmcyError
from canopen.sdo.exceptions import SdoAbortedError

from jointfree.drivers import cia402
from jointfree.errors import DataError

NMT_COMMANDS = {
    0x01: "start (operational)",
    0x02: "stop",
    0x80: "enter pre-operational",
    0x81: "reset node",
    0x82: "reset communication",
}
NMT_STATES = {0x00: "boot-up", 0x04: "stopped", 0x05: "operational", 0x7F: "pre-operational"}

# Objects worth naming, with their type (struct format, little endian) where it matters for decoding.
KNOWN_OBJECTS: dict[int, tuple[str, str]] = {
    0x1000: ("device type", "I"),
    0x1001: ("error register", "B"),
    0x1008: ("device name", ""),
    0x1016: ("consumer heartbeat time", "I"),
    0x1017: ("producer heartbeat time", "H"),
    0x1018: ("identity", "I"),
    0x6040: ("controlword", "H"),
    0x6041: ("statusword", "H"),
    0x603F: ("error code", "H"),
    0x605A: ("quick stop option code", "h"),
    0x6060: ("modes of operation", "b"),
    0x6061: ("modes of operation display", "b"),
    0x6063: ("position actual value (internal)", "i"),
    0x6064: ("position actual value", "i"),
    0x6069: ("velocity sensor actual value", "i"),
    0x606C: ("velocity actual value", "i"),
    0x6083: ("profile acceleration", "I"),
    0x6084: ("profile deceleration", "I"),
    0x60FF: ("target velocity", "i"),
    0x6502: ("supported drive modes", "I"),
}
for _i in range(4):
    KNOWN_OBJECTS[0x1400 + _i] = (f"RPDO{_i + 1} communication", "I")
    KNOWN_OBJECTS[0x1600 + _i] = (f"RPDO{_i + 1} mapping", "I")
    KNOWN_OBJECTS[0x1800 + _i] = (f"TPDO{_i + 1} communication", "I")
    KNOWN_OBJECTS[0x1A00 + _i] = (f"TPDO{_i + 1} mapping", "I")
MODE_NAMES = {
    1: "profile position",
    3: "profile velocity",
    4: "profile torque",
    6: "homing",
    7: "interpolated position",
    8: "cyclic synchronous position",
    9: "cyclic synchronous velocity",
    10: "cyclic synchronous torque",
}


@dataclass
class Decoded:
    """One decoded frame.

    Attributes:
        timestamp_s: the log's or the bus's timestamp, s (None if the log had none).
        can_id: 11-bit identifier; data: payload bytes.
        service: ``NMT SYNC EMCY TIME TPDOn RPDOn SDO-request SDO-response HEARTBEAT GUARD LSS
            ERROR-FRAME UNKNOWN``.
        node: the node it concerns (None for broadcast services).
        text: one-line human description.
        fields: decoded values (index, subindex, value, state, code…) for machines (``--json``).
        problem: why the frame is malformed, or "" when it is well formed.
    """

    timestamp_s: float | None
    can_id: int
    data: bytes
    service: str
    node: int | None
    text: str
    fields: dict[str, Any] = field(default_factory=dict)
    problem: str = ""
    direction: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {
            "timestamp_s": self.timestamp_s,
            "can_id": f"0x{self.can_id:03X}",
            "data": self.data.hex(" "),
            "service": self.service,
            "node": self.node,
            "text": self.text,
            "fields": self.fields,
            "problem": self.problem,
        }


def object_name(index: int) -> str:
    return KNOWN_OBJECTS.get(index, (f"0x{index:04X}", ""))[0]


def _describe_value(index: int, value: int) -> str:
    if index == cia402.STATUSWORD:
        return f"0x{value:04X} = {cia402.decode_statusword(value).state_name}"
    if index == cia402.CONTROLWORD:
        cmd = cia402.decode_controlword(value)
        return f"0x{value:04X} = {cmd.name if cmd else 'no command'}"
    if index in (cia402.MODES_OF_OPERATION, cia402.MODES_OF_OPERATION_DISPLAY):
        return f"{value} = {MODE_NAMES.get(value, 'unknown mode')}"
    if index in (0x1600, 0x1601, 0x1602, 0x1603, 0x1A00, 0x1A01, 0x1A02, 0x1A03) and value > 0xFF:
        return f"0x{value:08X} = {object_name(value >> 16)}:{(value >> 8) & 0xFF} ({value & 0xFF} bits)"
    return f"{value} (0x{value & 0xFFFFFFFF:X})"


def _decode_int(index: int, raw: bytes) -> int:
    fmt = KNOWN_OBJECTS.get(index, ("", ""))[1]
    if fmt and struct.calcsize("<" + fmt) == len(raw):
        return int(struct.unpack("<" + fmt, raw)[0])
    return int.from_bytes(raw, "little", signed=False)


@dataclass
class _PdoEntry:
    index: int
    subindex: int
    bits: int


class CanopenDecoder:
    """Stateful decoder of a CANopen bus. Feed frames in order with :meth:`decode`."""

    def __init__(self) -> None:
        # node → PDO key ("TPDO1") → mapping; starts from the CiA 402 predefined connection set.
        self.mappings: dict[int, dict[str, list[_PdoEntry]]] = {}
        self._pending_sdo: dict[int, tuple[float | None, int, int]] = {}
        self.sdo_round_trips_s: list[float] = []
        self.counts: dict[str, int] = {}

    # -- public --------------------------------------------------------------------------------
    def decode(
        self,
        can_id: int,
        data: bytes,
        timestamp_s: float | None = None,
        *,
        is_remote: bool = False,
        is_error: bool = False,
        direction: str = "",
    ) -> Decoded:
        data = bytes(data)
        d = self._decode(can_id, data, timestamp_s, is_remote, is_error)
        d.direction = direction
        self.counts[d.service] = self.counts.get(d.service, 0) + 1
        if d.problem:
            self.counts["malformed"] = self.counts.get("malformed", 0) + 1
        return d

    def decode_message(self, msg: can.Message) -> Decoded:
        return self.decode(
            msg.arbitration_id,
            bytes(msg.data),
            msg.timestamp,
            is_remote=msg.is_remote_frame,
            is_error=msg.is_error_frame,
            direction="RX" if msg.is_rx else "TX",
        )

    def summary(self) -> dict[str, Any]:
        rt = sorted(self.sdo_round_trips_s)
        return {
            "counts": dict(sorted(self.counts.items())),
            "sdo_round_trips": len(rt),
            "sdo_round_trip_min_s": rt[0] if rt else None,
            "sdo_round_trip_max_s": rt[-1] if rt else None,
            "sdo_round_trip_median_s": rt[len(rt) // 2] if rt else None,
        }

    # -- services ------------------------------------------------------------------------------
    def _decode(self, can_id: int, data: bytes, ts: float | None, remote: bool, error: bool) -> Decoded:
        if error:
            return Decoded(ts, can_id, data, "ERROR-FRAME", None, "CAN error frame", problem="error frame")
        if can_id > 0x7FF:
            return Decoded(ts, can_id, data, "UNKNOWN", None, f"29-bit id 0x{can_id:08X} (not CANopen)")
        fn, node = can_id & 0x780, can_id & 0x7F
        if can_id == 0x000:
            return self._nmt(ts, data)
        if can_id == 0x080:
            text = "SYNC" + (f" counter {data[0]}" if len(data) == 1 else "")
            problem = f"SYNC with {len(data)} bytes (0 or 1 expected)" if len(data) > 1 else ""
            return Decoded(
                ts, can_id, data, "SYNC", None, text, {"counter": data[0] if data else None}, problem
            )
        if fn == 0x080 and node:
            return self._emcy(ts, can_id, node, data)
        if can_id == 0x100:
            return Decoded(ts, can_id, data, "TIME", None, "TIME stamp")
        if can_id in (0x7E4, 0x7E5):
            return Decoded(
                ts, can_id, data, "LSS", None, "LSS " + ("response" if can_id == 0x7E4 else "request")
            )
        if fn in (0x180, 0x280, 0x380, 0x480) and node:
            return self._pdo(ts, can_id, node, f"TPDO{(fn - 0x180) // 0x100 + 1}", data, remote)
        if fn in (0x200, 0x300, 0x400, 0x500) and node:
            return self._pdo(ts, can_id, node, f"RPDO{(fn - 0x200) // 0x100 + 1}", data, remote)
        if fn == 0x580 and node:
            return self._sdo(ts, can_id, node, data, response=True)
        if fn == 0x600 and node:
            return self._sdo(ts, can_id, node, data, response=False)
        if fn == 0x700 and node:
            if remote:
                return Decoded(ts, can_id, data, "GUARD", node, f"node {node}: node guarding request")
            if len(data) != 1:
                return Decoded(
                    ts,
                    can_id,
                    data,
                    "HEARTBEAT",
                    node,
                    f"node {node}: heartbeat",
                    problem=f"{len(data)} bytes (1 expected)",
                )
            state = data[0] & 0x7F
            name = NMT_STATES.get(state, f"unknown state {state}")
            return Decoded(
                ts, can_id, data, "HEARTBEAT", node, f"node {node}: heartbeat {name}", {"state": name}
            )
        return Decoded(
            ts, can_id, data, "UNKNOWN", node or None, f"id 0x{can_id:03X}: not a CANopen predefined id"
        )

    def _nmt(self, ts: float | None, data: bytes) -> Decoded:
        if len(data) != 2:
            return Decoded(ts, 0, data, "NMT", None, "NMT", problem=f"{len(data)} bytes (2 expected)")
        cmd, node = data[0], data[1]
        what = NMT_COMMANDS.get(cmd, f"unknown command 0x{cmd:02X}")
        target = "all nodes" if node == 0 else f"node {node}"
        return Decoded(
            ts,
            0,
            data,
            "NMT",
            node or None,
            f"NMT {what} → {target}",
            {"command": what, "target": node},
            "" if cmd in NMT_COMMANDS else "unknown NMT command",
        )

    def _emcy(self, ts: float | None, can_id: int, node: int, data: bytes) -> Decoded:
        if len(data) != 8:
            return Decoded(
                ts,
                can_id,
                data,
                "EMCY",
                node,
                f"node {node}: EMCY",
                problem=f"{len(data)} bytes (8 expected)",
            )
        code, register, vendor = struct.unpack("<HB5s", data)
        desc = EmcyError(code, register, vendor, 0.0).get_desc()
        text = (
            f"node {node}: EMCY 0x{code:04X} {desc}, error register 0x{register:02X}, data {vendor.hex(' ')}"
        )
        if code & 0xFF00 == 0:
            text = f"node {node}: EMCY error reset / no error"
        return Decoded(
            ts,
            can_id,
            data,
            "EMCY",
            node,
            text,
            {"code": code, "register": register, "description": desc, "data": vendor.hex()},
        )

    def _pdo(self, ts: float | None, can_id: int, node: int, key: str, data: bytes, remote: bool) -> Decoded:
        if remote:
            return Decoded(ts, can_id, data, key, node, f"node {node}: {key} remote request")
        mapping = self.mappings.get(node, {}).get(key)
        if mapping is None:
            mapping = self._default_mapping(key, len(data))
        values: dict[str, Any] = {}
        parts = []
        bit = 0
        problem = ""
        payload = int.from_bytes(data, "little")
        for e in mapping:
            if bit + e.bits > 8 * len(data):
                problem = f"{len(data)} bytes, mapping needs {(bit + e.bits + 7) // 8}"
                break
            raw = (payload >> bit) & ((1 << e.bits) - 1)
            bit += e.bits
            fmt = KNOWN_OBJECTS.get(e.index, ("", ""))[1]
            if fmt and fmt.islower() and raw >= 1 << (e.bits - 1):
                raw -= 1 << e.bits
            name = object_name(e.index)
            values[name] = raw
            if e.index == cia402.STATUSWORD:
                values["state"] = cia402.decode_statusword(raw).state_name
            parts.append(f"{name} {_describe_value(e.index, raw)}")
        text = f"node {node}: {key} " + (", ".join(parts) if parts else data.hex(" "))
        return Decoded(ts, can_id, data, key, node, text, values, problem)

    @staticmethod
    def _default_mapping(key: str, length: int) -> list[_PdoEntry]:
        # CiA 402 predefined mapping; RPDO1 of 6 bytes is this project's controlword + target velocity.
        if key == "TPDO1" and length >= 2:
            return [_PdoEntry(cia402.STATUSWORD, 0, 16)]
        if key == "RPDO1" and length == 6:
            return [_PdoEntry(cia402.CONTROLWORD, 0, 16), _PdoEntry(cia402.TARGET_VELOCITY, 0, 32)]
        if key == "RPDO1" and length >= 2:
            return [_PdoEntry(cia402.CONTROLWORD, 0, 16)]
        return []

    def _learn(self, node: int, index: int, subindex: int, value: int) -> None:
        """Track PDO mapping writes (0x1600–0x1603, 0x1A00–0x1A03) to decode later PDOs."""
        if 0x1600 <= index <= 0x1603:
            key = f"RPDO{index - 0x1600 + 1}"
        elif 0x1A00 <= index <= 0x1A03:
            key = f"TPDO{index - 0x1A00 + 1}"
        else:
            return
        maps = self.mappings.setdefault(node, {})
        entries = maps.setdefault(key, [])
        if subindex == 0:
            del entries[value:]
        elif value >> 16:
            while len(entries) < subindex:
                entries.append(_PdoEntry(0, 0, 0))
            entries[subindex - 1] = _PdoEntry(value >> 16, (value >> 8) & 0xFF, value & 0xFF)

    def _sdo(self, ts: float | None, can_id: int, node: int, data: bytes, *, response: bool) -> Decoded:
        service = "SDO-response" if response else "SDO-request"
        if len(data) < 4:
            return Decoded(
                ts,
                can_id,
                data,
                service,
                node,
                f"node {node}: {service}",
                problem=f"{len(data)} bytes (8 expected)",
            )
        problem = "" if len(data) == 8 else f"{len(data)} bytes (8 expected)"
        cs = data[0]
        index, sub = struct.unpack_from("<HB", data, 1)
        where = f"0x{index:04X}:{sub} {object_name(index)}"
        fields: dict[str, Any] = {"index": index, "subindex": sub, "object": object_name(index)}
        top = cs >> 5
        if top == 4:  # abort, both directions
            code = struct.unpack_from("<I", data.ljust(8, b"\0"), 4)[0]
            fields["abort_code"] = code
            text = f"node {node}: SDO abort {where}: 0x{code:08X} {SdoAbortedError.CODES.get(code, 'unknown abort code')}"
            self._answered(node, ts)
            return Decoded(ts, can_id, data, service, node, text, fields, problem)
        if not response:
            if top == 1:  # initiate download
                expedited, sized = bool(cs & 0x02), bool(cs & 0x01)
                if expedited:
                    n = 4 - ((cs >> 2) & 3) if sized else 4
                    raw = data[4 : 4 + n]
                    value = _decode_int(index, raw)
                    fields["value"] = value
                    self._learn(node, index, sub, value)
                    text = f"node {node}: SDO write {where} = {_describe_value(index, value)}"
                else:
                    text = f"node {node}: SDO write {where} (segmented)"
            elif top == 2:
                text = f"node {node}: SDO read {where}"
            elif top in (0, 3):
                return Decoded(ts, can_id, data, service, node, f"node {node}: SDO segment", {}, problem)
            else:
                text = f"node {node}: SDO block transfer / command 0x{cs:02X} {where}"
            fields["kind"] = {1: "write", 2: "read"}.get(top, "other")
            self._pending_sdo[node] = (ts, index, sub)
            return Decoded(ts, can_id, data, service, node, text, fields, problem)
        # responses
        if top == 3:  # initiate download response
            text = f"node {node}: SDO write {where} done"
        elif top == 2:  # initiate upload response
            if cs & 0x02:
                # Expedited: only 4 − n bytes are valid; the rest may be garbage on real drives.
                n = 4 - ((cs >> 2) & 3) if cs & 0x01 else 4
                raw = data[4 : 4 + n]
                value = _decode_int(index, raw)
                fields["value"] = value
                if index == cia402.STATUSWORD:
                    fields["state"] = cia402.decode_statusword(value).state_name
                ignored = data[4 + n :]
                if any(ignored):
                    fields["ignored_bytes"] = ignored.hex(" ")
                text = f"node {node}: SDO read {where} = {_describe_value(index, value)}"
            else:
                size = struct.unpack_from("<I", data.ljust(8, b"\0"), 4)[0] if cs & 0x01 else None
                text = f"node {node}: SDO read {where}: segmented, {size} bytes follow"
        elif top in (0, 1):
            return Decoded(ts, can_id, data, service, node, f"node {node}: SDO segment response", {}, problem)
        else:
            text = f"node {node}: SDO block transfer response 0x{cs:02X} {where}"
        pending = self._pending_sdo.get(node)
        if pending is not None and pending[1:] == (index, sub):
            self._answered(node, ts)
            rt = self.sdo_round_trips_s[-1] if self.sdo_round_trips_s and ts is not None else None
            if rt is not None:
                fields["round_trip_s"] = rt
        return Decoded(ts, can_id, data, service, node, text, fields, problem)

    def _answered(self, node: int, ts: float | None) -> None:
        pending = self._pending_sdo.pop(node, None)
        if pending is not None and pending[0] is not None and ts is not None and ts >= pending[0]:
            self.sdo_round_trips_s.append(ts - pending[0])


# --------------------------------------------------------------------------------------------
# logs
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LoggedFrame:
    timestamp_s: float | None
    can_id: int
    data: bytes
    direction: str = ""
    is_remote: bool = False
    is_error: bool = False


_CANDUMP = re.compile(
    r"^\s*(?:\((?P<ts>[-+\d.]+)\))?\s*(?:(?P<iface>[A-Za-z][\w-]*)\s+)??(?:(?P<dir>RX|TX)\s+)?"
    r"(?P<id>[0-9A-Fa-f]{1,8})\s+\[(?P<dlc>\d+)\]\s*(?P<data>(?:[0-9A-Fa-f]{2}\s*)*)(?:->.*)?$"
)
_CANDUMP_REMOTE = re.compile(r"remote request", re.IGNORECASE)


def _hex_bytes(text: str, source: str, line: int) -> bytes:
    try:
        return bytes.fromhex(text.replace(" ", "").strip())
    except ValueError:
        raise DataError(f"{source}: line {line}: data {text!r} is not hex bytes") from None


def read_log(path: str | Path) -> Iterator[LoggedFrame]:
    """Frames of a CAN log, in file order. Raises DataError naming the file and line on bad input."""
    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: no such file")
    suffix = "".join(p.suffixes[-2:]) if p.suffix == ".gz" else p.suffix
    text_head = ""
    if suffix in (".txt", ".csv", ".candump", ""):
        try:
            with p.open(encoding="utf-8", errors="replace") as fh:
                text_head = fh.read(4096)
        except OSError as exc:
            raise DataError(f"{p}: cannot read: {exc}") from None
    if suffix == ".csv" and re.search(r"^\s*can_id\s*,", text_head, re.MULTILINE) and "data_hex" in text_head:
        yield from _read_id_hex_csv(p)
        return
    if suffix in (".txt", ".candump", ""):
        yield from _read_candump_text(p)
        return
    try:
        reader = can.LogReader(str(p))
    except ValueError as exc:
        raise DataError(f"{p}: not a CAN log format python-can reads ({exc})") from None
    try:
        for msg in reader:
            yield LoggedFrame(
                msg.timestamp,
                msg.arbitration_id,
                bytes(msg.data),
                "RX" if msg.is_rx else "TX",
                msg.is_remote_frame,
                msg.is_error_frame,
            )
    except (ValueError, IndexError, KeyError, struct.error, UnicodeDecodeError) as exc:
        raise DataError(f"{p}: malformed {suffix} log: {type(exc).__name__}: {exc}") from None
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            stop()


def _read_candump_text(p: Path) -> Iterator[LoggedFrame]:
    with p.open(encoding="utf-8", errors="replace") as fh:
        for n, line in enumerate(fh, start=1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            m = _CANDUMP.match(s)
            if m is None:
                raise DataError(f"{p}: line {n}: not a candump line: {s[:80]!r}")
            data = _hex_bytes(m["data"] or "", str(p), n)
            dlc = int(m["dlc"])
            remote = bool(_CANDUMP_REMOTE.search(s)) and not data
            if not remote and len(data) != dlc:
                raise DataError(f"{p}: line {n}: [{dlc}] bytes announced, {len(data)} given")
            yield LoggedFrame(
                float(m["ts"]) if m["ts"] else None, int(m["id"], 16), data, m["dir"] or "", remote
            )


def _read_id_hex_csv(p: Path) -> Iterator[LoggedFrame]:
    with p.open(encoding="utf-8", errors="replace", newline="") as fh:
        rows = (row for row in fh if not row.lstrip().startswith("#"))
        reader = csv.DictReader(rows)
        for n, row in enumerate(reader, start=2):
            raw_id = (row.get("can_id") or "").strip()
            try:
                can_id = int(raw_id, 16 if raw_id.lower().startswith("0x") else 10)
            except ValueError:
                raise DataError(f"{p}: row {n}: can_id {raw_id!r} is not a number") from None
            data = _hex_bytes(row.get("data_hex") or "", str(p), n)
            ts_text = (row.get("timestamp") or "").strip()
            yield LoggedFrame(float(ts_text) if ts_text else None, can_id, data)
