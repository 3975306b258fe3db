"""The CANopen CiA 402 bank configures, enables, commands and stops real vendor dictionaries on the
virtual bus, refuses what it must, and reports health — against a LocalNode drive built from the same
EDS/DCF (a real SDO server, real PDO/SYNC/NMT/EMCY traffic, no mocks)."""

from __future__ import annotations

import itertools
import struct
import threading
import time
from pathlib import Path

import can
import canopen
import numpy as np
import pytest

from jointfree.clock import VirtualClock
from jointfree.drivers import cia402
from jointfree.drivers.axis import AxisScaling
from jointfree.drivers.canopen_bank import CanAxis, CanopenBank, Cia402DriveType
from jointfree.drivers.cia402 import State
from jointfree.errors import BusTimeout, ConfigError, DriveFault

REAL_EDS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real" / "eds"
_channels = itertools.count()


def _eds(name: str) -> Path:
    p = REAL_EDS / name
    if not p.is_file():
        pytest.skip(f"real vendor dictionary {p} not found")
    return p


class FakeDrive:
    """A CiA 402 velocity drive: canopen LocalNode (SDO server, heartbeat) + state machine on SYNC."""

    def __init__(self, channel: str, node_id: int, eds: Path, sdo_delay_s: float = 0.0) -> None:
        self.network = canopen.Network()
        self.network.NOTIFIER_CYCLE = 0.1
        self.network.connect(interface="virtual", channel=channel)
        self.node = self.network.create_node(node_id, str(eds))
        self.node_id = node_id
        self.state = State.SWITCH_ON_DISABLED
        self.prev_cw = 0
        self.pending: tuple[int, int] | None = None
        self.velocity_raw = 0
        self.velocities: list[int] = []
        self.reads: list[tuple[int, int]] = []
        self.writes: list[tuple[int, int, bytes]] = []
        self.pdo_sent: list[int] = []
        self.sdo_delay_s = sdo_delay_s
        self.abort_writes: set[int] = set()
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        self.network.subscribe(0x200 + node_id, self._on_rpdo)
        self.network.subscribe(0x80, self._on_sync)

    def _on_read(self, index: int, subindex: int, od: object) -> int | None:
        self.reads.append((index, subindex))
        if self.sdo_delay_s:
            time.sleep(self.sdo_delay_s)
        if index == cia402.STATUSWORD:
            return self.state.statusword
        return None

    def _on_write(self, index: int, subindex: int, od: object, data: bytes) -> None:
        self.writes.append((index, subindex, bytes(data)))
        if index in self.abort_writes:
            raise canopen.SdoAbortedError(0x06090030)  # value range of parameter exceeded
        if self.sdo_delay_s:
            time.sleep(self.sdo_delay_s)

    def stored(self, index: int, sub: int) -> int:
        obj = self.node.sdo[index]
        return int(obj.raw if isinstance(obj, canopen.sdo.SdoVariable) else obj[sub].raw)

    def _on_rpdo(self, can_id: int, data: bytearray, ts: float) -> None:
        cw, v = struct.unpack_from("<Hi", bytes(data))
        self.pending = (cw, v)

    def _on_sync(self, can_id: int, data: bytearray, ts: float) -> None:
        if self.node.nmt.state != "OPERATIONAL":
            return
        if self.pending is not None:
            cw, v = self.pending
            self.pending = None
            self.state = cia402.apply_controlword(self.state, cw, self.prev_cw)
            self.prev_cw = cw
            self.velocity_raw = v if self.state is State.OPERATION_ENABLED else 0
            self.velocities.append(self.velocity_raw)
        for num in range(1, 5):
            com = 0x1800 + num - 1
            if com not in self.node.object_dictionary:
                continue
            cob = self.stored(com, 1)
            if cob & (1 << 31):
                continue
            payload = b""
            for sub in range(1, self.stored(0x1A00 + num - 1, 0) + 1):
                entry = self.stored(0x1A00 + num - 1, sub)
                index, bits = entry >> 16, entry & 0xFF
                self.pdo_sent.append(index)
                value = self.state.statusword if index == cia402.STATUSWORD else 0
                payload += value.to_bytes(bits // 8, "little")
            self.network.send_message(cob & 0x7FF, payload)

    def fault(self, code: int = 0x2310) -> None:
        self.state = State.FAULT
        self.node.emcy.send(code, 0x01, b"\x00\x00\x00\x00\x00")

    def close(self) -> None:
        self.network.disconnect()


def _drive_type(eds: Path, **kw: object) -> Cia402DriveType:
    return Cia402DriveType(
        name=eds.stem,
        eds=eds,
        scaling=AxisScaling(sign=1, gear_ratio=10.0, lead_m=0.005, unit="rpm"),
        **kw,
    )


@pytest.fixture
def rig(request: pytest.FixtureRequest):  # type: ignore[no-untyped-def]
    """(bank, drives, clock) for node ids 1..n on a fresh virtual channel, with the named EDS."""
    made: list[object] = []

    def build(eds_name: str, n: int = 2, sdo_delay_s: float = 0.0, **bank_kw: object):  # type: ignore[no-untyped-def]
        channel = f"jf_canopen_bank_{next(_channels)}"
        eds = _eds(eds_name)
        drives = [FakeDrive(channel, i + 1, eds, sdo_delay_s) for i in range(n)]
        made.extend(drives)
        clock = VirtualClock()
        dt = _drive_type(eds)
        axes = [CanAxis(node_id=i + 1, drive=dt, scaling=dt.scaling) for i in range(n)]
        bank = CanopenBank(axes, clock, interface="virtual", channel=channel, **bank_kw)
        made.append(bank)
        return bank, drives, clock

    yield build
    for obj in reversed(made):
        obj.close()  # type: ignore[attr-defined]


def test_enable_velocity_halt_disable_on_ros2_cia402_slave(rig) -> None:  # type: ignore[no-untyped-def]
    bank, drives, _ = rig("ros2_canopen_cia402_slave.eds", n=2)
    bank.enable()
    assert all(d.state is State.OPERATION_ENABLED for d in drives)
    assert bank.health().all_enabled
    # 0.001 m/s at the joint: 0.2 rev/s of a 5 mm screw × gear 10 = 2 rev/s = 120 rpm at the motor.
    bank.set_velocities(np.array([0.001, -0.0005]))
    time.sleep(0.05)
    assert drives[0].velocity_raw == 120 and drives[1].velocity_raw == -60
    # RPDO1 was mapped to controlword + target velocity, transmission type 1 (synchronous).
    assert drives[0].stored(0x1600, 0) == 2
    assert drives[0].stored(0x1600, 1) >> 16 == 0x6040 and drives[0].stored(0x1600, 2) >> 16 == 0x60FF
    assert drives[0].stored(0x1400, 2) == 1 and drives[0].stored(0x1800, 2) == 1
    assert drives[0].stored(0x6060, 0) == cia402.MODE_PROFILE_VELOCITY
    # The drive consumes the master's heartbeat (node 127) with the configured timeout.
    assert drives[0].stored(0x1016, 1) == (127 << 16) | 300
    bank.halt()
    time.sleep(0.05)
    assert drives[0].velocity_raw == 0 and drives[0].state is State.OPERATION_ENABLED
    bank.disable()
    assert all(d.state is State.SWITCH_ON_DISABLED for d in drives)
    with pytest.raises(DriveFault, match="not enabled"):
        bank.set_velocities(np.zeros(2))


def test_maxon_dcf_position_and_velocity_tpdos_are_switched_off(rig) -> None:  # type: ignore[no-untyped-def]
    bank, drives, _ = rig("maxon_epos4_50_15.dcf", n=1)
    bank.enable()
    bank.set_velocities(np.array([0.002]))
    time.sleep(0.05)
    d = drives[0]
    for com in (0x1801, 0x1802, 0x1803):
        assert d.stored(com, 1) & (1 << 31), f"TPDO 0x{com:04X} still valid"
    assert set(d.pdo_sent) == {cia402.STATUSWORD}
    assert not set(d.reads) & {(i, 0) for i in cia402.FORBIDDEN_READS}
    bank.disable()


def test_drive_without_target_velocity_is_refused_naming_node_and_object() -> None:
    eds = _eds("prbt_0_1.dcf")
    dt = _drive_type(eds)
    with pytest.raises(ConfigError, match=r"node 4.*0x60FF"):
        CanopenBank(
            [CanAxis(node_id=4, drive=dt, scaling=dt.scaling)],
            VirtualClock(),
            interface="virtual",
            channel="jf_prbt",
        )


def test_sdo_round_trips_of_real_drives_are_tolerated(rig) -> None:  # type: ignore[no-untyped-def]
    # 6.4 ms is the slowest SDO answer in the real traces; 7 ms per request and per answer here.
    bank, drives, _ = rig("ros2_canopen_cia402_slave.eds", n=1, sdo_delay_s=0.007)
    bank.enable()
    assert drives[0].state is State.OPERATION_ENABLED
    bank.disable()


def test_silent_node_is_a_bus_timeout_naming_it() -> None:
    eds = _eds("ros2_canopen_cia402_slave.eds")
    dt = _drive_type(eds)
    bank = CanopenBank(
        [CanAxis(node_id=9, drive=dt, scaling=dt.scaling)],
        VirtualClock(),
        interface="virtual",
        channel="jf_silent",
        sdo_timeout_s=0.02,
    )
    try:
        with pytest.raises(BusTimeout, match="node 9"):
            bank.enable()
    finally:
        bank.close()


def test_emcy_and_fault_reach_health_and_stop_commands(rig) -> None:  # type: ignore[no-untyped-def]
    bank, drives, clock = rig("ros2_canopen_cia402_slave.eds", n=2)
    bank.enable()
    clock.advance(0.25)
    drives[1].fault(0x2310)
    bank.set_velocities(np.zeros(2))  # the SYNC brings the fault statusword back
    time.sleep(0.05)
    h = bank.health()
    assert h.any_fault
    ax = h.axes[1]
    assert ax.state == "FAULT" and ax.last_emcy is not None and ax.last_emcy.code == 0x2310
    assert ax.last_emcy.timestamp_s == pytest.approx(0.25)
    with pytest.raises(DriveFault, match="node 2 is in FAULT"):
        bank.set_velocities(np.full(2, 0.001))
    bank.quick_stop()
    time.sleep(0.05)
    assert drives[0].state is State.QUICK_STOP_ACTIVE
    # A quick stop latches: no velocity is sent until a deliberate enable.
    with pytest.raises(DriveFault):
        bank.set_velocities(np.zeros(2))
    with pytest.raises(DriveFault, match=r"refusing to enable.*node 2"):
        bank.enable()
    bank.enable(reset_faults=True)
    assert all(d.state is State.OPERATION_ENABLED for d in drives)
    bank.disable()


def test_non_finite_or_wrong_length_commands_send_nothing(rig) -> None:  # type: ignore[no-untyped-def]
    bank, drives, _ = rig("ros2_canopen_cia402_slave.eds", n=2)
    bank.enable()
    n_before = len(drives[0].velocities)
    for bad in ([np.nan, 0.0], [0.0, np.inf], [0.0], [1e9, 0.0]):
        with pytest.raises(DriveFault):
            bank.set_velocities(np.array(bad))
    time.sleep(0.05)
    assert len(drives[0].velocities) == n_before
    bank.disable()


def test_master_heartbeat_runs_on_the_given_clock_and_heartbeat_age_too(rig) -> None:  # type: ignore[no-untyped-def]
    bank, drives, clock = rig("ros2_canopen_cia402_slave.eds", n=1)
    seen: list[float] = []
    lock = threading.Lock()

    def on_master_hb(can_id: int, data: bytearray, ts: float) -> None:
        with lock:
            seen.append(clock.now())

    drives[0].network.subscribe(0x700 + 127, on_master_hb)
    bank.enable()
    time.sleep(0.05)
    with lock:
        n0 = len(seen)
    for _ in range(10):  # 10 cycles at 10 ms of virtual time: one heartbeat per 100 ms
        clock.advance(0.01)
        bank.set_velocities(np.zeros(1))
    clock.advance(0.2)
    bank.halt()
    time.sleep(0.05)
    with lock:
        assert 1 <= len(seen) - n0 <= 3
    # The drive produces its heartbeat on wall time (python-can's periodic task): its age is measured
    # on the bank's clock, so it is whatever virtual time passed since the last one arrived.
    age = bank.health().axes[0].heartbeat_age_s
    assert age is not None and 0.0 <= age <= 0.31
    bank.disable()


def test_can_bus_errors_are_jointfree_errors() -> None:
    eds = _eds("ros2_canopen_cia402_slave.eds")
    dt = _drive_type(eds)
    from jointfree.errors import BusError

    with pytest.raises(BusError):
        CanopenBank(
            [CanAxis(node_id=1, drive=dt, scaling=dt.scaling)],
            VirtualClock(),
            interface="no_such_interface",
            channel="x",
        )


def test_virtual_bus_kwargs_or_given_bus() -> None:
    eds = _eds("ros2_canopen_cia402_slave.eds")
    dt = _drive_type(eds)
    channel = "jf_given_bus"
    drive = FakeDrive(channel, 1, eds)
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        bank = CanopenBank([CanAxis(node_id=1, drive=dt, scaling=dt.scaling)], VirtualClock(), bus=bus)
        bank.enable()
        assert drive.state is State.OPERATION_ENABLED
        bank.disable()
        bank.close()
        bus.send(
            can.Message(arbitration_id=0x123, data=b"", is_extended_id=False)
        )  # still open: ours to close
    finally:
        bus.shutdown()
        drive.close()


def test_sdo_abort_is_a_drive_fault_naming_node_and_object(rig) -> None:  # type: ignore[no-untyped-def]
    bank, drives, _ = rig("ros2_canopen_cia402_slave.eds", n=1)
    drives[0].abort_writes.add(0x6060)
    with pytest.raises(DriveFault, match=r"node 1: SDO write of 0x6060:0 .* aborted: Code 0x06090030"):
        bank.enable()
    assert drives[0].state is State.SWITCH_ON_DISABLED  # refused before any state change


def test_csv_only_where_0x6502_lists_it_and_ramps_are_written() -> None:
    eds = _eds("ros2_canopen_cia402_slave.eds")  # 0x6502 = 0xA5: no cyclic synchronous velocity
    for mode, expect in (("csv", None), ("auto", cia402.MODE_PROFILE_VELOCITY)):
        channel = f"jf_canopen_bank_{next(_channels)}"
        drive = FakeDrive(channel, 1, eds)
        dt = _drive_type(eds, mode=mode, acceleration_si=0.01, deceleration_si=0.02)
        bank = CanopenBank(
            [CanAxis(node_id=1, drive=dt, scaling=dt.scaling)],
            VirtualClock(),
            interface="virtual",
            channel=channel,
        )
        try:
            if expect is None:
                with pytest.raises(DriveFault, match="0x6502"):
                    bank.configure()
            else:
                bank.configure()
                assert drive.stored(0x6060, 0) == expect
                # 0.01 m/s² on a 5 mm screw behind gear 10 = 20 rev/s² = 1200 rpm/s at the motor.
                assert drive.stored(0x6083, 0) == 1200 and drive.stored(0x6084, 0) == 2400
        finally:
            bank.close()
            drive.close()


# -- the per-axis cached scale of set_velocities (CanopenBank._raw_velocity) ------------------------
_SCALINGS = (
    AxisScaling(sign=1, gear_ratio=10.0, lead_m=0.005, unit="rpm"),
    AxisScaling(sign=-1, gear_ratio=26.0, lead_m=0.004, unit="0.1rpm", raw_range=(-(2**15), 2**15 - 1)),
    AxisScaling(sign=1, gear_ratio=100.0, unit="counts/s", counts_per_rev=4096, raw_range=(-5000, 7000)),
)


def _edge_velocities(s: AxisScaling) -> list[float]:
    """Joint velocities at the raw range's ends and at rounding edges (x.5, just either side)."""
    lo, hi = s.raw_range
    out: list[float] = []
    for raw in (lo, hi, 0, 1, -1, 12345 % hi):
        for frac in (0.0, 0.5, -0.5, 0.49999, -0.49999, 0.50001, -0.50001, 1.0, -1.0):
            v = (raw + frac) / s.raw_per_joint_si
            out += [v, float(np.nextafter(v, np.inf)), float(np.nextafter(v, -np.inf))]
    return [*out, 0.0, -0.0, np.nan, np.inf, -np.inf, 1e300]


@pytest.mark.parametrize("scaling", _SCALINGS, ids=["rpm", "0.1rpm-int16-negative", "counts-asymmetric"])
def test_cached_raw_velocity_is_joint_to_drive_at_the_range_ends_and_rounding_edges(
    scaling: AxisScaling,
) -> None:
    from jointfree.drivers.canopen_bank import _AxisRuntime

    dt = Cia402DriveType(name="t", eds=Path("unused.eds"), scaling=scaling)
    # The cached scale is derived from the axis (it cannot be left at a default that maps to 0).
    rt = _AxisRuntime(axis=CanAxis(node_id=3, drive=dt, scaling=scaling), node=None)  # type: ignore[arg-type]
    assert rt.raw_scale == (scaling.raw_per_joint_si, *scaling.raw_range)
    accepted = refused = 0
    for v in _edge_velocities(scaling):
        try:
            expected = scaling.joint_to_drive(v)
        except DriveFault as exc:
            with pytest.raises(DriveFault) as got:
                CanopenBank._raw_velocity(rt, v)
            assert str(got.value) == str(exc)  # the same refusal, naming value and range
            refused += 1
        else:
            got_raw = CanopenBank._raw_velocity(rt, v)
            assert got_raw == expected and type(got_raw) is int, v
            accepted += 1
    assert accepted > 0 and refused > 0


def test_a_non_first_axis_out_of_range_is_refused_before_anything_is_sent(rig) -> None:  # type: ignore[no-untyped-def]
    bank, drives, _ = rig("ros2_canopen_cia402_slave.eds", n=3)
    bank.enable()
    scaling = bank._axes[1].axis.scaling
    lo, hi = scaling.raw_range
    v_hi = scaling.drive_to_joint(hi)
    assert scaling.joint_to_drive(v_hi) == hi  # the exact end of the range is a valid command
    v_over = scaling.drive_to_joint(hi + 1)
    time.sleep(0.05)
    before = [len(d.velocities) for d in drives]
    with pytest.raises(DriveFault, match=rf"outside the drive's range \[{lo}, {hi}\]"):
        bank.set_velocities(np.array([0.001, v_over, 0.0]))
    with pytest.raises(DriveFault, match="outside the drive's range"):
        bank.set_velocities(np.array([0.001, 0.0, scaling.drive_to_joint(lo - 1)]))  # the last axis, below
    time.sleep(0.05)
    # No RPDO reached any drive (the first axis's valid command neither), and no SYNC applied one.
    assert all(d.pending is None for d in drives)
    assert [len(d.velocities) for d in drives] == before
    # The end of the range itself goes out, raw, to the right drive.
    bank.set_velocities(np.array([0.0, v_hi, 0.0]))
    deadline = time.monotonic() + 2.0
    while len(drives[1].velocities) == before[1] and time.monotonic() < deadline:
        time.sleep(0.01)
    assert drives[1].velocities[-1] == hi and drives[0].velocities[-1] == 0
    bank.disable()


def test_a_short_tpdo1_is_no_status_and_the_next_good_one_is(rig) -> None:  # type: ignore[no-untyped-def]
    """TPDO1 is read straight from the network (not through canopen's PdoMap): a 1-byte frame on its
    COB-ID (a drive mapping something else, a corrupted frame) must neither change the status nor count
    as a fresh one; the next good TPDO1 (here a fault) does both."""
    bank, drives, _ = rig("ros2_canopen_cia402_slave.eds", n=1)
    bank.enable()
    rt = bank._axes[0]
    # Only the bank's own consumer listens on TPDO1: canopen's PdoMap listener, subscribed by its
    # save(), was taken off (the notifier thread runs one callback per TPDO).
    listeners = bank.network.subscribers[0x181]
    assert len(listeners) == 1 and listeners[0] != rt.node.tpdo[1].on_message
    count, status = rt.status_count, rt.statusword
    assert _decode(status) is State.OPERATION_ENABLED
    drives[0].network.send_message(0x181, b"\x08")  # the fault bit alone, one byte short
    time.sleep(0.05)
    assert (rt.status_count, rt.statusword) == (count, status)
    assert bank.health().all_enabled
    drives[0].network.send_message(0x181, State.FAULT.statusword.to_bytes(2, "little"))
    time.sleep(0.05)
    assert rt.status_count == count + 1 and _decode(rt.statusword) is State.FAULT
    assert bank.health().any_fault
    with pytest.raises(DriveFault, match="node 1 is in FAULT"):
        bank.set_velocities(np.zeros(1))


def _decode(statusword: int | None) -> State | None:
    return None if statusword is None else cia402.decode_state(statusword)
