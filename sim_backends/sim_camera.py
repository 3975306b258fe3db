"""The simulated camera: the Camera protocol of ``jointfree.drivers.camera`` over the plant's TRUE pose,
with the imperfections real cameras have, on the run's clock.

``SimCamera(robot, setup, truth, clock, config)`` captures frames at ``config.fps`` from ``truth()``
(a callable returning ``(t_s, base_T_platform)``, the plant's true pose; ``robot`` carries the TRUE
geometry), and delivers them through :meth:`SimCamera.read` like ``cv2.VideoCapture`` would:

* mode ``geometric``: ``Frame.measurement`` holds exact or noisy features (camera_geometric), no image;
  ``rendered``: ``Frame.image`` is a grey uint8 image (camera_render), no measurement; ``both``: both.
* effects (config ``[sim]`` and the fault-injection API :meth:`SimCamera.inject`):
  ``latency`` (a frame is delivered ``latency`` s after its capture: frames describe the past), frame
  drops (probability per frame), timestamp jitter (the reported capture time is off by a Gaussian
  error), a leg occluded for a while (its edges lost in geometric mode; a card in front of it in
  rendered mode), a frozen camera (new sequence numbers and timestamps, old content), a stalled
  camera (no frame at all), exposure (gain) changes, motion blur (``exposure_time`` > 0).

Timing. Capture k happens at ``t_k = start_s + k / fps`` on the clock. The loop must call
:meth:`SimCamera.poll` after each plant step (cheap: it records the true pose and captures due frames),
so that a frame captured at ``t_k`` shows the pose at ``t_k`` (interpolated between the recorded
samples) even when it is delivered later. :meth:`read` first polls, then returns the newest delivered
frame not returned yet; with a virtual clock it never waits (lock-step: advance the clock to
:meth:`next_frame_time` first), with a wall clock it waits up to ``timeout_s``. Skipped frames show as
sequence gaps (``stats.drops``), a read that finds nothing counts in ``stats.timeouts``;
``stats.extra`` tells the causes apart: ``captured``, ``lost_in_camera`` (drops and stalls) and
``superseded`` (delivered frames a newer one replaced before any read).

Determinism: frame k draws all its randomness from ``np.random.default_rng([seed, k])``, so the same
seed gives the same frames whatever the polling pattern.
"""

from __future__ import annotations

import contextlib
import io
import ipaddress
import math
import socket
import struct
import threading
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from jointfree.clock import Clock, VirtualClock
from jointfree.config import Section
from jointfree.control.kinematics.base import ParallelRobot, inverse_pose, se3_exp, se3_log
from jointfree.drivers.camera import CameraStats, Frame
from jointfree.errors import CameraError, ConfigError
from jointfree.sim_backends.camera_geometric import GeometricNoise, apply_noise, to_measurement, true_features
from jointfree.sim_backends.camera_render import Renderer, RenderOptions, plate_outline_for
from jointfree.vision.camera_setup import CameraSetup, load_camera_setup
from jointfree.vision.features import Measurement

MODES = ("geometric", "rendered", "both")
FAULT_KINDS = ("stall", "freeze", "drop", "occlude", "latency", "jitter", "exposure")
Truth = Callable[[], tuple[float, np.ndarray]]


@dataclass(frozen=True)
class CameraFault:
    """One camera fault over [start_s, end_s) on the run's clock.

    kinds and ``value``: ``stall`` (no frame), ``freeze`` (old content, new seq/timestamps), ``drop``
    (value = drop probability), ``occlude`` (``leg`` 1-based; value = fraction of the leg hidden by a
    card, default 1 — the geometric camera loses a leg hidden over 70 % or more of its length, a partly
    hidden one stays measurable), ``latency`` (value = extra latency, s), ``jitter`` (value = extra timestamp σ, s),
    ``exposure`` (value = gain factor).
    """

    kind: str
    start_s: float
    end_s: float = math.inf
    value: float = 1.0
    leg: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"camera fault: kind must be one of {', '.join(FAULT_KINDS)}, got {self.kind!r}")
        if not self.end_s >= self.start_s:
            raise ValueError(f"camera fault {self.kind}: end {self.end_s} before start {self.start_s}")
        if self.kind == "occlude" and (self.leg is None or self.leg < 1):
            raise ValueError("camera fault occlude: needs leg = 1-based leg number")
        if self.kind in ("latency", "jitter", "drop") and self.value < 0:
            raise ValueError(f"camera fault {self.kind}: value must be >= 0, got {self.value}")

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.end_s


@dataclass(frozen=True)
class SimCameraConfig:
    """Frame rate, mode, effects and noise of the simulated camera (config table ``[sim]``).

    Attributes:
        mode: ``geometric``, ``rendered`` or ``both``.
        fps: frame rate, frames/s.
        latency_s: capture → delivery delay, s.
        jitter_s: σ of the reported timestamp's error, s.
        drop_rate: probability that a frame is lost.
        gain: exposure gain of rendered frames.
        exposure_time_s: > 0 renders motion blur over this exposure (``blur_samples`` sub-frames).
        seed: randomness seed (frame k uses ``default_rng([seed, k])``).
        noise: geometric-mode measurement noise.
        render: appearance and sensor noise of rendered frames.
        faults: scheduled faults (also added at run time with :meth:`SimCamera.inject`).
    """

    mode: str = "geometric"
    fps: float = 30.0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    drop_rate: float = 0.0
    gain: float = 1.0
    exposure_time_s: float = 0.0
    blur_samples: int = 4
    seed: int = 0
    noise: GeometricNoise = field(default_factory=GeometricNoise)
    render: RenderOptions = field(default_factory=RenderOptions)
    faults: tuple[CameraFault, ...] = ()

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"SimCameraConfig: mode must be one of {MODES}, got {self.mode!r}")
        if not (self.fps > 0 and math.isfinite(self.fps)):
            raise ValueError(f"SimCameraConfig: fps must be a positive number, got {self.fps}")
        if self.latency_s < 0 or self.jitter_s < 0 or self.exposure_time_s < 0:
            raise ValueError("SimCameraConfig: latency, jitter and exposure time must be >= 0")
        if not 0.0 <= self.drop_rate <= 1.0:
            raise ValueError(f"SimCameraConfig: drop_rate must be in [0, 1], got {self.drop_rate}")
        if self.blur_samples < 1:
            raise ValueError(f"SimCameraConfig: blur_samples must be >= 1, got {self.blur_samples}")


def sim_config_from_section(sec: Section) -> SimCameraConfig:
    """Parse a ``[sim]`` table (keys as the :class:`SimCameraConfig` attributes without units:
    ``mode fps latency jitter drop_rate gain exposure_time blur_samples seed``, ``[noise]`` with
    ``pose_m pose_rad pixel_px border_round_px``, ``[render]`` with ``background background_dn
    sensor_noise_dn ambient optics_blur_px independent_noise light_dir``, and ``[[fault]]`` with ``kind start duration value leg``)."""
    d = SimCameraConfig()
    noise = d.noise
    if sec.has("noise"):
        ns = sec.section("noise")
        noise = GeometricNoise(
            pose_noise_m=ns.number("pose_m", 0.0, min_value=0.0),
            pose_noise_rad=ns.number("pose_rad", 0.0, min_value=0.0),
            pixel_noise_px=ns.number("pixel_px", 0.0, min_value=0.0),
            border_round_px=ns.number("border_round_px", 0.0, min_value=0.0),
        )
        ns.finish()
    render = d.render
    if sec.has("render"):
        rs = sec.section("render")
        light_dir = rs.vector("light_dir", 3, list(render.light_dir))
        if not np.any(light_dir):
            raise rs.error("light_dir", "must not be all zeros (it is the direction towards the light)")
        render = RenderOptions(
            background=rs.string("background", render.background, choices=("plain", "textured")),
            background_dn=rs.number("background_dn", render.background_dn, min_value=0.0, max_value=255.0),
            sensor_noise_dn=rs.number(
                "sensor_noise_dn", render.sensor_noise_dn, min_value=0.0, max_value=50.0
            ),
            ambient=rs.number("ambient", render.ambient, min_value=0.0, max_value=1.0),
            optics_blur_px=rs.number("optics_blur_px", render.optics_blur_px, min_value=0.0, max_value=10.0),
            independent_noise=rs.boolean("independent_noise", render.independent_noise),
            light_dir=(float(light_dir[0]), float(light_dir[1]), float(light_dir[2])),
        )
        rs.finish()
    faults = []
    for fs in sec.sections("fault"):
        kind = fs.string("kind", choices=FAULT_KINDS)
        start = fs.number("start", min_value=0.0)
        duration = fs.number("duration", math.inf, positive=True) if fs.has("duration") else math.inf
        value = fs.number("value", 1.0)
        leg = fs.integer("leg", min_value=1) if fs.has("leg") else None
        fs.finish()
        try:
            faults.append(CameraFault(kind, start, start + duration, value, leg))
        except ValueError as exc:
            raise fs.error("kind", str(exc)) from None
    cfg = SimCameraConfig(
        mode=sec.string("mode", d.mode, choices=MODES),
        fps=sec.number("fps", d.fps, positive=True, max_value=10000.0),
        latency_s=sec.number("latency", d.latency_s, min_value=0.0, max_value=10.0),
        jitter_s=sec.number("jitter", d.jitter_s, min_value=0.0, max_value=1.0),
        drop_rate=sec.number("drop_rate", d.drop_rate, min_value=0.0, max_value=1.0),
        gain=sec.number("gain", d.gain, positive=True, max_value=100.0),
        exposure_time_s=sec.number("exposure_time", d.exposure_time_s, min_value=0.0, max_value=1.0),
        blur_samples=sec.integer("blur_samples", d.blur_samples, min_value=1, max_value=64),
        seed=sec.integer("seed", d.seed, min_value=0),
        noise=noise,
        render=render,
        faults=tuple(faults),
    )
    sec.finish()
    return cfg


def sim_config_for(setup: CameraSetup, **overrides: Any) -> SimCameraConfig:
    """The setup's ``[sim]`` table (default values without one), with keyword ``overrides``."""
    raw: Mapping[str, Any] | None = setup.extra.get("sim")
    cfg = (
        SimCameraConfig()
        if raw is None
        else sim_config_from_section(Section(dict(raw), source=setup.source, path="sim"))
    )
    return replace(cfg, **overrides) if overrides else cfg


@dataclass
class _Pending:
    deliver_s: float
    frame: Frame


class SimCamera:
    """A camera over the plant's true pose (see module docstring). Thread-safe: one lock around state.

    Args:
        robot: the robot with its TRUE geometry (``leg_segments``, ``leg_radius_m``).
        setup: camera placement and pattern.
        truth: ``() -> (t_s, base_T_platform)``, the plant's true pose now.
        clock: the run's clock (``VirtualClock`` in lock-step simulation).
        config: rate, mode, effects, noise.
        start_s: time of capture 0 (default: ``clock.now()``).
    """

    def __init__(
        self,
        robot: ParallelRobot,
        setup: CameraSetup,
        truth: Truth,
        clock: Clock,
        config: SimCameraConfig | None = None,
        *,
        start_s: float | None = None,
        history_s: float = 2.0,
    ) -> None:
        self.robot = robot
        self.setup = setup
        self.config = config or SimCameraConfig()
        self._truth = truth
        self._clock = clock
        self._virtual = isinstance(clock, VirtualClock)
        self._lock = threading.RLock()
        self._stats = CameraStats()
        self._period = 1.0 / self.config.fps
        self._start = float(clock.now() if start_s is None else start_s)
        self._next_k = 0
        self._history: deque[tuple[float, np.ndarray]] = deque()
        self._history_s = max(history_s, self.config.latency_s + self.config.exposure_time_s + 1.0)
        self._pending: list[_Pending] = []
        self._faults: list[CameraFault] = list(self.config.faults)
        self._frozen: tuple[np.ndarray | None, Measurement | None] | None = None
        # Frame k's generator after its first draw, and that draw (see _frame_rng).
        self._rng_k: tuple[int, np.random.Generator, float] | None = None
        self._last_content: tuple[np.ndarray | None, Measurement | None] | None = None
        self._truth_of_seq: deque[tuple[int, float, np.ndarray]] = deque(maxlen=256)
        self._closed = False
        for f in self._faults:
            self._check_fault(f)
        # The pose at start: capture 0 (at start_s) may come before the loop's first poll.
        self._history.append(self._checked_truth())
        self.renderer: Renderer | None = None
        seg = robot.leg_segments(robot.home_T)
        inv = inverse_pose(robot.home_T)
        plat = seg[:, 1] @ inv[:3, :3].T + inv[:3, 3]
        # The plate carrying the pattern hides the legs behind it, in both modes.
        self.plate_outline = plate_outline_for(setup, plat, 2.0 * robot.leg_radius_m)
        if self.config.mode != "geometric":
            self.renderer = Renderer(
                setup, robot.leg_radius_m, self.plate_outline, self.config.render, seed=self.config.seed
            )
            if getattr(setup.pattern, "kind", None) == "chessboard":
                # The frames' pose vision tracks the chessboard with compiled checks: loaded now, as
                # the renderer's kernels are, not in the loop's first frame.
                from jointfree.vision.pattern_pose import warm_tracking_kernels

                warm_tracking_kernels()

    # -- Camera protocol ------------------------------------------------------------------------
    @property
    def stats(self) -> CameraStats:
        return self._stats

    def read(self, timeout_s: float) -> Frame | None:
        """The newest delivered frame not returned yet, or None (a timeout). See the module docstring."""
        if self._closed:
            raise CameraError("simulated camera: read after close")
        deadline = self._clock.now() + max(float(timeout_s), 0.0)
        while True:
            self.poll()
            with self._lock:
                now = self._clock.now()
                due = [p for p in self._pending if p.deliver_s <= now + 1e-12]
                if due:
                    newest = max(due, key=lambda p: p.frame.seq)
                    self._bump("superseded", len([p for p in due if p.frame.seq < newest.frame.seq]))
                    self._pending = [p for p in self._pending if p.frame.seq > newest.frame.seq]
                    self._stats.record(newest.frame.seq)
                    return newest.frame
                if self._virtual or now >= deadline:
                    self._stats.timeouts += 1
                    return None
                wake = min(
                    [deadline] + [p.deliver_s for p in self._pending] + [self._capture_time(self._next_k)]
                )
            self._clock.sleep_until(min(wake, deadline))

    def close(self) -> None:
        self._closed = True

    # -- simulation API -------------------------------------------------------------------------
    def poll(self) -> None:
        """Record the true pose now and capture every frame due (call after each plant step)."""
        t_s, T = self._checked_truth()
        with self._lock:
            if not self._history or t_s > self._history[-1][0]:
                self._history.append((float(t_s), T))
            elif t_s == self._history[-1][0]:
                self._history[-1] = (float(t_s), T)
            while len(self._history) > 2 and self._history[0][0] < t_s - self._history_s:
                self._history.popleft()
            now = max(self._clock.now(), float(t_s)) if not self._virtual else self._clock.now()
            k_last = self._next_k - 1
            while self._capture_time(k_last + 1) <= now + 1e-12:
                k_last += 1
            if k_last < self._next_k:
                return
            # Frames that a newer delivered frame supersedes before anyone can read them (the poll came
            # late: nobody read the camera for a while) are lost as a real camera's overwritten buffer
            # would lose them; they are not rendered.
            skip_below = self._next_k
            for k in range(k_last, self._next_k - 1, -1):
                t_k = self._capture_time(k)
                if t_k + self._latency_at(t_k) <= now + 1e-12 and self._delivers(k):
                    skip_below = k
                    break
            self._bump("superseded", skip_below - self._next_k)
            for k in range(skip_below, k_last + 1):
                self._capture(k)
            self._next_k = k_last + 1

    def next_frame_time(self) -> float:
        """Delivery time of the next frame not delivered yet (nominal: it may be dropped), s."""
        with self._lock:
            pend = [p.deliver_s for p in self._pending]
            nxt = self._capture_time(self._next_k) + self._latency_at(self._capture_time(self._next_k))
            return min([*pend, nxt])

    def inject(self, fault: CameraFault) -> None:
        """Add a fault (kinds in :data:`FAULT_KINDS`); it acts on captures within its time window."""
        self._check_fault(fault)
        with self._lock:
            self._faults.append(fault)

    def _check_fault(self, fault: CameraFault) -> None:
        if fault.leg is not None and not 1 <= fault.leg <= self.robot.n_legs:
            raise ConfigError(
                "camera fault", "leg", f"{self.robot.name} has legs 1..{self.robot.n_legs}, got {fault.leg}"
            )

    def _checked_truth(self) -> tuple[float, np.ndarray]:
        t_s, T = self._truth()
        T = np.asarray(T, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not math.isfinite(float(t_s)):
            raise CameraError(
                f"simulated camera: truth() gave t={t_s!r} and a pose of shape {T.shape} (finite 4×4 expected)"
            )
        return float(t_s), T.copy()

    def inject_fault(
        self, kind: str, at_s: float, duration_s: float = math.inf, value: float = 1.0, leg: int | None = None
    ) -> CameraFault:
        """Convenience: ``inject(CameraFault(kind, at_s, at_s + duration_s, value, leg))``; returns it.
        A bad fault is a :class:`ConfigError` (the fault-injection CLI passes user input here)."""
        try:
            f = CameraFault(kind, at_s, at_s + duration_s, value, leg)
        except ValueError as exc:
            raise ConfigError("camera fault", kind, str(exc)) from None
        self.inject(f)
        return f

    def clear_faults(self) -> None:
        with self._lock:
            self._faults.clear()

    def true_pose_of(self, seq: int) -> tuple[float, np.ndarray] | None:
        """(true capture time, base_T_platform) of a recent frame ``seq`` (for tests and diagnosis)."""
        with self._lock:
            for s, t, T in self._truth_of_seq:
                if s == seq:
                    return t, T.copy()
        return None

    # -- internals ------------------------------------------------------------------------------
    def _bump(self, key: str, n: int) -> None:
        if n:
            self._stats.extra[key] = self._stats.extra.get(key, 0.0) + float(n)

    def _capture_time(self, k: int) -> float:
        return self._start + k * self._period

    def _active(self, kind: str, t: float) -> list[CameraFault]:
        return [f for f in self._faults if f.kind == kind and f.active(t)]

    def _latency_at(self, t: float) -> float:
        return self.config.latency_s + sum(f.value for f in self._active("latency", t))

    def _pose_at(self, t: float) -> np.ndarray:
        """True pose at time t, interpolated on SE(3) between the recorded samples (held at the ends)."""
        h = self._history
        if abs(t - h[-1][0]) <= 1e-12:  # the usual case: a capture at the latest poll
            return h[-1][1].copy()
        if t <= h[0][0]:
            return h[0][1].copy()
        if t >= h[-1][0]:
            return h[-1][1].copy()
        lo, hi = 0, len(h) - 1
        while hi - lo > 1:  # binary search in the deque (indexable)
            mid = (lo + hi) // 2
            if h[mid][0] <= t:
                lo = mid
            else:
                hi = mid
        (t0, T0), (t1, T1) = h[lo], h[hi]
        a = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
        if a <= 1e-9 or np.array_equal(T0, T1):
            return T0.copy()
        if a >= 1.0 - 1e-9:
            return T1.copy()
        return T0 @ se3_exp(a * se3_log(inverse_pose(T0) @ T1))

    def _delivers(self, k: int, u_drop: float | None = None) -> bool:
        """Frame k is neither stalled nor dropped. ``u_drop``: frame k's first random draw when the
        caller already made it (:meth:`_capture`; the same draw, not a second generator)."""
        t_k = self._capture_time(k)
        if self._active("stall", t_k):
            return False
        if u_drop is None:
            u_drop = self._frame_rng(k)[1]
        return bool(
            u_drop >= min(1.0, self.config.drop_rate + sum(f.value for f in self._active("drop", t_k)))
        )

    def _frame_rng(self, k: int) -> tuple[np.random.Generator, float]:
        """Frame k's generator (seeded by (seed, k)) after its first draw, and that draw (the drop's):
        made once per frame — :meth:`poll` asks whether a frame is delivered before :meth:`_capture`
        renders it, and a generator seeded from a sequence costs tens of µs to make."""
        if self._rng_k is not None and self._rng_k[0] == k:
            return self._rng_k[1], self._rng_k[2]
        rng = np.random.default_rng([self.config.seed, k])
        u_drop = float(rng.random())
        self._rng_k = (k, rng, u_drop)
        return rng, u_drop

    def _capture(self, k: int) -> None:
        t_k = self._capture_time(k)
        rng, u_drop = self._frame_rng(k)  # the first draw decides the drop
        self._rng_k = None  # the generator is this frame's now: its next draws are the jitter's, …
        u_jit = rng.standard_normal()
        if not self._delivers(k, u_drop):
            self._bump("lost_in_camera", 1)  # dropped or stalled: never captured
            return
        self._bump("captured", 1)
        sigma_j = self.config.jitter_s + sum(f.value for f in self._active("jitter", t_k))
        stamp = t_k + sigma_j * float(np.clip(u_jit, -3.0, 3.0))
        freeze = bool(self._active("freeze", t_k))
        T_k = self._pose_at(t_k)  # once: the frame's content and its recorded truth
        if freeze and self._last_content is not None:
            if self._frozen is None:
                self._frozen = self._last_content
            image, meas = self._frozen
        else:
            self._frozen = None
            image, meas = self._content(t_k, T_k, rng)
            self._last_content = (image, meas)
        if meas is not None:
            meas = replace(meas, timestamp_s=stamp)
        frame = Frame(seq=k, timestamp_s=stamp, image=image, measurement=meas)
        self._pending.append(_Pending(t_k + self._latency_at(t_k), frame))
        self._truth_of_seq.append((k, t_k, T_k))

    def _content(
        self, t_k: float, T: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray | None, Measurement | None]:
        """Image and/or measurement of capture time ``t_k`` at the true pose ``T`` (4, 4) then."""
        seg = self.robot.leg_segments(T)
        occl: dict[int, float] = {}
        for f in self._active("occlude", t_k):
            assert f.leg is not None
            occl[f.leg - 1] = max(occl.get(f.leg - 1, 0.0), float(f.value))
        meas = None
        if self.config.mode in ("geometric", "both"):
            feats = true_features(self.setup, self.robot.leg_radius_m, seg, T, self.plate_outline)
            occ = None
            if occl:
                occ = np.zeros((1, len(seg)), dtype=bool)
                # A leg hidden over (nearly) its whole length is lost; a partly hidden one stays measurable.
                for i, frac in occl.items():
                    if 0 <= i < len(seg) and frac >= 0.7:
                        occ[0, i] = True
            batch = apply_noise(feats, self.setup, self.robot.leg_radius_m, self.config.noise, rng, occ)
            meas = to_measurement(batch, 0, t_k, feats)
        image = None
        if self.renderer is not None:
            gain = self.config.gain
            for f in self._active("exposure", t_k):
                gain *= f.value
            n = self.config.blur_samples if self.config.exposure_time_s > 0 else 1
            if n == 1:
                # render() exposes only the box drawn this frame over pre-exposed background frames:
                # the same statistics as expose(render_radiance()), without two full-frame float passes.
                image = self.renderer.render(T, seg, rng, gain=gain, occluded_legs=occl)
            else:
                rad = np.zeros(self.renderer.shape, dtype=np.float32)
                for j in range(n):
                    tj = t_k - self.config.exposure_time_s * (1.0 - (j + 0.5) / n)
                    Tj = self._pose_at(tj)
                    rad += self.renderer.render_radiance(Tj, self.robot.leg_segments(Tj), occl)
                rad /= n
                image = self.renderer.expose(rad, rng, gain)
        return image, meas


def make_sim_camera(
    robot: ParallelRobot,
    truth: Truth,
    clock: Clock,
    *,
    camera: str | None = None,
    setup: CameraSetup | None = None,
    **overrides: Any,
) -> SimCamera:
    """A :class:`SimCamera` for ``robot`` (TRUE geometry): the setup from ``setup``, or ``camera`` (a
    shipped ``configs/cameras`` name or path), or the robot's ``[camera]`` table, or the default; its
    ``[sim]`` table with keyword ``overrides`` (e.g. ``mode="rendered"``, ``fps=50.0``)."""
    if setup is None:
        setup = load_camera_setup(robot, camera)
    try:
        cfg = sim_config_for(setup, **overrides)
    except (TypeError, ValueError) as exc:
        raise ConfigError(setup.source, "sim", str(exc)) from None
    return SimCamera(robot, setup, truth, clock, cfg)


def frames_at_poses(
    robot: ParallelRobot,
    setup: CameraSetup,
    poses: Sequence[np.ndarray],
    *,
    fps: float = 30.0,
    **overrides: Any,
) -> list[Frame]:
    """The frames a :class:`SimCamera` for ``robot`` and ``setup`` delivers when the robot stands at each
    pose of ``poses`` (base_T_platform, 4×4) in turn, one per 1/``fps`` s on a virtual clock (frame k
    captured at k/fps s): for tests and benchmarks that need a sequence of frames without a plant.
    ``overrides``: the ``[sim]`` keys, as :func:`make_sim_camera` takes them (``mode="rendered"``,
    ``seed``, ``noise``, …). Raises RuntimeError if a frame is not delivered (a drop rate > 0)."""
    clock = VirtualClock()
    state = {"T": poses[0]}
    cam = make_sim_camera(robot, lambda: (clock.now(), state["T"]), clock, setup=setup, fps=fps, **overrides)
    frames = []
    for k, T in enumerate(poses):
        clock.set(k / fps)
        state["T"] = T
        frame = cam.read(0.0)
        if frame is None:
            raise RuntimeError(f"the simulated camera delivered no frame {k}")
        frames.append(frame)
    return frames


# -- serving frames to another process (``jointfree sim serve``) -------------------------------
# Loopback TCP, one request → one reply, little-endian:
#   request: b"RD" + float64 timeout_s            reply: header + image bytes + measurement bytes
#   header: magic b"JFRM", int64 seq (−1: no frame), float64 timestamp_s, uint32 height, uint32 width,
#           uint32 measurement length (an ``np.savez`` archive, no pickles)
_REQ = struct.Struct("<2sd")
_HDR = struct.Struct("<4sqdIII")
_MAGIC = b"JFRM"


def _check_loopback(host: str) -> None:
    try:
        ok = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        ok = False
    if not ok:
        raise ConfigError(
            "frame server", "host", f"only a loopback address (127.0.0.1, ::1) is allowed, got {host!r}"
        )


def _pack_measurement(m: Measurement) -> bytes:
    buf = io.BytesIO()
    arrays: dict[str, np.ndarray] = {"timestamp_s": np.array(m.timestamp_s)}
    for name in ("cam_T_pattern", "edges", "edge_valid", "directions", "moments"):
        v = getattr(m, name)
        if v is not None:
            arrays[name] = np.asarray(v)
    if m.reprojection_error_px is not None:
        arrays["reprojection_error_px"] = np.array(m.reprojection_error_px)
    arrays["quality_keys"] = np.array(list(m.quality.keys()), dtype=str)
    arrays["quality_values"] = np.array(list(m.quality.values()), dtype=float)
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def _unpack_measurement(data: bytes) -> Measurement:
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        got = {k: z[k] for k in z.files}
    q = dict(zip((str(k) for k in got["quality_keys"]), (float(v) for v in got["quality_values"])))
    return Measurement(
        timestamp_s=float(got["timestamp_s"]),
        cam_T_pattern=got.get("cam_T_pattern"),
        edges=got.get("edges"),
        edge_valid=got.get("edge_valid"),
        directions=got.get("directions"),
        moments=got.get("moments"),
        quality=q,
        reprojection_error_px=float(got["reprojection_error_px"]) if "reprojection_error_px" in got else None,
    )


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    chunks = []
    while n > 0:
        b = sock.recv(min(n, 1 << 20))
        if not b:
            raise ConnectionError("peer closed the connection")
        chunks.append(b)
        n -= len(b)
    return b"".join(chunks)


class FrameServer:
    """Serves ``camera``'s frames over loopback TCP to controllers in other processes (one thread per
    client). ``port=0`` picks a free port: read it from :attr:`address`."""

    def __init__(self, camera: Any, host: str = "127.0.0.1", port: int = 0) -> None:
        _check_loopback(host)
        self.camera = camera
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._sock.bind((host, port))
        except OSError as exc:
            self._sock.close()
            raise ConfigError("frame server", "port", f"cannot listen on {host}:{port}: {exc}") from None
        self._sock.listen(4)
        self.address: tuple[str, int] = self._sock.getsockname()[:2]
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._accept = threading.Thread(target=self._accept_loop, name="frame-server", daemon=True)
        self._accept.start()

    def _accept_loop(self) -> None:
        self._sock.settimeout(0.2)
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            t = threading.Thread(target=self._serve, args=(conn,), daemon=True)
            self._threads.append(t)
            t.start()

    def _serve(self, conn: socket.socket) -> None:
        with conn:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            while not self._stop.is_set():
                try:
                    kind, timeout_s = _REQ.unpack(_recv_exact(conn, _REQ.size))
                except (ConnectionError, OSError, struct.error):
                    return
                if kind != b"RD":
                    return  # not our protocol: drop the client
                frame = self.camera.read(max(0.0, min(float(timeout_s), 60.0)))
                try:
                    conn.sendall(_encode_frame(frame))
                except OSError:
                    return

    def close(self) -> None:
        self._stop.set()
        self._sock.close()
        self._accept.join(timeout=2.0)
        for t in self._threads:
            t.join(timeout=2.0)


def _encode_frame(frame: Frame | None) -> bytes:
    if frame is None:
        return _HDR.pack(_MAGIC, -1, 0.0, 0, 0, 0)
    img = b"" if frame.image is None else np.ascontiguousarray(frame.image, dtype=np.uint8).tobytes()
    h, w = (0, 0) if frame.image is None else frame.image.shape[:2]
    meas = b"" if frame.measurement is None else _pack_measurement(frame.measurement)
    return _HDR.pack(_MAGIC, frame.seq, frame.timestamp_s, h, w, len(meas)) + img + meas


class RemoteCamera:
    """The Camera protocol over a :class:`FrameServer` (loopback only): what a controller process uses
    to read the simulator's camera. Raises :class:`CameraError` when the server is gone."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, connect_timeout_s: float = 5.0) -> None:
        _check_loopback(host)
        self._stats = CameraStats()
        try:
            self._sock = socket.create_connection((host, port), timeout=connect_timeout_s)
        except OSError as exc:
            raise CameraError(f"simulated camera at {host}:{port}: cannot connect ({exc})") from None
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._where = f"{host}:{port}"

    @property
    def stats(self) -> CameraStats:
        return self._stats

    def read(self, timeout_s: float) -> Frame | None:
        try:
            self._sock.settimeout(float(timeout_s) + 5.0)
            self._sock.sendall(_REQ.pack(b"RD", float(timeout_s)))
            magic, seq, stamp, h, w, mlen = _HDR.unpack(_recv_exact(self._sock, _HDR.size))
            if magic != _MAGIC:
                raise CameraError(f"simulated camera at {self._where}: not a frame server (bad magic)")
            image = None
            if h and w:
                image = np.frombuffer(_recv_exact(self._sock, h * w), dtype=np.uint8).reshape(h, w).copy()
            meas = _unpack_measurement(_recv_exact(self._sock, mlen)) if mlen else None
        except (OSError, ConnectionError, struct.error) as exc:
            raise CameraError(f"simulated camera at {self._where}: {exc}") from None
        if seq < 0:
            self._stats.timeouts += 1
            return None
        self._stats.record(int(seq))
        return Frame(seq=int(seq), timestamp_s=float(stamp), image=image, measurement=meas)

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._sock.close()
