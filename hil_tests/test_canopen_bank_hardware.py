"""One test body, two targets: the simulator's hexapod drives on a virtual bus, and a real CiA 402
drive on a real bus when JOINTFREE_CAN_CHANNEL names one (with JOINTFREE_CAN_INTERFACE, default
socketcan; JOINTFREE_CAN_BITRATE; JOINTFREE_CAN_NODE, default 1; JOINTFREE_CAN_DRIVE, a drive type;
JOINTFREE_EDS_DIR, where its EDS is). Only zero velocity is ever commanded: nothing moves."""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import can
import numpy as np
import pytest

from jointfree.clock import Clock, VirtualClock, WallClock
from jointfree.drivers.canopen_bank import CanAxis, CanopenBank, load_drive_type

_channels = itertools.count()


@dataclass
class Target:
    axes: list[CanAxis]
    clock: Clock
    can_kwargs: dict[str, object]
    advance: Callable[[float], None]
    # bank → a wait until its notifier thread has handled every frame on the bus (the simulator: the
    # servo loop's NotifierBarrier, as in lock-step — heartbeats are stamped when handled, and the
    # virtual world steps faster than the notifier drains; real time needs none)
    settle_for: Callable[[CanopenBank], Callable[[], None]] = lambda bank: lambda: None


@pytest.fixture(params=["sim", pytest.param("hardware", marks=pytest.mark.hardware)])
def target(request: pytest.FixtureRequest) -> Iterator[Target]:
    if request.param == "hardware":
        channel = os.environ.get("JOINTFREE_CAN_CHANNEL")
        if not channel:
            pytest.skip(
                "no real bus: set JOINTFREE_CAN_CHANNEL (and JOINTFREE_CAN_INTERFACE, JOINTFREE_CAN_DRIVE)"
            )
        drive = os.environ.get("JOINTFREE_CAN_DRIVE")
        if not drive:
            pytest.skip(
                "JOINTFREE_CAN_DRIVE must name the drive type (configs/drives/*.toml) of the real drive"
            )
        kw: dict[str, object] = {
            "interface": os.environ.get("JOINTFREE_CAN_INTERFACE", "socketcan"),
            "channel": channel,
        }
        if os.environ.get("JOINTFREE_CAN_BITRATE"):
            kw["bitrate"] = int(os.environ["JOINTFREE_CAN_BITRATE"])
        eds_dirs = [os.environ["JOINTFREE_EDS_DIR"]] if os.environ.get("JOINTFREE_EDS_DIR") else []
        dt = load_drive_type(drive, eds_dirs=eds_dirs)
        node = int(os.environ.get("JOINTFREE_CAN_NODE", "1"))
        yield Target([CanAxis(node_id=node, drive=dt, scaling=dt.scaling)], WallClock(), kw, time.sleep)
        return
    from jointfree.sim_backends.hil import HilWorld

    clock = VirtualClock()
    from jointfree.control.runner import NotifierBarrier

    channel = f"jf_hw_sim_{next(_channels)}"
    world = HilWorld("gough_stewart", channel=channel, clock=clock)
    sender = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        yield Target(
            list(world.axes),
            clock,
            dict(world.can_kwargs),
            world.step,
            lambda bank: NotifierBarrier(bank.network, sender).wait,
        )
    finally:
        world.close()
        sender.shutdown()


def test_enable_hold_zero_then_disable(target: Target) -> None:
    bank = CanopenBank(target.axes, target.clock, **target.can_kwargs)
    try:
        bank.enable()
        settle = target.settle_for(bank)
        zeros = np.zeros(bank.n_axes)
        for _ in range(30):  # 0.3 s at 100 Hz, zero velocity: the master heartbeat keeps the drives enabled
            bank.set_velocities(zeros)
            target.advance(0.01)
            settle()
        h = bank.health()
        assert h.all_enabled, h.to_dict()
        ages = [a.heartbeat_age_s for a in h.axes]
        assert all(age is not None and age < 0.35 for age in ages), ages  # producer 100 ms, with margin
        assert all(a.nmt_state == "OPERATIONAL" for a in h.axes)
        bank.halt()
        bank.disable()
        assert all(a.state == "SWITCH_ON_DISABLED" for a in bank.health().axes)
    finally:
        bank.close()
