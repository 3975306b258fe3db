"""The Law interface shared by every visual-servo law, and the machinery they all use.

A law turns one :class:`jointfree.vision.features.Measurement` into a joint-velocity command through
the robot's differential inverse kinematic model, and nothing else: it never reads a joint value, a
drive, or the simulator's truth. The control loop calls, once per camera frame::

    law = make_law("leg-edge", robot, camera, base_T_target)      # or the class directly
    out = law.compute(measurement)                                 # → LawOutput
    if out.stop_reason: halt(out.stop_message) else: bank.set_velocities(out.qdot)

Construction (robot, camera extrinsics, target pose ``base_T_target`` (4, 4) of the platform in the
base frame, as the CLI's ``--target``) computes ``desired_features`` through the robot model and the
camera extrinsics. A law that cannot control the robot at all (leg directions on the PRRRP) raises
:class:`jointfree.errors.ConfigError` naming the law at construction.

Every law has the form of the papers: an error e (k,) with ė = N·τ, the twist τ = −λ(‖e‖)·N⁺·e
(mobile/platform frame, over ``robot.twist_axes``), then q̇ = D_inv(T̂)·τ, where T̂ is the platform
pose *estimated from the measurement* (pattern pose for pose servoing, the leg features through the
robot model for leg servoing — see each law). N⁺e is solved through the normal equations of the
small (dof × dof) NᵀN, whose eigenvalues also give cond(N) for the monitor (:func:`solve_twist`), rather
than a pseudo-inverse of the stacked (k × dof) matrix.

Runtime trouble never raises: the law returns zero motion with ``stop_reason`` set (``tracking_lost``,
``bad_measurement``, ``pose_estimate_failed``, ``controller_singularity``, ``robot_singularity``,
``kinematics``) and a ``stop_message`` for the log; the supervisor halts the drives.
"""

from __future__ import annotations

import contextlib
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np

from jointfree.control.kinematics.base import ParallelRobot, inverse_pose
from jointfree.control.laws.conditioning import ConditioningMonitor
from jointfree.control.laws.fastpath import (
    gram_cond,
    lsq_twist,
    measurement_finite,
    square_solve,
    twist_and_conds,
)
from jointfree.control.laws.fastpath import matrix_cond as fast_matrix_cond
from jointfree.control.laws.gains import ConstantGain, Gain
from jointfree.control.laws.limits import Limits
from jointfree.errors import ConfigError, KinematicsError
from jointfree.vision.features import Measurement

Mount = Literal["eye_to_hand", "eye_in_hand"]
FeatureKind = Literal["pose", "edges", "directions", "lines"]

STOP_TRACKING = "tracking_lost"
STOP_BAD_MEASUREMENT = "bad_measurement"
STOP_POSE_ESTIMATE = "pose_estimate_failed"
STOP_KINEMATICS = "kinematics"


def _pose44(name: str, T: Any) -> np.ndarray:
    A = np.asarray(T, dtype=float)
    if A.shape != (4, 4) or not np.all(np.isfinite(A)):
        raise ConfigError("camera", name, f"expected a finite 4×4 pose, got shape {A.shape}")
    R = A[:3, :3]
    if (
        not np.allclose(R.T @ R, np.eye(3), atol=1e-6)
        or np.linalg.det(R) < 0
        or not np.allclose(A[3], [0, 0, 0, 1])
    ):
        raise ConfigError(
            "camera", name, "not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)"
        )
    return A


@dataclass(frozen=True, eq=False)
class CameraExtrinsics:
    """Where the camera and the pattern are, as far as a law needs to know.

    Eye-to-hand (papers 000, 001, 003: a fixed camera): ``base_T_cam`` and, for pose servoing, the
    pattern on the platform ``platform_T_pattern``. Eye-in-hand (paper 000 Fig. 2: the camera on the
    platform, a pattern on the base): ``platform_T_cam`` and ``base_T_pattern``. Missing poses are
    identity (pattern frame = platform frame, and so on).
    """

    mount: Mount = "eye_to_hand"
    base_T_cam: np.ndarray = field(default_factory=lambda: np.eye(4))
    platform_T_pattern: np.ndarray = field(default_factory=lambda: np.eye(4))
    platform_T_cam: np.ndarray = field(default_factory=lambda: np.eye(4))
    base_T_pattern: np.ndarray = field(default_factory=lambda: np.eye(4))
    cam_T_base: np.ndarray = field(init=False, repr=False)
    pattern_T_platform: np.ndarray = field(init=False, repr=False)
    cam_T_platform_fixed: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.mount not in ("eye_to_hand", "eye_in_hand"):
            raise ConfigError(
                "camera", "mount", f"expected 'eye_to_hand' or 'eye_in_hand', got {self.mount!r}"
            )
        for name in ("base_T_cam", "platform_T_pattern", "platform_T_cam", "base_T_pattern"):
            object.__setattr__(self, name, _pose44(name, getattr(self, name)))
        object.__setattr__(self, "cam_T_base", inverse_pose(self.base_T_cam))
        object.__setattr__(self, "pattern_T_platform", inverse_pose(self.platform_T_pattern))
        object.__setattr__(self, "cam_T_platform_fixed", inverse_pose(self.platform_T_cam))

    @classmethod
    def from_setup(cls, setup: Any) -> CameraExtrinsics:
        """From a ``jointfree.vision.camera_model.CameraSetup`` (duck-typed: the attributes it has), or itself."""
        if isinstance(setup, CameraExtrinsics):
            return setup
        mount = getattr(setup, "mount", "eye_to_hand")
        kw: dict[str, Any] = {"mount": mount}
        for name in ("base_T_cam", "platform_T_pattern", "platform_T_cam", "base_T_pattern"):
            v = getattr(setup, name, None)
            if v is not None:
                kw[name] = v
        if mount == "eye_in_hand" and getattr(setup, "platform_T_cam", None) is None:
            raise ConfigError(
                "camera", "platform_T_cam", "an eye-in-hand setup must give the camera on the platform"
            )
        return cls(**kw)

    def base_T_platform_from_pattern(self, cam_T_pattern: np.ndarray) -> np.ndarray:
        """Platform pose from a measured pattern pose (paper 000 eqs 16–17)."""
        if self.mount == "eye_to_hand":  # np.dot: for 2-D arrays the @ of numpy, less call overhead
            return np.dot(np.dot(self.base_T_cam, cam_T_pattern), self.pattern_T_platform)
        return np.dot(np.dot(self.base_T_pattern, inverse_pose(cam_T_pattern)), self.cam_T_platform_fixed)

    def cam_T_pattern_from_platform(self, base_T_platform: np.ndarray) -> np.ndarray:
        """The pattern pose the camera sees when the platform is at ``base_T_platform``."""
        if self.mount == "eye_to_hand":
            return self.cam_T_base @ base_T_platform @ self.platform_T_pattern
        return self.cam_T_platform_fixed @ inverse_pose(base_T_platform) @ self.base_T_pattern


@dataclass
class LawOutput:
    """One cycle's command and what the log and the supervisor need to know about it.

    Attributes:
        twist: (dof,) commanded platform twist, mobile frame, ``robot.twist_axes`` order (m/s, rad/s).
        qdot: (n,) joint velocities D_inv(T̂)·twist (m/s or rad/s); zeros when stopped.
        error: (k,) the law's error vector; error_norm its norm (unit of the law's features).
        gain: λ used this cycle (after the conditioning slowdown), 1/s.
        cond_interaction: condition number of N (or L); cond_dinv: of D_inv(T̂).
        base_T_platform: (4, 4) the pose estimate T̂ used for D_inv and N, or None.
        limit_scale: the factor in [0, 1] that scaled the law's raw command −λN⁺e: the velocity and
            acceleration limits times the monitor's slowdown (applied after the velocity limit).
        slowdown: factor in [0, 1] asked by the conditioning monitor.
        stop_reason: None, or a short word (see module docstring); stop_message says why.
    """

    twist: np.ndarray
    qdot: np.ndarray
    error: np.ndarray
    error_norm: float
    gain: float
    cond_interaction: float
    cond_dinv: float
    base_T_platform: np.ndarray | None = None
    limit_scale: float = 1.0
    slowdown: float = 1.0
    stop_reason: str | None = None
    stop_message: str = ""

    @property
    def stopped(self) -> bool:
        return self.stop_reason is not None

    def to_log(self) -> dict[str, Any]:
        """JSON-ready dict for the session's cycles.jsonl."""
        return {
            "twist": self.twist.tolist(),
            "qdot": self.qdot.tolist(),
            "error_norm": self.error_norm,
            "gain": self.gain,
            "cond_interaction": self.cond_interaction,
            "cond_dinv": self.cond_dinv,
            "limit_scale": self.limit_scale,
            "slowdown": self.slowdown,
            "stop_reason": self.stop_reason,
            "stop_message": self.stop_message,
        }


@dataclass
class Step:
    """What a law's feature-specific part computes from a measurement."""

    error: np.ndarray  # (k,)
    N: np.ndarray  # (k, dof): ė = N τ
    base_T_platform: np.ndarray  # (4, 4) pose estimate used for N and D_inv
    square: bool = False  # N is square and invertible by construction (pose servoing): solve, no pinv


#: :meth:`Law._fast_command`'s result: (e (k,), ‖e‖, T̂ (4, 4), D_inv(T̂) (n, dof), N⁺e (dof,),
#: cond(N), cond(D_inv))
FastCommand = tuple[np.ndarray, float, np.ndarray, np.ndarray, np.ndarray, float, float]


class StepFailure(Exception):
    """Internal: a law's step could not produce a command (reason word, message)."""

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(message)


def solve_twist(N: np.ndarray, e: np.ndarray, *, square: bool = False) -> tuple[np.ndarray, float]:
    """(N⁺e (dof,), cond(N)). Via the small NᵀN (dof×dof): its eigenvalues give cond(N), Cholesky the
    solve when they show it well conditioned, its eigen-decomposition otherwise; rank-deficient
    directions (eigenvalue below 1e-12 of the largest) are left out, as a pseudo-inverse would.
    ``square``: N is square and invertible by construction — solved by LU, cond as the monitor's
    (:func:`.fastpath.gram_cond`; zeros and inf when singular). LAPACK is called directly (see :mod:`.fastpath`)."""
    if square:
        return square_solve(N, e, gram=True)
    return lsq_twist(N, e)


def matrix_cond(D: np.ndarray) -> float:
    """Condition number of a (n, dof) matrix from its singular values (inf when rank deficient)."""
    return fast_matrix_cond(D)


class Law(ABC):
    """Base of every law. Subclasses set ``name``, ``required_features`` and implement
    :meth:`_desired` and :meth:`_step`.

    Args:
        robot: the kinematic model (nominal or calibrated) — the only model the law uses.
        camera: a ``CameraSetup`` or :class:`CameraExtrinsics` (duck-typed), or None for identity.
        base_T_target: (4, 4) target platform pose, base frame.
        gain: a :class:`Gain` (default λ = 1), or a number for a constant gain.
        limits: velocity/acceleration :class:`Limits` (default none).
        monitor: :class:`ConditioningMonitor` thresholds (default: the law's ``default_monitor``).
    """

    name: ClassVar[str] = ""
    required_features: ClassVar[FeatureKind]

    def __init__(
        self,
        robot: ParallelRobot,
        camera: Any,
        base_T_target: np.ndarray,
        *,
        gain: Gain | float | None = None,
        limits: Limits | None = None,
        monitor: ConditioningMonitor | None = None,
    ) -> None:
        self.robot = robot
        self.camera = CameraExtrinsics.from_setup(camera) if camera is not None else CameraExtrinsics()
        if gain is None:
            gain = ConstantGain(1.0)
        self.gain: Gain = ConstantGain(float(gain)) if isinstance(gain, int | float) else gain
        self.limits = limits if limits is not None else Limits()
        self.monitor = monitor if monitor is not None else self.default_monitor(robot)
        self._qdot_prev = np.zeros(robot.n_legs)
        self._t_prev: float | None = None
        self._twist_axes = list(robot.twist_axes)
        # compile (or load from numba's cache) the per-cycle kernels now, not on the first cycle
        probe = np.eye(max(robot.n_legs, robot.dof), robot.dof)
        gram_cond(probe)
        lsq_twist(probe, np.ones(probe.shape[0]))
        twist_and_conds(probe, np.ones(probe.shape[0]), probe)
        with contextlib.suppress(KinematicsError):  # the compiled D_inv too (a bad home: the law tells)
            robot.dinv_compiled(robot.home_T)
        self.set_target(base_T_target)

    # -- interface -------------------------------------------------------------------------------
    #: cond(N) thresholds (slow, stop) of the law's default monitor
    interaction_thresholds: ClassVar[tuple[float, float]] = (200.0, 2000.0)

    @classmethod
    def default_monitor(cls, robot: ParallelRobot) -> ConditioningMonitor:
        """The law's cond(N) thresholds, and cond(D_inv) thresholds relative to the robot's own
        conditioning at home (×10 slow, ×100 stop): D_inv's condition number has units (m vs rad)
        and differs by family — hexapod ~37, Par4 ~54, five-bar ~4 at home."""
        try:
            ref = max(1.0, matrix_cond(robot.dinv(robot.home_T)))
        except KinematicsError:
            ref = 10.0
        slow, stop = cls.interaction_thresholds
        return ConditioningMonitor(slow, stop, 10.0 * ref, 100.0 * ref)

    @property
    def desired_features(self) -> np.ndarray:
        """The features the measurement must reach, in the Measurement's own layout and frame."""
        return self._desired_features

    def set_target(self, base_T_target: np.ndarray) -> None:
        """A new target pose (4, 4) of the platform in the base frame; recomputes the desired features."""
        T = np.asarray(base_T_target, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ConfigError(
                f"law {self.name}", "target", f"expected a finite 4×4 pose, got shape {T.shape}"
            )
        try:
            q = self.robot.ikm(T)
        except KinematicsError as exc:
            raise ConfigError(
                f"law {self.name}", "target", f"outside the workspace of {self.robot.name}: {exc}"
            ) from None
        if not np.all(self.robot.within_limits(q)):
            raise ConfigError(
                f"law {self.name}",
                "target",
                f"puts joints outside their limits on {self.robot.name}: {np.round(q, 4).tolist()}",
            )
        self.base_T_target = T
        self._desired_features = self._desired(T)

    def reset(self) -> None:
        """Forget the previous command (acceleration limit) and any warm-started estimate."""
        self._qdot_prev = np.zeros(self.robot.n_legs)
        self._t_prev = None

    def compute(self, measurement: Measurement) -> LawOutput:
        """One control cycle: measurement → twist, q̇ (never raises on a runtime condition)."""
        try:
            # the law's one-call path (it checks the measurement's finiteness itself); where it
            # cannot serve, or fails, the general path below decides, in its own order
            fast = self._fast_command(measurement)
        except (StepFailure, KinematicsError):
            fast = None
        if fast is not None:
            e, err_norm, T_hat, D, tau0, cond_n, cond_d = fast
            return self._command(measurement, e, err_norm, T_hat, D, tau0, cond_n, cond_d)
        try:
            m = measurement
            if not measurement_finite(m.cam_T_pattern, m.edges, m.directions, m.moments):
                raise StepFailure(STOP_BAD_MEASUREMENT, "the measurement holds NaN or inf")
            step = self._step(measurement)
        except StepFailure as exc:
            return self._stopped(exc.reason, str(exc), np.zeros(0), None)
        except KinematicsError as exc:
            return self._stopped(STOP_KINEMATICS, str(exc), np.zeros(0), None)
        e = step.error
        err_norm = math.sqrt(float(np.dot(e, e)))
        try:
            D = self.robot.dinv_compiled(step.base_T_platform)
        except KinematicsError as exc:
            cond_n = solve_twist(step.N, e, square=step.square)[1]
            return self._stopped(STOP_KINEMATICS, str(exc), e, step.base_T_platform, cond_n)
        # solve_twist(N, e) and gram_cond(D) in one compiled call
        tau0, cond_n, cond_d = twist_and_conds(step.N, e, D, square=step.square)
        return self._command(measurement, e, err_norm, step.base_T_platform, D, tau0, cond_n, cond_d)

    def _command(
        self,
        measurement: Measurement,
        e: np.ndarray,
        err_norm: float,
        T_hat: np.ndarray,
        D: np.ndarray,
        tau0: np.ndarray,
        cond_n: float,
        cond_d: float,
    ) -> LawOutput:
        """The cycle's command from the law's error e (k,), ‖e‖, pose estimate T̂ (4, 4), D_inv(T̂)
        (n, dof), N⁺e (dof,) and the two condition numbers: the monitor, the gain and the limits."""
        slowdown, reason, message = self.monitor.assess(cond_n, cond_d)
        if reason is not None:
            return self._stopped(reason, message, e, T_hat, cond_n, cond_d)
        lam = self.gain(err_norm)
        twist = -lam * tau0
        qdot = np.dot(D, twist)
        limits = self.limits
        s = 1.0
        if (
            limits.max_joint_velocity is not None
            or limits.max_linear_velocity_m_s is not None
            or limits.max_angular_velocity_rad_s is not None
        ):
            full = np.zeros(6)
            full[self._twist_axes] = twist
            s = limits.velocity_scale(qdot, full)
        # The slowdown applies after the velocity limit: near a singularity N⁺e grows and the limit
        # alone would keep the robot at full speed; the monitor must actually slow it down.
        s *= slowdown
        lam *= slowdown
        if limits.max_joint_acceleration is not None:
            # From rest the first frame has no period to scale by: it commands nothing and starts
            # the ramp (the acceleration limit would otherwise be skipped exactly when it matters).
            dt = 0.0 if self._t_prev is None else measurement.timestamp_s - self._t_prev
            s = s * limits.acceleration_scale(s * qdot, self._qdot_prev, dt) if dt > 0 else 0.0
        if s != 1.0:
            twist, qdot = twist * s, qdot * s
        self._qdot_prev, self._t_prev = qdot, measurement.timestamp_s
        # positional, in LawOutput's field order (a keyword call costs ≈0.5 µs more, every frame):
        # twist, qdot, error, error_norm, gain, cond_interaction, cond_dinv, base_T_platform,
        # limit_scale, slowdown
        return LawOutput(twist, qdot, e, err_norm, lam, cond_n, cond_d, T_hat, s, slowdown)

    # -- for subclasses --------------------------------------------------------------------------
    def _fast_command(self, measurement: Measurement) -> FastCommand | None:
        """The cycle's (e, ‖e‖, T̂, D_inv(T̂), N⁺e, cond(N), cond(D_inv)) in one compiled call, or None:
        then the finiteness check, :meth:`_step` and the separate calls run (default). Must give the
        same numbers as those, check the measurement's finiteness as :meth:`compute` does, and change
        no state unless it returns a result (a StepFailure or KinematicsError it raises is dropped:
        the general path then runs and decides; any other exception is a bug and propagates)."""
        return None

    @abstractmethod
    def _desired(self, base_T_target: np.ndarray) -> np.ndarray:
        """Desired features from the target pose through the robot model and the camera extrinsics."""

    @abstractmethod
    def _step(self, measurement: Measurement) -> Step:
        """Error, interaction matrix and pose estimate; raise StepFailure(reason, message) to stop."""

    def _stopped(
        self,
        reason: str,
        message: str,
        e: np.ndarray,
        T: np.ndarray | None,
        cond_n: float = math.nan,
        cond_d: float = math.nan,
    ) -> LawOutput:
        self._qdot_prev = np.zeros(self.robot.n_legs)
        return LawOutput(
            twist=np.zeros(self.robot.dof),
            qdot=np.zeros(self.robot.n_legs),
            error=e,
            error_norm=float(np.linalg.norm(e)) if e.size else math.nan,
            gain=0.0,
            cond_interaction=cond_n,
            cond_dinv=cond_d,
            base_T_platform=T,
            limit_scale=0.0,
            slowdown=0.0,
            stop_reason=reason,
            stop_message=f"law {self.name}: {message}",
        )

    def _refuse_if_uncontrollable(self, N: np.ndarray, what: str) -> None:
        """Construction-time check: the interaction matrix at the target must have rank dof."""
        sv = np.linalg.svd(N, compute_uv=False) if N.size else np.zeros(1)
        tol = 1e-9 * max(1.0, float(sv[0]) if sv.size else 1.0)
        rank = int(np.sum(sv > tol))
        if rank < self.robot.dof:
            raise ConfigError(
                f"law {self.name}",
                self.robot.name,
                f"{what} cannot control this robot: the interaction matrix has rank {rank} < {self.robot.dof} "
                "degrees of freedom at the target (the features do not determine the pose; paper 003 §1)",
            )
