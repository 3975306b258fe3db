"""Fused per-frame kernels of the laws: the same mathematics as :mod:`.interaction` and :mod:`.base`,
written with few numpy calls on small arrays (issue 11: each law step ≤ 100 µs).

A law step works on a handful of 3-vectors per leg, where numpy's per-call overhead (≈1 µs, far more
for ``np.cross``, ``np.linalg.*`` wrappers or ``np.stack``) dominates the arithmetic. So here:

- linear algebra calls LAPACK directly (``scipy.linalg.lapack``): the least-squares twist N⁺e through
  the eigen-decomposition of the small NᵀN (``dsyevd``, the routine ``numpy.linalg.eigh`` calls, lower
  triangle: bitwise the same eigenpairs), Gauss–Newton steps by Cholesky when NᵀN is provably far
  from rank deficient, condition numbers from singular values (``dgesdd``);
- cross products and skew matrices are one ``einsum`` against the Levi-Civita tensor, or one matmul;
- the legs are observed straight in the camera frame (camera-frame Plücker lines and their interaction
  matrices from the camera-frame joint points, no base-frame detour), and the limb-edge interaction is
  differentiated through (ρ, ĥ, sinθ, cosθ, u × ĥ) by the chain rule, batched over the legs;
- SE(3) exponentials are closed form on Python floats (one array built).

``hil_tests/test_laws_fast_path_equivalence.py`` checks every law against a straightforward
implementation (per-leg loops, ``numpy.linalg.pinv``) to ~1e-9 relative.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.linalg import lapack

from jointfree.control.kinematics.base import ParallelRobot
from jointfree.control.kinematics.distance_leg import DistanceLegRobot
from jointfree.control.kinematics.par4 import Par4Robot
from jointfree.control.kinematics.planar_two_leg import PlanarTwoLegRobot
from jointfree.errors import KinematicsError

# Levi-Civita ε_ijk: (a × b)_i = ε_ijk a_j b_k, and [a]× = ε_ijk a_j (one einsum or one matmul).
EPS3 = np.zeros((3, 3, 3))
EPS3[0, 1, 2] = EPS3[1, 2, 0] = EPS3[2, 0, 1] = 1.0
EPS3[0, 2, 1] = EPS3[2, 1, 0] = EPS3[1, 0, 2] = -1.0
# [a]× flattened row-major = a @ _SKEW9: (…, 3) → (…, 9)
_SKEW9 = np.ascontiguousarray(np.transpose(EPS3, (1, 0, 2)).reshape(3, 9))
_I3 = np.eye(3)
# Cholesky is used for a Gauss–Newton step only when cond(NᵀN) ≤ this bound, proven below; the
# pseudo-inverse drops directions under 1e-12 of the largest eigenvalue, far beyond it.
_CHOLESKY_COND_MAX = 1e10


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b for row-stacked 3-vectors (..., 3) (one einsum; ``np.cross`` costs ~10 calls)."""
    return np.einsum("ijk,...j,...k->...i", EPS3, a, b)


def skew(a: np.ndarray) -> np.ndarray:
    """[a]× (..., 3, 3) of row-stacked 3-vectors a (..., 3)."""
    return (a @ _SKEW9).reshape(*a.shape[:-1], 3, 3)


# -- small linear algebra -----------------------------------------------------------------------


def lsq_twist(N: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, float]:
    """(N⁺e (dof,), cond(N)) for N (k, dof): the eigen-decomposition of NᵀN, rank-deficient directions
    (eigenvalue ≤ 1e-12 of the largest) left out as a pseudo-inverse would (see base.solve_twist)."""
    w, V, _ = lapack.dsyevd(N.T @ N, lower=1)
    wmax = float(w[-1])
    if not wmax > 0:
        return np.zeros(N.shape[1]), math.inf
    wmin = float(w[0])
    cond = math.sqrt(wmax / wmin) if wmin > 0 else math.inf
    g = V.T @ (N.T @ e)
    if wmin > 1e-12 * wmax:
        return V @ (g / w), cond
    keep = w > 1e-12 * wmax
    return V @ np.where(keep, g / np.where(keep, w, 1.0), 0.0), cond


def gn_step(J: np.ndarray, r: np.ndarray) -> np.ndarray:
    """J⁺r (dof,) for J (k, dof), as :func:`lsq_twist` without the condition number.

    NᵀN = UᵀU by Cholesky; with λmax ≤ trace and 1/λmin = ‖U⁻¹‖₂² ≤ ‖U⁻¹‖_F², the pseudo-inverse's
    rank cut (1e-12) provably cannot apply when trace·‖U⁻¹‖_F² ≤ 1e10 — then the normal-equation
    solution is the pseudo-inverse's (to rounding). Otherwise, or if Cholesky fails: the eigen path."""
    A = J.T @ J
    U, info = lapack.dpotrf(A)
    if info == 0:
        Ui, info = lapack.dtrtri(U)
        if info == 0 and float(A.trace()) * float(np.vdot(Ui, Ui)) <= _CHOLESKY_COND_MAX:
            return lapack.dpotrs(U, J.T @ r)[0]
    return lsq_twist(J, r)[0]


def square_solve(N: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, float]:
    """(N⁻¹e, cond(N)) for a square N (zeros and inf when singular), as base.solve_twist(square=True)."""
    cond = matrix_cond(N)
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


# -- rigid motions --------------------------------------------------------------------------------


def move(T: np.ndarray, step: np.ndarray, axes: Sequence[int]) -> np.ndarray:
    """T·exp(ν̂) for a reduced twist ``step`` over ``axes`` (closed form, as interaction.se3_exp_fast)."""
    x = [0.0] * 6
    for k, v in zip(axes, step.tolist()):
        x[k] = v
    v0, v1, v2, w0, w1, w2 = x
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
    return np.array(
        [
            [
                p00 * r00 + p01 * r10 + p02 * r20,
                p00 * r01 + p01 * r11 + p02 * r21,
                p00 * r02 + p01 * r12 + p02 * r22,
                p00 * t0 + p01 * t1 + p02 * t2 + p03,
            ],
            [
                p10 * r00 + p11 * r10 + p12 * r20,
                p10 * r01 + p11 * r11 + p12 * r21,
                p10 * r02 + p11 * r12 + p12 * r22,
                p10 * t0 + p11 * t1 + p12 * t2 + p13,
            ],
            [
                p20 * r00 + p21 * r10 + p22 * r20,
                p20 * r01 + p21 * r11 + p22 * r21,
                p20 * r02 + p21 * r12 + p22 * r22,
                p20 * t0 + p21 * t1 + p22 * t2 + p23,
            ],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


# -- legs in the camera frame ---------------------------------------------------------------------


class CameraLegModel:
    """The observed legs as camera-frame Plücker lines (u, h) and their interaction matrices (M_u, M_h)
    for a mobile-frame twist over ``robot.twist_axes`` — :meth:`.interaction.LineModel.jacobians`
    followed by :func:`.interaction.transform_lines`/``transform_line_jacobians``, fused.

    Args:
        robot: the law's model. cam_T_base: (4, 4) fixed camera. legs: observed leg indices.
    """

    def __init__(self, robot: ParallelRobot, cam_T_base: np.ndarray, legs: np.ndarray) -> None:
        from jointfree.control.laws.interaction import LineModel

        self.robot = robot
        self.legs = np.asarray(legs)
        self.all_legs = bool(len(self.legs) == robot.n_legs and np.all(self.legs == np.arange(robot.n_legs)))
        self.cam_T_base = np.array(cam_T_base, dtype=float)
        self.R_cb = np.ascontiguousarray(self.cam_T_base[:3, :3])
        self.t_cb = self.cam_T_base[:3, 3].copy()
        self.axes = list(robot.twist_axes)
        self.dof = len(self.axes)
        self.kind = "generic"
        self._generic = LineModel(robot)
        if isinstance(robot, DistanceLegRobot):
            self.kind = "distance"
            idx = self.legs
            self._b = np.ascontiguousarray(robot.platform_joints_m[idx])
            A_c = robot.base_joints_m[idx] @ self.R_cb.T + self.t_cb  # fixed joints, camera frame
            self._A_c = np.ascontiguousarray(A_c)
            self._A_c_x = skew(self._A_c)  # h = A × u with A fixed
            self._b_list = self._b.tolist()
            self._A_c_list = self._A_c.tolist()
            # Ḃ_i = R (v + ω × b_i): [I, −[b_i]×] over the controlled axes, (legs, 3, dof)
            G = np.concatenate([np.broadcast_to(_I3, (len(idx), 3, 3)), -skew(self._b)], axis=2)
            self._G_m = np.ascontiguousarray(G[:, :, self.axes])
        elif isinstance(robot, Par4Robot):
            self.kind = "par4"
            self._zhat = np.broadcast_to(np.array([0.0, 0.0, 1.0]), (4, 3))
            half = 0.5 * robot.forearm_width_m * robot.motor_axes()
            self._lower0 = robot.motor_points_m - half
            self._upper0 = robot.attachments_m - half
        elif isinstance(robot, PlanarTwoLegRobot):
            self.kind = "planar_two_leg"
            self._R_xy = self.R_cb[:, :2].tolist()
            self._t_list = self.t_cb.tolist()

    def jacobians(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(u (legs, 3), h (legs, 3), M_u (legs, 3, dof), M_h (legs, 3, dof)) at T, camera frame."""
        if self.kind == "distance":
            return self._distance(T)
        if self.kind == "par4":
            u, h, Mu, Mh = self._par4(T)
        elif self.kind == "planar_two_leg":
            u, h, Mu, Mh = self._planar_two_leg(T)
        else:
            u, h, Mu, Mh = self._generic.jacobians(T)
            if not self.all_legs:
                u, h, Mu, Mh = u[self.legs], h[self.legs], Mu[self.legs], Mh[self.legs]
            return self._to_camera(u, h, Mu, Mh)
        if not self.all_legs:
            u, h, Mu, Mh = u[self.legs], h[self.legs], Mu[self.legs], Mh[self.legs]
        return u, h, Mu, Mh

    def _to_camera(
        self, u: np.ndarray, h: np.ndarray, Mu: np.ndarray, Mh: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        R, t = self.R_cb, self.t_cb
        u_c = u @ R.T
        Mu_c = np.matmul(R, Mu)
        return u_c, h @ R.T + cross(t, u_c), Mu_c, np.matmul(R, Mh) + np.matmul(skew(t), Mu_c)

    def _distance(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Distance legs A_i → B_i: u = (B − A)/q, u̇ = (I − uuᵀ) Ḃ / q, h = A × u (A fixed).

        Ḃ = R_c [I, −[b]×] τ, so u̇ = X G_m τ with X = (I − uuᵀ) R_c / q (3×3 per leg, Python
        floats) and the constant G_m = [I, −[b]×]; M_u = X G_m and M_h = [A]× M_u are two matmuls."""
        R_c = self.R_cb @ T[:3, :3]  # platform orientation seen from the camera
        t_c = self.R_cb @ T[:3, 3] + self.t_cb
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R_c.tolist()
        t0, t1, t2 = t_c.tolist()
        rows: list[list[float]] = []  # per leg: u, h, X (row-major): one array built
        for (b0, b1, b2), (a0, a1, a2) in zip(self._b_list, self._A_c_list):
            d0 = r00 * b0 + r01 * b1 + r02 * b2 + t0 - a0
            d1 = r10 * b0 + r11 * b1 + r12 * b2 + t1 - a1
            d2 = r20 * b0 + r21 * b1 + r22 * b2 + t2 - a2
            q = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            if q < 1e-9:
                raise KinematicsError(f"{self.robot.name}: a leg has zero length")
            u0, u1, u2 = d0 / q, d1 / q, d2 / q
            # X = (R_c − u (uᵀR_c)) / q
            g0 = u0 * r00 + u1 * r10 + u2 * r20
            g1 = u0 * r01 + u1 * r11 + u2 * r21
            g2 = u0 * r02 + u1 * r12 + u2 * r22
            rows.append(
                [
                    u0, u1, u2, a1 * u2 - a2 * u1, a2 * u0 - a0 * u2, a0 * u1 - a1 * u0,
                    (r00 - u0 * g0) / q, (r01 - u0 * g1) / q, (r02 - u0 * g2) / q,
                    (r10 - u1 * g0) / q, (r11 - u1 * g1) / q, (r12 - u1 * g2) / q,
                    (r20 - u2 * g0) / q, (r21 - u2 * g1) / q, (r22 - u2 * g2) / q,
                ]
            )  # fmt: skip
        n = len(rows)
        a = np.array(rows)
        Mu = np.matmul(a[:, 6:].reshape(n, 3, 3), self._G_m)
        return a[:, :3], a[:, 3:6], Mu, np.matmul(self._A_c_x, Mu)

    def _par4(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """As interaction.LineModel._par4 (paper 001 §7.3), evaluated in the camera frame."""
        robot = self.robot
        assert isinstance(robot, Par4Robot)
        q = robot.ikm(T)
        x, y = robot.arm_directions(q)
        ED = robot.rod_vectors(robot.nacelle_angle(T))
        # robot.observed_bars(T, q) without recomputing x, θ and the constant motor axes:
        # A¹_1 = A_0 + l x − (H/2) z_p0, A¹_2 = N − (H/2) z_p0 with N = E + E D + c (nacelle_points)
        lower = (self._lower0 + robot.arm_length_m * x) @ self.R_cb.T + self.t_cb
        upper = (self._upper0 + ED + T[:3, 3]) @ self.R_cb.T + self.t_cb
        u = (upper - lower) / robot.forearm_length_m
        G_up = np.empty((4, 3, 4))
        G_up[:, :, :3] = T[:3, :3]
        G_up[:, :, 3] = cross(self._zhat, ED) / robot.amplification
        G_up = np.matmul(self.R_cb, G_up)
        l_y = (robot.arm_length_m * y) @ self.R_cb.T
        denom = np.einsum("ij,ij->i", u, l_y)
        if np.abs(denom).min() < 1e-12:
            raise KinematicsError(f"{robot.name}: serial singularity (a forearm is aligned with its arm)")
        D = np.einsum("na,nak->nk", u, G_up) / denom[:, None]
        X = G_up - l_y[:, :, None] * D[:, None, :]  # Ȧ¹_2 − Ȧ¹_1
        Mu = (X - u[:, :, None] * np.einsum("na,nak->nk", u, X)[:, None, :]) / robot.forearm_length_m
        # ḣ = Ȧ¹_1 × u + A¹_1 × u̇ (camera frame: A¹_1 moves with the arm, u̇ from above)
        Mh = np.matmul(skew(lower), Mu) - cross(u, l_y)[:, :, None] * D[:, None, :]
        return u, cross(lower, u), Mu, Mh

    def _planar_two_leg(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """As interaction.LineModel._planar_two_leg (paper 003 §3), in the camera frame, on Python floats
        (two legs, two DOF: a few dozen numbers). Distal link B_i → C: u̇ = (I − uuᵀ)(Ċ − B_i' q̇_i)/l2_i
        with q̇_i = u_iᵀĊ/(u_iᵀB_i'), Ċ = R (vx, vy); h = B × u, ḣ = −u × Ḃ + B × u̇."""
        robot = self.robot
        assert isinstance(robot, PlanarTwoLegRobot)
        q = robot.ikm(T)
        B2 = robot.proximal_points(q).tolist()
        dB2 = robot.proximal_derivatives(q).tolist()
        (m00, m01), (m10, m11) = T[:2, :2].tolist()
        cx, cy = T[0, 3], T[1, 3]
        (p00, p01), (p10, p11), (p20, p21) = self._R_xy  # camera axes of the plane's x and y
        t0, t1, t2 = self._t_list
        out: list[list[float]] = []
        for (bx, by), (dbx, dby) in zip(B2, dB2):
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
            h = _cross3(B_c, u_c)
            ud = _cross3(u_c, dB_c)  # u × B', times D for u × Ḃ
            bm0 = _cross3(B_c, Mu0)
            bm1 = _cross3(B_c, Mu1)
            out.append(
                [
                    *u_c, *h,
                    Mu0[0], Mu1[0], Mu0[1], Mu1[1], Mu0[2], Mu1[2],
                    bm0[0] - ud[0] * D0, bm1[0] - ud[0] * D1,
                    bm0[1] - ud[1] * D0, bm1[1] - ud[1] * D1,
                    bm0[2] - ud[2] * D0, bm1[2] - ud[2] * D1,
                ]
            )  # fmt: skip
        a = np.array(out)
        n = len(out)
        return a[:, :3], a[:, 3:6], a[:, 6:12].reshape(n, 3, 2), a[:, 12:].reshape(n, 3, 2)


def _cross3(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float]:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def edge_model(
    u: np.ndarray, h: np.ndarray, radius: float, Mu: np.ndarray, Mh: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(edges (k, 2, 3), L (k, 2, 3, dof)): limb-edge normals (paper 003 eqs 6–7) and ṅ = L τ,
    camera frame — :func:`.interaction.edge_jacobians`, differentiated through (α, β, w).

    With ρ = ‖h‖, cosθ = √(1 − R²/ρ²), α = cosθ/ρ, β = R/ρ², w = u × h: n¹,² = ∓α h − β w, and
    dα = a hᵀdh with a = (1 − 2cos²θ)/(cosθ ρ³), dβ = b hᵀdh with b = −2R/ρ⁴, dw = u × dh − h × du, so
    ṅʲ = Mʲ ḣ + β[h]× u̇ with Mʲ = σʲ(α I + a h hᵀ) − b w hᵀ − β[u]×, σ = (−1, +1).
    The per-leg 3×3 coefficients are Python floats (a dozen numbers per leg: cheaper than numpy
    calls on 3-vectors); the (k, 3, dof) products are two batched matmuls.
    """
    R = float(radius)
    R2 = R * R
    rows: list[list[float]] = []  # per leg: M¹ M² β[h]× (row-major), n¹ n²: one array built
    for (u0, u1, u2), (h0, h1, h2) in zip(u.tolist(), h.tolist()):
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
        rows.append(
            [
                c00 - e00, c01 - e01, c02 - e02, c10 - e10, c11 - e11, c12 - e12,
                c20 - e20, c21 - e21, c22 - e22,
                c00 + e00, c01 + e01, c02 + e02, c10 + e10, c11 + e11, c12 + e12,
                c20 + e20, c21 + e21, c22 + e22,
                0.0, -bh2, bh1, bh2, 0.0, -bh0, -bh1, bh0, 0.0,
                -ah0 - sw0, -ah1 - sw1, -ah2 - sw2, ah0 - sw0, ah1 - sw1, ah2 - sw2,
            ]
        )  # fmt: skip
    k = len(rows)
    coef = np.array(rows)
    M = coef[:, :18].reshape(k, 2, 3, 3)
    Hx = coef[:, 18:27].reshape(k, 1, 3, 3)  # β[h]×
    L = np.matmul(M, Mh[:, None]) + np.matmul(Hx, Mu[:, None])
    return coef[:, 27:].reshape(k, 2, 3), L


def measurement_finite(*arrays: np.ndarray | None) -> bool:
    """True when every given array is finite: a sum is non-finite as soon as one entry is NaN or inf,
    so one reduction per array decides; a non-finite sum of finite entries (overflow) is re-checked."""
    for a in arrays:
        if a is None:
            continue
        total = a.sum() if isinstance(a, np.ndarray) else np.sum(a)
        if not math.isfinite(total) and not bool(np.all(np.isfinite(a))):
            return False
    return True
