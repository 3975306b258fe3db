"""CAN bus load of one control cycle, and the highest cycle rate a bitrate allows.

A classical CAN 2.0A data frame with an 11-bit identifier and ``n`` data bytes takes 44 + 8n bits plus
3 bits of intermission; bit stuffing adds up to ⌊(34 + 8n − 1)/4⌋ bits in the worst case (the 34
stuffable header bits and the data). One control cycle of a velocity-servo CiA 402 bank is one SYNC
(0 bytes), one RPDO per drive (controlword 2 B + target velocity 4 B = 6 B) and, when the drives send
their statusword on SYNC, one 2-byte TPDO per drive.
"""

from __future__ import annotations

from dataclasses import dataclass


def frame_bits(n_data_bytes: int, *, worst_case_stuffing: bool = True) -> int:
    """Bits on the wire for one standard-identifier data frame, intermission included."""
    if not 0 <= n_data_bytes <= 8:
        raise ValueError(f"a classical CAN frame carries 0–8 data bytes, not {n_data_bytes}")
    bits = 44 + 8 * n_data_bytes + 3
    if worst_case_stuffing:
        bits += (34 + 8 * n_data_bytes - 1) // 4
    return bits


@dataclass(frozen=True)
class CycleLoad:
    """Bits per control cycle and the resulting limits at a bitrate."""

    n_drives: int
    bits_per_cycle: int
    frames_per_cycle: int

    def max_cycle_rate_hz(self, bitrate: float) -> float:
        """Cycles per second that saturate the bus (100 % load)."""
        return bitrate / self.bits_per_cycle

    def load_at(self, rate_hz: float, bitrate: float) -> float:
        """Bus load (0–1) at a cycle rate."""
        return rate_hz * self.bits_per_cycle / bitrate


def velocity_cycle_load(
    n_drives: int, *, rpdo_bytes: int = 6, tpdo_bytes: int = 0, worst_case_stuffing: bool = True
) -> CycleLoad:
    """Load of one SYNC + ``n_drives`` RPDOs (+ optional statusword TPDOs) per cycle."""
    bits = frame_bits(0, worst_case_stuffing=worst_case_stuffing)
    bits += n_drives * frame_bits(rpdo_bytes, worst_case_stuffing=worst_case_stuffing)
    frames = 1 + n_drives
    if tpdo_bytes:
        bits += n_drives * frame_bits(tpdo_bytes, worst_case_stuffing=worst_case_stuffing)
        frames += n_drives
    return CycleLoad(n_drives=n_drives, bits_per_cycle=bits, frames_per_cycle=frames)
