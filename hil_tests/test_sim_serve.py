"""``jointfree sim serve`` in its own process: a controller reaches the drives through python-can's
socketcand interface on 127.0.0.1 exactly as it would reach hardware, and the server stops cleanly."""

from __future__ import annotations

import argparse
import json
import select
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

import canopen
import numpy as np
import pytest

from jointfree.clock import WallClock
from jointfree.drivers.canopen_bank import CanopenBank
from jointfree.errors import ConfigError
from jointfree.robots import load_robot
from jointfree.sim_backends.cia402_drive import shipped_eds
from jointfree.sim_backends.hil import resolve_axes
from jointfree.sim_backends.serve import add_serve_arguments, check_host, run_serve

START_TIMEOUT_S = 60.0  # generous: the machine is shared; this is a wait, not a timing assertion


def _start(*extra: str) -> tuple[subprocess.Popen[str], dict[str, Any]]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "jointfree.sim_backends.serve", "--robot", "gough_stewart", *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], START_TIMEOUT_S)
    if not ready:
        proc.kill()
        raise AssertionError("sim serve printed nothing")
    line = proc.stdout.readline()
    try:
        info = json.loads(line)
    except json.JSONDecodeError:
        proc.kill()
        raise AssertionError(
            f"first line is not JSON: {line!r}; stderr: {proc.stderr.read() if proc.stderr else ''}"
        ) from None
    return proc, info


@pytest.fixture
def server() -> Iterator[tuple[subprocess.Popen[str], dict[str, Any]]]:
    proc, info = _start()
    try:
        yield proc, info
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)


def _stop(proc: subprocess.Popen[str]) -> tuple[int, str]:
    proc.send_signal(signal.SIGTERM)
    _out, err = proc.communicate(timeout=30)
    return proc.returncode, err


def test_served_world_is_reached_like_hardware_and_stops_cleanly(
    server: tuple[subprocess.Popen[str], dict[str, Any]],
) -> None:
    proc, info = server
    # 1. The first line says how to reach it: loopback socketcand, the nodes, the robot.
    assert info["can"]["interface"] == "socketcand"
    assert info["can"]["host"] == "127.0.0.1" and info["can"]["port"] > 0
    assert info["nodes"] == [1, 2, 3, 4, 5, 6]
    assert info["robot"] == "gough_stewart" and isinstance(info["camera"], str)
    assert info["drive_type"] == "jointfree_sim"  # configs/drives/: the controller finds the same scaling

    # 2. A plain canopen master in this process: SDO upload of the device type, heartbeats.
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.05
    net.connect(**info["can"])
    heartbeats: list[bytes] = []
    try:
        net.subscribe(0x703, lambda can_id, data, t: heartbeats.append(bytes(data)))
        node = net.add_node(3, str(shipped_eds()))
        node.sdo.RESPONSE_TIMEOUT = 5.0  # a shared, loaded machine: a wait, not a timing assertion
        assert node.sdo[0x1000].raw == 0x00020192  # CiA 402 drive
        deadline = time.monotonic() + START_TIMEOUT_S
        while len(heartbeats) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert heartbeats[:2] == [b"\x7f", b"\x7f"]  # pre-operational, every 100 ms
    finally:
        net.disconnect()

    # 3. The production bank, built from the same default drives the server simulates.
    axes = resolve_axes(load_robot(info["robot"]))
    bank = CanopenBank(axes, WallClock(), sdo_timeout_s=5.0, state_timeout_s=30.0, **info["can"])
    try:
        bank.enable()
        bank.set_velocities(np.full(6, 0.002))
        assert {a.state for a in bank.health().axes} == {"OPERATION_ENABLED"}
        bank.disable()
    finally:
        bank.close()

    # 4. SIGTERM: clean shutdown, exit 0, no traceback.
    rc, err = _stop(proc)
    assert rc == 0 and "Traceback" not in err and "stopped" in err


def test_bad_effects_file_is_one_line_and_exit_2() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "jointfree.sim_backends.serve", "--effects", "/nonexistent/fx.toml"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and "fx.toml" in proc.stderr and "Traceback" not in proc.stderr


def test_non_loopback_bind_needs_an_explicit_flag() -> None:
    with pytest.raises(ConfigError, match="not a loopback address"):
        check_host("0.0.0.0", allow_non_loopback=False)
    assert check_host("127.0.0.1", allow_non_loopback=False) == "127.0.0.1"
    p = argparse.ArgumentParser()
    add_serve_arguments(p)
    with pytest.raises(ConfigError, match="--host"):
        run_serve(p.parse_args(["--host", "192.168.1.10"]))  # refused before anything is opened


def test_served_camera_delivers_rendered_frames_of_the_served_plant_on_loopback(
    server: tuple[subprocess.Popen[str], dict[str, Any]],
) -> None:
    from jointfree.sim_backends.sim_camera import RemoteCamera

    proc, info = server
    assert info["camera"].startswith("tcp://127.0.0.1:")
    host, port = info["camera"].removeprefix("tcp://").rsplit(":", 1)
    camera = RemoteCamera(host, int(port))
    try:
        first = camera.read(START_TIMEOUT_S)
        second = camera.read(START_TIMEOUT_S)
    finally:
        camera.close()
    assert first is not None and second is not None
    assert first.image is not None and first.image.shape == (768, 1024)
    assert second.seq > first.seq and second.timestamp_s > first.timestamp_s
    # A real picture, not a blank: the legs and the pattern make contrast.
    assert int(first.image.max()) - int(first.image.min()) > 100
    rc, _err = _stop(proc)
    assert rc == 0


def test_serving_without_a_camera_says_none() -> None:
    proc, info = _start("--camera", "none")
    try:
        assert info["camera"] == "none"
    finally:
        rc, _err = _stop(proc)
    assert rc == 0
