"""The Modbus bank drives the simulated ZLAC8015D (a pymodbus server on 127.0.0.1) over Modbus TCP and
over RTU through pyserial: enable sequence, synchronous velocity frames, halt, quick stop, disable,
faults in health — and it never reads a speed or position feedback register."""

from __future__ import annotations

import math

import numpy as np
import pytest

from jointfree.clock import VirtualClock
from jointfree.drivers.modbus_bank import ModbusAxis, ModbusBank
from jointfree.drivers.modbus_map import load_register_map
from jointfree.errors import BusTimeout, ConfigError, DriveFault
from jointfree.sim_backends.modbus_drive import SimulatedModbusDrive


@pytest.fixture(params=["tcp", "rtu"])
def rig(request: pytest.FixtureRequest):  # type: ignore[no-untyped-def]
    m = load_register_map("zlac8015d")
    clock = VirtualClock()
    drive = SimulatedModbusDrive(m, clock=clock, framer="socket" if request.param == "tcp" else "rtu")
    port = drive.start()
    axes = [
        ModbusAxis(unit=1, motor="left", scaling=m.scaling),
        ModbusAxis(unit=1, motor="right", scaling=m.scaling),
    ]
    if request.param == "tcp":
        bank = ModbusBank(axes, clock, register_map=m, transport="tcp", port=port, timeout_s=0.5)
    else:
        bank = ModbusBank(
            axes,
            clock,
            register_map=m,
            transport="rtu",
            serial_port=f"socket://127.0.0.1:{port}",
            timeout_s=0.5,
        )
    yield bank, drive, clock, m
    bank.close()
    drive.stop()


def test_enable_velocity_halt_disable(rig) -> None:  # type: ignore[no-untyped-def]
    bank, drive, clock, m = rig
    bank.enable()
    assert drive.enabled and drive.word("mode") == 3 and drive.word("comm_timeout") == 500
    # 1 rad/s at a direct-drive hub motor = 9.549 r/min → 10 r/min (the register's resolution).
    bank.set_velocities(np.array([1.0, -2.0]))
    assert (drive.target_raw("left"), drive.target_raw("right")) == (10, -19)
    assert drive.velocity_si("left") == pytest.approx(1.0, abs=m.scaling.quantum_si / 2)
    last = drive.requests[-1]
    assert (last.function_code, last.address, last.values) == (
        16,
        0x2088,
        (10, 0xFFED),
    )  # one synchronous FC 16
    clock.advance(0.1)
    h = bank.health()
    assert h.all_enabled and h.axes[0].heartbeat_age_s == pytest.approx(0.0)
    bank.halt()
    assert drive.target_raw("left") == 0 and drive.enabled
    bank.disable()
    assert not drive.enabled and drive.word("control") == m.command("stop")
    with pytest.raises(DriveFault, match="not enabled"):
        bank.set_velocities(np.zeros(2))
    assert drive.reads_of(m.feedback_addresses()) == []
    assert {r.function_code for r in drive.requests} <= {3, 6, 16}


def test_quick_stop_latches(rig) -> None:  # type: ignore[no-untyped-def]
    bank, drive, _, m = rig
    bank.enable()
    bank.set_velocities(np.array([0.5, 0.5]))
    bank.quick_stop()
    assert drive.emergency_stopped and not drive.enabled and drive.word("control") == m.command("quick_stop")
    with pytest.raises(DriveFault):
        bank.set_velocities(np.array([0.5, 0.5]))


def test_faults_reach_health_and_block_enable(rig) -> None:  # type: ignore[no-untyped-def]
    bank, drive, clock, _ = rig
    bank.enable()
    clock.advance(1.0)
    drive.inject_fault("right", 0x0004)
    h = bank.health()
    assert h.any_fault and h.axes[1].state == "FAULT" and h.axes[1].fault_code == 0x0004
    assert h.axes[1].last_emcy is not None and h.axes[1].last_emcy.text == "over-current"
    assert h.axes[1].last_emcy.timestamp_s == pytest.approx(1.0)
    with pytest.raises(DriveFault, match=r"unit 1 right fault 0x0004 \(over-current\)"):
        bank.enable()
    bank.enable(reset_faults=True)
    assert drive.enabled and not bank.health().any_fault


def test_bad_commands_send_nothing(rig) -> None:  # type: ignore[no-untyped-def]
    bank, drive, _, _ = rig
    bank.enable()
    n = len(drive.requests)
    for bad in ([math.nan, 0.0], [0.0], [1e4, 0.0]):  # 1e4 rad/s = 95493 r/min: beyond int16
        with pytest.raises(DriveFault):
            bank.set_velocities(np.array(bad))
    assert len(drive.requests) == n


def test_modbus_exception_is_a_drive_fault_naming_register(rig) -> None:  # type: ignore[no-untyped-def]
    bank, drive, _, _ = rig
    bank.enable()
    drive.velocity_limit_raw = 5  # the drive now refuses more than 5 r/min
    with pytest.raises(DriveFault, match=r"0x2088.*illegal data value"):
        bank.set_velocities(np.array([1.0, 1.0]))


def test_silent_drive_is_a_timeout_and_health_says_no_answer() -> None:
    m = load_register_map("zlac8015d")
    clock = VirtualClock()
    with SimulatedModbusDrive(m, clock=clock) as drive:
        bank = ModbusBank(
            [ModbusAxis(1, "left", m.scaling)],
            clock,
            register_map=m,
            port=drive.port,
            # Wall time per request: long enough that the loopback server, on a loaded shared machine,
            # always answers the enable sequence; the silent request then costs this once.
            timeout_s=1.0,
            retries=0,
        )
        try:
            bank.enable()
            clock.advance(2.0)
            drive.silent = True
            with pytest.raises(BusTimeout, match="unit 1"):
                bank.set_velocities(np.array([0.1]))
            h = bank.health()
            assert h.axes[0].state == "NO_ANSWER" and h.axes[0].heartbeat_age_s == pytest.approx(2.0)
        finally:
            drive.silent = False
            bank.close()


def test_watchdog_of_the_drive_stops_it_when_the_master_is_silent() -> None:
    m = load_register_map("zlac8015d")
    clock = VirtualClock()
    with SimulatedModbusDrive(m, clock=clock) as drive:
        bank = ModbusBank([ModbusAxis(1, "left", m.scaling)], clock, register_map=m, port=drive.port)
        try:
            bank.enable()
            bank.set_velocities(np.array([1.0]))
            clock.advance(0.4)
            drive.step()
            assert drive.enabled
            clock.advance(0.2)  # 0.6 s > comm_timeout 500 ms
            drive.step()
            assert not drive.enabled and drive.target_raw("left") == 0
        finally:
            bank.close()


def test_configuration_errors() -> None:
    m = load_register_map("zlac8015d")
    clock = VirtualClock()
    with pytest.raises(ConfigError, match="loopback"):
        ModbusBank([ModbusAxis(1, "left", m.scaling)], clock, register_map=m, host="192.168.1.20")
    with pytest.raises(ConfigError, match="no motor 'middle'"):
        ModbusBank([ModbusAxis(1, "middle", m.scaling)], clock, register_map=m)
    with pytest.raises(ConfigError, match="serial_port"):
        ModbusBank([ModbusAxis(1, "left", m.scaling)], clock, register_map=m, transport="rtu")
