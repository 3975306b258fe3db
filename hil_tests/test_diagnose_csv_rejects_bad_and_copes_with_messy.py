"""The lab CSV of issue 9: malformed files raise DataError naming file, line and column (and the CLI
prints one line, exit 2); messy but valid logs — other clocks, gaps, pose glitches, quantized
commands, rows with only some actuators — are coped with and what was done is said."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

import jointfree.cli
from jointfree.cli import main as cli_main
from jointfree.control.diagnosis.csv_input import read_diagnosis_csv
from jointfree.control.diagnosis.generator import Session, generate_session, write_csv
from jointfree.control.diagnosis.replay import build_replay
from jointfree.control.diagnosis.report import diagnose
from jointfree.errors import DataError
from jointfree.robots import load_robot
from jointfree.sim_backends.effects import EffectSpec

HEADER = ["t", "qdot_cmd_1", "qdot_cmd_2", "qdot_cmd_3", "qdot_cmd_4", "qdot_cmd_5", "qdot_cmd_6"]
POSE = ["x", "y", "z", "rx", "ry", "rz"]


def _write(path: Path, header: list[str], rows: list[list[str]]) -> Path:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
    return path


def _good_rows(k: int = 5) -> list[list[str]]:
    rows = []
    for i in range(k):
        rows.append([f"{0.01 * i:.3f}", *["0.001"] * 6, "0", "0", "0.56", "0", "0", "0"])
    return rows


@pytest.fixture(autouse=True)
def _only_diagnose_command(monkeypatch):
    # The real entry point, with only this command group loaded: another group's import problem
    # must not decide this file's tests.
    monkeypatch.setattr(jointfree.cli, "COMMAND_MODULES", ("jointfree.cli.diagnose",))


@pytest.fixture(scope="module")
def hexapod():
    return load_robot("gough_stewart")


def _set(rows: list[list[str]], i: int, col: int, value: str) -> list[list[str]]:
    """A copy of ``rows`` with cell (row i, column col) replaced."""
    out = [list(r) for r in rows]
    out[i][col] = value
    return out


# name → (header, rows) of a malformed file, and the words its error must contain.
# Data row i sits on line i + 2 (the header is line 1); column 7 is x, 9 is z.
FULL = HEADER + POSE
MALFORMED = {
    "missing-pose-column": (FULL[:-1], [r[:-1] for r in _good_rows()], ["line 1", "missing column 'rz'"]),
    "missing-command-column": (
        [c for c in FULL if c != "qdot_cmd_3"],
        [r[:3] + r[4:] for r in _good_rows()],
        ["'qdot_cmd_3'"],
    ),
    "time-back": (FULL, _set(_good_rows(), 2, 0, "0.005"), ["line 4", "'t'", "goes back"]),
    "nan": (FULL, _set(_good_rows(), 1, 1, "nan"), ["line 3", "'qdot_cmd_1'", "finite"]),
    "not-number": (FULL, _set(_good_rows(), 1, 8, "abc"), ["line 3", "'y'", "not a number"]),
    "half-pose": (FULL, _set(_good_rows(), 3, 9, ""), ["line 5", "'z'", "pose"]),
    "no-time": (FULL, _set(_good_rows(), 2, 0, ""), ["line 4", "'t'", "empty"]),
    "too-many-cells": (FULL, [*_good_rows()[:2], [*_good_rows()[2], "1"]], ["line 4", "cells"]),
}


@pytest.mark.parametrize("case", list(MALFORMED))
def test_malformed_csv_is_a_data_error_naming_line_and_column(tmp_path, case):
    header, rows, words = MALFORMED[case]
    path = _write(tmp_path / "bad.csv", header, rows)
    with pytest.raises(DataError) as exc:
        read_diagnosis_csv(path)
    msg = str(exc.value)
    assert str(path) in msg
    for w in words:
        assert w in msg, msg


def test_wrong_actuator_count_for_the_robot_is_named(tmp_path, hexapod):
    header = ["t", "qdot_cmd_1", "qdot_cmd_2", "qdot_cmd_3", "qdot_cmd_4", *POSE]
    rows = [[f"{0.01 * i:.2f}", "0", "0", "0", "0", "0", "0", "0.56", "0", "0", "0"] for i in range(40)]
    path = _write(tmp_path / "four.csv", header, rows)
    with pytest.raises(DataError, match=r"4 actuators, but robot 'gough_stewart' has 6"):
        build_replay(read_diagnosis_csv(path), hexapod)


def test_cli_prints_one_line_and_exits_2_on_bad_csv(tmp_path, capsys):
    header, rows = HEADER + POSE, _good_rows()
    rows[2][3] = "inf"
    path = _write(tmp_path / "bad.csv", header, rows)
    code = cli_main(["diagnose", str(path), "--robot", "gough_stewart", "--json"])
    err = capsys.readouterr().err
    assert code == 2
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert "line 4" in err and "qdot_cmd_3" in err


def test_cli_names_a_missing_file(tmp_path, capsys):
    code = cli_main(["diagnose", str(tmp_path / "nope.csv"), "--robot", "gough_stewart"])
    err = capsys.readouterr().err
    assert code == 2 and "nope.csv" in err and "Traceback" not in err


# -- messy but valid ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def backlash_session(hexapod) -> Session:
    return generate_session(
        hexapod, [EffectSpec("backlash", 2, 0.0006)], np.random.default_rng(7), duration_s=25
    )


def _messy_copy(s: Session, rng: np.random.Generator) -> Session:
    """Glitches (a dozen poses 5–20 mm off) and a 1.5 s camera gap."""
    pose = s.pose.copy()
    outside_gap = np.flatnonzero((s.t_pose_s < 9.5) | (s.t_pose_s > 12.0))[50:-50]
    idx = rng.choice(outside_gap, 12, replace=False)
    pose[idx, :3] += rng.choice([-1.0, 1.0], (12, 3)) * rng.uniform(0.005, 0.02, (12, 3))
    keep = ~((s.t_pose_s > 10.0) & (s.t_pose_s < 11.5))
    return Session(s.t_cmd_s, s.qdot_cmd, s.t_pose_s[keep], pose[keep], s.true_pose[keep], s.specs)


def test_glitches_gaps_and_quantized_commands_are_said_and_the_effect_still_found(tmp_path, hexapod):
    # Commands quantized to 0.1 mm/s, as a drive's integer velocity unit would; the plant ran on them.
    base = generate_session(
        hexapod, [EffectSpec("backlash", 2, 0.0006)], np.random.default_rng(7), duration_s=25, cmd_step=1e-4
    )
    messy = _messy_copy(base, np.random.default_rng(3))
    data = read_diagnosis_csv(write_csv(messy, tmp_path / "messy.csv"))
    assert any("quantized" in n for n in data.notes), data.notes
    dg = diagnose(data, hexapod)
    glitch = [n for n in dg.replay.notes if "glitch" in n]
    assert glitch, dg.replay.notes
    assert int(glitch[0].split()[1]) >= 12  # every planted glitch is dropped (a true neighbour may go too)
    assert any("gaps in the measured poses" in n for n in dg.replay.notes)
    names = [(e["type"], e["actuator"]) for e in dg.effects]
    assert names == [("backlash", 2)], names
    assert abs(dg.effects[0]["value"] - 0.0006) < 0.12 * 0.0006


def test_a_pose_clock_ahead_of_the_commands_is_shifted_and_said(tmp_path, hexapod, backlash_session):
    s = backlash_session
    shifted = Session(s.t_cmd_s, s.qdot_cmd, s.t_pose_s - 0.15, s.pose, s.true_pose, s.specs)
    dg = diagnose(read_diagnosis_csv(write_csv(shifted, tmp_path / "clock.csv")), hexapod)
    assert any("different clocks" in n for n in dg.replay.notes), dg.replay.notes
    # After the shift the remaining offset (≤ one camera period) may be named as a small common delay;
    # the backlash must still be there, with its value.
    bl = [e for e in dg.effects if e["type"] == "backlash"]
    assert [e["actuator"] for e in bl] == [2]
    assert abs(bl[0]["value"] - 0.0006) < 0.15 * 0.0006


def test_a_pose_clock_behind_the_commands_is_a_common_delay(tmp_path, hexapod):
    s = generate_session(hexapod, [], np.random.default_rng(11), duration_s=20)
    late = Session(s.t_cmd_s, s.qdot_cmd, s.t_pose_s + 0.025, s.pose, s.true_pose, s.specs)
    dg = diagnose(read_diagnosis_csv(write_csv(late, tmp_path / "late.csv")), hexapod)
    assert [(e["type"], e["actuator"]) for e in dg.effects] == [("delay", None)]
    assert abs(dg.effects[0]["value"] - 0.025) < 0.002


def test_partial_command_rows_hold_each_actuator_and_duplicates_keep_the_last(tmp_path):
    rows = [
        ["0.00", "0.001", "0.002", "0.003", "0.004", "0.005", "0.006", *[""] * 6],
        ["0.01", "", "0.020", "", "", "", "", "0", "0", "0.56", "0", "0", "0"],
        ["0.01", "0.010", "", "", "", "", "", *[""] * 6],
        ["0.02", *[""] * 6, "0", "0", "0.56", "0", "0", "0"],
        ["0.02", *[""] * 6, "0.001", "0", "0.56", "0", "0", "0"],
        ["0.03", *[""] * 6, *[""] * 6],
    ]
    data = read_diagnosis_csv(_write(tmp_path / "partial.csv", HEADER + POSE, rows))
    assert np.allclose(data.t_cmd_s, [0.0, 0.01])
    assert np.allclose(data.qdot_cmd[1], [0.010, 0.020, 0.003, 0.004, 0.005, 0.006])
    assert np.allclose(data.t_pose_s, [0.01, 0.02])
    assert data.pose[1, 0] == pytest.approx(0.001)
    text = " ".join(data.notes)
    assert "holds its last command" in text and "shared a time stamp" in text and "neither" in text
