"""No encoder is ever read: a whole enable → velocity cycles → halt → disable run of the CANopen bank
against the simulator's CiA 402 drives (shipped and real vendor dictionaries) makes no SDO upload, no
TPDO transmission and no RTR of 0x6063, 0x6064, 0x6069 or 0x606C — while the drives do follow the
commanded velocities. A negative control proves the detector sees such a read when one happens."""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import can
import canopen
import numpy as np
import pytest

from jointfree.clock import VirtualClock
from jointfree.drivers.canopen_bank import CanAxis, CanopenBank, load_drive_type
from jointfree.drivers.cia402 import FORBIDDEN_READS, State
from jointfree.sim_backends.cia402_drive import SimulatedCia402Drive

REAL_EDS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real" / "eds"
_channels = itertools.count()


class _Feed(can.Listener):
    """Feeds every frame on the virtual channel to the simulated drives (as HIL wiring does)."""

    def __init__(self, drives: list[SimulatedCia402Drive]) -> None:
        self.drives = drives

    def on_message_received(self, msg: can.Message) -> None:
        for d in self.drives:
            d.on_frame(msg.arbitration_id, bytes(msg.data), msg.is_remote_frame)


class SimRig:
    def __init__(self, eds: Path | str, n: int, clock: VirtualClock) -> None:
        self.channel = f"jf_no_encoder_{next(_channels)}"
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.network = canopen.Network(self.bus)  # the drives' sending side
        dt = load_drive_type("jointfree_sim")
        self.drives = [SimulatedCia402Drive(i + 1, eds, clock=clock, scaling=dt.scaling) for i in range(n)]
        for d in self.drives:
            d.attach(self.network)
        self.notifier = can.Notifier(self.bus, [_Feed(self.drives)], timeout=0.05)
        for d in self.drives:
            d.boot()

    def settle(self, syncs: int, timeout_s: float = 2.0) -> None:
        """Lock-step: wait (wall time) until every drive has handled ``syncs`` SYNCs."""
        deadline = time.monotonic() + timeout_s
        while any(d.sync_count < syncs for d in self.drives) and time.monotonic() < deadline:
            time.sleep(0.0005)

    def close(self) -> None:
        self.notifier.stop()
        self.bus.shutdown()


def _dictionaries() -> list[Path | str]:
    out: list[Path | str] = ["jointfree_cia402_velocity.eds"]
    for name in ("maxon_epos4_50_15.dcf", "nanotec_c5e_2_09.eds", "ros2_canopen_cia402_slave.eds"):
        if (REAL_EDS / name).is_file():
            out.append(REAL_EDS / name)
    return out


@pytest.mark.parametrize("eds", _dictionaries(), ids=lambda p: Path(p).name)
def test_a_whole_run_reads_no_position_or_velocity(eds: Path | str) -> None:
    clock = VirtualClock()
    rig = SimRig(eds, 3, clock)
    drive_type = load_drive_type("jointfree_sim")
    if isinstance(eds, Path):
        drive_type = type(drive_type)(**{**drive_type.__dict__, "eds": eds, "name": eds.stem})
    axes = [CanAxis(node_id=i + 1, drive=drive_type, scaling=drive_type.scaling) for i in range(3)]
    bank = CanopenBank(axes, clock, interface="virtual", channel=rig.channel)
    try:
        bank.enable()
        assert all(d.state is State.OPERATION_ENABLED for d in rig.drives)
        qdot = np.array([0.002, -0.001, 0.0005])
        for _ in range(50):  # 0.5 s of control at 100 Hz on the virtual clock
            clock.advance(0.01)
            for d in rig.drives:
                d.step(0.01)
            syncs = rig.drives[0].sync_count
            bank.set_velocities(qdot)
            rig.settle(syncs + 1)
        for d, v in zip(rig.drives, qdot):
            assert d.target_velocity_drive == drive_type.scaling.joint_to_drive(v)
        assert bank.health().all_enabled
        bank.halt()
        bank.disable()
        assert all(d.state is State.SWITCH_ON_DISABLED for d in rig.drives)
        for d in rig.drives:
            assert d.forbidden_reads == [], f"node {d.id}: {d.forbidden_reads}"
    finally:
        bank.close()
        rig.close()


def test_the_detector_sees_a_forbidden_read() -> None:
    """Negative control: an SDO upload of 0x6064 by some other master is recorded by the drive."""
    clock = VirtualClock()
    rig = SimRig("jointfree_cia402_velocity.eds", 1, clock)
    other = canopen.Network()
    other.connect(interface="virtual", channel=rig.channel)
    try:
        node = other.add_node(1, str(rig.drives[0].od.__dict__.get("_path", "")) or rig.drives[0].od)
        node.sdo.RESPONSE_TIMEOUT = 1.0
        node.sdo.upload(0x6064, 0)
        assert [(r.kind, r.index) for r in rig.drives[0].forbidden_reads] == [("sdo", 0x6064)]
        assert 0x6064 in FORBIDDEN_READS
    finally:
        other.disconnect()
        rig.close()


def test_the_bank_refuses_to_read_position_even_on_request() -> None:
    clock = VirtualClock()
    rig = SimRig("jointfree_cia402_velocity.eds", 1, clock)
    dt = load_drive_type("jointfree_sim")
    bank = CanopenBank(
        [CanAxis(node_id=1, drive=dt, scaling=dt.scaling)], clock, interface="virtual", channel=rig.channel
    )
    try:
        from jointfree.errors import DriveFault

        for index in FORBIDDEN_READS:
            with pytest.raises(DriveFault, match="no position/velocity"):
                bank.sdo_read(0, index)
        assert int(bank.sdo_read(0, 0x6041)) & 0x4F == 0x40  # the statusword is fine: switch on disabled
        assert rig.drives[0].forbidden_reads == []
        assert not any(
            hasattr(bank, name) for name in ("read_positions", "read_velocities", "positions", "velocities")
        )
    finally:
        bank.close()
        rig.close()


def test_a_hil_world_run_moves_the_legs_without_reading_them() -> None:
    """The hexapod HIL world (plant + six simulated drives): enable → 1 s of velocity cycles → halt →
    disable. The legs move as commanded (plant truth, checked by the test only) and no drive saw a read."""
    from jointfree.sim_backends.hil import HilWorld

    clock = VirtualClock()
    channel = f"jf_no_encoder_hil_{next(_channels)}"
    world = HilWorld("gough_stewart", channel=channel, clock=clock)
    bank = CanopenBank(world.axes, clock, **world.can_kwargs)
    try:
        q0 = world.true_joint_positions().copy()
        bank.enable()
        qdot = np.array([0.002, -0.002, 0.001, -0.001, 0.0015, -0.0005])  # m/s per leg
        for _ in range(100):  # 1 s at 100 Hz
            bank.set_velocities(qdot)
            world.step(0.01)
        bank.halt()
        world.step(0.05)
        moved = world.true_joint_positions() - q0
        # 1 s at the commanded speed, minus the drives' ramps and the one-cycle SYNC latency.
        assert np.allclose(moved, qdot * 1.0, atol=0.02 * 0.002 + 0.0001)
        bank.disable()
        assert all(d.state is State.SWITCH_ON_DISABLED for d in world.drives)
        assert world.forbidden_reads() == {n: [] for n in world.nodes}
    finally:
        bank.close()
        world.close()
