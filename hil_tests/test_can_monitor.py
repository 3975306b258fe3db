"""The CANopen decoder names every service correctly, decodes only the valid bytes of expedited SDO
answers (real drives put garbage after them), learns PDO mappings from the SDO writes it sees, pairs
SDO requests with answers for round-trip times, and flags — never raises on — malformed frames."""

from __future__ import annotations

from pathlib import Path

import pytest

from jointfree.drivers.can_monitor import CanopenDecoder, read_log
from jointfree.errors import DataError

TRACES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real" / "can_traces"


def _d(can_id: int, hexdata: str, ts: float | None = None, dec: CanopenDecoder | None = None, **kw: bool):  # type: ignore[no-untyped-def]
    return (dec or CanopenDecoder()).decode(can_id, bytes.fromhex(hexdata), ts, **kw)


@pytest.mark.parametrize(
    ("can_id", "data", "service", "text"),
    [
        (0x000, "01 00", "NMT", "NMT start (operational) → all nodes"),
        (0x000, "80 05", "NMT", "NMT enter pre-operational → node 5"),
        (0x080, "", "SYNC", "SYNC"),
        (0x080, "07", "SYNC", "SYNC counter 7"),
        (0x705, "7F", "HEARTBEAT", "node 5: heartbeat pre-operational"),
        (0x705, "85", "HEARTBEAT", "node 5: heartbeat operational"),  # toggle bit of node guarding masked
        (0x085, "00 00 00 00 00 00 00 00", "EMCY", "node 5: EMCY error reset / no error"),
        (0x185, "27 02", "TPDO1", "node 5: TPDO1 statusword 0x0227 = OPERATION_ENABLED"),
        (
            0x205,
            "0F 00 9C FF FF FF",
            "RPDO1",
            "node 5: RPDO1 controlword 0x000F = ENABLE_OPERATION, target velocity -100 (0xFFFFFF9C)",
        ),
        (0x605, "40 00 10 00 00 00 00 00", "SDO-request", "node 5: SDO read 0x1000:0 device type"),
        (0x7E5, "04 01 00 00 00 00 00 00", "LSS", "LSS request"),
        (0x123, "00", "UNKNOWN", "id 0x123: not a CANopen predefined id"),
    ],
)
def test_services(can_id: int, data: str, service: str, text: str) -> None:
    d = _d(can_id, data)
    assert (d.service, d.text, d.problem) == (service, text, "")


def test_emcy_fields() -> None:
    d = _d(0x083, "10 23 01 AA BB 00 00 00")
    assert d.fields["code"] == 0x2310 and d.fields["register"] == 1 and d.fields["description"] == "Current"
    assert d.fields["data"] == "aabb000000"


def test_expedited_answer_garbage_is_ignored_not_decoded() -> None:
    # Real drive (ros_canopen #259): statusword answer 4B 41 60 00 18 02 8F AF → 2 valid bytes.
    d = _d(0x583, "4B 41 60 00 18 02 8F AF")
    assert (
        d.fields["value"] == 0x0218 and d.fields["state"] == "FAULT" and d.fields["ignored_bytes"] == "8f af"
    )
    one = _d(0x583, "4F 61 60 00 01 BC 00 8F")  # 1 valid byte
    assert one.fields["value"] == 1 and "profile position" in one.text
    signed = _d(0x583, "4F 60 60 00 FD 00 00 00")  # modes of operation is INTEGER8: -3
    assert signed.fields["value"] == -3
    unsized = _d(0x583, "42 00 10 00 92 01 02 00")  # expedited without size: all 4 bytes
    assert unsized.fields["value"] == 0x00020192


def test_sdo_abort_and_segmented() -> None:
    a = _d(0x583, "80 FF 60 00 00 00 02 06")
    assert a.fields["abort_code"] == 0x06020000 and "Object does not exist" in a.text
    seg = _d(0x583, "41 08 10 00 0C 00 00 00")
    assert "segmented, 12 bytes" in seg.text


def test_learned_mapping_decodes_later_pdos() -> None:
    dec = CanopenDecoder()
    for frame in (
        "2F 01 1A 00 00 00 00 00",
        "23 01 1A 01 20 00 64 60",
        "23 01 1A 02 20 00 6C 60",
        "2F 01 1A 00 02 00 00 00",
    ):
        dec.decode(0x603, bytes.fromhex(frame))
    d = dec.decode(0x283, bytes.fromhex("3D 0D 00 00 F6 FF FF FF"))
    assert d.fields == {"position actual value": 3389, "velocity actual value": -10}


def test_round_trips_pair_requests_with_their_answer() -> None:
    dec = CanopenDecoder()
    dec.decode(0x603, bytes.fromhex("40 41 60 00 00 00 00 00"), 1.000)
    dec.decode(0x583, bytes.fromhex("4B 41 60 00 37 02 00 00"), 1.004)
    dec.decode(0x583, bytes.fromhex("4B 41 60 00 37 02 00 00"), 1.010)  # unsolicited: not paired
    assert dec.sdo_round_trips_s == pytest.approx([0.004])


@pytest.mark.parametrize(
    ("can_id", "data"),
    [(0x000, "01"), (0x080, "00 01"), (0x083, "10 23"), (0x603, "40 41"), (0x705, "05 05")],
)
def test_malformed_frames_are_flagged_not_raised(can_id: int, data: str) -> None:
    d = _d(can_id, data)
    assert d.problem


def test_a_pdo_shorter_than_its_learned_mapping_is_flagged() -> None:
    dec = CanopenDecoder()
    dec.decode(0x605, bytes.fromhex("23 00 1A 01 10 00 41 60"))  # TPDO1 entry 1 = statusword (16 bits)
    dec.decode(0x605, bytes.fromhex("2F 00 1A 00 01 00 00 00"))
    assert "mapping needs 2" in dec.decode(0x185, b"\x27").problem
    # Without a known mapping a 1-byte TPDO is not wrong, just undecoded.
    assert CanopenDecoder().decode(0x185, b"\x27").problem == ""


def test_error_and_remote_frames() -> None:
    assert _d(0x000, "", is_error=True).service == "ERROR-FRAME"
    assert _d(0x705, "", is_remote=True).service == "GUARD"
    assert "remote request" in _d(0x285, "", is_remote=True).text


def test_real_traces_read_and_decode_without_problems() -> None:
    if not TRACES.is_dir():
        pytest.skip(f"real traces not found at {TRACES}")
    total = 0
    for name in (
        "machinekit_issue589_maxon_epos_enable.csv",
        "ros_canopen_issue259_turn4_candump_td.txt",
        "ros_canopen_issue259_turn6_candump_ta.txt",
    ):
        dec = CanopenDecoder()
        frames = list(read_log(TRACES / name))
        for f in frames:
            assert dec.decode(f.can_id, f.data, f.timestamp_s).problem == ""
        total += len(frames)
    assert total == 9 + 15 + 14


def test_unreadable_logs_are_data_errors(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="no such file"):
        list(read_log(tmp_path / "none.log"))
    bad = tmp_path / "x.csv"
    bad.write_text("can_id,data_hex\n0xZZ,00\n")
    with pytest.raises(DataError, match="row 2"):
        list(read_log(bad))
    odd = tmp_path / "x.xyz"
    odd.write_text("hello")
    with pytest.raises(DataError, match="python-can"):
        list(read_log(odd))
