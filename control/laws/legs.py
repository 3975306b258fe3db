"""What the three leg-observation laws share: leg features from the robot model, and the pose estimate.

The interaction matrices of leg servoing depend on the *current* pose through the robot model
(paper 001 §5: M_i, L_i^j at the current u_i, A_2i; paper 000 §6: "the differential inverse kinematic
model has to be estimated properly, and hence the end-effector pose has to be estimated at each
control iteration"). No joint value may be read, so the pose T̂ is estimated from the measured leg
features themselves: a few Gauss–Newton steps T ← T·exp(J⁺(s_meas − s(T))) on the law's own
features s(T) predicted by the robot model, warm-started from the previous cycle's estimate (one or
two steps suffice between frames), cold-started from ``initial_guess_T`` (default the robot's home).

For leg directions this is exactly the inversion of the *hidden robot* (paper 003 §4.1): the
estimate follows the hidden robot's assembly mode it started in, as the law itself does. For lines
and edges the features determine the pose (paper 001 eq 16, paper 003 §4.2).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from jointfree.control.kinematics.base import ParallelRobot
from jointfree.control.kinematics.distance_leg import DistanceLegRobot
from jointfree.control.kinematics.par4 import Par4Robot
from jointfree.control.kinematics.planar_two_leg import PlanarTwoLegRobot
from jointfree.control.laws.base import (
    STOP_KINEMATICS,
    STOP_POSE_ESTIMATE,
    STOP_TRACKING,
    CameraExtrinsics,
    Law,
    Step,
    StepFailure,
)
from jointfree.control.laws.conditioning import ConditioningMonitor
from jointfree.control.laws.fastpath import (
    _CHOLESKY_COND_MAX,
    _DIRECT_SOLVE_EIG_RATIO,
    _ESTIMATE_MAX_STEP,
    _GRAM_COND_EIG_RATIO,
    CameraLegModel,
    LegFeatureKind,
    gn_move,
    measurement_finite,
    skew,
    warm_gn_move,
)
from jointfree.control.laws.gains import Gain
from jointfree.control.laws.interaction import edges_to_image, lines_from_edges, skew_batch
from jointfree.control.laws.limits import Limits
from jointfree.errors import ConfigError, KinematicsError
from jointfree.numba_kernels import as_f64, as_i64
from jointfree.vision.features import Measurement

#: :meth:`LegLaw._fast_inputs`'s result
FastInputs = tuple[LegFeatureKind, np.ndarray, np.ndarray, np.ndarray, np.ndarray]

#: :meth:`LegLaw._lean_lines`'s result: u (3n,), lines (6n,), both edges valid (n,) or None
LeanLines = tuple[np.ndarray, np.ndarray, np.ndarray | None]

#: the law kernels' feature codes (:data:`.kernels.KIND_CODES`, without importing numba here)
_KIND_CODES = {"directions": 0, "lines": 1, "edges": 2}
_EMPTY2 = np.zeros((0, 3))
_EMPTY3 = np.zeros((0, 2, 3))
#: the law kernels' finiteness arguments: the measurement's cam_T_pattern, edges, directions, moments
FiniteArgs = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
#: … when the caller already checked
_NO_CHECK: FiniteArgs = (_EMPTY2, _EMPTY3, _EMPTY2, _EMPTY2)


def _kernel_layout(a: Any, ndim: int) -> bool:
    """``a`` is a C-contiguous, writable float64 array of ``ndim`` dimensions (the kernels' one layout:
    another would compile another variant)."""
    return type(a) is np.ndarray and a.ndim == ndim and a.dtype.char == "d" and a.flags.carray


def _finite_args(m: Measurement) -> FiniteArgs | None:
    """The measurement's cam_T_pattern (4, 4), edges (n, 2, 3), directions and moments (n, 3) for the
    law kernels' finiteness check (empty stand-ins when absent), or None when one is not in the
    kernels' layout (:func:`_kernel_layout`; the caller then checks in Python). Written out: it runs
    every frame."""
    P, E, U, H = m.cam_T_pattern, m.edges, m.directions, m.moments
    if P is None:
        P = _EMPTY2
    elif not _kernel_layout(P, 2):
        return None
    if E is None:
        E = _EMPTY3
    elif not _kernel_layout(E, 3):
        return None
    if U is None:
        U = _EMPTY2
    elif not _kernel_layout(U, 2):
        return None
    if H is None:
        H = _EMPTY2
    elif not _kernel_layout(H, 2):
        return None
    return P, E, U, H


#: the law kernels' ``blocks`` of a difference law (none)
_NO_BLOCKS = np.zeros((0, 3, 3))


class LegLaw(Law):
    """Base of the leg-direction, leg-edge and Plücker-line laws (eye-to-hand only, as in papers 001/003).

    Extra args:
        legs: indices of the observed legs (default all; paper 001 §8 — a subset may suffice).
        initial_guess_T: (4, 4) where the pose estimate starts on the first frame (default home).
        estimator_iterations: Gauss–Newton steps per frame once warm (cold start: until converged, ≤ 50).
    """

    #: features per leg, 3-vectors: 1 (direction), 2 (edges), 2 (u and h)
    vectors_per_leg: int = 1
    #: cross-product error on unit vectors (directions, edges) vs plain difference (lines)
    geodesic: bool = True
    #: residual RMS of the pose estimate above which the law stops (unit of the features)
    max_estimate_rms: float = 0.02
    #: the camera model's feature kind (:meth:`.fastpath.CameraLegModel.features`)
    feature_kind: LegFeatureKind = "directions"

    def __init__(
        self,
        robot: ParallelRobot,
        camera: Any,
        base_T_target: np.ndarray,
        *,
        gain: Gain | float | None = None,
        limits: Limits | None = None,
        monitor: ConditioningMonitor | None = None,
        legs: Sequence[int] | None = None,
        initial_guess_T: np.ndarray | None = None,
        estimator_iterations: int = 1,
    ) -> None:
        n = robot.n_legs
        self.legs = np.arange(n) if legs is None else np.asarray(sorted(set(int(i) for i in legs)))
        if self.legs.size == 0 or self.legs.min() < 0 or self.legs.max() >= n:
            raise ConfigError(
                f"law {self.name}", "legs", f"leg indices must lie in 0..{n - 1}, got {list(self.legs)}"
            )
        self._all_legs = len(self.legs) == n
        self._n_legs_robot = n
        # the camera frame is needed by the model before Law.__init__ computes the desired features
        extrinsics = CameraExtrinsics.from_setup(camera) if camera is not None else CameraExtrinsics()
        self.cam_model = CameraLegModel(robot, extrinsics.cam_T_base, self.legs)
        self._axes_i64 = as_i64(robot.twist_axes)
        camera = extrinsics
        self.estimator_iterations = int(estimator_iterations)
        self._initial_guess = np.array(
            robot.home_T if initial_guess_T is None else initial_guess_T, dtype=float
        )
        if self._initial_guess.shape != (4, 4) or not np.all(np.isfinite(self._initial_guess)):
            raise ConfigError(f"law {self.name}", "initial_guess_T", "expected a finite 4×4 pose")
        self._T_est: np.ndarray | None = None
        self._mask_cache: dict[int, np.ndarray] = {}
        self._edges_shape = (n, 2, 3)
        self._vectors_shape = (n, 3)
        super().__init__(robot, camera, base_T_target, gain=gain, limits=limits, monitor=monitor)
        if self.camera.mount != "eye_to_hand":
            raise ConfigError(
                f"law {self.name}", "camera.mount", "leg-observation laws need a fixed (eye-to-hand) camera"
            )
        s_d, J_d = self.model_features(self.base_T_target)
        self._refuse_if_uncontrollable(self._interaction(J_d, s_d), self.describe_features())
        # compile (or load from numba's cache) both paths of the estimate's step now, not in a cycle
        s_flat, J_flat = self.model_flat(self.base_T_target)
        warm_gn_move(self.base_T_target, J_flat, s_flat, self._axes_i64)
        self._fast_family = self._fast_family_of(robot)
        # the common measurement's shortcut to the kernel's inputs (_fast_inputs): per law
        self._lean_inputs = self._fast_family is not None and self._lean_ok()
        self._warm_fast_command()

    # -- model side -----------------------------------------------------------------------------
    def describe_features(self) -> str:
        return self.required_features

    def model_flat(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s (k,), J (k, dof)) predicted at pose T, camera frame: :meth:`model_features` flattened, the
        layout the pose estimate and the law work in (rows leg-major, 3 per feature vector)."""
        return self.cam_model.features(T, self.feature_kind)

    def model_features(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s (legs, vectors_per_leg, 3), J (legs, vectors_per_leg, 3, dof)) predicted at pose T, camera frame."""
        s, J = self.model_flat(T)
        n, v = len(self.legs), self.vectors_per_leg
        return s.reshape(n, v, 3), J.reshape(n, v, 3, J.shape[-1])

    def measured_flat(self, m: Measurement) -> tuple[np.ndarray, np.ndarray | None]:
        """(s (k,), valid (legs, vectors_per_leg) bool or None when every feature is valid)."""
        raise NotImplementedError

    def _desired(self, base_T_target: np.ndarray) -> np.ndarray:
        s, _ = self.model_features(base_T_target)
        # e = s × s_d = −[s_d]× s and N = −[s_d]× J: the same matrix every frame, kept — as one
        # block-diagonal (k, k) matrix, so that e and N are one matmul each
        self._neg_skew_d = None
        # the law kernels' form of it: its diagonal blocks (k/3, 3, 3); none for the difference
        self._neg_skew_blocks = _NO_BLOCKS
        if self.geodesic:
            blocks = -skew(s.reshape(-1, 3))
            m = blocks.shape[0]
            M = np.zeros((m, 3, m, 3))
            M[np.arange(m), :, np.arange(m), :] = blocks
            self._neg_skew_d = M.reshape(3 * m, 3 * m)
            self._neg_skew_blocks = np.ascontiguousarray(blocks)
        self._desired_flat = s.reshape(-1).copy()
        self._set_law_const()
        return s

    def estimator_features(
        self, m: Measurement, s: np.ndarray, valid: np.ndarray | None
    ) -> tuple[Any, np.ndarray, np.ndarray | None]:
        """(model function T → (s (k,), J (k, dof)), measured s (k,), valid or None) the pose estimate
        fits, given the law's own measured features; default: the law's own."""
        return self.model_flat, s, valid

    def _interaction(self, J: np.ndarray, s_d: np.ndarray) -> np.ndarray:
        """N (rows, dof) for the error e(s, s_d), given the features' interaction J (…, 3, dof)."""
        # geodesic: e = s × s_d → ė = −[s_d]× ṡ;  difference: ė = ṡ
        N = -np.einsum("...ab,...bk->...ak", skew_batch(s_d), J) if self.geodesic else J
        return N.reshape(-1, J.shape[-1])

    # -- per frame ------------------------------------------------------------------------------
    def reset(self) -> None:
        super().reset()
        self._T_est = None

    def fused_kind(self, model: Any) -> LegFeatureKind | None:
        """The camera model's feature kind whose fused estimate iteration
        (:meth:`.fastpath.CameraLegModel.gn_iteration`) computes exactly ``model`` (T → (s, J)) and the
        step on it, or None (then the model and the step are called one by one)."""
        # not where a subclass or the instance (a test's stand-in) replaced the model
        if (
            model == self.model_flat
            and type(self).model_flat is LegLaw.model_flat
            and "model_flat" not in vars(self)
        ):
            return self.feature_kind
        return None

    def estimate_pose(
        self, model: Any, s_meas: np.ndarray, rows: np.ndarray | None, what: str
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Gauss–Newton fit of ``model(T) → (s (k,), J (k, dof))`` to measured features (k,); returns
        (T̂, s(T̂), J(T̂)). ``rows``: boolean mask of the valid feature rows, or None when all are valid.

        With every row valid and a model the camera model fuses (:meth:`fused_kind`), each iteration
        is one compiled call (:meth:`.fastpath.CameraLegModel.gn_iteration`): the same arithmetic."""
        cold = self._T_est is None
        T = self._initial_guess.copy() if self._T_est is None else self._T_est
        # Warm: at least ``estimator_iterations`` steps, more (≤ 10) while a step still exceeds
        # 1e-4 (0.1 mm or 0.1 mrad: the robot moved fast between frames). The interaction J of the
        # last evaluation is reused for the law — at most that last small step away from T̂ — so a
        # frame costs one model evaluation when the robot is slow, two or three when it is fast.
        max_iter = 50 if cold else 10
        min_iter = 1 if cold else max(1, self.estimator_iterations)
        target = s_meas if rows is None else s_meas[rows]
        axes = self._axes_i64
        fused = self.fused_kind(model) if rows is None else None
        if fused is not None:
            target = as_f64(target)  # the kernels' layout (a read-only measurement: a copy)
        for it in range(max_iter):
            # T·exp(J⁺r), the step damped (fastpath._ESTIMATE_MAX_STEP) — it is ≤ 1e-4 whenever the
            # loop stops on a step it takes, so never damped then
            if fused is not None:
                s, J, r, T_next, norm = self.cam_model.gn_iteration(T, fused, target, axes)
            else:
                s, J = model(T)
                if rows is None:
                    r = target - s
                    Jr = J
                else:
                    r = target - s[rows]
                    Jr = np.ascontiguousarray(J[rows])
                T_next, norm = gn_move(T, Jr, r, axes)
            if norm < 1e-10 or (not cold and it + 1 >= min_iter and norm < 1e-4):
                if norm >= 1e-10:
                    T = T_next
                break
            T = T_next
        rms = math.sqrt(float(np.dot(r, r)) / r.size) if r.size else math.inf
        if not rms <= self.max_estimate_rms:
            self._T_est = None
            # the measurement is finite (Law.compute checks): a NaN residual is the model's features
            raise StepFailure(
                STOP_POSE_ESTIMATE,
                f"the robot model gave non-finite {what} (a NaN pose or model)"
                if math.isnan(rms)
                else f"the robot model does not fit the measured {what} (RMS residual {rms:.3g})",
            )
        self._T_est = T
        return T, s, J

    def _valid_rows(self, s_meas: np.ndarray, valid: np.ndarray | None) -> np.ndarray | None:
        """The valid rows (k,) bool of the measured features ``s_meas`` (k,) given their validity
        (legs, vectors_per_leg) — None when every row is valid; raises StepFailure (tracking lost)
        when they cannot determine the twist."""
        dof = len(self._twist_axes)  # Law.__init__'s copy of robot.twist_axes
        rows: np.ndarray | None = None  # None: every row (all features valid, no fancy indexing)
        if valid is not None and not valid.all():
            rows = np.repeat(valid.reshape(-1), 3)
            legs_seen = int(np.sum(np.any(valid, axis=1)))
            if np.sum(rows) < dof or legs_seen == 0:
                raise StepFailure(STOP_TRACKING, f"only {legs_seen} of {len(self.legs)} legs measured")
        elif s_meas.size < dof:
            raise StepFailure(STOP_TRACKING, f"only {len(self.legs)} of {len(self.legs)} legs measured")
        return rows

    def _step(self, measurement: Measurement) -> Step:
        s_meas, valid = self.measured_flat(measurement)
        rows = self._valid_rows(s_meas, valid)
        model, s_est, valid_est = self.estimator_features(measurement, s_meas, valid)
        try:
            if model == self.model_flat:  # bound methods: equal, never identical
                T_hat, _, J = self.estimate_pose(model, s_est, rows, self.required_features)
            else:
                rows_est = None
                if valid_est is not None and not valid_est.all():
                    rows_est = np.repeat(valid_est.reshape(-1), 3)
                T_hat, _, J_est = self.estimate_pose(model, s_est, rows_est, "leg lines")
                J = self._interaction_from_estimator(J_est, T_hat)
        except KinematicsError as exc:
            # the features put the robot at (or beyond) its workspace boundary — a Type 1
            # singularity, a leg out of reach — or the model met a non-finite pose (the message of
            # kinematics.base.require_finite says which): a kinematics stop, not a tracking problem
            self._T_est = None
            raise StepFailure(STOP_KINEMATICS, f"the pose estimate left the robot's model: {exc}") from None
        M = self._neg_skew_d
        if M is not None:  # geodesic: e = s × s_d = −[s_d]× s, N = −[s_d]× J
            e = np.dot(M, s_meas)
            N = np.dot(M, J)
        else:
            e = s_meas - self._desired_flat
            N = J
        if rows is None:
            return Step(error=e, N=N, base_T_platform=T_hat)
        return Step(error=e[rows], N=N[rows], base_T_platform=T_hat)

    def _interaction_from_estimator(self, J_est: np.ndarray, T_hat: np.ndarray) -> np.ndarray:
        """The law's feature interaction (k, dof) at T̂ when the estimate fitted other features
        (default: evaluate)."""
        return self.model_flat(T_hat)[1]

    # -- the whole command in one compiled call ----------------------------------------------------
    def _fast_family_of(self, robot: ParallelRobot) -> str | None:
        """The camera model's family when :meth:`_fast_command` may serve this law (its kernel computes
        what :meth:`_step` and ``Law.compute``'s separate calls would), else None: a law or robot
        whose per-frame methods a subclass or the instance replaced takes the general path."""
        kind = self.cam_model.kind
        own: dict[str, Any] = {  # the families with a compiled D_inv of their own
            "distance": DistanceLegRobot,
            "par4": Par4Robot,
            "planar_two_leg": PlanarTwoLegRobot,
        }
        family = own.get(kind)
        if (
            family is None
            or type(robot).dinv_compiled is not family.dinv_compiled
            or "dinv_compiled" in vars(robot)
            or type(self)._step is not LegLaw._step
            or type(self).estimate_pose is not LegLaw.estimate_pose
            or type(self)._fast_command is not LegLaw._fast_command
            or any(n in vars(self) for n in ("_step", "estimate_pose", "_interaction_from_estimator"))
        ):
            return None
        return kind

    def _law_rows_of_estimator(self, model: Any) -> bool:
        """True when the law's interaction is rows of the estimator ``model``'s last evaluation, as
        :meth:`_step` takes it: the law's own features (or, :class:`LegDirectionLaw`, the direction
        rows of fitted lines) — the law kernels' layout rule (:func:`.kernels._law_tail`)."""
        return bool(model == self.model_flat)

    def _all_valid(self, n: int) -> np.ndarray:
        """(n,) bool, all True (kept per size)."""
        mask = self._mask_cache.get(n)
        if mask is None:
            mask = self._mask_cache[n] = np.ones(n, dtype=bool)
        return mask

    def _vector_mask(self, valid: np.ndarray | None, k: int) -> np.ndarray:
        """(k/3,) bool C-contiguous: the validity of each measured 3-vector (all True when None)."""
        if valid is None:
            return self._all_valid(k // 3)
        v = valid.ravel()  # a view when C-contiguous, else a C-contiguous copy
        # a read-only view (a read-only measurement) would compile another variant: a copy
        return v if v.flags.writeable else v.copy()

    def _lean_ok(self) -> bool:
        """Whether the law's :meth:`_fast_inputs` may take its shortcut for the common measurement
        (checked once, at construction): not where a subclass or the instance replaced the methods
        the shortcut stands for. Default: no shortcut."""
        return False

    def _methods_are(self, owner: type, names: Sequence[str]) -> bool:
        """``type(self)``'s methods ``names`` are ``owner``'s (or, where ``owner`` does not define them,
        what it inherits), and the instance replaced none."""
        return all(getattr(type(self), n) is getattr(owner, n) for n in names) and not any(
            n in vars(self) for n in names
        )

    def _lean_lines(self, m: Measurement, finite: FiniteArgs) -> LeanLines | None:
        """The common measurement's leg lines for the shortcuts of :meth:`_fast_inputs`: (u (3n,),
        lines (6n,) = (u_i, h_i) per leg, ok (n,) bool — both edges valid — or None when no edge
        validity is given), what ``measured_flat`` and ``_measured_lines`` give; None unless every
        leg is observed, the directions and moments are in the kernels' layout (``finite``, checked by
        :func:`_finite_args`) with the robot's shapes and the validity is a (n, 2) bool array."""
        U, H, ev = m.directions, m.moments, m.edge_valid
        if (
            not self._all_legs
            or finite is _NO_CHECK
            or U is None
            or H is None
            or U.shape != self._vectors_shape
            or H.shape != self._vectors_shape
        ):
            return None
        ok = None
        if ev is not None:
            if type(ev) is not np.ndarray or ev.dtype.char != "?" or ev.shape != self._edges_shape[:2]:
                return None
            ok = ev[:, 0] & ev[:, 1]  # np.all(edge_valid, axis=1), cheaper
        return U.ravel(), np.concatenate((U, H), axis=1).ravel(), ok

    def _fast_inputs(self, m: Measurement, finite: FiniteArgs) -> FastInputs | None:
        """The law kernel's inputs for measurement ``m``: (the estimator's feature kind, s_est (k_est,)
        and the validity of its 3-vectors (k_est/3,) bool, the law's s (k_law,) and its validity; the
        kernels' layouts: :func:`.numba_kernels.as_f64`, C-contiguous bool) —
        from :meth:`measured_flat` and :meth:`estimator_features`, as :meth:`_step`; None when
        :meth:`_step`'s estimate would not be the camera model's fused one (the general path then).
        ``finite``: :func:`_finite_args`'s arrays (:data:`_NO_CHECK` when the measurement's layout is
        another), which a subclass's shortcut may read."""
        s_meas, valid = self.measured_flat(m)
        model, s_est, valid_est = self.estimator_features(m, s_meas, valid)
        kind = self.fused_kind(model)
        if kind is None or not self._law_rows_of_estimator(model):
            return None
        vmask = self._vector_mask(valid, s_meas.size)
        s_law = as_f64(s_meas)
        if model == self.model_flat:
            return kind, s_law, vmask, s_law, vmask
        return kind, as_f64(s_est), self._vector_mask(valid_est, s_est.size), s_law, vmask

    def _fast_command(self, measurement: Measurement) -> Any:
        """``Law.compute``'s finiteness check, :meth:`_step`, D_inv(T̂) and
        :func:`.fastpath.twist_and_conds` in one call of the family's law kernel
        (:func:`.kernels.distance_law`, :func:`.kernels.par4_law`, :func:`.kernels.planar_law`), on
        the same measured features and validity; None where the kernel says a separate call would
        take a Python path (the law then runs them, from the same state: the kernel changes none)."""
        if self._fast_family is None:
            return None
        finite = _finite_args(measurement)
        if finite is None:  # another layout: the Python check
            if not measurement_finite(
                measurement.cam_T_pattern, measurement.edges, measurement.directions, measurement.moments
            ):
                return None
            finite = _NO_CHECK
        inputs = self._fast_inputs(measurement, finite)
        if inputs is None:
            return None
        kind, s_est, vmask_est, s_law, vmask_law = inputs
        res = self._call_law_kernel(kind, s_est, vmask_est, s_law, vmask_law, finite)
        if res[0] != 0:
            return None
        out = res[1]
        dof = self._axes_i64.shape[0]
        n_legs = self._n_legs_robot
        o = 19 + dof
        n_e = out.size - o - n_legs * dof
        T_hat = out[:16].reshape(4, 4)
        self._T_est = T_hat
        return (
            out[o : o + n_e],
            float(out[18 + dof]),
            T_hat,
            out[o + n_e :].reshape(n_legs, dof),
            out[16 : 16 + dof],
            float(out[16 + dof]),
            float(out[17 + dof]),
        )

    def _call_law_kernel(
        self,
        kind: LegFeatureKind,
        s_est: np.ndarray,
        vmask_est: np.ndarray,
        s_law: np.ndarray,
        vmask_law: np.ndarray,
        finite: FiniteArgs,
    ) -> tuple[int, np.ndarray]:
        """The family's law kernel from the current estimate (cold: ``initial_guess_T``)."""
        cm = self.cam_model
        k = cm._k
        T_est = self._T_est
        cold = T_est is None
        tail = (
            self._initial_guess if T_est is None else T_est,
            _KIND_CODES[kind],
            1 if cold else 0,
            max(1, self.estimator_iterations),
            float(self.max_estimate_rms),
            s_est,
            vmask_est,
            s_law,
            vmask_law,
            self._law_const,
            self._axes_i64,
            *finite,
        )
        family = self._fast_family
        if family == "distance":
            robot: Any = self.robot
            A, B = as_f64(robot.base_joints_m), as_f64(robot.platform_joints_m)
            return k.distance_law(cm._const, A, B, *tail)
        if family == "par4":
            return k.par4_law(*cm._geometry(), cm._legs_i64, cm._const, *tail)
        return k.planar_law(*cm._geometry(), cm._legs_i64, cm._const, *tail)

    def _set_law_const(self) -> None:
        """The law kernels' constants ``lc`` (:data:`.kernels.LAW_CONST_HEAD`) for the current target."""
        blocks = self._neg_skew_blocks
        k = self._desired_flat.size
        self._law_const = np.concatenate(
            [
                self.cam_model.cam_T_base.reshape(-1),
                [
                    self.cam_model.radius,
                    _ESTIMATE_MAX_STEP,
                    _CHOLESKY_COND_MAX,
                    _DIRECT_SOLVE_EIG_RATIO,
                    _DIRECT_SOLVE_EIG_RATIO,
                    _GRAM_COND_EIG_RATIO,
                    1.0 if self.geodesic else 0.0,
                ],
                self._desired_flat,
                blocks.reshape(-1) if blocks.size else np.zeros(3 * k),
            ]
        ).astype(float)

    def _warm_fast_command(self) -> None:
        """Compile (or load from numba's cache) the law kernel now, not in a control cycle: one call at
        the target on the desired features (no state changes)."""
        if self._fast_family is None:
            return
        s = as_f64(self._desired_flat.copy())
        every = self._all_valid(s.size // 3)
        T_est, self._T_est = self._T_est, None
        try:
            self._call_law_kernel(self.feature_kind, s, every, s, every, _NO_CHECK)
        finally:
            self._T_est = T_est

    def _legs_array(self, name: str, a: np.ndarray | None, shape_tail: tuple[int, ...]) -> np.ndarray:
        if a is None:
            raise StepFailure(STOP_TRACKING, f"the measurement has no {name}")
        if type(a) is not np.ndarray or a.dtype.char != "d":  # the common case skips the conversion
            a = np.asarray(a, dtype=float)
        if a.shape != (self._n_legs_robot, *shape_tail):
            raise StepFailure(
                "bad_measurement", f"{name} has shape {a.shape}, expected {(self.robot.n_legs, *shape_tail)}"
            )
        return a if self._all_legs else a[self.legs]

    def _edges_valid(self, m: Measurement) -> np.ndarray | None:
        """(legs, 2) bool validity of the observed legs' edges, or None when every edge is valid (or
        the measurement says nothing): the common case then skips the masking."""
        if m.edge_valid is None:
            return None
        v = m.edge_valid
        if type(v) is not np.ndarray or v.dtype != np.bool_:  # the common case skips the conversion
            v = np.asarray(v, dtype=bool)
        if v.shape != (self._n_legs_robot, 2):
            raise StepFailure(
                "bad_measurement", f"edge_valid has shape {v.shape}, expected {(self.robot.n_legs, 2)}"
            )
        if not self._all_legs:
            v = v[self.legs]
        # count_nonzero: the same test as v.all(), without a ufunc reduction's overhead
        return None if np.count_nonzero(v) == v.size else v


class LegDirectionLaw(LegLaw):
    """Leg-direction servoing (Andreff 2005; paper 003 eqs 24–32, paper 001 eq 26).

    e_i = u_i × u_di, N_i = −[u_di]× M_i, τ = −λ N⁺ E, q̇ = D_inv τ. Directions are taken from
    ``measurement.directions`` or, when absent, from the edges (paper 003 eq 8). Its singularities are
    those of the hidden robot (paper 003 §4.1): the monitor slows and stops there.
    """

    name = "leg-direction"
    required_features = "directions"
    vectors_per_leg = 1
    geodesic = True
    feature_kind = "directions"
    #: "auto": the pose T̂ for M_i and D_inv comes from the leg lines when the measurement has them
    #: (moments, or edges) — well posed everywhere the real robot is regular (paper 003 §4.2) — and
    #: from the directions alone (the hidden robot's forward model, ill-posed near its singularities)
    #: otherwise; "directions" forces the latter, "lines" the former.
    pose_from: str = "auto"

    def __init__(self, *args: Any, pose_from: str = "auto", **kwargs: Any) -> None:
        if pose_from not in ("auto", "lines", "directions"):
            raise ConfigError(
                "law leg-direction", "pose_from", f"expected auto, lines or directions, got {pose_from!r}"
            )
        self.pose_from = pose_from
        self._edge_lines: tuple[Measurement, np.ndarray, np.ndarray] | None = None
        super().__init__(*args, **kwargs)

    def _line_features(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.cam_model.features(T, "lines")

    def fused_kind(self, model: Any) -> LegFeatureKind | None:
        if model == self._line_features and "_line_features" not in vars(self):
            return "lines"
        return super().fused_kind(model)

    def _lean_ok(self) -> bool:
        # the directions and the lines fitted by the estimate (pose_from auto or lines, with
        # directions and moments measured): what measured_flat and estimator_features give
        return self.pose_from != "directions" and self._methods_are(
            LegDirectionLaw,
            (
                "measured_flat",
                "estimator_features",
                "_line_features",
                "model_flat",
                "fused_kind",
                "_interaction_from_estimator",
                "_law_rows_of_estimator",
            ),
        )

    def _fast_inputs(self, m: Measurement, finite: FiniteArgs) -> FastInputs | None:
        lean = self._lean_lines(m, finite) if self._lean_inputs else None
        if lean is None:
            return super()._fast_inputs(m, finite)
        u, lines, ok = lean
        n = self._n_legs_robot
        if ok is None:
            return "lines", lines, self._all_valid(2 * n), u, self._all_valid(n)
        return "lines", lines, np.repeat(ok, 2), u, ok

    def _law_rows_of_estimator(self, model: Any) -> bool:
        # fitted the lines (u, h): the direction rows of J_est (_interaction_from_estimator)
        if model == self._line_features:
            return type(self)._interaction_from_estimator is LegDirectionLaw._interaction_from_estimator
        return super()._law_rows_of_estimator(model)

    def _interaction_from_estimator(self, J_est: np.ndarray, T_hat: np.ndarray) -> np.ndarray:
        n = len(self.legs)
        if J_est.shape[0] == 6 * n:  # fitted the lines (u, h): the direction rows M_u are already there
            return J_est.reshape(n, 2, 3, -1)[:, 0].reshape(3 * n, -1)
        return super()._interaction_from_estimator(J_est, T_hat)

    def estimator_features(
        self, m: Measurement, s: np.ndarray, valid: np.ndarray | None
    ) -> tuple[Any, np.ndarray, np.ndarray | None]:
        # this frame's lines of edges-only measurements (measured_flat), taken and cleared: the law
        # keeps no reference to a past Measurement
        cached, self._edge_lines = self._edge_lines, None
        has_lines = (m.directions is not None and m.moments is not None) or m.edges is not None
        if self.pose_from == "directions" or (self.pose_from == "auto" and not has_lines):
            return super().estimator_features(m, s, valid)
        if not has_lines:
            raise StepFailure(STOP_TRACKING, "pose_from='lines' but the measurement has no moments or edges")
        # the legs whose two edges are valid: known from the directions' validity (legs, 1); the
        # lines of edges-only measurements: already computed by measured_flat for their directions
        lines = cached[1:] if cached is not None and cached[0] is m else None
        s_lines, valid_lines = _measured_lines(self, m, None if valid is None else valid[:, 0], lines)
        return self._line_features, s_lines, valid_lines

    # cond(N) of leg directions is ~5–40 over the shipped robots' workspaces (hexapod, Par4,
    # five-bar) and grows without bound at the hidden robot's singularities; paper 003's Table 1
    # targets, picked "near" one, sit at 400–600, where 1 px of noise already costs 10–40 mm.
    interaction_thresholds = (50.0, 500.0)

    def describe_features(self) -> str:
        return "leg directions"

    def measured_flat(self, m: Measurement) -> tuple[np.ndarray, np.ndarray | None]:
        edge_valid = self._edges_valid(m)
        valid = None if edge_valid is None else np.all(edge_valid, axis=1)[:, None]
        self._edge_lines = None
        if m.directions is not None:
            u = self._legs_array("directions", m.directions, (3,))
        else:
            edges = self._legs_array("directions (or edges)", m.edges, (2, 3))
            ok = None if valid is None else valid[:, 0]
            u, h = lines_from_edges(_stand_in_lost_legs(edges, ok), self.robot.leg_radius_m)
            self._edge_lines = (m, u, h)  # for the pose estimate of this frame (estimator_features)
        return u.reshape(-1), valid


class LegEdgeLaw(LegLaw):
    """Leg-edge image-based servoing (paper 001 eqs 27–38), generic over the robot families.

    e_i^j = n_i^j × n_i^j*, N_i^j = −[n_i^j*]× L_i^j, τ = −λ N⁺ e, q̇ = D_inv τ, in the camera frame
    (``Measurement.edges`` are camera-frame normals; paper 001's image-frame version eq 30 only
    re-weights the rows through K). A lost edge (``edge_valid`` False) drops its three rows.
    """

    name = "leg-edge"
    required_features = "edges"
    vectors_per_leg = 2
    geodesic = True
    feature_kind = "edges"

    # Edge normals barely move with depth: cond(N) is ~100–700 over the shipped robots' workspaces
    # with every leg seen (hexapod, Par4), more with legs hidden. Thresholds sit above that.
    interaction_thresholds = (1000.0, 10000.0)

    def describe_features(self) -> str:
        return "leg edges"

    def __init__(self, *args: Any, image_K: np.ndarray | None = None, **kwargs: Any) -> None:
        """``image_K`` (3, 3): servo the edges in that image frame (paper 001 eqs 29–33: the pixel
        frame with K, or paper 003 §2.1's conditioned pixels) instead of the camera frame."""
        if image_K is not None:
            K = np.asarray(image_K, dtype=float)
            if K.shape != (3, 3) or not np.all(np.isfinite(K)) or abs(np.linalg.det(K)) < 1e-12:
                raise ConfigError("law leg-edge", "image_K", "expected an invertible finite 3×3 matrix")
            image_K = K
        self.image_K = image_K
        super().__init__(*args, **kwargs)

    def fused_kind(self, model: Any) -> LegFeatureKind | None:
        # the camera-frame edges (no image_K) are the camera model's own: fused
        if self.image_K is None and model == self.model_flat and "model_flat" not in vars(self):
            return "edges"
        return super().fused_kind(model)

    def model_flat(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s, J = self.cam_model.features(T, "edges")
        if self.image_K is None:
            return s, J
        n, dof = len(self.legs), J.shape[-1]
        n_im, L_im = edges_to_image(self.image_K, s.reshape(n, 2, 3), J.reshape(n, 2, 3, dof))
        assert L_im is not None
        # C-contiguous float64: the layout the compiled estimate step is built for
        return np.ascontiguousarray(n_im.reshape(-1)), np.ascontiguousarray(L_im.reshape(-1, dof))

    def _lean_ok(self) -> bool:
        # the camera-frame edges: what measured_flat and fused_kind give without image_K
        return self.image_K is None and self._methods_are(
            LegEdgeLaw, ("measured_flat", "model_flat", "estimator_features", "fused_kind")
        )

    def _fast_inputs(self, m: Measurement, finite: FiniteArgs) -> FastInputs | None:
        # the common measurement (float64 edges, bool validity, the robot's shapes): measured_flat's
        # arrays without its checks and masks — the kernel applies the validity; else measured_flat
        edges, ev = m.edges, m.edge_valid
        if (
            self._lean_inputs
            and type(edges) is np.ndarray
            and edges.dtype.char == "d"
            and edges.shape == self._edges_shape
            and (
                ev is None
                or (type(ev) is np.ndarray and ev.dtype.char == "?" and ev.shape == self._edges_shape[:2])
            )
        ):
            if not self._all_legs:
                edges = edges[self.legs]
                ev = None if ev is None else ev[self.legs]
            s = as_f64(edges).ravel()  # a view (C-contiguous); ravel costs less than reshape
            vmask = self._vector_mask(ev, s.size)
            return "edges", s, vmask, s, vmask
        return super()._fast_inputs(m, finite)

    def measured_flat(self, m: Measurement) -> tuple[np.ndarray, np.ndarray | None]:
        edges = self._legs_array("edges", m.edges, (2, 3))
        valid = self._edges_valid(m)
        if self.image_K is not None:
            safe = edges if valid is None else np.where(valid[..., None], edges, np.array([1.0, 0.0, 0.0]))
            edges = edges_to_image(self.image_K, safe)[0]  # lost edges may hold zeros: a stand-in above
        return edges.reshape(-1), valid


class PluckerLineLaw(LegLaw):
    """Plücker-line servoing (paper 003 eqs 33–45): features l_i = (u_i, h_i), e = l − l_d,
    τ = M_l⁺(−λE + l̇_d) with l̇_d = 0 for a fixed target, q̇ = D_inv τ.

    M_l here is the lines' own interaction matrix from the robot model (paper 003 builds it through
    the two-line intersection formula, eq 33, which holds for two legs meeting at the end-effector
    only; the true line velocities hold for any family and number of legs and give the same
    fixed points). Lines come from ``measurement.directions``/``moments`` or from the edges.
    """

    name = "line"
    required_features = "lines"
    vectors_per_leg = 2
    geodesic = False
    feature_kind = "lines"
    max_estimate_rms = 0.05

    def describe_features(self) -> str:
        return "leg lines (Plücker coordinates)"

    def measured_flat(self, m: Measurement) -> tuple[np.ndarray, np.ndarray | None]:
        return _measured_lines(self, m)

    def _lean_ok(self) -> bool:
        return self._methods_are(
            PluckerLineLaw, ("measured_flat", "estimator_features", "model_flat", "fused_kind")
        )

    def _fast_inputs(self, m: Measurement, finite: FiniteArgs) -> FastInputs | None:
        lean = self._lean_lines(m, finite) if self._lean_inputs else None
        if lean is None:
            return super()._fast_inputs(m, finite)
        _, lines, ok = lean
        vmask = self._all_valid(2 * self._n_legs_robot) if ok is None else np.repeat(ok, 2)
        return "lines", lines, vmask, lines, vmask


_UNKNOWN: Any = object()


def _measured_lines(
    law: LegLaw,
    m: Measurement,
    ok: np.ndarray | None = _UNKNOWN,
    from_edges: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Measured leg lines, flat (6·legs,) = (u_i, h_i) per leg, and validity (legs, 2) or None when all
    are valid, from directions+moments or from the edges. ``ok``: (legs,) bool, the legs whose two
    edges are valid, or None when all are, if the caller already knows (read from ``m`` otherwise).
    ``from_edges``: (u, h) (legs, 3) each, the lines of ``m``'s edges if the caller already has them."""
    if ok is _UNKNOWN:
        edge_valid = law._edges_valid(m)
        ok = None if edge_valid is None else np.all(edge_valid, axis=1)
    if m.directions is not None and m.moments is not None:
        u = law._legs_array("directions", m.directions, (3,))
        h = law._legs_array("moments", m.moments, (3,))
    elif from_edges is not None:
        u, h = from_edges
    else:
        edges = law._legs_array("lines (directions and moments, or edges)", m.edges, (2, 3))
        u, h = lines_from_edges(_stand_in_lost_legs(edges, ok), law.robot.leg_radius_m)
    return np.concatenate([u, h], axis=1).reshape(-1), None if ok is None else np.stack([ok, ok], axis=1)


# Two unit normals 90° apart: finite lines (u = ẑ), whatever the leg radius.
_STAND_IN_EDGES = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def _stand_in_lost_legs(edges: np.ndarray, ok: np.ndarray | None) -> np.ndarray:
    """``edges`` (legs, 2, 3) with the lost legs' (``ok`` (legs,) False; None: none lost) replaced by a
    finite stand-in, masked later by the validity: the tracker zeroes lost edges, and lines from
    zero normals are NaN — which the law's block-diagonal products would spread to every row."""
    return edges if ok is None else np.where(ok[:, None, None], edges, _STAND_IN_EDGES)
