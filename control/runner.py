"""Building a run from options or a setup file: robot, camera, vision, law, supervisor, world and bank.

Two entry points share everything after the parts are built (:class:`jointfree.control.loop.ServoLoop`):

* :func:`run_sim` — the simulator: a :class:`jointfree.sim_backends.hil.HilWorld` (plant with actuator
  effects, simulated CiA 402 drives on a python-can virtual channel), the production
  :class:`jointfree.drivers.canopen_bank.CanopenBank` on the same channel, a simulated camera
  (geometric features or rendered images), lock-step on a :class:`jointfree.clock.VirtualClock`.
  Deterministic for a seed.
* :func:`run_servo` — hardware from a setup file (``configs/setups/*.toml``): a real CAN interface and a
  real camera, on the wall clock. The whole file is validated before anything is opened.

Fault injection (issue 10) is part of the simulated run: ``--inject KIND@T[:ARG]``, see
:data:`FAULT_KINDS`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from jointfree.control.kinematics.base import ParallelRobot
from jointfree.errors import ConfigError, JointfreeError

if TYPE_CHECKING:
    from jointfree.sim_backends.virtual_bus import FaultableVirtualBus

# --------------------------------------------------------------------------------------------------
# Fault specifications
# --------------------------------------------------------------------------------------------------
#: kind → (argument meaning, whether an argument is required)
FAULT_KINDS: dict[str, tuple[str, bool]] = {
    "camera-stall": ("optional duration in s (default: for good)", False),
    "tracking-lost": (
        "optional leg number 1…n or 'pattern' (default: the pattern for pose servoing, leg 1 otherwise)",
        False,
    ),
    "nan-features": ("none", False),
    "drive-fault": ("optional actuator number 1…n (default 1)", False),
    "emcy": ("optional actuator number 1…n (default 1)", False),
    "heartbeat-loss": ("optional actuator number 1…n (default 1)", False),
    "can-loss": ("percentage of frames dropped, 0…100", True),
    "can-delay": ("delay of every frame, ms", True),
    "bus-off": ("none", False),
    "controller-kill": ("none (cross-process only: jointfree sim serve + jointfree servo)", False),
}


@dataclass(frozen=True)
class FaultSpec:
    """One injected fault: ``kind`` at run time ``t_s`` (s, run clock) with an optional argument."""

    kind: str
    t_s: float
    arg: str | None = None

    @classmethod
    def parse(cls, text: str) -> FaultSpec:
        """``KIND@T[:ARG]`` (e.g. ``drive-fault@1.5:3``, ``can-loss@0:20``); ConfigError on anything else."""
        where = ("command line", "--inject")
        head, sep, t_part = text.partition("@")
        kind = head.strip()
        if not sep:
            raise ConfigError(*where, f"expected KIND@T[:ARG], got {text!r}")
        if kind not in FAULT_KINDS:
            raise ConfigError(*where, f"unknown fault kind {kind!r} (known: {', '.join(FAULT_KINDS)})")
        t_text, colon, arg = t_part.partition(":")
        try:
            t = float(t_text)
        except ValueError:
            raise ConfigError(*where, f"{text!r}: the time {t_text!r} is not a number of seconds") from None
        if not math.isfinite(t) or t < 0:
            raise ConfigError(*where, f"{text!r}: the time must be a finite number of seconds ≥ 0")
        arg_value = arg.strip() if colon else None
        meaning, required = FAULT_KINDS[kind]
        if required and not arg_value:
            raise ConfigError(*where, f"{text!r}: {kind} needs an argument ({meaning})")
        spec = cls(kind, t, arg_value or None)
        spec.check_argument()
        return spec

    def check_argument(self, n_axes: int | None = None, n_legs: int | None = None) -> None:
        """Validate the argument (against the robot's size when known)."""
        where = ("command line", "--inject")
        k, a = self.kind, self.arg
        if k in ("can-loss", "can-delay", "camera-stall") and a is not None:
            try:
                v = float(a)
            except ValueError:
                raise ConfigError(*where, f"{k}: {a!r} is not a number") from None
            if not math.isfinite(v) or v < 0 or (k == "can-loss" and v > 100):
                raise ConfigError(*where, f"{k}: {a!r} out of range ({FAULT_KINDS[k][0]})")
        if (k in ("drive-fault", "emcy", "heartbeat-loss") and a is not None) and (
            not a.isdigit() or int(a) < 1 or (n_axes is not None and int(a) > n_axes)
        ):
            limit = f"1…{n_axes}" if n_axes else "≥ 1"
            raise ConfigError(*where, f"{k}: actuator {a!r} is not a number {limit}")
        if (k == "tracking-lost" and a is not None and a != "pattern") and (
            not a.isdigit() or int(a) < 1 or (n_legs is not None and int(a) > n_legs)
        ):
            limit = f"1…{n_legs}" if n_legs else "≥ 1"
            raise ConfigError(*where, f"tracking-lost: {a!r} is neither 'pattern' nor a leg number {limit}")
        if k in ("nan-features", "bus-off", "controller-kill") and a is not None:
            raise ConfigError(*where, f"{k} takes no argument, got {a!r}")

    @property
    def actuator(self) -> int:
        """0-based actuator index of a drive fault."""
        return int(self.arg) - 1 if self.arg else 0

    def __str__(self) -> str:
        return f"{self.kind}@{self.t_s:g}" + (f":{self.arg}" if self.arg else "")


def parse_injections(texts: Sequence[str] | None) -> list[FaultSpec]:
    return sorted((FaultSpec.parse(t) for t in texts or ()), key=lambda f: f.t_s)


# --------------------------------------------------------------------------------------------------
# Camera-side fault injection: wrappers around any camera and any vision function
# --------------------------------------------------------------------------------------------------
class FaultyVision:
    """Vision with injected measurement faults on frames captured at or after their time: the pattern
    lost (``pattern_lost_from``), NaN in the features (``nan_from``)."""

    def __init__(self, measure: Callable[[Any], Any]) -> None:
        self.measure = measure
        self.pattern_lost_from = math.inf
        self.nan_from = math.inf

    def __call__(self, frame: Any) -> Any:
        m = self.measure(frame)
        if m is None:
            return m
        t = float(getattr(frame, "timestamp_s", 0.0))
        if t >= self.pattern_lost_from - 1e-9:
            m.cam_T_pattern = None
        if t >= self.nan_from - 1e-9:
            for name in ("cam_T_pattern", "edges", "directions", "moments"):
                a = getattr(m, name)
                if a is not None:
                    a = np.array(a, dtype=float)
                    a.flat[0] = np.nan
                    setattr(m, name, a)
        return m


# --------------------------------------------------------------------------------------------------
# CAN: the session's listener and what a stop command looks like on the bus
# --------------------------------------------------------------------------------------------------
class VirtualCanTap:
    """A listener on a python-can virtual channel, drained synchronously by the loop (no thread): the
    session's ``can.log`` and the first stop command on the bus (the stop latency) come from it."""

    def __init__(self, channel: str) -> None:
        from jointfree.sim_backends.virtual_bus import VirtualChannelBus  # simulator only: loaded lazily

        self.bus = VirtualChannelBus(channel=channel, receive_own_messages=False)

    def drain(self) -> list[can.Message]:
        out: list[can.Message] = []
        while True:
            msg = self.bus.recv(timeout=0.0)
            if msg is None:
                return out
            out.append(msg)

    def close(self) -> None:
        self.bus.shutdown()


def rpdo_stop_frame(node_ids: Sequence[int]) -> Callable[[can.Message], bool]:
    """Predicate: is ``msg`` a stop command to one of ``node_ids`` — an RPDO1 (controlword + target
    velocity, the CanopenBank mapping) with zero velocity or a controlword that is not "enable
    operation" (quick stop, disable), or an NMT stop/pre-operational?"""
    rpdo = {0x200 + n for n in node_ids}

    def is_stop(msg: can.Message) -> bool:
        if msg.arbitration_id in rpdo and len(msg.data) >= 6:
            cw = int.from_bytes(msg.data[0:2], "little")
            v = int.from_bytes(msg.data[2:6], "little", signed=True)
            enable_op = (cw & 0x008F) == 0x000F
            return v == 0 or not enable_op
        if msg.arbitration_id == 0x000 and len(msg.data) >= 1:
            return msg.data[0] in (0x02, 0x80)  # NMT stop / enter pre-operational
        return False

    return is_stop


def motion_frames_after(
    messages: Sequence[can.Message], node_ids: Sequence[int], t_s: float
) -> list[can.Message]:
    """RPDO1 frames commanding a non-zero velocity with operation enabled that come after the first
    stop command at or after ``t_s``, in bus order (there must be none: after a stop, only zero or
    quick-stop commands)."""
    is_stop = rpdo_stop_frame(node_ids)
    rpdo = {0x200 + n for n in node_ids}
    stopped = False
    bad: list[can.Message] = []
    for m in messages:
        if m.arbitration_id not in rpdo or m.timestamp < t_s - 1e-12:
            continue
        if is_stop(m):
            stopped = True
        elif stopped:
            bad.append(m)
    return bad


# --------------------------------------------------------------------------------------------------
# Law and supervisor from options
# --------------------------------------------------------------------------------------------------
LAW_NAMES = ("pose", "leg-direction", "leg-edge", "line")


def default_start_target(robot: ParallelRobot) -> tuple[np.ndarray, np.ndarray]:
    """Default start and target pose components (dof,).

    Hexapod: the pair of :mod:`jointfree.control.reproductions` (case a), 0.0942 m and 0.312 rad apart
    (paper 000 Table 1's initial errors), inside the joint limits and with the pattern detectable on
    rendered frames all along the screw path. Others: home as target and a start sampled (fixed seed)
    well inside the limits.
    """
    home = robot.components(robot.home_T)
    if robot.kind == "gough_stewart" and robot.n_legs == 6:
        from jointfree.control.reproductions import HEXAPOD_START, HEXAPOD_TARGET

        start, target = np.array(HEXAPOD_START, dtype=float), np.array(HEXAPOD_TARGET, dtype=float)
        if all(np.all(robot.within_limits(robot.ikm(robot.pose(c)), margin=0.005)) for c in (start, target)):
            return start, target
    rng = np.random.default_rng(12345)
    margin = 0.1 * float(np.min(np.ptp(robot.joint_limits, axis=1)))
    T = robot.sample_poses(rng, 1, spread=0.6, margin=margin)[0]
    return robot.components(T), home


def leg_redundancy(law: Any) -> int:
    """How many lost legs this law can run without (0 or 1): 1 when removing any single leg leaves the
    interaction matrix at the target with full rank (the supervisor then lets it continue)."""
    model_features = getattr(law, "model_features", None)
    interaction = getattr(law, "_interaction", None)
    if model_features is None or interaction is None:
        return 0  # pose servoing: the pattern is all it has
    s_d, J_d = model_features(law.base_T_target)
    N = interaction(J_d, s_d)  # rows grouped per observed leg
    legs = len(law.legs)
    if legs <= 1:
        return 0
    rows_per_leg = N.shape[0] // legs
    dof = N.shape[1]
    for i in range(legs):
        keep = np.ones(N.shape[0], dtype=bool)
        keep[i * rows_per_leg : (i + 1) * rows_per_leg] = False
        sv = np.linalg.svd(N[keep], compute_uv=False)
        if sv.size < dof or sv[dof - 1] <= 1e-6 * sv[0]:
            return 0
    return 1


@dataclass
class RunOutcome:
    """A finished run: the JSON summary (the CLI's ``--json``), the loop's result, where it was logged."""

    summary: dict[str, Any]
    result: Any
    session_dir: str | None = None
    exit_code: int = 0
    notes: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------------------------------
# Simulated runs
# --------------------------------------------------------------------------------------------------
DEFAULT_FRICTION_DEADBAND = 2e-4  # m/s (or rad/s): Coulomb friction of a velocity drive, paper 000 §5.3


@dataclass
class SimConfig:
    """Everything ``jointfree sim`` needs (the CLI's options; also the test API).

    Attributes mirror the CLI: ``start``/``target`` pose components (comma text or arrays; None =
    :func:`default_start_target`), ``gain`` or ``adaptive`` ("L0,LINF,K"), ``camera`` "geometric" or
    "rendered", ``noise_px`` (rounding grid of the edges' image-border points, px: paper 003 §5.1),
    ``pixel_noise_px`` (Gaussian σ on those points, px), ``pose_noise`` (m, rad), ``effects`` (TOML path; None = friction
    deadband; "none" or "ideal" = no effect; also a list of ``EffectSpec``), ``inject`` (fault specs).
    ``fps`` overrides the camera rate; ``converge_*`` the convergence test; ``limits`` a table of
    supervisor limits (see :func:`jointfree.control.supervisor.limits_from_section`).

    Two robots: ``robot`` is the WORLD's (the plant's hard stops, the drives, the camera placement, and
    the nominal geometry a ``truth`` perturbs); ``model`` (a robot name or TOML file, e.g. a calibrated
    one; None = ``robot``) is the CONTROLLER's kinematic model (law, supervisor limits, pose estimate,
    IKM of the measured pose). ``truth`` (``"nominal"``, ``"real"``, a robot file; None = nominal) is
    the plant's TRUE geometry (:func:`jointfree.sim_backends.plant.truth_robot`); the true platform
    starts exactly at ``start`` (IKM of the true geometry). ``robot`` and ``model`` may also be
    :class:`ParallelRobot` objects (test API).
    """

    robot: str | Any = "gough_stewart"
    law: str = "pose"
    start: Any = None
    target: Any = None
    gain: float | None = None
    adaptive: str | None = None
    duration_s: float = 10.0
    camera: str = "rendered"
    noise_px: float = 0.0
    pixel_noise_px: float = 0.0
    pose_noise: tuple[float, float] | None = None
    effects: str | Sequence[Any] | None = None
    seed: int = 0
    inject: list[FaultSpec] = field(default_factory=list)
    fps: float | None = None
    converge_position_m: float = 2e-3
    converge_orientation_rad: float = 0.01
    converge_hold_s: float | None = 0.5
    tail_s: float = 0.2
    limits: dict[str, Any] = field(default_factory=dict)
    truth: str | Any | None = None
    can_channel: str | None = None
    model: str | Any | None = None


# --------------------------------------------------------------------------------------------------
# Hardware setups (configs/setups/*.toml)
# --------------------------------------------------------------------------------------------------
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


@dataclass
class ServoSetup:
    """A validated hardware setup (see ``configs/setups/``): nothing is opened until :func:`run_servo`.

    Attributes:
        source: the file.
        robot: the kinematic model.
        law_name, gain, target_T, duration_s: what to servo, how, where to, how long.
        can_kwargs: keyword arguments for ``can.Bus`` (interface, channel, bitrate, …).
        bank_kwargs: ``CanopenBank`` options (master node id, heartbeat period, SDO timeout).
        axes: the drives (``CanAxis`` list, in leg order).
        camera: the camera table (device, width, height, fps, …) for the drivers' camera.
        camera_setup: intrinsics, extrinsics and pattern (``CameraSetup``).
        limits: the supervisor's limits table (validated when the law is known).
        converge: convergence test (position_m, orientation_rad, hold_s).
        resolved: the whole resolved configuration (written to the session's config.toml).
    """

    source: str
    robot: ParallelRobot
    law_name: str
    gain: Any
    target_T: np.ndarray
    duration_s: float
    can_kwargs: dict[str, Any]
    bank_kwargs: dict[str, Any]
    axes: list[Any]
    camera: dict[str, Any]
    camera_setup: Any
    limits: dict[str, Any]
    converge: dict[str, float | None]
    resolved: dict[str, Any]
    law_options: dict[str, Any] = field(default_factory=dict)


def load_setup(path: str, *, eds_dirs: Sequence[str] = ()) -> ServoSetup:
    """Read and validate a whole hardware setup file; raises ConfigError naming file and key.

    Everything that can be checked without the hardware is checked here — robot, law and its
    controllability at the target, gains, limits, drive types and their dictionaries, bus addresses
    (loopback only for network interfaces unless ``allow_remote = true``) — so that a typo can never
    surface after the drives are enabled.
    """
    from jointfree.config import load_toml, resolve_config
    from jointfree.drivers.canopen_bank import axes_from_section
    from jointfree.robots import load_robot
    from jointfree.vision.camera_setup import load_camera_setup

    file = resolve_config(path, "setups")
    root = load_toml(file)
    name = root.string("name", file.stem)
    root.string("description", "")
    robot_name = root.string("robot")
    try:
        robot = load_robot(robot_name)
    except ConfigError as exc:
        raise root.error("robot", str(exc)) from None
    law_name = root.string("law", "pose", choices=LAW_NAMES)
    gain_value = root.number("gain", 0.0, min_value=0.0) if root.has("gain") else None
    adaptive = root.vector("adaptive", 3) if root.has("adaptive") else None
    if gain_value is not None and adaptive is not None:
        raise root.error("adaptive", "give gain or adaptive, not both")
    if gain_value == 0.0:
        raise root.error("gain", "expected a positive gain")
    target_c = root.vector("target", robot.dof) if root.has("target") else robot.components(robot.home_T)
    duration = root.number("duration_s", 30.0, positive=True)

    bus = root.section("bus", required=True)
    interface = bus.string("interface")
    can_kwargs: dict[str, Any] = {"interface": interface}
    if bus.has("channel"):
        ch = bus.raw("channel")
        if not isinstance(ch, (str, int)) or isinstance(ch, bool):
            raise bus.error("channel", "expected a string or an integer")
        can_kwargs["channel"] = ch
    if bus.has("bitrate"):
        can_kwargs["bitrate"] = bus.integer("bitrate", min_value=10_000, max_value=8_000_000)
    allow_remote = bus.boolean("allow_remote", False)
    for key in ("host", "port", "url"):
        if bus.has(key):
            v = bus.raw(key)
            can_kwargs[key] = v
    host = can_kwargs.get("host")
    url = str(can_kwargs.get("url", ""))
    if not allow_remote:
        if host is not None and str(host) not in LOOPBACK_HOSTS:
            raise bus.error(
                "host", f"{host!r} is not a loopback address (set allow_remote = true to use another host)"
            )
        if url and not any(h in url for h in LOOPBACK_HOSTS):
            raise bus.error("url", f"{url!r} is not on a loopback address (set allow_remote = true)")
    extra = bus.section("options")
    can_kwargs.update(extra.data)
    extra._used.update(extra.data)  # free-form interface options, passed to can.Bus as they are
    bank_kwargs = {
        "master_node_id": bus.integer("master_node_id", 127, min_value=1, max_value=127),
        "heartbeat_period_s": bus.number("heartbeat_period_s", 0.1, positive=True),
        "sdo_timeout_s": bus.number("sdo_timeout_s", 0.3, positive=True),
        "state_timeout_s": bus.number("state_timeout_s", 2.0, positive=True),
    }
    bus.finish()

    if root.has("drives"):
        drives = root.section("drives")
    elif "drives" in getattr(robot, "sections", {}):
        from jointfree.config import Section

        drives = Section(robot.sections["drives"], source=robot.source or robot.name, path="drives")
    else:
        raise root.error(
            "drives", "missing (required here or in the robot file): node ids and drive type per leg"
        )
    drives.string("bus", "canopen", choices=("canopen",))
    # "simulator": the drive type `jointfree sim serve` simulates by default (shipped EDS, csv mode).
    from jointfree.sim_backends.hil import default_drive_type

    axes = axes_from_section(drives, eds_dirs=eds_dirs, drive_types={"simulator": default_drive_type(robot)})
    drives.finish()
    if len(axes) != robot.n_legs:
        raise drives.error("node_ids", f"{len(axes)} drives for a robot with {robot.n_legs} legs")
    from jointfree.drivers.canopen_bank import check_velocity_dictionary, load_object_dictionary

    for a in axes:
        check_velocity_dictionary(load_object_dictionary(a.drive.eds, a.node_id), a.node_id, str(a.drive.eds))

    cam = root.section("camera", required=True)
    camera: dict[str, Any] = {"device": cam.string("device")}
    dev = str(camera["device"])
    if dev.startswith("tcp://"):
        host, _, port = dev[len("tcp://") :].rpartition(":")
        if not port.isdigit() or not 0 < int(port) < 65536:
            raise cam.error("device", f"expected tcp://HOST:PORT (jointfree sim serve's camera), got {dev!r}")
        if host not in LOOPBACK_HOSTS:
            raise cam.error(
                "device",
                f"{host!r} is not a loopback address (the simulator's camera is served on 127.0.0.1)",
            )
    for key in ("width", "height"):
        if cam.has(key):
            camera[key] = cam.integer(key, min_value=1, max_value=20000)
    camera["fps"] = cam.number("fps", 30.0, positive=True)
    if cam.has("fourcc"):
        camera["fourcc"] = cam.string("fourcc", choices=("MJPG", "YUYV", "GREY"))
    if cam.has("exposure"):
        camera["exposure"] = cam.number("exposure")
    calib = cam.string("calibration", "") or None
    cam.finish()
    camera_setup = load_camera_setup(robot, calib)

    limits = root.section("limits")
    limits_data = dict(limits.data)
    limits._used.update(limits.data)  # validated with the law below
    conv = root.section("converge")
    stop_on_converge = conv.boolean("stop_on_converge", True)
    converge: dict[str, float | None] = {
        "position_m": conv.number("position_m", 2e-3, positive=True),
        "orientation_rad": conv.number("orientation_rad", 0.01, positive=True),
        "hold_s": conv.number("hold_s", 0.5, min_value=0.0) if stop_on_converge else None,
    }
    conv.finish()
    root.finish()

    from jointfree.control.laws import make_law, parse_gain

    # ``adaptive`` was read as exactly 3 numbers (λ0, λ∞, k) above.
    gain = parse_gain(
        gain_value,
        (float(adaptive[0]), float(adaptive[1]), float(adaptive[2])) if adaptive is not None else None,
    )
    target_T = robot.pose(target_c)
    law = make_law(law_name, robot, camera_setup, target_T, gain=gain)  # refuses an uncontrollable law
    period = 1.0 / float(camera["fps"])
    _limits_for(robot, law, law_name, period, limits_data, str(file))  # validated now, built again at run
    resolved = {
        "setup": {"name": name, "source": str(file)},
        "robot": {"name": robot.name, "source": robot.source, "n_legs": robot.n_legs, "dof": robot.dof},
        "law": {"name": law_name, "gain": gain.describe(), "target": target_c},
        "duration_s": duration,
        "bus": {k: v for k, v in can_kwargs.items()} | bank_kwargs,
        "drives": [{"node": a.node_id, "type": a.drive.name, "eds": str(a.drive.eds)} for a in axes],
        "camera": camera | {"calibration": calib or "robot/default"},
        "limits": limits_data,
        "converge": {k: v for k, v in converge.items() if v is not None},
    }
    return ServoSetup(
        source=str(file),
        robot=robot,
        law_name=law_name,
        gain=gain,
        target_T=target_T,
        duration_s=duration,
        can_kwargs=can_kwargs,
        bank_kwargs=bank_kwargs,
        axes=axes,
        camera=camera,
        camera_setup=camera_setup,
        limits=limits_data,
        converge=converge,
        resolved=resolved,
    )


def _limits_for(
    robot: ParallelRobot, law: Any, law_name: str, period_s: float, table: dict[str, Any], source: str
) -> Any:
    from jointfree.config import Section
    from jointfree.control.supervisor import limits_from_section

    return limits_from_section(
        Section(dict(table), source=source, path="limits"),
        n=robot.n_legs,
        joint_limits=np.asarray(robot.joint_limits, dtype=float),
        frame_period_s=period_s,
        dof=robot.dof,
        needs_pattern=law_name == "pose",
        # pose servoing does not use the legs: their edges may come and go
        default_max_lost_legs=robot.n_legs if law_name == "pose" else leg_redundancy(law),
    )


def __getattr__(name: str) -> Any:
    """``FaultableVirtualBus`` moved to :mod:`jointfree.sim_backends.virtual_bus`; importing it from here
    still works, and loads the simulator's bus module only then (a hardware run never does)."""
    if name == "FaultableVirtualBus":
        from jointfree.sim_backends import virtual_bus

        return virtual_bus.FaultableVirtualBus
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


BARRIER_ID = 0x7FE  # unused by CANopen (LSS is 0x7E4/0x7E5): the loop's in-process sync marker


class NotifierBarrier:
    """Waits until the controller's canopen notifier thread has handled every frame already on the bus.

    The bank receives EMCY, heartbeats and statuswords on a notifier thread; in lock-step the loop must
    see them at the same virtual time every run. A marker frame sent after each world step travels
    behind everything the drives sent (the virtual bus is FIFO); when the bank's network has handled
    it, it has handled all of them. The marker never enters the session's ``can.log``.
    """

    def __init__(self, network: Any, sender: can.BusABC, wall_timeout_s: float = 2.0) -> None:
        import threading

        self._event = threading.Event()
        self._sender = sender
        self._seq = 0
        self.timeout = wall_timeout_s
        network.subscribe(BARRIER_ID, self._on_marker)

    def _on_marker(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) >= 4 and int.from_bytes(data[:4], "little") == self._seq:
            self._event.set()

    def wait(self) -> None:
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        self._event.clear()
        self._sender.send(
            can.Message(arbitration_id=BARRIER_ID, data=self._seq.to_bytes(4, "little"), is_extended_id=False)
        )
        self._event.wait(self.timeout)


class ControllerClock:
    """The controller's view of the virtual clock in lock-step: it moves only when the world hands
    over (:meth:`sync`), never while the world steps.

    The bank's notifier thread stamps heartbeats and EMCYs with ``now()``; with this clock every frame
    that arrived during a world step is stamped with the same cycle time whichever wall-clock moment the
    thread handled it at — the run is deterministic, like a controller that reads its inbox once a
    cycle.
    """

    def __init__(self, world_clock: Any) -> None:
        self.world_clock = world_clock
        self._t = float(world_clock.now())

    def now(self) -> float:
        return self._t

    def sync(self) -> None:
        self._t = float(self.world_clock.now())

    def sleep_until(self, t_s: float) -> None:  # the loop never sleeps in lock-step
        self._t = max(self._t, float(t_s))


class LockstepWorld:
    """What the loop steps in simulation: the HIL world with its faults applied at their exact times,
    the session's CAN tap drained every plant step (frames stamped with their simulation time), then
    the camera polled, the controller's notifier synchronized (:class:`NotifierBarrier`) and the
    controller's clock moved to the new time.

    It is also the loop's CAN tap (:meth:`drain`).
    """

    def __init__(
        self,
        world: Any,
        camera: Any,
        barrier: NotifierBarrier | None,
        apply_fault: Callable[[FaultSpec], None],
        faults: Sequence[FaultSpec] = (),
        *,
        tap: VirtualCanTap | None = None,
        controller_clock: ControllerClock | None = None,
    ) -> None:
        self.world = world
        self.camera = camera
        self.barrier = barrier
        self.apply_fault = apply_fault
        self.tap = tap
        self.controller_clock = controller_clock
        self.pending = sorted((f for f in faults if f.kind in WORLD_FAULTS), key=lambda f: f.t_s)
        self.applied: list[tuple[float, FaultSpec]] = []
        self._buffer: list[can.Message] = []

    def step(self, dt_s: float) -> None:
        w = self.world
        # Plant steps are whole (1 ms): the world ends at or just past the target, so a frame due at
        # the target (1/fps need not be a whole number of plant steps) has been captured.
        target = w.t_s + max(dt_s, w.dt_s)
        next_frame = getattr(self.camera, "next_frame_time", None)
        if next_frame is not None:
            # Snap to the camera's next frame so the loop runs exactly at the camera rate (no slow
            # drift of the plant-step rounding that would skip a frame now and then).
            nf = float(next_frame())
            if w.t_s + 1e-9 < nf <= target + 1e-9:
                target = nf
        while self.pending and self.pending[0].t_s < target - 1e-9:
            f = self.pending.pop(0)
            self._run_until(f.t_s)
            self.apply_fault(f)
            self.applied.append((w.t_s, f))
            self._collect(w.t_s)
        self._run_until(target)
        self.camera.poll()
        if self.barrier is not None:
            self.barrier.wait()
        if self.controller_clock is not None:
            self.controller_clock.sync()

    def _run_until(self, t_s: float) -> None:
        w = self.world
        # Hold the simulator's bus lock across the steps (it is re-entrant): the background pump would
        # otherwise grab it between every two plant steps, for nothing.
        with w.simbus.lock:
            # The world batches plant steps no drive needs to see one by one; ``on_step`` still gets the
            # start time of every step (or batch), so the CAN tap stamps frames exactly as single steps did.
            w.step_until(t_s, on_step=self._collect)

    def _collect(self, t_s: float) -> None:
        if self.tap is None:
            return
        for m in self.tap.drain():
            if m.arbitration_id != BARRIER_ID:
                m.timestamp = t_s
                m.channel = None  # logged under the writer's channel name, as on hardware
                self._buffer.append(m)

    def drain(self) -> list[can.Message]:
        """Frames since the last drain, stamped on the simulation clock (CanTap protocol)."""
        now = self.controller_clock.now() if self.controller_clock is not None else self.world.t_s
        self._collect(now)
        out, self._buffer = self._buffer, []
        return out


#: faults applied to the world (drives, bus) at their time; the others act on the camera or vision
WORLD_FAULTS = ("drive-fault", "emcy", "heartbeat-loss", "can-loss", "can-delay", "bus-off")
#: drive fault → EMCY error code injected (CiA 402): generic fault, and overcurrent for "emcy"
EMCY_CODES = {"drive-fault": 0x1000, "emcy": 0x2310}


def _components(text_or_values: Any, option: str, robot: ParallelRobot) -> np.ndarray:
    from jointfree.cli.common import parse_floats

    if isinstance(text_or_values, str):
        return parse_floats(text_or_values, option, robot.dof)
    v = np.asarray(text_or_values, dtype=float).reshape(-1)
    if v.shape != (robot.dof,) or not np.all(np.isfinite(v)):
        raise ConfigError(
            "options", option, f"expected {robot.dof} finite numbers ({','.join(robot.pose_names)})"
        )
    return v


def joints_inside(
    robot: ParallelRobot,
    T: np.ndarray,
    *,
    section: str,
    option: str,
    whose: str,
    margin: float = 0.0,
    limits: np.ndarray | None = None,
    limits_name: str = "its limits",
) -> np.ndarray:
    """Joint values (n,), m or rad, of ``robot`` with its platform at ``T`` (4x4 base_T_platform);
    :class:`ConfigError` ``(section, option, ...)`` when the IKM has no solution or a joint is outside
    ``limits`` ((n, 2), default ``robot.joint_limits``) shrunk by ``margin``. ``whose`` names the robot
    in the message ("the robot (gough_stewart)", "the controller's model (FILE)", "the true robot"): with
    a controller model and a world robot both checked, the user must be told which one refuses."""
    from jointfree.errors import KinematicsError

    try:
        q = np.asarray(robot.ikm(T), dtype=float)
    except KinematicsError as exc:
        raise ConfigError(section, option, f"outside the workspace of {whose}: {exc}") from None
    lim = np.asarray(robot.joint_limits if limits is None else limits, dtype=float).reshape(-1, 2)
    lo, hi = lim[:, 0] + margin, lim[:, 1] - margin
    outside = (q < lo) | (q > hi)
    if np.any(outside):
        i = int(np.flatnonzero(outside)[0])
        spare = f" with {margin * 1e3:g} mm to spare" if margin else ""
        raise ConfigError(
            section,
            option,
            f"puts leg {i + 1} of {whose} at {q[i]:.4f}, outside {limits_name} "
            f"[{lim[i, 0]:g}, {lim[i, 1]:g}]{spare}",
        )
    return q


def _robot_label(robot: ParallelRobot, role: str) -> str:
    """``"the robot (NAME)"`` / ``"the controller's model (SOURCE)"`` for refusals naming which one."""
    where = robot.source if getattr(robot, "source", None) else robot.name
    return f"{role} ({where})"


def _default_gain(law: str) -> float:
    """λ when none is given: paper 000's λ = 3 for pose servoing; leg laws converge at λ = 2."""
    return 3.0 if law == "pose" else 2.0


def build_law(
    cfg: SimConfig, robot: ParallelRobot, setup: Any, target_T: np.ndarray, initial_T: np.ndarray | None
) -> Any:
    """The law of ``cfg`` (refused at once when it cannot control the robot)."""
    from jointfree.control.laws import make_law, parse_gain

    if cfg.law not in LAW_NAMES:
        raise ConfigError("command line", "--law", f"unknown law {cfg.law!r} (known: {', '.join(LAW_NAMES)})")
    gain = parse_gain(
        cfg.gain if (cfg.gain is not None or cfg.adaptive) else _default_gain(cfg.law), cfg.adaptive
    )
    # Velocity and acceleration limits are the supervisor's (one factor on the whole command, so the
    # twist's direction is kept exactly as the law's own Limits would): qdot_law in the log is then
    # the law's raw command, and the scaling is visible.
    options: dict[str, Any] = {"gain": gain}
    if cfg.law != "pose" and initial_T is not None:
        options["initial_guess_T"] = initial_T
    return make_law(cfg.law, robot, setup, target_T, **options)


def _geometric_measure(frame: Any) -> Any:
    from jointfree.errors import CameraError

    if frame.measurement is None:
        raise CameraError("the geometric camera delivered a frame without features")
    return frame.measurement


class RenderedLegVision:
    """Leg edges measured on rendered (or real) grey images with the moving-edge tracker.

    Prediction of each edge: its last valid measurement; for an edge lost or never seen, the model's
    edge at the law's current pose estimate (the initial guess before the first estimate), and the
    tracker's full-frame re-acquisition (LSD) for it. Directions and moments follow from the edges
    (paper 003 eqs 8, 12–13); a leg with a lost edge is flagged in ``edge_valid`` and its features
    zeroed (never NaN, never a guess). On an 8-bit frame a frame without an edge to re-acquire is one
    compiled call (:meth:`EdgeTracker.track_leg_frame`); ``last_result`` keeps its EdgeTrackResult.
    """

    def __init__(self, robot: ParallelRobot, setup: Any, law_ref: list[Any], initial_T: np.ndarray) -> None:
        from jointfree.vision.edge_tracker import EdgeTracker, LegEdgeTracker, warm_kernels

        # Every compiled kernel of the tracker, now: in the first control cycle a compilation (~14 s
        # with a cold numba cache, 0.1 s with a warm one) would starve the enabled drives. The
        # runners build this vision before they enable the drives.
        warm_kernels(setup.model, robot.n_legs)
        self.robot = robot
        self.setup = setup
        self.law_ref = law_ref
        self.T_guess = np.array(initial_T, dtype=float)
        self.tracker = EdgeTracker(setup.model)
        # Its leg-level checks (limb pairs, lonely edges, outlying residuals): a straight border next
        # to a leg (a card, a shadow) found by the re-acquisition is refused, never reported.
        self.legs = LegEdgeTracker(setup.model, robot.leg_radius_m)
        self.last: np.ndarray | None = None  # (n, 2, 3) last valid normals
        self.last_valid: np.ndarray | None = None
        # The platform plate hides the legs behind it: its outline (pattern plane) lets the tracker judge
        # each edge only on the sites the model predicts visible, so a half-hidden edge is reported lost
        # rather than fitted tilted on a short piece. (The outline's geometry lives with the renderer.)
        from jointfree.control.kinematics.base import inverse_pose
        from jointfree.sim_backends.camera_render import plate_outline_for

        seg0 = robot.leg_segments(robot.home_T)
        inv = inverse_pose(robot.home_T)
        outline = plate_outline_for(setup, seg0[:, 1] @ inv[:3, :3].T + inv[:3, 3], 2.0 * robot.leg_radius_m)
        self.plate_pattern = np.column_stack([outline, np.zeros(len(outline))])  # (k, 3), pattern frame
        self.cam_T_base = inverse_pose(setup.base_T_cam)  # the camera is fixed: once, not every frame
        self.platform_T_pattern = np.array(setup.platform_T_pattern, dtype=float)
        # visible_site_mask's constants: the tracker's sites per edge, the margin around an occluder
        # (the step window and a bit), normalized units.
        from jointfree.vision.edge_tracker import visibility_margin

        self.n_sites = int(self.tracker.params.sites_per_edge)
        self.visibility_margin = visibility_margin(setup.model)
        # The radii as the kernels take them, (n,) float64, once (broadcasting them costs more than a kernel).
        self.radius_m = np.array(
            np.broadcast_to(np.asarray(robot.leg_radius_m, dtype=float), (robot.n_legs,))
        )
        # What every frame calls, imported once (an import statement costs microseconds per frame).
        from jointfree.vision.edge_tracker import leg_lines, measurable_edges, predict_edges
        from jointfree.vision.features import Measurement

        self._per_frame_functions = (leg_lines, measurable_edges, predict_edges, Measurement)
        from jointfree.numba_kernels import as_f64

        self._as_f64 = as_f64
        # last_result (a property): the last frame's EdgeTrackResult, or the LegFrame that makes it when
        # read (one attribute, never cleared by a read: a reader on another thread cannot lose a frame).
        self._last_result: Any = None
        # A distance-leg robot's per-frame geometry (leg segments, camera and plate transforms, the
        # plate's hull) is one compiled call with numpy's arithmetic (edge_tracker.leg_frame_geometry):
        # its arguments, once. Other robots (their own leg_segments) keep _segments_and_plate.
        from jointfree.control.kinematics.distance_leg import DistanceLegRobot
        from jointfree.vision.edge_tracker import leg_frame_geometry, plate_hull_order

        self._geometry: tuple[Any, tuple[np.ndarray, ...]] | None = None
        own_segments = type(robot).leg_segments is DistanceLegRobot.leg_segments  # not overridden
        if isinstance(robot, DistanceLegRobot) and own_segments and self.platform_T_pattern.shape == (4, 4):
            self._geometry = (
                leg_frame_geometry,
                (
                    as_f64(robot.base_joints_m),
                    as_f64(robot.platform_joints_m),
                    as_f64(self.cam_T_base),
                    as_f64(self.platform_T_pattern),
                    as_f64(self.plate_pattern),
                    plate_hull_order(self.plate_pattern),
                ),
            )
        # What leg_frame_geometry calls, with its arguments, once (its wrapper cost ~4 µs a frame).
        from jointfree.vision.edge_tracker import _cv2_hull_sign, _FrameLegFrame, _kernel, _polygon_arrays

        self._polygon_arrays = _polygon_arrays
        self._frame_type = _FrameLegFrame  # what track_leg_frame returns
        self._geometry_call: tuple[Any, tuple[Any, ...]] | None = None
        if self._geometry is not None:
            self._geometry_call = (_kernel("frame_geometry"), (*self._geometry[1], _cv2_hull_sign()))

    def _model_edges(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Model limb normals (n, 2, 3), their normalized image extents (n, 2, 2, 2) and the leg axis
        segments (n, 2, 3), all in the camera frame, at the pose estimate ``T``."""
        from jointfree.vision.edge_tracker import model_limb_edges

        cam_T_base = self.cam_T_base
        seg_cam = self.robot.leg_segments(T) @ cam_T_base[:3, :3].T + cam_T_base[:3, 3]
        # The limb normals (lines.limb_normals of the axes) and each limb, the axis shifted by R·nʲ (as
        # lines.limb_segments), divided by its depth: one compiled pass.
        normals, xy = model_limb_edges(seg_cam, self.radius_m)
        return normals, xy, seg_cam

    def _visible_sites(
        self, T: np.ndarray, seg_cam: np.ndarray, edges: np.ndarray, extents: np.ndarray
    ) -> np.ndarray:
        """Tracker sites not hidden by a nearer leg or by the plate, at the pose estimate ``T``."""
        from jointfree.numba_kernels import as_f64
        from jointfree.vision.edge_tracker import _kernel, _polygon_arrays

        # visible_site_mask(setup.model, seg_cam, edges, extents, occluders_cam=[plate]) with its
        # per-frame constants kept (the fixed camera's cam_T_base; the margin), in the same arithmetic:
        # setup.cam_T_pattern(T) is cam_T_base @ (T @ platform_T_pattern).
        cam_T_pattern = self.cam_T_base @ (T @ self.platform_T_pattern)
        plate_cam = self.plate_pattern @ cam_T_pattern[:3, :3].T + cam_T_pattern[:3, 3]
        hulls, starts, planes = _polygon_arrays([plate_cam])
        n = seg_cam.shape[0]
        legs_ok, behind = _kernel("visible")(
            as_f64(edges).reshape(n, 2, 3),
            as_f64(extents).reshape(n, 2, 2, 2),
            as_f64(seg_cam),
            self.n_sites,
            0.0,  # trim: the extents are the full limbs
            self.visibility_margin,
            hulls,
            starts,
            planes,
        )
        mask: np.ndarray = legs_ok & ~behind
        return mask

    def _segments_and_plate(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The leg axis segments (n, 2, 3) and the plate outline (k, 3), camera frame, m, at the pose
        estimate ``T`` (setup.cam_T_pattern(T) is cam_T_base @ (T @ platform_T_pattern))."""
        as_f64 = self._as_f64
        cam_T_base = self.cam_T_base
        seg_cam = as_f64(self.robot.leg_segments(T) @ cam_T_base[:3, :3].T + cam_T_base[:3, 3])
        cam_T_pattern = cam_T_base @ (T @ self.platform_T_pattern)
        plate_cam = self.plate_pattern @ cam_T_pattern[:3, :3].T + cam_T_pattern[:3, 3]
        return seg_cam, plate_cam

    @property
    def last_result(self) -> Any:
        """The last frame's EdgeTrackResult (leg checks applied), for logs; None before the first.
        After a frame of the one compiled call it is made when first read (views of that frame's own
        outputs, which nothing writes again: the same object and values whenever it is read)."""
        last = self._last_result
        # (The LegFrame keeps what it made: the same object at every read.)
        return last.result if type(last) is self._frame_type else last

    @last_result.setter
    def last_result(self, value: Any) -> None:
        self._last_result = value

    def __call__(self, frame: Any) -> Any:
        # (Every name and attribute read here is paid each frame, on a cold interpreter after the
        # compiled call: the one-call path reads only what it needs.)
        image = frame.image
        if image is None:
            from jointfree.errors import CameraError

            raise CameraError("the camera delivered a frame without an image")
        law_ref = self.law_ref
        T = getattr(law_ref[0], "_T_est", None) if law_ref else None
        if T is None:
            T = self.T_guess
        tracker = self.tracker
        one_call = tracker.frame_kernel_applies(image)
        if one_call:
            # The whole frame in one compiled call (prediction, visibility, tracking, leg checks,
            # features) unless an edge is to be re-acquired (then the prediction only: below).
            occluders = None
            if self._geometry_call is not None:
                # leg_frame_geometry (self._geometry), its kernel and constants taken once.
                geometry_kernel, geometry_args = self._geometry_call
                seg_cam, plate_cam, hulls, starts, planes, ok = geometry_kernel(
                    self._as_f64(T), *geometry_args
                )
                occluders = (hulls, starts, planes) if ok else self._polygon_arrays([plate_cam])
            else:
                seg_cam, plate_cam = self._segments_and_plate(T)
            lf = tracker.track_leg_frame(
                image,
                seg_cam,
                self.radius_m,
                [plate_cam],
                self.last,
                self.last_valid,
                self.legs.lonely_jump_px,
                occluders,
            )
            if type(lf) is self._frame_type and lf._fields is None:
                # Its outputs themselves: only the views the Measurement needs; the result object
                # (lf.result) made when last_result is read. (A LegFrame whose fields someone read or
                # set — a wrapper of track_leg_frame — takes the plain branch below: its edits count.)
                status, _, layout, out_f, out_b, _ = lf._outputs
                if status == 0:
                    edges, valid, u, h, self.last = layout.features(out_f, out_b)
                    self.last_valid = valid
                    self._last_result = lf
                    return self._per_frame_functions[3](  # Measurement
                        timestamp_s=frame.timestamp_s,
                        edges=edges,
                        edge_valid=valid,
                        directions=u,
                        moments=h,
                        quality={
                            "edges_valid": float(np.count_nonzero(valid)),
                            "edges_total": float(valid.size),
                        },
                    )
                pred, extents, fresh, mask = layout.prediction(out_f, out_b)
            elif lf.result is not None:  # another LegFrame (e.g. a stand-in's): its fields
                assert lf.next_prediction is not None
                valid = lf.result.valid.reshape(self.robot.n_legs, 2)
                self.last, self.last_valid, self.last_result = lf.next_prediction, valid, lf.result
                return self._per_frame_functions[3](  # Measurement
                    timestamp_s=frame.timestamp_s,
                    edges=lf.edges,
                    edge_valid=valid,
                    directions=lf.directions,
                    moments=lf.moments,
                    quality={"edges_valid": float(np.count_nonzero(valid)), "edges_total": float(valid.size)},
                )
            else:
                pred, extents, fresh, mask = lf.predicted, lf.extents, lf.fresh, lf.site_mask
            flat_pred = pred.reshape(-1, 3)
            flat_ext = extents.reshape(-1, 2, 2)
        leg_lines, measurable_edges, predict_edges, Measurement = self._per_frame_functions
        n = self.robot.n_legs
        if not one_call:
            model_n, extents, seg_cam = self._model_edges(T)
            if self.last is not None and self.last_valid is not None:
                # The last measurement (oriented like the model) where valid, the model elsewhere.
                pred = predict_edges(self.last, self.last_valid, model_n)
                fresh = ~self.last_valid
            else:
                pred = model_n.copy()
                fresh = np.ones((n, 2), dtype=bool)
            flat_pred = pred.reshape(-1, 3)
            flat_ext = extents.reshape(-1, 2, 2)
            mask = self._visible_sites(T, seg_cam, flat_pred, flat_ext)
            # An edge the model predicts hidden (behind the plate or a nearer leg) is out of sight,
            # not lost: no full-frame re-acquisition for it.
            in_image = tracker.sites_in_image(flat_pred, flat_ext)
            fresh &= measurable_edges(mask, tracker.params, in_image).reshape(n, 2)
        if fresh.any():
            res = tracker.reacquire(frame.image, flat_pred, flat_ext, fresh.reshape(-1), site_mask=mask)
        else:
            res = tracker.track(frame.image, flat_pred, flat_ext, site_mask=mask)
        self.legs.check(res, pred, extents, self.last_valid)
        normals = np.asarray(res.normals, dtype=float).reshape(n, 2, 3)
        valid = np.asarray(res.valid, dtype=bool).reshape(n, 2)
        self.last = np.where(valid[..., None], normals, pred)
        self.last_valid = valid
        self.last_result = res
        # Zeros for lost edges and for the lines of legs with a lost edge (lines.lines_from_edges of
        # the others): never NaN, never a guess.
        edges, u, h = leg_lines(normals, valid, self.radius_m)
        quality = {"edges_valid": float(np.count_nonzero(valid)), "edges_total": float(valid.size)}
        return Measurement(
            timestamp_s=frame.timestamp_s,
            edges=edges,
            edge_valid=valid,
            directions=u,
            moments=h,
            quality=quality,
        )


def _rendered_pattern_measure(setup: Any) -> Callable[[Any], Any]:
    """Pattern pose on grey images (``cv2.solvePnP`` through :mod:`jointfree.vision.pattern_pose`), as a
    Measurement with ``cam_T_pattern`` None when the pattern is not found (the supervisor halts)."""
    from jointfree.errors import CameraError
    from jointfree.vision import pattern_pose

    try:
        pattern = pattern_pose.pattern_from_spec(setup.pattern)
    except CameraError as exc:
        raise ConfigError(
            setup.source, "pattern", f"pose servoing needs a pattern on the platform: {exc}"
        ) from None
    # The tracker's compiled board checks, now (the runners build the vision before they enable the
    # drives): on a real camera the first frame would otherwise pay their load or compile.
    pattern_pose.warm_tracking_kernels()

    def measure(frame: Any) -> Any:
        if frame.image is None:
            raise CameraError("the camera delivered a frame without an image")
        return pattern_pose.measure_pattern(frame.image, setup.model, pattern, frame.timestamp_s)

    return measure


def rendered_vision(
    law_name: str,
    model: ParallelRobot,
    setup: Any,
    law_ref: list[Any],
    initial_T: np.ndarray | None,
) -> Callable[[Any], Any]:
    """The loop's vision on grey images for ``law_name``: the pattern pose (``cv2.solvePnP``) for pose
    servoing, the moving-edge tracker (:class:`RenderedLegVision`, predicted through the controller's
    ``model`` at the pose estimate of ``law_ref[0]``, starting from ``initial_T`` — home when None)
    for the leg laws. Frame → Measurement."""
    if law_name == "pose":
        return _rendered_pattern_measure(setup)
    return RenderedLegVision(model, setup, law_ref, initial_T if initial_T is not None else model.home_T)


@dataclass
class PreparedSim:
    """A validated simulated run, nothing built yet (see :func:`prepare_sim`)."""

    robot: ParallelRobot
    start_c: np.ndarray
    target_c: np.ndarray
    start_T: np.ndarray
    target_T: np.ndarray
    effects: list[Any]
    setup: Any
    law: Any
    overrides: dict[str, Any]
    period: float
    limits: Any
    resolved: dict[str, Any]
    model: ParallelRobot | None = None
    """The controller's kinematic model (None: ``robot``)."""
    q0: np.ndarray | None = None
    """True joint positions at the start (n,), m or rad: IKM of the TRUE geometry at ``start_T``."""

    @property
    def controller_robot(self) -> ParallelRobot:
        return self.model if self.model is not None else self.robot


def prepare_sim(cfg: SimConfig) -> PreparedSim:
    """Validate every option of a simulated run and build what needs no world (robot, camera setup,
    law, supervisor limits, the resolved config). Raises a :class:`jointfree.errors.JointfreeError`
    naming what is wrong; nothing is opened or moved."""
    from jointfree.robots import load_robot
    from jointfree.sim_backends.camera_geometric import GeometricNoise
    from jointfree.sim_backends.effects import EffectSpec, load_effects
    from jointfree.sim_backends.hil import resolve_axes
    from jointfree.vision.camera_setup import load_camera_setup

    # -- validate everything first ------------------------------------------------------------
    robot = cfg.robot if isinstance(cfg.robot, ParallelRobot) else load_robot(cfg.robot)
    model = _controller_model(cfg, robot)
    if cfg.camera not in ("geometric", "rendered"):
        raise ConfigError("command line", "--camera", f"expected geometric or rendered, got {cfg.camera!r}")
    if cfg.camera == "rendered" and (cfg.noise_px or cfg.pixel_noise_px or cfg.pose_noise):
        raise ConfigError(
            "command line",
            "--noise-px/--pose-noise",
            "apply to the geometric camera; rendered frames carry the renderer's own sensor noise",
        )
    d_start, d_target = default_start_target(robot)
    start_c = _components(cfg.start, "--start", robot) if cfg.start is not None else d_start
    target_c = _components(cfg.target, "--target", robot) if cfg.target is not None else d_target
    start_T, target_T = robot.pose(start_c), robot.pose(target_c)
    # Both the world's robot and the controller's model must hold the start and the target: the
    # supervisor checks the model's limits every cycle and would halt in cycle 1 otherwise.
    checked = [(robot, _robot_label(robot, "the robot"))]
    if model is not robot:
        checked.append((model, _robot_label(model, "the controller's model")))
    for option, T in (("--start", start_T), ("--target", target_T)):
        for r, whose in checked:
            joints_inside(r, T, section="command line", option=option, whose=whose)
    q0 = _true_start_joints(robot, cfg.truth, start_T)
    for f in cfg.inject:
        f.check_argument(n_axes=robot.n_legs, n_legs=robot.n_legs)
        if f.kind == "controller-kill":
            raise ConfigError(
                "command line",
                "--inject",
                "controller-kill needs the controller in its own process: run `jointfree sim serve` and "
                "`jointfree servo --config FILE`, then kill the servo process (see the README)",
            )
    if cfg.effects is None:
        effects: list[Any] = [EffectSpec("deadband", None, DEFAULT_FRICTION_DEADBAND)]
    elif isinstance(cfg.effects, (list, tuple)):
        effects = [e if isinstance(e, EffectSpec) else EffectSpec(*e) for e in cfg.effects]
    elif str(cfg.effects) in ("none", "ideal"):
        effects = []
    else:
        effects = load_effects(str(cfg.effects))
    # The camera is the world's: it is placed for the world's robot and does not move with the model.
    setup = load_camera_setup(robot)
    # The law is built at once (refusing an uncontrollable one before anything exists); leg laws get
    # their initial pose guess from the pattern on the first frame (below) and are built again then.
    law = build_law(cfg, model, setup, target_T, None)
    fps = cfg.fps
    for name, value in (
        ("--noise-px", cfg.noise_px),
        ("pixel_noise_px", cfg.pixel_noise_px),
        ("--pose-noise", cfg.pose_noise[0] if cfg.pose_noise else 0.0),
        ("--pose-noise", cfg.pose_noise[1] if cfg.pose_noise else 0.0),
    ):
        if not (math.isfinite(value) and value >= 0):
            raise ConfigError("command line", name, f"expected a finite σ ≥ 0, got {value}")
    if not (math.isfinite(cfg.duration_s) and cfg.duration_s > 0):
        raise ConfigError(
            "command line", "--duration", f"expected a positive number of seconds, got {cfg.duration_s}"
        )
    noise = GeometricNoise(
        pose_noise_m=cfg.pose_noise[0] if cfg.pose_noise else 0.0,
        pose_noise_rad=cfg.pose_noise[1] if cfg.pose_noise else 0.0,
        # --noise-px is paper 003 §5.1's noise: each edge's two intersections with the image border are
        # rounded to an N-px grid (N = 1: the paper's 1 px rounding). Gaussian pixel noise: pixel_noise_px.
        border_round_px=cfg.noise_px,
        pixel_noise_px=cfg.pixel_noise_px,
    )
    overrides: dict[str, Any] = {"mode": cfg.camera, "seed": int(cfg.seed) & 0x7FFFFFFF, "noise": noise}
    if fps is not None:
        if not (fps > 0 and math.isfinite(fps)):
            raise ConfigError("options", "fps", f"expected a positive frame rate, got {fps}")
        overrides["fps"] = float(fps)
    fps_used = float(fps) if fps is not None else _setup_fps(setup)
    period = 1.0 / fps_used
    limits = _limits_for(model, law, cfg.law, period, dict(cfg.limits), "sim options")
    hb_ms = max(a.drive.producer_heartbeat_ms for a in resolve_axes(robot))
    if "heartbeat_timeout_s" not in cfg.limits and hb_ms > 0:
        # 3.5 producer periods: one lost heartbeat frame is tolerated, a silent drive is not.
        limits.heartbeat_timeout_s = 3.5 * hb_ms / 1000.0
    resolved = _sim_resolved(cfg, robot, start_c, target_c, effects, law, limits)
    resolved["camera"]["fps"] = fps_used
    resolved["model"] = _model_record(cfg.model, model, robot)

    return PreparedSim(
        robot,
        start_c,
        target_c,
        start_T,
        target_T,
        effects,
        setup,
        law,
        overrides,
        period,
        limits,
        resolved,
        model=None if model is robot else model,
        q0=q0,
    )


def _controller_model(cfg: SimConfig, robot: ParallelRobot) -> ParallelRobot:
    """The controller's kinematic model: ``cfg.model`` (a robot name, file or object) or the world's
    robot. It must describe the same machine: same kind, leg count and pose components."""
    from jointfree.robots import load_robot

    if cfg.model is None:
        return robot
    model = cfg.model if isinstance(cfg.model, ParallelRobot) else load_robot(cfg.model)
    if (model.kind, model.n_legs, tuple(model.pose_names)) != (
        robot.kind,
        robot.n_legs,
        tuple(robot.pose_names),
    ):
        raise ConfigError(
            "command line",
            "--model",
            f"{model.name} ({model.kind}, {model.n_legs} legs) is not a model of {robot.name} "
            f"({robot.kind}, {robot.n_legs} legs)",
        )
    return model


def robot_geometry(robot: ParallelRobot) -> dict[str, Any]:
    """Everything of ``robot``'s kinematics as plain lists and numbers (SI units): its dataclass fields
    but the name, the source file and the other parts' raw sections. Two robots with equal geometry
    compute the same IKM, D_inv and leg edges."""
    import dataclasses

    from jointfree.control.session import jsonable

    skip = {"name", "source", "sections"}
    return {f.name: jsonable(getattr(robot, f.name)) for f in dataclasses.fields(robot) if f.name not in skip}


def geometry_sha256(robot: ParallelRobot) -> str:
    """SHA-256 (hex) of :func:`robot_geometry` (canonical JSON, floats written exactly): the same hash
    means the same kinematics, whatever the robot is called and wherever it came from."""
    import hashlib
    import json

    text = json.dumps(robot_geometry(robot), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _model_record(given: Any, model: ParallelRobot, robot: ParallelRobot) -> dict[str, Any]:
    """config.toml's ``[model]``: the controller's model, its source and geometry hash. A model passed
    as an object (``SimConfig.model = r.with_joints(...)``) still carries the ``source`` of the robot it
    was derived from; unless its geometry is exactly that file's, it is recorded as derived — source
    ``"in-memory, derived from FILE"`` and its whole geometry under ``[model.geometry]`` — so the
    session is never mistaken for one run with the file's model."""
    record: dict[str, Any] = {
        "name": model.name,
        "source": model.source,
        "same_as_robot": model is robot,
        "geometry_sha256": geometry_sha256(model),
    }
    if model is robot or not isinstance(given, ParallelRobot) or _is_its_file(model):
        return record
    record["source"] = f"in-memory, derived from {model.source or model.name}"
    record["derived"] = True
    record["geometry"] = robot_geometry(model)
    return record


def _is_its_file(robot: ParallelRobot) -> bool:
    """True when ``robot.source`` is a robot file whose geometry is exactly ``robot``'s."""
    from pathlib import Path

    from jointfree.robots import load_robot

    if not robot.source or not Path(robot.source).is_file():
        return False
    try:
        return geometry_sha256(load_robot(robot.source)) == geometry_sha256(robot)
    except JointfreeError:  # the file changed since or is no robot file now: not this model's source
        return False


BLOCKING_BANK_CALLS = ("configure", "enable", "disable", "sdo_read")
"""The :class:`~jointfree.drivers.canopen_bank.CanopenBank` calls that wait for the drives' answers."""


def _refuse_blocking_calls(bank: Any) -> None:
    """Make the calls of ``bank`` that wait for answers (:data:`BLOCKING_BANK_CALLS`) raise
    :class:`~jointfree.errors.BusError` at once: in lock-step, after the pump thread is stopped, the
    simulated drives answer only while the world steps, and nothing steps the world during such a
    call — it would wait out its wall-time timeout and fail with a misleading "drive did not answer"."""
    from jointfree.errors import BusError

    def refuse(name: str) -> Callable[..., Any]:
        def refused(*_args: Any, **_kwargs: Any) -> Any:
            raise BusError(
                f"CanopenBank.{name}() waits for the drives' answers, which the lock-step simulator gives "
                "only while the world steps; after enable the run only sends (commands, halt, quick stop)"
            )

        return refused

    for name in BLOCKING_BANK_CALLS:
        setattr(bank, name, refuse(name))


def _true_start_joints(robot: ParallelRobot, truth: Any, start_T: np.ndarray) -> np.ndarray:
    """True joint positions (n,) that put the TRUE platform at ``start_T``; ConfigError when they are
    outside the plant's hard stops (the world robot's joint limits)."""
    from jointfree.sim_backends.plant import truth_robot

    true_robot, _ = truth_robot(robot, truth)
    if true_robot is robot:
        return np.asarray(robot.ikm(start_T), dtype=float)
    return joints_inside(
        true_robot,
        start_T,
        section="command line",
        option="--start",
        whose="the true robot",
        limits=robot.joint_limits,
        limits_name="the hard stops",
    )


def run_sim(
    cfg: SimConfig,
    *,
    session_dir: str | Any | None = None,
    on_cycle: Callable[[dict[str, Any]], None] | None = None,
) -> RunOutcome:
    """One simulated run of the closed loop (see the module docstring); returns summary and result.

    Everything is validated before the world is built. Faults in ``cfg.inject`` are applied at their
    exact simulation time. The session (when ``session_dir`` is given) is complete up to the end — or
    up to the last cycle before a crash.
    """
    import time
    import uuid
    from pathlib import Path

    from jointfree.clock import VirtualClock
    from jointfree.control.loop import LoopOptions, ServoLoop
    from jointfree.control.session import SessionWriter
    from jointfree.control.supervisor import Supervisor
    from jointfree.drivers.canopen_bank import CanopenBank
    from jointfree.sim_backends.hil import HilWorld
    from jointfree.sim_backends.sim_camera import make_sim_camera
    from jointfree.sim_backends.virtual_bus import FaultableVirtualBus

    wall0 = time.perf_counter()
    prep = prepare_sim(cfg)  # everything validated before anything is built
    robot, target_T, effects, setup, law = (
        prep.robot,
        prep.target_T,
        prep.effects,
        prep.setup,
        prep.law,
    )
    overrides, period, limits, resolved = prep.overrides, prep.period, prep.limits, prep.resolved
    model = prep.controller_robot  # the controller's kinematics; ``robot`` is the world's
    law_ref: list[Any] = []

    # -- build the world, the drives' bus, the controller's bank ----------------------------------
    clock = VirtualClock()
    channel = cfg.can_channel or f"jointfree-sim-{uuid.uuid4().hex[:12]}"
    tap = VirtualCanTap(channel)  # first on the channel: can.log holds the whole configuration too
    world = None
    bank = None
    ctrl_bus = None
    session = None
    try:
        world = HilWorld(
            robot,
            channel=channel,
            clock=clock,
            effects=effects,
            seed=cfg.seed,
            truth=cfg.truth,
            q0=prep.q0,
        )
        camera = make_sim_camera(
            world.plant.truth,
            lambda: (world.t_s, world.true_pose()),
            clock,
            setup=setup,
            **overrides,
        )
        # The controller's side before the drives are enabled: the first frame, the law and the vision
        # (whose numba kernels compile or load here, seconds with a cold cache) — nothing that may
        # compile must run once the drives wait for commands.
        vision_faults = FaultyVision(_geometric_measure)
        # Faults of the camera and of vision act on frames captured at or after their time.
        for f in cfg.inject:
            if f.kind == "camera-stall":
                dur = float(f.arg) if f.arg else math.inf
                camera.inject_fault("stall", f.t_s, dur if dur > 0 else math.inf)
            elif f.kind == "tracking-lost" and f.arg not in (None, "pattern"):
                camera.inject_fault("occlude", f.t_s, leg=int(f.arg or 1))
            elif f.kind == "tracking-lost" and (f.arg == "pattern" or (f.arg is None and cfg.law == "pose")):
                vision_faults.pattern_lost_from = f.t_s
            elif f.kind == "tracking-lost":
                camera.inject_fault("occlude", f.t_s, leg=1)
            elif f.kind == "nan-features":
                vision_faults.nan_from = f.t_s
        # First frame: the controller's initial pose guess from the pattern, when the pattern is seen.
        first = camera.read(0.0)
        initial_T = None
        measure_fn: Callable[[Any], Any] = _geometric_measure
        if first is not None:
            m0 = first.measurement if cfg.camera == "geometric" else None
            if m0 is None and cfg.camera == "rendered" and setup.pattern.kind != "none":
                try:
                    m0 = _rendered_pattern_measure(setup)(first)
                except ConfigError:
                    m0 = None
            if m0 is not None and getattr(m0, "cam_T_pattern", None) is not None:
                # A measured pose has noise in the axes the robot cannot move (Par4's tilt, a planar
                # robot's z): keep only the robot's own pose components for the model's first guess.
                initial_T = model.pose(model.components(pose_estimator(model, setup)(m0)))
        if cfg.law != "pose":
            law = build_law(cfg, model, setup, target_T, initial_T)
        law_ref.append(law)
        if cfg.camera == "rendered":
            measure_fn = rendered_vision(cfg.law, model, setup, law_ref, initial_T)
        vision_faults.measure = measure_fn
        ctrl_bus = FaultableVirtualBus(channel)
        ctrl_clock = ControllerClock(clock)
        bank = CanopenBank(world.axes, ctrl_clock, bus=ctrl_bus)
        barrier = NotifierBarrier(bank.network, tap.bus)
        bank.configure()
        bank.enable()
        # From here on the bank never waits for a drive's answer (commands, halt and quick stop only
        # send; the run ends without a blocking disable, LoopOptions.disable_at_end=False below): the
        # world's synchronous pump at each step handles every frame, and the background pump thread
        # would only burn CPU polling — and, run beside the steps, make can.log depend on thread
        # scheduling. A bank call that waits for answers would now wait for a world that does not
        # move (the virtual clock stands still until the loop steps it): such calls are refused.
        world.simbus.stop_thread()
        if world.simbus.thread_alive:
            from jointfree.errors import BusError

            raise BusError(
                "the simulator's pump thread did not stop: the lock-step run would not be reproducible"
            )
        _refuse_blocking_calls(bank)
        if session_dir is not None:
            session = SessionWriter(Path(session_dir), resolved, can_channel="can0")
        lockstep = LockstepWorld(
            world,
            camera,
            barrier,
            lambda f: _apply_world_fault(f, world, ctrl_bus),
            cfg.inject,
            tap=tap,
            controller_clock=ctrl_clock,
        )
        if session is not None:
            for msg in lockstep.drain():  # the configuration and enable traffic, at t = 0
                session.log_can(msg)
            session.flush_can()
        lockstep.step(period)
        options = LoopOptions(
            period_s=period,
            duration_s=cfg.duration_s,
            converge_position_m=cfg.converge_position_m,
            converge_orientation_rad=cfg.converge_orientation_rad,
            converge_hold_s=cfg.converge_hold_s,
            tail_s=cfg.tail_s,
            # The simulated drives only change state while the world steps; a blocking disable would
            # wait for a world that does not move. The session ends with them halted (or quick-stopped).
            disable_at_end=False,
        )
        sup = Supervisor(limits)
        loop = ServoLoop(
            robot=model,
            clock=ctrl_clock,
            camera=camera,
            measure=vision_faults,
            law=law,
            bank=bank,
            supervisor=sup,
            pose_of=pose_estimator(model, setup),
            target_T=target_T,
            options=options,
            world=lockstep,
            truth=world.true_pose,
            session=session,
            can_tap=lockstep,
            stop_frame=rpdo_stop_frame(world.nodes),
            on_cycle=on_cycle,
            keep_alive=bank.service,
        )
        result = loop.run()
        summary = _summary(robot, cfg.law, result, cfg.inject, lockstep, world, wall0)
        record = resolved["model"]
        summary["model"] = (
            f"{record['name']} ({record['source']})" if record.get("derived") else record["name"]
        )
        summary["model_geometry_sha256"] = record["geometry_sha256"]
        return _finish_run(session, summary, result, session_dir)
    finally:
        if session is not None:
            session.close()
        for part in (bank, world):
            if part is not None:
                _close_quietly(part.close)
        if ctrl_bus is not None:
            _close_quietly(ctrl_bus.shutdown)
        _close_quietly(tap.close)


def pose_estimator(robot: ParallelRobot, setup: Any) -> Any:
    """The measured-pose estimator for a camera setup, eye-to-hand or eye-in-hand."""
    from jointfree.control.loop import PoseEstimator

    if getattr(setup, "mount", "eye_to_hand") == "eye_in_hand":
        return PoseEstimator(
            robot, setup.platform_T_cam, np.eye(4), eye_in_hand=True, base_T_pattern=setup.base_T_pattern
        )
    return PoseEstimator(robot, setup.base_T_cam, setup.platform_T_pattern)


def _finish_run(session: Any, summary: dict[str, Any], result: Any, session_dir: Any) -> RunOutcome:
    """Close the session with the summary; exit code 1 for a stop caused by a fault, else 0."""
    summary["session"] = str(session_dir) if session_dir is not None else None
    if session is not None:
        session.finish(summary)
    code = 1 if (result.stop is not None and result.stop.is_fault) else 0
    return RunOutcome(
        summary=summary, result=result, session_dir=str(session_dir) if session_dir else None, exit_code=code
    )


def _close_quietly(close: Callable[[], Any]) -> None:
    import logging

    try:
        close()
    except Exception as exc:  # cleanup after the run: report, never raise over the run's outcome
        logging.getLogger(__name__).warning("closing %s: %s: %s", close, type(exc).__name__, exc)


def _setup_fps(setup: Any) -> float:
    from jointfree.sim_backends.sim_camera import sim_config_for

    return float(sim_config_for(setup).fps)


def _apply_world_fault(f: FaultSpec, world: Any, ctrl_bus: FaultableVirtualBus | None) -> None:
    if f.kind in EMCY_CODES:
        world.inject_fault(world.nodes[f.actuator], EMCY_CODES[f.kind])
    elif f.kind == "heartbeat-loss":
        world.set_heartbeat(world.nodes[f.actuator], False)
    elif f.kind == "can-loss":
        world.set_frame_loss(float(f.arg or 0.0) / 100.0)
    elif f.kind == "can-delay":
        world.set_frame_delay(float(f.arg or 0.0))
    elif f.kind == "bus-off":
        world.bus_off(math.inf)
        if ctrl_bus is not None:
            ctrl_bus.failed = "bus-off (error counter above 255: the CAN controller left the bus)"


def _sim_resolved(
    cfg: SimConfig,
    robot: ParallelRobot,
    start_c: np.ndarray,
    target_c: np.ndarray,
    effects: list[Any],
    law: Any,
    limits: Any,
) -> dict[str, Any]:
    """The resolved configuration written to the session's config.toml."""
    return {
        "kind": "sim",
        "seed": cfg.seed,
        "duration_s": cfg.duration_s,
        "robot": {
            "name": robot.name,
            "source": robot.source,
            "kind": robot.kind,
            "n_legs": robot.n_legs,
            "dof": robot.dof,
            "pose_components": list(robot.pose_names),
            "truth": cfg.truth or "nominal",
            "geometry_sha256": geometry_sha256(robot),
        },
        "law": {"name": cfg.law, "gain": law.gain.describe(), "start": start_c, "target": target_c},
        "camera": {
            "mode": cfg.camera,
            "fps": cfg.fps,
            "noise_px": cfg.noise_px,
            "pixel_noise_px": cfg.pixel_noise_px,
            "pose_noise": list(cfg.pose_noise) if cfg.pose_noise else [0.0, 0.0],
        },
        "effects": {
            "source": "default friction"
            if cfg.effects is None
            else ("list" if isinstance(cfg.effects, (list, tuple)) else str(cfg.effects)),
            "list": [[e.type, e.actuator or 0, e.value] for e in effects],
        },
        "inject": [str(f) for f in cfg.inject],
        "converge": {
            "position_m": cfg.converge_position_m,
            "orientation_rad": cfg.converge_orientation_rad,
            "hold_s": cfg.converge_hold_s,
        },
        "limits": {
            "frame_timeout_s": limits.frame_timeout_s,
            "max_joint_velocity": limits.max_joint_velocity,
            "joint_margin": limits.joint_margin,
            "heartbeat_timeout_s": limits.heartbeat_timeout_s,
            "max_lost_legs": limits.max_lost_legs,
            "cond_slow": limits.cond_slow,
            "cond_stop": limits.cond_stop,
        },
    }


def _summary(
    robot: ParallelRobot,
    law_name: str,
    result: Any,
    faults: Sequence[FaultSpec],
    lockstep: LockstepWorld | None,
    world: Any,
    wall0: float,
) -> dict[str, Any]:
    import time

    stop = result.stop
    fault_times = [t for t, _ in lockstep.applied] if lockstep is not None else []
    fault_times += [f.t_s for f in faults if f.kind not in WORLD_FAULTS and f.t_s <= result.end_time_s]
    fault_t = min(fault_times) if fault_times else None
    stop_t = result.stop_command_time_s
    latency = None
    if fault_t is not None and stop_t is not None and stop is not None and stop.is_fault:
        latency = stop_t - fault_t
    sim_s = result.end_time_s - result.start_time_s
    wall = time.perf_counter() - wall0
    forbidden = sum(len(v) for v in world.forbidden_reads().values()) if world is not None else None
    return {
        "robot": robot.name,
        "law": law_name,
        "converged": result.converged,
        "final_position_error_m": result.final_true_position_error_m
        if result.final_true_position_error_m is not None
        else result.final_position_error_m,
        "final_orientation_error_rad": result.final_true_orientation_error_rad
        if result.final_true_orientation_error_rad is not None
        else result.final_orientation_error_rad,
        "error_source": "simulator truth"
        if result.final_true_position_error_m is not None
        else "measurement",
        "final_measured_position_error_m": result.final_position_error_m,
        "final_measured_orientation_error_rad": result.final_orientation_error_rad,
        "time_to_converge_s": result.time_to_converge_s,
        "cycles": result.cycles,
        "max_condition_number": result.max_condition_number,
        "stop_reason": stop.reason if stop is not None else None,
        "stop_message": stop.message if stop is not None else None,
        "stop_kind": stop.kind if stop is not None else None,
        "stop_error": result.stop_error,
        "stop_decision_time_s": stop.t_s if stop is not None else None,
        "fault_time_s": fault_t,
        "stop_time_s": stop_t,
        "stop_latency_s": latency,
        "faults": [str(f) for f in faults],
        "missed_cycles": result.missed_cycles,
        "frames_dropped": result.frames_dropped,
        "min_command_scale": result.min_scale,
        "events": result.events[-50:],
        "simulated_s": sim_s,
        "wall_s": wall,
        "realtime_factor": sim_s / wall if wall > 0 else None,
        "forbidden_reads": forbidden,
        "drive_states_at_end": [d.state.name for d in world.drives] if world is not None else None,
    }


# --------------------------------------------------------------------------------------------------
# Hardware runs
# --------------------------------------------------------------------------------------------------
class BankCanTap(can.Listener):
    """The session's CAN log on a real (or cross-process) bus: every frame the bank's canopen network
    sends (its ``send_message`` is wrapped) and every frame it receives (a listener on its notifier),
    stamped on the run clock. Thread-safe: the notifier thread appends, the loop drains."""

    def __init__(self, network: Any, clock: Any) -> None:
        import threading
        import time

        self.clock = clock
        self._lock = threading.Lock()
        self._frames: list[can.Message] = []
        # python-can stamps received frames with the epoch; the run clock starts elsewhere.
        self._offset = time.time() - clock.now()
        original = network.send_message

        def send_message(can_id: int, data: bytes, remote: bool = False) -> None:
            original(can_id, data, remote)
            msg = can.Message(
                arbitration_id=can_id,
                data=bytes(data),
                is_extended_id=can_id > 0x7FF,
                is_remote_frame=remote,
                is_rx=False,
            )
            msg.timestamp = self.clock.now()
            with self._lock:
                self._frames.append(msg)

        network.send_message = send_message
        if network.notifier is not None:
            network.notifier.add_listener(self)

    # can.Listener protocol
    def on_message_received(self, msg: can.Message) -> None:
        copy = can.Message(
            arbitration_id=msg.arbitration_id,
            data=bytes(msg.data),
            is_extended_id=msg.is_extended_id,
            is_remote_frame=msg.is_remote_frame,
            is_error_frame=msg.is_error_frame,
        )
        copy.timestamp = max(0.0, float(msg.timestamp) - self._offset) if msg.timestamp else self.clock.now()
        with self._lock:
            self._frames.append(copy)

    def on_error(self, exc: Exception) -> None:  # a notifier error: the bank's health reports the bus
        pass

    def stop(self) -> None:
        pass

    def drain(self) -> list[can.Message]:  # CanTap protocol
        with self._lock:
            out, self._frames = self._frames, []
        out.sort(key=lambda m: m.timestamp)
        return out


def run_servo(
    setup: ServoSetup,
    *,
    session_dir: Any = None,
    reset_faults: bool = False,
    on_cycle: Callable[[dict[str, Any]], None] | None = None,
    camera: Any = None,
    clock: Any = None,
) -> RunOutcome:
    """The loop on hardware (or on ``jointfree sim serve`` in another process): wall clock, the setup's
    CAN interface and drives, its camera. ``camera``/``clock`` may be given (tests, replays)."""
    import time
    from pathlib import Path

    from jointfree.clock import WallClock
    from jointfree.control.laws import make_law
    from jointfree.control.loop import LoopOptions, ServoLoop
    from jointfree.control.session import SessionWriter
    from jointfree.control.supervisor import Supervisor
    from jointfree.drivers.canopen_bank import CanopenBank

    wall0 = time.perf_counter()
    clock = clock or WallClock()
    robot, cs = setup.robot, setup.camera_setup
    law = make_law(setup.law_name, robot, cs, setup.target_T, gain=setup.gain)
    period = 1.0 / float(setup.camera["fps"])
    limits = _limits_for(robot, law, setup.law_name, period, dict(setup.limits), setup.source)
    hb_ms = max(a.drive.producer_heartbeat_ms for a in setup.axes)
    if "heartbeat_timeout_s" not in setup.limits and hb_ms > 0:
        limits.heartbeat_timeout_s = 3.5 * hb_ms / 1000.0
    session = None
    bank = None
    own_camera = camera is None
    try:
        remote = str(setup.camera["device"]).startswith("tcp://")
        if camera is None and remote:
            # `jointfree sim serve`'s camera in another process (loopback only, checked by RemoteCamera)
            from jointfree.sim_backends.sim_camera import RemoteCamera

            host, _, port = str(setup.camera["device"])[len("tcp://") :].rpartition(":")
            camera = RemoteCamera(host, int(port))
        elif camera is None:
            from jointfree.drivers.opencv_camera import OpenCvCamera

            cam = setup.camera
            camera = OpenCvCamera(
                cam["device"],
                clock,
                width=cam.get("width"),
                height=cam.get("height"),
                fps=cam.get("fps"),
                fourcc=cam.get("fourcc"),
                exposure=cam.get("exposure"),
            )
        # The vision before the bank: its numba kernels compile (or load) here, seconds with a cold
        # cache — never once the drives are enabled and waiting for commands.
        if setup.law_name == "pose":
            measure = _rendered_pattern_measure(cs)
        else:
            law_ref = [law]
            measure = RenderedLegVision(robot, cs, law_ref, robot.home_T)
        pose_of = pose_estimator(robot, cs)
        bank = CanopenBank(setup.axes, clock, **setup.bank_kwargs, **setup.can_kwargs)
        tap = BankCanTap(bank.network, clock)
        if session_dir is not None:
            session = SessionWriter(
                Path(session_dir), setup.resolved, can_channel=str(setup.can_kwargs.get("channel", "can0"))
            )
        bank.configure()
        bank.enable(reset_faults=reset_faults)
        conv = setup.converge
        options = LoopOptions(
            period_s=period,
            duration_s=setup.duration_s,
            converge_position_m=float(conv["position_m"] or 2e-3),
            converge_orientation_rad=float(conv["orientation_rad"] or 0.01),
            converge_hold_s=conv["hold_s"],
            tail_s=0.0,
            disable_at_end=True,
            camera_on_run_clock=not remote,
        )
        loop = ServoLoop(
            robot=robot,
            clock=clock,
            camera=camera,
            measure=measure,
            law=law,
            bank=bank,
            supervisor=Supervisor(limits),
            pose_of=pose_of,
            target_T=setup.target_T,
            options=options,
            session=session,
            can_tap=tap,
            stop_frame=rpdo_stop_frame([a.node_id for a in setup.axes]),
            on_cycle=on_cycle,
            keep_alive=bank.service,
        )
        result = loop.run()
        summary = _summary(robot, setup.law_name, result, [], None, None, wall0)
        summary["setup"] = setup.source
        return _finish_run(session, summary, result, session_dir)
    finally:
        if session is not None:
            session.close()
        # Cleanup must never hide the run's own outcome or error (e.g. a notifier error re-raised by
        # canopen on disconnect): each part is closed on its own.
        if bank is not None:
            _close_quietly(bank.close)
        if own_camera and camera is not None:
            _close_quietly(camera.close)
