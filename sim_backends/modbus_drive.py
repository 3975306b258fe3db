"""A simulated Modbus velocity drive: a real pymodbus server on 127.0.0.1 with a register map from config.

The registers, commands and fault bits are those of a drive TOML (``configs/drives/zlac8015d.toml``):
every register of the map exists (read-only ones refuse writes), every other address answers
"illegal data address", a target velocity outside the register's range answers "illegal data value",
as the ZLAC8015D does. The control register runs the drive's state (enable needs velocity mode, stop,
emergency stop, clear fault); faults are injected per motor and show in the fault registers. Every
request is recorded (:attr:`SimulatedModbusDrive.requests`), so tests can prove that the controller
never reads a feedback register. The drive's own watchdog (the map's ``comm_timeout`` register) stops it
when the master is silent longer than that, on the given clock.

Framing is Modbus TCP (``framer="socket"``) or RTU bytes over TCP (``framer="rtu"``), which a pyserial
``socket://127.0.0.1:PORT`` URL reaches exactly as it would a USB–RS485 adapter.
"""

from __future__ import annotations

import asyncio
import ipaddress
import socket
import threading
from dataclasses import dataclass

from pymodbus.constants import ExcCodes
from pymodbus.framer import FramerType
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from jointfree.clock import Clock, WallClock
from jointfree.drivers.modbus_map import RegisterMap
from jointfree.errors import ConfigError

VELOCITY_MODE = 3


@dataclass(frozen=True)
class Request:
    """One request as the drive saw it: function code, first address, count, written values (or None)."""

    function_code: int
    address: int
    count: int
    values: tuple[int, ...] | None
    t_s: float


class SimulatedModbusDrive:
    """One simulated unit (slave id ``unit``) of a Modbus velocity drive with one or more motors."""

    def __init__(
        self,
        register_map: RegisterMap,
        *,
        unit: int | None = None,
        clock: Clock | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        framer: str = "socket",
        velocity_limit_raw: int = 3000,
    ) -> None:
        if not ipaddress.ip_address(host).is_loopback:
            raise ConfigError(
                "SimulatedModbusDrive", "host", f"only loopback addresses are allowed, got {host}"
            )
        if framer not in ("socket", "rtu"):
            raise ConfigError("SimulatedModbusDrive", "framer", f"expected socket or rtu, got {framer!r}")
        self.map = register_map
        self.unit = register_map.default_unit if unit is None else unit
        self.clock = clock or WallClock()
        self.host = host
        self.port = port or _free_port(host)
        self.framer = FramerType.SOCKET if framer == "socket" else FramerType.RTU
        self.velocity_limit_raw = velocity_limit_raw
        self.requests: list[Request] = []
        self.enabled = False
        self.emergency_stopped = False
        self.silent = False
        """True: the drive does not answer (a cut cable): requests time out."""
        self.faults: dict[str, int] = {m.name: 0 for m in register_map.motors}
        self._last_request_t: float | None = None
        self._values: dict[int, int] = {}  # wire address → 16-bit word
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._lock = threading.Lock()

    # -- the drive's state ---------------------------------------------------------------------
    def word(self, name: str) -> int:
        r = self.map.reg(name)
        return self.map.decode(name, [self._values.get(a, 0) for a in range(r.address, r.address + r.count)])

    def target_raw(self, motor: str) -> int:
        return self.word(self.map.motor(motor).target_velocity)

    def velocity_si(self, motor: str) -> float:
        """What the motor does now, as joint velocity (m/s or rad/s): the target when enabled, else 0."""
        if not self.enabled or self.faults.get(motor):
            return 0.0
        return self.map.scaling.drive_to_joint(self.target_raw(motor))

    def inject_fault(self, motor: str, bits: int) -> None:
        """A fault on one motor (e.g. 0x0004 over-current): the drive stops, the fault register shows it."""
        self.map.motor(motor)
        with self._lock:
            self.faults[motor] = bits & 0xFFFF
            self.enabled = False

    def step(self) -> None:
        """The drive's communication watchdog, on the clock: silent master → stop."""
        timeout_ms = self.word("comm_timeout") if "comm_timeout" in self.map.registers else 0
        if (
            self.enabled
            and timeout_ms
            and self._last_request_t is not None
            and self.clock.now() - self._last_request_t > timeout_ms / 1000.0
        ):
            self._stop_motors()

    def reads_of(self, addresses: set[int]) -> list[Request]:
        """The recorded read requests that touched any of ``addresses``."""
        return [
            r
            for r in self.requests
            if r.function_code in (3, 4) and addresses & set(range(r.address, r.address + r.count))
        ]

    def _stop_motors(self) -> None:
        self.enabled = False
        for m in self.map.motors:
            r = self.map.reg(m.target_velocity)
            for a in range(r.address, r.address + r.count):
                self._values[a] = 0

    # -- server side ---------------------------------------------------------------------------
    async def _action(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        current_registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        if self.silent:
            await asyncio.sleep(3600)  # never answers; the client times out
        with self._lock:
            now = self.clock.now()
            self._last_request_t = now
            values = None if set_values is None else tuple(int(v) for v in set_values)
            self.requests.append(Request(function_code, address, count, values, now))
            if values is not None:
                exc = self._on_write(address, list(values))
                if exc is not None:
                    return exc
            # Refresh what reads return (fault registers, and anything the state changed).
            for m in self.map.motors:
                fr = self.map.reg(m.fault)
                self._values[fr.address] = self.faults[m.name]
            if "motor_status" in self.map.registers:
                running = [1 if self.velocity_si(m.name) != 0.0 else 0 for m in self.map.motors[:2]]
                left, right = [*running, 0, 0][:2]
                self._values[self.map.reg("motor_status").address] = left << 8 | right  # high byte left
            for i in range(len(current_registers)):
                a = start_address + i
                if a in self._values and (values is None or not address <= a < address + count):
                    current_registers[i] = self._values[a]
        return None

    def _on_write(self, address: int, words: list[int]) -> ExcCodes | None:
        by_addr = {r.address: r for r in self.map.registers.values()}
        staged = dict(self._values)
        for i, w in enumerate(words):
            staged[address + i] = w & 0xFFFF
        # Validate every register the write touches, as a whole value.
        touched = [r for r in by_addr.values() if address <= r.address < address + len(words)]
        for r in touched:
            value = self.map.decode(r.name, [staged.get(a, 0) for a in range(r.address, r.address + r.count)])
            if (
                r.name in {m.target_velocity for m in self.map.motors}
                and abs(value) > self.velocity_limit_raw
            ):
                return ExcCodes.ILLEGAL_VALUE
        self._values = staged
        control = self.map.registers.get("control")
        if control is not None and address <= control.address < address + len(words):
            cmd = self._values[control.address]
            c = self.map.commands
            if cmd == c.get("enable"):
                mode = (
                    self._values.get(self.map.reg("mode").address, 0)
                    if "mode" in self.map.registers
                    else VELOCITY_MODE
                )
                if mode == VELOCITY_MODE and not any(self.faults.values()):
                    self.enabled = True
                    self.emergency_stopped = False
            elif cmd == c.get("stop"):
                self._stop_motors()
            elif cmd == c.get("quick_stop"):
                self._stop_motors()
                self.emergency_stopped = True
            elif cmd == c.get("clear_fault"):
                self.faults = {k: 0 for k in self.faults}
            else:
                return ExcCodes.ILLEGAL_VALUE
        return None

    def _device(self) -> SimDevice:
        blocks = []
        for r in sorted(self.map.registers.values(), key=lambda r: r.address):
            blocks.append(
                SimData(
                    address=r.address,
                    count=r.count,
                    values=0,
                    datatype=DataType.REGISTERS,
                    readonly=r.access == "ro",
                )
            )
        return SimDevice(id=self.unit, simdata=blocks, action=self._action)

    async def _serve(self) -> None:
        self._stop = asyncio.Event()
        server = ModbusTcpServer(context=[self._device()], framer=self.framer, address=(self.host, self.port))
        await server.serve_forever(background=True)
        self._ready.set()
        await self._stop.wait()
        await server.shutdown()

    def _run(self) -> None:
        assert self._loop is not None
        try:
            self._loop.run_until_complete(self._serve())
        except BaseException as exc:  # surfaced by start()
            self._error = exc
            self._ready.set()
        finally:
            self._loop.close()

    def start(self, timeout_s: float = 5.0) -> int:
        """Serve in a background thread; returns the TCP port (127.0.0.1)."""
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._run, name=f"sim-modbus-{self.port}", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s) or self._error is not None:
            raise ConfigError(
                "SimulatedModbusDrive", "port", f"could not serve on {self.host}:{self.port}: {self._error}"
            )
        return self.port

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None and self._thread is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
            self._thread.join(5.0)
        self._loop = None

    def __enter__(self) -> SimulatedModbusDrive:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _free_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])
