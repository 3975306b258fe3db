"""The ZLAC8015D register map reproduces the vendor's example frames byte for byte: every request of
the manual is re-encoded from its meaning with pymodbus' RTU framer and compared, every response is
decoded; the map states its register base and refuses what it must."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from pymodbus.framer import FramerRTU
from pymodbus.pdu import DecodePDU

from jointfree.config import load_toml
from jointfree.drivers.modbus_map import load_register_map, register_map_from_section
from jointfree.errors import ConfigError, DriveFault

FRAMES = (
    Path(__file__).resolve().parents[1].parent
    / "shared"
    / "data"
    / "real"
    / "zlac8015d"
    / "zlac8015d_vendor_example_frames.csv"
)


@pytest.fixture(scope="module")
def rows() -> list[dict[str, str]]:
    if not FRAMES.is_file():
        pytest.skip(f"vendor frames not found at {FRAMES}")
    with FRAMES.open(encoding="utf-8", newline="") as fh:
        return list(csv.DictReader(fh))


def _names_at(m, address: int, count: int) -> list[str]:  # type: ignore[no-untyped-def]
    by_addr = {r.address: r for r in m.registers.values()}
    names, a = [], address
    while a < address + count:
        r = by_addr[a]
        names.append(r.name)
        a += r.count
    return names


def test_every_vendor_request_is_reencoded_byte_exact(rows) -> None:  # type: ignore[no-untyped-def]
    m = load_register_map("zlac8015d")
    server_side = FramerRTU(DecodePDU(is_server=True))
    client_side = FramerRTU(DecodePDU(is_server=False))
    n = 0
    for row in rows:
        if row["direction"] != "request":
            continue
        frame = bytes.fromhex(row["frame_hex"])
        unit = int(row["slave"])
        _, pdu = server_side.handleFrame(frame, 0, 0)
        assert pdu is not None, row
        names = _names_at(m, pdu.address, len(pdu.registers))
        # The meaning of the frame, in the map's own terms (signed where the register is signed)…
        values, i = [], 0
        for name in names:
            count = m.reg(name).count
            values.append(m.decode(name, pdu.registers[i : i + count]))
            i += count
        if row["value_i16"]:
            assert values == [int(row["value_i16"] if m.reg(names[0]).type == "i16" else row["value_u16"])]
        # …re-encoded by the map, framed by pymodbus, must be the vendor's bytes.
        if len(names) == 1:
            req = m.write_request(unit, names[0], values[0])
        else:
            req = m.write_block_request(unit, names, values)
        assert client_side.buildFrame(req) == frame, row["description_zh"]
        n += 1
    assert n >= 55


def test_signed_and_32_bit_values_from_the_manual(rows) -> None:  # type: ignore[no-untyped-def]
    m = load_register_map("zlac8015d")
    f = FramerRTU(DecodePDU(is_server=False))
    assert (
        f.buildFrame(m.write_request(1, "target_velocity_left", -100)).hex(" ") == "01 06 20 88 ff 9c 43 b9"
    )
    both = m.write_block_request(1, ["target_velocity_left", "target_velocity_right"], [-100, -100])
    assert f.buildFrame(both).hex(" ") == "01 10 20 88 00 02 04 ff 9c ff 9c d2 0b"
    assert (
        f.buildFrame(m.write_request(1, "target_position_left", -20480)).hex(" ")
        == "01 10 20 8a 00 02 04 ff ff b0 00 97 95"
    )
    assert (
        f.buildFrame(m.write_request(1, "target_position_right", 20480)).hex(" ")
        == "01 10 20 8c 00 02 04 00 00 50 00 5e 5b"
    )
    # §2.3: encoder lines 1024 and Hall offset 0 in one FC 16.
    blk = m.write_block_request(1, ["encoder_lines_left", "hall_offset_left"], [1024, 0])
    assert f.buildFrame(blk).hex(" ") == "01 10 20 30 00 02 04 04 00 00 00 68 4a"


def test_every_vendor_response_decodes(rows) -> None:  # type: ignore[no-untyped-def]
    client_side = FramerRTU(DecodePDU(is_server=False))
    requests = {}
    for row in rows:
        frame = bytes.fromhex(row["frame_hex"])
        if row["direction"] == "request":
            requests[row["line"], row["register"]] = frame
            continue
        used, pdu = client_side.handleFrame(frame, int(row["slave"]), 0)
        assert pdu is not None and used == len(frame), row
        assert pdu.address == int(row["register"], 16)
        if pdu.function_code == 6:
            assert pdu.registers == [int(row["value_u16"])]
        else:
            assert pdu.function_code == 16 and pdu.count == 2


def test_read_example_of_the_manual_decodes_to_signed_tenths_of_rpm() -> None:
    # §2.1: read 0x20AB count 2 → 00 64 00 64 (10 r/min both). The bank itself never sends this read.
    m = load_register_map("zlac8015d")
    f = FramerRTU(DecodePDU(is_server=False))
    _, pdu = f.handleFrame(bytes.fromhex("01 03 04 00 64 00 64 BA 07"), 1, 0)
    assert pdu is not None
    assert [m.decode("velocity_feedback_left", [w]) for w in pdu.registers] == [100, 100]  # 0.1 r/min units
    with pytest.raises(DriveFault, match="feedback"):
        m.read_request(1, "velocity_feedback_left", "velocity_feedback_right")
    with pytest.raises(DriveFault, match="feedback"):
        m.read_request(1, "motor_status", "velocity_feedback_left")
    assert f.buildFrame(m.read_request(1, "fault_left", "fault_right")).hex(" ") == "01 03 20 a5 00 02 df e8"


def test_the_manuals_0x2031_stop_is_not_how_the_map_stops(rows) -> None:  # type: ignore[no-untyped-def]
    m = load_register_map("zlac8015d")
    stops = {
        bytes.fromhex(r["frame_hex"])
        for r in rows
        if r["direction"] == "request" and r["description_zh"] == "停机"
    }
    ours = FramerRTU(DecodePDU(is_server=False)).buildFrame(m.write_request(1, "control", m.command("stop")))
    assert ours in stops and ours.hex(" ") == "01 06 20 0e 00 07 a2 0b"
    assert bytes.fromhex("01 06 20 31 00 07 92 07") in stops  # the documentation error, kept visible


def test_register_base_is_explicit_and_applied(tmp_path: Path) -> None:
    src = (Path(__file__).resolve().parents[1] / "configs" / "drives" / "zlac8015d.toml").read_text(
        encoding="utf-8"
    )
    one = tmp_path / "one.toml"
    # The same map written with 1-based register numbers: every address + 1, base 1.
    import re

    shifted = re.sub(r"address = 0x([0-9A-Fa-f]+)", lambda mm: f"address = 0x{int(mm[1], 16) + 1:04X}", src)
    one.write_text(shifted.replace("register_base = 0", "register_base = 1"), encoding="utf-8")
    m0, m1 = load_register_map("zlac8015d"), register_map_from_section(load_toml(one))
    assert {n: r.address for n, r in m0.registers.items()} == {n: r.address for n, r in m1.registers.items()}
    missing = tmp_path / "nobase.toml"
    missing.write_text(src.replace("register_base = 0\n", ""), encoding="utf-8")
    with pytest.raises(ConfigError, match="register_base: missing"):
        register_map_from_section(load_toml(missing))
    overlap = tmp_path / "overlap.toml"
    overlap.write_text(src.replace("address = 0x2089", "address = 0x2088"), encoding="utf-8")
    with pytest.raises(ConfigError, match="overlap"):
        register_map_from_section(load_toml(overlap))


def test_out_of_range_and_read_only_writes_are_refused() -> None:
    m = load_register_map("zlac8015d")
    with pytest.raises(DriveFault, match="out of range"):
        m.write_request(1, "target_velocity_left", 40000)
    with pytest.raises(DriveFault, match="read-only"):
        m.write_request(1, "fault_left", 0)
    with pytest.raises(ConfigError, match="no such register"):
        m.reg("nope")
    assert m.fault_text(0x0005) == "over-voltage, over-current"
