"""``jointfree sim serve``: plant and simulated CiA 402 drives as their own process, on loopback only.

A controller in another process reaches the simulated bus through python-can's built-in
``socketcand`` interface: this module is a small socketcand-protocol server (raw mode) on
127.0.0.1, bridging each TCP client to the simulator's in-process virtual CAN channel. No new
dependency, no multicast (python-can's ``udp_multicast`` is not used), no address outside
127.0.0.0/8 unless ``--allow-non-loopback`` is given explicitly.

The first line on stdout is one JSON object telling how to reach it::

    {"can": {"interface": "socketcand", "host": "127.0.0.1", "port": 41234, "channel": "can0"},
     "nodes": [1, 2, 3, 4, 5, 6], "camera": "tcp://127.0.0.1:41235", "robot": "gough_stewart",
     "drive_type": "jointfree_sim", "pid": 12345}

so that ``can.Bus(**info["can"])`` (or ``canopen.Network().connect(**info["can"])``) talks to the
drives exactly as to hardware. It then runs the world on the wall clock until SIGINT or SIGTERM and
shuts down cleanly (exit code 0). The simulated camera (``--camera``, rendered by default) is served
on loopback TCP at ``"camera": "tcp://127.0.0.1:PORT"``; read it with
``jointfree.sim_backends.sim_camera.RemoteCamera(host, port)`` (``"none"`` with ``--camera none``).

Protocol (socketcand, raw mode): server ``< hi >``; client ``< open CHANNEL >`` → ``< ok >``;
client ``< rawmode >`` → ``< ok >``; then client ``< send ID DLC B0 B1 … >`` (hex) and server
``< frame ID SECONDS.USEC DATAHEX >``.
"""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import json
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any

import can

from jointfree.clock import WallClock
from jointfree.errors import BusError, ConfigError
from jointfree.sim_backends.effects import load_effects
from jointfree.sim_backends.hil import HilWorld

DEFAULT_HOST = "127.0.0.1"
CAN_CHANNEL_NAME = "can0"
# The client's handshake reads each "< ok >" with a single recv(): nothing may follow it in the same
# TCP segment, so frames start flowing only this long after the last handshake answer.
HANDSHAKE_QUIET_S = 0.05


def check_host(host: str, allow_non_loopback: bool) -> str:
    """The bind address, refused outside 127.0.0.0/8 (and ::1) unless explicitly allowed."""
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        raise ConfigError("command line", "--host", f"expected an IP address, got {host!r}") from None
    if not addr.is_loopback and not allow_non_loopback:
        raise ConfigError(
            "command line",
            "--host",
            f"{host} is not a loopback address: the simulator serves 127.0.0.1 only "
            "(--allow-non-loopback to override deliberately)",
        )
    return host


def _frame_line(msg: can.Message) -> bytes:
    can_id = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    t = msg.timestamp if msg.timestamp else time.time()
    return f"< frame {can_id} {t:.6f} {bytes(msg.data).hex().upper()} >".encode("ascii")


def _parse_send(cmd: str) -> can.Message | None:
    """``< send 601 8 40 0 10 0 0 0 0 0 >`` (inner text without the brackets) → a Message."""
    parts = cmd.split()
    if len(parts) < 3 or parts[0] != "send":
        return None
    try:
        can_id = int(parts[1], 16)
        dlc = int(parts[2], 16)
        data = bytes(int(b, 16) for b in parts[3 : 3 + dlc])
    except ValueError:
        return None
    if dlc > 8 or len(data) != dlc:
        return None
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=len(parts[1]) > 3 or can_id > 0x7FF)


class _Client:
    """One TCP client bridged to the virtual channel."""

    def __init__(self, sock: socket.socket, channel: str, stop: threading.Event) -> None:
        self.sock = sock
        self.channel = channel
        self.stop = stop
        self.bus: can.BusABC | None = None
        self._closed = False
        self.thread = threading.Thread(target=self._run, name="jointfree-socketcand-client", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def _send_text(self, text: str) -> None:
        self.sock.sendall(text.encode("ascii"))

    def _run(self) -> None:
        writer: threading.Thread | None = None
        try:
            self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.sock.settimeout(0.2)
            self._send_text("< hi >")
            buffer = ""
            while not self.stop.is_set():
                try:
                    chunk = self.sock.recv(4096)
                except TimeoutError:
                    continue
                if not chunk:
                    break
                buffer += chunk.decode("ascii", errors="replace")
                while True:
                    start = buffer.find("<")
                    end = buffer.find(">", start + 1)
                    if start < 0 or end < 0:
                        if start < 0:
                            buffer = ""
                        break
                    cmd = buffer[start + 1 : end].strip()
                    buffer = buffer[end + 1 :]
                    if cmd.startswith("open "):
                        self._send_text("< ok >")
                    elif cmd == "rawmode":
                        self.bus = can.Bus(
                            interface="virtual", channel=self.channel, receive_own_messages=False
                        )
                        self._send_text("< ok >")
                        writer = threading.Thread(
                            target=self._forward, name="jointfree-socketcand-tx", daemon=True
                        )
                        writer.start()
                    elif cmd.startswith("send ") and self.bus is not None:
                        msg = _parse_send(cmd)
                        if msg is not None:
                            self.bus.send(msg)
                    elif cmd.startswith("send "):
                        self._send_text("< error not in raw mode >")
        except (OSError, can.CanError):
            pass  # the client went away
        finally:
            self.stop_client()
            if writer is not None:
                writer.join(timeout=1.0)
            if self.bus is not None:
                self.bus.shutdown()

    def _forward(self) -> None:
        time.sleep(HANDSHAKE_QUIET_S)
        bus = self.bus
        assert bus is not None
        try:
            while not self.stop.is_set() and not self._closed:
                msg = bus.recv(timeout=0.05)
                if msg is not None and not msg.is_error_frame:
                    self.sock.sendall(_frame_line(msg))
        except (OSError, can.CanError):
            self.stop_client()

    def stop_client(self) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        self.sock.close()


class SocketcandServer:
    """A socketcand (raw mode) server bridging TCP clients to a python-can virtual channel."""

    def __init__(self, channel: str, host: str = DEFAULT_HOST, port: int = 0) -> None:
        self.channel = channel
        self.stop = threading.Event()
        self.clients: list[_Client] = []
        try:
            self.sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((host, port))
            self.sock.listen(8)
        except OSError as exc:
            raise BusError(f"cannot listen on {host}:{port}: {exc}") from None
        self.sock.settimeout(0.2)
        self.host, self.port = self.sock.getsockname()[:2]
        self.thread = threading.Thread(target=self._accept, name="jointfree-socketcand", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def _accept(self) -> None:
        while not self.stop.is_set():
            try:
                conn, _addr = self.sock.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            client = _Client(conn, self.channel, self.stop)
            self.clients.append(client)
            client.start()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=2.0)
        self.sock.close()
        for c in self.clients:
            c.stop_client()
            c.thread.join(timeout=2.0)

    @property
    def can_kwargs(self) -> dict[str, Any]:
        return {"interface": "socketcand", "host": self.host, "port": self.port, "channel": CAN_CHANNEL_NAME}


# -- command line ---------------------------------------------------------------------------------------


def add_serve_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``jointfree sim serve``."""
    p.add_argument("--robot", default="gough_stewart", help="shipped robot name or TOML path")
    p.add_argument("--effects", metavar="FILE", help="actuator effects TOML (configs/effects/ or a path)")
    p.add_argument(
        "--truth", default="nominal", help="true geometry: nominal, real (the hexapod's), or a robot TOML"
    )
    p.add_argument("--drive-type", metavar="NAME", help="CiA 402 drive type (configs/drives/ or a TOML path)")
    p.add_argument(
        "--eds-dir", action="append", default=[], metavar="DIR", help="where vendor EDS/DCF files are"
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (frame loss, camera noise)")
    p.add_argument(
        "--camera",
        default="default",
        metavar="NAME|FILE|none",
        help="simulated camera served on loopback TCP (configs/cameras/ name or TOML; 'none': no camera)",
    )
    p.add_argument(
        "--camera-mode",
        choices=("geometric", "rendered"),
        default="rendered",
        help="rendered grey images (default) or geometric features",
    )
    p.add_argument("--rate-hz", type=float, default=1000.0, help="plant step rate, Hz (default 1000)")
    p.add_argument("--host", default=DEFAULT_HOST, help="bind address (default 127.0.0.1)")
    p.add_argument(
        "--port", type=int, default=0, help="TCP port of the socketcand server (default: any free)"
    )
    p.add_argument(
        "--allow-non-loopback",
        action="store_true",
        help="allow a --host outside 127.0.0.0/8 (not recommended)",
    )


def _effects_path(name: str) -> Path:
    p = Path(name)
    if p.is_file():
        return p
    from jointfree.config import resolve_config

    return resolve_config(name, "effects")


def run_serve(args: argparse.Namespace) -> int:
    """Run until SIGINT/SIGTERM; the first stdout line is the JSON connection info. Returns 0."""
    host = check_host(args.host, args.allow_non_loopback)
    if not 0 <= args.port <= 65535:
        raise ConfigError("command line", "--port", f"expected 0…65535, got {args.port}")
    if not (args.rate_hz > 0 and args.rate_hz <= 20000):
        raise ConfigError("command line", "--rate-hz", f"expected 0 < rate ≤ 20000 Hz, got {args.rate_hz}")
    effects = load_effects(_effects_path(args.effects)) if args.effects else []
    channel = f"jointfree-serve-{os.getpid()}"
    clock = WallClock()
    world = HilWorld(
        args.robot,
        channel=channel,
        truth=args.truth,
        effects=effects,
        drive_type=args.drive_type,
        eds_dirs=args.eds_dir,
        clock=clock,
        dt_s=1.0 / args.rate_hz,
        seed=args.seed,
    )
    stop = threading.Event()
    server: SocketcandServer | None = None
    frame_server: Any = None
    previous: dict[signal.Signals, Any] = {}

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    try:
        server = SocketcandServer(channel, host, args.port)
        server.start()
        camera_info = "none"
        if args.camera != "none":
            # Imported here: a served bus without a camera must not need the renderer.
            from jointfree.sim_backends.sim_camera import FrameServer, make_sim_camera

            camera = make_sim_camera(
                world.plant.truth,
                lambda: (world.t_s, world.true_pose()),
                clock,
                camera=None if args.camera == "default" else args.camera,
                mode=args.camera_mode,
                seed=args.seed,
            )
            frame_server = FrameServer(camera, host)
            camera_info = f"tcp://{frame_server.address[0]}:{frame_server.address[1]}"
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
        info = {
            "can": server.can_kwargs,
            "nodes": world.nodes,
            "camera": camera_info,
            "robot": world.robot.name,
            "drive_type": world.axes[0].drive.name,
            "pid": os.getpid(),
        }
        sys.stdout.write(json.dumps(info) + "\n")
        sys.stdout.flush()
        world.run_live(stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if frame_server is not None:
            frame_server.close()
        if server is not None:
            server.close()
        world.close()
    print("jointfree sim serve: stopped", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m jointfree.sim_backends.serve`` (same as ``jointfree sim serve``)."""
    from jointfree.errors import JointfreeError

    parser = argparse.ArgumentParser(prog="jointfree sim serve", description=__doc__.split("\n\n")[0])
    add_serve_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run_serve(args)
    except JointfreeError as exc:
        print(f"jointfree sim serve: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
