"""Fused per-frame kernels of the laws: the same mathematics as :mod:`.interaction` and :mod:`.base`,
written with few numpy calls on small arrays (issue 11: each law step ≤ 100 µs).

A law step works on a handful of 3-vectors per leg, where numpy's per-call overhead (≈1 µs, far more
for ``np.cross``, ``np.linalg.*`` wrappers or ``np.stack``) dominates the arithmetic. So here:

- per-leg numbers are computed on Python floats and packed into one array per evaluation
  (:func:`jointfree.control.kinematics.base.pack`: ``np.array`` of a list costs ≈ 40 ns per element);
  the (legs, 6, dof) products are a few batched matmuls with per-leg constants built at construction;
- each family's kernel evaluates the leg lines, and the laws' features on them (directions, lines,
  limb edges), straight in the camera frame in one pass (:meth:`CameraLegModel.features`);
- linear algebra calls LAPACK directly (``scipy.linalg.lapack``): the least-squares twist N⁺e by the
  normal equations — cond(N) from the eigenvalues of NᵀN (``dsyevd``), the solve by Cholesky when those
  show NᵀN well conditioned, the eigen-decomposition (``dsyevd``, as ``numpy.linalg.eigh``) otherwise;
  Gauss–Newton steps by Cholesky when NᵀN is provably far from rank deficient; two DOF in closed form;
  the monitor's cond(D_inv) from the eigenvalues of DᵀD, the singular values (``dgesdd``) near a
  singularity;
- SE(3) exponentials are closed form on Python floats.

``hil_tests/test_laws_fast_path_equivalence.py`` checks every law against a straightforward
implementation (per-leg loops, ``numpy.linalg.pinv``) to ~1e-9 relative, and
``hil_tests/test_laws_speed_paths_kernels.py`` the kernels one by one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numpy as np
from scipy.linalg import lapack

from jointfree.control.kinematics.base import ParallelRobot, pack, require_finite
from jointfree.control.kinematics.distance_leg import DistanceLegRobot
from jointfree.control.kinematics.par4 import ROD_CHAINS, Par4Robot
from jointfree.control.kinematics.planar_two_leg import PlanarTwoLegRobot
from jointfree.errors import KinematicsError
from jointfree.vision.lines import cross3, cross_rows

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


def _gram2(N: np.ndarray, eig_ratio: float) -> tuple[float, float, float, float, float] | None:
    """Two columns: (cond(N), p, r, s, det) of NᵀN = [[p, r], [r, s]] in closed form — λmax =
    (p+s)/2 + √(((p−s)/2)² + r²), λmin = det/λmax (no cancellation), cond(N) = √(λmax/λmin) =
    λmax/√det — or None unless λmin > ``eig_ratio``·λmax (then the caller takes its exact path)."""
    (p, r), (_, s) = np.dot(N.T, N).tolist()
    lmax = 0.5 * (p + s) + math.hypot(0.5 * (p - s), r)
    det = p * s - r * r
    if not (lmax > 0 and det > eig_ratio * lmax * lmax):
        return None
    return lmax / math.sqrt(det), p, r, s, det


def _solve2(N: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, float] | None:
    """Two columns: (N⁺e, cond(N)) by Cramer's rule on NᵀN (:func:`_gram2`), or None when not well
    conditioned (see above)."""
    g = _gram2(N, _DIRECT_SOLVE_EIG_RATIO)
    if g is None:
        return None
    cond, p, r, s, det = g
    b0, b1 = np.dot(e, N).tolist()
    return pack(((s * b0 - r * b1) / det, (p * b1 - r * b0) / det)), cond


def lsq_twist(N: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, float]:
    """(N⁺e (dof,), cond(N)) for N (k, dof): the normal equations NᵀN x = Nᵀe, rank-deficient
    directions (eigenvalue ≤ 1e-12 of the largest) left out as a pseudo-inverse would (base.solve_twist).

    cond(N) = √(λmax/λmin) from the eigenvalues of NᵀN (``dsyevd`` without vectors); the solve is
    Cholesky (``dposv``) when they show NᵀN well conditioned, the eigen path otherwise."""
    if N.shape[1] == 2:
        out = _solve2(N, e)
        return out if out is not None else _eig_solve(N, e)
    A = np.dot(N.T, N)
    w = lapack.dsyevd(A, compute_v=0, lower=1)[0]
    wmax, wmin = float(w[-1]), float(w[0])
    if wmax > 0 and wmin > _DIRECT_SOLVE_EIG_RATIO * wmax:
        _, x, info = lapack.dposv(A, np.dot(e, N))
        if info == 0:
            return x, math.sqrt(wmax / wmin)
    return _eig_solve(N, e)


def gn_step(J: np.ndarray, r: np.ndarray) -> np.ndarray:
    """J⁺r (dof,) for J (k, dof), as :func:`lsq_twist` without the condition number.

    NᵀN = UᵀU by Cholesky; with λmax ≤ trace = ‖U‖_F² and 1/λmin = ‖U⁻¹‖₂² ≤ ‖U⁻¹‖_F², the
    pseudo-inverse's rank cut (1e-12) provably cannot apply when ‖U‖_F²·‖U⁻¹‖_F² ≤ 1e10 — then the
    normal-equation solution is the pseudo-inverse's (to rounding). Otherwise, or if Cholesky fails: the
    eigen path. Two DOF: the closed form of :func:`lsq_twist`."""
    if J.shape[1] == 2:
        out = _solve2(J, r)
        return out[0] if out is not None else _eig_solve(J, r)[0]
    U, info = lapack.dpotrf(np.dot(J.T, J))
    if info == 0:
        Ui, info = lapack.dtrtri(U)
        if info == 0 and float(np.vdot(U, U)) * float(np.vdot(Ui, Ui)) <= _CHOLESKY_COND_MAX:
            return lapack.dpotrs(U, np.dot(r, J))[0]
    return _eig_solve(J, r)[0]


def square_solve(N: np.ndarray, e: np.ndarray, *, gram: bool = False) -> tuple[np.ndarray, float]:
    """(N⁻¹e, cond(N)) for a square N (zeros and inf when singular), as base.solve_twist(square=True).
    ``gram``: cond(N) by :func:`gram_cond` (the law's monitor) instead of the singular values."""
    cond = gram_cond(N) if gram else matrix_cond(N)
    if not math.isfinite(cond):
        return np.zeros(N.shape[1]), cond
    _, _, x, info = lapack.dgesv(N, e)
    if info != 0:
        return np.zeros(N.shape[1]), math.inf
    return x, cond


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
    the eigenvalues of the small DᵀD (two columns: closed form), the singular values when ill-conditioned."""
    if D.shape[1] == 2:
        g = _gram2(D, _GRAM_COND_EIG_RATIO)
        return g[0] if g is not None else matrix_cond(D)
    w = lapack.dsyevd(np.dot(D.T, D), compute_v=0, lower=1)[0]
    wmax, wmin = float(w[-1]), float(w[0])
    if wmax > 0 and wmin > _GRAM_COND_EIG_RATIO * wmax:
        return math.sqrt(wmax / wmin)
    return matrix_cond(D)


# -- rigid motions --------------------------------------------------------------------------------


def move(T: np.ndarray, step: np.ndarray, axes: Sequence[int]) -> np.ndarray:
    """T·exp(ν̂) for a reduced twist ``step`` over ``axes`` (closed form, as interaction.se3_exp_fast)."""
    x = [0.0] * 6
    for k, v in zip(axes, step.tolist()):
        x[k] = v
    v0, v1, v2, w0, w1, w2 = x
    if w0 == 0.0 and w1 == 0.0 and w2 == 0.0:  # a translation (planar robots): T·E = [R, R v + t]
        (p00, p01, p02, p03), (p10, p11, p12, p13), (p20, p21, p22, p23), _ = T.tolist()
        return pack(
            (
                p00, p01, p02, p00 * v0 + p01 * v1 + p02 * v2 + p03,
                p10, p11, p12, p10 * v0 + p11 * v1 + p12 * v2 + p13,
                p20, p21, p22, p20 * v0 + p21 * v1 + p22 * v2 + p23,
                0.0, 0.0, 0.0, 1.0,
            ),
            (4, 4),
        )  # fmt: skip
    th2 = w0 * w0 + w1 * w1 + w2 * w2
    if th2 < 1e-16:
        A, B, C = 1.0, 0.5, 1.0 / 6.0
    else:
        th = math.sqrt(th2)
        sn = math.sin(th)
        A = sn / th
        B = (1.0 - math.cos(th)) / th2
        C = (th - sn) / (th2 * th)
    # W² = w wᵀ − θ² I
    s00, s11, s22 = w0 * w0 - th2, w1 * w1 - th2, w2 * w2 - th2
    s01, s02, s12 = w0 * w1, w0 * w2, w1 * w2
    r00, r01, r02 = 1.0 + B * s00, -A * w2 + B * s01, A * w1 + B * s02
    r10, r11, r12 = A * w2 + B * s01, 1.0 + B * s11, -A * w0 + B * s12
    r20, r21, r22 = -A * w1 + B * s02, A * w0 + B * s12, 1.0 + B * s22
    # V v with V = I + B W + C W²
    t0 = (1.0 + C * s00) * v0 + (-B * w2 + C * s01) * v1 + (B * w1 + C * s02) * v2
    t1 = (B * w2 + C * s01) * v0 + (1.0 + C * s11) * v1 + (-B * w0 + C * s12) * v2
    t2 = (-B * w1 + C * s02) * v0 + (B * w0 + C * s12) * v1 + (1.0 + C * s22) * v2
    # T·E on Python floats (the last row of both is 0 0 0 1)
    (p00, p01, p02, p03), (p10, p11, p12, p13), (p20, p21, p22, p23), _ = T.tolist()
    return pack(
        (
            p00 * r00 + p01 * r10 + p02 * r20,
            p00 * r01 + p01 * r11 + p02 * r21,
            p00 * r02 + p01 * r12 + p02 * r22,
            p00 * t0 + p01 * t1 + p02 * t2 + p03,
            p10 * r00 + p11 * r10 + p12 * r20,
            p10 * r01 + p11 * r11 + p12 * r21,
            p10 * r02 + p11 * r12 + p12 * r22,
            p10 * t0 + p11 * t1 + p12 * t2 + p13,
            p20 * r00 + p21 * r10 + p22 * r20,
            p20 * r01 + p21 * r11 + p22 * r21,
            p20 * r02 + p21 * r12 + p22 * r22,
            p20 * t0 + p21 * t1 + p22 * t2 + p23,
            0.0,
            0.0,
            0.0,
            1.0,
        ),
        (4, 4),
    )


# -- legs in the camera frame ---------------------------------------------------------------------

#: what :meth:`CameraLegModel.features` evaluates
LegFeatureKind = Literal["directions", "lines", "edges"]


class CameraLegModel:
    """The observed legs as camera-frame Plücker lines (u, h) and their interaction matrices (M_u, M_h)
    for a mobile-frame twist over ``robot.twist_axes`` — :meth:`.interaction.LineModel.jacobians`
    followed by :func:`.interaction.transform_lines`/``transform_line_jacobians``, fused — and the
    laws' features built on them (:meth:`features`).

    Per family, the per-leg numbers are computed on Python floats straight in the camera frame, packed
    into one array (:func:`jointfree.control.kinematics.base.pack`), and the (legs, 6, dof) products
    are a few batched matmuls with per-leg constants built here once.

    Args:
        robot: the law's model. cam_T_base: (4, 4) fixed camera. legs: observed leg indices.
    """

    def __init__(self, robot: ParallelRobot, cam_T_base: np.ndarray, legs: np.ndarray) -> None:
        from jointfree.control.laws.interaction import LineModel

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
        idx = self.legs
        if isinstance(robot, DistanceLegRobot):
            self.kind = "distance"
            b = robot.platform_joints_m[idx]
            A_c = robot.base_joints_m[idx] @ self.R_cb.T + self.t_cb  # fixed joints, camera frame
            self._b_list = b.tolist()
            self._A_c_list = A_c.tolist()
            # Ḃ_i = R (v + ω × b_i): G_i = [I, −[b_i]×] over the controlled axes, (legs, 3, dof), and
            # [u̇; ḣ] = Q_i u̇ with Q_i = [I; [A_i]×] (h = A × u, A fixed), (legs, 6, 3)
            G = np.concatenate([np.broadcast_to(_I3, (self.n, 3, 3)), -skew(b)], axis=2)
            self._G_m = np.ascontiguousarray(G[:, :, self.axes])
            self._Q = np.ascontiguousarray(
                np.concatenate([np.broadcast_to(_I3, (self.n, 3, 3)), skew(A_c)], axis=1)
            )
        elif isinstance(robot, Par4Robot):
            self.kind = "par4"
            R, t = self.R_cb, self.t_cb
            radial = robot.radial()
            half = 0.5 * robot.forearm_width_m * robot.motor_axes()
            # camera frame: A¹_1i = R_cb(A_0i − H/2 z_p0i) + t_cb + l R_cb x_p0i, with
            # R_cb x_p0i = cos q (R_cb r̂_i) − sin q (R_cb ẑ): the constant parts, per observed chain
            self._par4_const = [
                (
                    i,
                    i in ROD_CHAINS,
                    *(R @ (robot.motor_points_m[i] - half[i]) + t).tolist(),
                    *(robot.arm_length_m * (R @ radial[i])).tolist(),
                )
                for i in idx.tolist()
            ]
            self._lRz = (robot.arm_length_m * R[:, 2]).tolist()
            self._R_cb_list = R.tolist()
        elif isinstance(robot, PlanarTwoLegRobot):
            self.kind = "planar_two_leg"
            self._R_xy = self.R_cb[:, :2].tolist()
            self._t_list = self.t_cb.tolist()

    # -- the laws' features ------------------------------------------------------------------------
    def features(self, T: np.ndarray, kind: LegFeatureKind) -> tuple[np.ndarray, np.ndarray]:
        """(s (k,), J (k, dof)) at pose T, camera frame, rows leg-major: ``directions`` u_i (k = 3·legs),
        ``lines`` (u_i, h_i) (k = 6·legs), ``edges`` (n¹_i, n²_i) of the legs' cylinders (k = 6·legs)."""
        n, dof = self.n, self.dof
        if self.kind == "distance":
            return self._distance_features(T, kind)
        uh, J_lines = self._lines(T)
        if kind == "edges":
            s_e, ke = _edge_rows(uh, self.radius)
            a = pack(s_e + ke)
            return a[: 6 * n], np.matmul(a[6 * n :].reshape(n, 6, 6), J_lines).reshape(6 * n, dof)
        s = pack(uh)
        if kind == "lines":
            return s, J_lines.reshape(6 * n, dof)
        return s.reshape(n, 6)[:, :3].reshape(-1), J_lines[:, :3].reshape(3 * n, dof)

    def jacobians(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(u (legs, 3), h (legs, 3), M_u (legs, 3, dof), M_h (legs, 3, dof)) at T, camera frame."""
        if self.kind == "distance":
            uh_a, J_lines = self._distance_features(T, "jacobians")
        else:
            uh, J_lines = self._lines(T)
            uh_a = pack(uh)
        uh2 = uh_a.reshape(self.n, 6)
        return uh2[:, :3], uh2[:, 3:], J_lines[:, :3], J_lines[:, 3:]

    # -- per family ----------------------------------------------------------------------------------
    def _lines(self, T: np.ndarray) -> tuple[list[float], np.ndarray]:
        """(u_i, h_i per leg as one flat list (6·legs), [M_u; M_h] (legs, 6, dof)), camera frame."""
        if self.kind == "par4":
            return self._par4(T)
        if self.kind == "planar_two_leg":
            return self._planar_two_leg(T)
        u, h, Mu, Mh = self._generic.jacobians(T)
        if not self.all_legs:
            u, h, Mu, Mh = u[self.legs], h[self.legs], Mu[self.legs], Mh[self.legs]
        R, t = self.R_cb, self.t_cb
        u_c = u @ R.T
        Mu_c = np.matmul(R, Mu)
        h_c = h @ R.T + cross_rows(t, u_c)
        Mh_c = np.matmul(R, Mh) + np.matmul(skew(t), Mu_c)
        return np.concatenate([u_c, h_c], axis=1).ravel().tolist(), np.concatenate([Mu_c, Mh_c], axis=1)

    def _distance_features(self, T: np.ndarray, kind: str) -> tuple[np.ndarray, np.ndarray]:
        """Distance legs A_i → B_i: u = (B − A)/q, u̇ = (I − uuᵀ) Ḃ / q, h = A × u (A fixed).

        Ḃ = R_c G_i τ, so u̇ = X_i G_i τ with X_i = (I − uuᵀ) R_c / q (3×3 per leg, Python floats),
        [M_u; M_h] = Q_i X_i G_i (two batched matmuls with constant G_i, Q_i) and the edges' L = K_i Q_i X_i G_i
        with K_i from :func:`_edge_rows` (one more). ``kind == "jacobians"``: (u, h) packed and [M_u; M_h]."""
        (r00, r01, r02, t0), (r10, r11, r12, t1), (r20, r21, r22, t2), _ = np.dot(self.cam_T_base, T).tolist()
        uh: list[float] = []
        xs: list[float] = []
        for (b0, b1, b2), (a0, a1, a2) in zip(self._b_list, self._A_c_list):
            d0 = r00 * b0 + r01 * b1 + r02 * b2 + t0 - a0
            d1 = r10 * b0 + r11 * b1 + r12 * b2 + t1 - a1
            d2 = r20 * b0 + r21 * b1 + r22 * b2 + t2 - a2
            q2 = d0 * d0 + d1 * d1 + d2 * d2
            if not 1e-18 <= q2 < math.inf:  # NaN too: every pose entry reaches every leg's length
                require_finite(self.robot.name, "pose", T[:3].ravel().tolist())
                raise KinematicsError(f"{self.robot.name}: a leg has zero (or overflowing) length")
            iq = 1.0 / math.sqrt(q2)
            u0, u1, u2 = d0 * iq, d1 * iq, d2 * iq
            # X = (R_c − u (uᵀR_c)) / q
            g0 = u0 * r00 + u1 * r10 + u2 * r20
            g1 = u0 * r01 + u1 * r11 + u2 * r21
            g2 = u0 * r02 + u1 * r12 + u2 * r22
            uh += (u0, u1, u2, a1 * u2 - a2 * u1, a2 * u0 - a0 * u2, a0 * u1 - a1 * u0)
            xs += (
                (r00 - u0 * g0) * iq, (r01 - u0 * g1) * iq, (r02 - u0 * g2) * iq,
                (r10 - u1 * g0) * iq, (r11 - u1 * g1) * iq, (r12 - u1 * g2) * iq,
                (r20 - u2 * g0) * iq, (r21 - u2 * g1) * iq, (r22 - u2 * g2) * iq,
            )  # fmt: skip
        n, dof = self.n, self.dof
        if kind == "edges":
            s_e, ke = _edge_rows(uh, self.radius)
            a = pack(s_e + xs + ke)
            XG = np.matmul(a[6 * n : 15 * n].reshape(n, 3, 3), self._G_m)
            K = a[15 * n :].reshape(n, 6, 6)
            return a[: 6 * n], np.matmul(K, np.matmul(self._Q, XG)).reshape(6 * n, dof)
        a = pack(uh + xs)
        XG = np.matmul(a[6 * n :].reshape(n, 3, 3), self._G_m)
        if kind == "directions":
            return a[: 6 * n].reshape(n, 6)[:, :3].reshape(-1), XG.reshape(3 * n, dof)
        J_lines = np.matmul(self._Q, XG)
        if kind == "lines":
            return a[: 6 * n], J_lines.reshape(6 * n, dof)
        return a[: 6 * n], J_lines

    def _par4(self, T: np.ndarray) -> tuple[list[float], np.ndarray]:
        """As interaction.LineModel._par4 (paper 001 §7.3), in the camera frame, on Python floats.

        Upper end Ȧ¹_2i = R_cb(R v + (ẑ × ED_i) ω_z/κ) =: G_i τ (3×4); lower end Ȧ¹_1i = l_y q̇_i with
        l_y = l R_cb y_p0i and q̇_i = uᵀG_i τ / (u·l_y); u̇ = (G_i − l_y q̇_i)/L (already ⊥ u by the
        definition of q̇_i); ḣ = Ȧ¹_1i × u + A¹_1i × u̇. So [u̇; ḣ] = W_i G_i τ with the 6×3
        W_i = [I; [A¹_1i]×]/L − [l_y/L; A¹_1i × l_y/L + u × l_y] uᵀ/(u·l_y): a few dozen numbers per leg,
        and one batched matmul."""
        robot: Par4Robot = self.robot  # type: ignore[assignment]  # kind "par4", set at construction
        st = robot.chains(T)
        (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = self._R_cb_list
        (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = st.rotation
        # G rows: R_cb R (the v part, shared) and the ω_z column R_cb(ẑ × ED)/κ of the rod chains
        g00, g01, g02 = (
            c00 * m00 + c01 * m10 + c02 * m20,
            c00 * m01 + c01 * m11 + c02 * m21,
            c00 * m02 + c01 * m12 + c02 * m22,
        )
        g10, g11, g12 = (
            c10 * m00 + c11 * m10 + c12 * m20,
            c10 * m01 + c11 * m11 + c12 * m21,
            c10 * m02 + c11 * m12 + c12 * m22,
        )
        g20, g21, g22 = (
            c20 * m00 + c21 * m10 + c22 * m20,
            c20 * m01 + c21 * m11 + c22 * m21,
            c20 * m02 + c21 * m12 + c22 * m22,
        )
        e0, e1, _ = st.rod
        k = 1.0 / robot.amplification
        r0, r1, r2 = (c01 * e0 - c00 * e1) * k, (c11 * e0 - c10 * e1) * k, (c21 * e0 - c20 * e1) * k
        G_rod = (g00, g01, g02, r0, g10, g11, g12, r1, g20, g21, g22, r2)
        G_fixed = (g00, g01, g02, 0.0, g10, g11, g12, 0.0, g20, g21, g22, 0.0)
        z0, z1, z2 = self._lRz
        iL = 1.0 / robot.forearm_length_m
        uh: list[float] = []
        W: list[float] = []
        G: list[float] = []
        for i, on_rod, bc0, bc1, bc2, lr0, lr1, lr2 in self._par4_const:
            arm = st.arms[i]
            cq, sq = arm.cos_q, arm.sin_q
            p0, p1, p2 = arm.p
            lx0, lx1, lx2 = cq * lr0 - sq * z0, cq * lr1 - sq * z1, cq * lr2 - sq * z2  # l R_cb x
            ly0, ly1, ly2 = -sq * lr0 - cq * z0, -sq * lr1 - cq * z1, -sq * lr2 - cq * z2  # l R_cb y
            a0, a1, a2 = bc0 + lx0, bc1 + lx1, bc2 + lx2  # A¹_1i, camera frame
            u0 = (c00 * p0 + c01 * p1 + c02 * p2 - lx0) * iL  # R_cb (N − A_0 − l x) / L
            u1 = (c10 * p0 + c11 * p1 + c12 * p2 - lx1) * iL
            u2 = (c20 * p0 + c21 * p1 + c22 * p2 - lx2) * iL
            denom = u0 * ly0 + u1 * ly1 + u2 * ly2
            if abs(denom) < 1e-12:
                raise KinematicsError(f"{robot.name}: serial singularity (a forearm is aligned with its arm)")
            d0, d1, d2 = u0 / denom, u1 / denom, u2 / denom
            y0, y1, y2 = ly0 * iL, ly1 * iL, ly2 * iL
            # c = A¹_1i × l_y / L + u × l_y
            s0 = a1 * y2 - a2 * y1 + u1 * ly2 - u2 * ly1
            s1 = a2 * y0 - a0 * y2 + u2 * ly0 - u0 * ly2
            s2 = a0 * y1 - a1 * y0 + u0 * ly1 - u1 * ly0
            A0, A1, A2 = a0 * iL, a1 * iL, a2 * iL
            uh += (u0, u1, u2, a1 * u2 - a2 * u1, a2 * u0 - a0 * u2, a0 * u1 - a1 * u0)
            W += (
                iL - y0 * d0, -y0 * d1, -y0 * d2,
                -y1 * d0, iL - y1 * d1, -y1 * d2,
                -y2 * d0, -y2 * d1, iL - y2 * d2,
                -s0 * d0, -A2 - s0 * d1, A1 - s0 * d2,
                A2 - s1 * d0, -s1 * d1, -A0 - s1 * d2,
                -A1 - s2 * d0, A0 - s2 * d1, -s2 * d2,
            )  # fmt: skip
            G += G_rod if on_rod else G_fixed
        n = self.n
        a = pack(W + G)
        return uh, np.matmul(a[: 18 * n].reshape(n, 6, 3), a[18 * n :].reshape(n, 3, 4))

    def _planar_two_leg(self, T: np.ndarray) -> tuple[list[float], np.ndarray]:
        """As interaction.LineModel._planar_two_leg (paper 003 §3), in the camera frame, on Python floats
        (two legs, two DOF: a few dozen numbers). Distal link B_i → C: u̇ = (I − uuᵀ)(Ċ − B_i' q̇_i)/l2_i
        with q̇_i = u_iᵀĊ/(u_iᵀB_i'), Ċ = R (vx, vy); h = B × u, ḣ = −u × Ḃ + B × u̇."""
        robot: PlanarTwoLegRobot = self.robot  # type: ignore[assignment]  # kind set at construction
        _, legs, cx, cy = robot.leg_state(T)
        (m00, m01), (m10, m11) = T[:2, :2].tolist()
        (p00, p01), (p10, p11), (p20, p21) = self._R_xy  # camera axes of the plane's x and y
        t0, t1, t2 = self._t_list
        uh: list[float] = []
        J: list[float] = []
        for i in self.legs.tolist():
            bx, by, dbx, dby = legs[i]
            dx, dy = cx - bx, cy - by
            l2 = math.sqrt(dx * dx + dy * dy)
            ux, uy = dx / l2, dy / l2
            denom = ux * dbx + uy * dby
            if abs(denom) < 1e-12:
                raise KinematicsError(f"{robot.name}: Type 1 singularity, D_inv undefined")
            # D row (q̇_i per unit of vx, vy) and the plane's u̇ columns (Ċ − B' D)
            D0 = (ux * m00 + uy * m10) / denom
            D1 = (ux * m01 + uy * m11) / denom
            x00, x01 = m00 - dbx * D0, m01 - dbx * D1
            x10, x11 = m10 - dby * D0, m11 - dby * D1
            g0, g1 = ux * x00 + uy * x10, ux * x01 + uy * x11
            mu00, mu01 = (x00 - ux * g0) / l2, (x01 - ux * g1) / l2
            mu10, mu11 = (x10 - uy * g0) / l2, (x11 - uy * g1) / l2
            # to the camera frame: a plane vector (a, b) becomes a·p_x + b·p_y
            u_c = (p00 * ux + p01 * uy, p10 * ux + p11 * uy, p20 * ux + p21 * uy)
            B_c = (p00 * bx + p01 * by + t0, p10 * bx + p11 * by + t1, p20 * bx + p21 * by + t2)
            dB_c = (p00 * dbx + p01 * dby, p10 * dbx + p11 * dby, p20 * dbx + p21 * dby)
            Mu0 = (p00 * mu00 + p01 * mu10, p10 * mu00 + p11 * mu10, p20 * mu00 + p21 * mu10)
            Mu1 = (p00 * mu01 + p01 * mu11, p10 * mu01 + p11 * mu11, p20 * mu01 + p21 * mu11)
            ud = cross3(u_c, dB_c)  # u × B', times D for u × Ḃ
            bm0 = cross3(B_c, Mu0)
            bm1 = cross3(B_c, Mu1)
            uh += (*u_c, *cross3(B_c, u_c))
            J += (
                Mu0[0], Mu1[0], Mu0[1], Mu1[1], Mu0[2], Mu1[2],
                bm0[0] - ud[0] * D0, bm1[0] - ud[0] * D1,
                bm0[1] - ud[1] * D0, bm1[1] - ud[1] * D1,
                bm0[2] - ud[2] * D0, bm1[2] - ud[2] * D1,
            )  # fmt: skip
        return uh, pack(J, (self.n, 6, 2))


def _edge_rows(uh: list[float], radius: float) -> tuple[list[float], list[float]]:
    """Limb edges of the legs' cylinders from their lines (u_i, h_i) (flat, 6 per leg): the normals
    (n¹_i, n²_i) (flat, 6 per leg) and K_i (flat, 36 per leg, row-major (6, 6)) with
    [ṅ¹; ṅ²] = K_i [u̇; ḣ], camera frame — paper 003 eqs 6–7 differentiated through (α, β, w).

    With ρ = ‖h‖, cosθ = √(1 − R²/ρ²), α = cosθ/ρ, β = R/ρ², w = u × h: n¹,² = ∓α h − β w, and
    dα = a hᵀdh with a = (1 − 2cos²θ)/(cosθ ρ³), dβ = b hᵀdh with b = −2R/ρ⁴, dw = u × dh − h × du, so
    ṅʲ = β[h]× u̇ + Mʲ ḣ with Mʲ = σʲ(α I + a h hᵀ) − b w hᵀ − β[u]×, σ = (−1, +1): K_i = [[β[h]×, M¹], [β[h]×, M²]].
    A dozen numbers per leg: Python floats (cheaper than numpy calls on 3-vectors)."""
    R = float(radius)
    R2 = R * R
    normals: list[float] = []
    K: list[float] = []
    it = iter(uh)
    for u0, u1, u2, h0, h1, h2 in zip(it, it, it, it, it, it):
        rho2 = h0 * h0 + h1 * h1 + h2 * h2
        if not rho2 > R2:
            raise KinematicsError("a leg axis passes within one radius of the camera centre: no limb edges")
        rho = math.sqrt(rho2)
        c = math.sqrt(1.0 - R2 / rho2)
        al = c / rho
        be = R / rho2
        a = (1.0 - 2.0 * c * c) / (c * rho2 * rho)
        b = -2.0 * R / (rho2 * rho2)
        w0, w1, w2 = u1 * h2 - u2 * h1, u2 * h0 - u0 * h2, u0 * h1 - u1 * h0
        # E = α I + a h hᵀ (the ± part) and C = −b w hᵀ − β[u]× (the common part)
        ah0, ah1, ah2 = a * h0, a * h1, a * h2
        e00, e01, e02 = al + ah0 * h0, ah0 * h1, ah0 * h2
        e10, e11, e12 = ah1 * h0, al + ah1 * h1, ah1 * h2
        e20, e21, e22 = ah2 * h0, ah2 * h1, al + ah2 * h2
        bw0, bw1, bw2 = -b * w0, -b * w1, -b * w2
        bu0, bu1, bu2 = be * u0, be * u1, be * u2
        c00, c01, c02 = bw0 * h0, bw0 * h1 + bu2, bw0 * h2 - bu1
        c10, c11, c12 = bw1 * h0 - bu2, bw1 * h1, bw1 * h2 + bu0
        c20, c21, c22 = bw2 * h0 + bu1, bw2 * h1 - bu0, bw2 * h2
        bh0, bh1, bh2 = be * h0, be * h1, be * h2
        ah0, ah1, ah2 = al * h0, al * h1, al * h2
        sw0, sw1, sw2 = be * w0, be * w1, be * w2
        normals += (-ah0 - sw0, -ah1 - sw1, -ah2 - sw2, ah0 - sw0, ah1 - sw1, ah2 - sw2)
        K += (
            0.0, -bh2, bh1, c00 - e00, c01 - e01, c02 - e02,
            bh2, 0.0, -bh0, c10 - e10, c11 - e11, c12 - e12,
            -bh1, bh0, 0.0, c20 - e20, c21 - e21, c22 - e22,
            0.0, -bh2, bh1, c00 + e00, c01 + e01, c02 + e02,
            bh2, 0.0, -bh0, c10 + e10, c11 + e11, c12 + e12,
            -bh1, bh0, 0.0, c20 + e20, c21 + e21, c22 + e22,
        )  # fmt: skip
    return normals, K


def edge_model(
    u: np.ndarray, h: np.ndarray, radius: float, Mu: np.ndarray, Mh: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(edges (k, 2, 3), L (k, 2, 3, dof)): limb-edge normals (paper 003 eqs 6–7) and ṅ = L τ,
    camera frame — :func:`.interaction.edge_jacobians`, through :func:`_edge_rows`.

    No law calls this (they get the edges fused in :meth:`CameraLegModel.features`): it is kept for
    the equivalence tests (test_laws_fast_path_equivalence.py, test_laws_speed_paths_kernels.py),
    which check :func:`_edge_rows` on its own against ``edge_jacobians``."""
    k, dof = u.shape[0], Mu.shape[-1]
    normals, K = _edge_rows(np.concatenate([u, h], axis=1).ravel().tolist(), radius)
    a = pack(normals + K)
    L = np.matmul(a[6 * k :].reshape(k, 6, 6), np.concatenate([Mu, Mh], axis=1))
    return a[: 6 * k].reshape(k, 2, 3), L.reshape(k, 2, 3, dof)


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
