"""Session folders: written as they go (a crash loses at most the last line), read back exactly, exported
to the diagnosis CSV of issue 9."""

from __future__ import annotations

import csv
import json
import tomllib
from pathlib import Path

import can
import numpy as np
import pytest

from jointfree.control.session import (
    SessionWriter,
    diagnosis_rows,
    dump_toml,
    json_line,
    jsonable,
    read_session,
    session_to_diagnosis_csv,
    summarize_cycles,
)
from jointfree.errors import DataError


def _write(folder: Path, n_cycles: int = 5, finish: bool = True) -> SessionWriter:
    w = SessionWriter(
        folder, {"robot": {"name": "gough_stewart", "n_legs": 2}, "law": {"name": "pose", "gain": 3.0}}
    )
    for k in range(n_cycles):
        t = 0.02 * k
        w.write_cycle(
            {
                "cycle": k,
                "t": t,
                "frame_t": t,
                "pose": [0.0, 0.0, 0.5 + 0.001 * k, 0.0, 0.0, 0.01 * k],
                "qdot_cmd": np.array([0.001 * k, -0.001 * k]),
                "cond_law": 1.0 + k,
                "position_error_m": 0.01 / (k + 1),
                "state": "running" if k < n_cycles - 1 else "stopped",
                "stop_reason": None if k < n_cycles - 1 else "camera-stall",
                "error": np.array([np.nan, 1.0]),  # NaN is stored as null (JSON has none)
            }
        )
        msg = can.Message(arbitration_id=0x201, data=bytes([0x0F, 0, 1, 2, 3, 4]), is_extended_id=False)
        msg.timestamp = t
        w.log_can(msg)
        w.flush_can()
    if finish:
        w.finish({"robot": "gough_stewart", "cycles": n_cycles})
    return w


def test_a_session_reads_back_what_was_written(tmp_path: Path) -> None:
    _write(tmp_path / "s")
    s = read_session(tmp_path / "s")
    assert s.summary == {"robot": "gough_stewart", "cycles": 5}
    assert s.config["law"] == {"name": "pose", "gain": 3.0}
    assert len(s.cycles) == 5 and s.cycles[2]["qdot_cmd"] == [0.002, -0.002]
    assert s.cycles[0]["error"] == [None, 1.0]
    msgs = list(s.can_messages())
    assert len(msgs) == 5 and msgs[3].arbitration_id == 0x201 and msgs[3].timestamp == pytest.approx(0.06)
    assert summarize_cycles(s)["stop_reason"] == "camera-stall"


def test_every_cycle_is_on_disk_before_the_next_one_is_written(tmp_path: Path) -> None:
    w = _write(tmp_path / "s", n_cycles=3, finish=False)
    # Without closing the writer (a process killed here): every line is already complete on disk.
    lines = (tmp_path / "s" / "cycles.jsonl").read_text().splitlines()
    assert [json.loads(x)["cycle"] for x in lines] == [0, 1, 2]
    assert len((tmp_path / "s" / "can.log").read_text().splitlines()) == 3
    w.close()


def test_a_crash_mid_line_loses_only_that_line(tmp_path: Path) -> None:
    w = _write(tmp_path / "s", n_cycles=4, finish=False)
    w.close()
    with (tmp_path / "s" / "cycles.jsonl").open("a") as fh:
        fh.write('{"cycle": 4, "t": 0.0')  # cut by the crash
    s = read_session(tmp_path / "s")
    assert len(s.cycles) == 4 and s.truncated_last_line and s.summary is None
    assert any("incomplete" in n for n in s.notes) and any("did not finish" in n for n in s.notes)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ('{"t": 0.0}\nnot json\n{"t": 1.0}\n', "line 2: not valid JSON"),
        ('{"t": 1.0}\n{"t": 0.5}\n', "time goes back"),
        ('{"x": 1}\n', "numeric 't'"),
    ],
)
def test_a_malformed_session_names_file_and_line(tmp_path: Path, content: str, match: str) -> None:
    w = _write(tmp_path / "s", n_cycles=1)
    del w
    (tmp_path / "s" / "cycles.jsonl").write_text(content)
    with pytest.raises(DataError, match=match):
        read_session(tmp_path / "s")


def test_reading_something_that_is_not_a_session_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="no such directory"):
        read_session(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match=r"no config\.toml"):
        read_session(tmp_path / "empty")


def test_a_session_folder_is_never_overwritten(tmp_path: Path) -> None:
    _write(tmp_path / "s")
    with pytest.raises(DataError, match="already holds a session"):
        SessionWriter(tmp_path / "s", {})


@pytest.mark.parametrize(
    "extra",
    [
        {},
        {"q_est": np.array([1.0, np.nan, np.inf]), "x": float("nan")},  # non-finite: JSON null
        {"n": np.int64(3), "flag": np.bool_(True), "f": np.float32(0.5), "p": Path("/tmp/x")},
        # non-string keys below the top level: the C encoder would write true/null/NaN or refuse them
        {"health": {True: 1, None: 2, float("nan"): 3, 1.5: 4, 7: 5}},
        {"deep": [{"a": {np.int64(2): [1.0]}}, ({(1, 2): "t"},)]},
        {"objects": np.array([{False: 1}], dtype=object)},
    ],
    ids=[
        "plain",
        "non-finite",
        "numpy-scalars",
        "nested-bool-none-keys",
        "nested-int64-tuple-keys",
        "object-array",
    ],
)
def test_the_fast_cycle_line_is_exactly_the_jsonable_encoding(extra: dict) -> None:
    rec = {
        "cycle": 4,
        "t": np.float64(0.1) * 3,
        "pose": [0.1, -0.0, 1e300],
        "qdot_cmd": np.linspace(-1e-3, 1e-3, 6),
        "health": {"state": ["OPERATION_ENABLED"] * 2, "hb_age_s": [0.01, None], "emcy": [None, 0x2310]},
        "nested": [(1, 2), {"a": np.array([[1.0, 2.0]])}],
        "events": [],
        **extra,
    }
    assert json_line(rec) == json.dumps(jsonable(rec), separators=(",", ":"), allow_nan=False)
    assert json_line({1: 2.0, "a": [True]}) == '{"1":2.0,"a":[true]}'  # a non-string key: jsonable's way
    assert json_line({"h": {True: None}}) == '{"h":{"True":null}}'  # nested: jsonable's way too


def test_toml_writer_round_trips_nested_config() -> None:
    cfg = {
        "seed": 3,
        "robot": {"name": "gough_stewart", "target": [0.01, -0.02, 0.6]},
        "law": {"gain": {"l0": 8.0, "linf": 0.8}, "name": "pose"},
        "inject": ["drive-fault@1.0:3"],
        "flag": True,
        "skipped": None,
        "odd key": 'quote "me"',
    }
    back = tomllib.loads(dump_toml(cfg))
    cfg.pop("skipped")
    assert back == cfg


def test_diagnosis_csv_has_issue_9_columns_and_zero_order_hold_rows(tmp_path: Path) -> None:
    _write(tmp_path / "s", n_cycles=3)
    n = session_to_diagnosis_csv(tmp_path / "s", tmp_path / "d.csv")
    with (tmp_path / "d.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["t", "qdot_cmd_1", "qdot_cmd_2", "x", "y", "z", "rx", "ry", "rz"]
    assert n == 3 and len(rows) == 4
    assert [float(v) for v in rows[2]] == pytest.approx([0.02, 0.001, -0.001, 0, 0, 0.501, 0, 0, 0.01])


def test_diagnosis_rows_keep_commands_and_poses_at_their_own_times(tmp_path: Path) -> None:
    w = SessionWriter(tmp_path / "s", {})
    # the frame was captured 5 ms before the command was sent, and the second cycle saw no pose
    w.write_cycle({"t": 0.105, "frame_t": 0.1, "pose": [0, 0, 0.5, 0, 0, 0], "qdot_cmd": [0.1]})
    w.write_cycle({"t": 0.205, "frame_t": 0.2, "pose": None, "qdot_cmd": [0.0]})
    w.finish({})
    header, rows = diagnosis_rows(read_session(tmp_path / "s"))
    assert header == ["t", "qdot_cmd_1", "x", "y", "z", "rx", "ry", "rz"]
    assert [r[0] for r in rows] == ["0.1", "0.105", "0.205"]
    assert rows[0][1] == "" and rows[0][4] == "0.5"  # pose only
    assert rows[1][1] == "0.1" and rows[1][2] == ""  # command only
