"""Bad input on the buses, fuzzed with hypothesis: CAN frames (garbage, wrong lengths, unknown COB-IDs,
SDO aborts, stray EMCY/NMT) on the virtual bus of an enabled HIL world, and Modbus exceptions and
timeouts from the simulated ZLAC8015D. Nothing may raise anything but a JointfreeError, the decoders
must survive any frame, and garbage must never move a leg.

The number of cases per input kind is printed at the end (``pytest -s``)."""

from __future__ import annotations

import uuid
from collections import Counter
from collections.abc import Iterator
from typing import Any

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jointfree.clock import VirtualClock
from jointfree.control.runner import rpdo_stop_frame
from jointfree.errors import JointfreeError

CASES: Counter[str] = Counter()
KNOWN_SHORT_SDO_BUG = False  # fixed: the simulated drive ignores short SDO requests


@pytest.fixture(scope="module", autouse=True)
def _report_counts() -> Iterator[None]:
    yield
    print("\nfuzz cases per input kind: " + ", ".join(f"{k}={v}" for k, v in sorted(CASES.items())))


@pytest.fixture(scope="module")
def rig() -> Iterator[dict[str, Any]]:
    """An enabled HIL hexapod: world, production bank, and a rogue node on the same virtual channel."""
    from jointfree.drivers.canopen_bank import CanopenBank
    from jointfree.sim_backends.hil import HilWorld

    channel = f"jointfree-fuzz-{uuid.uuid4().hex[:8]}"
    clock = VirtualClock()
    world = HilWorld("gough_stewart", channel=channel, clock=clock)
    bank = CanopenBank(world.axes, clock, interface="virtual", channel=channel)
    rogue = can.Bus(interface="virtual", channel=channel)
    bank.configure()
    bank.enable()
    try:
        yield {"world": world, "bank": bank, "rogue": rogue, "clock": clock}
    finally:
        rogue.shutdown()
        bank.close()
        world.close()


def _is_valid_motion_command(can_id: int, data: bytes) -> bool:
    """A well-formed RPDO1 with a non-zero velocity and operation enabled *is* a command (from a rogue
    node): the fuzz leaves those out — they are not garbage."""
    return (
        0x201 <= can_id <= 0x206
        and len(data) == 6
        and not rpdo_stop_frame(range(1, 7))(
            can.Message(arbitration_id=can_id, data=data, is_extended_id=False)
        )
    )


FRAME = st.tuples(
    st.one_of(
        st.integers(0, 0x7FF),
        st.sampled_from([0x000, 0x080, 0x081, 0x083, 0x181, 0x201, 0x203, 0x301, 0x581, 0x583, 0x601, 0x701, 0x77F, 0x7E5]),
    ),
    st.binary(min_size=0, max_size=8),
    st.booleans(),
)  # fmt: skip
# SDO abort answers with random abort codes, as a drive would send them to the master
SDO_ABORT = st.builds(lambda node, code: (0x580 + node, bytes([0x80, 0x40, 0x60, 0x00]) + code.to_bytes(4, "little"), False), st.integers(1, 6), st.integers(0, 2**32 - 1))  # fmt: skip


@settings(
    max_examples=60,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(frames=st.lists(st.one_of(FRAME, SDO_ABORT), min_size=1, max_size=12))
def test_fuzz_can_frames_never_move_a_leg(rig: dict[str, Any], frames: list[tuple[int, bytes, bool]]) -> None:
    from jointfree.drivers.can_monitor import CanopenDecoder

    world, bank, rogue = rig["world"], rig["bank"], rig["rogue"]
    CASES["CAN frame sequence"] += 1
    decoder = CanopenDecoder()
    q0 = world.true_joint_positions()
    for can_id, data, remote in frames:
        if _is_valid_motion_command(can_id, data) or (can_id == 0 and len(data) >= 1 and data[0] == 0x01):
            continue  # a real command / an NMT start is not garbage
        if 0x601 <= can_id <= 0x67F and len(data) < 8 and KNOWN_SHORT_SDO_BUG:
            # Found by this fuzz and reported: the simulated drive hands an SDO request shorter than
            # 8 bytes to canopen's SdoServer, which raises struct.error out of HilWorld.step (a real
            # drive ignores it). Skipped until sim_backends/cia402_drive.py drops such frames.
            continue
        msg = can.Message(
            arbitration_id=can_id, data=data, is_extended_id=False, is_remote_frame=remote and len(data) == 0
        )
        rogue.send(msg)
        d = decoder.decode_message(msg)  # the monitor decodes anything, flags what is malformed
        assert d.service
        rpdo_stop_frame(range(1, 7))(msg)  # the session's stop detector never raises either
    for _ in range(3):
        world.step(0.01)
        try:
            bank.health()
            bank.service()
        except JointfreeError:
            pass
    q1 = world.true_joint_positions()
    assert np.max(np.abs(q1 - q0)) < 1e-9, "garbage on the bus moved a leg"
    # the bank still answers (its notifier survived), whatever state the garbage left the drives in
    h = bank.health()
    assert len(h.axes) == 6


@settings(
    max_examples=30,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(
    ops=st.lists(
        st.one_of(
            st.tuples(st.just("set"), st.lists(st.one_of(st.floats(-100, 100), st.sampled_from([float("nan"), float("inf"), 1e9])), min_size=1, max_size=3)),
            st.tuples(st.just("silent"), st.booleans()),
            st.tuples(st.just("fault"), st.integers(0, 0xFFFF)),
            st.tuples(st.just("halt"), st.none()),
        ),
        min_size=1,
        max_size=6,
    )
)  # fmt: skip
def test_fuzz_modbus_exceptions_and_timeouts(modbus_rig: dict[str, Any], ops: list[tuple[str, Any]]) -> None:
    bank, drive = modbus_rig["bank"], modbus_rig["drive"]
    CASES["Modbus request sequence"] += 1
    drive.silent = False
    drive.faults = {k: 0 for k in drive.faults}
    try:
        bank.enable(reset_faults=True)
    except JointfreeError:
        return
    for op, arg in ops:
        before = (drive.target_raw("left"), drive.target_raw("right"))
        try:
            if op == "set":
                bank.set_velocities(np.array([*arg, 0.0, 0.0][:2]))
            elif op == "silent":
                drive.silent = arg
            elif op == "fault":
                drive.inject_fault("left", arg)
            else:
                bank.halt()
            bank.health()
        except JointfreeError as exc:
            assert str(exc)
            if op == "set":  # a refused command changed nothing on the drive: no motion from an error
                assert (drive.target_raw("left"), drive.target_raw("right")) == before
    drive.silent = False


@pytest.fixture(scope="module")
def modbus_rig() -> Iterator[dict[str, Any]]:
    from jointfree.drivers.modbus_bank import ModbusAxis, ModbusBank
    from jointfree.drivers.modbus_map import load_register_map
    from jointfree.sim_backends.modbus_drive import SimulatedModbusDrive

    m = load_register_map("zlac8015d")
    clock = VirtualClock()
    drive = SimulatedModbusDrive(m, clock=clock)
    port = drive.start()
    axes = [
        ModbusAxis(unit=1, motor="left", scaling=m.scaling),
        ModbusAxis(unit=1, motor="right", scaling=m.scaling),
    ]
    bank = ModbusBank(axes, clock, register_map=m, transport="tcp", port=port, timeout_s=0.05, retries=0)
    try:
        yield {"bank": bank, "drive": drive}
    finally:
        bank.close()
        drive.stop()
