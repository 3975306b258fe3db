"""The one time base.

Everything timed — SYNC, heartbeats, timeouts, camera frames — reads the :class:`Clock` it is given and
never ``time.time()`` directly. The simulator steps a :class:`VirtualClock` (deterministic, faster than
real time); live runs use :class:`WallClock`. Times are seconds (float) since the clock's own epoch.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float:
        """Current time, s."""
        ...

    def sleep_until(self, t_s: float) -> None:
        """Block (wall clock) or advance (virtual clock) until ``now() >= t_s``."""
        ...


class WallClock:
    """Monotonic wall time, s since construction."""

    def __init__(self) -> None:
        self._t0 = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self._t0

    def sleep_until(self, t_s: float) -> None:
        delay = t_s - self.now()
        if delay > 0:
            time.sleep(delay)


class VirtualClock:
    """A clock that only moves when told to. Thread-safe reads; one writer (the simulation loop)."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._t = float(start_s)
        self._lock = threading.Lock()

    def now(self) -> float:
        with self._lock:
            return self._t

    def advance(self, dt_s: float) -> float:
        if dt_s < 0:
            raise ValueError(f"a virtual clock cannot go back (dt={dt_s} s)")
        with self._lock:
            self._t += dt_s
            return self._t

    def set(self, t_s: float) -> None:
        with self._lock:
            if t_s < self._t:
                raise ValueError(f"a virtual clock cannot go back ({t_s} < {self._t})")
            self._t = float(t_s)

    def sleep_until(self, t_s: float) -> None:
        # Nobody else advances a virtual clock in lock-step runs, so "sleeping" means jumping.
        with self._lock:
            if t_s > self._t:
                self._t = float(t_s)
