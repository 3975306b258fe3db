"""A simulated CiA 402 velocity drive: one CANopen node with a real object dictionary.

Built on ``canopen.LocalNode`` (its SDO server answers every object of the dictionary loaded from an
EDS/DCF file); everything timed runs on the simulation's :class:`jointfree.clock.Clock`, produced from
:meth:`SimulatedCia402Drive.step`, never from wall-clock timer threads, so lock-step runs are
deterministic. What it implements, like a real drive:

- NMT slave: boot-up message, pre-operational / operational / stopped, reset node and reset
  communication; heartbeat producer 0x1017; consumer heartbeat 0x1016 (a lost master heartbeat emits
  EMCY 0x8130 and triggers the abort-connection reaction 0x6007 — quick stop when the dictionary has
  no 0x6007). Leaving OPERATIONAL while enabled triggers the same reaction (CiA 402 6.3).
- The CiA 402 power state machine (controlword 0x6040 → statusword 0x6041), using the transition
  table of :mod:`jointfree.drivers.cia402`, plus the drive's own transitions: 12 at the end of a quick
  stop ramp (0x605A option codes 0–4), 13 on a fault, 14 at the end of the fault reaction (0x605E),
  the halt bit (0x605D), fault reset on the rising edge of bit 7 (refused while a persistent fault
  remains).
- Modes 0x6060 → 0x6061: profile velocity (3, ramps 0x6083/0x6084) and cyclic synchronous velocity
  (9, no ramp) when 0x6502 says so; other supported modes are accepted and hold the axis still.
- PDOs decoded and encoded by the *current* mapping (0x1400/0x1600, 0x1800/0x1A00, changed by SDO
  following CiA 301: PDO invalid → sub 0 = 0 → entries → sub 0 = n → valid): synchronous RPDOs
  (transmission type 0–240) are applied on the next SYNC, asynchronous ones (254/255) at once; TPDOs
  are sent on SYNC (types 0–240), on change / event timer (254/255) or on RTR.
- Velocity units like the real drive: 0x60FF in the drive's unit at the motor, converted back to the
  joint's SI velocity by :class:`jointfree.drivers.axis.AxisScaling` (the very class the controller uses).
- EMCY with CiA 402 error codes on faults (injected, or the leg driven into its hard stop at speed:
  0x7121 motor blocked), error code 0x603F and error register 0x1001; EMCY 0x0000 on fault reset.
- 0x606C velocity actual and 0x6064 position actual (motor side) exist and are kept up to date; every
  SDO upload, TPDO transmission and RTR of a position/velocity actual value is recorded in
  :attr:`SimulatedCia402Drive.forbidden_reads` — the controller must never read them.
"""

from __future__ import annotations

import bisect
import contextlib
import copy
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import canopen
from canopen import objectdictionary as odmod
from canopen.sdo import SdoAbortedError

from jointfree.clock import Clock
from jointfree.config import configs_dir
from jointfree.drivers.axis import AxisScaling
from jointfree.drivers.cia402 import (
    FORBIDDEN_READS,
    MODE_CYCLIC_SYNC_VELOCITY,
    MODE_PROFILE_VELOCITY,
    Command,
    State,
    apply_controlword,
    decode_controlword,
)
from jointfree.errors import ConfigError

DEFAULT_EDS = "jointfree_cia402_velocity.eds"

# NMT states as carried in heartbeats (CiA 301).
NMT_INITIALISING = 0x00
NMT_STOPPED = 0x04
NMT_OPERATIONAL = 0x05
NMT_PRE_OPERATIONAL = 0x7F

# EMCY error codes (CiA 301 / CiA 402).
EMCY_ERROR_RESET = 0x0000
EMCY_GENERIC = 0x1000
EMCY_CONTINUOUS_OVERCURRENT = 0x2310
EMCY_DC_LINK_OVERVOLTAGE = 0x3210
EMCY_DRIVE_TEMPERATURE = 0x4310
EMCY_MOTOR_BLOCKED = 0x7121
EMCY_CAN_OVERRUN = 0x8110
EMCY_HEARTBEAT = 0x8130
EMCY_BUS_OFF_RECOVERED = 0x8140
EMCY_PDO_LENGTH = 0x8210

# SDO abort codes used here (CiA 301).
ABORT_VALUE_RANGE = 0x06090030
ABORT_CANNOT_MAP = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_INCOMPATIBLE = 0x06040043
ABORT_DEVICE_STATE = 0x08000022

# Objects whose value the drive computes on each read (never cached).
DYNAMIC_OBJECTS = frozenset({0x6041, 0x6061, 0x603F, 0x1001, 0x606C, 0x606B, 0x6063, 0x6064, 0x6069})

REQUIRED_OBJECTS = {
    0x6040: "controlword",
    0x6041: "statusword",
    0x6060: "modes of operation",
    0x6061: "modes of operation display",
    0x60FF: "target velocity",
}

# Predefined connection set bases of the first four RPDOs/TPDOs (CiA 301) and EMCY.
_PREDEFINED_COB = {
    0x1400: 0x200,
    0x1401: 0x300,
    0x1402: 0x400,
    0x1403: 0x500,
    0x1800: 0x180,
    0x1801: 0x280,
    0x1802: 0x380,
    0x1803: 0x480,
    0x1014: 0x80,
}

PDO_INVALID = 0x80000000
RTR_NOT_ALLOWED = 0x40000000


def shipped_eds(name: str = DEFAULT_EDS) -> Path:
    """Path of a dictionary shipped in ``configs/eds/``."""
    return configs_dir() / "eds" / name


def load_dictionary(source: str | Path | odmod.ObjectDictionary, node_id: int) -> odmod.ObjectDictionary:
    """Load an EDS/DCF for ``node_id`` (a copy, so nodes never share one), and check it can drive velocity.

    A DCF written for another node ID keeps its predefined-connection-set COB-IDs relative to the node
    (a real drive derives them from its own ID). Raises ConfigError naming the node and the missing object.
    """
    if isinstance(source, odmod.ObjectDictionary):
        od = copy.deepcopy(source)
        name = "object dictionary"
    else:
        path = Path(source)
        if not path.is_file():
            shipped = shipped_eds(str(source))
            if shipped.is_file():
                path = shipped
            else:
                raise ConfigError(str(source), "", f"node {node_id}: no such EDS/DCF file")
        name = str(path)
        try:
            od = canopen.import_od(str(path), node_id)
        except Exception as exc:  # canopen raises many kinds on a malformed file
            raise ConfigError(name, "", f"node {node_id}: not a readable EDS/DCF: {exc}") from None
    for index, what in REQUIRED_OBJECTS.items():
        if index not in od:
            raise ConfigError(
                name,
                f"0x{index:04X}",
                f"node {node_id}: the dictionary has no 0x{index:04X} {what}, "
                "so this drive cannot run velocity control",
            )
    _relocate_cob_ids(od, node_id)
    od.node_id = node_id
    return od


def _relocate_cob_ids(od: odmod.ObjectDictionary, node_id: int) -> None:
    for index, base in _PREDEFINED_COB.items():
        if index not in od:
            continue
        obj = od[index]
        var = obj if isinstance(obj, odmod.ODVariable) else obj.get(1)
        if var is None:
            continue
        for attr in ("value", "default"):
            v = getattr(var, attr)
            if isinstance(v, int) and 1 <= (v & 0x7FF) - base <= 127:
                setattr(var, attr, (v & ~0x7FF) | (base + node_id))


@dataclass(frozen=True)
class ForbiddenRead:
    """A read of a position or velocity actual value (which the controller must never do).

    ``kind``: ``"sdo"`` (an SDO upload), ``"tpdo"`` (a TPDO carrying it was sent), ``"rtr"`` (a remote
    request for such a TPDO); ``t_s`` on the drive's clock.
    """

    kind: str
    index: int
    subindex: int
    t_s: float


@dataclass
class _PdoConfig:
    cob_id: int
    valid: bool
    rtr_allowed: bool
    trans_type: int
    inhibit_100us: int
    event_timer_ms: int
    entries: list[tuple[int, int, int]]  # (index, subindex, bits)


class SimulatedCia402Drive:
    """One simulated CiA 402 drive on a CANopen network.

    Args:
        node_id: 1…127.
        dictionary: EDS/DCF path (or a shipped name in ``configs/eds/``, or an ObjectDictionary).
        clock: the simulation's clock (virtual in lock-step runs).
        scaling: joint SI ↔ drive velocity unit of this axis.
        counts_per_rev: position units (0x6064) per motor revolution (default: the scaling's, else 4096).

    Use: :meth:`attach` to a :class:`canopen.Network` (sending only; frames are fed in by
    :meth:`on_frame`), :meth:`boot`, then per fixed step :meth:`step` → demanded joint velocity, and
    :meth:`set_actual` with what the plant did.
    """

    def __init__(
        self,
        node_id: int,
        dictionary: str | Path | odmod.ObjectDictionary = DEFAULT_EDS,
        *,
        clock: Clock,
        scaling: AxisScaling | None = None,
        counts_per_rev: int | None = None,
    ) -> None:
        if not 1 <= int(node_id) <= 127:
            raise ConfigError("drive", "node_id", f"expected 1…127, got {node_id}")
        self.id = int(node_id)
        self.clock = clock
        self.scaling = scaling or AxisScaling(gear_ratio=1.0, lead_m=0.005, unit="rpm")
        self.counts_per_rev = counts_per_rev or self.scaling.counts_per_rev or 4096
        self._raw_per_si = self.scaling.raw_per_joint_si
        self._motor_rev_per_si = self._raw_per_si / self.scaling.raw_per_motor_rev_s
        self.od = load_dictionary(dictionary, self.id)
        self.node = canopen.LocalNode(self.id, self.od)
        # canopen's NMT slave would start a wall-clock heartbeat thread on 0x1017 writes: heartbeats are
        # produced from step() on the simulation clock instead.
        self.node._write_callbacks.remove(self.node.nmt.on_write)
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        # Every write (SDO download or RPDO) goes through LocalNode.set_data; wrapping it keeps the value
        # cache exact (the write callbacks run before LocalNode stores the value).
        self._var_cache: dict[tuple[int, int], odmod.ODVariable | None] = {}
        self._value_cache: dict[tuple[int, int], int | None] = {}
        self._consumers_cache: list[tuple[int, int]] | None = None  # 0x1016 entries, cleared with it
        self._event_flag = False  # a valid event-driven TPDO exists, for the PDO set _event_flag_for
        self._event_flag_for: object = None
        self._local_set_data = self.node.set_data
        self.node.set_data = self._set_data  # type: ignore[method-assign]
        self.routing_version = 0
        """Bumped whenever :meth:`frame_ids` may change (a SYNC COB-ID or PDO write, a reset)."""
        self.network: canopen.Network | None = None

        self.forbidden_reads: list[ForbiddenRead] = []
        self.emcy_sent: list[tuple[float, int, int]] = []
        """(t_s, code, error register) of every EMCY this drive sent."""
        self.sync_count = 0
        self.silent = False
        """True: the node neither sends nor receives (a cut cable, a dead node)."""
        self.heartbeat_enabled = True
        """False: the node stops producing heartbeats but otherwise works (fault injection)."""
        self.at_hard_stop = False
        """Set by the world while the leg is held at a hard stop (statusword bit 11, internal limit)."""
        self.warning = False
        """Statusword bit 7, set by fault injection."""
        self._reset_application()

    # -- lifecycle -----------------------------------------------------------------------------------
    def _reset_application(self) -> None:
        self.node.data_store.clear()
        self._value_cache.clear()
        self._consumers_cache = None
        self.nmt_state = NMT_INITIALISING
        self.state = State.NOT_READY_TO_SWITCH_ON
        self._controlword = 0
        self._v_demand = 0.0  # drive units, at the motor
        self._v_actual: float | None = None
        self._q_motor_rev = 0.0
        self._error_code = 0
        self._error_register = 0
        self._persistent_fault = False
        self._reset_communication()

    def _reset_communication(self) -> None:
        self.routing_version += 1
        for index in list(self.node.data_store):
            if 0x1000 <= index <= 0x1FFF:
                del self.node.data_store[index]
        self._value_cache.clear()
        self._consumers_cache = None
        self._pdo_cache: tuple[dict[int, tuple[int, _PdoConfig]], list[tuple[int, _PdoConfig]]] | None = None
        self._rpdo_buffer: dict[int, bytes] = {}
        self._tpdo_sync_counter: dict[int, int] = {}
        self._tpdo_last: dict[int, bytes] = {}
        self._tpdo_last_t: dict[int, float] = {}
        self._hb_next: float | None = None
        self._master_hb_seen: dict[int, float] = {}
        self._hb_lost: set[int] = set()

    def attach(self, network: canopen.Network) -> None:
        """Send through ``network`` (its ``send_message``); frames are fed in by :meth:`on_frame`."""
        self.network = network
        self.node.network = network
        self.node.sdo.network = network
        self.node.nmt.network = network
        self.node.emcy.network = network

    def boot(self, *, application: bool = True) -> None:
        """Boot-up message and NMT pre-operational; after a power-on or reset node (``application``) also
        CiA 402 transitions 0 and 1 to switch on disabled. Reset communication keeps the drive state."""
        self._send(0x700 + self.id, b"\x00")
        self._set_nmt(NMT_PRE_OPERATIONAL)
        if application:
            self.state = State.SWITCH_ON_DISABLED
        self._schedule_heartbeat()

    # -- object access without side effects ----------------------------------------------------------
    def _var(self, index: int, subindex: int = 0) -> odmod.ODVariable | None:
        key = (index, subindex)
        if key in self._var_cache:
            return self._var_cache[key]
        var: odmod.ODVariable | None = None
        if index in self.od:
            obj = self.od[index]
            var = obj if isinstance(obj, odmod.ODVariable) else obj.get(subindex)
        self._var_cache[key] = var
        return var

    def _raw(self, index: int, subindex: int = 0) -> bytes | None:
        """Current bytes of an object as the drive holds them (dynamic values computed), no counting."""
        var = self._var(index, subindex)
        if var is None:
            return None
        dyn = self._dynamic(index, subindex)
        if dyn is not None:
            return var.encode_raw(dyn)
        try:
            return self.node.data_store[index][subindex]
        except KeyError:
            pass
        for v in (var.value, var.default):
            if v is not None:
                return var.encode_raw(v)
        return None

    def value(self, index: int, subindex: int = 0, default: int | None = None) -> int | None:
        """Decoded integer value of an object (what an SDO read would return), without counting a read."""
        key = (index, subindex)
        if key in self._value_cache:
            cached = self._value_cache[key]
            return default if cached is None else cached
        var = self._var(index, subindex)
        data = self._raw(index, subindex)
        result: int | None = None
        if var is not None and data is not None:
            v = var.decode_raw(data)
            result = int(v) if isinstance(v, (int, float)) else None
        if index not in DYNAMIC_OBJECTS:
            # Stored values change only through set_data (wrapped below) or a reset: both clear this.
            self._value_cache[key] = result
        return default if result is None else result

    def _set_data(self, index: int, subindex: int, data: bytes, check_writable: bool = False) -> None:
        try:
            self._local_set_data(index, subindex, data, check_writable)
        finally:
            # A write stores data_store[index][subindex] only: that one cached value is stale (the
            # write callbacks may have cached its old value just before it was stored).
            self._value_cache.pop((index, subindex), None)
            if index == 0x1016:
                self._consumers_cache = None
            if 0x1400 <= index <= 0x1BFF:
                self._pdo_cache = None
            if index == 0x1005 or 0x1400 <= index <= 0x1BFF:
                self.routing_version += 1

    def _dynamic(self, index: int, subindex: int) -> int | None:
        if index == 0x6041:
            return self.statusword
        if index == 0x6061:
            return self.mode_display
        if index == 0x603F:
            return self._error_code
        if index == 0x1001:
            return self._error_register
        if index == 0x606C:
            return round(self.velocity_actual_drive)
        if index == 0x606B:
            return round(self._v_demand)
        if index in (0x6064, 0x6063):
            return round(self._q_motor_rev * self.counts_per_rev)
        if index == 0x6069:
            return round(self.velocity_actual_drive)
        return None

    # -- derived state --------------------------------------------------------------------------------
    @property
    def mode(self) -> int:
        return self.value(0x6060, 0, 0) or 0

    @property
    def mode_display(self) -> int:
        return self.mode

    @property
    def velocity_actual_drive(self) -> float:
        """Velocity actual in drive units (from the plant when it reports one)."""
        return self._v_demand if self._v_actual is None else self._v_actual

    @property
    def demand_velocity_si(self) -> float:
        """What the drive makes its motor do now, as joint velocity (m/s or rad/s)."""
        return self._v_demand / self._raw_per_si

    @property
    def target_velocity_drive(self) -> int:
        return self.value(0x60FF, 0, 0) or 0

    @property
    def statusword(self) -> int:
        sw = self.state.bits
        if self.state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
            sw |= 0x0010  # voltage enabled: the power stage is on (as the maxon EPOS reports it)
        if self.warning:
            sw |= 0x0080
        sw |= 0x0200  # remote: the controlword is processed
        v_act = self.velocity_actual_drive
        target = self._effective_target()
        window = self.value(0x606D, 0, 0) or 0
        if abs(v_act - target) <= max(window, 0.5):
            sw |= 0x0400  # target reached
        if self.at_hard_stop:
            sw |= 0x0800  # internal limit active (the motor is pushing against the stop)
        if self.mode == MODE_PROFILE_VELOCITY:
            threshold = self.value(0x606F, 0, 0) or 0
            if abs(v_act) <= max(threshold, 0.5):
                sw |= 0x1000  # pv: speed is zero
        elif self.mode == MODE_CYCLIC_SYNC_VELOCITY and self.state is State.OPERATION_ENABLED:
            sw |= 0x1000  # csv: the drive follows the command value
        return sw

    def _supported_modes(self) -> set[int]:
        bits = self.value(0x6502, 0, None)
        if bits is None:
            return {MODE_PROFILE_VELOCITY}
        modes = {m for m in range(1, 11) if bits & (1 << (m - 1))}
        return modes or {MODE_PROFILE_VELOCITY}

    def _effective_target(self) -> float:
        """The velocity (drive units) the drive is heading for in its current state."""
        if (
            self.state is State.OPERATION_ENABLED
            and not (self._controlword & 0x0100)
            and self.mode in (MODE_PROFILE_VELOCITY, MODE_CYCLIC_SYNC_VELOCITY)
        ):
            return float(self.target_velocity_drive)
        return 0.0

    # -- frames in ------------------------------------------------------------------------------------
    def frame_ids(self) -> frozenset[int]:
        """The standard CAN ids :meth:`on_frame` can act on, besides NMT (0x000) and heartbeats
        (0x701–0x77F), which every drive must see: its SDO request, the SYNC, its valid RPDOs and (remote
        requests) its valid TPDOs, under the current dictionary. A frame with any other id changes
        nothing here. Valid until :attr:`routing_version` changes."""
        rx, tx = self._pdos()
        sync_id = (self.value(0x1005, 0, 0x80) or 0x80) & 0x7FF
        return frozenset({0x600 + self.id, sync_id, *rx, *(cfg.cob_id for _n, cfg in tx)})

    def on_frame(self, can_id: int, data: bytes, is_remote: bool = False) -> None:
        """Handle one received CAN frame (standard ID) at the clock's current time."""
        if self.silent:
            return
        if can_id == 0x000:
            self._on_nmt(bytes(data))
            return
        if self.nmt_state == NMT_INITIALISING:
            return
        if 0x701 <= can_id <= 0x77F and not is_remote:
            self._master_hb_seen[can_id - 0x700] = self.clock.now()
            self._hb_lost.discard(can_id - 0x700)
            return
        if self.nmt_state == NMT_STOPPED:
            return
        if can_id == 0x600 + self.id and not is_remote:
            if len(data) != 8:
                # CiA 301 SDO requests are always 8 bytes; a real drive ignores a shorter frame, whereas
                # canopen's SdoServer would raise struct.error out of the simulation step.
                return
            self.node.sdo.on_request(can_id, bytearray(data), self.clock.now())
            return
        if self.nmt_state != NMT_OPERATIONAL:
            return
        sync_id = (self.value(0x1005, 0, 0x80) or 0x80) & 0x7FF
        if can_id == sync_id and not is_remote:
            self._on_sync()
            return
        rx, tx = self._pdos()
        if is_remote:
            for n, cfg in tx:
                if cfg.cob_id == can_id:
                    for index, sub, _bits in cfg.entries:
                        if index in FORBIDDEN_READS:
                            self.forbidden_reads.append(ForbiddenRead("rtr", index, sub, self.clock.now()))
                    if cfg.rtr_allowed:
                        self._transmit_tpdo(n, cfg)
                    return
            return
        hit = rx.get(can_id)
        if hit is not None:
            self._on_rpdo(hit[0], hit[1], bytes(data))

    def _on_nmt(self, data: bytes) -> None:
        if len(data) < 2 or data[1] not in (0, self.id):
            return
        cmd = data[0]
        was_operational = self.nmt_state == NMT_OPERATIONAL
        if cmd == 0x01:
            self._set_nmt(NMT_OPERATIONAL)
        elif cmd == 0x02:
            self._set_nmt(NMT_STOPPED)
        elif cmd == 0x80:
            self._set_nmt(NMT_PRE_OPERATIONAL)
        elif cmd in (0x81, 0x82):
            if was_operational or self.state is State.OPERATION_ENABLED:
                self._communication_error_reaction()
            if cmd == 0x81:
                self._reset_application()
            else:
                self._reset_communication()
                self.nmt_state = NMT_INITIALISING
            self.boot(application=cmd == 0x81)
            return
        if was_operational and self.nmt_state != NMT_OPERATIONAL:
            self._communication_error_reaction()

    def _set_nmt(self, state: int) -> None:
        self.nmt_state = state
        self.node.nmt._state = state

    # -- SDO hooks ---------------------------------------------------------------------------------------
    def _on_read(self, index: int, subindex: int, od: odmod.ODVariable) -> int | None:
        if index in FORBIDDEN_READS:
            self.forbidden_reads.append(ForbiddenRead("sdo", index, subindex, self.clock.now()))
        return self._dynamic(index, subindex)

    def _on_write(self, index: int, subindex: int, od: odmod.ODVariable, data: bytes) -> None:
        value = od.decode_raw(data)
        if 0x1400 <= index <= 0x1BFF:
            self._pdo_cache = None  # recomputed on the next frame, after LocalNode stored the value
        if index == 0x6040:
            self._on_controlword(int(value))
        elif index == 0x6060:
            if int(value) not in self._supported_modes():
                raise SdoAbortedError(ABORT_VALUE_RANGE)
        elif index == 0x1017:
            self._schedule_heartbeat(int(value))
        elif 0x1400 <= index <= 0x15FF or 0x1800 <= index <= 0x19FF:
            self._check_com_write(index, subindex, int(value))
        elif 0x1600 <= index <= 0x17FF or 0x1A00 <= index <= 0x1BFF:
            self._check_map_write(index, subindex, int(value))

    def _check_com_write(self, index: int, subindex: int, value: int) -> None:
        current = self.value(index, 1, PDO_INVALID) or 0
        currently_valid = not (current & PDO_INVALID)
        if (
            subindex == 1
            and currently_valid
            and not (value & PDO_INVALID)
            and (value & 0x7FF) != (current & 0x7FF)
        ):
            raise SdoAbortedError(ABORT_VALUE_RANGE)  # CiA 301: a valid PDO's COB-ID cannot change
        if subindex == 1 and not (value & PDO_INVALID):
            map_index = index + 0x200
            if map_index in self.od:
                self._validate_mapping(map_index, self.value(map_index, 0, 0) or 0)

    def _check_map_write(self, index: int, subindex: int, value: int) -> None:
        com_index = index - 0x200
        com = self.value(com_index, 1, PDO_INVALID) or 0
        if not (com & PDO_INVALID):
            raise SdoAbortedError(ABORT_INCOMPATIBLE)  # mapping changes need the PDO invalid first
        if subindex == 0:
            if value:
                self._validate_mapping(index, value)
        elif (self.value(index, 0, 0) or 0) != 0:
            raise SdoAbortedError(ABORT_INCOMPATIBLE)  # entries change only with sub 0 = 0

    def _validate_mapping(self, map_index: int, count: int) -> None:
        if count > 64:
            raise SdoAbortedError(ABORT_PDO_LENGTH)
        total = 0
        obj = self.od[map_index]
        for sub in range(1, count + 1):
            if not isinstance(obj, odmod.ODVariable) and sub not in obj:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            entry = self.value(map_index, sub, 0) or 0
            index, subindex, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
            if 0x0001 <= index <= 0x0007:  # dummy mapping
                total += bits
                continue
            var = self._var(index, subindex)
            if var is None or not var.pdo_mappable or len(var) != bits:
                raise SdoAbortedError(ABORT_CANNOT_MAP)
            total += bits
        if total > 64:
            raise SdoAbortedError(ABORT_PDO_LENGTH)

    # -- PDO configuration -------------------------------------------------------------------------------
    def _pdo_config(self, com_index: int, map_index: int) -> _PdoConfig | None:
        if com_index not in self.od or map_index not in self.od:
            return None
        cob = self.value(com_index, 1, PDO_INVALID)
        if cob is None:
            return None
        count = self.value(map_index, 0, 0) or 0
        entries = []
        for sub in range(1, count + 1):
            e = self.value(map_index, sub, 0) or 0
            entries.append((e >> 16, (e >> 8) & 0xFF, e & 0xFF))
        return _PdoConfig(
            cob_id=cob & 0x7FF,
            valid=not (cob & PDO_INVALID) and bool(entries),
            rtr_allowed=not (cob & RTR_NOT_ALLOWED),
            trans_type=self.value(com_index, 2, 255) or 0,
            inhibit_100us=self.value(com_index, 3, 0) or 0,
            event_timer_ms=self.value(com_index, 5, 0) or 0,
            entries=entries,
        )

    def _rpdo_config(self, n: int) -> _PdoConfig | None:
        return self._pdo_config(0x1400 + n, 0x1600 + n)

    def _tpdo_config(self, n: int) -> _PdoConfig | None:
        return self._pdo_config(0x1800 + n, 0x1A00 + n)

    def _pdos(self) -> tuple[dict[int, tuple[int, _PdoConfig]], list[tuple[int, _PdoConfig]]]:
        """Valid RPDOs by COB-ID and valid TPDOs, cached until a PDO object is written or reset."""
        if self._pdo_cache is None:
            rx: dict[int, tuple[int, _PdoConfig]] = {}
            tx: list[tuple[int, _PdoConfig]] = []
            for n in range(512):
                cfg = self._rpdo_config(n)
                if cfg is None:
                    break
                if cfg.valid:
                    rx[cfg.cob_id] = (n, cfg)
            for n in range(512):
                cfg = self._tpdo_config(n)
                if cfg is None:
                    break
                if cfg.valid:
                    tx.append((n, cfg))
            self._pdo_cache = (rx, tx)
        return self._pdo_cache

    def _has_event_tpdos(self) -> bool:
        """Whether a valid TPDO is event-driven (transmission type 254/255), cached with the PDOs."""
        pdos = self._pdos()
        if self._event_flag_for is not pdos:
            self._event_flag = any(cfg.trans_type >= 254 for _n, cfg in pdos[1])
            self._event_flag_for = pdos
        return self._event_flag

    def _on_rpdo(self, n: int, cfg: _PdoConfig, data: bytes) -> None:
        need = sum(bits for _i, _s, bits in cfg.entries) // 8
        if len(data) < need:
            self._emcy(EMCY_PDO_LENGTH, 0x10)  # PDO not processed due to length error
            return
        if cfg.trans_type <= 240:
            self._rpdo_buffer[n] = data  # applied on the next SYNC
        else:
            self._apply_rpdo(cfg, data)

    def _apply_rpdo(self, cfg: _PdoConfig, data: bytes) -> None:
        offset = 0
        for index, subindex, bits in cfg.entries:
            size = bits // 8
            chunk = data[offset : offset + size]
            offset += size
            if 0x0001 <= index <= 0x0007:
                continue
            # e.g. an unsupported mode: a real drive ignores the value and keeps the old one
            with contextlib.suppress(SdoAbortedError):
                self.node.set_data(index, subindex, chunk)

    def _on_sync(self) -> None:
        self.sync_count += 1
        rx, _tx = self._pdos()
        by_number = {n: cfg for n, cfg in rx.values()}
        for n in sorted(self._rpdo_buffer):
            rcfg = by_number.get(n)
            if rcfg is not None:
                self._apply_rpdo(rcfg, self._rpdo_buffer[n])
        self._rpdo_buffer.clear()
        for n, cfg in self._pdos()[1]:
            if cfg.trans_type > 240:
                continue
            if cfg.trans_type == 0:
                data = self._encode_tpdo(cfg)
                if data != self._tpdo_last.get(n):
                    self._transmit_tpdo(n, cfg, data)
                continue
            k = self._tpdo_sync_counter.get(n, 0) + 1
            if k >= cfg.trans_type:
                k = 0
                self._transmit_tpdo(n, cfg)
            self._tpdo_sync_counter[n] = k

    def _encode_tpdo(self, cfg: _PdoConfig) -> bytes:
        out = bytearray()
        for index, subindex, bits in cfg.entries:
            size = bits // 8
            raw = self._raw(index, subindex) if not 0x0001 <= index <= 0x0007 else None
            out += (raw or b"")[:size].ljust(size, b"\x00")
        return bytes(out)

    def _transmit_tpdo(self, n: int, cfg: _PdoConfig, data: bytes | None = None) -> None:
        payload = self._encode_tpdo(cfg) if data is None else data
        for index, subindex, _bits in cfg.entries:
            if index in FORBIDDEN_READS:
                self.forbidden_reads.append(ForbiddenRead("tpdo", index, subindex, self.clock.now()))
        self._tpdo_last[n] = payload
        self._tpdo_last_t[n] = self.clock.now()
        self._send(cfg.cob_id, payload)

    def _event_tpdos(self, now: float) -> None:
        for n, cfg in self._pdos()[1]:
            if cfg.trans_type < 254:
                continue
            last_t = self._tpdo_last_t.get(n)
            if last_t is not None and now - last_t < cfg.inhibit_100us * 1e-4 - 1e-12:
                continue
            data = self._encode_tpdo(cfg)
            timer_due = cfg.event_timer_ms > 0 and (
                last_t is None or now - last_t >= cfg.event_timer_ms * 1e-3 - 1e-12
            )
            if data != self._tpdo_last.get(n) or timer_due:
                self._transmit_tpdo(n, cfg, data)

    # -- the power state machine -------------------------------------------------------------------------
    def _on_controlword(self, cw: int) -> None:
        previous = self._controlword
        self._controlword = cw & 0xFFFF
        state = self.state
        if state is State.FAULT:
            rising = bool(cw & 0x80) and not (previous & 0x80)
            if rising and not self._persistent_fault:
                self.state = State.SWITCH_ON_DISABLED  # 15
                self._error_code = 0
                self._error_register = 0
                self._emcy(EMCY_ERROR_RESET, 0)
            return
        new = apply_controlword(state, cw, previous)
        if (
            state is State.QUICK_STOP_ACTIVE
            and new is State.OPERATION_ENABLED
            and self._quick_stop_option() not in (5, 6, 7, 8)
        ):
            new = state  # transition 16 only exists for quick-stop option codes 5–8
        if (
            new is State.OPERATION_ENABLED
            and state is not State.OPERATION_ENABLED
            and state is not State.QUICK_STOP_ACTIVE
        ):
            self._v_demand = 0.0
        if state is State.OPERATION_ENABLED and new in (
            State.SWITCH_ON_DISABLED,
            State.READY_TO_SWITCH_ON,
            State.SWITCHED_ON,
        ):
            self._v_demand = 0.0  # power stage off: a screw axis stops (not back-drivable)
        if new is State.QUICK_STOP_ACTIVE and self._quick_stop_option() in (0, 3, 4):
            self._v_demand = 0.0
        self.state = new

    def _quick_stop_option(self) -> int:
        return self.value(0x605A, 0, 2) if 0x605A in self.od else 2  # type: ignore[return-value]

    def quick_stop(self) -> None:
        """The drive's own quick stop (communication error reaction): transition 11, or 7/10 when not enabled."""
        cmd = Command.QUICK_STOP.controlword | (self._controlword & ~0x008F & 0xFFFF)
        if self.state in (State.OPERATION_ENABLED, State.READY_TO_SWITCH_ON, State.SWITCHED_ON):
            self._on_controlword(cmd)

    def _communication_error_reaction(self) -> None:
        option = self.value(0x6007, 0, 3) if 0x6007 in self.od else 3
        if option == 1:
            self.inject_fault(EMCY_HEARTBEAT, register=0x10)
        elif option == 2:
            self._on_controlword(Command.DISABLE_VOLTAGE.controlword)
        elif option == 3:
            self.quick_stop()

    def inject_fault(
        self,
        code: int = EMCY_GENERIC,
        *,
        register: int | None = None,
        persistent: bool = False,
        data: bytes = b"",
    ) -> None:
        """Fault detected (transition 13): EMCY with ``code``, 0x603F/0x1001 set, fault reaction, then FAULT.

        ``persistent``: the cause stays; fault reset is refused until :meth:`clear_fault`.
        """
        if register is None:
            register = 0x01 | {0x2: 0x02, 0x3: 0x04, 0x4: 0x08, 0x8: 0x10}.get(
                code >> 12, 0x80 if code >> 12 == 0xFF else 0
            )
        self._persistent_fault = self._persistent_fault or persistent
        self._error_code = code & 0xFFFF
        self._error_register = (self._error_register | register | 0x01) & 0xFF
        self._emcy(code, self._error_register, data)
        if not self.state.is_fault:
            powered = self.state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)
            self.state = State.FAULT_REACTION_ACTIVE
            if not powered or self._fault_reaction_option() == 0:
                self._v_demand = 0.0

    def clear_fault(self) -> None:
        """The injected cause is gone: a fault reset is accepted again."""
        self._persistent_fault = False

    def _fault_reaction_option(self) -> int:
        return self.value(0x605E, 0, 2) if 0x605E in self.od else 2  # type: ignore[return-value]

    # -- time ----------------------------------------------------------------------------------------------
    def _schedule_heartbeat(self, period_ms: int | None = None) -> None:
        ms = self.value(0x1017, 0, 0) if period_ms is None else period_ms
        self._hb_next = self.clock.now() + ms / 1000.0 if ms else None

    def _ramp(self, target: float, dt_s: float, rate: int | None) -> None:
        v = self._v_demand
        if rate is None or rate <= 0:
            self._v_demand = target
            return
        step = rate * dt_s
        self._v_demand = min(v + step, target) if target > v else max(v - step, target)

    def step(self, dt_s: float) -> float:
        """Advance the drive by one fixed step ending now: heartbeats, timers, ramps. → demanded joint velocity SI."""
        now = self.clock.now()
        if not self.silent:
            self._heartbeat_tasks(now)
        state = self.state
        if state is State.OPERATION_ENABLED:
            target = self._effective_target()
            if self._controlword & 0x0100:  # halt
                halt = self.value(0x605D, 0, 1) if 0x605D in self.od else 1
                rate = self.value(0x6084, 0) if halt == 1 else self.value(0x6085, 0) if halt == 2 else 0
                self._ramp(0.0, dt_s, rate)
            elif self.mode == MODE_PROFILE_VELOCITY:
                accel = abs(target) > abs(self._v_demand) and target * self._v_demand >= 0
                self._ramp(target, dt_s, self.value(0x6083, 0) if accel else self.value(0x6084, 0))
            elif self.mode == MODE_CYCLIC_SYNC_VELOCITY:
                self._v_demand = target
            else:
                self._v_demand = 0.0
        elif state is State.QUICK_STOP_ACTIVE:
            option = self._quick_stop_option()
            rate = (
                self.value(0x6084, 0)
                if option in (1, 5)
                else self.value(0x6085, 0)
                if option in (2, 6)
                else 0
            )
            self._ramp(0.0, dt_s, rate)
            if self._v_demand == 0.0 and option in (0, 1, 2, 3, 4):
                self.state = State.SWITCH_ON_DISABLED  # 12: quick stop done
        elif state is State.FAULT_REACTION_ACTIVE:
            option = self._fault_reaction_option()
            rate = self.value(0x6084, 0) if option == 1 else self.value(0x6085, 0) if option == 2 else 0
            self._ramp(0.0, dt_s, rate)
            if self._v_demand == 0.0:
                self.state = State.FAULT  # 14
        else:
            self._v_demand = 0.0
        if not self.silent and self.nmt_state == NMT_OPERATIONAL:
            self._event_tpdos(now)
        return self.demand_velocity_si

    def quiet_steps(self, times_s: Sequence[float], dt_s: float) -> list[float]:
        """The next steps, starting at ``times_s`` (clock times, increasing), that need no :meth:`step`.

        Returns the demanded velocity (drive units, at the motor) after each of the leading steps that
        would change nothing but the demand: no heartbeat to produce or master heartbeat deadline to
        pass, no event-driven TPDO to check, and the demand at its target or on its profile-velocity
        ramp (0x6083/0x6084, computed exactly as :meth:`step` does). Empty when the first step is not
        quiet. The world integrates the plant over them in one call, then :meth:`hold_demand`; frames
        (SYNC, RPDO, NMT, SDO) end a quiet span anyway, since the world only batches steps with no frame
        to handle.
        """
        ramp = self._quiet_ramp()
        if ramp is None:
            return []
        limit = len(times_s)
        if not self.silent:
            if self.nmt_state == NMT_OPERATIONAL and self._has_event_tpdos():
                return []  # event-driven TPDOs depend on values that change every step
            for due in self._deadlines():
                # Each test is monotone in time (False … False True …): the first True ends the span.
                limit = min(limit, bisect.bisect_left(times_s, True, hi=limit, key=due))
        v = self._v_demand
        if isinstance(ramp, str):  # "hold"
            return [v] * limit
        target, acc, dec = ramp
        out: list[float] = []
        for _ in range(limit):
            # Exactly _ramp() with the rate step() would pick for this step.
            accel = abs(target) > abs(v) and target * v >= 0
            rate = acc if accel else dec
            if rate is None or rate <= 0:
                v = target
            else:
                step = rate * dt_s
                v = min(v + step, target) if target > v else max(v - step, target)
            out.append(v)
        return out

    def hold_demand(self, v_demand: float) -> None:
        """After quiet steps (see :meth:`quiet_steps`): the demand they ended with, drive units."""
        self._v_demand = v_demand

    def _quiet_ramp(self) -> str | tuple[float, int | None, int | None] | None:
        """``"hold"`` when :meth:`step` keeps the demand; (target, accel, decel) on a profile-velocity
        ramp with nothing else to do; None when a step may change the state (quick stop, fault reaction)."""
        state = self.state
        if state is State.OPERATION_ENABLED:
            if self._controlword & 0x0100:  # halt: ramps to 0
                return "hold" if self._v_demand == 0.0 else None
            mode = self.mode
            if mode == MODE_CYCLIC_SYNC_VELOCITY:
                return "hold" if self._v_demand == self._effective_target() else None
            if mode == MODE_PROFILE_VELOCITY:
                target = self._effective_target()
                if self._v_demand == target:
                    return "hold"
                return target, self.value(0x6083, 0), self.value(0x6084, 0)
            return "hold" if self._v_demand == 0.0 else None
        if state in (State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE):
            return None
        return "hold" if self._v_demand == 0.0 else None

    def _deadlines(self) -> list[Callable[[float], bool]]:
        """Tests, for a step starting at a time, whether :meth:`_heartbeat_tasks` would act then."""
        tests: list[Callable[[float], bool]] = []
        hb_next = self._hb_next
        if hb_next is not None:
            tests.append(lambda now: now >= hb_next - 1e-12)
        if self.nmt_state == NMT_INITIALISING:
            return tests
        for node, ms in self._consumers():
            if node in self._hb_lost:
                continue
            seen = self._master_hb_seen.get(node)
            if seen is not None:
                timeout = ms / 1000.0 + 1e-12
                tests.append(_consumer_deadline(seen, timeout))
        return tests

    def _consumers(self) -> list[tuple[int, int]]:
        """(node, time ms) of every active consumer heartbeat entry of 0x1016, cached until a write."""
        if self._consumers_cache is None:
            entries: list[tuple[int, int]] = []
            if 0x1016 in self.od:
                obj = self.od[0x1016]
                subs = obj.subindices if not isinstance(obj, odmod.ODVariable) else []
                for sub in [s for s in subs if s > 0]:
                    entry = self.value(0x1016, sub, 0) or 0
                    node, ms = (entry >> 16) & 0x7F, entry & 0xFFFF
                    if node and ms:
                        entries.append((node, ms))
            self._consumers_cache = entries
        return self._consumers_cache

    def _heartbeat_tasks(self, now: float) -> None:
        if self._hb_next is not None and now >= self._hb_next - 1e-12:
            period = (self.value(0x1017, 0, 0) or 0) / 1000.0
            if self.heartbeat_enabled and self.nmt_state != NMT_INITIALISING:
                self._send(0x700 + self.id, bytes([self.nmt_state]))
            if period > 0:
                self._hb_next += period
                if self._hb_next <= now:
                    self._hb_next = now + period
            else:
                self._hb_next = None
        if self.nmt_state == NMT_INITIALISING:
            return
        for node, ms in self._consumers():
            if node in self._hb_lost:
                continue
            seen = self._master_hb_seen.get(node)
            if seen is not None and now - seen > ms / 1000.0 + 1e-12:
                self._hb_lost.add(node)
                self._emcy(EMCY_HEARTBEAT, 0x11)
                self._communication_error_reaction()

    def set_actual(self, q_motor_si: float, v_joint_si: float) -> None:
        """What the plant did: motor-side joint coordinate (m or rad from the plant's zero) and joint velocity."""
        self._q_motor_rev = q_motor_si * self._motor_rev_per_si
        self._v_actual = v_joint_si * self._raw_per_si

    def bus_off(self) -> None:
        """This node's CAN controller went bus-off: it falls silent and takes the 0x6007 reaction."""
        self.silent = True
        if self.nmt_state == NMT_OPERATIONAL or self.state is State.OPERATION_ENABLED:
            self._communication_error_reaction()

    def bus_recover(self) -> None:
        """Back on the bus: EMCY 0x8140 (recovered from bus-off)."""
        self.silent = False
        self._emcy(EMCY_BUS_OFF_RECOVERED, 0x11)

    # -- frames out --------------------------------------------------------------------------------------
    def _emcy(self, code: int, register: int, data: bytes = b"") -> None:
        self.emcy_sent.append((self.clock.now(), code, register))
        cob = (
            (self.value(0x1014, 0, 0x80 + self.id) or (0x80 + self.id))
            if 0x1014 in self.od
            else 0x80 + self.id
        )
        if cob & PDO_INVALID:
            return
        self._send(cob & 0x7FF, struct.pack("<HB5s", code & 0xFFFF, register & 0xFF, data[:5]))

    def _send(self, can_id: int, data: bytes) -> None:
        if self.silent or self.network is None:
            return
        self.network.send_message(can_id, data)

    # -- convenience for tests and the world ---------------------------------------------------------
    def describe(self) -> dict[str, object]:
        return {
            "node": self.id,
            "nmt": self.nmt_state,
            "state": self.state.name,
            "statusword": f"0x{self.statusword:04X}",
            "mode": self.mode,
            "target_velocity": self.target_velocity_drive,
            "demand_velocity": self._v_demand,
        }


def _consumer_deadline(seen_s: float, timeout_s: float) -> Callable[[float], bool]:
    """Whether a step starting at ``now`` finds the master heartbeat seen at ``seen_s`` too old."""
    return lambda now: now - seen_s > timeout_s


def decode_emcy(data: bytes) -> tuple[int, int, bytes]:
    """(error code, error register, manufacturer bytes) of an EMCY payload."""
    code, register, extra = struct.unpack("<HB5s", bytes(data).ljust(8, b"\x00"))
    return code, register, extra


def command_name(controlword: int) -> str:
    """Readable name of the command a controlword carries (for logs and test ids)."""
    cmd = decode_controlword(controlword)
    return cmd.name if cmd is not None else f"0x{controlword:04X}"
