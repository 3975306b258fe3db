"""The send-only virtual bus (jointfree.sim_backends.virtual_bus.SendOnlyVirtualBus): its frames reach
every other bus on the channel as VirtualChannelBus's do, and nobody's frames are copied to it."""

from __future__ import annotations

import uuid

import can
from can.interfaces.virtual import channels

from jointfree.sim_backends.virtual_bus import SendOnlyVirtualBus, VirtualChannelBus


def _msg(can_id: int) -> can.Message:
    return can.Message(arbitration_id=can_id, data=bytes([can_id & 0xFF]), is_extended_id=False)


def test_a_send_only_bus_sends_to_the_others_and_receives_nothing() -> None:
    channel = f"send-only-{uuid.uuid4().hex[:8]}"
    rx = VirtualChannelBus(channel=channel, receive_own_messages=False)
    other = VirtualChannelBus(channel=channel, receive_own_messages=False)
    marker = SendOnlyVirtualBus(channel)
    try:
        marker.send(_msg(0x7F0))
        for bus in (rx, other):
            got = bus.recv(1.0)
            assert got is not None and got.arbitration_id == 0x7F0 and got.is_rx
        for k in range(50):
            rx.send(_msg(0x200 + k))
        assert marker.queue.qsize() == 0  # nothing copied to it: no growth
        assert marker.recv(0.01) is None
        assert other.recv(1.0).arbitration_id == 0x200  # type: ignore[union-attr]
    finally:
        marker.shutdown()
        assert channel in channels and len(channels[channel]) == 2  # the others keep the channel
        rx.shutdown()
        other.shutdown()
    assert channel not in channels


def test_a_send_only_bus_outliving_every_receiver_shuts_down_cleanly() -> None:
    channel = f"send-only-{uuid.uuid4().hex[:8]}"
    marker = SendOnlyVirtualBus(channel)
    rx = VirtualChannelBus(channel=channel, receive_own_messages=False)
    rx.shutdown()  # the last receiver: python-can drops the channel
    marker.shutdown()
    assert channel not in channels
    fresh = VirtualChannelBus(channel=channel, receive_own_messages=False)  # the id is free again
    try:
        assert channels[channel] == [fresh.queue]
    finally:
        fresh.shutdown()


def test_a_send_only_bus_reaches_receivers_opened_after_the_channel_was_dropped() -> None:
    """A simulator restarting its bus (every receiver shut down, python-can drops the channel, a new bus
    opens under the name): the marker frames must reach the new receiver, not an orphaned list."""
    channel = f"send-only-{uuid.uuid4().hex[:8]}"
    marker = SendOnlyVirtualBus(channel)
    first = VirtualChannelBus(channel=channel, receive_own_messages=False)
    first.shutdown()
    assert channel not in channels
    second = VirtualChannelBus(channel=channel, receive_own_messages=False)
    try:
        marker.send(_msg(0x7F1))
        got = second.recv(1.0)
        assert got is not None and got.arbitration_id == 0x7F1
    finally:
        second.shutdown()
        marker.shutdown()
    assert channel not in channels
