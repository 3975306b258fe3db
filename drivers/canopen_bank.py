"""CiA 402 velocity drives over CANopen: the :class:`CanopenBank` actuator bank.

Runs over any python-can interface (socketcan, pcan, kvaser, slcan, remote, virtual…) through the
``canopen`` library. Start-up, per drive (:meth:`CanopenBank.configure`):

1. NMT pre-operational; check the device type 0x1000 is a CiA 402 drive;
2. SDO configuration: mode of operation 0x6060 (3 profile velocity, or 9 cyclic synchronous velocity
   where 0x6502 says the drive supports it); RPDO1 = controlword 0x6040 + target velocity 0x60FF,
   transmission type 1 (applied on SYNC); TPDO1 = statusword 0x6041, transmission type 1 (sent on
   every SYNC); every other PDO disabled (vendor DCFs map position/velocity actual values into
   TPDO2–4 — this design reads no encoder, so they are switched off); profile acceleration /
   deceleration 0x6083/0x6084; consumer heartbeat 0x1016 on the master's heartbeat; producer
   heartbeat 0x1017; the initial statusword by SDO;
3. NMT operational.

Then :meth:`CanopenBank.set_velocities` sends one RPDO per drive and one SYNC. The master produces its
own heartbeat on the given clock whenever the bank is called, *not* from a background thread: if the
control loop hangs or dies, the heartbeat stops and each drive's consumer-heartbeat timeout stops it on
its own. EMCY and heartbeat consumers feed :meth:`CanopenBank.health` (ages on the given clock).

Why not ``canopen.profiles.p402.BaseNode402`` as is: its ``state`` setter blocks up to 0.8 s polling,
its ``setup_402_state_machine`` asserts ``nmt.state in 'PRE-OPERATIONAL'`` (a substring test), its
state reads wait for a TPDO that only comes on a SYNC nobody sends, and quick stop is reachable only from
OPERATION ENABLED through string tables. We keep the class for what works — the node, its PDO maps (to
write the mappings) and the supported-mode check — read TPDO1 ourselves (see ``_configure_axis``: its
statusword cache was half the receive path on every SYNC) and drive the state machine ourselves, for
all drives at once, from
:mod:`jointfree.drivers.cia402`'s tables, with explicit timeouts that raise typed errors.

Timeouts: bus transactions (an SDO answer, a state change seen in a TPDO) are measured on wall time —
they measure the bus and the drive, exactly like the canopen SDO client's own timeout; everything
periodic (master heartbeat, heartbeat ages) runs on the given :class:`jointfree.clock.Clock`. The
default SDO timeout (0.3 s, one retry) is 45× the slowest real round trip in
``../shared/data/real/can_traces/`` (2.6–6.4 ms).
"""

from __future__ import annotations

import functools
import logging
import math
import struct
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import canopen
import numpy as np
from canopen.emcy import EmcyError
from canopen.profiles.p402 import BaseNode402
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from jointfree.clock import Clock
from jointfree.config import Section, configs_dir, load_toml, resolve_config
from jointfree.drivers import cia402
from jointfree.drivers.axis import INT32_RANGE, AxisScaling
from jointfree.drivers.bank import AxisHealth, BankHealth, EmcyRecord, check_velocities
from jointfree.drivers.cia402 import Command, State
from jointfree.errors import BusError, BusTimeout, ConfigError, DriveFault

# The bank decodes each drive's last statusword several times a cycle (health, command checks); a
# statusword takes few distinct values, and decoding walks the State enum (≈ 5 µs): memoised.
_decode_state = functools.lru_cache(maxsize=1024)(cia402.decode_state)

log = logging.getLogger(__name__)

REQUIRED_OBJECTS = {
    cia402.CONTROLWORD: "controlword",
    cia402.STATUSWORD: "statusword",
    cia402.TARGET_VELOCITY: "target velocity",
    cia402.MODES_OF_OPERATION: "modes of operation",
    0x1400: "RPDO1 communication parameter",
    0x1600: "RPDO1 mapping parameter",
    0x1800: "TPDO1 communication parameter",
    0x1A00: "TPDO1 mapping parameter",
}
DEVICE_PROFILE_402 = 402
_RPDO1 = struct.Struct("<Hi")  # controlword, target velocity
_TPDO1 = struct.Struct("<H")  # statusword
_CW_ENABLE_OPERATION = Command.ENABLE_OPERATION.controlword  # an enum property: looked up once
MODES = {"pv": cia402.MODE_PROFILE_VELOCITY, "csv": cia402.MODE_CYCLIC_SYNC_VELOCITY}


# --------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Cia402DriveType:
    """One kind of CiA 402 drive, from ``configs/drives/<name>.toml``.

    Attributes:
        name: drive type name.
        eds: the object dictionary file (EDS or DCF), resolved.
        mode: ``"pv"`` (profile velocity, 3), ``"csv"`` (cyclic synchronous velocity, 9) or ``"auto"``
            (csv where 0x6502 says supported, else pv).
        scaling: default per-axis scaling (unit, gear, lead, sign) of this drive type.
        acceleration_si / deceleration_si: profile ramps 0x6083/0x6084 at the joint, m/s² or rad/s²
            (converted with the velocity scale per second), or None to leave the drive's values.
        max_velocity_si: joint velocity cap for jogging and commissioning, m/s or rad/s.
        producer_heartbeat_ms: the drive's own heartbeat period 0x1017.
        consumer_timeout_ms: the drive stops when the master's heartbeat is older than this (0x1016).
    """

    name: str
    eds: Path
    mode: str = "pv"
    scaling: AxisScaling = field(default_factory=AxisScaling)
    acceleration_si: float | None = None
    deceleration_si: float | None = None
    max_velocity_si: float | None = None
    producer_heartbeat_ms: int = 100
    consumer_timeout_ms: int = 300
    source: str = ""


def resolve_eds(
    name: str, *, relative_to: Path | None, eds_dirs: Sequence[Path | str] = (), source: str = ""
) -> Path:
    """Find an EDS/DCF: an absolute path, else relative to the drive TOML's folder, else in the
    shipped ``configs/eds/``, else in each of ``eds_dirs`` (given explicitly, e.g. ``--eds-dir``)."""
    p = Path(name)
    candidates = [p] if p.is_absolute() else []
    if not p.is_absolute():
        if relative_to is not None:
            candidates.append(relative_to / p)
        candidates.append(configs_dir() / "eds" / p)
        candidates.extend(Path(d) / p for d in eds_dirs)
    for c in candidates:
        if c.is_file():
            return c
    looked = ", ".join(str(c.parent) for c in candidates)
    raise ConfigError(
        source or str(relative_to or name),
        "eds",
        f"object dictionary {name!r} not found (looked in {looked}; add a folder with --eds-dir)",
    )


def load_drive_type(name_or_path: str | Path, *, eds_dirs: Sequence[Path | str] = ()) -> Cia402DriveType:
    """Read a CiA 402 drive type (``protocol = "canopen"``) from a shipped name or a TOML path."""
    path = resolve_config(name_or_path, "drives")
    root = load_toml(path)
    return drive_type_from_section(root, path, eds_dirs=eds_dirs)


def drive_type_from_section(
    root: Section, path: Path | None = None, *, eds_dirs: Sequence[Path | str] = ()
) -> Cia402DriveType:
    name = root.string("name")
    protocol = root.string("protocol", choices=("canopen", "modbus"))
    if protocol != "canopen":
        raise root.error("protocol", f"a CANopen bank needs a canopen drive type, got {protocol!r}")
    root.string("description", "")
    eds = resolve_eds(
        root.string("eds"), relative_to=path.parent if path else None, eds_dirs=eds_dirs, source=root.source
    )
    mode = root.string("mode", "pv", choices=("pv", "csv", "auto"))
    sc = root.section("scaling")
    scaling = AxisScaling.from_section(sc, raw_range=INT32_RANGE)
    sc.finish()
    lim = root.section("limits")
    acc = lim.number("acceleration", 0.0, min_value=0.0) or None
    dec = lim.number("deceleration", 0.0, min_value=0.0) or None
    vmax = lim.number("max_velocity", 0.0, min_value=0.0) or None
    lim.finish()
    hb = root.section("heartbeat")
    producer = hb.integer("producer_ms", 100, min_value=0, max_value=65535)
    consumer = hb.integer("consumer_timeout_ms", 300, min_value=0, max_value=65535)
    hb.finish()
    root.finish()
    return Cia402DriveType(
        name=name,
        eds=eds,
        mode=mode,
        scaling=scaling,
        acceleration_si=acc,
        deceleration_si=dec,
        max_velocity_si=vmax,
        producer_heartbeat_ms=producer,
        consumer_timeout_ms=consumer,
        source=str(path) if path else root.source,
    )


@dataclass(frozen=True)
class CanAxis:
    """One actuator on the bus: its node id, drive type and scaling (the drive type's, overridden)."""

    node_id: int
    drive: Cia402DriveType
    scaling: AxisScaling
    max_velocity_si: float | None = None
    name: str = ""

    @property
    def label(self) -> str:
        return self.name or f"node {self.node_id}"


def axes_from_section(
    sec: Section,
    *,
    eds_dirs: Sequence[Path | str] = (),
    drive_types: dict[str, Cia402DriveType] | None = None,
) -> list[CanAxis]:
    """Axes from a ``[drives]`` table (robot file or setup)::

        [drives]
        bus = "canopen"
        type = "maxon_epos4_50_15"      # default drive type for every axis
        node_ids = [1, 2, 3, 4, 5, 6]   # in leg order; or [[drives.axis]] tables:
        [[drives.axis]]
        node = 1
        sign = -1                       # any scaling key overrides the drive type's
        type = "…"                      # optional, per axis

    Does not call ``sec.finish()`` for the table itself (the caller may own more keys).
    """
    cache: dict[str, Cia402DriveType] = dict(drive_types or {})

    def drive(type_name: str) -> Cia402DriveType:
        if type_name not in cache:
            cache[type_name] = load_drive_type(type_name, eds_dirs=eds_dirs)
        return cache[type_name]

    default_type = sec.string("type", "")
    axes: list[CanAxis] = []
    if sec.has("node_ids"):
        if not default_type:
            raise sec.error("type", "missing (required with node_ids)")
        ids = sec.raw("node_ids")
        if (
            not isinstance(ids, list)
            or not ids
            or not all(isinstance(i, int) and not isinstance(i, bool) for i in ids)
        ):
            raise sec.error("node_ids", "expected a non-empty list of integers")
        d = drive(default_type)
        axes = [
            CanAxis(node_id=i, drive=d, scaling=d.scaling, max_velocity_si=d.max_velocity_si) for i in ids
        ]
    for ax in sec.sections("axis"):
        node = ax.integer("node", min_value=1, max_value=127)
        type_name = ax.string("type", default_type or None)
        d = drive(type_name)
        scaling = AxisScaling.from_section(ax, defaults=d.scaling, raw_range=INT32_RANGE)
        vmax = ax.number("max_velocity", d.max_velocity_si or 0.0, min_value=0.0) or None
        name = ax.string("name", "")
        ax.finish()
        axes.append(CanAxis(node_id=node, drive=d, scaling=scaling, max_velocity_si=vmax, name=name))
    if not axes:
        raise sec.error("node_ids", "no axes: give node_ids or [[drives.axis]] tables")
    ids = [a.node_id for a in axes]
    for a in axes:
        if not 1 <= a.node_id <= 127:
            raise sec.error("node_ids", f"node id {a.node_id} outside 1…127")
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise sec.error("node_ids", f"node id {dup[0]} used twice")
    return axes


# --------------------------------------------------------------------------------------------
# object dictionaries
# --------------------------------------------------------------------------------------------
def load_object_dictionary(eds: Path | str, node_id: int) -> canopen.ObjectDictionary:
    """Parse an EDS/DCF; a file that cannot be parsed is a ConfigError naming it."""
    try:
        return canopen.import_od(str(eds), node_id)
    except Exception as exc:  # the EDS parser raises many kinds (KeyError, ValueError, configparser…)
        raise ConfigError(str(eds), "", f"not a readable EDS/DCF: {type(exc).__name__}: {exc}") from None


def check_velocity_dictionary(od: canopen.ObjectDictionary, node_id: int, source: str) -> None:
    """Refuse a drive whose dictionary cannot run velocity control over PDOs (e.g. no 0x60FF)."""
    for index, what in REQUIRED_OBJECTS.items():
        if index not in od:
            raise ConfigError(
                source,
                f"node {node_id}",
                f"object 0x{index:04X} ({what}) is missing from the dictionary: "
                "this drive cannot run CiA 402 velocity control",
            )


# --------------------------------------------------------------------------------------------
# the bank
# --------------------------------------------------------------------------------------------
@dataclass
class _AxisRuntime:
    axis: CanAxis
    node: BaseNode402
    mode: int = cia402.MODE_PROFILE_VELOCITY
    statusword: int | None = None
    status_count: int = 0
    status_time_s: float | None = None
    heartbeat_time_s: float | None = None
    last_emcy: EmcyRecord | None = None
    emcy_active: bool = False
    last_controlword: int = 0
    rpdo_cob_id: int = 0
    status_subscribed: bool = False  # TPDO1's consumer is registered on the network (once)
    # (raw units per joint SI unit, lowest raw, highest raw) of the axis's (frozen) scaling, once:
    # its properties are recomputed on every access, and set_velocities runs every frame. Always
    # derived from ``axis`` (never given): a default such as (0, 0, 0) would turn every command into
    # a raw 0 that passes the range check.
    raw_scale: tuple[float, int, int] = field(init=False)

    def __post_init__(self) -> None:
        scaling = self.axis.scaling
        lo, hi = scaling.raw_range
        self.raw_scale = (float(scaling.raw_per_joint_si), int(lo), int(hi))


class CanopenBank:
    """An :class:`jointfree.drivers.bank.ActuatorBank` of CiA 402 velocity drives on one CAN bus.

    Args:
        axes: one :class:`CanAxis` per actuator, in the order of the ``qdot`` vector.
        clock: the run's clock (master heartbeat, heartbeat ages).
        bus: an open python-can bus to use (not shut down by :meth:`close`), or None to open one from
            ``can_kwargs`` (e.g. ``interface="socketcan", channel="can0", bitrate=1_000_000``).
        master_node_id: the node id whose heartbeat (0x700 + id) the drives consume.
        heartbeat_period_s: master heartbeat period on ``clock``.
        sdo_timeout_s: per SDO answer (wall time), one retry.
        state_timeout_s: how long (wall time) a drive may take to follow the state machine.
    """

    def __init__(
        self,
        axes: Sequence[CanAxis],
        clock: Clock,
        *,
        bus: can.BusABC | None = None,
        master_node_id: int = 127,
        heartbeat_period_s: float = 0.1,
        sdo_timeout_s: float = 0.3,
        state_timeout_s: float = 2.0,
        **can_kwargs: Any,
    ) -> None:
        if not axes:
            raise ConfigError("CanopenBank", "axes", "no axes given")
        ids = [a.node_id for a in axes]
        if len(set(ids)) != len(ids):
            raise ConfigError("CanopenBank", "axes", f"duplicate node ids in {ids}")
        if master_node_id in ids or not 1 <= master_node_id <= 127:
            raise ConfigError(
                "CanopenBank", "master_node_id", f"{master_node_id} clashes with a drive or is outside 1…127"
            )
        for a in axes:
            hb_ms = heartbeat_period_s * 1000.0
            if a.drive.consumer_timeout_ms and a.drive.consumer_timeout_ms < 2 * hb_ms:
                raise ConfigError(
                    a.drive.source or a.drive.name,
                    "heartbeat.consumer_timeout_ms",
                    f"{a.drive.consumer_timeout_ms} ms is less than two master heartbeats ({2 * hb_ms:g} ms)",
                )
        self.clock = clock
        self.master_node_id = master_node_id
        self.heartbeat_period_s = float(heartbeat_period_s)
        self.sdo_timeout_s = float(sdo_timeout_s)
        self.state_timeout_s = float(state_timeout_s)
        self._lock = threading.Lock()
        self._status_cond = threading.Condition()
        # Threads waiting on it (_sync_and_wait, under its lock): a TPDO arriving every SYNC wakes
        # nobody in the servo loop, and notify_all with no waiter still costs its lock dance.
        self._status_waiting = 0
        self._enabled = False
        self._configured = False
        self._closed = False
        self._next_heartbeat_s: float | None = None
        self._own_bus = bus is None

        # Dictionaries first: a drive that cannot do velocity control is refused before any traffic.
        self._axes: list[_AxisRuntime] = []
        for a in axes:
            od = load_object_dictionary(a.drive.eds, a.node_id)
            check_velocity_dictionary(od, a.node_id, str(a.drive.eds))
            node = BaseNode402(a.node_id, od)
            self._axes.append(_AxisRuntime(axis=a, node=node))

        try:
            self.bus = bus if bus is not None else can.Bus(**can_kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise BusError(f"cannot open CAN bus {can_kwargs}: {exc}") from None
        self.network = canopen.Network(self.bus)
        # The notifier thread wakes this often to notice a stop (canopen's default 1 s makes close slow).
        self.network.NOTIFIER_CYCLE = 0.1
        try:
            self.network.connect()
        except (can.CanError, OSError) as exc:
            raise BusError(f"cannot start the CAN notifier: {exc}") from None
        for rt in self._axes:
            self.network.add_node(rt.node)
            for client in rt.node.sdo_channels:
                client.RESPONSE_TIMEOUT = self.sdo_timeout_s
                client.MAX_RETRIES = 2
            self._attach_consumers(rt)

    # -- ActuatorBank --------------------------------------------------------------------------
    @property
    def n_axes(self) -> int:
        return len(self._axes)

    @property
    def axes(self) -> list[CanAxis]:
        return [rt.axis for rt in self._axes]

    def configure(self) -> None:
        """NMT pre-operational → SDO configuration of every drive → NMT operational (idempotent)."""
        if self._configured:
            return
        self._check_open()
        for rt in self._axes:
            rt.node.nmt.send_command(0x80)  # enter pre-operational
        self.service()
        for rt in self._axes:
            self._configure_axis(rt)
            self.service()
        for rt in self._axes:
            rt.node.nmt.send_command(0x01)  # start (operational): PDOs flow from here on
        self._configured = True
        self.service()

    def enable(self, *, reset_faults: bool = False) -> None:
        """Every drive to OPERATION ENABLED with zero velocity, all at once, one step per SYNC.

        A drive in FAULT is refused (DriveFault naming it and its last EMCY) unless ``reset_faults``.
        Raises BusTimeout naming the drives that did not follow within ``state_timeout_s``.
        """
        self.configure()
        if not reset_faults:
            self._sync_and_wait([None] * self.n_axes)
            faulted = [
                rt for rt in self._axes if self._state(rt) in (State.FAULT, State.FAULT_REACTION_ACTIVE)
            ]
            if faulted:
                raise DriveFault(
                    "refusing to enable: "
                    + "; ".join(
                        f"{rt.axis.label} is in {self._state_name(rt)}{self._emcy_text(rt)}" for rt in faulted
                    )
                    + " (reset the fault deliberately: enable(reset_faults=True) / --reset-fault)"
                )
        self._steer(State.OPERATION_ENABLED)
        self._enabled = True

    def set_velocities(self, qdot: np.ndarray) -> None:
        """One RPDO (controlword enable operation + target velocity) per drive, then one SYNC."""
        self._check_open()
        q = check_velocities(qdot, self.n_axes)
        # Scaled (and range-checked) before anything is sent: a refusal sends nothing.
        raws = [self._raw_velocity(rt, v) for rt, v in zip(self._axes, q.tolist())]
        if not self._enabled:
            raise DriveFault("refused velocity command: the bank is not enabled (call enable())")
        bad = [rt for rt in self._axes if self._state(rt) is not State.OPERATION_ENABLED]
        if bad:
            raise DriveFault(
                "refused velocity command: "
                + "; ".join(
                    f"{rt.axis.label} is in {self._state_name(rt)}{self._emcy_text(rt)}" for rt in bad
                )
            )
        for rt, raw in zip(self._axes, raws):
            self._send_rpdo(rt, _CW_ENABLE_OPERATION, raw)
        self._sync()

    @staticmethod
    def _raw_velocity(rt: _AxisRuntime, v_si: float) -> int:
        """``rt.axis.scaling.joint_to_drive(v_si)`` for a finite ``v_si``, from the cached scale; a
        value outside the raw range goes through ``joint_to_drive`` itself, which refuses it."""
        k, lo, hi = rt.raw_scale
        x = v_si * k
        if math.isfinite(x):
            raw = round(x)
            if lo <= raw <= hi:
                return int(raw)
        return rt.axis.scaling.joint_to_drive(v_si)

    def halt(self) -> None:
        """Velocity 0 to every enabled drive, which stays enabled. Never re-enables a stopped drive."""
        self._check_open()
        for rt in self._axes:
            if self._state(rt) is State.OPERATION_ENABLED:
                self._send_rpdo(rt, Command.ENABLE_OPERATION.controlword, 0)
        self._sync()

    def quick_stop(self) -> None:
        """Quick stop to every drive (no waiting: the drives ramp down on their own), bank disabled."""
        self._check_open()
        self._enabled = False
        for rt in self._axes:
            self._send_rpdo(rt, Command.QUICK_STOP.controlword, 0)
        self._sync()

    def disable(self) -> None:
        """Velocity 0 and disable voltage to every drive; waits until they are not enabled."""
        self._check_open()
        self._enabled = False
        if not self._configured:
            return
        self._steer(State.SWITCH_ON_DISABLED)

    def health(self) -> BankHealth:
        now = self.clock.now()
        axes = []
        for i, rt in enumerate(self._axes):
            state = self._state(rt)
            hb = rt.heartbeat_time_s
            axes.append(
                AxisHealth(
                    axis=i,
                    name=rt.axis.label,
                    state=self._state_name(rt),
                    fault=(state is not None and state.is_fault) or rt.emcy_active,
                    fault_code=rt.last_emcy.code if (rt.last_emcy is not None and rt.emcy_active) else 0,
                    last_emcy=rt.last_emcy,
                    heartbeat_age_s=None if hb is None else max(0.0, now - hb),
                    nmt_state=rt.node.nmt.state if rt.heartbeat_time_s is not None else None,
                )
            )
        return BankHealth(timestamp_s=now, axes=tuple(axes))

    def close(self) -> None:
        """Stop listening; the bus is shut down only if this bank opened it. Sends nothing."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._own_bus:
                self.network.disconnect()
            else:
                if self.network.notifier is not None:
                    self.network.notifier.stop(1.0)
        except (can.CanError, OSError) as exc:  # pragma: no cover - interface-specific
            log.warning("closing the CAN bus: %s", exc)

    def __enter__(self) -> CanopenBank:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- heartbeat -----------------------------------------------------------------------------
    def service(self) -> None:
        """Produce the master heartbeat if one is due on the clock. Every bank call does this; a
        caller that sits idle while drives stay enabled must call it at least every heartbeat period."""
        now = self.clock.now()
        if self._next_heartbeat_s is None or now >= self._next_heartbeat_s:
            # 0x05 = operational (CiA 301 heartbeat state byte).
            self._send(0x700 + self.master_node_id, b"\x05")
            if self._next_heartbeat_s is None or now - self._next_heartbeat_s > self.heartbeat_period_s:
                self._next_heartbeat_s = now + self.heartbeat_period_s
            else:
                self._next_heartbeat_s += self.heartbeat_period_s

    # -- SDO access for commissioning (never position or velocity) -------------------------------
    def sdo_read(self, axis: int, index: int, subindex: int = 0) -> int | float | str | bytes:
        """Read one object by SDO. Position and velocity values (0x6063, 0x6064, 0x6069, 0x606C) are
        refused: this design has no encoders, and the bank does not read them even on request."""
        rt = self._axes[axis]
        if index in cia402.FORBIDDEN_READS:
            raise DriveFault(f"{rt.axis.label}: refused to read 0x{index:04X}: no position/velocity is read")
        return self._sdo_upload(rt, index, subindex)

    # -- internals -----------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise BusError("the CANopen bank is closed")

    def _send(self, can_id: int, data: bytes) -> None:
        try:
            self.network.send_message(can_id, data)
        except can.CanError as exc:
            raise BusError(f"CAN send of 0x{can_id:03X} failed: {exc}") from None

    def _sync(self) -> None:
        try:
            self.network.sync.transmit()
        except can.CanError as exc:
            raise BusError(f"CAN send of SYNC failed: {exc}") from None
        self.service()

    def _send_rpdo(self, rt: _AxisRuntime, controlword: int, raw_velocity: int) -> None:
        # RPDO1's layout is the one _configure_axis wrote (0x6040 UNSIGNED16, then 0x60FF INTEGER32),
        # so it is packed directly rather than through canopen's PdoVariable setters (measured on the
        # virtual bus, 6 drives: 420 → 300 µs median per set_velocities; the loop pays it every frame).
        cw = controlword & 0xFFFF
        rt.last_controlword = cw
        try:
            self.network.send_message(rt.rpdo_cob_id, _RPDO1.pack(cw, int(raw_velocity)))
        except can.CanError as exc:
            raise BusError(f"{rt.axis.label}: RPDO send failed: {exc}") from None

    def _attach_consumers(self, rt: _AxisRuntime) -> None:
        node_id = rt.axis.node_id

        def on_heartbeat(can_id: int, data: bytearray, timestamp: float) -> None:
            if len(data) >= 1:
                rt.heartbeat_time_s = self.clock.now()

        def on_emcy(entry: EmcyError) -> None:
            rt.emcy_active = entry.code & 0xFF00 != 0
            rt.last_emcy = EmcyRecord(
                code=entry.code,
                register=entry.register,
                data=bytes(entry.data),
                timestamp_s=self.clock.now(),
                text=entry.get_desc(),
            )

        self.network.subscribe(0x700 + node_id, on_heartbeat)
        rt.node.emcy.add_callback(on_emcy)

    def _on_tpdo1(self, rt: _AxisRuntime, can_id: int, data: bytearray, timestamp: float) -> None:
        self._on_status(rt, data)

    def _on_status(self, rt: _AxisRuntime, data: bytes | bytearray | None) -> None:
        """TPDO1 of ``rt``'s drive (the notifier thread): its layout is the one _configure_axis wrote
        (0x6041 UNSIGNED16 alone), so the statusword is unpacked directly."""
        # A short TPDO1 (a drive mapping something else, a corrupted frame) is no status: keep the
        # last good one and count nothing, so that nothing waiting for a fresh status is released.
        if data is None or len(data) < _TPDO1.size:
            log.warning("%s: undecodable TPDO1 %r", rt.axis.label, None if data is None else bytes(data))
            return
        sw = _TPDO1.unpack_from(data)[0]
        with self._status_cond:
            rt.statusword = sw
            rt.status_count += 1
            rt.status_time_s = self.clock.now()
            if self._status_waiting:
                self._status_cond.notify_all()

    def _state(self, rt: _AxisRuntime) -> State | None:
        return None if rt.statusword is None else _decode_state(rt.statusword)

    def _state_name(self, rt: _AxisRuntime) -> str:
        s = self._state(rt)
        return (
            s.name
            if s is not None
            else ("UNKNOWN" if rt.statusword is None else f"UNKNOWN(0x{rt.statusword:04X})")
        )

    @staticmethod
    def _emcy_text(rt: _AxisRuntime) -> str:
        e = rt.last_emcy
        if e is None:
            return ""
        return f" (last EMCY 0x{e.code:04X} {e.text})".rstrip()

    # SDO with typed errors -------------------------------------------------------------------
    def _sdo_target(self, rt: _AxisRuntime, index: int, subindex: int) -> Any:
        try:
            obj = rt.node.sdo[index]
            return obj[subindex] if not isinstance(obj, canopen.sdo.SdoVariable) else obj
        except KeyError:
            raise ConfigError(
                str(rt.axis.drive.eds),
                f"node {rt.axis.node_id}",
                f"object 0x{index:04X}:{subindex} not in the dictionary",
            ) from None

    def _sdo_upload(self, rt: _AxisRuntime, index: int, subindex: int) -> Any:
        var = self._sdo_target(rt, index, subindex)
        try:
            return var.raw
        except SdoAbortedError as exc:
            raise DriveFault(
                f"{rt.axis.label}: SDO read of 0x{index:04X}:{subindex} aborted: {exc}"
            ) from None
        except SdoCommunicationError as exc:
            raise BusTimeout(
                f"{rt.axis.label}: no SDO answer reading 0x{index:04X}:{subindex} within {self.sdo_timeout_s:g} s ({exc})"
            ) from None
        except can.CanError as exc:
            raise BusError(f"{rt.axis.label}: CAN error reading 0x{index:04X}:{subindex}: {exc}") from None

    def _sdo_download(self, rt: _AxisRuntime, index: int, subindex: int, value: int) -> None:
        var = self._sdo_target(rt, index, subindex)
        try:
            var.raw = value
        except SdoAbortedError as exc:
            raise DriveFault(
                f"{rt.axis.label}: SDO write of 0x{index:04X}:{subindex} ({var.od.name}) = {value} aborted: {exc}"
            ) from None
        except SdoCommunicationError as exc:
            raise BusTimeout(
                f"{rt.axis.label}: no SDO answer writing 0x{index:04X}:{subindex} within {self.sdo_timeout_s:g} s ({exc})"
            ) from None
        except (ValueError, OverflowError, TypeError) as exc:  # value does not fit the object's type
            raise ConfigError(
                str(rt.axis.drive.eds),
                f"node {rt.axis.node_id} 0x{index:04X}:{subindex}",
                f"cannot encode {value}: {exc}",
            ) from None
        except can.CanError as exc:
            raise BusError(f"{rt.axis.label}: CAN error writing 0x{index:04X}:{subindex}: {exc}") from None

    def _configure_axis(self, rt: _AxisRuntime) -> None:
        a = rt.axis
        od = rt.node.object_dictionary
        device_type = int(self._sdo_upload(rt, 0x1000, 0))
        if device_type & 0xFFFF != DEVICE_PROFILE_402:
            raise DriveFault(
                f"{a.label}: device type 0x{device_type:08X} is not a CiA 402 drive (profile {device_type & 0xFFFF})"
            )

        # Mode of operation: csv only where the drive says it supports it.
        mode = MODES.get(a.drive.mode, cia402.MODE_PROFILE_VELOCITY)
        if a.drive.mode in ("csv", "auto"):
            supported = None
            if cia402.SUPPORTED_DRIVE_MODES in od:
                # BaseNode402 reads and caches 0x6502 (a plain SDO read; no encoder involved).
                supported = bool(
                    self._call_sdo(rt, rt.node.is_op_mode_supported, "CYCLIC SYNCHRONOUS VELOCITY")
                )
            if not supported:
                if a.drive.mode == "csv":
                    raise DriveFault(
                        f"{a.label}: mode csv (9) configured but 0x6502 does not list it as supported"
                    )
                mode = cia402.MODE_PROFILE_VELOCITY
            else:
                mode = cia402.MODE_CYCLIC_SYNC_VELOCITY
        rt.mode = mode
        self._sdo_download(rt, cia402.MODES_OF_OPERATION, 0, mode)

        # PDOs: only RPDO1 (controlword + target velocity) and TPDO1 (statusword), both synchronous.
        for pdos, com_base in ((rt.node.rpdo, 0x1400), (rt.node.tpdo, 0x1800)):
            for num, pdo in (pdos.map or {}).items():
                if num == 1:
                    continue
                pdo.enabled = False
                com_index = com_base + num - 1
                current = int(self._sdo_upload(rt, com_index, 1))
                if not current & (1 << 31):  # still valid: set bit 31 ("PDO not valid"), keep its COB-ID
                    self._sdo_download(rt, com_index, 1, (current & 0x1FFFFFFF) | (1 << 31))
        self._map_pdo(rt, rt.node.rpdo[1], 0x200 + a.node_id, [cia402.CONTROLWORD, cia402.TARGET_VELOCITY])
        rt.rpdo_cob_id = 0x200 + a.node_id
        self._map_pdo(rt, rt.node.tpdo[1], 0x180 + a.node_id, [cia402.STATUSWORD])
        # PdoMap.save subscribed canopen's own TPDO1 listener (PdoMap.on_message: a lock, a condition
        # notify and the raw data kept per frame), which nothing here reads: off the network, so that
        # the notifier thread runs only this bank's consumer below (measured, six TPDOs dispatched by
        # ``network.notify``: 30 → 21 µs).
        self._drop_listener(rt.node.tpdo[1].cob_id, rt.node.tpdo[1].on_message)
        if not rt.status_subscribed:
            # TPDO1 straight from the network, not through canopen's PdoMap listener and BaseNode402's
            # tpdo_values cache (``setup_pdos``), which this bank never reads: the notifier thread
            # handles one TPDO per drive on every SYNC, and the PdoMap path (variable getters, their
            # debug-formatted names) was half of it (measured, six TPDOs dispatched by
            # ``network.notify``: 73 → 35 µs). The mapping is the one _map_pdo has just written.
            self.network.subscribe(0x180 + a.node_id, functools.partial(self._on_tpdo1, rt))
            rt.status_subscribed = True

        # Ramps (profile velocity), in drive units per second.
        for value_si, index in (
            (a.drive.acceleration_si, cia402.PROFILE_ACCELERATION),
            (a.drive.deceleration_si, cia402.PROFILE_DECELERATION),
        ):
            if value_si and index in od:
                raw = max(1, round(abs(value_si * a.scaling.raw_per_joint_si)))
                self._sdo_download(rt, index, 0, raw)

        # Heartbeats: the drive consumes the master's, and produces its own.
        if a.drive.consumer_timeout_ms:
            if 0x1016 not in od:
                raise DriveFault(
                    f"{a.label}: no consumer heartbeat 0x1016: the drive could not stop on master loss"
                )
            self._sdo_download(rt, 0x1016, 1, (self.master_node_id << 16) | a.drive.consumer_timeout_ms)
        if 0x1017 in od:
            self._sdo_download(rt, 0x1017, 0, a.drive.producer_heartbeat_ms)

        # Initial state by SDO (the statusword is allowed; TPDO1 keeps it fresh from here on).
        sw = int(self._sdo_upload(rt, cia402.STATUSWORD, 0))
        with self._status_cond:
            rt.statusword = sw
            rt.status_time_s = self.clock.now()

    def _call_sdo(self, rt: _AxisRuntime, fn: Any, *args: Any) -> Any:
        try:
            return fn(*args)
        except SdoAbortedError as exc:
            raise DriveFault(f"{rt.axis.label}: SDO aborted: {exc}") from None
        except SdoCommunicationError as exc:
            raise BusTimeout(
                f"{rt.axis.label}: no SDO answer within {self.sdo_timeout_s:g} s ({exc})"
            ) from None

    def _drop_listener(self, cob_id: int, callback: Any) -> None:
        """Every registration of ``callback`` for ``cob_id`` off the network (a reconfiguration saves
        the PDO, and so subscribes it, again)."""
        while callback in self.network.subscribers.get(cob_id, ()):
            self.network.unsubscribe(cob_id, callback)

    def _map_pdo(self, rt: _AxisRuntime, pdo: Any, cob_id: int, indices: list[int]) -> None:
        pdo.clear()
        for index in indices:
            if pdo.add_variable(index) is None:
                raise ConfigError(
                    str(rt.axis.drive.eds), f"node {rt.axis.node_id}", f"cannot map 0x{index:04X} into a PDO"
                )
        pdo.cob_id = cob_id
        pdo.trans_type = 1  # synchronous, every SYNC
        pdo.rtr_allowed = False
        pdo.enabled = True
        self._call_sdo(rt, pdo.save)

    def _sync_and_wait(self, commands: list[int | None]) -> None:
        """Send the given controlwords (None: no RPDO), one SYNC, and wait for every drive's next TPDO."""
        with self._status_cond:
            before = [rt.status_count for rt in self._axes]
        for rt, cw in zip(self._axes, commands):
            if cw is not None:
                self._send_rpdo(rt, cw, 0)
        self._sync()
        step_timeout = max(0.05, 10 * self.sdo_timeout_s / 3)
        deadline = time.monotonic() + step_timeout
        with self._status_cond:
            self._status_waiting += 1
            try:
                while not all(rt.status_count > b for rt, b in zip(self._axes, before)):
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        break
                    self._status_cond.wait(remaining)
            finally:
                self._status_waiting -= 1

    def _steer(self, target: State) -> None:
        """Step every drive toward ``target`` (one command per SYNC) until all are there."""
        deadline = time.monotonic() + self.state_timeout_s
        while True:
            commands: list[int | None] = []
            done = True
            for rt in self._axes:
                state = self._state(rt)
                if state is target or (
                    target is State.SWITCH_ON_DISABLED and state is not None and state.is_fault
                ):
                    # there already (a faulted drive is not enabled either: nothing to disable)
                    commands.append(
                        Command.ENABLE_OPERATION.controlword
                        if target is State.OPERATION_ENABLED
                        else Command.DISABLE_VOLTAGE.controlword
                    )
                    continue
                done = False
                cmd = cia402.next_command(state, target) if state is not None else None
                if cmd is Command.FAULT_RESET and rt.last_controlword & 0x80:
                    cw = 0  # fault reset acts on a rising edge of bit 7: drop it first
                elif cmd is None:
                    cw = (
                        rt.last_controlword if state is not None else 0
                    )  # wait for the drive's own transition
                else:
                    cw = cmd.controlword
                commands.append(cw)
            if done:
                return
            if time.monotonic() > deadline:
                late = [
                    f"{rt.axis.label} in {self._state_name(rt)}"
                    for rt in self._axes
                    if self._state(rt) is not target
                ]
                raise BusTimeout(
                    f"drives did not reach {target.name} within {self.state_timeout_s:g} s: "
                    + ", ".join(late)
                )
            self._sync_and_wait(commands)
