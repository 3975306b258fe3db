"""COB-ID dispatch (:meth:`jointfree.sim_backends.hil.SimBus._route`) changes nothing but speed.

A seeded random stream of frames — PDO COB-ID remaps (valid, invalid, onto another drive's id), SYNC
COB-ID changes, NMT commands, heartbeats, RPDOs, remote TPDO requests, controlword SDOs — is played
twice on the same drives: once with routing, once with every frame handed to every drive (what a bus
does). The drives must end each operation in the same states and send the same frames."""

from __future__ import annotations

import itertools
import struct
from collections.abc import Sequence

import can
import numpy as np
import pytest

from jointfree.clock import VirtualClock
from jointfree.drivers.axis import AxisScaling
from jointfree.sim_backends.cia402_drive import SimulatedCia402Drive
from jointfree.sim_backends.hil import SimBus

Op = tuple[int, bytes, bool] | None  # (can_id, data, remote) sent by the master, or None: a 1 ms step
NODES = (1, 2, 3)
_channels = itertools.count()


def _sdo_download(node: int, index: int, sub: int, value: int, size: int = 4) -> tuple[int, bytes]:
    """An expedited SDO download request (id, 8 data bytes) writing ``value`` (``size`` bytes)."""
    command = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
    payload = (value & (2 ** (8 * size) - 1)).to_bytes(size, "little")
    return 0x600 + node, (struct.pack("<BHB", command, index, sub) + payload).ljust(8, b"\0")


def _random_ops(seed: int, n: int) -> list[Op]:
    rng = np.random.default_rng(seed)
    ops: list[Op] = []
    for _ in range(n):
        r, node = rng.random(), int(rng.integers(1, len(NODES) + 1))
        if r < 0.04:  # NMT: start, stop, pre-operational, reset node/communication; all or one node
            ops.append(
                (0x000, bytes([int(rng.choice([1, 2, 0x80, 0x81, 0x82])), int(rng.choice([0, node]))]), False)
            )
        elif r < 0.12:  # PDO COB-ID remaps: own id, another function code, another drive's id, invalid bit
            index = int(rng.choice([0x1400, 0x1401, 0x1800, 0x1801]))
            base = 0x200 if index < 0x1800 else 0x180
            own, other_function, other_node = (
                base + node,
                base + 0x100 + node,
                0x300 + int(rng.integers(1, 4)),
            )
            cob = int(rng.choice([own, other_function, other_node, 0x8000_0000 | own, 0x181, 0x201, 0x202]))
            ops.append((*_sdo_download(node, index, 1, cob), False))
        elif r < 0.15:  # SYNC COB-ID: default, moved, moved onto an RPDO id, generator bit set
            ops.append(
                (*_sdo_download(node, 0x1005, 0, int(rng.choice([0x80, 0x81, 0x4000_0080, 0x201]))), False)
            )
        elif r < 0.30:  # the default SYNC and a moved one
            ops += [(0x080, b"", False), (0x081, b"", False)]
        elif r < 0.60:  # RPDO-shaped frames (controlword + velocity) on many ids
            cob = int(rng.choice([0x201, 0x202, 0x203, 0x301, 0x302, 0x303, 0x401, 0x181, 0x182]))
            cw = int(rng.choice([0x06, 0x07, 0x0F, 0x02, 0x80, 0x00]))
            ops.append((cob, struct.pack("<Hi", cw, int(rng.integers(-3000, 3000))), False))
        elif r < 0.65:  # remote TPDO requests
            ops.append((int(rng.choice([0x181, 0x182, 0x183, 0x281, 0x381])), b"", True))
        elif r < 0.70:  # another node's heartbeat (bootup / pre-operational)
            ops.append((0x77F, b"\x05", False))
        elif r < 0.75:  # controlword by SDO
            ops.append((*_sdo_download(node, 0x6040, 0, int(rng.choice([6, 7, 15, 0, 0x80])), 2), False))
        else:
            ops.append(None)
    return ops


def _play(ops: Sequence[Op], *, route: bool) -> list[tuple]:
    """Per operation: the frames the master received (virtual time, id, data, remote) and every drive's
    (CiA 402 state, NMT state) afterwards."""
    channel = f"route-test-{next(_channels)}"
    clock = VirtualClock()
    simbus = SimBus(clock, channel=channel)
    scaling = AxisScaling(gear_ratio=26.0, lead_m=0.005, unit="rpm")
    drives = [
        SimulatedCia402Drive(i, "jointfree_cia402_velocity.eds", clock=clock, scaling=scaling) for i in NODES
    ]
    for d in drives:
        simbus.add(d)
    if not route:
        simbus._route = lambda can_id: simbus.drives  # type: ignore[method-assign]
    master = can.Bus(interface="virtual", channel=channel)
    out: list[tuple] = []
    try:
        for d in drives:
            d.boot()
        for op in ops:
            if op is None:
                for d in drives:
                    d.step(0.001)
                clock.advance(0.001)
            else:
                can_id, data, remote = op
                master.send(
                    can.Message(
                        arbitration_id=can_id,
                        data=data,
                        is_extended_id=False,
                        is_remote_frame=remote,
                        dlc=8 if remote else len(data),
                    )
                )
            simbus.pump()
            while (msg := master.recv(timeout=0)) is not None:
                out.append((round(clock.now(), 6), msg.arbitration_id, bytes(msg.data), msg.is_remote_frame))
            out.append(tuple((d.state.name, d.nmt_state) for d in drives))
    finally:
        master.shutdown()
        simbus.close()
    return out


@pytest.mark.parametrize("seed", [11, 12])
def test_routing_frames_by_cob_id_changes_no_drive_state_and_no_sent_frame(seed: int) -> None:
    ops = _random_ops(seed, 1500)
    routed, broadcast = _play(ops, route=True), _play(ops, route=False)
    sent = [r for r in routed if isinstance(r[1], int)]
    # the stream really exercised the drives: they answered SDOs, sent TPDOs and changed state
    assert {r[1] & 0x780 for r in sent} >= {0x580, 0x180}
    assert len({r for r in routed if not isinstance(r[1], int)}) > 3
    first_difference = next((i for i, (a, b) in enumerate(zip(routed, broadcast)) if a != b), None)
    assert first_difference is None and len(routed) == len(broadcast), (
        first_difference,
        routed[first_difference] if first_difference is not None else None,
    )


def test_the_route_table_follows_a_drive_replaced_at_the_same_routing_version() -> None:
    clock = VirtualClock()
    simbus = SimBus(clock, channel=f"route-test-{next(_channels)}")
    scaling = AxisScaling(gear_ratio=26.0, lead_m=0.005, unit="rpm")
    try:
        first = SimulatedCia402Drive(1, "jointfree_cia402_velocity.eds", clock=clock, scaling=scaling)
        simbus.add(first)
        assert list(simbus._route(0x601)) == [first]
        other = SimulatedCia402Drive(1, "jointfree_cia402_velocity.eds", clock=clock, scaling=scaling)
        assert other.routing_version == first.routing_version
        simbus.drives[0] = other  # same versions, another drive: the table must not answer `first`
        assert list(simbus._route(0x601)) == [other]
    finally:
        simbus.close()
