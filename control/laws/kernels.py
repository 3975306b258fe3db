"""Compiled (numba) kernels of the laws' per-frame arithmetic (issue 11: each law step ≤ 100 µs): the
leg laws' camera model — the per-leg arithmetic of :class:`.fastpath.CameraLegModel` after the robot's
own kinematics — and the small linear algebra of a step (:func:`gn_move`, :func:`lsq_solve`,
:func:`gram_cond`: each returns :data:`NEEDS_EIGEN_PATH` where its fast test fails, and
:mod:`.fastpath` takes its LAPACK path).

Compile cost (cold, no cache, measured CPU on the CI machine): ``lsq_solve`` and ``gram_cond`` call
``np.linalg.eigvalsh`` inside numba, ≈2 s of the ≈4.5 s they take together. Kept: the same step
from numpy/scipy (``np.dot`` + LAPACK ``dsyevd``/``dposv`` through scipy) measured +5 µs per law step
(9.3 → 14.5 µs for the pair on an (18, 6) N), and the laws' per-step budget is the binding one.

A leg-law frame evaluates the camera model once or twice (the pose estimate's Gauss–Newton steps); in
Python floats that arithmetic — a few hundred multiplications per evaluation, the (legs, 6, dof) products
and the limb edges — cost 15–80 µs an evaluation. Here it is the same formulas, in the same order, in
loops compiled once (``cache=True`` keeps the machine code across processes). The robot's kinematics
stay in control/kinematics: the state kernels (:func:`par4_features`, :func:`planar_features`) take the
numbers of the Python models (``Par4Robot.chains``, ``PlanarTwoLegRobot.leg_state``), the pose kernels
(:func:`par4_pose_features`, :func:`planar_pose_features`) compute them from the pose with
:mod:`jointfree.control.kinematics.model_kernels` (status :data:`MODEL_FAILED` where the Python model
raises); the distance legs' vectors R·B_i + t − A_i are the model itself. :func:`lsq_and_cond` puts
the twist and cond(D_inv) in one call. :func:`distance_law`, :func:`par4_law` and :func:`planar_law`
compute a leg law's whole command — the pose estimate's Gauss–Newton loop (:func:`gn_move` on the
features), the error and interaction, D_inv, :func:`lsq_and_cond` — in one call per frame
(``LegLaw._fast_command``); where they meet a case the Python side handles, the law takes its
general path, the separate calls (see the section "a leg law's whole command in one call").

Compile cost (cold, no cache; measured CPU on the development VM under load, see the issue-11
reports): ``par4_pose_features``/``planar_pose_features`` ≈1.5 s each, ``lsq_and_cond`` ≈1 s; the
law kernels replace the session-4 fused iterations (``distance_gn`` ≈4 s, ``par4_pose_gn`` and
``planar_pose_gn`` ≈2.3 s each — now the separate calls of the general path).

Every feature kernel returns ``(status, s, J)``: status 0 and the features s (k,) with their interaction
J (k, dof), camera frame, rows leg-major; otherwise a failure code (the caller raises the
:class:`jointfree.errors.KinematicsError` of the Python model, with its message) and empty arrays:

- :data:`BAD_LEG_LENGTH` a distance leg of zero, overflowing or NaN length;
- :data:`NO_LIMB_EDGES` a leg axis within one radius of the camera centre (no limb edges);
- :data:`SERIAL_SINGULAR` a Par4 forearm aligned with its arm;
- :data:`TYPE1_SINGULAR` a planar robot at a Type 1 singularity.

``kind`` selects the features (:data:`KIND_CODES`): 0 directions u_i (k = 3·legs), 1 lines (u_i, h_i)
(k = 6·legs), 2 limb edges (n¹_i, n²_i) (k = 6·legs).

Checked against the straightforward formulas by hil_tests/test_laws_fast_path_equivalence.py (the
laws, the camera model against ``interaction.LineModel``, the edges against ``edge_jacobians``) and
hil_tests/test_laws_kernels.py (the Gauss–Newton step, the failure codes, one compiled variant of
each kernel for every robot and law); the law kernels against the laws' general path by
hil_tests/test_law_fused_command.py.
"""

from __future__ import annotations

import math

import numpy as np

from jointfree.control.kinematics import model_kernels as _mk
from jointfree.numba_kernels import njit_cached

OK = 0
BAD_LEG_LENGTH = 1
NO_LIMB_EDGES = 2
SERIAL_SINGULAR = 3
TYPE1_SINGULAR = 4

#: feature kind → the kernels' ``kind`` argument
KIND_CODES = {"directions": 0, "lines": 1, "edges": 2}

# error_model="numpy": a division by zero gives inf/NaN (caught by the law's residual check) rather
# than a Python exception from compiled code; the kernels test the denominators they divide by.
_jit = njit_cached(error_model="numpy")


@_jit
def _finish(uh: np.ndarray, Jl: np.ndarray, radius: float, kind: int) -> tuple[int, np.ndarray, np.ndarray]:
    """The features of ``kind`` from the lines uh (n, 6) = (u_i, h_i) and [M_u; M_h] Jl (n, 6, dof).

    Edges (paper 003 eqs 6–7 differentiated through (α, β, w)): with ρ = ‖h‖, cosθ = √(1 − R²/ρ²),
    α = cosθ/ρ, β = R/ρ², w = u × h: n¹,² = ∓α h − β w; [ṅ¹; ṅ²] = K_i [u̇; ḣ] with
    K_i = [[β[h]×, M¹], [β[h]×, M²]], Mʲ = σʲ(α I + a h hᵀ) − b w hᵀ − β[u]×, σ = (−1, +1),
    a = (1 − 2cos²θ)/(cosθ ρ³), b = −2R/ρ⁴."""
    n = uh.shape[0]
    dof = Jl.shape[2]
    if kind == 0:
        s = np.empty(3 * n)
        J = np.empty((3 * n, dof))
        for i in range(n):
            for r in range(3):
                s[3 * i + r] = uh[i, r]
                for k in range(dof):
                    J[3 * i + r, k] = Jl[i, r, k]
        return OK, s, J
    if kind == 1:
        return OK, uh.copy().reshape(6 * n), Jl.copy().reshape(6 * n, dof)
    R = radius
    R2 = R * R
    s = np.empty(6 * n)
    J = np.empty((6 * n, dof))
    K = np.empty((6, 6))
    for i in range(n):
        u0, u1, u2, h0, h1, h2 = uh[i, 0], uh[i, 1], uh[i, 2], uh[i, 3], uh[i, 4], uh[i, 5]
        rho2 = h0 * h0 + h1 * h1 + h2 * h2
        if not rho2 > R2:
            return NO_LIMB_EDGES, np.empty(0), np.empty((0, dof))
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
        ph0, ph1, ph2 = al * h0, al * h1, al * h2
        sw0, sw1, sw2 = be * w0, be * w1, be * w2
        o = 6 * i
        s[o], s[o + 1], s[o + 2] = -ph0 - sw0, -ph1 - sw1, -ph2 - sw2
        s[o + 3], s[o + 4], s[o + 5] = ph0 - sw0, ph1 - sw1, ph2 - sw2
        for j in range(2):
            sg = -1.0 if j == 0 else 1.0
            r = 3 * j
            K[r, 0], K[r, 1], K[r, 2] = 0.0, -bh2, bh1
            K[r + 1, 0], K[r + 1, 1], K[r + 1, 2] = bh2, 0.0, -bh0
            K[r + 2, 0], K[r + 2, 1], K[r + 2, 2] = -bh1, bh0, 0.0
            K[r, 3], K[r, 4], K[r, 5] = c00 + sg * e00, c01 + sg * e01, c02 + sg * e02
            K[r + 1, 3], K[r + 1, 4], K[r + 1, 5] = c10 + sg * e10, c11 + sg * e11, c12 + sg * e12
            K[r + 2, 3], K[r + 2, 4], K[r + 2, 5] = c20 + sg * e20, c21 + sg * e21, c22 + sg * e22
        for r in range(6):
            for k in range(dof):
                acc = 0.0
                for m in range(6):
                    acc += K[r, m] * Jl[i, m, k]
                J[o + r, k] = acc
    return OK, s, J


@_jit
def distance_features(
    cam_T_base: np.ndarray, T: np.ndarray, const: np.ndarray, radius: float, kind: int
) -> tuple[int, np.ndarray, np.ndarray]:
    """Distance legs A_i → B_i, camera frame: u = (B − A)/q, u̇ = X_i G_i τ with
    X_i = (I − uuᵀ) R_c / q, h = A × u, [u̇; ḣ] = Q_i u̇ (A fixed).

    Args:
        cam_T_base: (4, 4) the camera. T: (4, 4) the platform pose, base frame.
        const: (n, 24 + 3·dof) per leg: the platform joint b_i (3, mobile frame, m), the base joint A_i
            (3, camera frame, m), Q_i = [I; [A_i]×] (6×3 row-major), G_i = [I, −[b_i]×] over the twist
            axes (3×dof row-major).
        radius: leg radius, m (edges). kind: see the module docstring."""
    n = const.shape[0]
    dof = (const.shape[1] - 24) // 3
    # cam_T_platform = cam_T_base·T, first three rows
    M = np.empty((3, 4))
    for i in range(3):
        for j in range(4):
            M[i, j] = (
                cam_T_base[i, 0] * T[0, j]
                + cam_T_base[i, 1] * T[1, j]
                + cam_T_base[i, 2] * T[2, j]
                + cam_T_base[i, 3] * T[3, j]
            )
    r00, r01, r02, t0 = M[0, 0], M[0, 1], M[0, 2], M[0, 3]
    r10, r11, r12, t1 = M[1, 0], M[1, 1], M[1, 2], M[1, 3]
    r20, r21, r22, t2 = M[2, 0], M[2, 1], M[2, 2], M[2, 3]
    uh = np.empty((n, 6))
    X = np.empty((3, 3))
    XG = np.empty((3, dof))
    Jl = np.empty((n, 6, dof))
    for i in range(n):
        c = const[i]
        b0, b1, b2 = c[0], c[1], c[2]
        a0, a1, a2 = c[3], c[4], c[5]
        d0 = r00 * b0 + r01 * b1 + r02 * b2 + t0 - a0
        d1 = r10 * b0 + r11 * b1 + r12 * b2 + t1 - a1
        d2 = r20 * b0 + r21 * b1 + r22 * b2 + t2 - a2
        q2 = d0 * d0 + d1 * d1 + d2 * d2
        if not (q2 >= 1e-18 and q2 < math.inf):  # NaN too
            return BAD_LEG_LENGTH, np.empty(0), np.empty((0, dof))
        iq = 1.0 / math.sqrt(q2)
        u0, u1, u2 = d0 * iq, d1 * iq, d2 * iq
        # X = (R_c − u (uᵀR_c)) / q
        g0 = u0 * r00 + u1 * r10 + u2 * r20
        g1 = u0 * r01 + u1 * r11 + u2 * r21
        g2 = u0 * r02 + u1 * r12 + u2 * r22
        uh[i, 0], uh[i, 1], uh[i, 2] = u0, u1, u2
        uh[i, 3], uh[i, 4], uh[i, 5] = a1 * u2 - a2 * u1, a2 * u0 - a0 * u2, a0 * u1 - a1 * u0
        X[0, 0], X[0, 1], X[0, 2] = (r00 - u0 * g0) * iq, (r01 - u0 * g1) * iq, (r02 - u0 * g2) * iq
        X[1, 0], X[1, 1], X[1, 2] = (r10 - u1 * g0) * iq, (r11 - u1 * g1) * iq, (r12 - u1 * g2) * iq
        X[2, 0], X[2, 1], X[2, 2] = (r20 - u2 * g0) * iq, (r21 - u2 * g1) * iq, (r22 - u2 * g2) * iq
        for r in range(3):  # X_i G_i, G_i at 24 + 3·dof·row
            for k in range(dof):
                XG[r, k] = X[r, 0] * c[24 + k] + X[r, 1] * c[24 + dof + k] + X[r, 2] * c[24 + 2 * dof + k]
        for r in range(6):  # Q_i X_i G_i, Q_i at 6 + 3·row
            q0, q1, q2 = c[6 + 3 * r], c[7 + 3 * r], c[8 + 3 * r]
            for k in range(dof):
                Jl[i, r, k] = q0 * XG[0, k] + q1 * XG[1, k] + q2 * XG[2, k]
    return _finish(uh, Jl, radius, kind)


@_jit
def par4_features(
    state: np.ndarray, const: np.ndarray, radius: float, kind: int
) -> tuple[int, np.ndarray, np.ndarray]:
    """Par4 forearms (paper 001 §7.3), camera frame, as ``interaction.LineModel``'s Par4 lines.

    Upper end Ȧ¹_2i = R_cb(R v + (ẑ × ED_i) ω_z/κ) =: G_i τ (3×4); lower end Ȧ¹_1i = l_y q̇_i with
    l_y = l R_cb y_p0i and q̇_i = uᵀG_i τ / (u·l_y); u̇ = (G_i − l_y q̇_i)/L (already ⊥ u by the
    definition of q̇_i); ḣ = Ȧ¹_1i × u + A¹_1i × u̇. So [u̇; ḣ] = W_i G_i τ with the 6×3
    W_i = [I; [A¹_1i]×]/L − [l_y/L; A¹_1i × l_y/L + u × l_y] uᵀ/(u·l_y).

    Args:
        state: (11 + 5n,) from ``Par4Robot.chains``: the platform rotation (9, row-major), the rod's
            (x, y) (m), then per observed chain (cos q, sin q, p (3), m).
        const: (16 + 7n,): R_cb (9, row-major), l R_cb ẑ (3), 1/κ, 1/L (1/m), 0, 0, then per observed
            chain (on the rod 1/0, R_cb(A_0i − H/2 z_p0i) + t_cb (3), l R_cb r̂_i (3)).
        radius: forearm radius, m (edges). kind: see the module docstring."""
    n = (state.shape[0] - 11) // 5
    c00, c01, c02, c10, c11, c12, c20, c21, c22 = (
        const[0], const[1], const[2], const[3], const[4], const[5], const[6], const[7], const[8]
    )  # fmt: skip
    z0, z1, z2 = const[9], const[10], const[11]
    kk, iL = const[12], const[13]
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = (
        state[0], state[1], state[2], state[3], state[4], state[5], state[6], state[7], state[8]
    )  # fmt: skip
    e0, e1 = state[9], state[10]
    # G rows: R_cb R (the v part, shared) and the ω_z column R_cb(ẑ × ED)/κ of the rod chains
    G = np.empty((3, 4))
    G[0, 0] = c00 * m00 + c01 * m10 + c02 * m20
    G[0, 1] = c00 * m01 + c01 * m11 + c02 * m21
    G[0, 2] = c00 * m02 + c01 * m12 + c02 * m22
    G[1, 0] = c10 * m00 + c11 * m10 + c12 * m20
    G[1, 1] = c10 * m01 + c11 * m11 + c12 * m21
    G[1, 2] = c10 * m02 + c11 * m12 + c12 * m22
    G[2, 0] = c20 * m00 + c21 * m10 + c22 * m20
    G[2, 1] = c20 * m01 + c21 * m11 + c22 * m21
    G[2, 2] = c20 * m02 + c21 * m12 + c22 * m22
    rz0, rz1, rz2 = (c01 * e0 - c00 * e1) * kk, (c11 * e0 - c10 * e1) * kk, (c21 * e0 - c20 * e1) * kk
    uh = np.empty((n, 6))
    W = np.empty((6, 3))
    Jl = np.empty((n, 6, 4))
    for i in range(n):
        o = 11 + 5 * i
        cq, sq, p0, p1, p2 = state[o], state[o + 1], state[o + 2], state[o + 3], state[o + 4]
        oc = 16 + 7 * i
        on_rod = const[oc] != 0.0
        bc0, bc1, bc2 = const[oc + 1], const[oc + 2], const[oc + 3]
        lr0, lr1, lr2 = const[oc + 4], const[oc + 5], const[oc + 6]
        lx0, lx1, lx2 = cq * lr0 - sq * z0, cq * lr1 - sq * z1, cq * lr2 - sq * z2  # l R_cb x
        ly0, ly1, ly2 = -sq * lr0 - cq * z0, -sq * lr1 - cq * z1, -sq * lr2 - cq * z2  # l R_cb y
        a0, a1, a2 = bc0 + lx0, bc1 + lx1, bc2 + lx2  # A¹_1i, camera frame
        u0 = (c00 * p0 + c01 * p1 + c02 * p2 - lx0) * iL  # R_cb (N − A_0 − l x) / L
        u1 = (c10 * p0 + c11 * p1 + c12 * p2 - lx1) * iL
        u2 = (c20 * p0 + c21 * p1 + c22 * p2 - lx2) * iL
        denom = u0 * ly0 + u1 * ly1 + u2 * ly2
        if abs(denom) < 1e-12:
            return SERIAL_SINGULAR, np.empty(0), np.empty((0, 4))
        d0, d1, d2 = u0 / denom, u1 / denom, u2 / denom
        y0, y1, y2 = ly0 * iL, ly1 * iL, ly2 * iL
        # c = A¹_1i × l_y / L + u × l_y
        s0 = a1 * y2 - a2 * y1 + u1 * ly2 - u2 * ly1
        s1 = a2 * y0 - a0 * y2 + u2 * ly0 - u0 * ly2
        s2 = a0 * y1 - a1 * y0 + u0 * ly1 - u1 * ly0
        A0, A1, A2 = a0 * iL, a1 * iL, a2 * iL
        uh[i, 0], uh[i, 1], uh[i, 2] = u0, u1, u2
        uh[i, 3], uh[i, 4], uh[i, 5] = a1 * u2 - a2 * u1, a2 * u0 - a0 * u2, a0 * u1 - a1 * u0
        W[0, 0], W[0, 1], W[0, 2] = iL - y0 * d0, -y0 * d1, -y0 * d2
        W[1, 0], W[1, 1], W[1, 2] = -y1 * d0, iL - y1 * d1, -y1 * d2
        W[2, 0], W[2, 1], W[2, 2] = -y2 * d0, -y2 * d1, iL - y2 * d2
        W[3, 0], W[3, 1], W[3, 2] = -s0 * d0, -A2 - s0 * d1, A1 - s0 * d2
        W[4, 0], W[4, 1], W[4, 2] = A2 - s1 * d0, -s1 * d1, -A0 - s1 * d2
        W[5, 0], W[5, 1], W[5, 2] = -A1 - s2 * d0, A0 - s2 * d1, -s2 * d2
        G[0, 3] = rz0 if on_rod else 0.0
        G[1, 3] = rz1 if on_rod else 0.0
        G[2, 3] = rz2 if on_rod else 0.0
        for r in range(6):
            for k in range(4):
                Jl[i, r, k] = W[r, 0] * G[0, k] + W[r, 1] * G[1, k] + W[r, 2] * G[2, k]
    return _finish(uh, Jl, radius, kind)


@_jit
def planar_features(
    state: np.ndarray, const: np.ndarray, radius: float, kind: int
) -> tuple[int, np.ndarray, np.ndarray]:
    """Planar two-leg robots (paper 003 §3), camera frame, as ``interaction.LineModel``'s planar lines:
    distal link B_i → C, u̇ = (I − uuᵀ)(Ċ − B_i' q̇_i)/l2_i with q̇_i = u_iᵀĊ/(u_iᵀB_i'), Ċ = R (vx, vy);
    h = B × u, ḣ = −u × Ḃ + B × u̇.

    Args:
        state: (6 + 4n,) from ``PlanarTwoLegRobot.leg_state``: C (x, y) (m), the rotation's plane block
            (m00, m01, m10, m11), then per observed leg (B_x, B_y, B'_x, B'_y) (m, m/rad).
        const: (9,): the camera axes of the plane's x and y, (3, 2) row-major, then t_cb (3), m.
        radius: distal link radius, m (edges). kind: see the module docstring."""
    n = (state.shape[0] - 6) // 4
    cx, cy, m00, m01, m10, m11 = state[0], state[1], state[2], state[3], state[4], state[5]
    p00, p01, p10, p11, p20, p21 = const[0], const[1], const[2], const[3], const[4], const[5]
    t0, t1, t2 = const[6], const[7], const[8]
    uh = np.empty((n, 6))
    Jl = np.empty((n, 6, 2))
    for i in range(n):
        o = 6 + 4 * i
        bx, by, dbx, dby = state[o], state[o + 1], state[o + 2], state[o + 3]
        dx, dy = cx - bx, cy - by
        l2 = math.sqrt(dx * dx + dy * dy)
        ux, uy = dx / l2, dy / l2
        denom = ux * dbx + uy * dby
        if abs(denom) < 1e-12:
            return TYPE1_SINGULAR, np.empty(0), np.empty((0, 2))
        # D row (q̇_i per unit of vx, vy) and the plane's u̇ columns (Ċ − B' D)
        D0 = (ux * m00 + uy * m10) / denom
        D1 = (ux * m01 + uy * m11) / denom
        x00, x01 = m00 - dbx * D0, m01 - dbx * D1
        x10, x11 = m10 - dby * D0, m11 - dby * D1
        g0, g1 = ux * x00 + uy * x10, ux * x01 + uy * x11
        mu00, mu01 = (x00 - ux * g0) / l2, (x01 - ux * g1) / l2
        mu10, mu11 = (x10 - uy * g0) / l2, (x11 - uy * g1) / l2
        # to the camera frame: a plane vector (a, b) becomes a·p_x + b·p_y
        uc0, uc1, uc2 = p00 * ux + p01 * uy, p10 * ux + p11 * uy, p20 * ux + p21 * uy
        B0, B1, B2 = p00 * bx + p01 * by + t0, p10 * bx + p11 * by + t1, p20 * bx + p21 * by + t2
        dB0, dB1, dB2 = p00 * dbx + p01 * dby, p10 * dbx + p11 * dby, p20 * dbx + p21 * dby
        M00, M01, M02 = p00 * mu00 + p01 * mu10, p10 * mu00 + p11 * mu10, p20 * mu00 + p21 * mu10
        M10, M11, M12 = p00 * mu01 + p01 * mu11, p10 * mu01 + p11 * mu11, p20 * mu01 + p21 * mu11
        ud0, ud1, ud2 = uc1 * dB2 - uc2 * dB1, uc2 * dB0 - uc0 * dB2, uc0 * dB1 - uc1 * dB0  # u × B'
        bm00, bm01, bm02 = B1 * M02 - B2 * M01, B2 * M00 - B0 * M02, B0 * M01 - B1 * M00
        bm10, bm11, bm12 = B1 * M12 - B2 * M11, B2 * M10 - B0 * M12, B0 * M11 - B1 * M10
        uh[i, 0], uh[i, 1], uh[i, 2] = uc0, uc1, uc2
        uh[i, 3], uh[i, 4], uh[i, 5] = B1 * uc2 - B2 * uc1, B2 * uc0 - B0 * uc2, B0 * uc1 - B1 * uc0
        Jl[i, 0, 0], Jl[i, 0, 1] = M00, M10
        Jl[i, 1, 0], Jl[i, 1, 1] = M01, M11
        Jl[i, 2, 0], Jl[i, 2, 1] = M02, M12
        Jl[i, 3, 0], Jl[i, 3, 1] = bm00 - ud0 * D0, bm10 - ud0 * D1
        Jl[i, 4, 0], Jl[i, 4, 1] = bm01 - ud1 * D0, bm11 - ud1 * D1
        Jl[i, 5, 0], Jl[i, 5, 1] = bm02 - ud2 * D0, bm12 - ud2 * D1
    return _finish(uh, Jl, radius, kind)


#: the pose-input kernels' status where the robot's model fails at T (out of reach, another assembly
#: mode, a non-finite pose...): the caller runs the Python model, which raises with its message
MODEL_FAILED = 5


@_jit
def par4_pose_features(
    T: np.ndarray,
    points: np.ndarray,
    attach: np.ndarray,
    psis: np.ndarray,
    rod_e: np.ndarray,
    l: float,
    L: float,
    kappa: float,
    theta_limit: float,
    elbow: float,
    legs: np.ndarray,
    const: np.ndarray,
    radius: float,
    kind: int,
) -> tuple[int, np.ndarray, np.ndarray]:
    """:func:`par4_features` at pose T (4, 4) straight from the geometry: the IKM per chain by
    :func:`jointfree.control.kinematics.model_kernels.par4_arms` (as ``Par4Robot.chains``), the state of
    the observed chains ``legs`` (n,) int64, then :func:`par4_features`. Status :data:`MODEL_FAILED`
    where ``Par4Robot.chains`` raises. Geometry args: ``Par4Robot.kernel_geometry()``."""
    arms = np.empty(_mk.PAR4_ARMS_SIZE)
    if _mk.par4_arms(T, points, attach, psis, rod_e, l, L, kappa, theta_limit, elbow, arms) != OK:
        return MODEL_FAILED, np.empty(0), np.empty((0, 4))
    n = legs.shape[0]
    state = np.empty(11 + 5 * n)
    for i in range(3):
        for j in range(3):
            state[3 * i + j] = T[i, j]
    state[9], state[10] = arms[1], arms[2]
    for m in range(n):
        o = 4 + 8 * legs[m]
        so = 11 + 5 * m
        state[so], state[so + 1] = arms[o + 1], arms[o + 2]
        state[so + 2], state[so + 3], state[so + 4] = arms[o + 5], arms[o + 6], arms[o + 7]
    return par4_features(state, const, radius, kind)


@_jit
def planar_pose_features(
    T: np.ndarray,
    family: int,
    P: np.ndarray,
    g: np.ndarray,
    l2: np.ndarray,
    modes: np.ndarray,
    assembly: float,
    legs: np.ndarray,
    const: np.ndarray,
    radius: float,
    kind: int,
) -> tuple[int, np.ndarray, np.ndarray]:
    """:func:`planar_features` at pose T (4, 4) straight from the geometry: the leg state by
    :func:`jointfree.control.kinematics.model_kernels.planar_state` (as ``leg_state``) for the observed
    legs ``legs`` (n,) int64, then :func:`planar_features`. Status :data:`MODEL_FAILED` where
    ``leg_state`` raises. Geometry args: ``PlanarTwoLegRobot.kernel_geometry()``."""
    st = np.empty(_mk.PLANAR_STATE_SIZE)
    if _mk.planar_state(T, family, P, g, l2, modes, assembly, st) != OK:
        return MODEL_FAILED, np.empty(0), np.empty((0, 2))
    n = legs.shape[0]
    state = np.empty(6 + 4 * n)
    state[0], state[1] = st[10], st[11]
    state[2], state[3], state[4], state[5] = T[0, 0], T[0, 1], T[1, 0], T[1, 1]
    for m in range(n):
        o = 2 + 4 * legs[m]
        so = 6 + 4 * m
        state[so], state[so + 1], state[so + 2], state[so + 3] = st[o], st[o + 1], st[o + 2], st[o + 3]
    return planar_features(state, const, radius, kind)


@_jit
def lines_features(
    uh: np.ndarray, Jl: np.ndarray, radius: float, kind: int
) -> tuple[int, np.ndarray, np.ndarray]:
    """Any family's lines uh (n, 6) and [M_u; M_h] Jl (n, 6, dof), camera frame (C-contiguous float64),
    → the features of ``kind`` (the generic family and :func:`.fastpath.edge_model`)."""
    return _finish(uh, Jl, radius, kind)


# -- the pose estimate's Gauss–Newton step ------------------------------------------------------
#: gn_solve's status when the caller must take the eigen path (fastpath._eig_solve)
NEEDS_EIGEN_PATH = 1


@_jit
def _normal_equations(N: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(NᵀN (dof, dof), both triangles; Nᵀe (dof,)) of N (k, dof), e (k,)."""
    k, n = N.shape
    b = np.zeros(n)
    A = np.zeros((n, n))
    for i in range(n):
        acc = 0.0
        for m in range(k):
            acc += e[m] * N[m, i]
        b[i] = acc
        for j in range(i, n):
            acc = 0.0
            for m in range(k):
                acc += N[m, i] * N[m, j]
            A[i, j] = acc
            A[j, i] = acc
    return A, b


@_jit
def _cholesky(A: np.ndarray) -> tuple[bool, np.ndarray]:
    """(ok, U upper) with A = UᵀU, as LAPACK's ``dpotrf``: not ok on a non-positive or NaN pivot."""
    n = A.shape[0]
    U = np.zeros((n, n))
    for j in range(n):
        d = A[j, j]
        for m in range(j):
            d -= U[m, j] * U[m, j]
        if not d > 0.0:  # NaN too
            return False, U
        ujj = math.sqrt(d)
        U[j, j] = ujj
        for i in range(j + 1, n):
            acc = A[j, i]
            for m in range(j):
                acc -= U[m, j] * U[m, i]
            U[j, i] = acc / ujj
    return True, U


@_jit
def _cholesky_solve(U: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with UᵀU x = b (U upper, from :func:`_cholesky`): Uᵀ y = b, then U x = y."""
    n = U.shape[0]
    y = np.empty(n)
    for i in range(n):
        acc = b[i]
        for m in range(i):
            acc -= U[m, i] * y[m]
        y[i] = acc / U[i, i]
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        acc = y[i]
        for m in range(i + 1, n):
            acc -= U[i, m] * x[m]
        x[i] = acc / U[i, i]
    return x


@_jit
def _gram2_cond(A: np.ndarray, eig_ratio: float) -> tuple[bool, float, float]:
    """Two columns, NᵀN = A = [[p, q], [q, s]]: (well conditioned, cond(N), det) in closed form —
    λmax = (p+s)/2 + √(((p−s)/2)² + q²), det = ps − q², cond(N) = λmax/√det — well conditioned when
    λmin > ``eig_ratio``·λmax (otherwise the caller takes its exact path)."""
    p, q, s = A[0, 0], A[0, 1], A[1, 1]
    lmax = 0.5 * (p + s) + math.hypot(0.5 * (p - s), q)
    det = p * s - q * q
    if not (lmax > 0 and det > eig_ratio * lmax * lmax):
        return False, math.nan, det
    return True, lmax / math.sqrt(det), det


@_jit
def _solve2(A: np.ndarray, b: np.ndarray, det: float) -> np.ndarray:
    """A x = b for the 2×2 NᵀN of :func:`_gram2_cond` by Cramer's rule."""
    x = np.empty(2)
    x[0] = (A[1, 1] * b[0] - A[0, 1] * b[1]) / det
    x[1] = (A[0, 0] * b[1] - A[0, 1] * b[0]) / det
    return x


@_jit
def gn_solve(J: np.ndarray, r: np.ndarray, cond_max: float, eig_ratio_2: float) -> tuple[int, np.ndarray]:
    """J⁺r (dof,) for J (k, dof) by the normal equations, when they provably give the pseudo-inverse's
    answer (:func:`.fastpath.gn_step`): status 0 and the step, else :data:`NEEDS_EIGEN_PATH`.

    dof > 2: JᵀJ = UᵀU by Cholesky; accepted when ‖U‖_F²·‖U⁻¹‖_F² ≤ ``cond_max`` (then
    cond(JᵀJ) ≤ it), solved by two triangular solves. dof = 2: Cramer's rule when λmin >
    ``eig_ratio_2``·λmax (:func:`_gram2_cond`)."""
    A, b = _normal_equations(J, r)
    n = A.shape[0]
    if n == 2:
        ok2, _, det = _gram2_cond(A, eig_ratio_2)
        return (OK, _solve2(A, b, det)) if ok2 else (NEEDS_EIGEN_PATH, b)
    ok, U = _cholesky(A)
    if not ok:
        return NEEDS_EIGEN_PATH, b
    # ‖U⁻¹‖_F² column by column of the upper-triangular inverse
    Ui = np.zeros((n, n))
    fu = 0.0
    fi = 0.0
    for j in range(n):
        Ui[j, j] = 1.0 / U[j, j]
        for i in range(j - 1, -1, -1):
            acc = 0.0
            for m in range(i + 1, j + 1):
                acc += U[i, m] * Ui[m, j]
            Ui[i, j] = -acc / U[i, i]
        for i in range(j + 1):
            fu += U[i, j] * U[i, j]
            fi += Ui[i, j] * Ui[i, j]
    if not fu * fi <= cond_max:
        return NEEDS_EIGEN_PATH, b
    return OK, _cholesky_solve(U, b)


@_jit
def lsq_solve(N: np.ndarray, e: np.ndarray, eig_ratio: float) -> tuple[int, np.ndarray, float]:
    """(status, N⁺e (dof,), cond(N)) for N (k, dof) by the normal equations (:func:`.fastpath.lsq_twist`):
    cond(N) = √(λmax/λmin) from the eigenvalues of NᵀN (LAPACK's ``dsyevd``, as numpy.linalg.eigvalsh;
    two columns: :func:`_gram2_cond`), the solve by Cholesky when λmin > ``eig_ratio``·λmax — else, or
    for a non-finite N, :data:`NEEDS_EIGEN_PATH`."""
    A, b = _normal_equations(N, e)
    n = A.shape[0]
    if n == 2:
        ok2, cond2, det = _gram2_cond(A, eig_ratio)
        return (OK, _solve2(A, b, det), cond2) if ok2 else (NEEDS_EIGEN_PATH, b, math.nan)
    if not np.all(np.isfinite(A)):  # LAPACK through numba refuses them: the caller's path
        return NEEDS_EIGEN_PATH, b, math.nan
    w = np.linalg.eigvalsh(A)
    wmax, wmin = w[-1], w[0]
    if not (wmax > 0 and wmin > eig_ratio * wmax):
        return NEEDS_EIGEN_PATH, b, math.nan
    ok, U = _cholesky(A)
    if not ok:
        return NEEDS_EIGEN_PATH, b, math.nan
    return OK, _cholesky_solve(U, b), math.sqrt(wmax / wmin)


@_jit
def gram_cond(D: np.ndarray, eig_ratio: float) -> tuple[int, float]:
    """(status, cond(D)) of D (n, m), n ≥ m, from the eigenvalues of DᵀD (:func:`.fastpath.gram_cond`)
    when λmin > ``eig_ratio``·λmax; else, or for a non-finite D, :data:`NEEDS_EIGEN_PATH` (the caller
    takes the singular values)."""
    z = np.zeros(D.shape[0])
    A, _ = _normal_equations(D, z)
    if A.shape[0] == 2:
        ok2, cond2, _ = _gram2_cond(A, eig_ratio)
        return (OK, cond2) if ok2 else (NEEDS_EIGEN_PATH, math.nan)
    if not np.all(np.isfinite(A)):  # LAPACK through numba refuses them: the caller's path
        return NEEDS_EIGEN_PATH, math.nan
    w = np.linalg.eigvalsh(A)
    wmax, wmin = w[-1], w[0]
    if wmax > 0 and wmin > eig_ratio * wmax:
        return OK, math.sqrt(wmax / wmin)
    return NEEDS_EIGEN_PATH, math.nan


@_jit
def se3_move(T: np.ndarray, step: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """T·exp(ν̂) (4, 4) for a reduced twist ``step`` (dof,) over ``axes`` (dof,) int64 (indices into
    (vx, vy, vz, ωx, ωy, ωz), mobile frame): the closed form of :func:`.fastpath.move`, a pure
    translation (planar robots) as [R, R v + t]."""
    x = np.zeros(6)
    for k in range(axes.shape[0]):
        x[axes[k]] = step[k]
    v0, v1, v2, w0, w1, w2 = x[0], x[1], x[2], x[3], x[4], x[5]
    out = np.empty((4, 4))
    out[3, 0], out[3, 1], out[3, 2], out[3, 3] = 0.0, 0.0, 0.0, 1.0
    if w0 == 0.0 and w1 == 0.0 and w2 == 0.0:
        for i in range(3):
            out[i, 0], out[i, 1], out[i, 2] = T[i, 0], T[i, 1], T[i, 2]
            out[i, 3] = T[i, 0] * v0 + T[i, 1] * v1 + T[i, 2] * v2 + T[i, 3]
        return out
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
    for i in range(3):
        p0, p1, p2, p3 = T[i, 0], T[i, 1], T[i, 2], T[i, 3]
        out[i, 0] = p0 * r00 + p1 * r10 + p2 * r20
        out[i, 1] = p0 * r01 + p1 * r11 + p2 * r21
        out[i, 2] = p0 * r02 + p1 * r12 + p2 * r22
        out[i, 3] = p0 * t0 + p1 * t1 + p2 * t2 + p3
    return out


@_jit
def gn_move(
    T: np.ndarray,
    J: np.ndarray,
    r: np.ndarray,
    axes: np.ndarray,
    max_norm: float,
    cond_max: float,
    eig_ratio_2: float,
) -> tuple[int, np.ndarray, float]:
    """One Gauss–Newton step of the pose estimate: (status, T·exp(ν̂), ‖ν‖) with ν = J⁺r (:func:`gn_solve`)
    scaled down to ``max_norm`` when longer (the estimate's damping). Status :data:`NEEDS_EIGEN_PATH`:
    the caller solves (T returned unchanged, norm NaN)."""
    status, step = gn_solve(J, r, cond_max, eig_ratio_2)
    if status != OK:
        return status, T, math.nan
    ss = 0.0
    for k in range(step.shape[0]):
        ss += step[k] * step[k]
    norm = math.sqrt(ss)
    if norm > max_norm:
        scale = max_norm / norm
        for k in range(step.shape[0]):
            step[k] *= scale
    return OK, se3_move(T, step, axes), norm


# -- the command: the twist and the monitor's two condition numbers in one call --------------------
@_jit
def lsq_and_cond(
    N: np.ndarray, e: np.ndarray, D: np.ndarray, eig_ratio: float, cond_eig_ratio: float
) -> tuple[int, np.ndarray, float, int, float]:
    """(status, N⁺e, cond(N)) of :func:`lsq_solve` and (status, cond(D)) of :func:`gram_cond` — the
    leg laws' twist and the monitor's condition numbers — in one call (each status as there)."""
    status, x, cond_n = lsq_solve(N, e, eig_ratio)
    status_d, cond_d = gram_cond(D, cond_eig_ratio)
    return status, x, cond_n, status_d, cond_d


# -- a leg law's whole command in one call (issue 11) ---------------------------------------------
# ``LegLaw._fast_command``: the measurement's finiteness check (``Law.compute``), the pose estimate's
# Gauss–Newton loop (``LegLaw.estimate_pose``), the law's error and interaction (``LegLaw._step``),
# D_inv (``robot.dinv_compiled``), the twist and the monitor's two condition numbers
# (:func:`lsq_and_cond`) — each by the same kernels as the separate calls, in the same order — in
# one call per frame: the Python round trips between them (argument checks, the boxing of every
# returned array) cost more than their arithmetic. Any condition the separate calls handle in Python
# (a model failure, a rank-deficient step, an RMS misfit, an ill-conditioned N or D_inv, too few
# valid rows, a non-finite measurement or model) returns :data:`TAKE_GENERAL_PATH`: the law then runs
# the separate calls from the same state, which decide (and raise or stop with their messages) — the
# kernel changes no state.

#: the law kernels' status where the law must run its general path
TAKE_GENERAL_PATH = 7

#: the law kernels' ``lc`` (law constants, float64): cam_T_base (16, row-major; the distance legs'
#: camera), then :data:`LAW_PRM_SIZE` parameters — leg radius (m), the estimate's damping max_norm,
#: cond_max and eig_ratio_2 of :func:`gn_move`, eig_ratio and cond_eig_ratio of :func:`lsq_and_cond`,
#: geodesic (1.0/0.0) — then the desired features s_d (k_law,) and −[s_d]× per 3-vector (k_law/3
#: 3×3 blocks, row-major; zeros for a difference law)
LAW_PRM_SIZE = 7
LAW_CONST_HEAD = 16 + LAW_PRM_SIZE


@_jit
def _all_finite(a: np.ndarray) -> bool:
    """Every entry of ``a`` (1-D) finite (a loop: numba compiles no generator into ``all``)."""
    for i in range(a.shape[0]):  # noqa: SIM110
        if not math.isfinite(a[i]):
            return False
    return True


@_jit
def _law_inputs_ok(
    s_est: np.ndarray,
    vmask_est: np.ndarray,
    s_law: np.ndarray,
    vmask_law: np.ndarray,
    lc: np.ndarray,
    dof: int,
    f0: np.ndarray,
    f1: np.ndarray,
    f2: np.ndarray,
    f3: np.ndarray,
) -> bool:
    """The checks before the estimate: the measurement's arrays f0..f3 finite
    (``Law.compute``'s ``measurement_finite``), the layouts consistent, and at least DOF valid rows of
    the law's features (``LegLaw._valid_rows``: 3 per valid 3-vector of ``vmask_law``)."""
    if not (
        _all_finite(f0.ravel())
        and _all_finite(f1.ravel())
        and _all_finite(f2.ravel())
        and _all_finite(f3.ravel())
    ):
        return False
    k_law, k_est = s_law.shape[0], s_est.shape[0]
    if k_law == 0 or k_law % 3 or (k_est != k_law and k_est != 2 * k_law):
        return False
    if vmask_law.shape[0] * 3 != k_law or vmask_est.shape[0] * 3 != k_est:
        return False
    if lc.shape[0] != LAW_CONST_HEAD + 4 * k_law:
        return False
    n = 0
    for v in range(vmask_law.shape[0]):
        if vmask_law[v]:
            n += 3
    return n >= dof


@_jit
def _compact_rows(x: np.ndarray, vmask: np.ndarray) -> np.ndarray:
    """The rows of ``x`` (k,) whose 3-vector is valid (``vmask`` (k/3,) bool): x[repeat(vmask, 3)]."""
    n_sel = 0
    for v in range(vmask.shape[0]):
        if vmask[v]:
            n_sel += 3
    out = np.empty(n_sel)
    m = 0
    for i in range(x.shape[0]):
        if vmask[i // 3]:
            out[m] = x[i]
            m += 1
    return out


@_jit
def _masked_gn(
    T: np.ndarray,
    s: np.ndarray,
    J: np.ndarray,
    target: np.ndarray,
    vmask: np.ndarray,
    axes: np.ndarray,
    prm: np.ndarray,
) -> tuple[int, np.ndarray, np.ndarray, float]:
    """(gn status, r, T·exp(ν̂), ‖ν‖) of :func:`gn_move` on the valid rows of the model's (s (k,),
    J (k, dof)) — those of the valid 3-vectors, ``vmask`` (k/3,) bool: r = target − s[rows], J[rows]
    (``target`` the valid measured rows, :func:`_compact_rows`), as ``LegLaw.estimate_pose``."""
    k = s.shape[0]
    n_sel = target.shape[0]
    r = np.empty(n_sel)
    if n_sel == k:  # every row valid: J itself
        for i in range(k):
            r[i] = target[i] - s[i]
        gs, T_next, norm = gn_move(T, J, r, axes, prm[1], prm[2], prm[3])
        return gs, r, T_next, norm
    dof = J.shape[1]
    Jr = np.empty((n_sel, dof))
    m = 0
    for i in range(k):
        if vmask[i // 3]:
            r[m] = target[m] - s[i]
            for c in range(dof):
                Jr[m, c] = J[i, c]
            m += 1
    gs, T_next, norm = gn_move(T, Jr, r, axes, prm[1], prm[2], prm[3])
    return gs, r, T_next, norm


@_jit
def _estimate_done(norm: float, cold: int, it: int, min_iter: int) -> bool:
    """``LegLaw.estimate_pose``'s stop test after iteration ``it`` (step ‖ν‖ = ``norm``)."""
    return norm < 1e-10 or (cold == 0 and it + 1 >= min_iter and norm < 1e-4)


@_jit
def _law_tail(
    T: np.ndarray,
    J: np.ndarray,
    r: np.ndarray,
    max_rms: float,
    s_law: np.ndarray,
    vmask_law: np.ndarray,
    lc: np.ndarray,
    D: np.ndarray,
) -> tuple[int, np.ndarray]:
    """After the estimate (T̂, the last evaluation's J (k_est, dof), its residual r): the RMS check of
    ``LegLaw.estimate_pose``, the law's error and interaction on its valid rows (``LegLaw._step``),
    the twist and the condition numbers (:func:`lsq_and_cond`).

    Geodesic: e = −[s_d]× s, N = −[s_d]× J per 3-vector (the diagonal blocks of
    ``LegLaw._neg_skew_d``); otherwise e = s − s_d, N = J (``lc``: see :data:`LAW_CONST_HEAD`). The
    law's row 3v + a is the estimator's row 3·(k_est/k_law)·v + a (the same features, or the
    directions of fitted lines (u, h)); ``vmask_law`` (k_law/3,) bool the law's valid 3-vectors.

    Returns (status, out): out = [T̂ (16, row-major), N⁺e (dof), cond(N), cond(D), ‖e‖, e (valid
    rows), D (n·dof, row-major)]; status :data:`TAKE_GENERAL_PATH` (out empty) where a separate call
    would take a Python path."""
    empty = np.empty(0)
    rms = math.sqrt(np.dot(r, r) / r.shape[0]) if r.shape[0] else math.inf
    if not rms <= max_rms:
        return TAKE_GENERAL_PATH, empty
    if not (np.all(np.isfinite(J)) and _all_finite(s_law)):  # the dense products would spread it
        return TAKE_GENERAL_PATH, empty
    k_law = s_law.shape[0]
    stride = 3 * (J.shape[0] // k_law)
    dof = J.shape[1]
    n_sel = 0
    for v in range(vmask_law.shape[0]):
        if vmask_law[v]:
            n_sel += 3
    e = np.empty(n_sel)
    N = np.empty((n_sel, dof))
    geodesic = lc[16 + 6] != 0.0
    desired = LAW_CONST_HEAD
    blocks = LAW_CONST_HEAD + k_law
    m = 0
    for j in range(k_law):
        v, a = j // 3, j % 3
        if not vmask_law[v]:
            continue
        o = stride * v
        if geodesic:
            ob = blocks + 9 * v + 3 * a
            g0, g1, g2 = lc[ob], lc[ob + 1], lc[ob + 2]
            e[m] = g0 * s_law[3 * v] + g1 * s_law[3 * v + 1] + g2 * s_law[3 * v + 2]
            for c in range(dof):
                N[m, c] = g0 * J[o, c] + g1 * J[o + 1, c] + g2 * J[o + 2, c]
        else:
            e[m] = s_law[j] - lc[desired + j]
            for c in range(dof):
                N[m, c] = J[o + a, c]
        m += 1
    st, x, cond_n, st_d, cond_d = lsq_and_cond(N, e, D, lc[16 + 4], lc[16 + 5])
    if st != OK or st_d != OK:
        return TAKE_GENERAL_PATH, empty
    nd = D.shape[0] * D.shape[1]
    out = np.empty(16 + dof + 3 + n_sel + nd)
    for i in range(4):
        for c in range(4):
            out[4 * i + c] = T[i, c]
    o = 16
    for c in range(dof):
        out[o + c] = x[c]
    o += dof
    out[o], out[o + 1], out[o + 2] = cond_n, cond_d, math.sqrt(np.dot(e, e))
    o += 3
    for i in range(n_sel):
        out[o + i] = e[i]
    o += n_sel
    for i in range(D.shape[0]):
        for c in range(D.shape[1]):
            out[o + D.shape[1] * i + c] = D[i, c]
    return OK, out


@_jit
def distance_law(
    const: np.ndarray,
    A: np.ndarray,
    B: np.ndarray,
    T0: np.ndarray,
    kind: int,
    cold: int,
    min_iter: int,
    max_rms: float,
    s_est: np.ndarray,
    vmask_est: np.ndarray,
    s_law: np.ndarray,
    vmask_law: np.ndarray,
    lc: np.ndarray,
    axes: np.ndarray,
    f0: np.ndarray,
    f1: np.ndarray,
    f2: np.ndarray,
    f3: np.ndarray,
) -> tuple[int, np.ndarray]:
    """A leg law's command on distance legs (the output: :func:`_law_tail`).

    Args: const as :func:`distance_features`; A, B (n, 3) the robot's base and platform joints (m)
    for D_inv (:func:`.model_kernels.distance_dinv`); T0 (4, 4) the estimate's start; kind the
    estimator's features (:data:`KIND_CODES`); cold 1 on a cold start (≤ 50 iterations, else ≤ 10 and
    at least ``min_iter``); max_rms the estimate's residual bound; s_est (k_est,) the measured
    features the estimate fits, vmask_est (k_est/3,) bool their valid 3-vectors; s_law (k_law,) and
    vmask_law the law's; lc the law's constants (:data:`LAW_CONST_HEAD`); axes (dof,) int64; f0..f3
    the measurement's cam_T_pattern (4, 4), edges (n, 2, 3), directions and moments (n, 3) (empty
    stand-ins when absent), for the finiteness check."""
    if not _law_inputs_ok(s_est, vmask_est, s_law, vmask_law, lc, axes.shape[0], f0, f1, f2, f3):
        return TAKE_GENERAL_PATH, np.empty(0)
    cam_T_base = lc[:16].reshape((4, 4))
    prm = lc[16:LAW_CONST_HEAD]
    target = _compact_rows(s_est, vmask_est)
    T = T0
    J, r = np.empty((0, 0)), np.empty(0)
    for it in range(50 if cold else 10):
        status, s, J = distance_features(cam_T_base, T, const, prm[0], kind)
        if status != OK or s.shape[0] != s_est.shape[0]:
            return TAKE_GENERAL_PATH, np.empty(0)
        gs, r, T_next, norm = _masked_gn(T, s, J, target, vmask_est, axes, prm)
        if gs != OK:
            return TAKE_GENERAL_PATH, np.empty(0)
        if _estimate_done(norm, cold, it, min_iter):
            if norm >= 1e-10:
                T = T_next
            break
        T = T_next
    D = np.empty((A.shape[0], axes.shape[0]))
    if _mk.distance_dinv(T, A, B, axes, D) != OK:
        return TAKE_GENERAL_PATH, np.empty(0)
    return _law_tail(T, J, r, max_rms, s_law, vmask_law, lc, D)


@_jit
def par4_law(
    points: np.ndarray,
    attach: np.ndarray,
    psis: np.ndarray,
    rod_e: np.ndarray,
    l: float,
    L: float,
    kappa: float,
    theta_limit: float,
    elbow: float,
    legs: np.ndarray,
    const: np.ndarray,
    T0: np.ndarray,
    kind: int,
    cold: int,
    min_iter: int,
    max_rms: float,
    s_est: np.ndarray,
    vmask_est: np.ndarray,
    s_law: np.ndarray,
    vmask_law: np.ndarray,
    lc: np.ndarray,
    axes: np.ndarray,
    f0: np.ndarray,
    f1: np.ndarray,
    f2: np.ndarray,
    f3: np.ndarray,
) -> tuple[int, np.ndarray]:
    """:func:`distance_law` for the Par4: the geometry (``Par4Robot.kernel_geometry()``), legs and const
    of :func:`par4_pose_features`, D_inv by :func:`.model_kernels.par4_dinv`."""
    if not _law_inputs_ok(s_est, vmask_est, s_law, vmask_law, lc, axes.shape[0], f0, f1, f2, f3):
        return TAKE_GENERAL_PATH, np.empty(0)
    prm = lc[16:LAW_CONST_HEAD]
    target = _compact_rows(s_est, vmask_est)
    T = T0
    J, r = np.empty((0, 0)), np.empty(0)
    for it in range(50 if cold else 10):
        status, s, J = par4_pose_features(
            T, points, attach, psis, rod_e, l, L, kappa, theta_limit, elbow, legs, const, prm[0], kind
        )
        if status != OK or s.shape[0] != s_est.shape[0]:
            return TAKE_GENERAL_PATH, np.empty(0)
        gs, r, T_next, norm = _masked_gn(T, s, J, target, vmask_est, axes, prm)
        if gs != OK:
            return TAKE_GENERAL_PATH, np.empty(0)
        if _estimate_done(norm, cold, it, min_iter):
            if norm >= 1e-10:
                T = T_next
            break
        T = T_next
    D = np.empty((4, 4))
    if _mk.par4_dinv(T, points, attach, psis, rod_e, l, L, kappa, theta_limit, elbow, D) != OK:
        return TAKE_GENERAL_PATH, np.empty(0)
    return _law_tail(T, J, r, max_rms, s_law, vmask_law, lc, D)


@_jit
def planar_law(
    family: int,
    P: np.ndarray,
    g: np.ndarray,
    l2: np.ndarray,
    modes: np.ndarray,
    assembly: float,
    legs: np.ndarray,
    const: np.ndarray,
    T0: np.ndarray,
    kind: int,
    cold: int,
    min_iter: int,
    max_rms: float,
    s_est: np.ndarray,
    vmask_est: np.ndarray,
    s_law: np.ndarray,
    vmask_law: np.ndarray,
    lc: np.ndarray,
    axes: np.ndarray,
    f0: np.ndarray,
    f1: np.ndarray,
    f2: np.ndarray,
    f3: np.ndarray,
) -> tuple[int, np.ndarray]:
    """:func:`distance_law` for the planar two-leg robots: the geometry
    (``PlanarTwoLegRobot.kernel_geometry()``), legs and const of :func:`planar_pose_features`, D_inv
    by :func:`.model_kernels.planar_dinv`."""
    if not _law_inputs_ok(s_est, vmask_est, s_law, vmask_law, lc, axes.shape[0], f0, f1, f2, f3):
        return TAKE_GENERAL_PATH, np.empty(0)
    prm = lc[16:LAW_CONST_HEAD]
    target = _compact_rows(s_est, vmask_est)
    T = T0
    J, r = np.empty((0, 0)), np.empty(0)
    for it in range(50 if cold else 10):
        status, s, J = planar_pose_features(T, family, P, g, l2, modes, assembly, legs, const, prm[0], kind)
        if status != OK or s.shape[0] != s_est.shape[0]:
            return TAKE_GENERAL_PATH, np.empty(0)
        gs, r, T_next, norm = _masked_gn(T, s, J, target, vmask_est, axes, prm)
        if gs != OK:
            return TAKE_GENERAL_PATH, np.empty(0)
        if _estimate_done(norm, cold, it, min_iter):
            if norm >= 1e-10:
                T = T_next
            break
        T = T_next
    D = np.empty((2, 2))
    if _mk.planar_dinv(T, family, P, g, l2, modes, assembly, D) != OK:
        return TAKE_GENERAL_PATH, np.empty(0)
    return _law_tail(T, J, r, max_rms, s_law, vmask_law, lc, D)
