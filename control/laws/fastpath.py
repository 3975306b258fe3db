"""Fused per-frame kernels of the laws: the same mathematics as :mod:`.interaction` and :mod:`.base`,
written with few numpy calls on small arrays (issue 11: each law step ≤ 100 µs).

A law step works on a handful of 3-vectors per leg, where numpy's per-call overhead (≈1 µs, far more
for ``np.cross``, ``np.linalg.*`` wrappers or ``np.stack``) dominates the arithmetic. So the per-frame
arithmetic runs in a few small compiled kernels (:mod:`.kernels`, numba through :mod:`jointfree.numba_kernels`, compiled once per machine where a cache
directory is writable):

- each family's kernel evaluates the leg lines, and the laws' features on them (directions, lines,
  limb edges), straight in the camera frame in one pass (:meth:`CameraLegModel.features`), from the
  pose and the robot's geometry (the Par4's IKM and the planar robots' leg state compiled in
  :mod:`jointfree.control.kinematics.model_kernels`, as is every family's D_inv); a leg law's whole
  command — the pose estimate, the error and interaction, D_inv, the twist and the monitor's two
  condition numbers — is one call per frame (``LegLaw._fast_command``), the separate calls
  (:meth:`CameraLegModel.gn_iteration`, :func:`twist_and_conds`) its general path;
- the least-squares twist N⁺e by the normal equations — cond(N) from the eigenvalues of NᵀN
  (LAPACK's ``dsyevd``), the solve by Cholesky when those show NᵀN well conditioned; the pose
  estimate's Gauss–Newton step by Cholesky when NᵀN is provably far from rank deficient, fused with
  the closed-form SE(3) exponential; two DOF in closed form; the monitor's cond(D_inv) from the
  eigenvalues of DᵀD;
- where those tests fail (near rank deficiency or a singularity, where the monitor is about to act)
  the kernels say so and the paths here run: the eigen-decomposition (``dsyevd`` through
  ``scipy.linalg.lapack``, as ``numpy.linalg.eigh``), the singular values (``dgesdd``).

``hil_tests/test_laws_fast_path_equivalence.py`` checks every law against a straightforward
implementation (per-leg loops, ``numpy.linalg.pinv``) to ~1e-9 relative, and
``hil_tests/test_laws_speed_paths_kernels.py`` and ``hil_tests/test_laws_kernels.py`` the kernels one
by one.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np
from scipy.linalg import lapack

from jointfree.control.kinematics.base import ParallelRobot, pack, require_finite
from jointfree.control.kinematics.distance_leg import DistanceLegRobot
from jointfree.control.kinematics.par4 import ROD_CHAINS, Par4Robot
from jointfree.control.kinematics.planar_two_leg import PlanarTwoLegRobot
from jointfree.errors import KinematicsError
from jointfree.numba_kernels import as_f64, as_i64, lazy_module
from jointfree.vision.lines import cross_rows

# Levi-Civita ε_ijk: [a]×_ik = ε_ijk a_j (one matmul).
EPS3 = np.zeros((3, 3, 3))
EPS3[0, 1, 2] = EPS3[1, 2, 0] = EPS3[2, 0, 1] = 1.0
EPS3[0, 2, 1] = EPS3[2, 1, 0] = EPS3[1, 0, 2] = -1.0
# [a]× flattened row-major = a @ _SKEW9: (…, 3) → (…, 9)
_SKEW9 = np.ascontiguousarray(np.transpose(EPS3, (1, 0, 2)).reshape(3, 9))
_I3 = np.eye(3)
# Cholesky is used for a Gauss–Newton step only when cond(NᵀN) ≤ this bound, proven below; the
# pseudo-inverse drops directions under 1e-12 of the largest eigenvalue, far beyond it.
_CHOLESKY_COND_MAX = 1e10


def skew(a: np.ndarray) -> np.ndarray:
    """[a]× (..., 3, 3) of row-stacked 3-vectors a (..., 3)."""
    return (a @ _SKEW9).reshape(*a.shape[:-1], 3, 3)


# -- small linear algebra -----------------------------------------------------------------------
# The normal equations NᵀN x = Nᵀe are solved directly (Cholesky; closed form for two DOF) when the
# eigenvalues of NᵀN show them well conditioned: λmin > 1e-6 λmax, i.e. cond(N) < 1000. Then the
# rank cut of the pseudo-inverse (1e-12) cannot apply, and the solve agrees with the eigen path (and
# with pinv) to ≈ cond(NᵀN)·ε ≤ 1e-10. Below it — near a singularity, where the monitor is about to
# stop the law — the eigen path of the original implementation runs, unchanged.
_DIRECT_SOLVE_EIG_RATIO = 1e-6


def _eig_solve(N: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, float]:
    """N⁺e through the eigen-decomposition of NᵀN (``dsyevd``, as numpy.linalg.eigh), rank-deficient
    directions (eigenvalue ≤ 1e-12 of the largest) left out; and cond(N)."""
    w, V, _ = lapack.dsyevd(np.dot(N.T, N), lower=1)
    wmax = float(w[-1])
    if not wmax > 0:
        return np.zeros(N.shape[1]), math.inf
    wmin = float(w[0])
    cond = math.sqrt(wmax / wmin) if wmin > 0 else math.inf
    g = np.dot(V.T, np.dot(e, N))
    if wmin > 1e-12 * wmax:
        return np.dot(V, g / w), cond
    keep = w > 1e-12 * wmax
    return np.dot(V, np.where(keep, g / np.where(keep, w, 1.0), 0.0)), cond


def lsq_twist(N: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, float]:
    """(N⁺e (dof,), cond(N)) for N (k, dof): the normal equations NᵀN x = Nᵀe, rank-deficient
    directions (eigenvalue ≤ 1e-12 of the largest) left out as a pseudo-inverse would (base.solve_twist).

    cond(N) = √(λmax/λmin) from the eigenvalues of NᵀN (``dsyevd`` without vectors; two columns:
    closed form); the solve is Cholesky when they show NᵀN well conditioned (compiled:
    :func:`.kernels.lsq_solve`), the eigen path otherwise."""
    k = kernels()
    status, x, cond = k.lsq_solve(_f64(N), _f64(e), _DIRECT_SOLVE_EIG_RATIO)
    return (x, cond) if status == k.OK else _eig_solve(N, e)


def gn_step(J: np.ndarray, r: np.ndarray) -> np.ndarray:
    """J⁺r (dof,) for J (k, dof), as :func:`lsq_twist` without the condition number.

    NᵀN = UᵀU by Cholesky; with λmax ≤ trace = ‖U‖_F² and 1/λmin = ‖U⁻¹‖₂² ≤ ‖U⁻¹‖_F², the
    pseudo-inverse's rank cut (1e-12) provably cannot apply when ‖U‖_F²·‖U⁻¹‖_F² ≤ 1e10 — then the
    normal-equation solution is the pseudo-inverse's (to rounding). Otherwise, or if Cholesky fails: the
    eigen path. Two DOF: the closed form of :func:`lsq_twist`. Compiled: :func:`.kernels.gn_solve`."""
    k = kernels()
    status, x = k.gn_solve(_f64(J), _f64(r), _CHOLESKY_COND_MAX, _DIRECT_SOLVE_EIG_RATIO)
    return x if status == k.OK else _eig_solve(J, r)[0]


#: :mod:`.kernels`, imported on first use (:func:`jointfree.numba_kernels.lazy_module`: importing
#: numba costs ≈0.25 s CPU, which the tools and drivers that import the laws never pay); every law
#: uses it (the monitor's cond, the twist), the leg laws for their camera model too
kernels = lazy_module("jointfree.control.laws.kernels")

#: the kernels' one array layout (C-contiguous, writable float64): see :func:`.numba_kernels.as_f64`
_f64 = as_f64


def square_solve(N: np.ndarray, e: np.ndarray, *, gram: bool = False) -> tuple[np.ndarray, float]:
    """(N⁻¹e, cond(N)) for a square N (zeros and inf when singular), as base.solve_twist(square=True).
    ``gram``: cond(N) by :func:`gram_cond` (the law's monitor) instead of the singular values."""
    return _lu_solve(N, e, gram_cond(N) if gram else matrix_cond(N))


def _lu_solve(N: np.ndarray, e: np.ndarray, cond: float) -> tuple[np.ndarray, float]:
    """:func:`square_solve` given cond(N): zeros and ``cond`` when it is not finite, zeros and inf
    when LU finds N singular, else (N⁻¹e, cond)."""
    if not math.isfinite(cond):
        return np.zeros(N.shape[1]), cond
    _, _, x, info = lapack.dgesv(N, e)
    if info != 0:
        return np.zeros(N.shape[1]), math.inf
    return x, cond


def twist_and_conds(
    N: np.ndarray, e: np.ndarray, D: np.ndarray, *, square: bool = False
) -> tuple[np.ndarray, float, float]:
    """(N⁺e (dof,), cond(N), cond(D)): :func:`.base.solve_twist` and :func:`gram_cond` of D_inv, with
    the same results; the leg laws' least squares in one compiled call (:func:`.kernels.lsq_and_cond`),
    each fallback path as in those functions. ``square``: the pose law's N (:func:`square_solve`)."""
    if square:
        x, cond_n = square_solve(N, e, gram=True)
        return x, cond_n, gram_cond(D)
    k = kernels()
    status, x, cond_n, st_d, cond_d = k.lsq_and_cond(
        _f64(N), _f64(e), _f64(D), _DIRECT_SOLVE_EIG_RATIO, _GRAM_COND_EIG_RATIO
    )
    if status != k.OK:
        x, cond_n = _eig_solve(N, e)
    if st_d != k.OK:
        cond_d = matrix_cond(D)
    return x, cond_n, cond_d


def matrix_cond(D: np.ndarray) -> float:
    """Condition number σmax/σmin of a (n, m) matrix from its singular values (inf when rank deficient)."""
    _, sv, _, info = lapack.dgesdd(D, compute_uv=0)
    if info != 0:  # LAPACK did not converge: the numpy wrapper's answer (raises like numpy does)
        sv = np.linalg.svd(D, compute_uv=False)
    return float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf


# The monitor's condition numbers from the eigenvalues of DᵀD: their relative error is ≈ ε·cond(D)²,
# ≤ 1e-11 while cond(D) < 300 (λmin > 1e-5 λmax). Beyond that (a robot near a singularity, where
# the monitor acts) the singular values are computed (``dgesdd``), exactly as :func:`matrix_cond`.
_GRAM_COND_EIG_RATIO = 1e-5


def gram_cond(D: np.ndarray) -> float:
    """cond(D) of a (n, m) matrix, n ≥ m, as :func:`matrix_cond` to ≲ 1e-11 relative, cheaper: from
    the eigenvalues of the small DᵀD (two columns: closed form; compiled: :func:`.kernels.gram_cond`),
    the singular values when ill-conditioned."""
    k = kernels()
    status, cond = k.gram_cond(_f64(D), _GRAM_COND_EIG_RATIO)
    return cond if status == k.OK else matrix_cond(D)


# -- rigid motions --------------------------------------------------------------------------------


def move(T: np.ndarray, step: np.ndarray, axes: Sequence[int] | np.ndarray) -> np.ndarray:
    """T·exp(ν̂) for a reduced twist ``step`` over ``axes`` (closed form, as interaction.se3_exp_fast;
    compiled: :func:`.kernels.se3_move`)."""
    return kernels().se3_move(_f64(T), _f64(step), as_i64(axes))


#: the pose estimate's damping: a Gauss–Newton step longer than this (m and rad of the reduced
#: twist) is scaled down to it — keeps a cold start from jumping to another assembly mode
_ESTIMATE_MAX_STEP = 0.1


def gn_move(
    T: np.ndarray, J: np.ndarray, r: np.ndarray, axes: np.ndarray, max_norm: float = _ESTIMATE_MAX_STEP
) -> tuple[np.ndarray, float]:
    """One damped Gauss–Newton step of the pose estimate: (T·exp(ν̂) (4, 4), ‖ν‖) with ν = J⁺r (dof,)
    scaled down to ``max_norm`` when longer.

    Compiled (:func:`.kernels.gn_move`: Cholesky where NᵀN is provably far from rank deficient, see
    :func:`gn_step`); otherwise the pseudo-inverse's eigen path (:func:`_eig_solve`, numpy/LAPACK)
    and the compiled exponential (:func:`.kernels.se3_move`, warmed by :func:`warm_gn_move`).

    Args (the kernels' layout, C-contiguous writable float64 — :func:`.numba_kernels.as_f64` — which
    the caller guarantees: this runs two or three times a control cycle, and the layout checks would
    cost ≈1 µs a call; any other layout still gives the right answer, after a second compile):
        T: (4, 4) the current estimate, base frame. J: (k, dof) the features' interaction. r: (k,)
            the residual s_meas − s(T). axes: (dof,) int64 twist axes (``as_i64(robot.twist_axes)``).
    """
    k = kernels()
    status, T_next, norm = k.gn_move(T, J, r, axes, max_norm, _CHOLESKY_COND_MAX, _DIRECT_SOLVE_EIG_RATIO)
    if status == k.OK:
        return T_next, norm
    step = _eig_solve(J, r)[0]  # near rank deficiency: the kernel's own test already failed
    norm = math.sqrt(float(np.dot(step, step)))
    if norm > max_norm:
        step = step * (max_norm / norm)
    return k.se3_move(T, step, axes), norm


def warm_gn_move(T: np.ndarray, J: np.ndarray, r: np.ndarray, axes: np.ndarray) -> None:
    """Compile (or load from numba's cache) both paths of :func:`gn_move` now — the fused kernel and
    the fallback's exponential — so that neither costs a compile or a cache load (20–30 ms) inside a
    control cycle."""
    k = kernels()
    Tc = _f64(T)
    k.gn_move(Tc, _f64(J), _f64(r), axes, _ESTIMATE_MAX_STEP, _CHOLESKY_COND_MAX, _DIRECT_SOLVE_EIG_RATIO)
    k.se3_move(Tc, np.zeros(axes.shape[0]), axes)


# -- legs in the camera frame ---------------------------------------------------------------------

#: what :meth:`CameraLegModel.features` evaluates
LegFeatureKind = Literal["directions", "lines", "edges"]


class CameraLegModel:
    """The observed legs as camera-frame Plücker lines (u, h) and their interaction matrices (M_u, M_h)
    for a mobile-frame twist over ``robot.twist_axes`` — :meth:`.interaction.LineModel.jacobians`
    followed by :func:`.interaction.transform_lines`/``transform_line_jacobians``, fused — and the
    laws' features built on them (:meth:`features`).

    Per family, one compiled kernel (:mod:`.kernels`) computes the lines, their interaction and the
    requested features straight in the camera frame, with per-leg constants built here once, from the
    pose: the distance legs' vectors, the Par4's IKM and the planar robots' leg state compiled too
    (:mod:`jointfree.control.kinematics.model_kernels`, reading the robot's geometry at the call; where
    they fail, the Python models — ``Par4Robot.chains``, ``PlanarTwoLegRobot.leg_state`` — run and
    raise). :meth:`gn_iteration` is one step of the pose estimate on the evaluation. Other
    families: :class:`.interaction.LineModel`, transformed with numpy.

    Args:
        robot: the law's model. cam_T_base: (4, 4) fixed camera. legs: observed leg indices.
    """

    def __init__(self, robot: ParallelRobot, cam_T_base: np.ndarray, legs: np.ndarray) -> None:
        from jointfree.control.laws.interaction import LineModel

        self._k = kernels()
        self.robot = robot
        self.legs = np.asarray(legs)
        self.n = len(self.legs)
        self.all_legs = bool(self.n == robot.n_legs and np.all(self.legs == np.arange(robot.n_legs)))
        self.cam_T_base = np.array(cam_T_base, dtype=float)
        self.R_cb = np.ascontiguousarray(self.cam_T_base[:3, :3])
        self.t_cb = self.cam_T_base[:3, 3].copy()
        self.axes = list(robot.twist_axes)
        self.dof = len(self.axes)
        self.radius = float(robot.leg_radius_m)
        self.kind = "generic"
        self._generic = LineModel(robot)
        self._legs_list = self.legs.tolist()
        self._legs_i64 = as_i64(self.legs)
        idx = self.legs
        if isinstance(robot, DistanceLegRobot):
            self.kind = "distance"
            b = np.asarray(robot.platform_joints_m[idx], dtype=float)
            A_c = robot.base_joints_m[idx] @ self.R_cb.T + self.t_cb  # fixed joints, camera frame
            # Ḃ_i = R (v + ω × b_i): G_i = [I, −[b_i]×] over the controlled axes, (legs, 3, dof), and
            # [u̇; ḣ] = Q_i u̇ with Q_i = [I; [A_i]×] (h = A × u, A fixed), (legs, 6, 3); one array
            # per leg for the kernel (:func:`.kernels.distance_features`)
            G = np.concatenate([np.broadcast_to(_I3, (self.n, 3, 3)), -skew(b)], axis=2)[:, :, self.axes]
            Q = np.concatenate([np.broadcast_to(_I3, (self.n, 3, 3)), skew(A_c)], axis=1)
            self._const = np.ascontiguousarray(
                np.concatenate([b, A_c, Q.reshape(self.n, 18), G.reshape(self.n, 3 * self.dof)], axis=1)
            )
        elif isinstance(robot, Par4Robot):
            self.kind = "par4"
            # the pose kernels' geometry arguments, read at every call
            self._geometry: Callable[[], tuple[Any, ...]] = robot.kernel_geometry
            R, t = self.R_cb, self.t_cb
            radial = robot.radial()
            half = 0.5 * robot.forearm_width_m * robot.motor_axes()
            # camera frame: A¹_1i = R_cb(A_0i − H/2 z_p0i) + t_cb + l R_cb x_p0i, with
            # R_cb x_p0i = cos q (R_cb r̂_i) − sin q (R_cb ẑ): the constant parts, per observed chain
            const = [
                *R.ravel().tolist(),
                *(robot.arm_length_m * R[:, 2]).tolist(),
                1.0 / robot.amplification,
                1.0 / robot.forearm_length_m,
                0.0,
                0.0,
            ]
            for i in self._legs_list:
                const += [
                    1.0 if i in ROD_CHAINS else 0.0,
                    *(R @ (robot.motor_points_m[i] - half[i]) + t).tolist(),
                    *(robot.arm_length_m * (R @ radial[i])).tolist(),
                ]
            self._const = np.array(const)
        elif isinstance(robot, PlanarTwoLegRobot):
            self.kind = "planar_two_leg"
            self._geometry = robot.kernel_geometry
            self._const = np.array([*self.R_cb[:, :2].ravel().tolist(), *self.t_cb.tolist()])
        # compile (or load from numba's cache) now, not on the first control cycle
        with contextlib.suppress(KinematicsError):  # a camera on a leg's axis at home: the law tells
            self.features(robot.home_T, "edges")

    # -- the laws' features ------------------------------------------------------------------------
    def features(self, T: np.ndarray, kind: LegFeatureKind) -> tuple[np.ndarray, np.ndarray]:
        """(s (k,), J (k, dof)) at pose T, camera frame, rows leg-major: ``directions`` u_i (k = 3·legs),
        ``lines`` (u_i, h_i) (k = 6·legs), ``edges`` (n¹_i, n²_i) of the legs' cylinders (k = 6·legs)."""
        return self._evaluate(T, self._k.KIND_CODES[kind])

    def jacobians(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(u (legs, 3), h (legs, 3), M_u (legs, 3, dof), M_h (legs, 3, dof)) at T, camera frame."""
        s, J = self._evaluate(T, self._k.KIND_CODES["lines"])
        uh = s.reshape(self.n, 6)
        J_lines = J.reshape(self.n, 6, self.dof)
        return uh[:, :3], uh[:, 3:], J_lines[:, :3], J_lines[:, 3:]

    def gn_iteration(
        self, T: np.ndarray, kind: LegFeatureKind, target: np.ndarray, axes: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
        """One iteration of the pose estimate on every feature: (s (k,), J (k, dof)) = :meth:`features`
        at T, r = target − s, and :func:`gn_move`'s (T·exp(ν̂), ‖ν‖) — (s, J, r, T_next, norm).
        ``target`` (k,) C-contiguous float64; ``axes`` (dof,) int64. Raises the model's
        KinematicsError as :meth:`features`.

        The leg laws' general path (``LegLaw.estimate_pose``): the common frame runs the law kernels
        (``LegLaw._fast_command``), which fuse this loop with the rest of the command."""
        Tc = _f64(T)
        s, J = self._evaluate(Tc, self._k.KIND_CODES[kind])
        r = target - s
        T_next, norm = gn_move(Tc, J, r, axes)
        return s, J, r, T_next, norm

    # -- per family ----------------------------------------------------------------------------------
    def _evaluate(self, T: np.ndarray, code: int) -> tuple[np.ndarray, np.ndarray]:
        """The kernel of the family for feature ``code``; raises the model's KinematicsError."""
        k = self._k
        if self.kind == "distance":
            status, s, J = k.distance_features(self.cam_T_base, _f64(T), self._const, self.radius, code)
        elif self.kind == "par4":
            status, s, J = k.par4_pose_features(
                _f64(T), *self._geometry(), self._legs_i64, self._const, self.radius, code
            )
            if status == k.MODEL_FAILED:  # the Python model raises, with its message
                status, s, J = k.par4_features(self._par4_state(T), self._const, self.radius, code)
        elif self.kind == "planar_two_leg":
            status, s, J = k.planar_pose_features(
                _f64(T), *self._geometry(), self._legs_i64, self._const, self.radius, code
            )
            if status == k.MODEL_FAILED:  # the Python model raises, with its message
                status, s, J = k.planar_features(self._planar_state(T), self._const, self.radius, code)
        else:
            uh, J_lines = self._generic_lines(T)
            status, s, J = k.lines_features(uh, J_lines, self.radius, code)
        if status != k.OK:
            self._raise(status, T)
        return s, J

    def _raise(self, status: int, T: np.ndarray) -> None:
        """The KinematicsError of a kernel's failure ``status`` (the messages of the Python models)."""
        k, name = self._k, self.robot.name
        if status == k.BAD_LEG_LENGTH:  # NaN too: every pose entry reaches every leg's length
            require_finite(name, "pose", T[:3].ravel().tolist())
            raise KinematicsError(f"{name}: a leg has zero (or overflowing) length")
        if status == k.NO_LIMB_EDGES:
            raise KinematicsError("a leg axis passes within one radius of the camera centre: no limb edges")
        if status == k.SERIAL_SINGULAR:
            raise KinematicsError(f"{name}: serial singularity (a forearm is aligned with its arm)")
        raise KinematicsError(f"{name}: Type 1 singularity, D_inv undefined")

    def _par4_state(self, T: np.ndarray) -> np.ndarray:
        """:func:`.kernels.par4_features`'s ``state`` from ``Par4Robot.chains`` (the IKM, eq 40): the
        reference of :func:`.kernels.par4_pose_features`, and the path that raises where it fails."""
        st = self.robot.chains(T)  # type: ignore[attr-defined]  # kind "par4", set at construction
        (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = st.rotation
        vals = [m00, m01, m02, m10, m11, m12, m20, m21, m22, st.rod[0], st.rod[1]]
        arms = st.arms
        for i in self._legs_list:
            arm = arms[i]
            vals += (arm.cos_q, arm.sin_q, *arm.p)
        return pack(vals)

    def _planar_state(self, T: np.ndarray) -> np.ndarray:
        """:func:`.kernels.planar_features`'s ``state`` from ``PlanarTwoLegRobot.leg_state``: the
        reference of :func:`.kernels.planar_pose_features`, and the path that raises where it fails."""
        _, legs, cx, cy = self.robot.leg_state(T)  # type: ignore[attr-defined]  # kind set at construction
        (m00, m01), (m10, m11) = T[:2, :2].tolist()
        vals = [cx, cy, m00, m01, m10, m11]
        for i in self._legs_list:
            vals += legs[i]
        return pack(vals)

    def _generic_lines(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u_i, h_i) (legs, 6) and [M_u; M_h] (legs, 6, dof), camera frame, from :class:`LineModel`."""
        u, h, Mu, Mh = self._generic.jacobians(T)
        if not self.all_legs:
            u, h, Mu, Mh = u[self.legs], h[self.legs], Mu[self.legs], Mh[self.legs]
        R, t = self.R_cb, self.t_cb
        u_c = u @ R.T
        Mu_c = np.matmul(R, Mu)
        h_c = h @ R.T + cross_rows(t, u_c)
        Mh_c = np.matmul(R, Mh) + np.matmul(skew(t), Mu_c)
        return np.concatenate([u_c, h_c], axis=1), np.concatenate([Mu_c, Mh_c], axis=1)


def edge_model(
    u: np.ndarray, h: np.ndarray, radius: float, Mu: np.ndarray, Mh: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(edges (k, 2, 3), L (k, 2, 3, dof)): limb-edge normals (paper 003 eqs 6–7) and ṅ = L τ,
    camera frame — :func:`.interaction.edge_jacobians`, through the laws' compiled edge kernel
    (:func:`.kernels.lines_features`).

    No law calls this (they get the edges fused in :meth:`CameraLegModel.features`): it is kept for
    the equivalence tests (test_laws_fast_path_equivalence.py, test_laws_speed_paths_kernels.py),
    which check the edge kernel on its own against ``edge_jacobians``."""
    km = kernels()
    k, dof = u.shape[0], Mu.shape[-1]
    uh = np.concatenate([u, h], axis=1).astype(float)
    J_lines = np.concatenate([Mu, Mh], axis=1).astype(float)
    status, s, L = km.lines_features(uh, J_lines, float(radius), km.KIND_CODES["edges"])
    if status != km.OK:
        raise KinematicsError("a leg axis passes within one radius of the camera centre: no limb edges")
    return s.reshape(k, 2, 3), L.reshape(k, 2, 3, dof)


def measurement_finite(*arrays: np.ndarray | None) -> bool:
    """True when every given array is finite: Σ a² (one ``vdot``) is NaN or inf as soon as one entry is
    (its terms are ≥ 0: no inf − inf); an overflowing sum of finite entries is re-checked entry-wise."""
    for a in arrays:
        if a is None:
            continue
        arr = a if isinstance(a, np.ndarray) else np.asarray(a, dtype=float)
        if not math.isfinite(np.vdot(arr, arr)) and not bool(np.all(np.isfinite(arr))):
            return False
    return True
