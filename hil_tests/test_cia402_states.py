"""The CiA 402 tables: every statusword state and controlword command decodes as the standard says,
every transition of the table is what a compliant drive does, the master's next_command reaches its
target from every state, and the statuswords observed on real drives decode to the posters' states."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from jointfree.drivers import cia402
from jointfree.drivers.cia402 import (
    TRANSITIONS,
    Command,
    State,
    apply_controlword,
    decode_controlword,
    next_command,
)

TRACES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real" / "can_traces"


@pytest.mark.parametrize(
    ("statusword", "state"),
    [
        (0x0000, State.NOT_READY_TO_SWITCH_ON),
        (0x0040, State.SWITCH_ON_DISABLED),
        (0x0021, State.READY_TO_SWITCH_ON),
        (0x0023, State.SWITCHED_ON),
        (0x0027, State.OPERATION_ENABLED),
        (0x0007, State.QUICK_STOP_ACTIVE),
        (0x000F, State.FAULT_REACTION_ACTIVE),
        (0x0008, State.FAULT),
        # bits outside the state mask (voltage, warning, remote, target reached, mode bits) do not matter
        (0xFFB0 | 0x27, State.OPERATION_ENABLED),
        (0x0250, State.SWITCH_ON_DISABLED),
    ],
)
def test_statusword_decodes_to_its_state(statusword: int, state: State) -> None:
    assert cia402.decode_state(statusword) is state


def test_statusword_matching_no_state_is_none() -> None:
    assert cia402.decode_state(0x0001) is None  # ready-to-switch-on bit alone, quick-stop bit clear
    assert cia402.decode_statusword(0x0001).state_name == "UNKNOWN"


def test_statusword_bits() -> None:
    b = cia402.decode_statusword(0x1EB7)
    assert b.state is State.OPERATION_ENABLED
    assert (b.voltage_enabled, b.warning, b.remote, b.target_reached, b.internal_limit_active, b.mode_bit12, b.mode_bit13) == (
        True, True, True, True, True, True, False,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("controlword", "command"),
    [
        (0x0006, Command.SHUTDOWN),
        (0x000E, Command.SHUTDOWN),
        (0x0007, Command.SWITCH_ON),
        (0x000F, Command.ENABLE_OPERATION),
        (0x010F, Command.ENABLE_OPERATION),  # halt bit is not part of the command
        (0x0000, Command.DISABLE_VOLTAGE),
        (0x000D, Command.DISABLE_VOLTAGE),  # bit 1 clear wins
        (0x0002, Command.QUICK_STOP),
        (0x000B, Command.QUICK_STOP),
        (0x0080, Command.FAULT_RESET),
    ],
)
def test_controlword_decodes_to_its_command(controlword: int, command: Command) -> None:
    assert decode_controlword(controlword) is command


@pytest.mark.parametrize(
    ("key", "result"),
    sorted(TRANSITIONS.items(), key=lambda kv: (kv[0][0].name, kv[0][1].name)),  # type: ignore[index]
    ids=str,
)
def test_every_transition_of_the_table(key: tuple[State, Command], result: tuple[State, str]) -> None:
    state, command = key
    assert apply_controlword(state, command.controlword, 0x0000) is result[0]


def test_fault_reset_needs_a_rising_edge() -> None:
    assert apply_controlword(State.FAULT, 0x0080, 0x0080) is State.FAULT
    assert apply_controlword(State.FAULT, 0x0080, 0x0000) is State.SWITCH_ON_DISABLED
    assert apply_controlword(State.FAULT, 0x000F, 0x0000) is State.FAULT


def test_commands_without_a_transition_leave_the_state() -> None:
    assert (
        apply_controlword(State.SWITCH_ON_DISABLED, Command.ENABLE_OPERATION.controlword)
        is State.SWITCH_ON_DISABLED
    )
    assert apply_controlword(State.SWITCHED_ON, Command.SWITCH_ON.controlword) is State.SWITCHED_ON
    assert apply_controlword(State.FAULT_REACTION_ACTIVE, 0x0080) is State.FAULT_REACTION_ACTIVE


@pytest.mark.parametrize(
    "target", [State.OPERATION_ENABLED, State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON]
)
@pytest.mark.parametrize(
    "start",
    [s for s in State if s not in (State.NOT_READY_TO_SWITCH_ON, State.FAULT_REACTION_ACTIVE)],
)
def test_next_command_reaches_the_target_from_every_state(start: State, target: State) -> None:
    state, previous = start, 0x0000
    for _ in range(6):
        cmd = next_command(state, target)
        if cmd is None:
            break
        state, previous = apply_controlword(state, cmd.controlword, previous), cmd.controlword
    if start is State.FAULT and target is not State.OPERATION_ENABLED:
        assert state is State.FAULT  # the master never resets a fault on its way to "off"
    else:
        assert state is target


def test_next_command_refuses_states_that_cannot_be_entered() -> None:
    with pytest.raises(ValueError, match="FAULT"):
        next_command(State.OPERATION_ENABLED, State.FAULT)


def test_real_drive_statuswords_decode_to_the_posters_states() -> None:
    path = TRACES / "real_cia402_statusword_observations.csv"
    if not path.is_file():
        pytest.skip(f"real observations not found at {path}")
    expected = {
        "Switch on disabled": State.SWITCH_ON_DISABLED,
        "Ready to switch on": State.READY_TO_SWITCH_ON,
        "Switched on": State.SWITCHED_ON,
        "Operation enabled": State.OPERATION_ENABLED,
        "Statusword (fault)": State.FAULT,
        "Statusword (switch on disabled)": State.SWITCH_ON_DISABLED,
        "drive is enabled (stepper still movable by hand)": State.OPERATION_ENABLED,
        "poster: warning in status word": State.OPERATION_ENABLED,
    }
    checked = 0
    with path.open(newline="") as fh:
        rows = csv.DictReader(line for line in fh if not line.startswith("#"))
        for row in rows:
            if row["object"] != "0x6041":
                continue
            sw = int(row["value_hex"], 16)
            decoding = row["poster_decoding"]
            want = expected.get(decoding) or (State.FAULT if decoding.startswith("Fault") else None)
            assert want is not None, decoding
            assert cia402.decode_state(sw) is want, (row["value_hex"], decoding)
            checked += 1
    assert checked == 9
    assert cia402.decode_statusword(0x12B7).warning  # the Elmo "warning in status word"
