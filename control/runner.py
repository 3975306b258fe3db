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
from typing import Any

import can
import numpy as np

from jointfree.control.kinematics.base import ParallelRobot
from jointfree.errors import ConfigError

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
class FaultyCamera:
    """A camera that stops delivering frames while a ``camera-stall`` is active (reads time out)."""

    def __init__(self, camera: Any, clock: Any) -> None:
        self.camera = camera
        self.clock = clock
        self.stall_from: float | None = None
        self.stall_until: float = math.inf

    @property
    def stats(self) -> Any:
        return self.camera.stats

    def stalled(self, t: float) -> bool:
        return self.stall_from is not None and self.stall_from <= t + 1e-9 < self.stall_until

    def read(self, timeout_s: float) -> Any:
        if self.stalled(self.clock.now()):
            self.camera.stats.timeouts += 1
            return None
        return self.camera.read(timeout_s)

    def close(self) -> None:
        self.camera.close()


class FaultyVision:
    """Vision with injected measurement faults: lost features (a leg or the pattern), NaN features."""

    def __init__(self, measure: Callable[[Any], Any]) -> None:
        self.measure = measure
        self.lost_legs: set[int] = set()
        self.pattern_lost = False
        self.nan = False

    def __call__(self, frame: Any) -> Any:
        m = self.measure(frame)
        if m is None:
            return m
        if self.pattern_lost:
            m.cam_T_pattern = None
        if self.lost_legs and m.edge_valid is not None:
            ev = np.array(m.edge_valid, dtype=bool)
            for i in self.lost_legs:
                if i < ev.shape[0]:
                    ev[i] = False
            m.edge_valid = ev
        if self.nan:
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
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)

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
    """RPDO1 frames at or after ``t_s`` that command a non-zero velocity with operation enabled (there
    must be none after a stop)."""
    is_stop = rpdo_stop_frame(node_ids)
    rpdo = {0x200 + n for n in node_ids}
    return [m for m in messages if m.timestamp >= t_s - 1e-12 and m.arbitration_id in rpdo and not is_stop(m)]


# --------------------------------------------------------------------------------------------------
# Law and supervisor from options
# --------------------------------------------------------------------------------------------------
LAW_NAMES = ("pose", "leg-direction", "leg-edge", "line")


def default_start_target(robot: ParallelRobot) -> tuple[np.ndarray, np.ndarray]:
    """Default start and target pose components (dof,).

    Hexapod: target home, start 0.0942 m and 0.312 rad away from it (paper 000 Table 1's initial
    errors), chosen inside the joint limits with a 32 mm margin. Others: home as target and a start
    sampled (fixed seed) well inside the limits.
    """
    home = robot.components(robot.home_T)
    if robot.kind == "gough_stewart" and robot.n_legs == 6:
        start = np.array([0.0908, 0.023, 0.5557, 0.0807, -0.3005, 0.0226])
        start[:3] += home[:3] - np.array([0.0, 0.0, 0.565544173])
        T = robot.pose(start)
        if np.all(robot.within_limits(robot.ikm(T), margin=0.005)):
            return start, home
    rng = np.random.default_rng(12345)
    T = robot.sample_poses(
        rng, 1, spread=0.6, margin=0.1 * float(np.min(np.ptp(robot.joint_limits, axis=1)))
    )[0]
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
    "rendered", ``noise_px``, ``pose_noise`` (m, rad), ``effects`` (TOML path; None = friction
    deadband; "none" or "ideal" = no effect), ``inject`` (fault specs).
    ``fps`` overrides the camera rate; ``converge_*`` the convergence test; ``limits`` a table of
    supervisor limits (see :func:`jointfree.control.supervisor.limits_from_section`).
    """

    robot: str = "gough_stewart"
    law: str = "pose"
    start: Any = None
    target: Any = None
    gain: float | None = None
    adaptive: str | None = None
    duration_s: float = 10.0
    camera: str = "rendered"
    noise_px: float = 0.0
    pose_noise: tuple[float, float] | None = None
    effects: str | None = None
    seed: int = 0
    inject: list[FaultSpec] = field(default_factory=list)
    fps: float | None = None
    converge_position_m: float = 2e-3
    converge_orientation_rad: float = 0.01
    converge_hold_s: float | None = 0.5
    tail_s: float = 0.2
    limits: dict[str, Any] = field(default_factory=dict)
    truth: str | None = None
    can_channel: str | None = None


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
    axes = axes_from_section(drives, eds_dirs=eds_dirs)
    drives.finish()
    if len(axes) != robot.n_legs:
        raise drives.error("node_ids", f"{len(axes)} drives for a robot with {robot.n_legs} legs")
    from jointfree.drivers.canopen_bank import check_velocity_dictionary, load_object_dictionary

    for a in axes:
        check_velocity_dictionary(load_object_dictionary(a.drive.eds, a.node_id), a.node_id, str(a.drive.eds))

    cam = root.section("camera", required=True)
    camera: dict[str, Any] = {"device": cam.string("device")}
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

    gain = parse_gain(gain_value, tuple(float(v) for v in adaptive) if adaptive is not None else None)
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
        default_max_lost_legs=leg_redundancy(law),
    )
