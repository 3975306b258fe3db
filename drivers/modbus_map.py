"""A Modbus drive's register map, read from a drive TOML (e.g. ``configs/drives/zlac8015d.toml``).

The map is data, not code: register names → (address, type, access, unit, feedback flag), the command
values written to the control register, the enable sequence, the per-motor registers and the fault bits.
Addressing is explicit: ``register_base`` says whether the file's addresses are the PDU addresses on
the wire (0) or 1-based register numbers (1, then 1 is subtracted). There is no hidden +1 anywhere
(compare pymodbus' datastore ``address += 1``, the cause of years of off-by-one reports).

Values are encoded with pymodbus' own converters (signed/unsigned 16/32-bit, word order from the map),
and requests are built as pymodbus PDUs, so what the tests compare byte for byte with the vendor's
frames is exactly what the bank sends.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from pymodbus.client.mixin import ModbusClientMixin
from pymodbus.pdu import ModbusPDU
from pymodbus.pdu import register_message as reg

from jointfree.config import Section, load_toml, resolve_config
from jointfree.drivers.axis import INT16_RANGE, INT32_RANGE, AxisScaling
from jointfree.errors import ConfigError, DriveFault

DT = ModbusClientMixin.DATATYPE
TYPES: dict[str, tuple[DT, int, tuple[int, int]]] = {
    "u16": (DT.UINT16, 1, (0, 0xFFFF)),
    "i16": (DT.INT16, 1, INT16_RANGE),
    "u32": (DT.UINT32, 2, (0, 0xFFFFFFFF)),
    "i32": (DT.INT32, 2, INT32_RANGE),
}


@dataclass(frozen=True)
class Register:
    """One register (or a 32-bit pair). ``address`` is the PDU address on the wire (base applied)."""

    name: str
    address: int
    type: str = "u16"
    access: str = "rw"
    unit: str = ""
    feedback: bool = False
    description: str = ""

    @property
    def count(self) -> int:
        return TYPES[self.type][1]

    @property
    def value_range(self) -> tuple[int, int]:
        return TYPES[self.type][2]


@dataclass(frozen=True)
class Motor:
    name: str
    target_velocity: str
    fault: str


@dataclass(frozen=True)
class RegisterMap:
    """The register map of one Modbus drive type. See ``configs/drives/zlac8015d.toml``."""

    name: str
    register_base: int
    word_order: Literal["big", "little"]
    registers: dict[str, Register]
    commands: dict[str, int]
    motors: tuple[Motor, ...]
    enable_sequence: tuple[tuple[str, int], ...]
    faults: dict[int, str]
    scaling: AxisScaling
    max_velocity_si: float | None = None
    default_unit: int = 1
    serial: dict[str, object] = field(default_factory=dict)
    source: str = ""

    # -- lookup ----------------------------------------------------------------------------------
    def reg(self, name: str) -> Register:
        try:
            return self.registers[name]
        except KeyError:
            raise ConfigError(self.source, f"registers.{name}", "no such register in the map") from None

    def motor(self, name: str) -> Motor:
        for m in self.motors:
            if m.name == name:
                return m
        raise ConfigError(
            self.source, "motor", f"no motor {name!r} (known: {', '.join(m.name for m in self.motors)})"
        )

    def command(self, name: str) -> int:
        try:
            return self.commands[name]
        except KeyError:
            raise ConfigError(self.source, f"commands.{name}", "missing from the map") from None

    def feedback_addresses(self) -> set[int]:
        """Every wire address covered by a register marked ``feedback`` (never read by the bank)."""
        out: set[int] = set()
        for r in self.registers.values():
            if r.feedback:
                out.update(range(r.address, r.address + r.count))
        return out

    def fault_text(self, bits: int) -> str:
        names = [text for bit, text in sorted(self.faults.items()) if bits & bit]
        unknown = bits & ~sum(self.faults)
        if unknown:
            names.append(f"unknown bits 0x{unknown:04X}")
        return ", ".join(names) or "no fault"

    # -- encoding ---------------------------------------------------------------------------------
    def encode(self, name: str, value: int) -> list[int]:
        """A value → the register words to write (range-checked for the register's type)."""
        r = self.reg(name)
        lo, hi = r.value_range
        v = int(value)
        if not lo <= v <= hi:
            raise DriveFault(f"{self.name}: value {v} out of range [{lo}, {hi}] for {name} ({r.type})")
        return list(ModbusClientMixin.convert_to_registers(v, TYPES[r.type][0], word_order=self.word_order))

    def decode(self, name: str, words: Sequence[int]) -> int:
        r = self.reg(name)
        if len(words) != r.count:
            raise DriveFault(f"{self.name}: {name} needs {r.count} registers, got {len(words)}")
        value = ModbusClientMixin.convert_from_registers(
            list(words), TYPES[r.type][0], word_order=self.word_order
        )
        assert isinstance(value, int)  # integer data types only in TYPES
        return value

    def write_request(self, unit: int, name: str, value: int) -> ModbusPDU:
        """FC 06 for a one-register value, FC 16 for a 32-bit one."""
        r = self.reg(name)
        if r.access == "ro":
            raise DriveFault(f"{self.name}: {name} (0x{r.address:04X}) is read-only")
        words = self.encode(name, value)
        if len(words) == 1:
            return reg.WriteSingleRegisterRequest(address=r.address, registers=words, dev_id=unit)
        return reg.WriteMultipleRegistersRequest(address=r.address, registers=words, dev_id=unit)

    def write_block_request(self, unit: int, names: Sequence[str], values: Sequence[int]) -> ModbusPDU:
        """One FC 16 over registers that sit next to each other (e.g. both target velocities at once)."""
        regs = [self.reg(n) for n in names]
        words: list[int] = []
        for r, n, v in zip(regs, names, values):
            if r.access == "ro":
                raise DriveFault(f"{self.name}: {n} is read-only")
            words += self.encode(n, v)
        for a, b in itertools.pairwise(regs):
            if b.address != a.address + a.count:
                raise DriveFault(
                    f"{self.name}: {a.name} and {b.name} are not contiguous: cannot write them in one request"
                )
        return reg.WriteMultipleRegistersRequest(address=regs[0].address, registers=words, dev_id=unit)

    def read_request(self, unit: int, first: str, last: str | None = None) -> ModbusPDU:
        """FC 03 from register ``first`` to ``last`` (inclusive). Feedback registers are refused."""
        a = self.reg(first)
        b = self.reg(last) if last else a
        count = b.address + b.count - a.address
        if count <= 0 or count > 125:
            raise DriveFault(f"{self.name}: cannot read {first}…{last}: {count} registers")
        span = set(range(a.address, a.address + count))
        if span & self.feedback_addresses():
            raise DriveFault(
                f"{self.name}: refused to read {first}…{last or first}: it covers feedback registers (no encoders are read)"
            )
        return reg.ReadHoldingRegistersRequest(address=a.address, count=count, dev_id=unit)

    def contiguous(self, names: Sequence[str]) -> bool:
        regs = [self.reg(n) for n in names]
        return all(b.address == a.address + a.count for a, b in itertools.pairwise(regs))


def load_register_map(name_or_path: str | Path) -> RegisterMap:
    """Read a Modbus drive type (``protocol = "modbus"``): shipped name or TOML path."""
    path = resolve_config(name_or_path, "drives")
    return register_map_from_section(load_toml(path))


def register_map_from_section(root: Section) -> RegisterMap:
    name = root.string("name")
    protocol = root.string("protocol", choices=("canopen", "modbus"))
    if protocol != "modbus":
        raise root.error("protocol", f"a Modbus bank needs a modbus drive type, got {protocol!r}")
    root.string("description", "")
    base = root.integer("register_base")  # required: the base is always stated, never assumed
    if base not in (0, 1):
        raise root.error(
            "register_base", f"expected 0 (addresses are PDU addresses) or 1 (1-based numbers), got {base}"
        )
    order = root.string("word_order", "high_first", choices=("high_first", "low_first"))
    unit = root.integer("default_unit", 1, min_value=0, max_value=247)
    ser = root.section("serial")
    serial = {
        "baudrate": ser.integer("baudrate", 115200, min_value=300),
        "bytesize": ser.integer("bytesize", 8, min_value=5, max_value=8),
        "parity": ser.string("parity", "N", choices=("N", "E", "O")),
        "stopbits": ser.integer("stopbits", 1, min_value=1, max_value=2),
    }
    ser.finish()

    regs_sec = root.section("registers", required=True)
    registers: dict[str, Register] = {}
    for rname in list(regs_sec.data):
        r = regs_sec.section(rname)
        address = r.integer("address", min_value=base, max_value=0xFFFF + base)
        rtype = r.string("type", "u16", choices=tuple(TYPES))
        registers[rname] = Register(
            name=rname,
            address=address - base,
            type=rtype,
            access=r.string("access", "rw", choices=("rw", "ro", "wo")),
            unit=r.string("unit", ""),
            feedback=r.boolean("feedback", False),
            description=r.string("description", ""),
        )
        r.finish()
    regs_sec.finish()
    taken: dict[int, str] = {}
    for rg in registers.values():
        for a in range(rg.address, rg.address + rg.count):
            if a in taken:
                raise root.error("registers", f"{rg.name} and {taken[a]} overlap at address 0x{a:04X}")
            taken[a] = rg.name

    def need(sec: Section, key: str, value: str) -> str:
        if value not in registers:
            raise sec.error(key, f"no register named {value!r} in [registers]")
        return value

    cmd_sec = root.section("commands", required=True)
    commands = {k: cmd_sec.integer(k, min_value=0, max_value=0xFFFF) for k in list(cmd_sec.data)}
    cmd_sec.finish()
    for k in ("enable", "stop", "quick_stop"):
        if k not in commands:
            raise cmd_sec.error(k, "missing (required)")
    if "control" not in registers:
        raise root.error("registers", "a 'control' register is required (where commands are written)")

    motors = []
    for m in root.sections("motor"):
        motors.append(
            Motor(
                name=m.string("name"),
                target_velocity=need(m, "target_velocity", m.string("target_velocity")),
                fault=need(m, "fault", m.string("fault")),
            )
        )
        m.finish()
    if not motors:
        raise root.error("motor", "at least one [[motor]] is required")
    enable = []
    for e in root.sections("enable"):
        enable.append(
            (
                need(e, "register", e.string("register")),
                e.integer("value", min_value=-(2**31), max_value=2**32 - 1),
            )
        )
        e.finish()
    f_sec = root.section("faults")
    faults: dict[int, str] = {}
    for key in list(f_sec.data):
        try:
            bit = int(key, 0)
        except ValueError:
            raise f_sec.error(key, "fault keys are bit values like 0x0001") from None
        faults[bit] = f_sec.string(key)
    f_sec.finish()
    sc = root.section("scaling")
    tv_type = registers[motors[0].target_velocity].type
    scaling = AxisScaling.from_section(sc, raw_range=TYPES[tv_type][2])
    sc.finish()
    lim = root.section("limits")
    vmax = lim.number("max_velocity", 0.0, min_value=0.0) or None
    lim.finish()
    root.finish()
    return RegisterMap(
        name=name,
        register_base=base,
        word_order="big" if order == "high_first" else "little",
        registers=registers,
        commands=commands,
        motors=tuple(motors),
        enable_sequence=tuple(enable),
        faults=faults,
        scaling=scaling,
        max_velocity_si=vmax,
        default_unit=unit,
        serial=serial,
        source=root.source,
    )
