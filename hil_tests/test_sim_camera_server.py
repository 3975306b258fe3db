"""The simulated camera served over loopback TCP (for ``jointfree sim serve``): a controller in another
process reads the same frames (sequence, timestamp, image, measurement) through the Camera protocol;
only loopback addresses are accepted, and a vanished server is a CameraError."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from jointfree.clock import VirtualClock, WallClock
from jointfree.errors import CameraError, ConfigError
from jointfree.robots import load_robot
from jointfree.sim_backends.sim_camera import FrameServer, RemoteCamera, make_sim_camera

ROBOT = load_robot("gough_stewart")


def test_frames_cross_the_socket_unchanged() -> None:
    clock = VirtualClock()
    local = make_sim_camera(ROBOT, lambda: (clock.now(), ROBOT.home_T), clock, mode="both", fps=10.0, seed=3)
    mirror = make_sim_camera(ROBOT, lambda: (clock.now(), ROBOT.home_T), clock, mode="both", fps=10.0, seed=3)
    server = FrameServer(local)
    remote = RemoteCamera(*server.address)
    try:
        for _ in range(3):
            got, want = remote.read(0.0), mirror.read(0.0)
            assert got is not None and want is not None
            assert (got.seq, got.timestamp_s) == (want.seq, want.timestamp_s)
            assert got.image is not None and want.image is not None and np.array_equal(got.image, want.image)
            gm, wm = got.measurement, want.measurement
            assert gm is not None and wm is not None and gm.edges is not None and wm.edges is not None
            np.testing.assert_array_equal(gm.edges, wm.edges)
            np.testing.assert_array_equal(gm.edge_valid, wm.edge_valid)
            np.testing.assert_array_equal(gm.cam_T_pattern, wm.cam_T_pattern)
            assert gm.quality == wm.quality and gm.timestamp_s == wm.timestamp_s
            assert remote.read(0.0) is None  # nothing new at this virtual time: a timeout
            clock.advance(0.1)
        assert remote.stats.frames == 3 and remote.stats.timeouts == 3
    finally:
        remote.close()
        server.close()
    with pytest.raises(CameraError):
        RemoteCamera(*server.address, connect_timeout_s=1.0).read(0.0)


@pytest.mark.parametrize("host", ["0.0.0.0", "192.168.1.10", "example.org"])
def test_only_loopback_is_accepted(host: str) -> None:
    clock = VirtualClock()
    cam = make_sim_camera(ROBOT, lambda: (clock.now(), ROBOT.home_T), clock)
    with pytest.raises(ConfigError, match="loopback"):
        FrameServer(cam, host=host)
    with pytest.raises(ConfigError, match="loopback"):
        RemoteCamera(host, 1234)


CLIENT = """
import json, sys
from jointfree.sim_backends.sim_camera import RemoteCamera
cam = RemoteCamera("127.0.0.1", int(sys.argv[1]))
frames = [cam.read(5.0) for _ in range(3)]
print(json.dumps([[f.seq, f.timestamp_s, list(f.image.shape)] for f in frames if f is not None]))
cam.close()
"""


def test_a_controller_in_another_process_reads_frames() -> None:
    clock = WallClock()
    cam = make_sim_camera(ROBOT, lambda: (clock.now(), ROBOT.home_T), clock, mode="rendered", fps=20.0)
    server = FrameServer(cam)
    try:
        out = subprocess.run(
            [sys.executable, "-c", CLIENT, str(server.address[1])],
            capture_output=True,
            text=True,
            timeout=120,
        )
    finally:
        server.close()
    assert out.returncode == 0, out.stderr
    frames = json.loads(out.stdout)
    assert len(frames) == 3
    seqs = [f[0] for f in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == 3
    assert all(f[2] == [768, 1024] for f in frames)
