"""Self-calibration methods of paper 000 §4 and §5.2 for distance-leg robots (q_i = |R·B_i + t − A_i|).

Each method is a function over recorded data, solved leg by leg with ``scipy.optimize.least_squares``
(the legs share no parameter). With ``L_ij = R_j·B_i + t_j − A_i`` for the measured pose j:

- ``joint-values`` (eq 29): (q_ij + q0_i)² − |L_ij|² = 0; unknowns q0_i, A_i, B_i. Needs joint sensor
  readings q_ij: for comparison only (the simulator has them).
- ``rough-limits`` (eq 20): q_ij − |L_ij| = 0 with q_ij the limits' rough known values; unknowns A_i, B_i.
  Any error of the assumed limit lengths goes straight into A_i, B_i: a bias the pose noise alone
  does not show. So the rough limits carry a stated one-σ uncertainty ``limit_std_m`` (default
  :data:`DEFAULT_ROUGH_LIMIT_STD_M`), modelled as one unknown offset δ_i per leg common to both of its
  limits (the joint zero, paper 000 §5.1's joint offsets: the stroke between the stops is known better
  than where it starts), and :func:`with_limit_offset_prior` (shared with the Par4's rough-limits) adds
  its effect to the covariance and tests the data for it (``extra["model_bias"]``).
- ``pairs`` (eqs 21/30): |L_ij|² = |L_ik|² for every pair j ≠ k with leg i at the same limit; unknowns
  A_i, B_i only. Solved in the equivalent form |L_ij|² − ℓ²_{i,s(j)} = 0 with the two (unknown) limit
  lengths ℓ_i,min, ℓ_i,max as nuisance parameters: for a group of n_g configurations
  Σ_{j<k}(a_j − a_k)² = n_g·min_ℓ Σ_j (a_j − ℓ²)², so weighting each group's residuals by √n_g gives
  exactly the minimiser of eq 30 (``pairs_cost`` evaluates eq 30 literally; the tests check the
  solution minimises it). This form has one residual per measured pose, so the noise of the
  residuals is independent and the standard deviations from the Jacobian are honest.
- ``differential`` (eq 19): D_inv,i(T_j)·τ_j = s_j·v_i for the same commanded joint velocity v_i of leg i
  in several configurations (s_j = ±1 its sign); unknowns A_i, B_i, v_i.

Standard deviations: cov = σ²·H⁻¹(JᵀW²J)H⁻¹ with H = JᵀWJ (W the √n_g weights, identity elsewhere) and
σ² = Σr²/(m − p) from the unweighted residuals at the solution. Identifiability: the column-scaled
Jacobian must have full rank and a condition number below ``cond_max``; otherwise the data set cannot
determine the parameters and a :class:`CalibrationError` says which leg and why.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.stats import t as student_t

from jointfree.control.calibration.data import CalibrationResult, DifferentialRecording, LimitRecording
from jointfree.control.kinematics.distance_leg import DistanceLegRobot
from jointfree.errors import CalibrationError

METHODS = ("pairs", "rough-limits", "joint-values", "differential")
COND_MAX = 1e7  # of the column-scaled Jacobian: beyond it noise of 1e-7 relative swamps a parameter
RANK_TOL = 1e-10
# One σ of the rough limit lengths when the user states none (m): a few millimetres of joint zero, the
# size of the real hexapod's joint offsets (RMS 2.9 mm, largest 4.8 mm, hexapod_geometry.json).
DEFAULT_ROUGH_LIMIT_STD_M = 3e-3
# Two-sided p value below which the data contradict the assumed limits (the model bias flag): 1e-3 keeps
# false alarms rare over the 4-6 legs of a run while a bias of ~4 of its own σ is flagged.
BIAS_P_VALUE = 1e-3


@dataclass(frozen=True)
class LegSolution:
    """One leg's least-squares solution: parameters, covariance, condition, residuals."""

    x: np.ndarray
    cov: np.ndarray
    condition: float
    residuals: np.ndarray  # unweighted, in the method's residual unit


def identifiability(J: np.ndarray) -> tuple[int, float]:
    """(rank, condition number) of J (m, p) with unit-norm columns (units and scales removed)."""
    norms = np.linalg.norm(J, axis=0)
    if np.any(norms == 0):
        return int(np.count_nonzero(norms)), np.inf
    s = np.linalg.svd(J / norms, compute_uv=False)
    rank = int(np.count_nonzero(s > s[0] * RANK_TOL))
    return rank, float(s[0] / s[-1]) if s[-1] > 0 else np.inf


def solve_leg(
    leg: int,
    names: list[str],
    fun: Callable[[np.ndarray], np.ndarray],
    jac: Callable[[np.ndarray], np.ndarray] | str,
    x0: np.ndarray,
    weights: np.ndarray,
    cond_max: float,
) -> LegSolution:
    """Weighted least squares of ``fun`` (one leg), identifiability check, covariance (see module doc).

    ``names`` name the unknowns in error messages; ``jac`` is the analytic Jacobian of ``fun`` or a
    finite-difference scheme name. Raises CalibrationError for too few equations, a diverged solver, a
    rank-deficient or an ill-conditioned (condition > ``cond_max``) data set.
    """
    m, p = weights.size, x0.size
    if m <= p:
        raise CalibrationError(
            f"leg {leg + 1}: {m} equations for {p} unknowns ({', '.join(names)}): need more configurations"
        )

    def wfun(x: np.ndarray) -> np.ndarray:
        return weights * fun(x)

    if callable(jac):
        jac_fn = jac

        def wjac(x: np.ndarray) -> np.ndarray:
            return weights[:, None] * jac_fn(x)

        res = least_squares(wfun, x0, jac=wjac, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    else:
        res = least_squares(wfun, x0, jac="3-point", method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    if not np.all(np.isfinite(res.x)):
        raise CalibrationError(f"leg {leg + 1}: the solver diverged ({res.message})")
    Jw = np.asarray(res.jac)
    rank, cond = identifiability(Jw)
    if rank < p:
        raise CalibrationError(
            f"leg {leg + 1}: the data set does not determine {', '.join(names)} (Jacobian rank {rank} < {p}): "
            "add configurations that move this leg's direction more"
        )
    if cond > cond_max:
        raise CalibrationError(
            f"leg {leg + 1}: ill-conditioned data set (condition number {cond:.3g} > {cond_max:.3g}): "
            "widen the joint limits or add configurations"
        )
    r = fun(res.x)
    # Weighted least squares with weights w that are not 1/σ: δx = −H⁻¹JᵀW²r, H = JᵀW²J = JwᵀJw, so
    # cov = σ²·H⁻¹(JᵀW⁴J)H⁻¹ with JᵀW⁴J = Jwᵀ·W²·Jw; it reduces to σ²(JᵀJ)⁻¹ for equal weights.
    H_inv = np.linalg.inv(Jw.T @ Jw)
    sigma2 = float(r @ r) / (m - p)
    meat = Jw.T @ (weights[:, None] ** 2 * Jw)
    cov = sigma2 * H_inv @ meat @ H_inv
    return LegSolution(res.x, cov, cond, r)


def with_limit_offset_prior(
    sol: LegSolution, J: np.ndarray, J_offset: np.ndarray, prior_std: float
) -> tuple[LegSolution, np.ndarray, dict[str, float | bool]]:
    """Account for an unknown offset δ (one scalar per leg, prior N(0, prior_std²)) of the assumed limits.

    The true joint value at a limit is the assumed one plus δ. A rough-limits fit holds the assumed
    values fixed, so their error biases the estimate by S·δ with S = dx̂/dδ = (JᵀJ)⁻¹Jᵀ·J_offset (the
    "consider parameter" of the Gauss-Newton step: the residual at the true parameters is −J_offset·δ).
    The returned solution's covariance is cov + prior_std²·S·Sᵀ, so the reported σ cover the bias the
    prior allows; the joint covariance of (x̂ − x_true, δ) (p + 1, p + 1) is returned too, for quantities
    that themselves depend on δ (the Par4's sphere centres sit at the true stops). The data themselves
    are also asked (a t test of δ, linearised at the solution): the residual is regressed on the part of
    J_offset outside the columns of J, giving the offset the data prefer, δ̂ ± σ(δ̂) (σ² from the
    relaxed fit's m − p − 1 residual dof), ``flagged`` when its two-sided p value is below
    :data:`BIAS_P_VALUE`: the assumed limits are then contradicted beyond the pose noise (state a larger
    ``prior_std``, or use the pairs method, which needs no limit value).

    Args:
        sol: the rough-limits solution (unweighted residuals r (m,), cov (p, p) from the noise).
        J: (m, p) dr/dx at the solution, unweighted.
        J_offset: (m,) dr/dδ at the solution (δ in the unit of the assumed joint values, m or rad).
        prior_std: one σ of δ; 0 keeps the covariance as it is.
    Returns:
        The solution with the widened covariance, the joint covariance of (x̂ − x_true, δ), and the
        test: ``offset`` (δ̂), ``offset_std``, ``t``, ``p_value``, ``flagged``.
    """
    J = np.asarray(J, dtype=float)
    c = np.asarray(J_offset, dtype=float)
    m, p = J.shape
    S = np.linalg.solve(J.T @ J, J.T @ c)
    var = prior_std**2
    cov = sol.cov + var * np.outer(S, S)
    joint = np.block([[cov, var * S[:, None]], [var * S[None, :], np.array([[var]])]])
    # The offset's column with the fitted parameters' directions removed (J's column space projected out).
    c_perp = c - J @ S
    n2 = float(c_perp @ c_perp)
    r = sol.residuals
    test: dict[str, float | bool] = {"offset": 0.0, "offset_std": float("inf"), "t": 0.0, "p_value": 1.0}
    if n2 > 1e-12 * max(float(c @ c), 1e-300) and m > p + 1:
        delta = -float(c_perp @ r) / n2  # r ≈ −c_perp·δ at the solution
        rss_relaxed = max(float(r @ r) - delta**2 * n2, 0.0)
        std = float(np.sqrt(rss_relaxed / (m - p - 1) / n2))
        t = delta / std if std > 0 else float("inf")
        test = {
            "offset": delta,
            "offset_std": std,
            "t": t,
            "p_value": float(2 * student_t.sf(abs(t), m - p - 1)),
        }
    test["flagged"] = bool(test["p_value"] < BIAS_P_VALUE)
    return LegSolution(sol.x, cov, sol.condition, sol.residuals), joint, test


def bias_summary(tests: list[dict[str, float | bool]], prior_std: float, unit: str) -> dict[str, Any]:
    """The result's ``extra["model_bias"]``: per-leg offset tests of :func:`with_limit_offset_prior`."""
    return {
        "test": "t test of one offset of the assumed limits per leg (linearised at the solution)",
        "prior_std": float(prior_std),
        "unit": unit,
        "offset": [float(t["offset"]) for t in tests],
        "offset_std": [float(t["offset_std"]) for t in tests],
        "p_value": [float(t["p_value"]) for t in tests],
        "flagged_legs": [i + 1 for i, t in enumerate(tests) if t["flagged"]],
        "flagged": any(bool(t["flagged"]) for t in tests),
        "p_value_threshold": BIAS_P_VALUE,
    }


def _leg_vectors(poses: np.ndarray, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """L_j = R_j B + t_j − A, (m, 3)."""
    return np.einsum("mij,j->mi", poses[:, :3, :3], B) + poses[:, :3, 3] - A


def _dL_dB(poses: np.ndarray, L: np.ndarray) -> np.ndarray:
    """d|L_j|²/dB = 2 R_jᵀ L_j, (m, 3)."""
    return 2 * np.einsum("mji,mj->mi", poses[:, :3, :3], L)


def _check(recording: LimitRecording, nominal: DistanceLegRobot) -> None:
    if not isinstance(nominal, DistanceLegRobot):
        raise CalibrationError(f"{nominal.name}: self-calibration is implemented for distance-leg robots")
    if recording.n_legs != nominal.n_legs:
        raise CalibrationError(f"recording has {recording.n_legs} legs, the robot {nominal.n_legs}")


def _result(
    method: str,
    nominal: DistanceLegRobot,
    sols: list[LegSolution],
    n_conf: int,
    rms_m: float,
    unit: str,
    skipped: list[str],
    *,
    limit_lengths_m: np.ndarray | None = None,
    joint_offsets_m: np.ndarray | None = None,
    extra: dict[str, Any] | None = None,
) -> CalibrationResult:
    A = np.stack([s.x[0:3] for s in sols])
    B = np.stack([s.x[3:6] for s in sols])
    std = np.stack([np.sqrt(np.clip(np.diag(s.cov)[:6], 0, None)) for s in sols])
    return CalibrationResult(
        method=method,
        base_joints_m=A,
        platform_joints_m=B,
        base_std_m=std[:, 0:3],
        platform_std_m=std[:, 3:6],
        n_configurations=n_conf,
        residual_rms=rms_m,
        residual_unit=unit,
        condition=np.array([s.condition for s in sols]),
        skipped=list(skipped),
        limit_lengths_m=limit_lengths_m,
        joint_offsets_m=joint_offsets_m,
        extra=extra or {},
    )


def calibrate_joint_values(
    recording: LimitRecording, nominal: DistanceLegRobot, *, cond_max: float = COND_MAX
) -> CalibrationResult:
    """Eq 29: joint offsets q0_i, A_i, B_i from recorded joint values (comparison method)."""
    _check(recording, nominal)
    if recording.joint_values is None:
        raise CalibrationError("joint-values: the recording has no joint values (no joint sensor)")
    poses, q_all = recording.poses, recording.joint_values
    sols, len_res = [], []
    for i in range(nominal.n_legs):
        q = q_all[:, i]

        def fun(x: np.ndarray, q: np.ndarray = q) -> np.ndarray:
            L = _leg_vectors(poses, x[0:3], x[3:6])
            return (q + x[6]) ** 2 - np.einsum("mi,mi->m", L, L)

        def jac(x: np.ndarray, q: np.ndarray = q) -> np.ndarray:
            L = _leg_vectors(poses, x[0:3], x[3:6])
            return np.hstack([2 * L, -_dL_dB(poses, L), 2 * (q + x[6])[:, None]])

        x0 = np.concatenate([nominal.base_joints_m[i], nominal.platform_joints_m[i], [0.0]])
        sol = solve_leg(i, ["A", "B", "q0"], fun, jac, x0, np.ones(len(q)), cond_max)
        sols.append(sol)
        len_res.append(sol.residuals / (2 * (q + sol.x[6])))
    q0 = np.array([s.x[6] for s in sols])
    lim = nominal.joint_limits + q0[:, None]
    return _result(
        "joint-values",
        nominal,
        sols,
        recording.n_configurations,
        float(np.sqrt(np.mean(np.square(len_res)))),
        "m",
        recording.skipped,
        joint_offsets_m=q0,
        limit_lengths_m=lim,
    )


def calibrate_rough_limits(
    recording: LimitRecording,
    nominal: DistanceLegRobot,
    *,
    limits_m: np.ndarray | None = None,
    limit_std_m: float = DEFAULT_ROUGH_LIMIT_STD_M,
    cond_max: float = COND_MAX,
) -> CalibrationResult:
    """Eq 20: A_i, B_i with the rough limit values (default: the nominal config's) standing in for q.

    ``limit_std_m``: one σ of the rough limits' error (one offset per leg common to both limits, m); the
    reported σ include it and ``extra["model_bias"]`` says whether the data contradict the limits
    (:func:`with_limit_offset_prior`).
    """
    _check(recording, nominal)
    if limit_std_m < 0:
        raise CalibrationError(f"rough-limits: limit_std_m must be >= 0, got {limit_std_m}")
    lim = nominal.joint_limits if limits_m is None else np.asarray(limits_m, dtype=float)
    sols, res, tests = [], [], []
    for i in range(nominal.n_legs):
        sel = recording.limit_mask[:, i]  # only where this leg sat at a limit
        poses = recording.poses[sel]
        q = np.where(recording.at_max[sel, i], lim[i, 1], lim[i, 0])

        def fun(x: np.ndarray, q: np.ndarray = q, poses: np.ndarray = poses) -> np.ndarray:
            return q - np.linalg.norm(_leg_vectors(poses, x[0:3], x[3:6]), axis=1)

        def jac(x: np.ndarray, poses: np.ndarray = poses) -> np.ndarray:
            L = _leg_vectors(poses, x[0:3], x[3:6])
            n = np.linalg.norm(L, axis=1, keepdims=True)
            return np.hstack([L / n, -_dL_dB(poses, L) / (2 * n)])

        x0 = np.concatenate([nominal.base_joints_m[i], nominal.platform_joints_m[i]])
        sol = solve_leg(i, ["A", "B"], fun, jac, x0, np.ones(len(q)), cond_max)
        # The true leg length at either limit is q + δ_i: dr/dδ_i = 1 on every row.
        sol, _, test = with_limit_offset_prior(sol, jac(sol.x), np.ones(len(q)), limit_std_m)
        sols.append(sol)
        res.append(sol.residuals)
        tests.append(test)
    return _result(
        "rough-limits",
        nominal,
        sols,
        recording.n_configurations,
        float(np.sqrt(np.mean(np.square(np.concatenate(res))))),
        "m",
        recording.skipped,
        limit_lengths_m=lim.copy(),
        extra={"model_bias": bias_summary(tests, limit_std_m, "m")},
    )


def calibrate_pairs(
    recording: LimitRecording, nominal: DistanceLegRobot, *, cond_max: float = COND_MAX
) -> CalibrationResult:
    """Eqs 21/30: A_i, B_i from pairs of configurations with leg i at the same limit — no joint value."""
    _check(recording, nominal)
    sols, res = [], []
    for i in range(nominal.n_legs):
        sel = recording.limit_mask[:, i]  # only where this leg sat at a limit
        poses = recording.poses[sel]
        side = recording.at_max[sel, i].astype(int)
        counts = np.bincount(side, minlength=2)
        if np.any(counts < 2):
            raise CalibrationError(
                f"leg {i + 1}: pairs need at least 2 configurations at each limit, got {counts.tolist()}"
            )
        weights = np.sqrt(counts[side].astype(float))
        onehot = np.eye(2)[side]

        def fun(x: np.ndarray, onehot: np.ndarray = onehot, poses: np.ndarray = poses) -> np.ndarray:
            L = _leg_vectors(poses, x[0:3], x[3:6])
            return np.einsum("mi,mi->m", L, L) - onehot @ (x[6:8] ** 2)

        def jac(x: np.ndarray, onehot: np.ndarray = onehot, poses: np.ndarray = poses) -> np.ndarray:
            L = _leg_vectors(poses, x[0:3], x[3:6])
            return np.hstack([-2 * L, _dL_dB(poses, L), -2 * onehot * x[6:8]])

        A0, B0 = nominal.base_joints_m[i], nominal.platform_joints_m[i]
        lengths0 = np.linalg.norm(_leg_vectors(poses, A0, B0), axis=1)
        ell0 = np.array([lengths0[side == 0].mean(), lengths0[side == 1].mean()])
        x0 = np.concatenate([A0, B0, ell0])
        sol = solve_leg(i, ["A", "B", "limit lengths"], fun, jac, x0, weights, cond_max)
        sols.append(sol)
        res.append(sol.residuals / (2 * (onehot @ sol.x[6:8])))
    return _result(
        "pairs",
        nominal,
        sols,
        recording.n_configurations,
        float(np.sqrt(np.mean(np.square(res)))),
        "m",
        recording.skipped,
        limit_lengths_m=np.stack([np.abs(s.x[6:8]) for s in sols]),
    )


def pairs_cost(
    recording: LimitRecording, base_joints_m: np.ndarray, platform_joints_m: np.ndarray
) -> np.ndarray:
    """Eq 30 literally, per leg (n,): ½ Σ_{j≠k, same limit} (|L_ij|² − |L_ik|²)², in m⁴."""
    out = np.zeros(recording.n_legs)
    for i in range(recording.n_legs):
        sel = recording.limit_mask[:, i]
        L = _leg_vectors(recording.poses[sel], base_joints_m[i], platform_joints_m[i])
        a = np.einsum("mi,mi->m", L, L)
        for s in (False, True):
            g = a[recording.at_max[sel, i] == s]
            d = g[:, None] - g[None, :]
            out[i] += 0.5 * float(np.sum(d**2))  # ordered pairs j ≠ k (the diagonal is zero)
    return out


def dinv_row(T: np.ndarray, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Row i of D_inv (paper 000 eq 26) for one leg: [u_mᵀ, (B × u_m)ᵀ], (6,)."""
    L = T[:3, :3] @ B + T[:3, 3] - A
    u_m = T[:3, :3].T @ (L / np.linalg.norm(L))
    return np.concatenate([u_m, np.cross(B, u_m)])


def calibrate_differential(
    recording: DifferentialRecording, nominal: DistanceLegRobot, *, cond_max: float = COND_MAX
) -> CalibrationResult:
    """Eq 19: D_inv,i(T_j)·τ_j = s_j·v_i for one repeatable joint velocity v_i per leg; unknowns A_i, B_i, v_i."""
    if not isinstance(nominal, DistanceLegRobot):
        raise CalibrationError(f"{nominal.name}: self-calibration is implemented for distance-leg robots")
    sols, res = [], []
    for i in range(nominal.n_legs):
        sel = recording.legs == i
        poses, twists, s = recording.poses[sel], recording.twists[sel], recording.directions[sel]
        R, t = poses[:, :3, :3], poses[:, :3, 3]

        def fun(
            x: np.ndarray, R: np.ndarray = R, t: np.ndarray = t, tw: np.ndarray = twists, s: np.ndarray = s
        ) -> np.ndarray:
            L = np.einsum("mij,j->mi", R, x[3:6]) + t - x[0:3]
            u_m = np.einsum("mji,mj->mi", R, L / np.linalg.norm(L, axis=1, keepdims=True))
            rows = np.hstack([u_m, np.cross(x[3:6], u_m)])
            return np.einsum("mi,mi->m", rows, tw) - s * x[6]

        A0, B0 = nominal.base_joints_m[i], nominal.platform_joints_m[i]
        v0 = float(np.mean(s * np.array([dinv_row(T, A0, B0) @ tw for T, tw in zip(poses, twists)])))
        x0 = np.concatenate([A0, B0, [v0]])
        sol = solve_leg(i, ["A", "B", "v"], fun, "3-point", x0, np.ones(int(sel.sum())), cond_max)
        sols.append(sol)
        res.append(sol.residuals)
    return _result(
        "differential",
        nominal,
        sols,
        recording.n_configurations,
        float(np.sqrt(np.mean(np.square(np.concatenate(res))))),
        "m/s",
        recording.skipped,
        extra={"joint_velocity": [float(s.x[6]) for s in sols]},
    )
