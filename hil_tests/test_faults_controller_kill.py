"""controller-kill, cross-process (issue 10): `jointfree sim serve` runs plant and drives in its own
process (socketcand on 127.0.0.1); `jointfree servo` in another process runs the loop against it (socketcand bus,
served camera), drives enabled and moving; it is then killed with SIGKILL. The drives must stop on their
own: each one's consumer heartbeat (0x1016, 300 ms) expires and it takes its communication-error
reaction (quick stop), announcing it with EMCY 0x8130 (heartbeat lost).

Wall-clock processes: nothing here asserts a duration; the measured kill → EMCY times are printed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from typing import TypeGuard

import can
import pytest


def _spawn(args: list[str]) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        [sys.executable, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )


def _readline(proc: subprocess.Popen[str], timeout_s: float) -> str:
    import selectors

    sel = selectors.DefaultSelector()
    assert proc.stdout is not None
    sel.register(proc.stdout, selectors.EVENT_READ)
    if not sel.select(timeout_s):
        proc.kill()
        raise AssertionError(
            f"no output from {proc.args!r} within {timeout_s} s: {proc.stderr.read() if proc.stderr else ''}"
        )
    return proc.stdout.readline()


def _is(msg: can.Message | None, base: int, min_len: int) -> TypeGuard[can.Message]:
    """A frame from one of nodes 1…6 of the COB-ID ``base`` + node − 1, with enough bytes."""
    return msg is not None and base <= msg.arbitration_id <= base + 5 and len(msg.data) >= min_len


@pytest.mark.slow
def test_sigkill_of_the_controller_stops_every_drive_by_its_consumer_heartbeat(tmp_path) -> None:  # type: ignore[no-untyped-def]
    server = _spawn(
        [
            "-c",
            "from jointfree.cli import main; raise SystemExit(main())",
            "sim",
            "serve",
            "--robot",
            "gough_stewart",
        ]
    )
    controller = None
    listener = None
    try:
        info = json.loads(_readline(server, 60))
        kw = info["can"]
        assert kw["host"] == "127.0.0.1"  # loopback only
        listener = can.Bus(**kw)
        # the controller is `jointfree servo` itself, servoing on the served camera toward a target it
        # will not reach before it is killed (a low gain)
        setup = tmp_path / "setup.toml"
        setup.write_text(
            f'robot = "gough_stewart"\nlaw = "pose"\ngain = 0.3\nduration_s = 120.0\n'
            f'[bus]\ninterface = "socketcand"\nhost = "{kw["host"]}"\nport = {kw["port"]}\nchannel = "{kw["channel"]}"\n'
            f'[drives]\ntype = "jointfree_sim"\nnode_ids = [1, 2, 3, 4, 5, 6]\n'
            f'[camera]\ndevice = "{info["camera"]}"\nfps = 30.0\n'
            f"[limits]\nheartbeat_timeout_s = 1.0\nframe_timeout_s = 0.5\n[converge]\nstop_on_converge = false\n"
        )
        controller = _spawn(
            [
                "-c",
                "from jointfree.cli import main; raise SystemExit(main())",
                "servo",
                "--config",
                str(setup),
                "--json",
                "--log",
                str(tmp_path / "s"),
            ]
        )
        # the drives are enabled and commanded: operation-enabled statuswords and non-zero RPDOs
        t_end = time.monotonic() + 60
        enabled: set[int] = set()
        moving: set[int] = set()
        while time.monotonic() < t_end and (len(enabled) < 6 or len(moving) < 6):
            msg = listener.recv(0.5)
            if _is(msg, 0x181, 2) and int.from_bytes(msg.data[:2], "little") & 0x006F == 0x0027:
                enabled.add(msg.arbitration_id - 0x180)
            if _is(msg, 0x201, 6) and int.from_bytes(msg.data[2:6], "little", signed=True) != 0:
                moving.add(msg.arbitration_id - 0x200)
        assert enabled == {1, 2, 3, 4, 5, 6} and moving == {1, 2, 3, 4, 5, 6}, (enabled, moving)
        t_run = time.monotonic() + 1.0  # let it servo for a second, then kill it mid-run
        while time.monotonic() < t_run:
            listener.recv(0.1)
        controller.send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        controller.wait(10)
        emcy: dict[int, float] = {}
        t_end = t_kill + 15
        while time.monotonic() < t_end and len(emcy) < 6:
            msg = listener.recv(0.5)
            if _is(msg, 0x081, 2) and int.from_bytes(msg.data[:2], "little") == 0x8130:
                emcy.setdefault(msg.arbitration_id - 0x80, time.monotonic() - t_kill)
        print(f"\ncontroller SIGKILL → EMCY 0x8130 (heartbeat lost, quick stop) per node, wall s: {emcy}")
        assert set(emcy) == {1, 2, 3, 4, 5, 6}, (
            f"drives that did not stop on their own: {set(range(1, 7)) - set(emcy)}"
        )
        # the killed controller's session: every cycle up to the kill is on disk and `report` reads it
        from jointfree.cli.report import session_summary
        from jointfree.control.session import read_session

        session = read_session(tmp_path / "s")
        rep = session_summary(session)
        assert session.summary is None and not rep["complete"] and rep["cycles"] == len(session.cycles) >= 2
        assert rep["can_frames_logged"] > 100
    finally:
        if listener is not None:
            listener.shutdown()
        if controller is not None and controller.poll() is None:
            controller.kill()
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(15)
        except subprocess.TimeoutExpired:
            server.kill()
    assert server.returncode == 0  # clean shutdown on SIGTERM


@pytest.mark.slow
def test_jointfree_servo_closes_the_loop_against_sim_serve_in_another_process(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """`jointfree servo --config FILE` on the wall clock, exactly as on hardware: socketcand to the six
    simulated drives of `jointfree sim serve` (SDO configuration, enable, RPDO + SYNC per cycle) and its
    rendered camera over loopback TCP; pose servoing converges and the session is complete."""
    from jointfree.control.reproductions import HEXAPOD_TARGET
    from jointfree.control.runner import motion_frames_after
    from jointfree.control.session import read_session

    server = _spawn(
        [
            "-c",
            "from jointfree.cli import main; raise SystemExit(main())",
            "sim",
            "serve",
            "--robot",
            "gough_stewart",
        ]
    )
    try:
        info = json.loads(_readline(server, 60))
        kw = info["can"]
        assert info["camera"].startswith("tcp://127.0.0.1:")
        setup = tmp_path / "setup.toml"
        target = ", ".join(str(v) for v in HEXAPOD_TARGET)
        setup.write_text(
            f'robot = "gough_stewart"\nlaw = "pose"\ngain = 2.0\ntarget = [{target}]\nduration_s = 30.0\n'
            f'[bus]\ninterface = "socketcand"\nhost = "{kw["host"]}"\nport = {kw["port"]}\nchannel = "{kw["channel"]}"\n'
            f'[drives]\ntype = "jointfree_sim"\nnode_ids = [1, 2, 3, 4, 5, 6]\n'
            f'[camera]\ndevice = "{info["camera"]}"\nfps = 30.0\n'
            # generous timeouts: two wall-clock processes (one rendering 30 frames/s) on a loaded machine
            f"[limits]\nheartbeat_timeout_s = 1.0\nframe_timeout_s = 0.5\n"
        )
        proc = subprocess.run(
            [sys.executable, "-c", "from jointfree.cli import main; raise SystemExit(main())", "servo", "--config", str(setup), "--json", "--log", str(tmp_path / "s")],
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(15)
        except subprocess.TimeoutExpired:
            server.kill()
    assert proc.returncode == 0, proc.stderr
    s = json.loads(proc.stdout)
    print(
        f"\nservo ↔ sim serve: {s['cycles']} cycles, {s['frames_dropped']} frames dropped, converged in {s['time_to_converge_s']:.2f} s (wall), final {s['final_position_error_m'] * 1e3:.2f} mm / {s['final_orientation_error_rad'] * 1e3:.2f} mrad (measured)"
    )
    assert s["converged"] and s["stop_reason"] == "converged" and s["error_source"] == "measurement"
    assert s["final_position_error_m"] < 2e-3 and s["final_orientation_error_rad"] < 0.01
    session = read_session(tmp_path / "s")
    msgs = list(session.can_messages())
    rpdo = [m for m in msgs if 0x201 <= m.arbitration_id <= 0x206]
    assert len(rpdo) >= 6 * s["cycles"]  # one RPDO per drive per cycle went over the process boundary
    assert any(0x181 <= m.arbitration_id <= 0x186 for m in msgs)  # and the drives' statuswords came back
    assert not motion_frames_after(msgs, range(1, 7), s["stop_time_s"])
