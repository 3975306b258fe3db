"""The camera interface the control loop reads, shared by real (OpenCV/V4L2) and simulated cameras.

A camera delivers :class:`Frame` objects with a sequence number and a capture timestamp on the run's
clock. Drops and timeouts are *reported* (sequence gaps, ``stats``), never hidden: the supervisor halts
on a missing frame, so a camera must never invent one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from jointfree.vision.features import Measurement


@dataclass(frozen=True)
class Frame:
    """One camera frame.

    Attributes:
        seq: sequence number from the camera, +1 per captured frame (a gap is a drop).
        timestamp_s: capture time on the run's clock, s (a latency makes it older than ``now()``).
        image: grey uint8 image (H, W), or None for a camera that measures features directly.
        measurement: set only by the simulator's geometric camera (features measured without pixels).
    """

    seq: int
    timestamp_s: float
    image: np.ndarray | None = None
    measurement: Measurement | None = None


@dataclass
class CameraStats:
    """Counters a camera keeps: delivered frames, frames lost between deliveries, reads that timed out."""

    frames: int = 0
    drops: int = 0
    timeouts: int = 0
    last_seq: int | None = None
    extra: dict[str, float] = field(default_factory=dict)

    def record(self, seq: int) -> None:
        if self.last_seq is not None and seq > self.last_seq + 1:
            self.drops += seq - self.last_seq - 1
        self.last_seq = seq
        self.frames += 1


class Camera(Protocol):
    """What the loop needs of a camera."""

    @property
    def stats(self) -> CameraStats: ...

    def read(self, timeout_s: float) -> Frame | None:
        """The next frame, or None when none arrived within ``timeout_s`` (counted in ``stats.timeouts``)."""
        ...

    def close(self) -> None: ...
