"""The bus-load arithmetic matches the CAN frame format and the issue's "about 1.4 kHz" figure."""

from __future__ import annotations

import pytest

from jointfree.busload import frame_bits, velocity_cycle_load


def test_frame_bits_without_stuffing_is_47_plus_8_per_byte() -> None:
    assert frame_bits(0, worst_case_stuffing=False) == 47
    assert frame_bits(8, worst_case_stuffing=False) == 111


def test_worst_case_stuffing_of_an_8_byte_frame_is_24_bits() -> None:
    assert frame_bits(8) - frame_bits(8, worst_case_stuffing=False) == 24


def test_sync_plus_six_rpdos_fit_about_1_4_khz_at_1_mbit() -> None:
    load = velocity_cycle_load(6)
    assert load.frames_per_cycle == 7
    # Between no stuffing and worst-case stuffing: 1.34–1.62 kHz; the issue quotes ~1.4 kHz.
    nominal = velocity_cycle_load(6, worst_case_stuffing=False).max_cycle_rate_hz(1e6)
    assert 1300 < load.max_cycle_rate_hz(1e6) < 1400 < nominal < 1700


def test_statusword_tpdos_lower_the_rate_and_half_bitrate_halves_it() -> None:
    with_tpdo = velocity_cycle_load(4, tpdo_bytes=2)
    without = velocity_cycle_load(4)
    assert with_tpdo.max_cycle_rate_hz(1e6) < without.max_cycle_rate_hz(1e6)
    assert without.max_cycle_rate_hz(5e5) == pytest.approx(without.max_cycle_rate_hz(1e6) / 2)


def test_more_than_eight_bytes_is_refused() -> None:
    with pytest.raises(ValueError, match="0–8"):
        frame_bits(9)
