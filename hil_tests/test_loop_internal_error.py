"""An unexpected exception inside a control cycle (a bug in the vision or the law) is a stop like any
other: the supervisor trips with reason ``internal-error`` naming the exception, a stop command reaches
every drive (no motion frame after it), the session is complete up to it, and the CLI reports it in
one line — never a traceback, never drives left on their last command until the heartbeat timeout."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from jointfree.cli import main
from jointfree.cli.report import session_summary
from jointfree.control import runner
from jointfree.control.runner import SimConfig, motion_frames_after, rpdo_stop_frame, run_sim
from jointfree.control.session import read_session

T_FAULT = 0.4  # s, virtual clock


class _VisionBug(IndexError):
    """The kind of error a vision bug raises (not a JointfreeError, not a stop reason)."""


def _broken_geometric_measure(original: Any) -> Any:
    """The simulator's geometric vision, raising from its first frame at or after T_FAULT."""

    def measure(frame: Any) -> Any:
        if frame.timestamp_s >= T_FAULT - 1e-9:
            raise _VisionBug("index 7 is out of bounds for axis 0 with size 6")
        return original(frame)

    return measure


@pytest.fixture()
def broken_vision(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(runner, "_geometric_measure", _broken_geometric_measure(runner._geometric_measure))


def test_a_vision_that_raises_mid_run_halts_the_drives_with_a_named_reason(
    tmp_path: Path, broken_vision: None
) -> None:
    out = run_sim(SimConfig(camera="geometric", duration_s=2.0), session_dir=tmp_path / "s")
    s = out.summary
    assert out.exit_code == 1  # a stop caused by a fault
    assert s["stop_reason"] == "internal-error" and s["stop_kind"] == "halt"
    assert "_VisionBug" in s["stop_message"] and "out of bounds" in s["stop_message"]
    assert "test_loop_internal_error.py" in s["stop_message"]  # where it was raised
    assert T_FAULT - 1e-9 <= s["stop_decision_time_s"] < T_FAULT + 0.1
    # The halt reached the bus (the RPDO stop frame, observed on the tap), nothing moves after it.
    session = read_session(tmp_path / "s")
    msgs = list(session.can_messages())
    assert s["stop_time_s"] is not None and s["stop_time_s"] >= s["stop_decision_time_s"] - 1e-9
    is_stop = rpdo_stop_frame(range(1, 7))
    assert any(is_stop(m) and m.timestamp >= s["stop_decision_time_s"] - 1e-9 for m in msgs)
    assert not motion_frames_after(msgs, range(1, 7), s["stop_time_s"])
    # The loop ran (and commanded) every frame up to the bug: the stop is what ended it.
    running = [c for c in session.cycles if c["state"] == "running"]
    assert len(running) >= round(T_FAULT * 30) - 1 and running[-1]["t"] >= T_FAULT - 0.04
    # The traceback is kept for the diagnosis; the session reads back complete with that reason.
    assert any(e.startswith("internal error: Traceback") for e in s["events"])
    rep = session_summary(session)
    assert rep["complete"] and rep["stop_reason"] == "internal-error"


def test_the_cli_reports_an_internal_error_in_one_line_without_a_traceback(
    tmp_path: Path, broken_vision: None, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["sim", "--camera", "geometric", "--json", "--duration", "1", "--log", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert rc == 1
    assert "stopped for a safety reason: internal-error: _VisionBug" in err
    assert "Traceback" not in err
