"""Recorded sessions: one folder per servo run, written as it goes, read back by ``report`` and ``diagnose``.

Layout of a session folder (documented in the README):

- ``config.toml`` — the resolved configuration of the run (robot, law, gains, limits, camera, bus, seed,
  injected faults), written before anything moves.
- ``cycles.jsonl`` — one JSON object per control cycle, flushed after every line, so that a crash loses
  at most the cycle being written. Keys (SI units, fixed/base frame unless named otherwise):
  ``cycle`` (int), ``t`` (s, run clock, when the command was sent), ``frame_seq``, ``frame_t`` (s, capture
  time), ``pose`` (measured pose of the platform in the base frame, [x, y, z, rx, ry, rz], m and rad,
  rotation vector; null when vision gave none), ``q_est`` (joint coordinates estimated from the measured
  pose through the IKM, m or rad), ``error`` (the law's error vector), ``error_norm``,
  ``position_error_m``/``orientation_error_rad`` (to the target, from the measured pose), ``qdot_law``
  (what the law asked), ``qdot_cmd`` (what was sent to the actuators after the supervisor), ``gain``,
  ``scale`` (supervisor scaling, 1 = none), ``cond_law``/``cond_dinv`` (condition numbers), ``health``
  (drive health summary), ``state`` (``running`` or ``stopped``), ``stop_reason``, ``events`` (list of
  strings: injected faults, warnings), and in simulation ``true_pose`` (the plant's truth, same layout
  as ``pose``).
- ``can.log`` — the raw CAN traffic in python-can's canutils log format (``can.CanutilsLogWriter``),
  timestamps on the run clock, flushed every cycle.
- ``summary.json`` — written once at the end (missing after a crash: readers then rebuild what they can
  from ``cycles.jsonl`` and say so).
"""

from __future__ import annotations

import json
import math
import os
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import can
import numpy as np

from jointfree.errors import DataError

CONFIG_FILE = "config.toml"
CYCLES_FILE = "cycles.jsonl"
CAN_FILE = "can.log"
SUMMARY_FILE = "summary.json"
POSE_COLUMNS = ("x", "y", "z", "rx", "ry", "rz")


# --------------------------------------------------------------------------------------------------
# JSON / TOML helpers
# --------------------------------------------------------------------------------------------------
def jsonable(obj: Any) -> Any:
    """Plain-JSON copy of ``obj``: numpy arrays → lists, non-finite floats → null (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _json_default(obj: Any) -> Any:
    """``json.dumps`` hook for what :func:`jsonable` converts that JSON itself does not know."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serializable")


# Leaves that hold no dict key: a list of only these needs no look inside (a C-speed type check).
_LEAF_TYPES = frozenset(
    {str, int, float, bool, type(None), np.float64, np.float32, np.int64, np.int32, np.bool_}
)


def _only_str_keys(obj: Any) -> bool:
    """True when every dict key inside ``obj`` (at any depth, through dicts, lists and tuples) is a
    plain ``str`` and no object-dtype array could hide one: then ``json.dumps`` writes the keys as
    :func:`jsonable` does (``str(k)``). The C encoder writes a ``True``/``None``/NaN key as
    ``true``/``null``/``NaN`` where ``str`` gives ``True``/``None``/``nan``, and refuses an
    ``np.int64`` or tuple key, so those must take the general path."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            if type(k) is not str:
                return False
            t = type(v)
            if t in _LEAF_TYPES or (t is np.ndarray and not v.dtype.hasobject):
                continue
            if not _only_str_keys(v):
                return False
        return True
    if isinstance(obj, (list, tuple)):
        return _LEAF_TYPES.issuperset(map(type, obj)) or all(_only_str_keys(v) for v in obj)
    if isinstance(obj, np.ndarray):
        return not obj.dtype.hasobject
    return True


def json_line(record: dict[str, Any]) -> str:
    """One compact JSON line of ``record``, equal to
    ``json.dumps(jsonable(record), separators=(",", ":"), allow_nan=False)`` (tested).

    The common case — string keys at every depth, no NaN or infinity — is encoded in one pass of the C
    encoder (the per-cycle log is written every frame); anything else takes :func:`jsonable` first: a
    non-string key anywhere (checked before encoding, since the C encoder would write some of them
    differently and refuse others), a non-finite number (``ValueError``: JSON null, as jsonable writes
    it), or a value the fast hook does not know (``TypeError``: the general path then raises the same
    error ``json.dumps(jsonable(record))`` would)."""
    if _only_str_keys(record):
        try:
            return json.dumps(record, separators=(",", ":"), allow_nan=False, default=_json_default)
        except (ValueError, TypeError):
            pass
    return json.dumps(jsonable(record), separators=(",", ":"), allow_nan=False)


def _toml_key(key: str) -> str:
    if key and all(c.isalnum() or c in "_-" for c in key):
        return key
    return json.dumps(key)


def _toml_value(value: Any, where: str) -> str:
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        f = float(value)
        if not math.isfinite(f):
            raise ValueError(f"{where}: TOML cannot hold the non-finite number {f}")
        return repr(f)
    if isinstance(value, (str, Path)):
        return json.dumps(str(value))  # a JSON string is a valid TOML basic string
    if isinstance(value, np.ndarray):
        return _toml_value(value.tolist(), where)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v, where) for v in value) + "]"
    if isinstance(value, dict):
        inner = ", ".join(f"{_toml_key(str(k))} = {_toml_value(v, where)}" for k, v in value.items())
        return "{ " + inner + " }" if inner else "{}"
    raise ValueError(f"{where}: cannot write {type(value).__name__} to TOML")


def dump_toml(data: dict[str, Any]) -> str:
    """Serialize nested dicts of scalars and lists to TOML (tables for nested dicts; None values left out).

    tomllib only reads TOML; the resolved config of a session is simple enough that this small writer
    is all that is needed, and :func:`tomllib.loads` round-trips it (tested).
    """
    lines: list[str] = []

    def emit(table: dict[str, Any], prefix: str) -> None:
        scalars = {k: v for k, v in table.items() if v is not None and not isinstance(v, dict)}
        tables = {k: v for k, v in table.items() if isinstance(v, dict)}
        if prefix and (scalars or not tables):
            lines.append(f"[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{_toml_key(str(k))} = {_toml_value(v, prefix + '.' + str(k))}")
        if scalars:
            lines.append("")
        for k, v in tables.items():
            emit(v, f"{prefix}.{_toml_key(str(k))}" if prefix else _toml_key(str(k)))

    emit(data, "")
    return "\n".join(lines).rstrip() + "\n"


# --------------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------------
class SessionWriter:
    """Writes one session folder as the run goes.

    ``config`` is written at once (before anything moves); every :meth:`write_cycle` appends one line and
    flushes it to the OS; :meth:`log_can` appends CAN frames (flushed by :meth:`flush_can`, called once a
    cycle by the loop); :meth:`finish` writes ``summary.json`` atomically and closes the files.
    """

    def __init__(self, folder: str | Path, config: dict[str, Any], *, can_channel: str = "can0") -> None:
        self.folder = Path(folder)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise DataError(f"{self.folder}: cannot create the session folder: {exc}") from None
        existing = [p.name for p in self.folder.iterdir() if p.name in (CYCLES_FILE, SUMMARY_FILE)]
        if existing:
            raise DataError(
                f"{self.folder}: already holds a session ({', '.join(existing)}); choose another --log"
            )
        try:
            (self.folder / CONFIG_FILE).write_text(dump_toml(config), encoding="utf-8")
        except ValueError as exc:
            raise DataError(f"{self.folder / CONFIG_FILE}: {exc}") from None
        self._cycles: TextIO = (self.folder / CYCLES_FILE).open("w", encoding="utf-8")
        self._can_file: TextIO = (self.folder / CAN_FILE).open("w", encoding="utf-8")
        self._can = can.CanutilsLogWriter(self._can_file, channel=can_channel)
        self.cycles_written = 0
        self.can_frames = 0
        self.closed = False

    def write_cycle(self, record: dict[str, Any]) -> None:
        """Append one cycle record and flush it (a crash loses at most the line being written)."""
        self._cycles.write(json_line(record) + "\n")
        self._cycles.flush()
        self.cycles_written += 1

    def log_can(self, msg: can.Message) -> None:
        """Append one CAN frame (timestamp: the run clock's, set by the caller)."""
        self._can.on_message_received(msg)
        self.can_frames += 1

    def flush_can(self) -> None:
        self._can_file.flush()

    def finish(self, summary: dict[str, Any]) -> None:
        """Write ``summary.json`` (atomically: write then rename) and close everything."""
        if self.closed:
            return
        self.flush_can()
        tmp = self.folder / (SUMMARY_FILE + ".tmp")
        tmp.write_text(json.dumps(jsonable(summary), indent=2, allow_nan=False) + "\n", encoding="utf-8")
        os.replace(tmp, self.folder / SUMMARY_FILE)
        self.close()

    def close(self) -> None:
        """Close the files without a summary (what a crash leaves, minus the last line)."""
        if self.closed:
            return
        self.closed = True
        self._cycles.close()
        self._can.stop()  # closes the can.log file

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------------
@dataclass
class Session:
    """A session read back. ``summary`` is None when the run did not finish (crash, kill)."""

    folder: Path
    config: dict[str, Any]
    cycles: list[dict[str, Any]]
    summary: dict[str, Any] | None
    truncated_last_line: bool = False
    notes: list[str] = field(default_factory=list)

    @property
    def n_joints(self) -> int:
        for c in self.cycles:
            if c.get("qdot_cmd") is not None:
                return len(c["qdot_cmd"])
        robot = self.config.get("robot", {})
        n = robot.get("n_legs") if isinstance(robot, dict) else None
        if isinstance(n, int):
            return n
        raise DataError(f"{self.folder}: no cycle holds a command, cannot tell the number of joints")

    def column(self, key: str) -> np.ndarray:
        """One numeric per-cycle field as an array (k,) or (k, m); missing values are NaN."""
        rows = [c.get(key) for c in self.cycles]
        width = next((len(r) for r in rows if isinstance(r, list)), None)
        if width is None:
            return np.array([np.nan if r is None else float(r) for r in rows], dtype=float)
        out = np.full((len(rows), width), np.nan)
        for i, r in enumerate(rows):
            if isinstance(r, list) and len(r) == width:
                out[i] = [np.nan if v is None else float(v) for v in r]
        return out

    def can_messages(self) -> Iterator[can.Message]:
        """The raw CAN frames of ``can.log`` (python-can's canutils reader)."""
        path = self.folder / CAN_FILE
        if not path.is_file():
            return iter(())
        return iter(can.CanutilsLogReader(path))


def read_session(folder: str | Path) -> Session:
    """Read a session folder; raises :class:`DataError` naming the file and line when it is malformed.

    A last line cut by a crash is dropped (and noted); any other bad line is an error.
    """
    root = Path(folder)
    if not root.is_dir():
        raise DataError(f"{root}: not a session folder (no such directory)")
    cfg_path = root / CONFIG_FILE
    if not cfg_path.is_file():
        raise DataError(f"{root}: not a session folder (no {CONFIG_FILE})")
    try:
        config = tomllib.loads(cfg_path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{cfg_path}: not valid TOML: {exc}") from None
    cyc_path = root / CYCLES_FILE
    if not cyc_path.is_file():
        raise DataError(f"{root}: not a session folder (no {CYCLES_FILE})")
    cycles: list[dict[str, Any]] = []
    truncated = False
    notes: list[str] = []
    try:
        text = cyc_path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise DataError(f"{cyc_path}: not UTF-8 text: {exc}") from None
    lines = text.split("\n")
    last_index = max((i for i, ln in enumerate(lines) if ln.strip()), default=-1)
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            if i == last_index and not text.endswith("\n"):
                truncated = True  # the line a crash was writing
                notes.append(f"dropped the last, incomplete line {i + 1} of {CYCLES_FILE}")
                continue
            raise DataError(f"{cyc_path}: line {i + 1}: not valid JSON ({exc.msg})") from None
        if not isinstance(rec, dict) or not isinstance(rec.get("t"), (int, float)):
            raise DataError(f"{cyc_path}: line {i + 1}: expected an object with a numeric 't'")
        cycles.append(rec)
    ts = [c["t"] for c in cycles]
    for i in range(1, len(ts)):
        if ts[i] < ts[i - 1]:
            raise DataError(f"{cyc_path}: line {i + 1}: time goes back ({ts[i]} < {ts[i - 1]})")
    summary: dict[str, Any] | None = None
    sum_path = root / SUMMARY_FILE
    if sum_path.is_file():
        try:
            loaded = json.loads(sum_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise DataError(f"{sum_path}: not valid JSON ({exc.msg})") from None
        if not isinstance(loaded, dict):
            raise DataError(f"{sum_path}: expected a JSON object")
        summary = loaded
    else:
        notes.append(f"no {SUMMARY_FILE}: the run did not finish (crash or kill); rebuilt from the cycles")
    return Session(root, config, cycles, summary, truncated, notes)


def summarize_cycles(session: Session) -> dict[str, Any]:
    """Summary numbers from the cycles alone (for an unfinished session, and as a cross-check)."""
    cyc = session.cycles
    out: dict[str, Any] = {"cycles": len(cyc)}
    if not cyc:
        return out
    last = cyc[-1]
    out["duration_s"] = float(cyc[-1]["t"] - cyc[0]["t"])
    out["final_position_error_m"] = last.get("position_error_m")
    out["final_orientation_error_rad"] = last.get("orientation_error_rad")
    stopped = [c for c in cyc if c.get("state") == "stopped"]
    out["stop_reason"] = stopped[0].get("stop_reason") if stopped else None
    out["stop_time_s"] = stopped[0]["t"] if stopped else None
    conds = [float(c["cond_law"]) for c in cyc if isinstance(c.get("cond_law"), (int, float))]
    out["max_condition_number"] = max(conds) if conds else None
    return out


# --------------------------------------------------------------------------------------------------
# Export to the diagnosis CSV (issue 9)
# --------------------------------------------------------------------------------------------------
def _fmt(v: float) -> str:
    return repr(float(v))


def diagnosis_rows(session: Session) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the diagnosis CSV: ``t, qdot_cmd_1..n, x, y, z, rx, ry, rz``.

    One row per sent command at its send time ``t`` and one per measured pose at its capture time
    ``frame_t`` (merged into one row when the times are equal); an empty cell means "not sampled at
    this row", exactly as issue 9 defines. The command sent after a stop is the zero it really was.
    """
    n = session.n_joints
    header = ["t", *[f"qdot_cmd_{i}" for i in range(1, n + 1)], *POSE_COLUMNS]
    events: dict[float, list[str]] = {}

    def row_at(t: float) -> list[str]:
        if t not in events:
            events[t] = [_fmt(t)] + [""] * (n + 6)
        return events[t]

    for c in session.cycles:
        cmd = c.get("qdot_cmd")
        if isinstance(cmd, list) and len(cmd) == n and all(isinstance(v, (int, float)) for v in cmd):
            r = row_at(float(c["t"]))
            r[1 : 1 + n] = [_fmt(v) for v in cmd]
        pose = c.get("pose")
        ft = c.get("frame_t")
        if (
            isinstance(pose, list)
            and len(pose) == 6
            and all(isinstance(v, (int, float)) for v in pose)
            and isinstance(ft, (int, float))
        ):
            r = row_at(float(ft))
            r[1 + n :] = [_fmt(v) for v in pose]
    rows = [events[t] for t in sorted(events)]
    return header, rows


def session_to_diagnosis_csv(session_dir: str | Path, out_csv: str | Path) -> int:
    """Export a session folder to the diagnosis CSV format of issue 9; returns the number of data rows."""
    session = read_session(session_dir)
    header, rows = diagnosis_rows(session)
    if not rows:
        raise DataError(f"{session.folder}: no cycle with a command or a measured pose to export")
    out = Path(out_csv)
    with out.open("w", encoding="utf-8", newline="") as fh:
        fh.write(",".join(header) + "\n")
        for r in rows:
            fh.write(",".join(r) + "\n")
    return len(rows)
