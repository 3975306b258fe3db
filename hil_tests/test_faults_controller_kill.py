"""controller-kill, cross-process (issue 10): `jointfree sim serve` runs plant and drives in its own
process (socketcand on 127.0.0.1); a controller process runs the production CanopenBank against it,
enables the drives and commands motion; it is then killed with SIGKILL. The drives must stop on their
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

CONTROLLER = r"""
import json, sys, time
import numpy as np
from jointfree.clock import WallClock
from jointfree.drivers.canopen_bank import CanopenBank
from jointfree.sim_backends.hil import resolve_axes
from jointfree.robots import load_robot
kw = json.loads(sys.argv[1])
clock = WallClock()
bank = CanopenBank(resolve_axes(load_robot("gough_stewart")), clock, **kw)
bank.configure()
bank.enable()
print("enabled", flush=True)
while True:  # the loop a servo runs: one command per 20 ms; the master heartbeat comes with it
    bank.set_velocities(np.full(6, 0.002))
    time.sleep(0.02)
"""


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
def test_sigkill_of_the_controller_stops_every_drive_by_its_consumer_heartbeat() -> None:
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
        controller = _spawn(["-c", CONTROLLER, json.dumps(kw)])
        assert _readline(controller, 60).strip() == "enabled"
        # the drives are enabled and commanded: operation-enabled statuswords come back on each SYNC
        t_end = time.monotonic() + 10
        enabled: set[int] = set()
        while time.monotonic() < t_end and len(enabled) < 6:
            msg = listener.recv(0.5)
            if _is(msg, 0x181, 2) and int.from_bytes(msg.data[:2], "little") & 0x006F == 0x0027:
                enabled.add(msg.arbitration_id - 0x180)
        assert enabled == {1, 2, 3, 4, 5, 6}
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
def test_jointfree_servo_runs_its_loop_against_sim_serve_in_another_process(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """`jointfree servo --config FILE` on the wall clock, over socketcand to `jointfree sim serve`:
    validation, SDO configuration and enable of the six simulated drives, the loop on camera frames
    (a replayed image sequence: the server does not serve its camera yet), then a stop for a safety
    reason when the frames run out (camera-stall, exit 1), with a complete session."""
    import cv2
    import numpy as np

    from jointfree.clock import VirtualClock
    from jointfree.control.reproductions import HEXAPOD_START
    from jointfree.control.runner import motion_frames_after
    from jointfree.control.session import read_session
    from jointfree.robots import load_robot
    from jointfree.sim_backends.sim_camera import make_sim_camera

    robot = load_robot("gough_stewart")
    T = robot.pose(np.array(HEXAPOD_START))
    clock = VirtualClock()
    frame = make_sim_camera(robot, lambda: (clock.now(), T), clock, mode="rendered").read(0)
    assert frame is not None and frame.image is not None
    frames = tmp_path / "frames"
    frames.mkdir()
    for k in range(15):
        cv2.imwrite(str(frames / f"frame{k:03d}.png"), frame.image)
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
        kw = json.loads(_readline(server, 60))["can"]
        setup = tmp_path / "setup.toml"
        setup.write_text(
            f'robot = "gough_stewart"\nlaw = "pose"\ngain = 1.0\nduration_s = 20.0\n'
            f'[bus]\ninterface = "socketcand"\nhost = "{kw["host"]}"\nport = {kw["port"]}\nchannel = "{kw["channel"]}"\n'
            f'[drives]\ntype = "jointfree_sim"\nnode_ids = [1, 2, 3, 4, 5, 6]\n'
            f'[camera]\ndevice = "{frames}"\nfps = 30.0\n'
            # generous timeouts: two wall-clock processes on a loaded 2-core machine
            f"[limits]\nmax_joint_velocity = 0.002\nframe_timeout_s = 0.5\nheartbeat_timeout_s = 1.0\n"
        )
        proc = subprocess.run(
            [sys.executable, "-c", "from jointfree.cli import main; raise SystemExit(main())", "servo", "--config", str(setup), "--json", "--log", str(tmp_path / "s")],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(15)
        except subprocess.TimeoutExpired:
            server.kill()
    assert proc.returncode == 1, proc.stderr
    s = json.loads(proc.stdout)
    assert s["stop_reason"] == "camera-stall", s["stop_message"]
    assert "stopped for a safety reason: camera-stall" in proc.stderr
    assert s["cycles"] == 15 and s["forbidden_reads"] is None
    session = read_session(tmp_path / "s")
    msgs = list(session.can_messages())
    rpdo = [m for m in msgs if 0x201 <= m.arbitration_id <= 0x206]
    assert len(rpdo) >= 6 * 15  # one RPDO per drive per cycle went over the process boundary
    assert any(int.from_bytes(m.data[2:6], "little", signed=True) != 0 for m in rpdo)  # it commanded motion
    assert any(0x181 <= m.arbitration_id <= 0x186 for m in msgs)  # and heard the drives' statuswords
    assert not motion_frames_after(msgs, range(1, 7), s["stop_time_s"])
