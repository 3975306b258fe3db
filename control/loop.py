"""The closed loop: camera frame → vision → law → supervisor → actuator bank, one code path for simulation
and hardware.

One cycle per camera frame:

1. read a frame, waiting at most until the frame timeout (on hardware the read blocks; in simulation the
   loop advances the world to that deadline instead — identical timing on the virtual clock);
2. drive health (fault, EMCY, heartbeat age) → vision (the frame's measurement, or the image pipeline) →
   NaN / tracking checks → the measured pose of the platform (pattern pose, or a fit of the model's leg
   lines to the measured ones) and the joint coordinates it implies through the IKM — the only joint
   "reading" of this design: **no encoder is read anywhere**;
3. the law's command, made safe by the supervisor (joint limits ahead, conditioning, velocity and
   acceleration limits) and sent to the bank;
4. one line in the session's ``cycles.jsonl`` and the CAN frames of the cycle in ``can.log``;
5. simulation only: the world (plant, simulated drives, CAN bus) runs one frame period, lock-step on the
   virtual clock.

The first problem latches a stop: halt (velocity 0) or quick stop on every drive, and from then on only
zero commands. In simulation the world keeps running for a short tail after the stop so that the log
shows the robot at rest.
"""

from __future__ import annotations

import contextlib
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import can
import numpy as np
from scipy.optimize import least_squares

from jointfree.clock import Clock
from jointfree.control.kinematics.base import ParallelRobot, inverse_pose, rotation_angle, rotvec_from_pose
from jointfree.control.session import SessionWriter
from jointfree.control.supervisor import CommandCheck, StopDecision, Supervisor
from jointfree.errors import (
    BusError,
    BusTimeout,
    CameraError,
    DriveFault,
    JointfreeError,
    KinematicsError,
    TrackingLost,
)

EPS_T = 1e-9  # s: tolerance of virtual-clock comparisons

# The laws' stop words (jointfree.control.laws.base) → the supervisor's stop reasons.
LAW_REASONS = {
    "tracking_lost": "tracking-lost",
    "bad_measurement": "nan-features",
    "pose_estimate_failed": "tracking-lost",
    "controller_singularity": "singularity",
    "robot_singularity": "singularity",
    "kinematics": "workspace",
}


# --------------------------------------------------------------------------------------------------
# What the loop needs of its parts (the real classes satisfy these structurally)
# --------------------------------------------------------------------------------------------------
class LawLike(Protocol):
    def compute(self, measurement: Any) -> Any:
        """A :class:`jointfree.control.laws` LawOutput: ``qdot``, ``error``, ``error_norm``, ``gain``,
        condition numbers, ``stop_reason``."""
        ...


class WorldLike(Protocol):
    def step(self, dt_s: float) -> None:
        """Advance plant, simulated drives and bus by ``dt_s`` on the virtual clock."""
        ...


class CanTap(Protocol):
    """Where the loop gets the cycle's CAN frames for ``can.log``, stamped on the run clock."""

    def drain(self) -> list[can.Message]: ...


# --------------------------------------------------------------------------------------------------
# Pose from the measurement (the only route to joint coordinates: IKM of the measured pose)
# --------------------------------------------------------------------------------------------------
def pose_from_leg_lines(
    robot: ParallelRobot,
    base_u: np.ndarray,
    base_h: np.ndarray | None,
    valid: np.ndarray,
    T_guess: np.ndarray,
) -> np.ndarray | None:
    """Platform pose (4, 4) whose model leg lines best match measured ones (base frame), or None.

    Residuals per valid leg: u_model × u_meas (sign-free direction mismatch) and, when moments are
    measured, the moment mismatch with the sign of u aligned. Solved by least squares over a twist of
    the robot's ``twist_axes`` from ``T_guess`` (the previous estimate), so it costs a few IKM-sized
    evaluations per frame.
    """
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        return None

    def residual(x: np.ndarray) -> np.ndarray:
        T = robot.move(T_guess, x)
        u_m, h_m = robot.leg_lines(T)
        u_m, h_m = u_m[idx], h_m[idx]
        res = [np.cross(u_m, base_u[idx]).ravel()]
        if base_h is not None:
            sign = np.sign(np.sum(u_m * base_u[idx], axis=1))[:, None]
            res.append((h_m - sign * base_h[idx]).ravel())
        return np.concatenate(res)

    try:
        sol = least_squares(residual, np.zeros(robot.dof), method="lm", xtol=1e-12, ftol=1e-12, max_nfev=200)
    except (ValueError, KinematicsError, np.linalg.LinAlgError):
        return None
    if not np.all(np.isfinite(sol.x)):
        return None
    return robot.move(T_guess, sol.x)


@dataclass
class PoseEstimator:
    """Measured platform pose in the base frame from a measurement.

    Pattern pose (eye-to-hand: base_T_cam · cam_T_pattern · platform_T_pattern⁻¹; eye-in-hand: the
    pattern is on the base) when the measurement has one; otherwise a fit of the leg lines (directions,
    and moments when measured or recoverable from the edges and the leg radius).
    """

    robot: ParallelRobot
    base_T_cam: np.ndarray
    platform_T_pattern: np.ndarray
    eye_in_hand: bool = False
    base_T_pattern: np.ndarray | None = None
    last_T: np.ndarray | None = None

    def __call__(self, meas: Any) -> np.ndarray | None:
        T = self._estimate(meas)
        if T is not None:
            self.last_T = T
        return T

    def _estimate(self, meas: Any) -> np.ndarray | None:
        cam_T_pattern = getattr(meas, "cam_T_pattern", None)
        if cam_T_pattern is not None:
            if self.eye_in_hand:
                # Camera on the platform (platform_T_cam = base_T_cam here), pattern fixed on the base.
                base_T_pattern = self.base_T_pattern if self.base_T_pattern is not None else np.eye(4)
                return base_T_pattern @ inverse_pose(cam_T_pattern) @ inverse_pose(self.base_T_cam)
            return self.base_T_cam @ cam_T_pattern @ inverse_pose(self.platform_T_pattern)
        if self.eye_in_hand:
            return None
        guess = self.last_T if self.last_T is not None else self.robot.home_T
        u_cam = getattr(meas, "directions", None)
        h_cam = getattr(meas, "moments", None)
        edges = getattr(meas, "edges", None)
        n = self.robot.n_legs
        valid = np.ones(n, dtype=bool)
        ev = getattr(meas, "edge_valid", None)
        if ev is not None:
            valid &= np.all(np.asarray(ev, dtype=bool), axis=-1)
        if u_cam is None and edges is not None:
            from jointfree.vision.lines import lines_from_edges

            u_cam, h_cam = lines_from_edges(np.asarray(edges), self.robot.leg_radius_m)
        if u_cam is None:
            return None
        u_cam = np.asarray(u_cam, dtype=float)
        valid &= np.all(np.isfinite(u_cam), axis=1)
        R, t = self.base_T_cam[:3, :3], self.base_T_cam[:3, 3]
        base_u = u_cam @ R.T
        base_h = None
        if h_cam is not None:
            h_cam = np.asarray(h_cam, dtype=float)
            valid &= np.all(np.isfinite(h_cam), axis=1)
            base_h = h_cam @ R.T + np.cross(t, base_u)
        return pose_from_leg_lines(
            self.robot, np.nan_to_num(base_u), None if base_h is None else np.nan_to_num(base_h), valid, guess
        )


def pose_errors(T: np.ndarray, target_T: np.ndarray) -> tuple[float, float]:
    """Position (m) and orientation (rad) distances between two poses."""
    pos = float(np.linalg.norm(T[:3, 3] - target_T[:3, 3]))
    rot = rotation_angle(target_T[:3, :3].T @ T[:3, :3])
    return pos, rot


def six_components(T: np.ndarray) -> list[float]:
    """[x, y, z, rx, ry, rz] of a pose (the diagnosis CSV's columns)."""
    return [*T[:3, 3].tolist(), *rotvec_from_pose(T).tolist()]


# --------------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------------
@dataclass
class LoopOptions:
    """Timing and end conditions of a run.

    Attributes:
        period_s: the camera (= control) period, s.
        duration_s: the run ends (reason ``duration``) after this long, s.
        converge_position_m / converge_orientation_rad: the measured pose is "at the target" inside both.
        converge_hold_s: it must stay there this long before the loop halts with ``converged``
            (None: never stop on convergence; run the whole duration).
        tail_s: simulation only — the world keeps running this long after a stop (log shows the rest).
        disable_at_end: power the drives off after the final halt.
        keep_alive_s: longest wait for a frame between two calls of ``keep_alive`` (master heartbeat).
        camera_on_run_clock: frame timestamps are on the run's clock (in-process simulator, OpenCV
            cameras); False for a camera in another process (its frames are timed on arrival).
    """

    period_s: float
    duration_s: float
    converge_position_m: float = 2e-3
    converge_orientation_rad: float = 0.01
    converge_hold_s: float | None = 0.5
    tail_s: float = 0.2
    disable_at_end: bool = True
    keep_alive_s: float = 0.05
    camera_on_run_clock: bool = True


@dataclass
class RunResult:
    """What a run did. Times are on the run clock (virtual in simulation), s."""

    cycles: int = 0
    stop: StopDecision | None = None
    converged: bool = False
    time_to_converge_s: float | None = None
    final_position_error_m: float | None = None
    final_orientation_error_rad: float | None = None
    final_true_position_error_m: float | None = None
    final_true_orientation_error_rad: float | None = None
    max_condition_number: float | None = None
    min_scale: float = 1.0
    missed_cycles: int = 0
    frames_dropped: int = 0
    stop_command_time_s: float | None = None
    stop_error: str | None = None
    events: list[str] = field(default_factory=list)
    start_time_s: float = 0.0
    end_time_s: float = 0.0


class _Convergence:
    """Incremental convergence tracking (no per-cycle history: soak runs must not grow)."""

    def __init__(self) -> None:
        self.inside_since: float | None = None

    def update(self, t: float, inside: bool) -> None:
        if inside:
            if self.inside_since is None:
                self.inside_since = t
        else:
            self.inside_since = None

    def held(self, t: float) -> float:
        return 0.0 if self.inside_since is None else t - self.inside_since


class ServoLoop:
    """One run of the closed loop. Build a new one after a stop (the supervisor's stop is latched).

    Args:
        robot: the nominal model (IKM of the measured pose, joint limits).
        clock: the run clock (VirtualClock with a world, WallClock on hardware).
        camera: a :class:`jointfree.drivers.camera.Camera`.
        measure: frame → Measurement (the frame's own measurement for the geometric camera, the image
            pipeline otherwise); may raise TrackingLost.
        law: a control law with ``compute(measurement) -> LawOutput``.
        bank: an :class:`jointfree.drivers.bank.ActuatorBank` (already enabled by the caller).
        supervisor: the safety supervisor (its limits).
        pose_of: measurement → base_T_platform (4, 4) or None.
        target_T: the target pose, base frame (for the errors in the log).
        options: timing and end conditions.
        world: simulation only — advanced one period per cycle, lock-step.
        truth: simulation only — the plant's true base_T_platform (for the log, never for control).
        session: where cycles and CAN frames are written (None: nothing recorded).
        can_tap: the cycle's CAN frames for ``can.log`` and for finding the first stop command on the bus.
        stop_frame: predicate on a CAN frame: is it a stop command (zero velocity / quick stop)?
        on_cycle: called after each cycle with its record (live progress line).
        before_cycle: called with the time at the start of each cycle; returns event strings.
        keep_alive: called every tail period after a stop (the bank's master heartbeat: the drives
            must not see their master vanish just because the loop stopped).
    """

    def __init__(
        self,
        *,
        robot: ParallelRobot,
        clock: Clock,
        camera: Any,
        measure: Callable[[Any], Any],
        law: LawLike,
        bank: Any,
        supervisor: Supervisor,
        pose_of: Callable[[Any], np.ndarray | None],
        target_T: np.ndarray,
        options: LoopOptions,
        world: WorldLike | None = None,
        truth: Callable[[], np.ndarray] | None = None,
        session: SessionWriter | None = None,
        can_tap: CanTap | None = None,
        stop_frame: Callable[[can.Message], bool] | None = None,
        on_cycle: Callable[[dict[str, Any]], None] | None = None,
        before_cycle: Callable[[float], list[str]] | None = None,
        keep_alive: Callable[[], None] | None = None,
    ) -> None:
        self.robot = robot
        self.clock = clock
        self.camera = camera
        self.measure = measure
        self.law = law
        self.bank = bank
        self.sup = supervisor
        self.pose_of = pose_of
        self.target_T = np.asarray(target_T, dtype=float)
        self.opt = options
        self.world = world
        self.truth = truth
        self.session = session
        self.can_tap = can_tap
        self.stop_frame = stop_frame
        self.on_cycle = on_cycle
        self.before_cycle = before_cycle
        self.keep_alive = keep_alive
        self.result = RunResult()
        self._conv = _Convergence()
        self._last_seq: int | None = None
        self._stop_sent_t: float | None = None
        self._pending_events: list[str] = []

    # -- helpers ------------------------------------------------------------------------------------
    def _advance(self, dt_s: float) -> None:
        """Simulation: let the world run ``dt_s``. With a keep-alive, in slices of at most
        ``keep_alive_s`` with the master heartbeat in between — as on hardware, where the loop waits
        for its next frame in such slices (a slow camera must not starve the drives' heartbeat)."""
        if self.world is None or dt_s <= EPS_T:
            return
        if self.keep_alive is None:
            self.world.step(dt_s)
            return
        t_end = self.clock.now() + dt_s
        while True:
            remaining = t_end - self.clock.now()
            if remaining <= EPS_T:
                return
            step = min(remaining, self.opt.keep_alive_s)
            target = self.clock.now() + step
            self.world.step(step)
            if self.clock.now() >= t_end - EPS_T or self.clock.now() < target - EPS_T:
                return  # done, or the world stopped early at the camera's next frame (it snaps to frames)
            with contextlib.suppress(JointfreeError):
                self.keep_alive()

    def _drain_can(self) -> None:
        if self.can_tap is None:
            return
        for msg in self.can_tap.drain():  # stamped on the run clock by the tap
            if self.session is not None:
                self.session.log_can(msg)
            if (
                self.result.stop_command_time_s is None
                and self.sup.stop is not None
                and self.stop_frame is not None
                and msg.timestamp >= self.sup.stop.t_s - EPS_T
                and self.stop_frame(msg)
            ):
                self.result.stop_command_time_s = float(msg.timestamp)
        if self.session is not None:
            self.session.flush_can()

    def _events(self) -> list[str]:
        ev, self._pending_events = self._pending_events, []
        return ev

    def _send_stop(self, stop: StopDecision) -> None:
        """Halt or quick-stop every drive, once; errors are recorded (a bus-off may refuse it)."""
        if self._stop_sent_t is not None:
            return
        self._stop_sent_t = self.clock.now()
        try:
            if stop.kind == "quick_stop":
                self.bank.quick_stop()
            else:
                self.bank.halt()
        except JointfreeError as exc:
            self.result.stop_error = f"{type(exc).__name__}: {exc}"
            # A quick stop that failed is retried as a halt: anything that reaches a drive helps.
            if stop.kind == "quick_stop":
                with contextlib.suppress(JointfreeError):
                    self.bank.halt()
        self._drain_can()
        if self.result.stop_command_time_s is None and self.stop_frame is None:
            # No bus to observe (e.g. a Modbus bank): the command's own time is the best we know.
            self.result.stop_command_time_s = self._stop_sent_t

    def _health(self) -> Any:
        try:
            return self.bank.health()
        except JointfreeError as exc:
            self.sup.trip("bus-off", f"cannot read drive health: {exc}", self.clock.now(), "quick_stop")
            return None

    # -- the run ----------------------------------------------------------------------------------
    def _internal_error(self, exc: Exception) -> None:
        """Any other exception out of a cycle (a bug in the vision, the law, the loop; an error nobody
        turned into a stop reason): the supervisor trips with reason ``internal-error`` and a message
        naming the exception and where it was raised, and the run ends like any other stop — drives
        halted (zero velocity), the CAN traffic logged, the traceback kept in the run's events. The
        drives are never left on their last command until their heartbeat times out, and the CLI
        reports the reason in one line (never a traceback)."""
        tb = traceback.extract_tb(exc.__traceback__)
        where = f" (at {tb[-1].filename.rsplit('/', 1)[-1]}:{tb[-1].lineno} in {tb[-1].name})" if tb else ""
        message = f"{type(exc).__name__}: {exc}{where}"
        self.sup.trip("internal-error", message, self.clock.now())
        self.result.events.append(
            "internal error: "
            + "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)).strip()
        )

    def run(self) -> RunResult:
        """Run until converged (if asked), a stop, or the duration. Always ends with the drives halted:
        an unexpected exception in a cycle is a stop too (``internal-error``, :meth:`_internal_error`);
        only KeyboardInterrupt is re-raised (after the stop)."""
        res = self.result
        t0 = self.clock.now()
        res.start_time_s = t0
        t_end = t0 + self.opt.duration_s
        self.sup.start(t0)
        failed = False
        try:
            while self.sup.stop is None:
                self._cycle(t_end)
        except KeyboardInterrupt:
            self._send_stop(self.sup.trip("user", "interrupted", self.clock.now()))
            raise
        except Exception as exc:
            failed = True
            self._internal_error(exc)
        finally:
            stop = self.sup.stop
            if stop is not None:
                self._send_stop(stop)
        assert self.sup.stop is not None
        res.stop = self.sup.stop
        if self._conv.inside_since is not None:
            # Converged: inside the tolerance from that time to the end (a fault stop later does not
            # undo it, but the summary's stop_reason says what ended the run).
            hold = self.opt.converge_hold_s or 0.0
            res.converged = (
                res.stop.reason == "converged" or self._conv.held(self.clock.now()) >= hold - EPS_T
            )
            if res.converged:
                res.time_to_converge_s = self._conv.inside_since - t0
        try:
            self._tail()
        except Exception as exc:
            if not failed:
                raise
            # The part that failed (e.g. the world) may fail again after the stop: the stop was sent.
            res.events.append(f"tail after the internal error not run: {type(exc).__name__}: {exc}")
        if self.opt.disable_at_end and self.sup.stop.kind != "quick_stop":
            try:
                self.bank.disable()
            except JointfreeError as exc:
                res.events.append(f"disable failed: {exc}")
        self._drain_can()
        res.end_time_s = self.clock.now()
        res.min_scale = self.sup.max_scale_cut
        return res

    def _tail(self) -> None:
        """Simulation: keep the world running after the stop, sending only zeros, and log it."""
        if self.world is None or self.opt.tail_s <= 0:
            return
        t_stop = self.clock.now()
        while self.clock.now() < t_stop + self.opt.tail_s - EPS_T:
            self._advance(self.opt.period_s)
            if self.keep_alive is not None:
                with contextlib.suppress(JointfreeError):
                    self.keep_alive()
            if self.sup.stop is not None and self.sup.stop.kind == "halt":
                with contextlib.suppress(JointfreeError):
                    self.bank.halt()  # zero velocity, again: nothing else after a stop
            self._drain_can()
            self._record(None, None, None, None, None, np.zeros(self.robot.n_legs), 0.0, None)

    def _cycle(self, t_end: float) -> None:
        clock, sup, opt = self.clock, self.sup, self.opt
        now = clock.now()
        if self.before_cycle is not None:
            self._pending_events.extend(self.before_cycle(now))
        if now >= t_end - EPS_T:
            sup.trip("duration", f"ran the requested {opt.duration_s:g} s", now)
            return
        # 1. Frame, waiting at most until the frame deadline.
        deadline = (sup.last_frame_t if sup.last_frame_t is not None else now) + sup.limits.frame_timeout_s
        wait = max(0.0, deadline - now)
        if self.keep_alive is not None:
            # Wait in slices so that the drives keep hearing the master's heartbeat meanwhile.
            wait = min(wait, opt.keep_alive_s)
        try:
            frame = self.camera.read(wait)
        except CameraError as exc:
            sup.trip("camera-stall", f"camera error: {exc}", clock.now())
            return
        if frame is None:
            # Simulation: time passes as the read would have waited (the world wakes up at the
            # camera's next frame if that comes first). Hardware: the read did wait.
            self._advance(now + wait - clock.now())
            if self.keep_alive is not None:
                with contextlib.suppress(JointfreeError):
                    self.keep_alive()
            sup.check_frame(None, clock.now())
            self._drain_can()
            return
        # The frame's time on the run clock: its capture stamp when the camera shares the run's clock,
        # else (a camera in another process) the time it was received.
        frame_t = float(frame.timestamp_s) if opt.camera_on_run_clock else now
        if self._last_seq is not None and frame.seq > self._last_seq + 1:
            self.result.frames_dropped += frame.seq - self._last_seq - 1
            self.result.missed_cycles += frame.seq - self._last_seq - 1
        self._last_seq = frame.seq
        sup.check_frame(frame_t, now)
        # 2. Drives, vision, pose.
        health = self._health()
        if sup.stop is None:
            sup.check_health(health, now)
        meas = None
        sup.skip = False
        if sup.stop is None:
            try:
                meas = self.measure(frame)
            except TrackingLost as exc:
                sup.tracking_lost(str(exc), now)
            except (ValueError, FloatingPointError) as exc:
                sup.trip("nan-features", f"vision failed on the frame: {exc}", now)
            else:
                sup.check_measurement(meas, now)
        # 3. Law (it never raises on a runtime condition; a stop comes back as a reason).
        out = None
        if sup.stop is None and not sup.skip:
            try:
                out = self.law.compute(meas)
            except TrackingLost as exc:
                sup.tracking_lost(str(exc), now)
            except KinematicsError as exc:
                sup.trip("singularity", f"the law cannot compute a command: {exc}", now)
            reason = getattr(out, "stop_reason", None)
            if reason and LAW_REASONS.get(str(reason)) == "tracking-lost":
                # the law lost what it needs in this frame: bridged like a lost feature, then a stop
                sup.tracking_lost(getattr(out, "stop_message", "") or f"law: {reason}", now)
                out = None
        if sup.skip:
            self._pending_events.extend(sup.warnings[-1:])
            if self.keep_alive is not None:  # nothing is sent this cycle: the heartbeat still is
                with contextlib.suppress(JointfreeError):
                    self.keep_alive()
        # 4. The measured pose (the law's own estimate when it has one) and the joints it implies.
        T_meas = q_est = None
        if sup.stop is None and not sup.skip:
            T_meas = getattr(out, "base_T_platform", None)
            if T_meas is None or not np.all(np.isfinite(T_meas)):
                T_meas = self.pose_of(meas)
            if T_meas is not None:
                try:
                    q_est = self.robot.ikm(T_meas)
                except KinematicsError as exc:
                    sup.trip("workspace", f"measured pose has no IKM solution: {exc}", now)
            if sup.stop is None:
                comps = self.robot.components(T_meas) if T_meas is not None else None
                sup.check_pose(comps, q_est, now)
        # 5. Supervisor → bank.
        qdot_law: np.ndarray | None = None
        check: CommandCheck | None = None
        cond = _law_cond(out) if out is not None else None
        if out is not None and sup.stop is None:
            reason = getattr(out, "stop_reason", None)
            if reason:
                message = getattr(out, "stop_message", "") or f"law: {reason}"
                sup.trip(LAW_REASONS.get(str(reason), "law-stop"), message, now)
            else:
                qdot_law = np.asarray(out.qdot, dtype=float)
                decision = sup.filter_command(qdot_law, q_est=q_est, cond=cond, dt_s=opt.period_s, now_s=now)
                if isinstance(decision, CommandCheck):
                    check = decision
                    self._pending_events.extend(decision.events)
                    slow = getattr(out, "slowdown", 1.0)
                    if slow < 1.0:
                        self._pending_events.append(f"slowed to {slow:.2f} by the law's conditioning monitor")
        if check is not None and sup.stop is None:
            try:
                self.bank.set_velocities(check.qdot)
            except (BusError, BusTimeout) as exc:
                sup.trip("bus-off", f"cannot send the command: {exc}", clock.now(), "quick_stop")
            except DriveFault as exc:
                sup.trip("drive-fault", f"drive refused the command: {exc}", clock.now(), "quick_stop")
        if sup.stop is not None:
            self._send_stop(sup.stop)
            check = None
        self._drain_can()
        # 6. Convergence and the log.
        pos_err = rot_err = None
        if T_meas is not None:
            pos_err, rot_err = pose_errors(T_meas, self.target_T)
            self._conv.update(
                now, pos_err <= opt.converge_position_m and rot_err <= opt.converge_orientation_rad
            )
        if cond is not None:
            self.result.max_condition_number = max(self.result.max_condition_number or 0.0, cond)
        # A bridged frame sends nothing: the drives hold the last command (None in the log, so the
        # diagnosis CSV's zero-order hold is exactly what the drives did).
        sent = (
            check.qdot
            if check is not None
            else (None if sup.skip and sup.stop is None else np.zeros(self.robot.n_legs))
        )
        self._record(
            frame,
            meas,
            T_meas,
            q_est,
            out,
            sent,
            check.scale if check else 0.0,
            qdot_law,
            health,
            pos_err,
            rot_err,
        )
        self.result.cycles += 1
        if (
            sup.stop is None
            and opt.converge_hold_s is not None
            and self._conv.held(now) >= opt.converge_hold_s - EPS_T
        ):
            self._send_stop(sup.trip("converged", f"at the target for {opt.converge_hold_s:g} s", now))
        if sup.stop is None:
            # 7. Simulation: the world runs one period under the command just sent.
            self._advance(opt.period_s)

    # -- logging ------------------------------------------------------------------------------------
    def _record(
        self,
        frame: Any,
        meas: Any,
        T_meas: np.ndarray | None,
        q_est: np.ndarray | None,
        out: Any,
        sent: np.ndarray | None,
        scale: float,
        qdot_law: np.ndarray | None,
        health: Any = None,
        pos_err: float | None = None,
        rot_err: float | None = None,
    ) -> None:
        now = self.clock.now()
        res = self.result
        true_T = self.truth() if self.truth is not None else None
        if true_T is not None:
            res.final_true_position_error_m, res.final_true_orientation_error_rad = pose_errors(
                true_T, self.target_T
            )
        if pos_err is not None:
            res.final_position_error_m, res.final_orientation_error_rad = pos_err, rot_err
        stop = self.sup.stop
        events = self._events()
        res.events.extend(e for e in events if not e.startswith(("slowed", "velocity limit", "acceleration")))
        if self.session is None and self.on_cycle is None:
            return
        rec: dict[str, Any] = {
            "cycle": res.cycles,
            "t": now,
            "frame_seq": getattr(frame, "seq", None),
            "frame_t": (
                getattr(frame, "timestamp_s", None)
                if self.opt.camera_on_run_clock
                else (now if frame is not None else None)
            ),
            "pose": six_components(T_meas) if T_meas is not None else None,
            "q_est": q_est,
            "error": getattr(out, "error", None),
            "error_norm": getattr(out, "error_norm", None),
            "position_error_m": pos_err,
            "orientation_error_rad": rot_err,
            "qdot_law": qdot_law,
            "qdot_cmd": sent,
            "gain": getattr(out, "gain", None),
            "scale": scale,
            "cond_law": _law_cond(out) if out is not None else None,
            "cond_dinv": _first_attr(out, ("cond_dinv", "dinv_cond", "cond_D")) if out is not None else None,
            "health": _health_summary(health),
            "state": "stopped" if stop is not None else "running",
            "stop_reason": stop.reason if stop is not None else None,
            "events": events,
            "lost_legs": _lost(meas),
            "true_pose": six_components(true_T) if true_T is not None else None,
        }
        if true_T is not None:
            rec["true_position_error_m"] = res.final_true_position_error_m
            rec["true_orientation_error_rad"] = res.final_true_orientation_error_rad
        if self.session is not None:
            self.session.write_cycle(rec)
        if self.on_cycle is not None:
            self.on_cycle(rec)


def _first_attr(obj: Any, names: tuple[str, ...]) -> float | None:
    for n in names:
        v = getattr(obj, n, None)
        if v is not None:
            try:
                return float(v)
            except (TypeError, ValueError):
                return None
    return None


def _law_cond(out: Any) -> float | None:
    """The law's interaction-matrix condition number (LawOutput field names vary by law)."""
    return _first_attr(out, ("cond_law", "cond_interaction", "cond_N", "cond_L", "cond"))


def _lost(meas: Any) -> list[int] | None:
    ev = getattr(meas, "edge_valid", None)
    if ev is None:
        return None
    ev = np.asarray(ev, dtype=bool)
    return [int(i) + 1 for i in np.flatnonzero(~np.all(ev, axis=-1))]


def _health_summary(health: Any) -> dict[str, Any] | None:
    """Compact per-cycle drive health: states, faults, heartbeat ages (full detail would bloat the log)."""
    if health is None:
        return None
    axes = getattr(health, "axes", ())
    return {
        "state": [getattr(a, "state", "?") for a in axes],
        "fault": [bool(getattr(a, "fault", False)) for a in axes],
        "hb_age_s": [getattr(a, "heartbeat_age_s", None) for a in axes],
        "emcy": [None if a.last_emcy is None else a.last_emcy.code for a in axes],
    }
