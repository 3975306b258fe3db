"""The simulated CiA 402 drive conforms to the standard over real CAN frames on python-can's virtual bus.

Every test talks to the drive through frames only (SDO, NMT, PDO, SYNC, heartbeat) on a virtual bus,
pumped by hand on a virtual clock, so each run is deterministic. The transition table and statusword
masks below are written out from CiA 402-2 independently of the project's own tables.
"""

from __future__ import annotations

import csv
import itertools
import struct
from collections.abc import Iterator
from pathlib import Path

import can
import canopen
import pytest
from canopen import objectdictionary as odmod

from jointfree.clock import VirtualClock
from jointfree.drivers.axis import AxisScaling
from jointfree.errors import ConfigError
from jointfree.sim_backends.cia402_drive import (
    EMCY_HEARTBEAT,
    SimulatedCia402Drive,
    decode_emcy,
    shipped_eds,
)
from jointfree.sim_backends.hil import SimBus

_channels = itertools.count()

# CiA 402-2 statusword (mask, value) per state.
STATE_BITS = {
    "NOT_READY": (0x4F, 0x00),
    "SOD": (0x4F, 0x40),
    "RTSO": (0x6F, 0x21),
    "SO": (0x6F, 0x23),
    "OE": (0x6F, 0x27),
    "QSA": (0x6F, 0x07),
    "FRA": (0x4F, 0x0F),
    "FAULT": (0x4F, 0x08),
}
STATE_NAMES = {
    "SOD": "SWITCH_ON_DISABLED",
    "RTSO": "READY_TO_SWITCH_ON",
    "SO": "SWITCHED_ON",
    "OE": "OPERATION_ENABLED",
    "QSA": "QUICK_STOP_ACTIVE",
    "FAULT": "FAULT",
    "FRA": "FAULT_REACTION_ACTIVE",
}
SHUTDOWN, SWITCH_ON, ENABLE, DISABLE_VOLTAGE, QUICK_STOP, FAULT_RESET = 0x06, 0x07, 0x0F, 0x00, 0x02, 0x80
# How to reach each start state from switch on disabled.
PATH = {
    "SOD": [],
    "RTSO": [SHUTDOWN],
    "SO": [SHUTDOWN, SWITCH_ON],
    "OE": [SHUTDOWN, SWITCH_ON, ENABLE],
    "QSA": [SHUTDOWN, SWITCH_ON, ENABLE, QUICK_STOP],
}
# (from, controlword, to) — CiA 402-2 figure 'state machine', transitions 2–12, 15, 16 and the
# commands that define no transition from a state.
TRANSITIONS = [
    ("SOD", SHUTDOWN, "RTSO"),  # 2
    ("SOD", SWITCH_ON, "SOD"),
    ("SOD", ENABLE, "SOD"),
    ("SOD", QUICK_STOP, "SOD"),
    ("SOD", DISABLE_VOLTAGE, "SOD"),
    ("RTSO", SWITCH_ON, "SO"),  # 3
    ("RTSO", ENABLE, "OE"),  # 3 + 4
    ("RTSO", DISABLE_VOLTAGE, "SOD"),  # 7
    ("RTSO", QUICK_STOP, "SOD"),  # 7
    ("RTSO", SHUTDOWN, "RTSO"),
    ("SO", ENABLE, "OE"),  # 4
    ("SO", SHUTDOWN, "RTSO"),  # 6
    ("SO", DISABLE_VOLTAGE, "SOD"),  # 10
    ("SO", QUICK_STOP, "SOD"),  # 10
    ("SO", SWITCH_ON, "SO"),
    ("OE", SWITCH_ON, "SO"),  # 5 (disable operation)
    ("OE", SHUTDOWN, "RTSO"),  # 8
    ("OE", DISABLE_VOLTAGE, "SOD"),  # 9
    ("OE", QUICK_STOP, "QSA"),  # 11
    ("OE", ENABLE, "OE"),
    ("QSA", DISABLE_VOLTAGE, "SOD"),  # 12
    ("QSA", ENABLE, "QSA"),  # 16 exists only for quick-stop option codes 5–8 (default 2)
    ("QSA", SHUTDOWN, "QSA"),
]


class Harness:
    """One simulated drive, a master-side raw bus, and a hand-pumped virtual clock."""

    def __init__(self, dictionary: str | Path = "jointfree_cia402_velocity.eds", node_id: int = 1) -> None:
        self.channel = f"cia402-test-{next(_channels)}"
        self.clock = VirtualClock()
        self.simbus = SimBus(self.clock, channel=self.channel)
        self.scaling = AxisScaling(gear_ratio=26.0, lead_m=0.005, unit="rpm")
        self.drive = SimulatedCia402Drive(node_id, dictionary, clock=self.clock, scaling=self.scaling)
        self.simbus.add(self.drive)
        self.master = can.Bus(interface="virtual", channel=self.channel)
        self.id = node_id
        self._backlog: list[can.Message] = []
        self.drive.boot()
        self.frames()  # boot-up message

    def close(self) -> None:
        self.master.shutdown()
        self.simbus.close()

    def send(self, can_id: int, data: bytes = b"", remote: bool = False) -> None:
        self.master.send(
            can.Message(arbitration_id=can_id, data=data, is_extended_id=False, is_remote_frame=remote)
        )
        self.simbus.pump()

    def frames(self) -> list[can.Message]:
        """Every frame the drive sent since the last call (SDO answers taken by the helpers excluded)."""
        out, self._backlog = self._backlog, []
        while (msg := self.master.recv(timeout=0)) is not None:
            out.append(msg)
        return out

    def _sdo_answer(self) -> bytes:
        frames = self.frames()
        resp = [m for m in frames if m.arbitration_id == 0x580 + self.id]
        self._backlog = [m for m in frames if m.arbitration_id != 0x580 + self.id]
        assert len(resp) == 1, f"expected one SDO answer, got {resp}"
        return bytes(resp[0].data)

    def step(self, n: int = 1, dt: float = 0.001) -> list[float]:
        """n drive steps of dt; returns the demanded joint velocity after each."""
        v = []
        for _ in range(n):
            self.simbus.pump()
            v.append(self.drive.step(dt))
            self.clock.advance(dt)
        return v

    def sdo_write(self, index: int, sub: int, value: int, size: int) -> int:
        """Expedited download; returns 0 or the abort code."""
        cmd = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
        payload = struct.pack("<BHB", cmd, index, sub) + (value & (2 ** (8 * size) - 1)).to_bytes(
            size, "little"
        )
        self.send(0x600 + self.id, payload.ljust(8, b"\x00"))
        data = self._sdo_answer()
        if data[0] == 0x80:
            return int(struct.unpack_from("<I", data, 4)[0])
        assert data[0] == 0x60 and struct.unpack_from("<HB", data, 1) == (index, sub)
        return 0

    def sdo_read(self, index: int, sub: int = 0) -> int:
        self.send(0x600 + self.id, struct.pack("<BHB", 0x40, index, sub).ljust(8, b"\x00"))
        data = self._sdo_answer()
        assert data[0] & 0xE0 == 0x40, f"SDO read of 0x{index:04X} aborted: {data.hex()}"
        size = 4 - ((data[0] >> 2) & 3)
        return int.from_bytes(data[4 : 4 + size], "little")

    def controlword(self, cw: int) -> None:
        assert self.sdo_write(0x6040, 0, cw, 2) == 0

    def statusword(self) -> int:
        return self.sdo_read(0x6041)

    def nmt(self, cmd: int) -> None:
        self.send(0x000, bytes([cmd, self.id]))


@pytest.fixture
def h() -> Iterator[Harness]:
    harness = Harness()
    yield harness
    harness.close()


def _state_of(sw: int) -> str | None:
    for name, (mask, value) in STATE_BITS.items():
        if sw & mask == value:
            return name
    return None


def test_boots_to_switch_on_disabled_with_bootup_and_pre_operational(h: Harness) -> None:
    fresh = Harness(node_id=5)
    try:
        assert fresh.drive.nmt_state == 0x7F
        assert _state_of(fresh.statusword()) == "SOD"
        fresh.nmt(0x81)  # reset node: a boot-up message again
        boot = [m for m in fresh.frames() if m.arbitration_id == 0x705]
        assert [bytes(m.data) for m in boot] == [b"\x00"]
    finally:
        fresh.close()


@pytest.mark.parametrize(
    ("start", "cw", "end"), TRANSITIONS, ids=[f"{a}-0x{c:02X}-{b}" for a, c, b in TRANSITIONS]
)
def test_power_state_machine_transition(h: Harness, start: str, cw: int, end: str) -> None:
    for c in PATH[start]:
        h.controlword(c)
    assert _state_of(h.statusword()) == start
    h.controlword(cw)
    sw = h.statusword()
    assert _state_of(sw) == end, f"0x{sw:04X}"
    assert h.drive.state.name == STATE_NAMES[end]


def test_fault_reaction_fault_and_reset_on_rising_edge_only(h: Harness) -> None:
    for c in PATH["OE"]:
        h.controlword(c)
    h.drive.inject_fault(0x2310)  # continuous over-current
    emcy = [decode_emcy(bytes(m.data)) for m in h.frames() if m.arbitration_id == 0x81]
    assert emcy and emcy[0][0] == 0x2310 and emcy[0][1] & 0x03 == 0x03  # generic + current bits
    assert _state_of(h.statusword()) in ("FRA", "FAULT")
    h.step(200)
    assert _state_of(h.statusword()) == "FAULT"
    assert h.sdo_read(0x603F) == 0x2310
    h.controlword(ENABLE)  # no effect in FAULT
    assert _state_of(h.statusword()) == "FAULT"
    h.controlword(FAULT_RESET)
    assert _state_of(h.statusword()) == "SOD"  # 15
    assert [decode_emcy(bytes(m.data))[0] for m in h.frames() if m.arbitration_id == 0x81] == [0x0000]
    assert h.sdo_read(0x603F) == 0 and h.sdo_read(0x1001) == 0


def test_fault_reset_needs_a_rising_edge_and_a_cleared_cause(h: Harness) -> None:
    h.controlword(FAULT_RESET)  # bit 7 already high when the fault arrives
    h.drive.inject_fault(0x4310, persistent=True)
    h.step(5)
    h.controlword(FAULT_RESET)  # no rising edge
    assert _state_of(h.statusword()) == "FAULT"
    h.controlword(0x00)
    h.controlword(FAULT_RESET)  # rising edge, but the over-temperature persists
    assert _state_of(h.statusword()) == "FAULT"
    h.drive.clear_fault()
    h.controlword(0x00)
    h.controlword(FAULT_RESET)
    assert _state_of(h.statusword()) == "SOD"


def _enable_pv(h: Harness, target_rpm: int, accel_rpm_s: int = 10_000_000) -> None:
    assert h.sdo_write(0x6083, 0, accel_rpm_s, 4) == 0
    assert h.sdo_write(0x6060, 0, 3, 1) == 0
    assert h.sdo_write(0x60FF, 0, target_rpm, 4) == 0
    for c in PATH["OE"]:
        h.controlword(c)


def test_profile_velocity_ramps_and_scales_to_joint_si(h: Harness) -> None:
    _enable_pv(h, 3120, accel_rpm_s=100_000)  # 3120 rpm at the motor, 26:1, 5 mm lead → 0.01 m/s at the leg
    v = h.step(40)
    assert v[0] == pytest.approx(100_000 * 0.001 / 3120 * 0.01)  # one ramp step
    assert v[-1] == pytest.approx(0.01)
    assert v.index(v[-1]) == 31  # 3120 / 100 rpm per step → 32 steps
    sw = h.statusword()
    assert sw & 0x0400 and sw & 0x0010  # target reached, voltage enabled
    assert not sw & 0x1000  # pv bit 12: speed is not zero
    assert h.sdo_read(0x6061) == 3


def test_halt_bit_decelerates_and_stays_enabled(h: Harness) -> None:
    _enable_pv(h, 3120)
    h.step(100)
    assert h.sdo_write(0x6084, 0, 312_000, 4) == 0  # decelerate 312 rpm per ms
    h.controlword(ENABLE | 0x0100)
    v = h.step(12)
    assert v[0] == pytest.approx(0.009) and v[9] == 0.0
    sw = h.statusword()
    assert _state_of(sw) == "OE" and sw & 0x0400 and sw & 0x1000  # target (0) reached, speed zero
    h.controlword(ENABLE)  # halt released: runs again
    assert h.step(300)[-1] == pytest.approx(0.01)


def test_quick_stop_ramps_then_switch_on_disabled(h: Harness) -> None:
    assert h.sdo_write(0x6085, 0, 624_000, 4) == 0  # quick stop deceleration, rpm/s
    _enable_pv(h, 3120)
    h.step(100)
    h.controlword(QUICK_STOP)
    assert _state_of(h.statusword()) == "QSA"
    assert not h.statusword() & 0x20  # bit 5 (quick stop) low
    v = h.step(6)
    assert v[0] == pytest.approx(0.008) and v[4] == 0.0
    assert _state_of(h.statusword()) == "SOD"  # 12 at the end of the ramp (option code 2)


def test_quick_stop_option_6_stays_and_transition_16(h: Harness) -> None:
    assert h.sdo_write(0x605A, 0, 6, 2) == 0
    _enable_pv(h, 3120)
    h.controlword(QUICK_STOP)
    h.step(100)
    assert _state_of(h.statusword()) == "QSA"
    h.controlword(ENABLE)
    assert _state_of(h.statusword()) == "OE"  # 16


def test_unsupported_mode_is_refused_by_sdo_abort(h: Harness) -> None:
    assert h.sdo_write(0x6060, 0, 1, 1) == 0x06090030  # profile position: not in 0x6502 = 0x104
    assert h.sdo_write(0x6060, 0, 9, 1) == 0
    assert h.sdo_read(0x6061) == 9


def test_statusword_bits_warning_internal_limit_remote(h: Harness) -> None:
    sw = h.statusword()
    assert sw & 0x0200 and not sw & 0x0880
    h.drive.warning = True
    h.drive.at_hard_stop = True
    sw = h.statusword()
    assert sw & 0x0080 and sw & 0x0800
    assert _state_of(sw) == "SOD"


def _configure_pdos(
    h: Harness, rpdo_type: int = 1, tpdo_type: int = 1, tpdo_map: tuple[int, ...] = (0x60410010,)
) -> None:
    """The CiA 301 procedure: invalid → sub 0 = 0 → entries → sub 0 = n → valid."""
    n = h.id
    assert h.sdo_write(0x1400, 1, 0x80000200 + n, 4) == 0
    assert h.sdo_write(0x1400, 2, rpdo_type, 1) == 0
    assert h.sdo_write(0x1600, 0, 0, 1) == 0
    assert h.sdo_write(0x1600, 1, 0x60400010, 4) == 0
    assert h.sdo_write(0x1600, 2, 0x60FF0020, 4) == 0
    assert h.sdo_write(0x1600, 0, 2, 1) == 0
    assert h.sdo_write(0x1400, 1, 0x200 + n, 4) == 0
    assert h.sdo_write(0x1800, 1, 0x80000180 + n, 4) == 0
    assert h.sdo_write(0x1800, 2, tpdo_type, 1) == 0
    assert h.sdo_write(0x1A00, 0, 0, 1) == 0
    for i, entry in enumerate(tpdo_map, start=1):
        assert h.sdo_write(0x1A00, i, entry, 4) == 0
    assert h.sdo_write(0x1A00, 0, len(tpdo_map), 1) == 0
    assert h.sdo_write(0x1800, 1, 0x180 + n, 4) == 0
    assert h.sdo_write(0x6060, 0, 9, 1) == 0  # csv: no ramp, so timing is visible
    h.nmt(0x01)


def _rpdo(h: Harness, cw: int, rpm: int) -> None:
    h.send(0x200 + h.id, struct.pack("<Hi", cw, rpm))


def test_mapping_changes_follow_cia301_or_abort(h: Harness) -> None:
    assert h.sdo_write(0x1600, 1, 0x60FF0020, 4) == 0x06040043  # PDO still valid
    assert h.sdo_write(0x1400, 1, 0x80000201, 4) == 0
    assert h.sdo_write(0x1600, 1, 0x60FF0020, 4) == 0x06040043  # sub 0 not zeroed first
    assert h.sdo_write(0x1600, 0, 0, 1) == 0
    assert h.sdo_write(0x1600, 1, 0x60FF0010, 4) == 0  # wrong length: refused when enabled
    assert h.sdo_write(0x1600, 0, 1, 1) == 0x06040041
    assert h.sdo_write(0x1600, 1, 0x10000020, 4) == 0  # device type: not mappable
    assert h.sdo_write(0x1600, 0, 1, 1) == 0x06040041


def test_rpdo_applied_on_sync_and_tpdo_sent_on_each_sync(h: Harness) -> None:
    _configure_pdos(h)
    for c in (SHUTDOWN, SWITCH_ON, ENABLE):
        _rpdo(h, c, 0)
        h.send(0x80)
    tpdos = [m for m in h.frames() if m.arbitration_id == 0x181]
    # One TPDO per SYNC, each already showing the state the controlword of that SYNC produced.
    assert [_state_of(struct.unpack("<H", bytes(m.data))[0]) for m in tpdos] == ["RTSO", "SO", "OE"]
    _rpdo(h, ENABLE, 3120)
    v = h.step(5)
    assert v == [0.0] * 5  # received, but not applied before the SYNC
    h.send(0x80)
    assert h.step(1) == [pytest.approx(0.01)]
    assert len([m for m in h.frames() if m.arbitration_id == 0x181]) == 1
    assert h.drive.sync_count == 4


def test_tpdo_every_second_sync_and_async_rpdo_applies_at_once(h: Harness) -> None:
    _configure_pdos(h, rpdo_type=255, tpdo_type=2)
    for c in (SHUTDOWN, SWITCH_ON, ENABLE):
        _rpdo(h, c, 0)
    assert h.drive.state.name == "OPERATION_ENABLED"  # applied without SYNC
    _rpdo(h, ENABLE, -3120)
    assert h.step(1) == [pytest.approx(-0.01)]
    h.frames()
    for _ in range(6):
        h.send(0x80)
    assert len([m for m in h.frames() if m.arbitration_id == 0x181]) == 3


def test_short_rpdo_is_not_processed_and_emcy_8210(h: Harness) -> None:
    _configure_pdos(h)
    h.frames()
    h.send(0x201, b"\x0f\x00")
    emcy = [decode_emcy(bytes(m.data))[0] for m in h.frames() if m.arbitration_id == 0x81]
    assert emcy == [0x8210]


def test_heartbeat_producer_on_the_virtual_clock(h: Harness) -> None:
    assert h.sdo_write(0x1017, 0, 50, 2) == 0
    h.step(1001)  # drive steps at t = 0, 1, …, 1000 ms
    hb = [m for m in h.frames() if m.arbitration_id == 0x701]
    assert len(hb) == 20  # at 50, 100, …, 1000 ms of virtual time
    assert {bytes(m.data) for m in hb} == {b"\x7f"}  # pre-operational


def test_master_heartbeat_loss_quick_stops_within_the_consumer_time(h: Harness) -> None:
    assert h.sdo_write(0x1016, 1, (127 << 16) | 200, 4) == 0
    _configure_pdos(h)
    for c in (SHUTDOWN, SWITCH_ON, ENABLE):
        _rpdo(h, c, 3120)
        h.send(0x80)
    last_hb = 0.0
    for k in range(10):  # master heartbeats every 100 ms for 1 s: the drive keeps running
        h.send(0x77F, b"\x05")
        last_hb = h.clock.now()
        h.step(100)
        assert h.drive.state.name == "OPERATION_ENABLED", k
    h.frames()
    stopped_at = None
    for _ in range(400):  # the master falls silent
        v = h.step(1)[0]
        if v == 0.0 and stopped_at is None:
            stopped_at = h.clock.now()
    assert stopped_at is not None
    assert h.drive.state.name in ("QUICK_STOP_ACTIVE", "SWITCH_ON_DISABLED")
    # Detected right after 200 ms of silence; with the shipped quick stop ramp (50000 rpm/s) 3120 rpm
    # takes 63 ms more to reach zero.
    detected = [t for t, code, _ in h.drive.emcy_sent if code == EMCY_HEARTBEAT]
    assert len(detected) == 1
    assert 0.200 < detected[0] - last_hb <= 0.202
    assert stopped_at - detected[0] <= 3120 / 50_000 + 0.002
    assert any(
        decode_emcy(bytes(m.data))[0] == EMCY_HEARTBEAT for m in h.frames() if m.arbitration_id == 0x81
    )


def test_leaving_operational_while_enabled_quick_stops(h: Harness) -> None:
    _configure_pdos(h)
    for c in (SHUTDOWN, SWITCH_ON, ENABLE):
        _rpdo(h, c, 3120)
        h.send(0x80)
    h.nmt(0x80)  # enter pre-operational
    assert h.drive.state.name == "QUICK_STOP_ACTIVE"


def test_stopped_node_answers_no_sdo(h: Harness) -> None:
    h.nmt(0x02)
    h.send(0x601, struct.pack("<BHB", 0x40, 0x1000, 0).ljust(8, b"\x00"))
    assert [m for m in h.frames() if m.arbitration_id == 0x581] == []
    h.nmt(0x80)
    assert h.sdo_read(0x1000) == 0x00020192


def test_forbidden_reads_are_counted_sdo_tpdo_rtr(h: Harness) -> None:
    assert h.drive.forbidden_reads == []
    h.sdo_read(0x6041)
    h.sdo_read(0x6061)
    assert h.drive.forbidden_reads == []  # statusword and mode are allowed
    h.sdo_read(0x606C)
    h.sdo_read(0x6064)
    assert [(r.kind, r.index) for r in h.drive.forbidden_reads] == [("sdo", 0x606C), ("sdo", 0x6064)]
    _configure_pdos(h, tpdo_map=(0x60410010, 0x60640020))
    h.send(0x80)
    h.send(0x181, remote=True)
    kinds = [(r.kind, r.index) for r in h.drive.forbidden_reads[2:]]
    assert kinds == [("tpdo", 0x6064), ("rtr", 0x6064), ("tpdo", 0x6064)]


def test_velocity_and_position_actual_exist_and_follow_the_plant(h: Harness) -> None:
    h.drive.set_actual(0.1, 0.01)  # the world reports the motor-side joint at 0.1 m moving 0.01 m/s
    assert h.sdo_read(0x606C) == 3120
    assert h.sdo_read(0x6064) == round(0.1 / 0.005 * 26 * 4096)


def test_canopen_master_configures_the_drive_through_the_real_sdo_client(h: Harness) -> None:
    h.simbus.start()  # the SDO client blocks: the pump thread answers
    net = canopen.Network(h.master)
    net.NOTIFIER_CYCLE = 0.05  # quick disconnect
    h.master = can.Bus(interface="virtual", channel=h.channel)  # the harness keeps its own raw bus
    try:
        net.connect()
        node = net.add_node(1, str(shipped_eds()))
        assert node.sdo[0x1000].raw == 0x00020192
        node.tpdo.read(from_od=True)
        node.tpdo[1].clear()
        node.tpdo[1].add_variable(0x6041)
        node.tpdo[1].trans_type = 1
        node.tpdo[1].enabled = True
        node.tpdo[1].cob_id = 0x181
        node.tpdo[1].save()  # canopen's own CiA 301 sequence
        assert h.drive.value(0x1A00, 0) == 1 and h.drive.value(0x1A00, 1) == 0x60410010
    finally:
        net.disconnect()
    # The drive caches decoded values and drops only the written one on each write: after this whole
    # SDO sequence every cached value must still be what a fresh decode of the dictionary gives.
    d = h.drive
    keys = [
        (index, sub)
        for index in d.od
        for sub in ([0] if isinstance(d.od[index], odmod.ODVariable) else list(d.od[index].subindices))
    ]
    cached = {k: d.value(*k) for k in keys}
    d._value_cache.clear()
    assert cached == {k: d.value(*k) for k in keys}


# -- real vendor dictionaries -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "name", ["maxon_epos4_50_15.dcf", "nanotec_c5e_2_09.eds", "ros2_canopen_cia402_slave.eds"]
)
def test_real_vendor_dictionaries_run_profile_velocity(real_data_dir: Path, name: str) -> None:
    hh = Harness(real_data_dir / "eds" / name, node_id=3)
    try:
        assert h_sdo_ok(hh, 0x6060, 3, 1)
        assert h_sdo_ok(hh, 0x60FF, 3120, 4)
        for c in PATH["OE"]:
            hh.controlword(c)
        assert _state_of(hh.statusword()) == "OE"
        accel = hh.drive.value(0x6083, 0, 0) or 0  # the vendor's default profile acceleration
        ramp_steps = int(3120 / accel * 1000) if accel else 0
        v = hh.step(ramp_steps + 10)
        assert v[-1] == pytest.approx(0.01)  # 3120 rpm at the motor = 10 mm/s at the leg
        if accel:
            assert v[ramp_steps // 2] == pytest.approx(
                0.01 * (ramp_steps // 2 + 1) / (3120 / accel * 1000), rel=1e-6
            )
        assert hh.drive.forbidden_reads == []
    finally:
        hh.close()


def h_sdo_ok(hh: Harness, index: int, value: int, size: int) -> bool:
    return hh.sdo_write(index, 0, value, size) == 0


def test_dictionary_without_target_velocity_is_refused_naming_node_and_object(real_data_dir: Path) -> None:
    with pytest.raises(ConfigError, match=r"node 4: the dictionary has no 0x60FF target velocity") as exc:
        SimulatedCia402Drive(4, real_data_dir / "eds" / "prbt_0_1.dcf", clock=VirtualClock())
    assert "prbt_0_1.dcf" in str(exc.value)


def test_epos4_dcf_reproduces_the_real_enable_trace(real_data_dir: Path) -> None:
    """Replay machinekit issue 589: controlwords 6, 7, F by RPDO 0x202 and statuswords by TPDO 0x182."""
    trace = real_data_dir / "can_traces" / "machinekit_issue589_maxon_epos_enable.csv"
    rows = [r for r in csv.DictReader(line for line in trace.open() if not line.startswith("#"))]
    hh = Harness(real_data_dir / "eds" / "maxon_epos4_50_15.dcf", node_id=2)
    try:
        # The poster's EPOS mapped the controlword alone in RPDO1 and the statusword alone in TPDO1 (on change).
        for index, sub, value, size in [
            (0x1400, 1, 0x80000202, 4),
            (0x1400, 2, 255, 1),
            (0x1600, 0, 0, 1),
            (0x1600, 1, 0x60400010, 4),
            (0x1600, 0, 1, 1),
            (0x1400, 1, 0x202, 4),
            (0x1800, 1, 0x80000182, 4),
            (0x1800, 2, 255, 1),
            (0x1A00, 0, 0, 1),
            (0x1A00, 1, 0x60410010, 4),
            (0x1A00, 0, 1, 1),
            (0x1800, 1, 0x182, 4),
        ]:
            assert hh.sdo_write(index, sub, value, size) == 0, hex(index)
        hh.nmt(0x01)
        hh.step(1)
        first = [m for m in hh.frames() if m.arbitration_id == 0x182]
        mine = [struct.unpack("<H", bytes(first[-1].data))[0]]
        for row in rows:
            data = bytes.fromhex(row["data_hex"])
            if int(row["can_id"], 16) == 0x202:
                hh.send(0x202, data)
                hh.step(1)
                mine += [
                    struct.unpack("<H", bytes(m.data))[0] for m in hh.frames() if m.arbitration_id == 0x182
                ]
        real = [
            int.from_bytes(bytes.fromhex(r["data_hex"]), "little") for r in rows if r["can_id"] == "0x182"
        ]
        assert [_state_of(s) for s in mine] == [_state_of(s) for s in real] == ["SOD", "RTSO", "SO", "OE"]
        # Same bits except bit 8 (manufacturer specific: "offset current measured" on the EPOS).
        assert [s & ~0x0100 for s in real] == mine
        # The trace's SDO read of the statusword gives the same word.
        assert hh.statusword() == real[-1] & ~0x0100
    finally:
        hh.close()


def test_real_statusword_observations_decode(real_data_dir: Path) -> None:
    path = real_data_dir / "can_traces" / "real_cia402_statusword_observations.csv"
    rows = [
        r
        for r in csv.DictReader(line for line in path.open() if not line.startswith("#"))
        if r["object"] == "0x6041"
    ]
    assert len(rows) >= 8
    # The poster's words → state (first match wins; 0x12B7 "warning" is an enabled Elmo with bit 7 set).
    words = {
        "switch on disabled": "SOD",
        "ready to switch on": "RTSO",
        "switched on": "SO",
        "operation enabled": "OE",
        "fault": "FAULT",
        "enabled": "OE",
        "warning": "OE",
    }
    for r in rows:
        sw = int(r["value_hex"], 16)
        said = r["poster_decoding"].lower()
        expected = next(v for k, v in words.items() if k in said)
        assert _state_of(sw) == expected, (r["value_hex"], said)
        if "warning" in said:
            assert sw & 0x0080


def test_reset_communication_restores_pdo_defaults_and_keeps_the_drive_state(h: Harness) -> None:
    h.drive.inject_fault(0x3210)
    h.step(2)
    assert h.sdo_write(0x1400, 1, 0x80000201, 4) == 0
    h.nmt(0x82)
    assert [bytes(m.data) for m in h.frames() if m.arbitration_id == 0x701] == [b"\x00"]  # boot-up
    assert h.sdo_read(0x1400, 1) == 0x201  # the dictionary's default again
    assert _state_of(h.statusword()) == "FAULT"  # the application was not reset
    h.nmt(0x81)  # reset node: the application restarts
    assert _state_of(h.statusword()) == "SOD"
