"""`jointfree sim`, `jointfree report` and `jointfree servo --check` from the command line: the options of
issue 7 §4, the --json keys, exit codes 0 / 1 / 2, one clear line and never a traceback on bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from jointfree.cli import main

JSON_KEYS = {
    "robot",
    "law",
    "converged",
    "final_position_error_m",
    "final_orientation_error_rad",
    "time_to_converge_s",
    "cycles",
    "max_condition_number",
    "stop_reason",
    "fault_time_s",
    "stop_time_s",
    "stop_latency_s",
}


def _json(capsys: pytest.CaptureFixture[str]) -> dict:
    return json.loads(capsys.readouterr().out)


def test_sim_json_summary_has_the_issue_keys_and_exit_0(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(
        [
            "sim",
            "--camera",
            "geometric",
            "--json",
            "--duration",
            "3",
            "--log",
            str(tmp_path / "s"),
            "--seed",
            "2",
        ]
    )
    s = _json(capsys)
    assert rc == 0 and set(s) >= JSON_KEYS
    assert s["robot"] == "gough_stewart" and s["law"] == "pose" and s["converged"] is True
    assert s["stop_reason"] == "converged" and s["fault_time_s"] is None and s["stop_latency_s"] is None
    assert (tmp_path / "s" / "summary.json").is_file()
    # report reads it back, writes the figures
    rc = main(
        [
            "report",
            str(tmp_path / "s"),
            "--plot",
            str(tmp_path / "p"),
            "--csv",
            str(tmp_path / "d.csv"),
            "--json",
        ]
    )
    r = _json(capsys)
    assert rc == 0 and r["complete"] and r["cycles"] == s["cycles"] and len(r["plots"]) == 3
    assert r["csv_rows"] > s["cycles"] - 1 and (tmp_path / "p" / "errors.png").is_file()


def test_sim_with_negative_pose_lists_other_robot_gain_and_plots(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(
        [
            "sim", "--robot", "five_bar", "--law", "line", "--start", "-0.05,0.17", "--target", "0.0,0.196",
            "--adaptive", "4,1,50", "--camera", "geometric", "--noise-px", "0.5", "--json",
            "--log", str(tmp_path / "s"), "--plot", str(tmp_path / "p"),
        ]
    )  # fmt: skip
    s = _json(capsys)
    assert rc == 0 and s["robot"] == "five_bar" and s["law"] == "line" and s["converged"]
    assert {Path(p).name for p in s["plots"]} == {"errors.png", "joint_velocities.png", "trajectory.png"}


def test_an_injected_fault_exits_1_with_a_clear_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(
        [
            "sim",
            "--camera",
            "geometric",
            "--json",
            "--log",
            str(tmp_path / "s"),
            "--inject",
            "drive-fault@0.5:2",
            "--inject",
            "camera-stall@1.5",
        ]
    )
    out = capsys.readouterr()
    s = json.loads(out.out)
    assert rc == 1 and s["stop_reason"] == "drive-fault"
    assert s["fault_time_s"] == pytest.approx(0.5) and 0 < s["stop_latency_s"] < 0.05
    assert "stopped for a safety reason: drive-fault" in out.err and "node 2" in out.err


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--start", "1,2"], "--start: expected 6 numbers"),
        (["--target", "0,0,5,0,0,0"], "--target"),
        (["--inject", "foo@1"], "unknown fault kind 'foo'"),
        (["--inject", "drive-fault@x"], "not a number of seconds"),
        (["--inject", "drive-fault@1:9"], "actuator '9'"),
        (["--inject", "can-loss@1"], "needs an argument"),
        (["--inject", "controller-kill@1"], "own process"),
        (["--robot", "nope"], "not a file and not a shipped robots config"),
        (["--law", "leg-direction", "--robot", "prrrp"], "cannot control this robot"),
        (["--duration", "-1"], "--duration"),
        (["--pose-noise", "0.001"], "--pose-noise: expected 2 numbers"),
        (["--camera", "rendered", "--noise-px", "1"], "geometric camera"),
        (["--effects", "/nonexistent.toml"], "no such file"),
        (["--adaptive", "1,2"], "adaptive"),
        (["--model", "five_bar"], "--model"),
        (["--model", "/nonexistent.toml"], "no such file"),
        (["--truth", "par4"], "does not match"),
    ],
)
def test_bad_input_is_one_clear_line_exit_2_and_no_motion(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], needle: str
) -> None:
    rc = main(["sim", "--camera", "geometric", "--log", str(tmp_path / "s"), *argv])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s").exists()  # refused before anything was built: nothing moved, nothing logged


def test_sim_model_file_puts_another_model_in_the_controller_only(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--model FILE``: the controller's kinematic model; the world (and the summary's robot) stays
    ``--robot``; the session's config records both."""
    from jointfree.config import configs_dir

    text = (configs_dir() / "robots" / "gough_stewart.toml").read_text()
    model = tmp_path / "hexapod_model.toml"
    model.write_text(text.replace('name = "gough_stewart"', 'name = "hexapod_model"', 1))
    rc = main(
        ["sim", "--camera", "geometric", "--json", "--duration", "0.5", "--log", str(tmp_path / "s"),
         "--model", str(model)]
    )  # fmt: skip
    s = _json(capsys)
    assert rc == 0 and s["robot"] == "gough_stewart" and s["model"] == "hexapod_model"
    config = (tmp_path / "s" / "config.toml").read_text()
    assert "hexapod_model" in config and str(model) in config
    proc = subprocess.run(
        [sys.executable, "-m", "jointfree.cli", "sim", "--help"], capture_output=True, text=True, timeout=60
    )
    assert "--model" in proc.stdout and "calibrated" in proc.stdout and "--truth" in proc.stdout


def test_report_of_a_missing_or_broken_session_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["report", str(tmp_path / "nope")]) == 2
    assert "not a session folder" in capsys.readouterr().err
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "config.toml").write_text("x = 1\n")
    (tmp_path / "s" / "cycles.jsonl").write_text('{"t": 0}\n{broken\n{"t": 1}\n')
    assert main(["report", str(tmp_path / "s")]) == 2
    assert "line 2: not valid JSON" in capsys.readouterr().err


def test_servo_check_validates_a_shipped_setup_without_opening_anything(
    capsys: pytest.CaptureFixture[str], real_data_dir: Path
) -> None:
    rc = main(["servo", "--config", "hexapod_epos4_can0", "--eds-dir", str(real_data_dir / "eds"), "--check"])
    s = _json(capsys)
    assert rc == 0 and s["valid"] and s["bus"]["interface"] == "socketcan" and len(s["drives"]) == 6


def test_servo_refuses_a_bad_setup_before_anything_moves(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text(
        'robot = "gough_stewart"\n[bus]\ninterface = "socketcand"\nhost = "10.0.0.5"\nport = 29536\nchannel = "can0"\n'
    )
    assert main(["servo", "--config", str(cfg)]) == 2
    assert "not a loopback address" in capsys.readouterr().err


def test_sim_render_and_serve_are_dispatched_to_the_simulator(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["sim", "render", "--robot", "gough_stewart", "--out", str(tmp_path / "f.png")])
    assert rc == 0 and (tmp_path / "f.png").stat().st_size > 1000
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(["sim", "serve", "--help"])
    assert exc.value.code == 0 and "--robot" in capsys.readouterr().out


def test_a_real_process_never_prints_a_traceback() -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            "from jointfree.cli import main; raise SystemExit(main())",
            "sim",
            "--start",
            "x,y",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "--start" in proc.stderr
