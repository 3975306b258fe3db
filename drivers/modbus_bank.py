"""Modbus velocity drives (TCP, or RTU over pyserial): the :class:`ModbusBank` actuator bank.

Each axis is one motor of one Modbus unit (slave id); a unit may carry several motors (the ZLAC8015D has
a left and a right one). The register map — addresses, types, commands, enable sequence, fault bits — is
a drive TOML read by :mod:`jointfree.drivers.modbus_map`; this module holds no address.

- :meth:`ModbusBank.enable`: check the fault registers (a fault is refused unless ``reset_faults``), write
  the map's enable sequence (velocity mode, ramps, the drive's communication watchdog), zero targets,
  then ``control = enable``;
- :meth:`ModbusBank.set_velocities`: per unit, the motors' target velocities in one FC 16 when their
  registers are contiguous (the vendor's "synchronous" frame), else one FC 06 each;
- :meth:`ModbusBank.halt` zero targets, :meth:`ModbusBank.quick_stop` ``control = quick_stop``,
  :meth:`ModbusBank.disable` zero targets then ``control = stop``;
- :meth:`ModbusBank.health` reads the fault registers only. Speed and position feedback registers are
  never read (no encoders in this design): the map marks them, and building such a read is refused.

A Modbus drive pushes nothing, so the "heartbeat age" of an axis is the age of its unit's last good
answer, on the given clock. Requests time out on wall time (the transport's), like any bus transaction.
"""

from __future__ import annotations

import ipaddress
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException
from pymodbus.framer import FramerType
from pymodbus.pdu import ModbusPDU

from jointfree.clock import Clock
from jointfree.config import Section
from jointfree.drivers.axis import AxisScaling
from jointfree.drivers.bank import AxisHealth, BankHealth, EmcyRecord, check_velocities
from jointfree.drivers.modbus_map import RegisterMap
from jointfree.errors import BusError, BusTimeout, ConfigError, DriveFault

log = logging.getLogger(__name__)

EXCEPTION_NAMES = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "server device failure",
    5: "acknowledge",
    6: "server device busy",
    8: "memory parity error",
    10: "gateway path unavailable",
    11: "gateway target device failed to respond",
}


@dataclass(frozen=True)
class ModbusAxis:
    """One actuator: motor ``motor`` of unit ``unit``, with its scaling (defaults: the map's)."""

    unit: int
    motor: str
    scaling: AxisScaling
    max_velocity_si: float | None = None
    name: str = ""

    @property
    def label(self) -> str:
        return self.name or f"unit {self.unit} {self.motor}"


def modbus_axes_from_section(sec: Section, register_map: RegisterMap) -> list[ModbusAxis]:
    """Axes from ``[[drives.axis]]`` tables with ``unit`` and ``motor`` (+ scaling overrides)."""
    axes = []
    for ax in sec.sections("axis"):
        unit = ax.integer("unit", register_map.default_unit, min_value=1, max_value=247)
        motor = ax.string("motor", choices=tuple(m.name for m in register_map.motors))
        scaling = AxisScaling.from_section(
            ax, defaults=register_map.scaling, raw_range=register_map.scaling.raw_range
        )
        vmax = ax.number("max_velocity", register_map.max_velocity_si or 0.0, min_value=0.0) or None
        name = ax.string("name", "")
        ax.finish()
        axes.append(ModbusAxis(unit=unit, motor=motor, scaling=scaling, max_velocity_si=vmax, name=name))
    if not axes:
        raise sec.error("axis", "no axes: give [[drives.axis]] tables with unit and motor")
    keys = [(a.unit, a.motor) for a in axes]
    for k in keys:
        if keys.count(k) > 1:
            raise sec.error("axis", f"unit {k[0]} motor {k[1]} used twice")
    return axes


class ModbusBank:
    """An :class:`jointfree.drivers.bank.ActuatorBank` of Modbus velocity drives on one link.

    Args:
        axes: one :class:`ModbusAxis` per actuator, in the order of the ``qdot`` vector.
        clock: the run's clock (health ages).
        register_map: the drive type's map.
        transport: ``"tcp"`` (``host``, ``port``) or ``"rtu"`` (``serial_port``: a device like
            ``/dev/ttyUSB0`` or any pyserial URL, e.g. ``socket://127.0.0.1:5020``).
        timeout_s: per request (wall time); retries: resends on no answer.
    """

    def __init__(
        self,
        axes: Sequence[ModbusAxis],
        clock: Clock,
        *,
        register_map: RegisterMap,
        transport: str = "tcp",
        host: str = "127.0.0.1",
        port: int = 502,
        serial_port: str | None = None,
        baudrate: int | None = None,
        timeout_s: float = 0.2,
        retries: int = 1,
        allow_remote: bool = False,
    ) -> None:
        if not axes:
            raise ConfigError("ModbusBank", "axes", "no axes given")
        for a in axes:
            register_map.motor(a.motor)
        self.map = register_map
        self.clock = clock
        self._axes = list(axes)
        self._units = sorted({a.unit for a in axes})
        self._enabled = False
        self._closed = False
        self._last_ok: dict[int, float] = {}
        self._fault_bits: dict[tuple[int, str], int] = {}
        self._last_fault: dict[tuple[int, str], EmcyRecord] = {}
        self._reachable: dict[int, bool] = {}
        self.timeout_s = float(timeout_s)
        self.client: ModbusTcpClient | ModbusSerialClient
        if transport == "tcp":
            # The project's network rule: loopback by default. A Modbus TCP gateway on the machine's LAN
            # is a deployment choice that must be made explicitly (``allow_remote=True``).
            try:
                loop = ipaddress.ip_address(host).is_loopback
            except ValueError:
                loop = host == "localhost"
            if not loop and not allow_remote:
                raise ConfigError(
                    "ModbusBank",
                    "host",
                    f"only loopback addresses are allowed unless allow_remote is set, got {host!r}",
                )
            self.client = ModbusTcpClient(
                host, port=port, timeout=timeout_s, retries=retries, reconnect_delay=0
            )
            self.where = f"modbus tcp {host}:{port}"
        elif transport == "rtu":
            if not serial_port:
                raise ConfigError("ModbusBank", "serial_port", "required for transport rtu")
            ser: dict[str, Any] = dict(register_map.serial)
            self.client = ModbusSerialClient(
                serial_port,
                framer=FramerType.RTU,
                baudrate=int(baudrate or ser.get("baudrate", 115200)),
                bytesize=int(ser.get("bytesize", 8)),
                parity=str(ser.get("parity", "N")),
                stopbits=int(ser.get("stopbits", 1)),
                timeout=timeout_s,
                retries=retries,
                reconnect_delay=0,
            )
            self.where = f"modbus rtu {serial_port}"
        else:
            raise ConfigError("ModbusBank", "transport", f"expected tcp or rtu, got {transport!r}")
        if not self.client.connect():
            raise BusError(f"{self.where}: cannot connect")

    # -- ActuatorBank --------------------------------------------------------------------------
    @property
    def n_axes(self) -> int:
        return len(self._axes)

    @property
    def axes(self) -> list[ModbusAxis]:
        return list(self._axes)

    def enable(self, *, reset_faults: bool = False) -> None:
        self._check_open()
        self._read_faults(raise_on_error=True)
        faulted = [a for a in self._axes if self._fault_bits.get((a.unit, a.motor))]
        if faulted and not reset_faults:
            raise DriveFault(
                "refusing to enable: "
                + "; ".join(
                    f"{a.label} fault 0x{self._fault_bits[(a.unit, a.motor)]:04X} ({self.map.fault_text(self._fault_bits[(a.unit, a.motor)])})"
                    for a in faulted
                )
                + " (reset deliberately: enable(reset_faults=True))"
            )
        for unit in self._units:
            if faulted and "clear_fault" in self.map.commands:
                self._execute(self.map.write_request(unit, "control", self.map.command("clear_fault")), unit)
            for name, value in self.map.enable_sequence:
                self._execute(self.map.write_request(unit, name, value), unit)
            self._write_targets(unit, {m.name: 0 for m in self.map.motors})
            self._execute(self.map.write_request(unit, "control", self.map.command("enable")), unit)
        self._read_faults(raise_on_error=True)
        still = [a for a in self._axes if self._fault_bits.get((a.unit, a.motor))]
        if still:
            raise DriveFault("faults remain after enabling: " + ", ".join(a.label for a in still))
        self._enabled = True

    def set_velocities(self, qdot: np.ndarray) -> None:
        self._check_open()
        q = check_velocities(qdot, self.n_axes)
        raws = [a.scaling.joint_to_drive(v) for a, v in zip(self._axes, q)]  # may refuse: nothing sent
        if not self._enabled:
            raise DriveFault("refused velocity command: the bank is not enabled (call enable())")
        per_unit: dict[int, dict[str, int]] = {}
        for a, raw in zip(self._axes, raws):
            per_unit.setdefault(a.unit, {})[a.motor] = raw
        for unit, targets in per_unit.items():
            self._write_targets(unit, targets)

    def halt(self) -> None:
        self._check_open()
        if not self._enabled:
            return
        for unit in self._units:
            self._write_targets(unit, {a.motor: 0 for a in self._axes if a.unit == unit})

    def quick_stop(self) -> None:
        """``control = quick_stop`` to every unit; every unit is tried even if one fails."""
        self._check_open()
        self._enabled = False
        errors = []
        for unit in self._units:
            try:
                self._execute(self.map.write_request(unit, "control", self.map.command("quick_stop")), unit)
            except (BusError, BusTimeout, DriveFault) as exc:
                errors.append(str(exc))
        if errors:
            raise BusTimeout("quick stop not confirmed: " + "; ".join(errors))

    def disable(self) -> None:
        self._check_open()
        self._enabled = False
        errors = []
        for unit in self._units:
            try:
                self._write_targets(unit, {a.motor: 0 for a in self._axes if a.unit == unit})
                self._execute(self.map.write_request(unit, "control", self.map.command("stop")), unit)
            except (BusError, BusTimeout, DriveFault) as exc:
                errors.append(str(exc))
        if errors:
            raise BusTimeout("disable not confirmed: " + "; ".join(errors))

    def health(self) -> BankHealth:
        """Reads the fault registers of every unit (never feedback); a unit that does not answer keeps
        its last known faults and its answer age grows."""
        if not self._closed:
            self._read_faults(raise_on_error=False)
        now = self.clock.now()
        axes = []
        for i, a in enumerate(self._axes):
            bits = self._fault_bits.get((a.unit, a.motor), 0)
            last = self._last_ok.get(a.unit)
            state = "FAULT" if bits else ("OPERATION_ENABLED" if self._enabled else "SWITCH_ON_DISABLED")
            if not self._reachable.get(a.unit, False):
                state = "NO_ANSWER"
            axes.append(
                AxisHealth(
                    axis=i,
                    name=a.label,
                    state=state,
                    fault=bool(bits),
                    fault_code=bits,
                    last_emcy=self._last_fault.get((a.unit, a.motor)),
                    heartbeat_age_s=None if last is None else max(0.0, now - last),
                    nmt_state=None,
                )
            )
        return BankHealth(timestamp_s=now, axes=tuple(axes))

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.client.close()

    def __enter__(self) -> ModbusBank:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals -----------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise BusError(f"{self.where}: the bank is closed")

    def _write_targets(self, unit: int, targets: dict[str, int]) -> None:
        motors = [m for m in self.map.motors if m.name in targets]
        names = [m.target_velocity for m in motors]
        values = [targets[m.name] for m in motors]
        if len(names) > 1 and self.map.contiguous(names):
            self._execute(self.map.write_block_request(unit, names, values), unit)
        else:
            for n, v in zip(names, values):
                self._execute(self.map.write_request(unit, n, v), unit)

    def _read_faults(self, *, raise_on_error: bool) -> None:
        for unit in self._units:
            faults = [m.fault for m in self.map.motors]
            regs = sorted((self.map.reg(f) for f in faults), key=lambda r: r.address)
            try:
                if self.map.contiguous([r.name for r in regs]):
                    rr = self._execute(self.map.read_request(unit, regs[0].name, regs[-1].name), unit)
                    words = list(rr.registers)
                    got = {r.name: words[r.address - regs[0].address] for r in regs}
                else:
                    got = {
                        r.name: int(self._execute(self.map.read_request(unit, r.name), unit).registers[0])
                        for r in regs
                    }
            except (BusError, BusTimeout, DriveFault):
                self._reachable[unit] = False
                if raise_on_error:
                    raise
                continue
            for m in self.map.motors:
                bits = int(got[m.fault]) & 0xFFFF
                key = (unit, m.name)
                if bits and bits != self._fault_bits.get(key):
                    self._last_fault[key] = EmcyRecord(
                        code=bits, timestamp_s=self.clock.now(), text=self.map.fault_text(bits)
                    )
                self._fault_bits[key] = bits

    def _execute(self, request: ModbusPDU, unit: int) -> Any:
        what = f"{self.where} unit {unit}: function {request.function_code} at 0x{request.address:04X}"
        try:
            response = self.client.execute(False, request)
        except ModbusIOException as exc:
            self._reachable[unit] = False
            raise BusTimeout(f"{what}: no answer within {self.timeout_s:g} s ({exc})") from None
        except ConnectionException as exc:
            self._reachable[unit] = False
            raise BusError(f"{what}: connection failed ({exc})") from None
        except ModbusException as exc:
            self._reachable[unit] = False
            raise BusError(f"{what}: {exc}") from None
        except OSError as exc:
            self._reachable[unit] = False
            raise BusError(f"{what}: {exc}") from None
        if response is None:
            self._reachable[unit] = False
            raise BusTimeout(f"{what}: no answer within {self.timeout_s:g} s")
        self._reachable[unit] = True
        self._last_ok[unit] = self.clock.now()
        if response.isError():
            code = int(getattr(response, "exception_code", 0))
            raise DriveFault(f"{what}: Modbus exception {code} ({EXCEPTION_NAMES.get(code, 'unknown')})")
        return response
