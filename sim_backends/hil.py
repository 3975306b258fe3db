"""The hardware-in-the-loop world: plant + one simulated CiA 402 drive per actuator on a python-can bus.

A controller talks to the world exactly as to hardware: it opens its own python-can bus on the same
channel (``interface="virtual"`` in one process; :mod:`jointfree.sim_backends.serve` for another
process) and runs the production CANopen master, :class:`jointfree.drivers.canopen_bank.CanopenBank`,
built from :attr:`HilWorld.axes` (the same node ids, dictionaries and scaling the drives use)::

    clock = VirtualClock()
    world = HilWorld("gough_stewart", channel="test-1", clock=clock, effects=load_effects(path))
    bank = CanopenBank(world.axes, clock, interface="virtual", channel="test-1")
    bank.configure(); bank.enable()       # SDO and state-machine traffic is answered by the pump thread
    for each control cycle:
        bank.set_velocities(qdot)         # one RPDO per drive + one SYNC
        world.step(cycle_s)               # drives process them, THEN physics runs (lock-step)
        frame = camera.read(...)          # the simulated camera reads world.true_pose()
    world.close()

Determinism: the simulator side never uses a notifier thread for physics-relevant traffic. Each
:meth:`HilWorld.step` first pumps every frame already on the bus (``recv(timeout=0)``, synchronous),
then advances drives and plant in fixed steps on the virtual clock; heartbeats, EMCY and TPDOs are
produced inside those steps. A background pump thread answers frames while nobody steps (SDO during
the controller's configuration, state changes during enable). Pump and step share one lock and the
virtual clock only moves inside step, but that does NOT make them interchangeable: a frame the thread
handles between two of the controller's sends is answered before the later ones arrive, and its
answer reaches the controller's queue (and ``can.log``) at a point set by thread scheduling — a
lock-step run that kept the thread running through its control cycles wrote a different ``can.log``
from one run to the next with the same seed. A run is reproducible only once the thread is stopped:
the lock-step runner stops it (:meth:`SimBus.stop_thread`) right after enable, before the first
control cycle; configuration and enable are request/answer exchanges in which the controller waits for
each answer, with the virtual clock standing still, so their traffic order is the protocol's, not the
scheduler's. Randomness (frame loss) comes from ``np.random.default_rng(seed)``.

Speed: each frame goes only to the drives it can concern (COB-ID dispatch, :meth:`SimBus._route`), and
the in-process channel copies frames cheaply (:class:`VirtualChannelBus`); a lock-step control cycle
of the hexapod carries about 16 frames (6 RPDOs, the SYNC, 6 statusword TPDOs, heartbeats).

Truth (``true_pose``, ``true_joint_positions``) is for the simulated camera and for tests only; the
controller never reads it.
"""

from __future__ import annotations

import heapq
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import canopen
import numpy as np

from jointfree.clock import Clock, VirtualClock, WallClock
from jointfree.config import Section
from jointfree.control.kinematics.base import ParallelRobot
from jointfree.drivers.axis import AxisScaling
from jointfree.drivers.canopen_bank import CanAxis, Cia402DriveType, axes_from_section, load_drive_type
from jointfree.errors import BusError, ConfigError
from jointfree.sim_backends.cia402_drive import (
    EMCY_GENERIC,
    EMCY_MOTOR_BLOCKED,
    ForbiddenRead,
    SimulatedCia402Drive,
    shipped_eds,
)
from jointfree.sim_backends.effects import DEFAULT_DT_S, EffectSpec, load_effects
from jointfree.sim_backends.plant import Plant, StopHit
from jointfree.sim_backends.virtual_bus import VirtualChannelBus

REVOLUTE_KINDS = ("five_bar", "par4")
DEFAULT_DRIVE_TYPE = "jointfree_sim"
REAL_EDS_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real" / "eds"


def builtin_drive_type(robot: ParallelRobot) -> Cia402DriveType:
    """A drive type that needs no config file: the shipped EDS, cyclic synchronous velocity (no ramp,
    so the joints follow the effects model exactly), rpm at the motor.

    Gear 26:1 and a 5 mm screw lead per prismatic leg (a maxon GP52C-like gearhead), 100:1 for a
    revolute joint: 1 rpm is 3.2 µm/s at a leg, 1.0e-3 rad/s at a revolute joint.
    """
    revolute = robot.kind in REVOLUTE_KINDS
    scaling = (
        AxisScaling(gear_ratio=100.0, lead_m=None, unit="rpm")
        if revolute
        else AxisScaling(gear_ratio=26.0, lead_m=0.005, unit="rpm")
    )
    return Cia402DriveType(
        name="jointfree_sim_builtin",
        eds=shipped_eds(),
        mode="csv",
        scaling=scaling,
        producer_heartbeat_ms=100,
        consumer_timeout_ms=300,
        source=str(shipped_eds()),
    )


def default_drive_type(robot: ParallelRobot) -> Cia402DriveType:
    """The simulator's default drive: ``configs/drives/jointfree_sim.toml`` — the one config a controller
    in another process also finds, so both sides agree on scaling — for prismatic robots; the
    :func:`builtin_drive_type` when that file is absent or the robot's joints are revolute (the shipped
    file describes a screw axis).
    """
    if robot.kind not in REVOLUTE_KINDS:
        try:
            return load_drive_type(DEFAULT_DRIVE_TYPE)
        except ConfigError:
            pass
    return builtin_drive_type(robot)


def resolve_axes(
    robot: ParallelRobot,
    *,
    axes: Sequence[CanAxis] | None = None,
    drive_type: str | Path | Cia402DriveType | None = None,
    node_ids: Sequence[int] | None = None,
    eds_dirs: Sequence[str | Path] = (),
) -> list[CanAxis]:
    """Which drives simulate the robot's actuators, in leg order.

    Precedence: explicit ``axes``; a ``drive_type`` (name, TOML path or object) on ``node_ids``
    (default 1…n); the robot file's ``[drives]`` section (read by the drivers' own parser); the
    simulator's :func:`default_drive_type` on nodes 1…n. Real vendor dictionaries are found in ``eds_dirs`` and in
    ``../shared/data/real/eds/``.
    """
    n = robot.n_legs
    dirs = [*eds_dirs, REAL_EDS_DIR]
    if axes is None:
        if drive_type is not None:
            dt = (
                drive_type
                if isinstance(drive_type, Cia402DriveType)
                else load_drive_type(drive_type, eds_dirs=dirs)
            )
            ids = list(node_ids) if node_ids is not None else list(range(1, n + 1))
            axes = [
                CanAxis(node_id=i, drive=dt, scaling=dt.scaling, max_velocity_si=dt.max_velocity_si)
                for i in ids
            ]
        elif "drives" in getattr(robot, "sections", {}):
            sec = Section(dict(robot.sections["drives"]), source=robot.source, path="drives")
            bus = sec.string("bus", "canopen")
            if bus != "canopen":
                raise sec.error(
                    "bus", f"the CANopen HIL world simulates canopen drives, this robot's are {bus!r}"
                )
            axes = axes_from_section(sec, eds_dirs=dirs)
        else:
            dt = default_drive_type(robot)
            ids = list(node_ids) if node_ids is not None else list(range(1, n + 1))
            axes = [CanAxis(node_id=i, drive=dt, scaling=dt.scaling) for i in ids]
    axes = list(axes)
    if len(axes) != n:
        raise ConfigError(robot.source or robot.name, "drives", f"{len(axes)} drives for {n} actuators")
    return axes


# -- the simulator's side of the bus ---------------------------------------------------------------


class _SimNetwork(canopen.Network):
    """A canopen Network that sends through the SimBus (fault injection) and never starts a notifier."""

    def __init__(self, simbus: SimBus) -> None:
        super().__init__(simbus.bus)
        self._simbus = simbus

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self._simbus.send(can_id, bytes(data), remote)


@dataclass
class BusStats:
    """Frame counters of the simulator's side of the bus."""

    received: int = 0
    sent: int = 0
    dropped_in: int = 0
    dropped_out: int = 0
    delayed: int = 0


class SimBus:
    """The simulator's end of one CAN bus: drives, synchronous pump, fault injection.

    Args:
        clock: the simulation clock (delays and bus-off durations are on it).
        bus: an open python-can bus, or None to open ``can.Bus(interface=…, channel=…)``.
        rng: randomness for frame loss.
    """

    def __init__(
        self,
        clock: Clock,
        *,
        bus: can.BusABC | None = None,
        interface: str = "virtual",
        channel: str | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        self.clock = clock
        if bus is None:
            if channel is None:
                raise ConfigError("SimBus", "channel", "a channel name is required")
            try:
                bus = (
                    VirtualChannelBus(channel=channel, receive_own_messages=False)
                    if interface == "virtual"
                    else can.Bus(interface=interface, channel=channel, receive_own_messages=False)
                )
            except (can.CanError, OSError, ValueError) as exc:
                raise BusError(f"cannot open simulator bus {interface}:{channel}: {exc}") from None
        self.bus = bus
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.lock = threading.RLock()
        self.network = _SimNetwork(self)
        self.drives: list[SimulatedCia402Drive] = []
        self._routes: dict[int, list[SimulatedCia402Drive]] = {}
        self._route_versions: tuple[tuple[int, int], ...] | None = None
        self.stats = BusStats()
        self.loss_in = 0.0
        self.loss_out = 0.0
        self.delay_s = 0.0
        self.bus_off_until: float | None = None
        self._pending: list[tuple[float, int, str, int, bytes, bool]] = []  # (due, seq, dir, id, data, rtr)
        self._seq = 0
        self.trace: list[tuple[float, str, int, bytes]] | None = None
        """Set to a list to record (t_s, "rx"|"tx", can_id, data) of every frame handled or sent."""
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._closed = False

    def add(self, drive: SimulatedCia402Drive) -> None:
        drive.attach(self.network)
        self.drives.append(drive)

    # -- frames ------------------------------------------------------------------------------------
    def _bus_off(self) -> bool:
        return self.bus_off_until is not None and self.clock.now() < self.bus_off_until

    def send(self, can_id: int, data: bytes, remote: bool = False) -> None:
        """Send from the simulator side (drives), through loss, delay and bus-off."""
        if self._bus_off():
            self.stats.dropped_out += 1
            return
        if self.loss_out > 0 and self.rng.random() < self.loss_out:
            self.stats.dropped_out += 1
            return
        if self.delay_s > 0:
            self._queue(self.clock.now() + self.delay_s, "tx", can_id, data, remote)
            return
        self._transmit(can_id, data, remote)

    def _transmit(self, can_id: int, data: bytes, remote: bool) -> None:
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False, is_remote_frame=remote)
        try:
            self.bus.send(msg)
        except can.CanError:
            self.stats.dropped_out += 1
            return
        self.stats.sent += 1
        if self.trace is not None:
            self.trace.append((self.clock.now(), "tx", can_id, bytes(data)))

    def _queue(self, due: float, direction: str, can_id: int, data: bytes, remote: bool) -> None:
        self._seq += 1
        self.stats.delayed += 1
        heapq.heappush(self._pending, (due, self._seq, direction, can_id, data, remote))

    def _receive(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_extended_id:
            return
        self.stats.received += 1
        data = bytes(msg.data)
        if self._bus_off() or (self.loss_in > 0 and self.rng.random() < self.loss_in):
            self.stats.dropped_in += 1
            return
        if self.delay_s > 0:
            self._queue(self.clock.now() + self.delay_s, "rx", msg.arbitration_id, data, msg.is_remote_frame)
            return
        self._dispatch(msg.arbitration_id, data, msg.is_remote_frame)

    def _dispatch(self, can_id: int, data: bytes, remote: bool) -> None:
        if self.trace is not None:
            self.trace.append((self.clock.now(), "rx", can_id, data))
        for drive in self._route(can_id):
            drive.on_frame(can_id, data, remote)

    def _route(self, can_id: int) -> Sequence[SimulatedCia402Drive]:
        """The drives a frame can concern, in bus order (COB-ID dispatch): NMT and heartbeats go to
        every drive, any other id to the drives whose :meth:`~SimulatedCia402Drive.frame_ids` hold it
        (an RPDO to its one drive, the SYNC to all) — the others would ignore it."""
        if can_id == 0x000 or 0x701 <= can_id <= 0x77F:
            return self.drives
        # Keyed on the drives themselves too: a drive added, removed or replaced by another at the
        # same routing version must rebuild the table as surely as a PDO remap does.
        versions = tuple((id(d), d.routing_version) for d in self.drives)
        if versions != self._route_versions:
            routes: dict[int, list[SimulatedCia402Drive]] = {}
            for d in self.drives:
                for i in d.frame_ids():
                    routes.setdefault(i, []).append(d)
            self._routes, self._route_versions = routes, versions
        return self._routes.get(can_id, ())

    def pump(self) -> int:
        """Handle every frame already on the bus, and every delayed frame now due. Returns how many."""
        with self.lock:
            n = 0
            while True:
                try:
                    msg = self.bus.recv(timeout=0)
                except can.CanError:
                    break
                if msg is None:
                    break
                self._receive(msg)
                n += 1
            now = self.clock.now()
            while self._pending and self._pending[0][0] <= now + 1e-12:
                _due, _seq, direction, can_id, data, remote = heapq.heappop(self._pending)
                if direction == "rx":
                    self._dispatch(can_id, data, remote)
                else:
                    self._transmit(can_id, data, remote)
                n += 1
            return n

    # -- background pump ------------------------------------------------------------------------------
    def start(self) -> None:
        """Answer frames while nobody steps (SDO, state changes): a thread that polls under the lock."""
        if self._thread is not None:
            if self._thread.is_alive():
                if self._stop.is_set():  # a stop that timed out: this thread has not ended yet
                    raise BusError("the simulator's pump thread did not stop; cannot start another")
                return
            self._thread = None
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="jointfree-simbus-pump", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        idle = 0.0002
        while not self._stop.is_set():
            try:
                n = self.pump()
            except Exception:  # never let a malformed frame kill the pump; the drive ignores it
                n = 0
            # Short polls right after traffic (SDO round trips), longer ones when the bus is quiet.
            idle = 0.0002 if n else min(idle * 2, 0.002)
            self._stop.wait(idle)

    @property
    def thread_alive(self) -> bool:
        """True while the background pump thread runs (also after a stop that timed out)."""
        return self._thread is not None and self._thread.is_alive()

    def stop_thread(self, join_timeout_s: float = 2.0) -> None:
        """Stop the background pump (idempotent; :meth:`start` restarts it). In lock-step, once the
        controller no longer blocks on answers (after configuration and enable), every frame is handled
        by the world's own synchronous pump at the start of each step; the thread would only keep
        waking up (every 0.2–2 ms of wall time) to find the bus lock taken. A thread still running
        after ``join_timeout_s`` (wall time) is kept: :meth:`start` refuses to run a second one."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=join_timeout_s)
            if self._thread.is_alive():
                # Still inside a pump (a handler blocked?): keep the reference so that start() does not
                # run a second pump beside it; the set stop event ends it after that pump returns.
                return
            self._thread = None

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.stop_thread()
        self.bus.shutdown()


# -- the world ----------------------------------------------------------------------------------------


class HilWorld:
    """Plant + simulated drives + bus + clock, stepped in lock-step.

    Args:
        robot: a robot name/path or model (nominal).
        channel: the python-can channel the controller also opens (required for ``interface="virtual"``).
        truth: the TRUE geometry (see :func:`jointfree.sim_backends.plant.truth_robot`; ``"real"`` for
            the hexapod of ``hexapod_geometry.json``).
        effects: actuator effects (specs or a TOML path).
        axes / drive_type / node_ids / eds_dirs: which drives (see :func:`resolve_axes`).
        clock: a :class:`VirtualClock` (default, lock-step) or a :class:`WallClock` (live runs, serve).
        dt_s: the plant step (1 kHz default).
        seed: seeds the frame-loss randomness.
        stop_fault_speed_si: a leg arriving at a hard stop faster than this faults its drive with EMCY
            0x7121 (motor blocked), m/s or rad/s; slower arrivals just push (statusword bit 11).
        interface / bus: the simulator's python-can bus (default virtual on ``channel``).
        pump_thread: run the background pump (needed when the controller blocks on SDO/state changes
            in the same process; off only in tests that pump by hand).
    """

    def __init__(
        self,
        robot: str | Path | ParallelRobot,
        *,
        channel: str | None = None,
        truth: str | Path | ParallelRobot | None = None,
        effects: Sequence[EffectSpec] | str | Path = (),
        axes: Sequence[CanAxis] | None = None,
        drive_type: str | Path | Cia402DriveType | None = None,
        node_ids: Sequence[int] | None = None,
        eds_dirs: Sequence[str | Path] = (),
        clock: VirtualClock | WallClock | None = None,
        dt_s: float = DEFAULT_DT_S,
        seed: int = 0,
        stop_fault_speed_si: float = 0.01,
        interface: str = "virtual",
        bus: can.BusABC | None = None,
        pump_thread: bool = True,
        q0: np.ndarray | None = None,
    ) -> None:
        if not isinstance(robot, ParallelRobot):
            from jointfree.robots import load_robot

            robot = load_robot(robot)
        self.robot = robot
        self.clock: VirtualClock | WallClock = clock if clock is not None else VirtualClock()
        self.lockstep = isinstance(self.clock, VirtualClock)
        specs = load_effects(effects) if isinstance(effects, (str, Path)) else list(effects)
        self.plant = Plant(robot, truth=truth, effects=specs, dt_s=dt_s, q0=q0, start_s=self.clock.now())
        self.dt_s = float(dt_s)
        self.stop_fault_speed_si = float(stop_fault_speed_si)
        self.axes = resolve_axes(
            robot, axes=axes, drive_type=drive_type, node_ids=node_ids, eds_dirs=eds_dirs
        )
        self.channel = channel
        self.interface = interface
        self.rng = np.random.default_rng(seed)
        self.simbus = SimBus(self.clock, bus=bus, interface=interface, channel=channel, rng=self.rng)
        self.drives: list[SimulatedCia402Drive] = []
        try:
            for a in self.axes:
                drive = SimulatedCia402Drive(a.node_id, a.drive.eds, clock=self.clock, scaling=a.scaling)
                self.simbus.add(drive)
                self.drives.append(drive)
        except BaseException:
            self.simbus.close()
            raise
        self._t0 = self.clock.now()
        self._steps = 0
        self._recoveries: list[tuple[float, int | None]] = []  # (t, node or None = whole bus)
        self.stop_hits: list[StopHit] = []
        with self.simbus.lock:
            for d in self.drives:
                d.boot()
        if pump_thread:
            self.simbus.start()

    # -- access -------------------------------------------------------------------------------------
    @property
    def nodes(self) -> list[int]:
        return [d.id for d in self.drives]

    def drive(self, node_id: int) -> SimulatedCia402Drive:
        for d in self.drives:
            if d.id == node_id:
                return d
        raise ConfigError(
            "HilWorld", "node", f"no simulated drive with node id {node_id} (have {self.nodes})"
        )

    @property
    def can_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``can.Bus(**kw)`` that reach this world (in-process virtual bus)."""
        return {"interface": self.interface, "channel": self.channel}

    def true_pose(self) -> np.ndarray:
        """base_T_platform (4, 4) of the TRUE geometry now. Simulation truth: the controller never uses it."""
        with self.simbus.lock:
            return self.plant.true_pose()

    def true_joint_positions(self) -> np.ndarray:
        """True joint positions (n,), m or rad. Simulation truth: the controller never uses it."""
        with self.simbus.lock:
            return self.plant.q

    @property
    def t_s(self) -> float:
        """Simulation time of the plant, s."""
        return self._t0 + self._steps * self.dt_s

    def forbidden_reads(self) -> dict[int, list[ForbiddenRead]]:
        """Per node: every read of a position/velocity actual value (should be empty)."""
        return {d.id: list(d.forbidden_reads) for d in self.drives}

    # -- stepping -----------------------------------------------------------------------------------
    def step(self, dt_s: float) -> None:
        """Advance by ``dt_s`` (whole plant steps, at least one) after handling all frames on the bus."""
        n = max(1, round(dt_s / self.dt_s))
        self.step_until(self.t_s + n * self.dt_s)

    def step_until(self, t_s: float, on_step: Callable[[float], None] | None = None) -> None:
        """Advance in plant steps until ``t_s`` (the last step may end up to one step past it).

        Lock-step (virtual clock): the clock is set to each step's end. Live (wall clock): call this with
        ``clock.now()`` to catch the plant up with wall time. Runs of steps in which no frame arrives and
        no drive has anything to do (see :meth:`_quiet_steps`) are integrated in one vectorised call.

        ``on_step(t)``: called after each step, or batch of quiet steps, with the plant time at its start
        (a batch sends no frame, so a bus tap drained there stamps each frame with the start of the
        step that sent it, as stepping one at a time would).
        """
        with self.simbus.lock:
            while self.t_s < t_s - 1e-9:
                t_before = self.t_s
                handled = self.simbus.pump()
                k = 0 if handled else self._quiet_steps(t_s)
                if k < 2 or not self._step_batch(k):
                    self._step_body()
                if on_step is not None:
                    on_step(t_before)

    # Longest run of plant steps batched in one call (0 or 1: every plant step through Plant.step).
    MAX_BATCH_STEPS = 64

    def _quiet_steps(self, t_s: float) -> int:
        """How many of the next plant steps (before ``t_s``) can run as one batch: 0 when any can't.

        Only in lock-step, with the clock at the plant's time, no delayed frame or bus recovery waiting,
        and then as many steps as every drive stays quiet (see
        :meth:`SimulatedCia402Drive.quiet_steps`): between bus events and drive deadlines nothing but
        the plant changes, so the steps give the same run as one at a time.
        """
        if not self.lockstep or self._recoveries or self.simbus._pending or self.simbus.delay_s > 0:
            return 0
        if self.clock.now() != self.t_s:
            return 0
        # Start times of the candidate steps, computed exactly as t_s is after each step.
        times: list[float] = []
        for i in range(self.MAX_BATCH_STEPS):
            t = self._t0 + (self._steps + i) * self.dt_s
            if not t < t_s - 1e-9:
                break
            times.append(t)
        self._quiet_demands: list[list[float]] = []
        for d in self.drives:
            if len(times) < 2:
                return 0
            demands = d.quiet_steps(times, self.dt_s)
            times = times[: len(demands)]
            self._quiet_demands.append(demands)
        return len(times) if len(times) >= 2 else 0

    def _step_batch(self, k: int) -> bool:
        """Up to ``k`` quiet plant steps in one vectorised call; False if none could be taken."""
        raw = np.array([dem[:k] for dem in self._quiet_demands]).T  # (k, n) drive units
        v = raw / np.array([d._raw_per_si for d in self.drives])  # as demand_velocity_si
        taken = self.plant.step_many(v, k)
        if taken == 0:
            return False
        for j, d in enumerate(self.drives):
            d.hold_demand(float(raw[taken - 1, j]))
        self._finish_steps(taken)
        return True

    def _step_body(self) -> None:
        now = self.clock.now()
        for t_rec, node in [r for r in self._recoveries if r[0] <= now + 1e-12]:
            self._recoveries.remove((t_rec, node))
            for d in self.drives if node is None else [self.drive(node)]:
                d.bus_recover()
        v = np.array([d.step(self.dt_s) for d in self.drives])
        hits = self.plant.step(v)
        for hit in hits:
            self.stop_hits.append(hit)
            if hit.speed >= self.stop_fault_speed_si:
                self.drives[hit.actuator - 1].inject_fault(EMCY_MOTOR_BLOCKED)
        self._finish_steps(1)

    def _finish_steps(self, n_steps: int) -> None:
        """After ``n_steps`` plant steps: drives see what the plant did, clock and pending frames follow."""
        q_motor, qdot = self.plant.motor_q, self.plant.qdot
        for j, d in enumerate(self.drives):
            d.at_hard_stop = bool(self.plant.at_stop[j])
            d.set_actual(float(q_motor[j]), float(qdot[j]))
        self._steps += n_steps
        if isinstance(self.clock, VirtualClock):
            self.clock.set(max(self.clock.now(), self.t_s))
        self.simbus.pump()  # frames due by the new time (delays) go out now

    def run_live(self, stop: threading.Event, *, max_lag_s: float = 0.5) -> None:
        """Wall-clock loop (serve): keep the plant caught up with ``clock.now()`` until ``stop`` is set.

        If the host falls behind by more than ``max_lag_s`` the plant skips ahead (it does not try to
        replay lost time at full speed).
        """
        while not stop.is_set():
            now = self.clock.now()
            if now - self.t_s > max_lag_s:
                with self.simbus.lock:
                    self._steps = int((now - self._t0) / self.dt_s)
            self.step_until(now)
            stop.wait(self.dt_s)

    # -- fault injection ------------------------------------------------------------------------------
    def inject_fault(self, node_id: int, code: int = EMCY_GENERIC, *, persistent: bool = False) -> None:
        """Drive ``node_id`` detects a fault: EMCY ``code``, fault reaction, FAULT."""
        with self.simbus.lock:
            self.drive(node_id).inject_fault(code, persistent=persistent)

    def clear_fault(self, node_id: int) -> None:
        with self.simbus.lock:
            self.drive(node_id).clear_fault()

    def set_heartbeat(self, node_id: int, enabled: bool) -> None:
        """Stop (False) or resume the heartbeat of one drive (it otherwise keeps working)."""
        with self.simbus.lock:
            self.drive(node_id).heartbeat_enabled = enabled

    def silence(self, node_id: int, silent: bool = True) -> None:
        """One drive neither sends nor receives (a cut cable); ``False`` reconnects it."""
        with self.simbus.lock:
            self.drive(node_id).silent = silent

    def bus_off(self, duration_s: float, node_id: int | None = None) -> None:
        """Bus-off for ``duration_s`` of simulation time: one drive's (``node_id``) or the whole bus (None).

        A bus-off drive falls silent and takes its 0x6007 reaction; on recovery it sends EMCY 0x8140.
        """
        with self.simbus.lock:
            now = self.clock.now()
            if node_id is None:
                self.simbus.bus_off_until = now + duration_s
                for d in self.drives:
                    d.bus_off()
            else:
                self.drive(node_id).bus_off()
            self._recoveries.append((now + duration_s, node_id))

    def set_frame_loss(self, fraction: float, *, direction: str = "both") -> None:
        """Drop this fraction of frames (0…1) to the drives (``"in"``), from them (``"out"``) or both."""
        if not 0.0 <= fraction <= 1.0:
            raise ConfigError("HilWorld", "frame_loss", f"expected a fraction 0…1, got {fraction}")
        with self.simbus.lock:
            if direction in ("in", "both"):
                self.simbus.loss_in = fraction
            if direction in ("out", "both"):
                self.simbus.loss_out = fraction

    def set_frame_delay(self, delay_ms: float) -> None:
        """Delay every frame, both ways, by ``delay_ms`` of simulation time."""
        if not delay_ms >= 0:
            raise ConfigError("HilWorld", "frame_delay", f"expected >= 0 ms, got {delay_ms}")
        with self.simbus.lock:
            self.simbus.delay_s = delay_ms / 1000.0

    # -- lifecycle ------------------------------------------------------------------------------------
    def close(self) -> None:
        self.simbus.close()

    def __enter__(self) -> HilWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
