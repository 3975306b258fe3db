"""The safety supervisor: it sits beside the loop and can only stop it (or slow and scale its command).

Every cycle the loop asks it, in this order, about the frame (timeout), the drives' health (fault, EMCY,
heartbeat age, bus errors), the measurement (NaN/inf, tracking lost), the measured pose (workspace box,
joint limits estimated from the pose through the IKM — there is no encoder) and finally the command
(NaN, conditioning, velocity and acceleration limits, then a leg heading into its limit). The first
problem latches a :class:`StopDecision`; from then on the only thing the loop may send is a zero
(``halt``) or a quick stop, forever — a stopped loop is restarted only by building a new one.

Two things are bridged rather than stopped at once, each for at most its timeout: a late frame
(``frame_timeout_s``) and a frame whose features are lost (``tracking_timeout_s``, default the frame
timeout: one bad frame is bridged, two are not); meanwhile nothing new is sent. NaN/inf features stop
at once. The laws have their own conditioning monitor (slow down from cond 200, stop at 2000); the
supervisor's ``cond_slow``/``cond_stop`` (1e4/1e5 by default) is a backstop behind it.

Reasons are short machine-readable words (they are the ``stop_reason`` of the summary and the CLI):
``camera-stall``, ``tracking-lost``, ``nan-features``, ``nan-command``, ``drive-fault``, ``emcy``,
``heartbeat-loss``, ``bus-off``, ``joint-limit``, ``workspace``, ``singularity``, ``law-stop``,
``internal-error`` (an unexpected exception in a cycle: halted, its type, text and place recorded),
``converged`` (not a fault: the law reached its target and the loop halts), ``duration`` (not a fault).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from jointfree.config import Section

StopKind = Literal["halt", "quick_stop"]

# Reasons that are not safety problems: the run ended as asked.
BENIGN_REASONS = frozenset({"converged", "duration", "user"})
# Drive-side problems stop every drive with a quick stop (CiA 402 quick-stop ramp); the others halt
# (velocity 0, drives stay enabled, so the operator can resume after reading the reason).
QUICK_STOP_REASONS = frozenset({"drive-fault", "emcy", "heartbeat-loss", "bus-off"})


@dataclass(frozen=True)
class StopDecision:
    """Why and how the loop stopped. ``t_s`` is the run-clock time of the decision."""

    reason: str
    message: str
    t_s: float
    kind: StopKind = "halt"

    @property
    def is_fault(self) -> bool:
        return self.reason not in BENIGN_REASONS


@dataclass
class SupervisorLimits:
    """What the supervisor enforces. Arrays are per joint, (n,), SI (m, m/s… or rad, rad/s…).

    Attributes:
        frame_timeout_s: longest time without a new frame before ``camera-stall``.
        max_joint_velocity: |q̇_i| limit; a larger command is scaled as a whole (direction kept).
        max_joint_accel: |Δq̇_i|/dt limit (None: none); the change is scaled as a whole.
        joint_lower/joint_upper: the joint limits (from the robot model).
        joint_margin: a leg within this of a limit and commanded further toward it is refused.
        lookahead_s: the joint check looks this far ahead along the command (latency of the camera).
        workspace_lower/workspace_upper: box on the pose components (dof,), or None.
        cond_slow: above this condition number the command is slowed (linearly to 0 at ``cond_stop``).
        cond_stop: at or above it: ``singularity`` stop.
        heartbeat_timeout_s: a drive silent for longer is ``heartbeat-loss``.
        max_lost_legs: legs (any edge lost) the law may run without; one more is ``tracking-lost``.
        needs_pattern: the law uses the pattern pose (pose servoing): losing it is ``tracking-lost``.
        tracking_timeout_s: how long lost features are bridged (no new command) before
            ``tracking-lost``; 0 = at once. :func:`limits_from_section` defaults it to the frame timeout.
    """

    frame_timeout_s: float
    max_joint_velocity: np.ndarray
    joint_lower: np.ndarray
    joint_upper: np.ndarray
    joint_margin: np.ndarray
    max_joint_accel: np.ndarray | None = None
    lookahead_s: float = 0.0
    workspace_lower: np.ndarray | None = None
    workspace_upper: np.ndarray | None = None
    cond_slow: float = 1e4
    cond_stop: float = 1e5
    heartbeat_timeout_s: float = 0.5
    max_lost_legs: int = 0
    needs_pattern: bool = False
    tracking_timeout_s: float = 0.0

    def __post_init__(self) -> None:
        if not (0 < self.cond_slow < self.cond_stop):
            raise ValueError(
                f"cond_slow ({self.cond_slow}) must be positive and below cond_stop ({self.cond_stop})"
            )


def limits_from_section(
    sec: Section,
    *,
    n: int,
    joint_limits: np.ndarray,
    frame_period_s: float,
    dof: int,
    needs_pattern: bool,
    default_max_lost_legs: int,
) -> SupervisorLimits:
    """Read a ``[limits]`` table (setup files, robot ``[control]``) into :class:`SupervisorLimits`.

    Keys (all optional): ``max_joint_velocity`` (number or n numbers), ``max_joint_accel``,
    ``joint_margin``, ``frame_timeout_s``, ``tracking_timeout_s``, ``lookahead_s``, ``workspace_lower``/``workspace_upper`` (dof
    numbers, pose components), ``cond_slow``, ``cond_stop``, ``heartbeat_timeout_s``, ``max_lost_legs``.
    Unknown keys are rejected.
    """
    stroke = joint_limits[:, 1] - joint_limits[:, 0]

    def per_joint(name: str, default: np.ndarray | None) -> np.ndarray | None:
        if not sec.has(name):
            return default
        raw = sec.raw(name)
        if isinstance(raw, list):
            return sec.vector(name, n)
        return np.full(n, sec.number(name, positive=True))

    vmax = per_joint("max_joint_velocity", 0.5 * stroke)  # half the stroke per second by default
    amax = per_joint("max_joint_accel", None)
    margin = per_joint("joint_margin", 0.02 * stroke)
    frame_timeout = sec.number("frame_timeout_s", 2.0 * frame_period_s, positive=True)
    lookahead = sec.number("lookahead_s", 2.0 * frame_period_s, min_value=0.0)
    ws_lo = sec.vector("workspace_lower", dof) if sec.has("workspace_lower") else None
    ws_hi = sec.vector("workspace_upper", dof) if sec.has("workspace_upper") else None
    if (ws_lo is None) != (ws_hi is None):
        raise sec.error("workspace_lower", "workspace_lower and workspace_upper go together")
    if ws_lo is not None and ws_hi is not None and np.any(ws_lo >= ws_hi):
        raise sec.error("workspace_lower", "must be below workspace_upper in every component")
    cond_slow = sec.number("cond_slow", 1e4, positive=True)
    cond_stop = sec.number("cond_stop", 1e5, positive=True)
    if cond_stop <= cond_slow:
        raise sec.error("cond_stop", f"must be above cond_slow ({cond_slow}), got {cond_stop}")
    hb = sec.number("heartbeat_timeout_s", 0.5, positive=True)
    lost = sec.integer("max_lost_legs", default_max_lost_legs, min_value=0, max_value=n)
    tracking_timeout = sec.number("tracking_timeout_s", frame_timeout, min_value=0.0)
    sec.finish()
    assert vmax is not None and margin is not None
    return SupervisorLimits(
        frame_timeout_s=frame_timeout,
        max_joint_velocity=vmax,
        max_joint_accel=amax,
        joint_lower=joint_limits[:, 0].copy(),
        joint_upper=joint_limits[:, 1].copy(),
        joint_margin=margin,
        lookahead_s=lookahead,
        workspace_lower=ws_lo,
        workspace_upper=ws_hi,
        cond_slow=cond_slow,
        cond_stop=cond_stop,
        heartbeat_timeout_s=hb,
        max_lost_legs=lost,
        needs_pattern=needs_pattern,
        tracking_timeout_s=tracking_timeout,
    )


@dataclass
class CommandCheck:
    """What :meth:`Supervisor.filter_command` made of a law's command."""

    qdot: np.ndarray
    scale: float
    events: list[str] = field(default_factory=list)


def health_problems(
    health: Any, heartbeat_timeout_s: float, *, since_s: float = -np.inf, armed: bool = True
) -> list[tuple[str, str]]:
    """(reason, message) for every problem in a :class:`jointfree.drivers.bank.BankHealth` report.

    A drive in fault is ``drive-fault``; an EMCY with a non-zero code received after ``since_s`` (the
    loop's start) is ``emcy``; a heartbeat older than ``heartbeat_timeout_s`` — or none at all once
    ``armed`` (the loop has run longer than that timeout) — is ``heartbeat-loss``. A ``bus_error``
    attribute (banks that report one) is ``bus-off``.
    """
    problems: list[tuple[str, str]] = []
    if health is None:
        return problems
    bus_error = getattr(health, "bus_error", None)
    if bus_error:
        problems.append(("bus-off", f"CAN bus error: {bus_error}"))
    for a in getattr(health, "axes", ()) or ():
        name = getattr(a, "name", f"axis {getattr(a, 'axis', 0) + 1}")
        if getattr(a, "fault", False):
            code = getattr(a, "fault_code", 0)
            problems.append(("drive-fault", f"{name} is in fault (state {a.state}, code 0x{code:04X})"))
        emcy = getattr(a, "last_emcy", None)
        if emcy is not None and emcy.code != 0 and emcy.timestamp_s >= since_s:
            text = f" {emcy.text}" if emcy.text else ""
            problems.append(("emcy", f"{name} sent EMCY 0x{emcy.code:04X}{text}"))
        age = getattr(a, "heartbeat_age_s", None)
        if age is not None and age > heartbeat_timeout_s:
            problems.append(
                ("heartbeat-loss", f"{name}: no heartbeat for {age:.3f} s (> {heartbeat_timeout_s} s)")
            )
        elif age is None and armed:
            problems.append(("heartbeat-loss", f"{name}: no heartbeat received"))
    return problems


class Supervisor:
    """Checks every cycle; the first problem latches a stop. See the module docstring for the order."""

    def __init__(self, limits: SupervisorLimits) -> None:
        self.limits = limits
        self.stop: StopDecision | None = None
        self.last_frame_t: float | None = None
        self.start_t: float | None = None
        self.last_tracked_t: float | None = None
        self.skip = False
        self.prev_qdot: np.ndarray | None = None
        self.warnings: list[str] = []
        self.max_scale_cut = 1.0

    # -- latching ---------------------------------------------------------------------------------
    @property
    def stopped(self) -> bool:
        return self.stop is not None

    def trip(self, reason: str, message: str, t_s: float, kind: StopKind | None = None) -> StopDecision:
        """Latch a stop (the first one wins; later ones are ignored) and return the one in force."""
        if self.stop is None:
            k: StopKind = kind or ("quick_stop" if reason in QUICK_STOP_REASONS else "halt")
            self.stop = StopDecision(reason, message, t_s, k)
        return self.stop

    # -- checks -----------------------------------------------------------------------------------
    def start(self, t_s: float) -> None:
        """Arm the frame timeout at the loop's start."""
        self.last_frame_t = t_s
        self.start_t = t_s
        self.last_tracked_t = t_s

    def check_frame(self, frame_t_s: float | None, now_s: float) -> StopDecision | None:
        """A frame arrived at ``frame_t_s`` (None: the read timed out) — trip on a stall."""
        if frame_t_s is not None:
            self.last_frame_t = frame_t_s
            return None
        since = now_s - (self.last_frame_t if self.last_frame_t is not None else now_s)
        if since >= self.limits.frame_timeout_s - 1e-12:
            return self.trip("camera-stall", f"no camera frame for {since:.3f} s", now_s)
        return None

    def check_measurement(self, meas: Any, now_s: float) -> StopDecision | None:
        """NaN/inf features (a stop at once), a lost pattern, or more lost legs than the law can run
        without (:meth:`tracking_lost`). :attr:`skip` tells the loop to send nothing this cycle."""
        self.skip = False
        if meas is None:
            return self.tracking_lost("vision returned no measurement", now_s)
        if not meas.is_finite():
            return self.trip(
                "nan-features", "NaN or inf in the measured features (never sent to a drive)", now_s
            )
        if self.limits.needs_pattern and meas.cam_T_pattern is None:
            return self.tracking_lost("the pattern is lost (pose servoing needs it)", now_s)
        lost = lost_legs(meas)
        if lost and len(lost) > self.limits.max_lost_legs:
            legs = ", ".join(str(i + 1) for i in lost)
            return self.tracking_lost(
                f"lost leg(s) {legs}: more than the {self.limits.max_lost_legs} this law can run without",
                now_s,
            )
        self.last_tracked_t = now_s
        return None

    def tracking_lost(self, message: str, now_s: float) -> StopDecision | None:
        """Features lost in this frame. Like a late frame, it is tolerated for ``tracking_timeout_s``
        (the drives keep the last command, nothing new is sent: :attr:`skip`); then ``tracking-lost``.
        With the default timeout (the frame timeout) one bad frame is bridged, two are not."""
        last = self.last_tracked_t if self.last_tracked_t is not None else now_s
        if now_s - last >= self.limits.tracking_timeout_s - 1e-9 or self.limits.tracking_timeout_s <= 0:
            return self.trip("tracking-lost", message, now_s)
        self.skip = True
        self.warnings.append(f"{now_s:.3f} s: {message} (bridged)")
        del self.warnings[:-20]
        return None

    def check_health(self, health: Any, now_s: float) -> StopDecision | None:
        t0 = self.start_t if self.start_t is not None else -np.inf
        armed = self.start_t is not None and now_s - self.start_t > self.limits.heartbeat_timeout_s
        problems = health_problems(health, self.limits.heartbeat_timeout_s, since_s=t0, armed=armed)
        if problems:
            reason, message = problems[0]
            if len(problems) > 1:
                message += f" (+{len(problems) - 1} more: " + "; ".join(m for _, m in problems[1:]) + ")"
            return self.trip(reason, message, now_s)
        return None

    def check_pose(
        self, components: np.ndarray | None, q_est: np.ndarray | None, now_s: float
    ) -> StopDecision | None:
        """Workspace box on the measured pose; joints estimated from it must be inside their limits."""
        lim = self.limits
        if components is not None and lim.workspace_lower is not None and lim.workspace_upper is not None:
            out = np.flatnonzero((components < lim.workspace_lower) | (components > lim.workspace_upper))
            if out.size:
                return self.trip(
                    "workspace",
                    f"measured pose component(s) {', '.join(str(i) for i in out)} outside the workspace box",
                    now_s,
                )
        if q_est is not None:
            bad = np.flatnonzero((q_est < lim.joint_lower) | (q_est > lim.joint_upper))
            if bad.size:
                i = int(bad[0])
                return self.trip(
                    "joint-limit",
                    f"leg {i + 1} at {q_est[i]:.5f} (estimated from the measured pose) is outside "
                    f"[{lim.joint_lower[i]:.5f}, {lim.joint_upper[i]:.5f}]",
                    now_s,
                )
        return None

    def filter_command(
        self,
        qdot: np.ndarray,
        *,
        q_est: np.ndarray | None,
        cond: float | None,
        dt_s: float,
        now_s: float,
    ) -> CommandCheck | StopDecision:
        """Make a law's command safe, or stop. Order: NaN → singularity (stop, or slow) → velocity and
        acceleration scaling → joint limits ahead of the scaled command."""
        lim = self.limits
        qdot = np.asarray(qdot, dtype=float)
        if qdot.shape != lim.max_joint_velocity.shape or not np.all(np.isfinite(qdot)):
            return self.trip(
                "nan-command", f"the law produced a non-finite or mis-shaped command {qdot}", now_s
            )
        events: list[str] = []
        scale = 1.0
        if cond is not None:
            if not np.isfinite(cond) or cond >= lim.cond_stop:
                return self.trip(
                    "singularity",
                    f"condition number {cond:.3g} ≥ {lim.cond_stop:.3g}: near a controller singularity",
                    now_s,
                )
            if cond > lim.cond_slow:
                # Linear slow-down from cond_slow (full speed) to cond_stop (zero): the loop creeps
                # toward a singularity rather than rushing into it, and the stop above ends it.
                s = (lim.cond_stop - cond) / (lim.cond_stop - lim.cond_slow)
                scale *= s
                events.append(f"slowed to {s:.2f} (condition number {cond:.3g})")
        cmd = qdot * scale
        peak = float(np.max(np.abs(cmd) / lim.max_joint_velocity)) if cmd.size else 0.0
        if peak > 1.0:
            cmd = cmd / peak
            scale /= peak
            events.append(f"velocity limit: scaled by {1 / peak:.3f}")
        if lim.max_joint_accel is not None and self.prev_qdot is not None and dt_s > 0:
            dq = cmd - self.prev_qdot
            ratio = float(np.max(np.abs(dq) / (lim.max_joint_accel * dt_s)))
            if ratio > 1.0:
                cmd = self.prev_qdot + dq / ratio
                events.append(f"acceleration limit: change scaled by {1 / ratio:.3f}")
        if q_est is not None:
            # Joint limits last, on the command that would really be sent.
            ahead = q_est + cmd * max(lim.lookahead_s, dt_s)
            low = (ahead < lim.joint_lower + lim.joint_margin) & (cmd < 0)
            high = (ahead > lim.joint_upper - lim.joint_margin) & (cmd > 0)
            bad = np.flatnonzero(low | high)
            if bad.size:
                i = int(bad[0])
                side = "lower" if low[i] else "upper"
                bound = lim.joint_lower[i] if low[i] else lim.joint_upper[i]
                return self.trip(
                    "joint-limit",
                    f"leg {i + 1} commanded toward its {side} limit {bound:.5f} "
                    f"(estimated at {q_est[i]:.5f}, margin {lim.joint_margin[i]:.5f}): refused before the limit",
                    now_s,
                )
        self.prev_qdot = cmd
        self.max_scale_cut = min(self.max_scale_cut, scale)
        return CommandCheck(cmd, scale, events)


def lost_legs(meas: Any) -> list[int]:
    """0-based indices of legs with a lost edge (``edge_valid`` False)."""
    lost: set[int] = set()
    ev = getattr(meas, "edge_valid", None)
    if ev is not None:
        ev = np.asarray(ev, dtype=bool)
        lost.update(int(i) for i in np.flatnonzero(~np.all(ev, axis=-1)))
    return sorted(lost)
