"""A minimal, fast closed loop for sweeps, tests, the papers' reproductions and the simulator's speed —
no bus.

camera (geometric features of the TRUE pose, with noise — or the simulator's rendered camera and the
loop's vision, :class:`SimulatedCameraFeatures`) → law → q̇ → actuator effects at the plant's 1 kHz →
TRUE joints → TRUE pose by FK of the TRUE geometry. The law only ever sees the :class:`Measurement`;
the truth stays here, for the trace. The full loop through the virtual CAN bus, the simulated drives
and the production bank is ``jointfree.control.loop`` (``runner.run_sim``); this one exists because a
3 s run takes milliseconds.

Noise models of the geometric camera:
- pose noise (σ_t m, σ_r rad): Gaussian on the pattern translation and rotation vector (paper 000
  §5.3: "in the order of 0.5 mm and 0.001 rad");
- pixel noise σ px and pixel rounding of each edge (paper 003 §5.1): each limb edge is cut by the image
  border at two points, which are (noised and) rounded to whole pixels, and the edge is recomputed
  through them; leg directions and Plücker moments are then rebuilt from the measured edges (paper
  003 eqs 8, 12–13), as a real camera would give them.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from jointfree.control.kinematics.base import ParallelRobot, inverse_pose, pose_from_rotvec, rotvec_from_pose
from jointfree.control.kinematics.distance_leg import DistanceLegRobot
from jointfree.control.laws.base import CameraExtrinsics, Law, LawOutput
from jointfree.control.laws.interaction import LineModel, edges_from_lines, lines_from_edges, transform_lines
from jointfree.errors import KinematicsError
from jointfree.numba_kernels import as_f64, lazy_njit
from jointfree.sim_backends.effects import ActuatorEffects, EffectSpec
from jointfree.vision.camera_model import CameraModel
from jointfree.vision.features import Measurement


class GeometricFeatureCamera:
    """Features of the true robot at the true pose, in the camera frame, with the noise models above.

    Args:
        robot_true: the TRUE geometry (may differ from the model the law uses).
        camera: a ``CameraSetup`` or :class:`CameraExtrinsics`.
        model: intrinsics for pixel noise / rounding (default: ``camera.model`` if it has one).
        pose_noise: (σ_t m, σ_r rad) on the pattern pose.
        pixel_noise_px: σ of the Gaussian noise on each edge's two border points, px.
        round_px: round those points to whole pixels (paper 003 §5.1).
        rng: ``np.random.default_rng(seed)``.
    """

    def __init__(
        self,
        robot_true: ParallelRobot,
        camera: Any,
        *,
        model: CameraModel | None = None,
        pose_noise: tuple[float, float] = (0.0, 0.0),
        pixel_noise_px: float = 0.0,
        round_px: bool = False,
        rng: np.random.Generator | None = None,
    ) -> None:
        self.robot = robot_true
        self.extrinsics = CameraExtrinsics.from_setup(camera)
        self.model = model if model is not None else getattr(camera, "model", None)
        self.pose_noise = (float(pose_noise[0]), float(pose_noise[1]))
        self.pixel_noise_px = float(pixel_noise_px)
        self.round_px = bool(round_px)
        if (self.round_px or self.pixel_noise_px > 0) and self.model is None:
            raise ValueError("pixel noise or rounding needs camera intrinsics (model=CameraModel)")
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.lines = LineModel(robot_true)
        #: take the compiled path where it applies (:meth:`compiled_path`); False: always the numpy
        #: reference (the tests compare the two)
        self.allow_compiled = True

    @property
    def _pixelated(self) -> bool:
        return self.round_px or self.pixel_noise_px > 0

    def compiled_path(self) -> bool:
        """Whether :meth:`measure` takes the compiled path now — decided per call from the current
        robot, extrinsics and noise settings (public attributes: they may be reassigned between
        frames): exact edges of a distance-leg robot seen by a fixed camera."""
        return (
            self.allow_compiled
            and isinstance(self.robot, DistanceLegRobot)
            and self.extrinsics.mount == "eye_to_hand"
            and not self._pixelated
        )

    def measure(self, base_T_platform: np.ndarray, timestamp_s: float) -> Measurement:
        """The features of the true pose ``base_T_platform`` (4, 4), captured at ``timestamp_s`` (s)."""
        ext = self.extrinsics
        cTp = ext.cam_T_pattern_from_platform(base_T_platform)
        st, sr = self.pose_noise
        if st > 0 or sr > 0:
            noise = pose_from_rotvec(self.rng.normal(0.0, st, 3), self.rng.normal(0.0, sr, 3))
            cTp = cTp @ noise
        if self.compiled_path():
            fast = self._measure_compiled(base_T_platform, cTp, timestamp_s)
            if fast is not None:
                return fast
        u_b, h_b = self.lines.lines(base_T_platform)
        edges = directions = moments = None
        valid = None
        if ext.mount == "eye_to_hand":
            u_c, h_c = transform_lines(ext.cam_T_base, u_b, h_b)
            edges = edges_from_lines(u_c, h_c, self.robot.leg_radius_m)
            valid = np.ones(edges.shape[:2], dtype=bool)
            if self.round_px or self.pixel_noise_px > 0:
                edges, valid = self._pixelate(edges)
                # a lost edge is never silently wrong: flagged invalid, its leg's lines zeroed
                bad = ~np.all(valid, axis=1)
                dummy = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
                directions, moments = lines_from_edges(
                    np.where(bad[:, None, None], dummy, edges), self.robot.leg_radius_m
                )
                directions[bad] = 0.0
                moments[bad] = 0.0
            else:
                directions, moments = u_c, h_c
        return Measurement(
            timestamp_s=float(timestamp_s),
            cam_T_pattern=cTp,
            edges=edges,
            edge_valid=valid,
            directions=directions,
            moments=moments,
        )

    def _measure_compiled(
        self, base_T_platform: np.ndarray, cTp: np.ndarray, timestamp_s: float
    ) -> Measurement | None:
        """:meth:`measure`'s exact-edge eye-to-hand features of a distance-leg robot in one compiled
        call (:func:`_leg_features`) — the reference's numpy steps (``LineModel.lines``,
        ``transform_lines``, ``edges_from_lines``) cost ~0.1 ms a frame in call overhead. The same
        quantities to rounding (hil_tests/test_sim_fast_kernels.py); None where the reference would
        raise (a zero-length leg, a non-finite pose, the camera within a leg's radius of its axis), so
        that it does, with its message."""
        robot = self.robot
        assert isinstance(robot, DistanceLegRobot)
        n = robot.n_legs
        u = np.empty((n, 3))
        h = np.empty((n, 3))
        edges = np.empty((n, 2, 3))
        ok = _features_kernel()(
            as_f64(self.extrinsics.cam_T_base),
            as_f64(base_T_platform),
            as_f64(robot.base_joints_m),
            as_f64(robot.platform_joints_m),
            float(robot.leg_radius_m),
            u,
            h,
            edges,
        )
        if not ok:
            return None
        return Measurement(
            timestamp_s=float(timestamp_s),
            cam_T_pattern=cTp,
            edges=edges,
            edge_valid=np.ones((n, 2), dtype=bool),
            directions=u,
            moments=h,
        )

    def _pixelate(self, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        assert self.model is not None
        pts = self.model.normal_to_border_points(edges)  # (n, 2, 2 points, 2)
        valid = np.all(np.isfinite(pts), axis=(-1, -2))
        if self.pixel_noise_px > 0:
            pts = pts + self.rng.normal(0.0, self.pixel_noise_px, pts.shape)
        if self.round_px:
            pts = np.round(pts)
        safe = np.where(valid[..., None, None], pts, 0.0)
        n = self.model.border_points_to_normal(safe)
        # keep the orientation of each edge normal (eqs 6–7 fix it; two points only fix the line)
        sign = np.sign(np.einsum("...i,...i->...", n, edges))
        n = n * np.where(sign == 0, 1.0, sign)[..., None]
        degenerate = ~np.all(np.isfinite(n), axis=-1) | np.all(safe[..., 0, :] == safe[..., 1, :], axis=-1)
        valid = valid & ~degenerate
        return np.where(valid[..., None], n, 0.0), valid


def _leg_features(
    cam_T_base: np.ndarray,
    base_T_platform: np.ndarray,
    A: np.ndarray,
    B: np.ndarray,
    radius_m: float,
    u: np.ndarray,
    h: np.ndarray,
    edges: np.ndarray,
) -> bool:
    """The legs of a distance-leg robot as a fixed camera sees them, compiled (numba,
    :func:`_features_kernel`): the Plücker lines of the leg axes and the limb-edge normals of their
    cylinders (paper 003 eqs 6–7), camera frame — ``LineModel.lines`` + ``transform_lines`` +
    ``edges_from_lines`` in one pass. Stateless: everything it uses is an argument of this call.

    The TRUTH side of the simulator, written independently of the laws' model kernels
    (:func:`.kernels.distance_features`, whose leg vector and limb-edge formulas are the same
    mathematics): a truth computed by the model's own code would hide the model's bugs from every
    closed-loop test. hil_tests/test_sim_fast_kernels.py checks this against the numpy reference.

    Args:
        cam_T_base: (4, 4) the fixed camera. base_T_platform: (4, 4) the true pose.
        A: (n, 3) base joints, base frame, m. B: (n, 3) platform joints, platform frame, m.
        radius_m: the legs' radius, m.
        u: (n, 3) written with the unit leg directions (base joint → platform joint), camera frame.
        h: (n, 3) written with the moments A × u, m (camera frame). edges: (n, 2, 3) written with the
            unit edge normals.
        (float64, C-contiguous, writable: :func:`jointfree.numba_kernels.as_f64`.)

    Returns:
        False (outputs undefined) for a leg shorter than 1e-9 m or non-finite, or an axis within one
        radius of the camera centre (no limb edges): where the reference raises.
    """
    C = cam_T_base
    M = np.empty((3, 4))  # cam_T_platform, first three rows
    for r in range(3):
        for c in range(4):
            M[r, c] = (
                C[r, 0] * base_T_platform[0, c]
                + C[r, 1] * base_T_platform[1, c]
                + C[r, 2] * base_T_platform[2, c]
                + C[r, 3] * base_T_platform[3, c]
            )
    for i in range(A.shape[0]):
        b0, b1, b2 = B[i, 0], B[i, 1], B[i, 2]
        p0, p1, p2 = A[i, 0], A[i, 1], A[i, 2]  # the base joint in the camera frame
        a0 = C[0, 0] * p0 + C[0, 1] * p1 + C[0, 2] * p2 + C[0, 3]
        a1 = C[1, 0] * p0 + C[1, 1] * p1 + C[1, 2] * p2 + C[1, 3]
        a2 = C[2, 0] * p0 + C[2, 1] * p1 + C[2, 2] * p2 + C[2, 3]
        d0 = M[0, 0] * b0 + M[0, 1] * b1 + M[0, 2] * b2 + M[0, 3] - a0
        d1 = M[1, 0] * b0 + M[1, 1] * b1 + M[1, 2] * b2 + M[1, 3] - a1
        d2 = M[2, 0] * b0 + M[2, 1] * b1 + M[2, 2] * b2 + M[2, 3] - a2
        q = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if not (q >= 1e-9 and q < math.inf):
            return False
        u0, u1, u2 = d0 / q, d1 / q, d2 / q
        h0, h1, h2 = a1 * u2 - a2 * u1, a2 * u0 - a0 * u2, a0 * u1 - a1 * u0
        rho = math.sqrt(h0 * h0 + h1 * h1 + h2 * h2)
        if not rho > radius_m:
            return False
        hh0, hh1, hh2 = h0 / rho, h1 / rho, h2 / rho
        sn = radius_m / rho
        cs = math.sqrt(1.0 - sn * sn)
        w0, w1, w2 = u1 * hh2 - u2 * hh1, u2 * hh0 - u0 * hh2, u0 * hh1 - u1 * hh0  # u × ĥ
        u[i, 0], u[i, 1], u[i, 2] = u0, u1, u2
        h[i, 0], h[i, 1], h[i, 2] = h0, h1, h2
        edges[i, 0, 0], edges[i, 0, 1], edges[i, 0, 2] = (
            -cs * hh0 - sn * w0,
            -cs * hh1 - sn * w1,
            -cs * hh2 - sn * w2,
        )
        edges[i, 1, 0], edges[i, 1, 1], edges[i, 1, 2] = (
            cs * hh0 - sn * w0,
            cs * hh1 - sn * w1,
            cs * hh2 - sn * w2,
        )
    return True


#: :func:`_leg_features` compiled on first use (:func:`jointfree.numba_kernels.lazy_njit`)
_features_kernel = lazy_njit(_leg_features)


class KinematicPlant:
    """True joints integrated from the actual joint velocities; true pose by FK of the true geometry.

    Args:
        robot_true: the TRUE geometry.
        base_T_start: (4, 4) initial true pose.
        effects: actuator effects (``EffectSpec`` list or an ``ActuatorEffects``), applied at ``dt_s``.
        dt_s: plant step, s (1 kHz default, as the simulator's plant).
    """

    def __init__(
        self,
        robot_true: ParallelRobot,
        base_T_start: np.ndarray,
        *,
        effects: Sequence[EffectSpec] | ActuatorEffects | None = None,
        dt_s: float = 1e-3,
    ) -> None:
        self.robot = robot_true
        self.T = np.array(base_T_start, dtype=float)
        self.q = robot_true.ikm(self.T)
        self.dt_s = float(dt_s)
        if effects is None or isinstance(effects, ActuatorEffects):
            self.effects = effects
        else:
            self.effects = ActuatorEffects(list(effects), robot_true.n_legs, self.dt_s) if effects else None
        # the hard stops (n,), m or rad: contiguous float64 COPIES of the robot's joint limits, taken
        # here (the compiled steps' layout) — a later change of robot_true.joint_limits is not seen
        self.lo = as_f64(robot_true.joint_limits[:, 0].copy())
        self.hi = as_f64(robot_true.joint_limits[:, 1].copy())
        self._redundant = robot_true.n_legs > robot_true.dof
        self._warm_kernels()

    def _warm_kernels(self) -> None:
        """Compile (or load from numba's cache) the FK and effect-step kernels now, on copies of the
        state: their first call would otherwise land in the first frame (≈27 ms from the cache, seconds
        cold) — inside a timed or lock-stepped run."""
        self.robot.fkm(self.q, self.T)  # at the start pose: converges at once; the result is not kept
        if self.effects is not None and not self._redundant:
            zero = np.zeros(self.robot.n_legs)
            copy.deepcopy(self.effects).advance_with_stops(zero, 1, self.q.copy(), self.lo, self.hi)

    def advance(self, qdot_cmd: np.ndarray, duration_s: float) -> None:
        """Hold ``qdot_cmd`` (n,) for ``duration_s``, then update the true pose."""
        steps = max(1, round(duration_s / self.dt_s))
        if self._redundant:
            # Redundant robots (cable robots): joints cannot move independently; the platform takes
            # the least-squares twist of the actual joint velocities and the joints follow it.
            for _ in range(steps):
                v = qdot_cmd if self.effects is None else self.effects.step(qdot_cmd)
                twist, *_ = np.linalg.lstsq(self.robot.dinv(self.T), v, rcond=None)
                self.T = self.robot.move(self.T, twist, self.dt_s)
            self.q = self.robot.ikm(self.T)
            return
        if self.effects is None:
            self.q = np.clip(self.q + qdot_cmd * steps * self.dt_s, self.lo, self.hi)
        elif not self._advance_compiled(qdot_cmd, steps):
            origin = self.q - self.effects.joint_m  # joint displacement counted from here
            for _ in range(steps):
                v = self.effects.step(qdot_cmd)
                q = self.q + v * self.dt_s
                stopped = (q < self.lo) | (q > self.hi)
                if np.any(stopped):
                    q = np.clip(q, self.lo, self.hi)
                    self.effects.hold_joint(stopped, q - origin)
                self.q = q
        self.T = self.robot.fkm(self.q, self.T)

    def _advance_compiled(self, qdot_cmd: np.ndarray, steps: int) -> bool:
        """The ``steps`` effect steps and joint integrations, hard stops included, in one compiled call
        (:meth:`ActuatorEffects.advance_with_stops`, bit-identical to the stepwise loop of
        :meth:`advance`). False, with nothing changed, for non-finite commands: the stepwise loop then
        runs them. (The tests force the stepwise loop by replacing it.)"""
        assert self.effects is not None
        q = self.effects.advance_with_stops(qdot_cmd, steps, self.q, self.lo, self.hi)
        if q is None:
            return False
        self.q = q
        return True


class SimulatedCameraFeatures:
    """The simulator's own camera in the fast loop: :class:`jointfree.sim_backends.sim_camera.SimCamera`
    (rendered grey images through the renderer, or its geometric features) looking at the plant's TRUE
    pose, followed by a vision function frame → :class:`Measurement` — e.g. the servo loop's own
    (:func:`jointfree.control.runner.rendered_vision`: the moving-edge tracker for the leg laws, the
    pattern pose estimator for pose servoing). It has :class:`GeometricFeatureCamera`'s
    ``measure(base_T_platform, t_s)``, so :func:`run_closed_loop` runs it unchanged.

    The camera runs on its own virtual clock, moved to each ``t_s``: call ``measure`` at the camera's
    frame times (``run_closed_loop`` with ``rate_hz=`` :attr:`fps`), each once, in increasing order.

    Args:
        robot_true: the TRUE geometry (what the camera sees).
        setup: the camera setup (placement, intrinsics, pattern, ``[sim]`` table).
        vision: frame → Measurement (default: the frame's own geometric measurement).
        mode: ``"rendered"`` or ``"geometric"``; ``fps``, ``seed``, ``noise``: the camera's overrides
            (None: the setup's ``[sim]`` values).
        start_T: the pose seen before the first ``measure`` (default: the robot's home).
    """

    def __init__(
        self,
        robot_true: ParallelRobot,
        setup: Any,
        vision: Callable[[Any], Measurement] | None = None,
        *,
        mode: str = "rendered",
        fps: float | None = None,
        seed: int = 0,
        noise: Any = None,
        start_T: np.ndarray | None = None,
    ) -> None:
        from jointfree.clock import VirtualClock
        from jointfree.sim_backends.sim_camera import make_sim_camera

        self.clock = VirtualClock()
        self._T = np.array(robot_true.home_T if start_T is None else start_T, dtype=float)
        overrides: dict[str, Any] = {"mode": mode, "seed": int(seed) & 0x7FFFFFFF}
        if fps is not None:
            overrides["fps"] = float(fps)
        if noise is not None:
            overrides["noise"] = noise
        self.camera = make_sim_camera(
            robot_true, lambda: (self.clock.now(), self._T), self.clock, setup=setup, **overrides
        )
        self.vision = vision if vision is not None else _frame_measurement
        self.fps = float(self.camera.config.fps)

    def measure(self, base_T_platform: np.ndarray, timestamp_s: float) -> Measurement:
        """Capture the frame due at ``timestamp_s`` (s) of the true pose ``base_T_platform`` (4, 4) and
        measure it. Raises CameraError when no frame is due then (a time off the camera's frame grid)."""
        from jointfree.errors import CameraError

        if timestamp_s > self.clock.now():
            self.clock.set(timestamp_s)
        self._T = np.asarray(base_T_platform, dtype=float)
        frame = self.camera.read(0.0)
        if frame is None:
            raise CameraError(
                f"the simulated camera has no frame at t = {timestamp_s:.6f} s: measure at its frame times "
                f"(rate {self.fps:g} frames/s), each once"
            )
        return self.vision(frame)


def _frame_measurement(frame: Any) -> Measurement:
    from jointfree.errors import CameraError

    if frame.measurement is None:
        raise CameraError(
            "the simulated camera delivered a frame without features (rendered mode needs vision)"
        )
    measurement: Measurement = frame.measurement
    return measurement


@dataclass
class Trace:
    """What a closed-loop run did (TRUE poses, for evaluation only)."""

    t_s: np.ndarray
    base_T_platform: np.ndarray  # (k, 4, 4) true poses at each frame
    error_norm: np.ndarray
    gain: np.ndarray
    cond_interaction: np.ndarray
    cond_dinv: np.ndarray
    qdot: np.ndarray  # (k, n) commands
    twist: np.ndarray  # (k, dof)
    stop_reason: str | None = None
    stop_message: str = ""
    stop_time_s: float | None = None
    outputs: list[LawOutput] = field(default_factory=list, repr=False)

    def errors_to(self, base_T_target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(position error m (k,), orientation error rad (k,)) of the true platform to a target."""
        inv_target = inverse_pose(base_T_target)
        d = np.einsum("ij,kjl->kil", inv_target, self.base_T_platform)
        pos = np.linalg.norm(d[:, :3, 3], axis=1)
        cos = np.clip((np.trace(d[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
        return pos, np.arccos(cos)

    def overshoot_m(self, base_T_start: np.ndarray, base_T_target: np.ndarray) -> float:
        """Largest excursion past the target along the start→target translation, m (0 = none)."""
        d = base_T_target[:3, 3] - base_T_start[:3, 3]
        nd = float(np.linalg.norm(d))
        if nd == 0:
            return 0.0
        along = (self.base_T_platform[:, :3, 3] - base_T_target[:3, 3]) @ (d / nd)
        return float(max(0.0, along.max()))


def run_closed_loop(
    law: Law,
    plant: KinematicPlant,
    camera: GeometricFeatureCamera,
    *,
    duration_s: float,
    rate_hz: float = 100.0,
    keep_outputs: bool = False,
    command_filter: Callable[[np.ndarray], np.ndarray] | None = None,
) -> Trace:
    """Run camera → law → plant at ``rate_hz`` for ``duration_s``; stops (holds) on a law stop.

    ``command_filter`` (optional, default none: the law's q̇ goes to the actuators unchanged) maps the
    law's joint velocities (n,) to the ones sent to the plant's actuators, once per control period —
    e.g. a :class:`jointfree.control.diagnosis.compensation.Compensator`'s ``step``. The trace keeps
    the law's q̇ (what was asked), not the filtered one.
    """
    n_frames = math.floor(duration_s * rate_hz + 1e-9) + 1
    period = 1.0 / rate_hz
    n, dof = plant.robot.n_legs, law.robot.dof
    t = np.zeros(n_frames)
    Ts = np.zeros((n_frames, 4, 4))
    en, gain, cn, cd = (np.full(n_frames, np.nan) for _ in range(4))
    qd = np.zeros((n_frames, n))
    tw = np.zeros((n_frames, dof))
    outputs: list[LawOutput] = []
    stop_reason, stop_msg, stop_t = None, "", None
    for k in range(n_frames):
        tk = k * period
        t[k] = tk
        Ts[k] = plant.T
        out = law.compute(camera.measure(plant.T, tk))
        if keep_outputs:
            outputs.append(out)
        en[k], gain[k], cn[k], cd[k] = out.error_norm, out.gain, out.cond_interaction, out.cond_dinv
        qd[k], tw[k] = out.qdot, out.twist
        if out.stop_reason is not None:
            stop_reason, stop_msg, stop_t = out.stop_reason, out.stop_message, tk
            t, Ts, en, gain, cn, cd, qd, tw = (a[: k + 1] for a in (t, Ts, en, gain, cn, cd, qd, tw))
            break
        if k < n_frames - 1:
            try:
                sent = (
                    out.qdot if command_filter is None else np.asarray(command_filter(out.qdot), dtype=float)
                )
                plant.advance(sent, period)
            except KinematicsError as exc:  # the TRUE robot left its workspace: end the run, say why
                stop_reason, stop_msg, stop_t = "plant", str(exc), tk
                t, Ts, en, gain, cn, cd, qd, tw = (a[: k + 1] for a in (t, Ts, en, gain, cn, cd, qd, tw))
                break
    return Trace(t, Ts, en, gain, cn, cd, qd, tw, stop_reason, stop_msg, stop_t, outputs)


def pose_distance(a_T: np.ndarray, b_T: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation rad) between two poses."""
    d = inverse_pose(a_T) @ b_T
    return float(np.linalg.norm(d[:3, 3])), float(np.linalg.norm(rotvec_from_pose(d)))
