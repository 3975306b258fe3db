"""python-can's in-process virtual bus, made cheaper, for the simulator and the controller's side of it.

Kept apart from :mod:`jointfree.sim_backends.hil` so that the runner can open these buses without
loading the simulator (a hardware run imports neither).
"""

from __future__ import annotations

import queue
import time
from typing import Any

import can
from can.interfaces.virtual import VirtualBus, channels, channels_lock


class VirtualChannelBus(VirtualBus):
    """python-can's in-process virtual bus, delivering the same frames (every other bus on the channel
    gets its own copy, stamped, with ``channel`` and ``is_rx`` set exactly as ``VirtualBus.send`` does)
    but copying each frame with the ``Message`` constructor instead of ``copy.deepcopy``: 2.7 µs
    instead of 9.8 µs per copy (measured), and a lock-step run sends about fifteen frames a cycle to
    two or three other buses. Falls back to ``VirtualBus.send`` for anything but a plain classic frame.
    """

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.is_fd or type(msg) is not can.Message:
            super().send(msg, timeout)
            return
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        all_sent = True
        for bus_queue in self.channel:
            if bus_queue is self.queue and not self.receive_own_messages:
                continue
            copy = can.Message(
                timestamp=timestamp,
                arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame,
                channel=self.channel_id,
                dlc=msg.dlc,
                data=bytearray(msg.data),
                is_rx=bus_queue is not self.queue,
            )
            try:
                bus_queue.put(copy, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")


class FaultableVirtualBus(VirtualChannelBus):
    """The controller's python-can virtual bus, whose interface can be made to fail (``bus-off``):
    every send then raises ``can.CanOperationError``, as a real interface in bus-off does."""

    def __init__(self, channel: str, **kwargs: Any) -> None:
        super().__init__(channel=channel, receive_own_messages=False, **kwargs)
        self.failed: str | None = None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.failed:
            raise can.CanOperationError(self.failed)
        super().send(msg, timeout)


class SendOnlyVirtualBus(VirtualChannelBus):
    """A bus on the channel that only sends (a test's or a benchmark's marker frames): it takes its own
    queue off the channel, so the other buses' frames are not copied into a queue nobody reads (one
    copy and one ``Queue.put`` per frame saved, and no unbounded growth). ``recv`` never returns a frame.
    """

    def __init__(self, channel: str, **kwargs: Any) -> None:
        super().__init__(channel=channel, receive_own_messages=False, **kwargs)
        with channels_lock:
            self.channel.remove(self.queue)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        # Holding no queue on the channel, this bus does not keep it alive: once every receiver has shut
        # down python-can drops the channel, and buses opened later under the name get a new one. Follow it.
        if channels.get(self.channel_id) is not self.channel:
            with channels_lock:
                self.channel = channels.setdefault(self.channel_id, [])
        super().send(msg, timeout)

    def shutdown(self) -> None:
        # VirtualBus.shutdown removes the queue from the channel (and the channel once empty): put it
        # back so that it can, unless the channel is gone already (every receiving bus shut down).
        if self._open:
            with channels_lock:
                if channels.get(self.channel_id) is self.channel:
                    self.channel.append(self.queue)
                else:
                    self._open = False
        super().shutdown()
