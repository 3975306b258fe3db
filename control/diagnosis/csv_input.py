"""The lab CSV of issue 9: commanded joint velocities and measured poses, read strictly and coped with.

Format (kept exactly — tests outside the project write it):

- a header row; columns ``t`` (s, non-decreasing), ``qdot_cmd_1`` … ``qdot_cmd_n`` (commanded joint
  velocities at the joint, m/s or rad/s, zero-order hold until the next command), and the measured
  pose of the mobile frame in the fixed frame ``x, y, z`` (m), ``rx, ry, rz`` (rotation vector, rad);
- a row may hold commands, a pose, or both; an empty cell means "not sampled at this row";
- planar robots write z = rx = ry = 0.

What is *wrong* (a missing column, a number that is not one, NaN/inf, time going back, half a pose)
raises :class:`jointfree.errors.DataError` naming the file, the line and the column. What is merely
*messy* (duplicate time stamps, a command row missing one actuator, extra columns, quantized commands,
gaps) is coped with and said in :attr:`DiagnosisData.notes`.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from jointfree.errors import DataError

POSE_COLUMNS = ("x", "y", "z", "rx", "ry", "rz")


@dataclass
class DiagnosisData:
    """One recording, in SI units.

    Attributes:
        source: file the data came from (for messages).
        t_cmd_s: (j,) strictly increasing command times, s.
        qdot_cmd: (j, n) commanded joint velocities, m/s or rad/s, each held until the next row.
        t_pose_s: (k,) strictly increasing pose times, s.
        pose: (k, 6) measured base_T_platform as (x, y, z, rx, ry, rz), m and rad.
        pose_line: (k,) CSV line number of each pose (header = line 1), to name dropped samples.
        notes: what was coped with or dropped, one sentence each.
    """

    source: str
    t_cmd_s: np.ndarray
    qdot_cmd: np.ndarray
    t_pose_s: np.ndarray
    pose: np.ndarray
    pose_line: np.ndarray
    notes: list[str] = field(default_factory=list)

    @property
    def n_actuators(self) -> int:
        return int(self.qdot_cmd.shape[1])


def _cell(text: str, source: str, line: int, column: str) -> float | None:
    """A cell's value: None when empty; DataError when not a finite number."""
    s = text.strip()
    if s == "":
        return None
    try:
        v = float(s)
    except ValueError:
        raise DataError(f"{source}: line {line}, column {column!r}: not a number: {s!r}") from None
    if not math.isfinite(v):
        raise DataError(f"{source}: line {line}, column {column!r}: not a finite number: {s!r}")
    return v


def _quantization_step(values: np.ndarray) -> float | None:
    """The lattice step of ``values`` when they visibly sit on one (few distinct levels), else None."""
    nz = np.unique(np.abs(values[values != 0]))
    if nz.size < 3 or nz.size > 0.5 * values.size:
        return None
    step = float(np.min(np.diff(np.concatenate([[0.0], nz]))))
    if step <= 0:
        return None
    ratio = nz / step
    if np.all(np.abs(ratio - np.rint(ratio)) < 1e-3):
        return step
    return None


def read_diagnosis_csv(path: str | Path) -> DiagnosisData:
    """Read and validate a diagnosis CSV (module docstring). Raises DataError naming file, line, column."""
    p = Path(path)
    source = str(p)
    try:
        with p.open(newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.reader(fh))
    except FileNotFoundError:
        raise DataError(f"{source}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{source}: cannot read: {exc}") from None
    if not rows:
        raise DataError(f"{source}: empty file (expected a header row: t, qdot_cmd_1…n, x, y, z, rx, ry, rz)")
    header = [h.strip() for h in rows[0]]
    if len(set(header)) != len(header):
        dup = next(h for h in header if header.count(h) > 1)
        raise DataError(f"{source}: line 1: column {dup!r} appears twice")
    col = {name: i for i, name in enumerate(header)}
    notes: list[str] = []
    for needed in ("t", *POSE_COLUMNS):
        if needed not in col:
            raise DataError(
                f"{source}: line 1: missing column {needed!r} (header has: {', '.join(header) or 'nothing'})"
            )
    cmd_names = [h for h in header if h.startswith("qdot_cmd_")]
    n = len(cmd_names)
    if n == 0:
        raise DataError(f"{source}: line 1: no command column (expected qdot_cmd_1 … qdot_cmd_n)")
    for i in range(1, n + 1):
        if f"qdot_cmd_{i}" not in col:
            raise DataError(
                f"{source}: line 1: missing column 'qdot_cmd_{i}' (command columns must be qdot_cmd_1 … "
                f"qdot_cmd_n; found {', '.join(cmd_names)})"
            )
    known = {"t", *POSE_COLUMNS, *(f"qdot_cmd_{i}" for i in range(1, n + 1))}
    extra = [h for h in header if h not in known]
    if extra:
        notes.append(f"ignored extra columns: {', '.join(extra)}")
    i_t = col["t"]
    i_cmd = [col[f"qdot_cmd_{i}"] for i in range(1, n + 1)]
    i_pose = [col[c] for c in POSE_COLUMNS]

    t_cmd: list[float] = []
    cmd: list[list[float | None]] = []
    t_pose: list[float] = []
    pose: list[list[float]] = []
    pose_line: list[int] = []
    last_t = -math.inf
    empty_rows = 0
    for line, row in enumerate(rows[1:], start=2):
        if not row or all(c.strip() == "" for c in row):
            continue  # a blank line, e.g. a trailing newline
        if len(row) > len(header):
            raise DataError(f"{source}: line {line}: {len(row)} cells, the header has {len(header)}")
        row = row + [""] * (len(header) - len(row))
        t = _cell(row[i_t], source, line, "t")
        if t is None:
            raise DataError(f"{source}: line {line}, column 't': empty (every row needs a time)")
        if t < last_t:
            raise DataError(
                f"{source}: line {line}, column 't': time goes back from {last_t!r} to {t!r} s "
                "(t must be non-decreasing)"
            )
        last_t = t
        c_vals = [_cell(row[j], source, line, f"qdot_cmd_{k + 1}") for k, j in enumerate(i_cmd)]
        p_vals = [_cell(row[j], source, line, name) for j, name in zip(i_pose, POSE_COLUMNS)]
        if any(v is not None for v in c_vals):
            t_cmd.append(t)
            cmd.append(c_vals)
        got = [v is not None for v in p_vals]
        if all(got):
            t_pose.append(t)
            pose.append([float(v) for v in p_vals])  # type: ignore[arg-type]
            pose_line.append(line)
        elif any(got):
            missing = [name for name, g in zip(POSE_COLUMNS, got) if not g]
            raise DataError(
                f"{source}: line {line}, column {missing[0]!r}: empty while other pose cells are set "
                "(a pose is all six of x, y, z, rx, ry, rz or none)"
            )
        if not any(v is not None for v in c_vals) and not any(got):
            empty_rows += 1
    if empty_rows:
        notes.append(f"{empty_rows} rows had a time but neither a command nor a pose (ignored)")
    if not t_cmd:
        raise DataError(f"{source}: no row holds a command (qdot_cmd_1 … qdot_cmd_{n} are all empty)")
    if len(t_pose) < 2:
        raise DataError(f"{source}: fewer than two rows hold a measured pose (x, y, z, rx, ry, rz)")

    tc, qc = _hold_commands(np.asarray(t_cmd), cmd, n, notes)
    tp, pp, lp = _merge_pose_duplicates(np.asarray(t_pose), np.asarray(pose), np.asarray(pose_line), notes)
    for j in range(n):
        step = _quantization_step(qc[:, j])
        if step is not None:
            notes.append(
                f"commands of actuator {j + 1} are quantized (step {step:.3g}): replayed as logged, "
                "i.e. as the drive received them"
            )
    return DiagnosisData(source, tc, qc, tp, pp, lp, notes)


def _hold_commands(
    t: np.ndarray, cmd: list[list[float | None]], n: int, notes: list[str]
) -> tuple[np.ndarray, np.ndarray]:
    """Per-actuator zero-order hold over rows that miss some actuators; duplicate times keep the last."""
    q = np.zeros((len(cmd), n))
    last = np.zeros(n)
    seen = np.zeros(n, dtype=bool)
    partial = 0
    before_first = np.zeros(n, dtype=int)
    for r, vals in enumerate(cmd):
        if any(v is None for v in vals):
            partial += 1
        for j, v in enumerate(vals):
            if v is not None:
                last[j] = v
                seen[j] = True
            elif not seen[j]:
                before_first[j] += 1
        q[r] = last
    if partial:
        notes.append(f"{partial} command rows missed some actuators: each actuator holds its last command")
    for a in np.flatnonzero(before_first):
        notes.append(f"actuator {a + 1}: no command in its first {before_first[a]} command rows, taken as 0")
    # Equal time stamps: the later row is the command that holds from that instant on.
    keep = np.append(t[1:] != t[:-1], True)
    if not np.all(keep):
        notes.append(
            f"{int(np.sum(~keep))} command rows shared a time stamp with the next one: the last kept"
        )
    return t[keep], q[keep]


def _merge_pose_duplicates(
    t: np.ndarray, pose: np.ndarray, line: np.ndarray, notes: list[str]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses at equal time stamps: keep the last one (a re-sent frame) and say so."""
    keep = np.append(t[1:] != t[:-1], True)
    if not np.all(keep):
        notes.append(f"{int(np.sum(~keep))} poses shared a time stamp with the next one: the last kept")
    return t[keep], pose[keep], line[keep]
