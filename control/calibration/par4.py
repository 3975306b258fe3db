"""Joint-free self-calibration of the Par4 (paper 000 §4 and §5.2 carried over to paper 001's Par4, §7.3).

What the camera can tell. With arm i held at one of its stops s (lower or upper), its tip
E_i^s = A_0i + l·x_p0i(q_s) is a fixed point, and the forearm's nacelle point N_i = part_i(T) + c_i
(part_i = E for chains 3, 4 and E + R_z(θ)·e for chains 1, 2; θ = φ/κ from the measured tool angle φ)
stays at the forearm length L from it:

    |part_i(T_j) − d_i^s| = L_i,   d_i^s = E_i^s − c_i.

The nacelle parts only translate, so c_i and E_i^s enter only through their difference: from limit
configurations alone the identifiable set per arm is {d_i^lo, d_i^hi, L_i} — 7 numbers. These are the
A and B of this module's results (both in the fixed frame, metres):

    A_i = d_i^lo = E_i(lower stop) − c_i,    B_i = d_i^hi = E_i(upper stop) − c_i,

the centres of the two spheres of radius L_i that the nacelle part point part_i(T) moves on while arm
i sits at its lower / upper stop.

Methods (each solved arm by arm with :func:`~jointfree.control.calibration.methods.solve_leg`: least
squares, standard deviations from the Jacobian, identifiability check):

- ``pairs`` (eqs 21/30, no joint value at all): |part_i(T_j) − d_i^s(j)| − L_i = 0 over the configurations
  where arm i sat at a stop; unknowns d_i^lo, d_i^hi, L_i. Eq 30 asks the squared forearm length to be the
  same between every pair of configurations with the arm at the same stop; writing it with the common
  length as a nuisance parameter (as the hexapod's pairs do) and using that the forearm is one rigid bar
  at both stops gives this form, with one residual per measured pose (independent noise: honest σ).
- ``joint-values`` (eq 29's analogue, comparison only: needs joint readings r_ij, the simulator has
  them): |part_i(T_j) − a_i − l_i·x(r_ij + q0_i; ψ_i)| − L_i = 0 over every configuration, the arms between
  their stops included; unknowns a_i = A_0i − c_i, the motor axis azimuth ψ_i, the arm length l_i, the
  joint offset q0_i and L_i. Its A, B are a_i + l_i·x(stop + q0_i; ψ_i), std by the delta method.
- ``rough-limits`` (eq 20): the same model with the limits' rough known values standing in for q
  (q0_i = 0, l nominal) over the configurations where arm i sat at a stop; unknowns a_i, ψ_i, L_i. An
  error δ_i of the assumed stop angles turns the arm's chord B − A about the motor axis, which no shift
  of a_i can undo (one translation cannot absorb a rotation seen at two stops): it goes into A, B and L
  together, a bias the pose noise does not show. So the stop angles carry a stated one-σ uncertainty
  ``stop_std_rad`` (default :data:`DEFAULT_STOP_ANGLE_STD_RAD`), one offset per arm common to both
  stops, whose effect is added to the covariance and tested against the data, as for the hexapod
  (:func:`~jointfree.control.calibration.methods.with_limit_offset_prior`; ``extra["model_bias"]``).

Completing the model for the IKM (:func:`calibrated_par4`): the Par4 model needs a full arm circle per
arm. Assumptions, used only there: (1) each motor axis is horizontal (⊥ the base z axis) and the arm
turns in the vertical plane through it; (2) the arm length l is the nominal one (the limit data cannot
separate l from the angle between the stops: the chord |B − A| = 2·l·sin(span/2)); (3) the nacelle rod e
and the amplification κ are nominal; (4) the motors stay on the nominal base circle at the identified
azimuth ψ_i and c_i absorbs the rest: the IKM only uses N_i − A_0i, so this is exact for the IKM and
D_inv, but the absolute position of the observed forearm bars (for the leg-observation laws) keeps the
unobservable error of A_0i. The chord B − A then gives ψ_i (its horizontal direction), the stop angles
(its elevation and length: the arm's joint coordinate in the calibrated model is the geometric arm
angle, its per-arm joint limits the identified stop angles), and a_i; the forearm length is the
inverse-variance mean of the L_i. The completed model reproduces A_i and B_i exactly.

Simulation (:func:`true_par4_configurations`): of the 2^4 = 16 configurations with every arm at a stop,
only 6 are reachable with the shipped Par4 (the others need a nacelle angle beyond ±45°): 3 per stop
and arm, fewer equations than the 4 unknowns of a sphere centre. The procedure therefore visits a grid
of ``levels`` joint values per arm (stops and evenly spaced values between) and keeps every reachable
node with at least one arm at a stop; only the arms at a stop give equations to the joint-free methods.
The "real" Par4 does not exist as measured data: the truth is :func:`perturbed_par4`, a seeded
perturbation of the nominal geometry (motor positions, axis azimuths, attachments, stop angles,
forearm length).
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from jointfree.control.calibration.data import CalibrationResult, LimitRecording
from jointfree.control.calibration.methods import (
    COND_MAX,
    LegSolution,
    bias_summary,
    solve_leg,
    with_limit_offset_prior,
)
from jointfree.control.calibration.procedure import (
    Progress,
    TrueConfigurations,
    Truth,
    true_pose_by_continuation,
)
from jointfree.control.kinematics.base import ParallelRobot
from jointfree.control.kinematics.par4 import ROD_CHAINS, Par4Robot
from jointfree.errors import CalibrationError, JointfreeError

PAR4_METHODS = ("pairs", "joint-values", "rough-limits")
MEANING = {
    "A": "d_lo = E_i(lower stop) - c_i: arm tip at its lower stop minus the forearm's nacelle attachment "
    "offset, fixed frame, m (centre of the sphere of radius L_i the nacelle part point moves on)",
    "B": "d_hi = E_i(upper stop) - c_i: the same at the upper stop, fixed frame, m",
}
PAR4_TRUTH_SEED = 8  # the seeded "real" Par4 (there is no measured one): issue 8
DEFAULT_LEVELS = 4  # joint values per arm in the procedure's grid: stops, 1/3 and 2/3 of the stroke
# One σ of the rough stop angles when the user states none (rad): the angular assembly tolerance of the
# arm stops, the size perturbed_par4 gives its stop offsets.
DEFAULT_STOP_ANGLE_STD_RAD = 3e-3
CONTINUATION_STEP_RAD = 0.05
CONTINUATION_COND_MAX = 1e4  # D_inv condition number counted as a singularity on the way
Z = np.array([0.0, 0.0, 1.0])


def _par4(nominal: ParallelRobot) -> Par4Robot:
    if not isinstance(nominal, Par4Robot):
        raise CalibrationError(f"{nominal.name} ({nominal.kind}) is not a Par4")
    return nominal


# -- geometry shared by the methods ---------------------------------------------------------------------
def tool_angles(poses: np.ndarray) -> np.ndarray:
    """φ_j (m,) rad, the tool's rotation about the fixed z axis of each measured pose (m, 4, 4).

    A measured pose has a little tilt (camera noise); the Par4 cannot tilt, so only the z rotation is read.
    """
    return np.arctan2(poses[:, 1, 0], poses[:, 0, 0])


def part_points(poses: np.ndarray, robot: Par4Robot) -> np.ndarray:
    """part_i(T_j) (m, 4, 3), fixed frame, m: E (chains 3, 4) or E + R_z(φ/κ)·e (chains 1, 2).

    Uses the robot's nacelle rod e and amplification κ (assumed nominal, see the module docstring).
    """
    theta = tool_angles(poses) / robot.amplification
    c, s = np.cos(theta), np.sin(theta)
    e = robot.rod_m
    rod = np.stack([c * e[0] - s * e[1], s * e[0] + c * e[1], np.full_like(c, e[2])], axis=1)
    out = np.repeat(poses[:, None, :3, 3], 4, axis=1)
    out[:, list(ROD_CHAINS)] += rod[:, None, :]
    return out


def sphere_centres(robot: Par4Robot) -> np.ndarray:
    """(4, 2, 3) [d_lo, d_hi] = E_i(stop) − c_i at the robot's joint limits, fixed frame, m."""
    out = np.empty((4, 2, 3))
    for s in (0, 1):
        x, _ = robot.arm_directions(robot.joint_limits[:, s])
        out[:, s] = robot.motor_points_m + robot.arm_length_m * x - robot.attachments_m
    return out


def _radial(psi: float) -> np.ndarray:
    return np.array([np.cos(psi), np.sin(psi), 0.0])


def _tangent(psi: float) -> np.ndarray:
    return np.array([-np.sin(psi), np.cos(psi), 0.0])


# -- methods ----------------------------------------------------------------------------------------------
def _check(recording: LimitRecording, nominal: ParallelRobot) -> Par4Robot:
    robot = _par4(nominal)
    if recording.n_legs != 4:
        raise CalibrationError(f"recording has {recording.n_legs} legs, the Par4 4 arms")
    return robot


def _result(
    method: str,
    sols: list[LegSolution],
    centres: np.ndarray,
    centre_std: np.ndarray,
    forearm: np.ndarray,
    forearm_std: np.ndarray,
    recording: LimitRecording,
    residuals: list[np.ndarray],
    extra_rows: list[dict[str, Any]] | None = None,
) -> CalibrationResult:
    per_leg = []
    for i in range(4):
        row: dict[str, Any] = {
            "forearm_length_m": float(forearm[i]),
            "forearm_length_std_m": float(forearm_std[i]),
            "n_equations": int(residuals[i].size),
        }
        if extra_rows:
            row.update(extra_rows[i])
        per_leg.append(row)
    return CalibrationResult(
        method=method,
        base_joints_m=centres[:, 0].copy(),
        platform_joints_m=centres[:, 1].copy(),
        base_std_m=centre_std[:, 0].copy(),
        platform_std_m=centre_std[:, 1].copy(),
        n_configurations=recording.n_configurations,
        residual_rms=float(np.sqrt(np.mean(np.square(np.concatenate(residuals))))),
        residual_unit="m",
        condition=np.array([s.condition for s in sols]),
        skipped=list(recording.skipped),
        extra={"forearm_lengths_m": forearm.tolist(), "forearm_lengths_std_m": forearm_std.tolist()},
        per_leg=per_leg,
        meaning=dict(MEANING),
    )


def calibrate_par4_pairs(
    recording: LimitRecording, nominal: ParallelRobot, *, cond_max: float = COND_MAX
) -> CalibrationResult:
    """Pairs (eqs 21/30): d_i^lo, d_i^hi and L_i from the poses with arm i at a stop — no joint value."""
    robot = _check(recording, nominal)
    P = part_points(recording.poses, robot)
    d0 = sphere_centres(robot)
    sols, residuals = [], []
    for i in range(4):
        sel = recording.limit_mask[:, i]
        side = recording.at_max[sel, i]
        counts = [int(np.count_nonzero(~side)), int(np.count_nonzero(side))]
        if min(counts) < 3:
            raise CalibrationError(
                f"arm {i + 1}: pairs need at least 3 configurations at each stop (a sphere centre has 3 "
                f"coordinates), got {counts[0]} at the lower and {counts[1]} at the upper one"
            )
        if len(side) <= 7:
            raise CalibrationError(
                f"arm {i + 1}: {len(side)} configurations with it at a stop for 7 unknowns (A, B, L): "
                "need more (with the shipped Par4 only 6 of the 16 all-at-a-stop configurations are "
                "reachable: use --levels 3 or more, which adds the other arms between their stops)"
            )
        Pi, up = P[sel, i], side[:, None].astype(float)

        def fun(x: np.ndarray, Pi: np.ndarray = Pi, up: np.ndarray = up) -> np.ndarray:
            v = Pi - ((1 - up) * x[0:3] + up * x[3:6])
            return np.linalg.norm(v, axis=1) - x[6]

        def jac(x: np.ndarray, Pi: np.ndarray = Pi, up: np.ndarray = up) -> np.ndarray:
            v = Pi - ((1 - up) * x[0:3] + up * x[3:6])
            u = v / np.linalg.norm(v, axis=1, keepdims=True)
            return np.hstack([-(1 - up) * u, -up * u, -np.ones((len(u), 1))])

        x0 = np.concatenate([d0[i, 0], d0[i, 1], [robot.forearm_length_m]])
        names = ["A (centre, lower stop)", "B (centre, upper stop)", "L"]
        sol = solve_leg(i, names, fun, jac, x0, np.ones(len(Pi)), cond_max)
        sols.append(sol)
        residuals.append(sol.residuals)
    x = np.stack([s.x for s in sols])
    std = np.stack([np.sqrt(np.clip(np.diag(s.cov), 0, None)) for s in sols])
    return _result(
        "pairs",
        sols,
        x[:, :6].reshape(4, 2, 3),
        std[:, :6].reshape(4, 2, 3),
        x[:, 6],
        std[:, 6],
        recording,
        residuals,
    )


# Arm-circle parameters of the joint-value methods, in this order.
ARM_PARAMS = ("a_x", "a_y", "a_z", "psi", "l", "q0", "L")


def _arm_model(x: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Arm tip minus attachment a + l·x(q + q0; ψ) (k, 3), and x, y = dx/dq (k, 3), r̂ (3,)."""
    psi, l, q0 = x[3], x[4], x[5]
    r = _radial(psi)
    qq = (q + q0)[:, None]
    xd = np.cos(qq) * r - np.sin(qq) * Z
    yd = -np.sin(qq) * r - np.cos(qq) * Z
    return x[0:3] + l * xd, xd, yd, r


def _arm_jac_full(x: np.ndarray, q: np.ndarray, P: np.ndarray) -> np.ndarray:
    """d(|P − D(q)| − L)/d(ARM_PARAMS) (k, 7)."""
    D, xd, yd, _ = _arm_model(x, q)
    v = P - D
    u = v / np.linalg.norm(v, axis=1, keepdims=True)
    dpsi = x[4] * np.cos(q + x[5])[:, None] * _tangent(x[3])  # dD/dψ = l cos(q + q0)·dr̂/dψ
    return np.hstack(
        [
            -u,
            -np.einsum("ki,ki->k", u, dpsi)[:, None],
            -np.einsum("ki,ki->k", u, xd)[:, None],
            -x[4] * np.einsum("ki,ki->k", u, yd)[:, None],
            -np.ones((len(u), 1)),
        ]
    )


def _fit_arm_circle(
    i: int,
    P: np.ndarray,
    q: np.ndarray,
    x_full0: np.ndarray,
    free: np.ndarray,
    stops: np.ndarray,
    cond_max: float,
    stop_std_rad: float | None = None,
) -> tuple[LegSolution, np.ndarray, np.ndarray, np.ndarray, dict[str, float | bool] | None]:
    """Fit the ``free`` arm-circle parameters of arm i to |P − a − l·x(q + q0)| = L.

    Returns the solution (over the free parameters), the full parameter vector, the sphere centres at
    the readings ``stops`` (2,) (2, 3) and their standard deviations (2, 3) by the delta method, and,
    when ``stop_std_rad`` is given (q0 held fixed: the readings q are assumed), the offset test of
    :func:`~jointfree.control.calibration.methods.with_limit_offset_prior` — the solution's covariance
    then includes the assumed angles' uncertainty (q0 is exactly their common offset).
    """

    def full(xf: np.ndarray) -> np.ndarray:
        out = x_full0.copy()
        out[free] = xf
        return out

    def fun(xf: np.ndarray) -> np.ndarray:
        D, *_ = _arm_model(full(xf), q)
        return np.linalg.norm(P - D, axis=1) - full(xf)[6]

    def jac(xf: np.ndarray) -> np.ndarray:
        return _arm_jac_full(full(xf), q, P)[:, free]

    names = [ARM_PARAMS[k] for k in np.flatnonzero(free)]
    sol = solve_leg(i, names, fun, jac, x_full0[free], np.ones(len(P)), cond_max)
    xf = full(sol.x)
    D, xd, yd, _ = _arm_model(xf, stops)
    # dD/d(params) at the stops (2, 3, 7), restricted to the free ones: the delta method.
    G = np.zeros((2, 3, 7))
    G[:, :, 0:3] = np.eye(3)
    G[:, :, 3] = xf[4] * np.cos(stops + xf[5])[:, None] * _tangent(xf[3])
    G[:, :, 4] = xd
    G[:, :, 5] = xf[4] * yd
    Gf, cov = G[:, :, free], sol.cov
    test = None
    if stop_std_rad is not None:
        q0 = ARM_PARAMS.index("q0")
        if free[q0]:
            raise CalibrationError("a stop-angle prior applies only with the joint offset q0 held fixed")
        J_all = _arm_jac_full(xf, q, P)
        sol, cov, test = with_limit_offset_prior(sol, J_all[:, free], J_all[:, q0], stop_std_rad)
        # The true centre sits at the true stop, δ further along the arm circle: d_true = D(stop) + l·y·δ,
        # so the error D̂ − d_true has the sensitivity [G_free, −dD/dq0] to (x̂ − x_true, δ).
        Gf = np.concatenate([Gf, -G[:, :, q0 : q0 + 1]], axis=2)
    std = np.sqrt(np.clip(np.einsum("sip,pq,siq->si", Gf, cov, Gf), 0, None))
    return sol, xf, D, std, test


def _nominal_arm_params(robot: Par4Robot, i: int) -> np.ndarray:
    a = robot.motor_points_m[i] - robot.attachments_m[i]
    return np.concatenate([a, [robot.motor_angles_rad[i], robot.arm_length_m, 0.0, robot.forearm_length_m]])


def _arm_circle_method(
    method: str,
    recording: LimitRecording,
    robot: Par4Robot,
    free: np.ndarray,
    use_readings: bool,
    cond_max: float,
    stop_std_rad: float | None = None,
) -> CalibrationResult:
    P = part_points(recording.poses, robot)
    sols, residuals, centres, cstd, xs, xstd, tests = [], [], [], [], [], [], []
    for i in range(4):
        if use_readings:
            assert recording.joint_values is not None
            sel = np.ones(recording.n_configurations, dtype=bool)
            q = recording.joint_values[:, i]
        else:
            sel = recording.limit_mask[:, i]
            q = np.where(recording.at_max[sel, i], robot.joint_limits[i, 1], robot.joint_limits[i, 0])
        sol, xf, D, std, test = _fit_arm_circle(
            i,
            P[sel, i],
            q,
            _nominal_arm_params(robot, i),
            free,
            robot.joint_limits[i],
            cond_max,
            stop_std_rad,
        )
        sols.append(sol)
        residuals.append(sol.residuals)
        centres.append(D)
        cstd.append(std)
        xs.append(xf)
        full_std = np.zeros(7)
        full_std[free] = np.sqrt(np.clip(np.diag(sol.cov), 0, None))
        xstd.append(full_std)
        if test is not None:
            tests.append(test)
    x, sd = np.stack(xs), np.stack(xstd)
    rows: list[dict[str, Any]] = [
        {
            "motor_azimuth_rad": float(x[i, 3]),
            "arm_length_m": float(x[i, 4]),
            "joint_offset_rad": float(x[i, 5]),
            "joint_offset_std_rad": float(sd[i, 5]),
        }
        for i in range(4)
    ]
    result = _result(
        method, sols, np.stack(centres), np.stack(cstd), x[:, 6], sd[:, 6], recording, residuals, rows
    )
    if tests:
        assert stop_std_rad is not None
        result.extra["model_bias"] = bias_summary(tests, stop_std_rad, "rad")
        for row, test in zip(result.per_leg, tests):
            # What the data say the assumed stop angles are off by (not applied: eq 20 assumes them).
            row["stop_offset_estimate_rad"] = float(test["offset"])
            row["stop_offset_estimate_std_rad"] = float(test["offset_std"])
    return result


def calibrate_par4_joint_values(
    recording: LimitRecording, nominal: ParallelRobot, *, cond_max: float = COND_MAX
) -> CalibrationResult:
    """Joint values (comparison only): a_i, ψ_i, l_i, q0_i, L_i from every pose and joint reading."""
    robot = _check(recording, nominal)
    if recording.joint_values is None:
        raise CalibrationError("joint-values: the recording has no joint values (no joint sensor)")
    return _arm_circle_method("joint-values", recording, robot, np.ones(7, dtype=bool), True, cond_max)


def calibrate_par4_rough_limits(
    recording: LimitRecording,
    nominal: ParallelRobot,
    *,
    stop_std_rad: float = DEFAULT_STOP_ANGLE_STD_RAD,
    cond_max: float = COND_MAX,
) -> CalibrationResult:
    """Eq 20: a_i, ψ_i, L_i with the nominal stop angles standing in for q (l nominal, q0 = 0).

    ``stop_std_rad``: one σ of the nominal stop angles' error (one offset per arm, both stops, rad); the
    reported σ include it and ``extra["model_bias"]`` says whether the data contradict the stop angles.
    """
    robot = _check(recording, nominal)
    if stop_std_rad < 0:
        raise CalibrationError(f"rough-limits: stop_std_rad must be >= 0, got {stop_std_rad}")
    free = np.array([True, True, True, True, False, False, True])
    return _arm_circle_method("rough-limits", recording, robot, free, False, cond_max, stop_std_rad)


PAR4_LIMIT_METHODS: dict[str, Callable[..., CalibrationResult]] = {
    "pairs": calibrate_par4_pairs,
    "joint-values": calibrate_par4_joint_values,
    "rough-limits": calibrate_par4_rough_limits,
}


# -- completing the model ----------------------------------------------------------------------------
@dataclass(frozen=True)
class ArmCircle:
    """One arm of the completed model: azimuth ψ (rad), stop angles (rad), a = A_0 − c (3,) m."""

    azimuth_rad: float
    stops_rad: tuple[float, float]
    a_m: np.ndarray


def arm_circle_through(d_lo: np.ndarray, d_hi: np.ndarray, l: float, nominal_stops: np.ndarray) -> ArmCircle:
    """The arm circle of radius ``l`` about a horizontal axis whose points at the two stops are d_lo, d_hi.

    In the arm plane (radial r̂, vertical z) the arm points are l·(cos q, −sin q), so the chord
    d_hi − d_lo = 2·l·sin(span/2)·(−sin m, −cos m) with m the mid angle: its horizontal direction gives ψ
    (sign chosen as the nominal stops make cos q_hi − cos q_lo), its length the span, its elevation m.
    """
    chord = np.asarray(d_hi, dtype=float) - np.asarray(d_lo, dtype=float)
    lo_n, hi_n = float(nominal_stops[0]), float(nominal_stops[1])
    sgn = np.sign(np.cos(hi_n) - np.cos(lo_n)) or 1.0
    h = sgn * chord[:2]
    if np.linalg.norm(h) < 1e-9:
        raise CalibrationError(
            "the arm's stops are symmetric about the horizontal: its azimuth is not observable"
        )
    psi = float(np.arctan2(h[1], h[0]))
    r = _radial(psi)
    rho, z = float(chord @ r), float(chord[2])
    n = float(np.hypot(rho, z))
    if n >= 2 * l:
        raise CalibrationError(
            f"the identified stop centres are {n * 1e3:.1f} mm apart, more than the arm's 2·l = {2e3 * l:.1f} mm"
        )
    span = 2 * float(np.arcsin(n / (2 * l)))
    mid = float(np.arctan2(-rho, -z))
    lo, hi = mid - span / 2, mid + span / 2
    a = np.asarray(d_lo, dtype=float) - l * (np.cos(lo) * r - np.sin(lo) * Z)
    return ArmCircle(psi, (lo, hi), a)


def calibrated_par4(result: CalibrationResult, nominal: ParallelRobot) -> Par4Robot:
    """The Par4 model completed from the identified A_i = d_lo, B_i = d_hi and L_i (assumptions: module doc).

    Returns a plain Par4Robot (what ``load_robot`` builds from a robot file): motors on the nominal base
    circle at the identified azimuths, attachments c_i = A_0i − a_i, per-arm joint limits at the
    identified stop angles (its joint coordinate is the geometric arm angle), the nominal arm length,
    the inverse-variance mean forearm length.
    """
    robot = _par4(nominal)
    if result.base_joints_m.shape != (4, 3) or "forearm_lengths_m" not in result.extra:
        raise CalibrationError(f"{result.method}: not a Par4 calibration result")
    l = robot.arm_length_m
    radius = float(np.mean(np.linalg.norm(robot.motor_points_m[:, :2], axis=1)))
    arms = [
        arm_circle_through(result.base_joints_m[i], result.platform_joints_m[i], l, robot.joint_limits[i])
        for i in range(4)
    ]
    # The same azimuth as the nominal one up to 2π (atan2 wraps): keep the file's angles readable.
    psi = np.array([a.azimuth_rad for a in arms])
    psi = robot.motor_angles_rad + (psi - robot.motor_angles_rad + np.pi) % (2 * np.pi) - np.pi
    motors = radius * np.stack([np.cos(psi), np.sin(psi), np.zeros(4)], axis=1)
    L = np.asarray(result.extra["forearm_lengths_m"], dtype=float)
    L_std = np.asarray(result.extra.get("forearm_lengths_std_m", np.ones(4)), dtype=float)
    w = 1.0 / np.maximum(L_std, 1e-12) ** 2
    model = Par4Robot(
        name=robot.name + "_calibrated",
        kind=robot.kind,
        joint_limits=np.array([a.stops_rad for a in arms]),
        leg_radius_m=robot.leg_radius_m,
        home_T=robot.home_T.copy(),
        twist_axes=robot.twist_axes,
        source="",
        sections=robot.sections,
        motor_points_m=motors,
        motor_angles_rad=psi,
        arm_length_m=l,
        forearm_length_m=float(np.sum(w * L) / np.sum(w)),
        forearm_width_m=robot.forearm_width_m,
        rod_m=robot.rod_m.copy(),
        attachments_m=motors - np.stack([a.a_m for a in arms]),
        amplification=robot.amplification,
        nacelle_angle_limit_rad=robot.nacelle_angle_limit_rad,
        elbow=robot.elbow,
    )
    try:
        q = model.ikm(model.home_T)
    except JointfreeError as exc:
        raise CalibrationError(f"the calibrated Par4 cannot reach home: {exc}") from None
    if not np.all(model.within_limits(q)):
        raise CalibrationError(f"the calibrated Par4's home is outside its identified stops: {q.tolist()}")
    return model


def stroke_from_lower_stop(
    robot: Par4Robot, T: np.ndarray, lower_stop: np.ndarray | None = None
) -> np.ndarray:
    """IKM minus the lower stop (4,) rad: how far each arm has turned from its lower stop.

    Coordinate-free (the calibrated model's joint coordinate is the geometric angle, the plant's is not),
    so it is what to compare between a model and the truth. ``lower_stop`` defaults to the robot's limits.
    """
    lo = robot.joint_limits[:, 0] if lower_stop is None else lower_stop
    return robot.ikm(T) - lo


# -- truth and procedure in simulation ----------------------------------------------------------------------
def perturbed_par4(
    nominal: ParallelRobot,
    seed: int = PAR4_TRUTH_SEED,
    *,
    position_m: float = 1.5e-3,
    angle_rad: float = 3e-3,
    length_m: float = 1e-3,
) -> Par4Robot:
    """A seeded "real" Par4: the nominal one with Gaussian errors (one σ each, independent):

    motor positions A_0i ``position_m`` per axis (z included), motor axis azimuths ψ_i ``angle_rad``,
    attachments c_i ``position_m`` per axis, the stop angles ``angle_rad`` (one offset per arm: both of
    its stops turn with it), the forearm length ``length_m`` (one bar length for all: the file format has
    one). Arm length, rod and κ stay nominal (the completion's assumptions). Its joint coordinate is the
    geometric arm angle; its joint limits are its (hard) stops.
    """
    robot = _par4(nominal)
    rng = np.random.default_rng(seed)
    motors = robot.motor_points_m + rng.normal(0.0, position_m, (4, 3))
    azimuths = robot.motor_angles_rad + rng.normal(0.0, angle_rad, 4)
    forearm = robot.forearm_length_m + float(rng.normal(0.0, length_m))
    attachments = robot.attachments_m + rng.normal(0.0, position_m, (4, 3))
    stop_offsets = rng.normal(0.0, angle_rad, 4)
    truth = Par4Robot(
        name=robot.name + "_perturbed",
        kind=robot.kind,
        joint_limits=robot.joint_limits + stop_offsets[:, None],
        leg_radius_m=robot.leg_radius_m,
        home_T=robot.home_T.copy(),
        twist_axes=robot.twist_axes,
        source=f"perturbed_par4(seed={seed})",
        sections=robot.sections,
        motor_points_m=motors,
        motor_angles_rad=azimuths,
        arm_length_m=robot.arm_length_m,
        forearm_length_m=forearm,
        forearm_width_m=robot.forearm_width_m,
        rod_m=robot.rod_m.copy(),
        attachments_m=attachments,
        amplification=robot.amplification,
        nacelle_angle_limit_rad=robot.nacelle_angle_limit_rad,
        elbow=robot.elbow,
    )
    if not np.all(truth.within_limits(truth.ikm(truth.home_T))):  # also raises if home is out of reach
        raise CalibrationError(f"perturbed_par4(seed={seed}): home is outside the perturbed stops")
    return truth


def make_par4_truth(nominal: ParallelRobot, truth: str, seed: int = PAR4_TRUTH_SEED) -> Truth:
    """``nominal``: the config itself; ``perturbed``: :func:`perturbed_par4`. ``real`` does not exist.

    The truth's joint offsets are its stops minus the nominal ones: a joint sensor zeroed on the
    nominal model reads q_true − offset (the comparison method's readings: the nominal limits at the stops).
    """
    robot = _par4(nominal)
    if truth == "nominal":
        return Truth("nominal", robot, np.zeros(4))
    if truth == "perturbed":
        true_robot = perturbed_par4(robot, seed)
        offsets = true_robot.joint_limits[:, 0] - robot.joint_limits[:, 0]
        return Truth(f"perturbed (seed {seed})", true_robot, offsets)
    if truth == "real":
        raise CalibrationError(
            "--truth real: there is no measured Par4 geometry (only the hexapod has one, "
            "hexapod_geometry.json); use --truth perturbed (a seeded perturbation of the nominal Par4)"
        )
    raise CalibrationError(f"unknown truth {truth!r} (expected nominal or perturbed)")


def grid_label(index: tuple[int, ...], levels: int) -> str:
    """``-`` lower stop, ``+`` upper stop, ``1`` … ``levels − 2`` the joint values between (arm 1 first)."""
    return "".join("-" if k == 0 else "+" if k == levels - 1 else str(k) for k in index)


def grid_configurations(levels: int) -> list[tuple[int, ...]]:
    """Index tuples (4,) of the grid nodes with at least one arm at a stop (arm 1 varies slowest)."""
    if levels < 2:
        raise CalibrationError(f"levels must be >= 2 (the two stops), got {levels}")
    return [c for c in itertools.product(range(levels), repeat=4) if any(k in (0, levels - 1) for k in c)]


def grid_joint_values(limits: np.ndarray, index: tuple[int, ...], levels: int) -> np.ndarray:
    """Joint values (4,) of a grid node: stop, or evenly spaced between the stops."""
    f = np.asarray(index, dtype=float) / (levels - 1)
    return limits[:, 0] + f * (limits[:, 1] - limits[:, 0])


_TRUE_CACHE: dict[bytes, TrueConfigurations] = {}


def _fingerprint(nominal: Par4Robot, truth: Truth, levels: int) -> bytes:
    """Cache key of :func:`true_par4_configurations`: everything its result depends on.

    Every field of the true robot (its IKM/FK/D_inv and workspace limits: geometry, nacelle angle limit,
    elbow, forearm width, …), the truth's joint offsets (the readings), the nominal home (the start),
    the grid and the continuation settings. Arrays by their bytes, the rest by ``repr``.
    """
    parts: list[bytes] = [repr((levels, CONTINUATION_STEP_RAD, CONTINUATION_COND_MAX)).encode()]
    arrays = [nominal.home_T, truth.joint_offsets_m]
    for f in dataclasses.fields(truth.robot):
        value = getattr(truth.robot, f.name)
        if isinstance(value, np.ndarray):
            arrays.append(value)
        else:
            parts.append(f"{f.name}={value!r};".encode())
    for a in arrays:
        a = np.ascontiguousarray(a, dtype=float)
        parts.append(repr(a.shape).encode() + a.tobytes())
    return b"|".join(parts)


def _copy_configurations(tc: TrueConfigurations) -> TrueConfigurations:
    """An independent copy: the cached result is never handed out (callers may change their arrays)."""
    return TrueConfigurations(
        tc.poses.copy(),
        tc.at_max.copy(),
        list(tc.labels),
        tc.joint_values.copy(),
        list(tc.skipped),
        None if tc.at_limit is None else tc.at_limit.copy(),
    )


def true_par4_configurations(
    nominal: ParallelRobot, truth: Truth, *, levels: int = DEFAULT_LEVELS, progress: Progress | None = None
) -> TrueConfigurations:
    """Drive the true Par4 from home into every grid node with an arm at a stop (straight joint paths).

    The grid spans the TRUE stops (the arms at a stop sit exactly there). A node whose path leaves the
    workspace (nacelle angle beyond its limit, an arm that cannot meet its forearm) or nears a
    singularity is skipped and named. Joint values recorded are what a sensor zeroed on the nominal
    model would read: q_true − ``truth.joint_offsets_m``. Results are cached per (truth, levels) (the key:
    :func:`_fingerprint`), since the FK continuations cost seconds; every call returns its own copy.
    """
    robot = _par4(nominal)
    key = _fingerprint(robot, truth, levels)
    if key in _TRUE_CACHE and progress is None:
        return _copy_configurations(_TRUE_CACHE[key])
    lim = truth.robot.joint_limits
    T_start = robot.home_T  # the plant starts at home (the true IKM of the home pose)
    q_start = truth.robot.ikm(T_start)
    poses, at_max, at_limit, labels, readings, skipped = [], [], [], [], [], []
    nodes = grid_configurations(levels)
    for k, index in enumerate(nodes):
        name = grid_label(index, levels)
        if progress is not None:
            progress(k, len(nodes), name)
        q = grid_joint_values(lim, index, levels)
        try:
            T = true_pose_by_continuation(
                truth.robot, q_start, T_start, q, CONTINUATION_STEP_RAD, CONTINUATION_COND_MAX
            )
        except CalibrationError as exc:
            skipped.append(f"{name}: {exc}")
            continue
        idx = np.asarray(index)
        poses.append(T)
        at_max.append(idx == levels - 1)
        at_limit.append((idx == 0) | (idx == levels - 1))
        labels.append(name)
        readings.append(q - truth.joint_offsets_m)
    if progress is not None:
        progress(len(nodes), len(nodes), "done")
    if not poses:
        raise CalibrationError("no Par4 configuration with an arm at a stop is reachable")
    tc = TrueConfigurations(
        np.stack(poses), np.stack(at_max), labels, np.stack(readings), skipped, np.stack(at_limit)
    )
    _TRUE_CACHE[key] = _copy_configurations(tc)
    return tc


def truth_centres(truth: Truth) -> tuple[np.ndarray, np.ndarray]:
    """The true identifiable parameters: sphere centres (4, 2, 3) m at the true stops, and L (4,) m."""
    robot = _par4(truth.robot)
    return sphere_centres(robot), np.full(4, robot.forearm_length_m)
