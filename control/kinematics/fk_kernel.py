"""Compiled kernels of the kinematics (numba): the distance-leg robots' Newton FK.

The simulator's plant solves the TRUE geometry's FK once per camera frame; in numpy each Newton
iteration (IKM, D_inv, a 6×6 solve, the pose update) cost ~0.1 ms of call overhead on 6-vectors, here
the whole solve takes a few µs. Imported on first use by :mod:`.distance_leg` (importing numba
costs ≈0.25 s CPU); compiled through :func:`jointfree.numba_kernels.njit_cached` (cached on disk
across processes where a cache directory is writable). The reference is
:meth:`ParallelRobot.fkm_solve` (hil_tests/test_sim_fast_kernels.py compares them).

Its leg vectors R·B_i + t − A_i and its SE(3) exponential are the same mathematics as the laws' model
kernels (:func:`jointfree.control.laws.kernels.distance_features`, ``se3_move``), written
separately on purpose: this solves the simulator's TRUTH (the plant's pose), and a truth computed by
the model's own code would hide the model's bugs from every closed-loop test. Each side is checked
against its own numpy reference instead (``ParallelRobot.fkm_solve`` here; ``LineModel`` and
``interaction.se3_exp_fast`` for the laws).
"""

from __future__ import annotations

import math

import numpy as np

from jointfree.numba_kernels import njit_cached


@njit_cached
def solve_in_place(M: np.ndarray, x: np.ndarray) -> bool:
    """x ← M⁻¹ x for a square M (n, n), by Gaussian elimination with partial pivoting (M is overwritten).

    Written out rather than ``np.linalg.solve``: inside numba that pulls in the LAPACK bindings, whose
    compilation took ~6 s against ~0.5 s for this (the kernel compiles once per machine and source).
    False, with x undefined, when M is singular or nearly so (a pivot below 1e-10 of the largest
    entry: condition ≳ 1e10), where the reference's least squares is the one to decide."""
    n = x.shape[0]
    big = 0.0
    for i in range(n):
        for j in range(n):
            big = max(big, abs(M[i, j]))
    if not (big > 0.0 and big < math.inf):
        return False
    for k in range(n):
        p = k
        for i in range(k + 1, n):
            if abs(M[i, k]) > abs(M[p, k]):
                p = i
        if not abs(M[p, k]) > 1e-10 * big:
            return False
        if p != k:
            for j in range(n):
                M[k, j], M[p, j] = M[p, j], M[k, j]
            x[k], x[p] = x[p], x[k]
        for i in range(k + 1, n):
            f = M[i, k] / M[k, k]
            for j in range(k, n):
                M[i, j] -= f * M[k, j]
            x[i] -= f * x[k]
    for k in range(n - 1, -1, -1):
        acc = x[k]
        for j in range(k + 1, n):
            acc -= M[k, j] * x[j]
        x[k] = acc / M[k, k]
    return True


@njit_cached
def _copy44(src: np.ndarray, dst: np.ndarray) -> None:
    """dst[:, :] = src for (4, 4) arrays, by elements: numba's slice assignment alone took ~10 s to
    compile (its shape-mismatch error path)."""
    for r in range(4):
        for c in range(4):
            dst[r, c] = src[r, c]


@njit_cached
def fk_newton(
    A: np.ndarray,
    B: np.ndarray,
    axes: np.ndarray,
    q: np.ndarray,
    T0: np.ndarray,
    tol: float,
    max_iter: int,
    T_out: np.ndarray,
) -> tuple[int, int, float]:
    """Newton FK of a distance-leg robot with as many legs as DOF (see ``DistanceLegRobot.fkm_solve``).

    The iterations of :meth:`ParallelRobot.fkm_solve` written out: err = q − IKM(T), J = D_inv(T)
    (rows [u_mᵀ, (B_i × u_m)ᵀ] over ``axes``), stop when ‖err‖ < ``tol``, else T ← T·exp(J⁻¹ err),
    the step damped to a norm of 0.2.

    Args:
        A: (n, 3) base joints, fixed frame, m. B: (n, 3) platform joints, mobile frame, m.
        axes: (dof,) = (n,) int64 twist axes (indices into (vx, vy, vz, ωx, ωy, ωz)).
        q: (n,) finite leg lengths, m. T0: (4, 4) the guess. tol: residual bound, m.
        max_iter: iterations at most. T_out: (4, 4) written with the pose when converged.

    Returns:
        (status, iterations, residual): status 0 converged (T_out holds the pose), 1 not — a leg of
        zero or non-finite length, a singular D_inv, or no convergence; the caller then runs the
        reference iterations for the reason.
    """
    n = A.shape[0]
    dof = axes.shape[0]
    T = T0.copy()
    err = np.empty(n)
    J = np.empty((n, dof))
    row = np.empty(6)
    full = np.zeros(6)
    E = np.zeros((4, 4))
    E[3, 3] = 1.0  # exp(ν̂)'s last row
    residual = np.inf
    for it in range(1, max_iter + 1):
        ss = 0.0
        for i in range(n):
            b0, b1, b2 = B[i, 0], B[i, 1], B[i, 2]
            d0 = T[0, 0] * b0 + T[0, 1] * b1 + T[0, 2] * b2 + T[0, 3] - A[i, 0]
            d1 = T[1, 0] * b0 + T[1, 1] * b1 + T[1, 2] * b2 + T[1, 3] - A[i, 1]
            d2 = T[2, 0] * b0 + T[2, 1] * b1 + T[2, 2] * b2 + T[2, 3] - A[i, 2]
            li = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            if not (li >= 1e-9 and li < math.inf):  # NaN too
                return 1, it, residual
            m0 = (T[0, 0] * d0 + T[1, 0] * d1 + T[2, 0] * d2) / li  # Rᵀ u, mobile frame
            m1 = (T[0, 1] * d0 + T[1, 1] * d1 + T[2, 1] * d2) / li
            m2 = (T[0, 2] * d0 + T[1, 2] * d1 + T[2, 2] * d2) / li
            row[0], row[1], row[2] = m0, m1, m2
            row[3], row[4], row[5] = b1 * m2 - b2 * m1, b2 * m0 - b0 * m2, b0 * m1 - b1 * m0
            for k in range(dof):
                J[i, k] = row[axes[k]]
            e = q[i] - li
            err[i] = e
            ss += e * e
        residual = math.sqrt(ss)
        if residual < tol:
            _copy44(T, T_out)
            return 0, it, residual
        if not solve_in_place(J, err):  # err ← J⁻¹ err: the Newton step
            return 1, it, residual
        sn = 0.0
        for k in range(dof):
            sn += err[k] * err[k]
        sn = math.sqrt(sn)
        scale = 0.2 / sn if sn > 0.2 else 1.0
        for k in range(6):
            full[k] = 0.0
        for k in range(dof):
            full[axes[k]] = err[k] * scale
        # T ← T·exp(ν̂): base.se3_exp's closed form (base.rotation_from_rotvec's series below 1e-8 rad)
        x, y, z = full[3], full[4], full[5]
        t2 = x * x + y * y + z * z
        if t2 < 1e-16:
            a, b = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
        else:
            th = math.sqrt(t2)
            a, b = math.sin(th) / th, (1.0 - math.cos(th)) / t2
        E[0, 0], E[0, 1], E[0, 2] = 1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y
        E[1, 0], E[1, 1], E[1, 2] = b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x
        E[2, 0], E[2, 1], E[2, 2] = b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y)
        # translation V·v with V = I + c1·[ω]× + c2·[ω]×², [ω]×²·v = ω(ω·v) − θ²·v
        th = math.sqrt(t2)
        if th < 1e-12:
            c1, c2 = 0.5, 0.0
        else:
            c1, c2 = (1.0 - math.cos(th)) / th**2, (th - math.sin(th)) / th**3
        v0, v1, v2 = full[0], full[1], full[2]
        wv = x * v0 + y * v1 + z * v2
        E[0, 3] = v0 + c1 * (y * v2 - z * v1) + c2 * (x * wv - t2 * v0)
        E[1, 3] = v1 + c1 * (z * v0 - x * v2) + c2 * (y * wv - t2 * v1)
        E[2, 3] = v2 + c1 * (x * v1 - y * v0) + c2 * (z * wv - t2 * v2)
        for r in range(3):  # rows of T·E (the last row stays (0, 0, 0, 1))
            r0, r1, r2, r3 = T[r, 0], T[r, 1], T[r, 2], T[r, 3]
            for c in range(4):
                T[r, c] = r0 * E[0, c] + r1 * E[1, c] + r2 * E[2, c] + r3 * E[3, c]
    if residual < 1e-9:
        _copy44(T, T_out)
        return 0, max_iter, residual
    return 1, max_iter, residual
