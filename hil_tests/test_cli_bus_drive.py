"""``jointfree bus scan|monitor`` and ``jointfree drive status|enable|disable|jog`` work against the
simulator's CiA 402 drives on a virtual bus (same process), decode the real CAN traces, and turn every
bad input into one clear error line (exit 2) without moving anything."""

from __future__ import annotations

import itertools
import json
import time
from pathlib import Path

import can
import canopen
import pytest

from jointfree.cli import main
from jointfree.clock import VirtualClock
from jointfree.drivers.canopen_bank import load_drive_type
from jointfree.drivers.cia402 import State
from jointfree.sim_backends.cia402_drive import SimulatedCia402Drive

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
_channels = itertools.count()


class _Feed(can.Listener):
    def __init__(self, drives: list[SimulatedCia402Drive]) -> None:
        self.drives = drives

    def on_message_received(self, msg: can.Message) -> None:
        for d in self.drives:
            d.on_frame(msg.arbitration_id, bytes(msg.data), msg.is_remote_frame)


@pytest.fixture
def sim_bus():
    """(channel, drives): simulated drives 1 and 2 (shipped dictionary) on a fresh virtual channel."""
    channel = f"jf_cli_{next(_channels)}"
    bus = can.Bus(interface="virtual", channel=channel)
    net = canopen.Network(bus)
    clock = VirtualClock()
    scaling = load_drive_type("jointfree_sim").scaling
    drives = [SimulatedCia402Drive(i, clock=clock, scaling=scaling) for i in (1, 2)]
    for d in drives:
        d.attach(net)
    notifier = can.Notifier(bus, [_Feed(drives)], timeout=0.05)
    for d in drives:
        d.boot()
    yield channel, drives
    notifier.stop()
    bus.shutdown()


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_bus_scan_finds_the_nodes_and_their_dictionary(sim_bus, capsys) -> None:  # type: ignore[no-untyped-def]
    channel, _ = sim_bus
    rc, out, _ = _run(
        capsys, "bus", "scan", "--interface", "virtual", "--channel", channel, "--timeout", "0.3", "--json"
    )
    assert rc == 0
    res = json.loads(out)
    assert [n["node"] for n in res["nodes"]] == [1, 2]
    n1 = res["nodes"][0]
    assert n1["profile"] == 402 and n1["product"] == 0x4A460402
    assert any(
        Path(m["file"]).name == "jointfree_cia402_velocity.eds" and "jointfree_sim" in m["drive_types"]
        for m in n1["matches"]
    )


def test_bus_scan_of_an_empty_bus_says_so(capsys) -> None:  # type: ignore[no-untyped-def]
    rc, out, _ = _run(
        capsys, "bus", "scan", "--interface", "virtual", "--channel", "jf_cli_empty", "--timeout", "0.1"
    )
    assert rc == 1 and "no node answered" in out


def test_drive_status_reads_state_and_identity(sim_bus, capsys) -> None:  # type: ignore[no-untyped-def]
    channel, drives = sim_bus
    rc, out, _ = _run(
        capsys,
        "drive",
        "status",
        "--node",
        "2",
        "--drive",
        "jointfree_sim",
        "--interface",
        "virtual",
        "--channel",
        channel,
        "--json",
    )
    assert rc == 0
    res = json.loads(out)
    assert res["state"] == "SWITCH_ON_DISABLED" and res["device_type"].startswith("0x00020192")
    assert drives[1].forbidden_reads == []


def test_drive_enable_then_disable(sim_bus, capsys) -> None:  # type: ignore[no-untyped-def]
    channel, drives = sim_bus
    rc, out, _ = _run(
        capsys,
        "drive",
        "enable",
        "--node",
        "1",
        "--drive",
        "jointfree_sim",
        "--interface",
        "virtual",
        "--channel",
        channel,
        "--json",
    )
    assert rc == 0
    res = json.loads(out)
    assert res["enabled"]["state"] == "OPERATION_ENABLED"
    assert res["after_disable"]["state"] == "SWITCH_ON_DISABLED"
    assert drives[0].state is State.SWITCH_ON_DISABLED and drives[1].state is State.SWITCH_ON_DISABLED


def test_drive_jog_runs_at_the_commanded_speed_then_stops(sim_bus, capsys) -> None:  # type: ignore[no-untyped-def]
    channel, drives = sim_bus
    seen: list[int] = []
    drives[0].node.add_write_callback(
        lambda index, subindex, od, data: (
            seen.append(int.from_bytes(data, "little", signed=True)) if index == 0x60FF else None
        )
    )
    rc, out, _ = _run(
        capsys,
        "drive", "jog", "--node", "1", "--drive", "jointfree_sim", "--velocity", "0.005", "--duration", "0.2",
        "--interface", "virtual", "--channel", channel, "--json",
    )  # fmt: skip
    assert rc == 0
    res = json.loads(out)
    # 5 mm/s on a 5 mm lead screw = 1 rev/s = 60 r/min at the screw, × the 26:1 gearhead at the motor.
    assert res["drive_raw"] == 60 * 26 and 60 * 26 in seen
    assert res["after"]["state"] == "SWITCH_ON_DISABLED" and drives[0].state is State.SWITCH_ON_DISABLED
    assert seen[-1] == 0  # halted before disabling
    # The other node was never started (NMT is per node), so it ignored every SYNC.
    assert drives[1].sync_count == 0 and drives[1].state is State.SWITCH_ON_DISABLED


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ((), "--duration"),  # no duration: refused by the parser
        (("--duration", "0.2", "--velocity", "0.5"), "exceeds the cap 0.02"),
        (("--duration", "0"), "--duration"),
        (("--duration", "3600"), "--duration"),
    ],
)
def test_jog_refusals_move_nothing(sim_bus, capsys, extra, message) -> None:  # type: ignore[no-untyped-def]
    channel, drives = sim_bus
    argv = [
        "drive",
        "jog",
        "--node",
        "1",
        "--drive",
        "jointfree_sim",
        "--interface",
        "virtual",
        "--channel",
        channel,
    ]
    if "--velocity" not in extra:
        argv += ["--velocity", "0.005"]
    try:
        rc = main([*argv, *extra])
    except SystemExit as exc:  # argparse's own refusal
        rc = int(exc.code or 0)
    _, err = capsys.readouterr()
    assert rc == 2 and message in err and "Traceback" not in err
    time.sleep(0.05)
    assert drives[0].sync_count == 0 and drives[0].state is State.SWITCH_ON_DISABLED


def test_unknown_node_is_one_error_line(sim_bus, capsys) -> None:  # type: ignore[no-untyped-def]
    channel, _ = sim_bus
    rc, _, err = _run(
        capsys,
        "drive", "status", "--node", "9", "--drive", "jointfree_sim", "--sdo-timeout", "0.05",
        "--interface", "virtual", "--channel", channel,
    )  # fmt: skip
    assert rc == 2 and "node 9" in err and len(err.strip().splitlines()) == 1


def test_unknown_drive_type_and_bad_interface_are_clear_errors(capsys) -> None:  # type: ignore[no-untyped-def]
    rc, _, err = _run(
        capsys,
        "drive",
        "status",
        "--node",
        "1",
        "--drive",
        "no_such_drive",
        "--interface",
        "virtual",
        "--channel",
        "x",
    )
    assert rc == 2 and "no_such_drive" in err
    rc, _, err = _run(capsys, "bus", "scan", "--interface", "no_such_interface", "--channel", "x")
    assert rc == 2 and "cannot open CAN bus" in err


def test_monitor_decodes_the_real_traces(capsys) -> None:  # type: ignore[no-untyped-def]
    traces = REAL / "can_traces"
    if not traces.is_dir():
        pytest.skip(f"real traces not found at {traces}")
    rc, out, _ = _run(
        capsys, "bus", "monitor", "--log", str(traces / "ros_canopen_issue259_turn4_candump_td.txt"), "--json"
    )
    assert rc == 0
    res = json.loads(out)
    texts = [f["text"] for f in res["frames"]]
    assert texts[0] == "NMT reset communication → node 3"
    sw = next(
        f for f in res["frames"] if f["service"] == "SDO-response" and f["fields"].get("index") == 0x6041
    )
    # Real drive: 4B 41 60 00 18 02 8F AF — two valid bytes, garbage after them.
    assert (
        sw["fields"]["value"] == 0x0218
        and sw["fields"]["state"] == "FAULT"
        and sw["fields"]["ignored_bytes"] == "8f af"
    )
    mode = next(
        f for f in res["frames"] if f["fields"].get("index") == 0x6061 and f["service"] == "SDO-response"
    )
    assert mode["fields"]["value"] == 1
    s = res["summary"]
    assert s["counts"]["EMCY"] == 2 and s["counts"]["HEARTBEAT"] == 1
    assert s["sdo_round_trip_min_s"] >= 0.0026 and s["sdo_round_trip_max_s"] <= 0.0065
    rc, out, _ = _run(
        capsys, "bus", "monitor", "--log", str(traces / "ros_canopen_issue259_turn6_candump_ta.txt"), "--json"
    )
    s6 = json.loads(out)["summary"]
    assert 0.0026 <= s6["sdo_round_trip_min_s"] < s6["sdo_round_trip_max_s"] <= 0.0065
    rc, out, _ = _run(
        capsys, "bus", "monitor", "--log", str(traces / "machinekit_issue589_maxon_epos_enable.csv"), "--json"
    )
    states = [f["fields"].get("state") for f in json.loads(out)["frames"] if f["service"] == "TPDO1"]
    assert states == ["SWITCH_ON_DISABLED", "READY_TO_SWITCH_ON", "SWITCHED_ON", "OPERATION_ENABLED"]


@pytest.mark.parametrize("suffix", [".log", ".asc", ".csv", ".trc"])
def test_monitor_reads_python_can_log_formats(tmp_path, capsys, suffix) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / f"bus{suffix}"
    frames = [
        (0x000, b"\x01\x00"),
        (0x080, b""),
        (0x201, b"\x0f\x00\x3c\x00\x00\x00"),
        (0x181, b"\x37\x02"),
        (0x701, b"\x05"),
        (0x081, b"\x10\x23\x01\x00\x00\x00\x00\x00"),
    ]
    with can.Logger(str(path)) as log:
        for i, (cid, data) in enumerate(frames):
            log(
                can.Message(
                    timestamp=100.0 + i * 0.001,
                    arbitration_id=cid,
                    data=data,
                    is_extended_id=False,
                    channel="vcan0",
                )
            )
    rc, out, _ = _run(capsys, "bus", "monitor", "--log", str(path), "--json")
    assert rc == 0
    res = json.loads(out)
    assert [f["service"] for f in res["frames"]] == ["NMT", "SYNC", "RPDO1", "TPDO1", "HEARTBEAT", "EMCY"]
    rpdo = res["frames"][2]["fields"]
    assert rpdo["controlword"] == 0x000F and rpdo["target velocity"] == 60
    assert res["frames"][3]["fields"]["state"] == "OPERATION_ENABLED"


def test_monitor_flags_malformed_frames_and_rejects_garbage_logs(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "odd.txt"
    path.write_text(
        "(0.0) 000 [1] 01\n(0.1) 603 [3] 40 41 60\n(0.2) 083 [2] 10 23\n(0.3) 7FF [8] 00 00 00 00 00 00 00 00\n"
    )
    rc, out, _ = _run(capsys, "bus", "monitor", "--log", str(path), "--json")
    assert rc == 0
    res = json.loads(out)
    assert [bool(f["problem"]) for f in res["frames"]] == [True, True, True, False]
    bad = tmp_path / "bad.txt"
    bad.write_text("(0.0) 603 [8] 40 41\n")
    rc, _, err = _run(capsys, "bus", "monitor", "--log", str(bad))
    assert rc == 2 and "line 1" in err


def test_monitor_live_virtual_bus_and_save(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    import threading

    channel = f"jf_cli_live_{next(_channels)}"
    saved = tmp_path / "capture.log"
    tx = can.Bus(interface="virtual", channel=channel)
    stop = threading.Event()

    def talk() -> None:
        time.sleep(0.15)  # let the monitor open its bus first
        while not stop.is_set():
            tx.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
            tx.send(can.Message(arbitration_id=0x181, data=b"\x37\x02", is_extended_id=False))
            time.sleep(0.01)

    t = threading.Thread(target=talk)
    t.start()
    try:
        rc, out, _ = _run(
            capsys, "bus", "monitor", "--interface", "virtual", "--channel", channel, "--count", "6", "--duration", "5",
            "--save", str(saved), "--json",
        )  # fmt: skip
    finally:
        stop.set()
        t.join()
        tx.shutdown()
    assert rc == 0
    res = json.loads(out)
    assert [f["service"] for f in res["frames"]] == ["SYNC", "TPDO1"] * 3
    rc, out, _ = _run(capsys, "bus", "monitor", "--log", str(saved), "--json")
    assert [f["service"] for f in json.loads(out)["frames"]] == ["SYNC", "TPDO1"] * 3
