"""The CiA 402 (IEC 61800-7-201) drive state machine: statusword decoding, controlword commands, transitions.

Written as tables rather than string states (compare ``canopen.profiles.p402.State402``): a state is an
:class:`State` enum member whose value is the statusword (mask, value) pair; a command is a
:class:`Command` with its controlword value and the bits that define it; :data:`TRANSITIONS` is the
standard's transition table (numbers as in CiA 402-2 figure "state machine"), used both by the master
(:func:`next_command`, which command moves a drive one step toward a target state) and by the simulated
drive (:func:`apply_controlword`, what a compliant drive does on a controlword). Nothing here does I/O.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

# Object indices of CiA 402 velocity control (and the ones this project must never read).
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
MODES_OF_OPERATION = 0x6060
MODES_OF_OPERATION_DISPLAY = 0x6061
PROFILE_ACCELERATION = 0x6083
PROFILE_DECELERATION = 0x6084
QUICK_STOP_DECELERATION = 0x6085
QUICK_STOP_OPTION_CODE = 0x605A
TARGET_VELOCITY = 0x60FF
SUPPORTED_DRIVE_MODES = 0x6502
ERROR_CODE = 0x603F
# Position demand/actual and velocity sensor/actual values: there are no encoders in this design.
FORBIDDEN_READS = (0x6063, 0x6064, 0x6069, 0x606C)

MODE_PROFILE_VELOCITY = 3
MODE_CYCLIC_SYNC_VELOCITY = 9
# 0x6502 bit for each mode (bit = mode − 1 for modes 1…10).
SUPPORTED_MODE_BIT = {MODE_PROFILE_VELOCITY: 1 << 2, MODE_CYCLIC_SYNC_VELOCITY: 1 << 8}


class State(enum.Enum):
    """Drive states; the value is the statusword (mask, value) that identifies each (CiA 402-2 table 30)."""

    NOT_READY_TO_SWITCH_ON = (0x4F, 0x00)
    SWITCH_ON_DISABLED = (0x4F, 0x40)
    READY_TO_SWITCH_ON = (0x6F, 0x21)
    SWITCHED_ON = (0x6F, 0x23)
    OPERATION_ENABLED = (0x6F, 0x27)
    QUICK_STOP_ACTIVE = (0x6F, 0x07)
    FAULT_REACTION_ACTIVE = (0x4F, 0x0F)
    FAULT = (0x4F, 0x08)

    @property
    def mask(self) -> int:
        return self.value[0]

    @property
    def bits(self) -> int:
        return self.value[1]

    @property
    def is_fault(self) -> bool:
        return self in (State.FAULT, State.FAULT_REACTION_ACTIVE)

    @property
    def statusword(self) -> int:
        """A canonical statusword for this state (what a simulated drive reports, bits 0–6 only)."""
        return self.bits


def decode_state(statusword: int) -> State | None:
    """The drive state encoded in a statusword, or None when the bits match no state (a bad frame)."""
    sw = int(statusword) & 0xFFFF
    for state in State:
        if sw & state.mask == state.bits:
            return state
    return None


@dataclass(frozen=True)
class StatusBits:
    """All the statusword bits, decoded (CiA 402-2 6.2.2). Bits 12 and 13 are mode specific:
    in profile velocity mode 12 = speed is zero, 13 = max slippage error."""

    state: State | None
    voltage_enabled: bool
    warning: bool
    remote: bool
    target_reached: bool
    internal_limit_active: bool
    mode_bit12: bool
    mode_bit13: bool
    manufacturer_bits: int  # bits 8, 14, 15 as they sit in the word

    @property
    def state_name(self) -> str:
        return self.state.name if self.state is not None else "UNKNOWN"


def decode_statusword(statusword: int) -> StatusBits:
    sw = int(statusword) & 0xFFFF
    return StatusBits(
        state=decode_state(sw),
        voltage_enabled=bool(sw & 0x0010),
        warning=bool(sw & 0x0080),
        remote=bool(sw & 0x0200),
        target_reached=bool(sw & 0x0400),
        internal_limit_active=bool(sw & 0x0800),
        mode_bit12=bool(sw & 0x1000),
        mode_bit13=bool(sw & 0x2000),
        manufacturer_bits=sw & 0xC100,
    )


class Command(enum.Enum):
    """Device control commands; the value is (controlword, mask of the bits that define the command).

    Bits 0–3 and 7 (CiA 402-2 table 28): 0 switch on, 1 enable voltage, 2 quick stop (active low),
    3 enable operation, 7 fault reset (rising edge). Bit 8 (halt) and 4–6 (mode specific) are not part
    of the command.
    """

    SHUTDOWN = (0x0006, 0x0087)
    SWITCH_ON = (0x0007, 0x008F)
    DISABLE_VOLTAGE = (0x0000, 0x0082)
    QUICK_STOP = (0x0002, 0x0086)
    # Same controlword as SWITCH_ON, so an enum alias of it: in OPERATION_ENABLED it is transition 5.
    DISABLE_OPERATION = (0x0007, 0x008F)
    ENABLE_OPERATION = (0x000F, 0x008F)
    FAULT_RESET = (0x0080, 0x0080)

    @property
    def controlword(self) -> int:
        return self.value[0]


# Halt bit (8): the drive decelerates and holds, staying enabled.
CW_HALT = 0x0100


def decode_controlword(controlword: int) -> Command | None:
    """The command a controlword carries (fault reset is reported whenever bit 7 is set)."""
    cw = int(controlword) & 0xFFFF
    if cw & 0x0080:
        return Command.FAULT_RESET
    # Order matters where masks overlap: disable voltage (bit 1 clear) wins over everything,
    # then quick stop (bit 2 clear), then the bit-3 distinction of switch on / enable operation.
    for command in (
        Command.DISABLE_VOLTAGE,
        Command.QUICK_STOP,
        Command.SHUTDOWN,
        Command.ENABLE_OPERATION,
        Command.SWITCH_ON,
    ):
        cwv, mask = command.value
        if cw & mask == cwv & mask:
            return command
    return None


# (from state, command) → (to state, the standard's transition number(s)).
TRANSITIONS: dict[tuple[State, Command], tuple[State, str]] = {
    (State.SWITCH_ON_DISABLED, Command.SHUTDOWN): (State.READY_TO_SWITCH_ON, "2"),
    (State.READY_TO_SWITCH_ON, Command.SWITCH_ON): (State.SWITCHED_ON, "3"),
    (State.READY_TO_SWITCH_ON, Command.ENABLE_OPERATION): (State.OPERATION_ENABLED, "3+4"),
    (State.SWITCHED_ON, Command.ENABLE_OPERATION): (State.OPERATION_ENABLED, "4"),
    (State.OPERATION_ENABLED, Command.DISABLE_OPERATION): (State.SWITCHED_ON, "5"),
    (State.SWITCHED_ON, Command.SHUTDOWN): (State.READY_TO_SWITCH_ON, "6"),
    (State.READY_TO_SWITCH_ON, Command.DISABLE_VOLTAGE): (State.SWITCH_ON_DISABLED, "7"),
    (State.READY_TO_SWITCH_ON, Command.QUICK_STOP): (State.SWITCH_ON_DISABLED, "7"),
    (State.OPERATION_ENABLED, Command.SHUTDOWN): (State.READY_TO_SWITCH_ON, "8"),
    (State.OPERATION_ENABLED, Command.DISABLE_VOLTAGE): (State.SWITCH_ON_DISABLED, "9"),
    (State.SWITCHED_ON, Command.DISABLE_VOLTAGE): (State.SWITCH_ON_DISABLED, "10"),
    (State.SWITCHED_ON, Command.QUICK_STOP): (State.SWITCH_ON_DISABLED, "10"),
    (State.OPERATION_ENABLED, Command.QUICK_STOP): (State.QUICK_STOP_ACTIVE, "11"),
    (State.QUICK_STOP_ACTIVE, Command.DISABLE_VOLTAGE): (State.SWITCH_ON_DISABLED, "12"),
    (State.FAULT, Command.FAULT_RESET): (State.SWITCH_ON_DISABLED, "15"),
    (State.QUICK_STOP_ACTIVE, Command.ENABLE_OPERATION): (State.OPERATION_ENABLED, "16"),
}
# Internal transitions (the drive does them itself): 0/1 boot, 13 fault detected, 14 fault reaction done,
# and 12 at the end of a quick-stop ramp for quick-stop option codes 1–4.


def apply_controlword(state: State, controlword: int, previous_controlword: int = 0) -> State:
    """What a compliant drive in ``state`` does on receiving ``controlword`` (device side).

    Fault reset acts on the rising edge of bit 7 only. Transition 16 (quick stop → enabled) is taken,
    as for quick-stop option codes 5–8; a drive with option codes 1–4 leaves QUICK_STOP_ACTIVE on its
    own at the end of the ramp (the simulator models that, not this table). Commands that define no
    transition from ``state`` leave it unchanged, as the standard requires.
    """
    cw = int(controlword) & 0xFFFF
    if state is State.FAULT:
        rising = bool(cw & 0x0080) and not (int(previous_controlword) & 0x0080)
        return State.SWITCH_ON_DISABLED if rising else State.FAULT
    if state in (State.FAULT_REACTION_ACTIVE, State.NOT_READY_TO_SWITCH_ON):
        return state
    command = decode_controlword(cw & ~0x0080)
    if command is None:
        return state
    hit = TRANSITIONS.get((state, command))
    return hit[0] if hit is not None else state


# The master's path to each target: which command to send from each state (one step at a time).
_PATH_TO_ENABLED: dict[State, Command] = {
    State.SWITCH_ON_DISABLED: Command.SHUTDOWN,
    State.READY_TO_SWITCH_ON: Command.SWITCH_ON,
    State.SWITCHED_ON: Command.ENABLE_OPERATION,
    # Out of quick stop through switch-on disabled (not transition 16): a drive that stopped on a quick
    # stop restarts only through the full, deliberate enable sequence.
    State.QUICK_STOP_ACTIVE: Command.DISABLE_VOLTAGE,
    State.FAULT: Command.FAULT_RESET,
}
_PATH_TO_DISABLED: dict[State, Command] = {
    State.READY_TO_SWITCH_ON: Command.DISABLE_VOLTAGE,
    State.SWITCHED_ON: Command.DISABLE_VOLTAGE,
    State.OPERATION_ENABLED: Command.DISABLE_VOLTAGE,
    State.QUICK_STOP_ACTIVE: Command.DISABLE_VOLTAGE,
}
_PATH_TO_READY: dict[State, Command] = {
    State.SWITCH_ON_DISABLED: Command.SHUTDOWN,
    State.SWITCHED_ON: Command.SHUTDOWN,
    State.OPERATION_ENABLED: Command.SHUTDOWN,
    State.QUICK_STOP_ACTIVE: Command.DISABLE_VOLTAGE,
}
_PATHS = {
    State.OPERATION_ENABLED: _PATH_TO_ENABLED,
    State.SWITCH_ON_DISABLED: _PATH_TO_DISABLED,
    State.READY_TO_SWITCH_ON: _PATH_TO_READY,
}


def next_command(current: State, target: State) -> Command | None:
    """The command that moves a drive one step from ``current`` toward ``target`` (None: already there,
    or no deliberate path — FAULT_REACTION_ACTIVE and NOT_READY_TO_SWITCH_ON are left by the drive).

    Targets: OPERATION_ENABLED, SWITCH_ON_DISABLED, READY_TO_SWITCH_ON. Raises ValueError for others
    (they cannot be entered deliberately or are reached by :data:`Command.QUICK_STOP`).
    """
    if target not in _PATHS:
        raise ValueError(f"{target.name} is not a target the master steers to")
    if current is target:
        return None
    return _PATHS[target].get(current)
