"""Features of the legs and of the pose, and their interaction matrices (how they move with the twist).

Every matrix here maps the mobile-frame twist τ over ``robot.twist_axes`` (docs/ARCHITECTURE.md) to
the time derivative of a feature: ṡ = L·τ.

Legs as lines (paper 003 §2.1, paper 001 §4.1): each observed leg axis is the Plücker line (u, h),
u unit direction (from the base end to the platform end of ``robot.leg_segments``), h = P × u the
moment (m) for any point P of the axis. Their velocities ``u̇ = M_u τ`` (paper 001 eq 26, paper 003
eq 26: M_i) and ``ḣ = M_h τ`` are analytic for distance-leg robots (hexapod, cable robots) and, for
the other families, central differences of the robot model's own ``leg_lines`` — exact to ~1e-10 and
generic over any family the kinematics module adds.

Limb edges (paper 003 eqs 6–7): with ρ = ‖h‖, ĥ = h/ρ, sinθ = R/ρ, cosθ = √(1 − sin²θ),
``n¹ = −cosθ ĥ − sinθ u×ĥ`` and ``n² = +cosθ ĥ − sinθ u×ĥ`` (unit normals of the interpretation
planes, camera frame; they satisfy nᵀA = −R for every point A of the axis, eq 9). Their interaction
matrix (paper 001 eqs 27–28: L_i^j) is obtained here by differentiating eqs 6–7 through (u, h), which
is the same quantity written with Plücker coordinates — paper 001's eq 28 expresses it through the
point A_2i and M_i; a test checks this one against finite differences of the edges themselves.

Pose (paper 000 eqs 10–13): s = (ᵐt_m*, θu) of ᵐT_m* = (current platform)⁻¹·(target), and
ṡ = L(s)·τ with L = [[−I, [t]×], [0, −L_ω]], L_ω the inverse left Jacobian of SO(3).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from jointfree.control.kinematics.base import ParallelRobot, require_finite, se3_exp
from jointfree.control.kinematics.distance_leg import DistanceLegRobot
from jointfree.control.kinematics.par4 import Par4Robot
from jointfree.control.kinematics.planar_two_leg import PlanarTwoLegRobot
from jointfree.errors import KinematicsError
from jointfree.vision.lines import cross_rows

_FD_STEP = 1e-6


def rotvec_fast(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) of a rotation matrix; closed form, scipy only near θ = π where it is ill-posed."""
    c = (R[0, 0] + R[1, 1] + R[2, 2] - 1.0) / 2.0
    if c < -0.99:
        return np.asarray(Rotation.from_matrix(R).as_rotvec())
    theta = math.acos(min(1.0, c))
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-6:
        return 0.5 * v
    return (theta / (2.0 * math.sin(theta))) * v


_I3 = np.eye(3)


def se3_exp_fast(twist: np.ndarray) -> np.ndarray:
    """exp(ν̂) (4, 4) of a 6-vector twist (v, ω): closed form, as kinematics.base.se3_exp, without scipy."""
    v, w = twist[:3], twist[3:]
    th2 = float(w @ w)
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    W2 = W @ W
    if th2 < 1e-16:
        A, B, C = 1.0, 0.5, 1.0 / 6.0
    else:
        th = math.sqrt(th2)
        A = math.sin(th) / th
        B = (1.0 - math.cos(th)) / th2
        C = (th - math.sin(th)) / (th2 * th)
    T = np.eye(4)
    T[:3, :3] = _I3 + A * W + B * W2
    T[:3, 3] = (_I3 + B * W + C * W2) @ v
    return T


def skew_batch(v: np.ndarray) -> np.ndarray:
    """[v]× for each row of v (k, 3) → (k, 3, 3)."""
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


class LineModel:
    """The observed legs of a robot as Plücker lines, with their interaction matrices (base frame).

    Built once per law (it precomputes the finite-difference perturbations of the twist axes).
    """

    def __init__(self, robot: ParallelRobot) -> None:
        self.robot = robot
        self.analytic = isinstance(robot, DistanceLegRobot)
        self.planar_two_leg = isinstance(robot, PlanarTwoLegRobot)
        self.par4 = isinstance(robot, Par4Robot)
        self._axes = list(robot.twist_axes)
        self._perturb: list[tuple[np.ndarray, np.ndarray]] = []
        for k in self._axes:
            e = np.zeros(6)
            e[k] = _FD_STEP
            self._perturb.append((se3_exp(e), se3_exp(-e)))
        if self.analytic:
            assert isinstance(robot, DistanceLegRobot)
            self._b = robot.platform_joints_m
            self._a = robot.base_joints_m
            # [I, −[b_i]×] restricted to the controlled twist axes, per leg: (n, 3, dof)
            G = np.concatenate(
                [np.broadcast_to(np.eye(3), (len(self._b), 3, 3)), -skew_batch(self._b)], axis=2
            )
            self._G_m = np.ascontiguousarray(G[:, :, self._axes])

    def _check_lengths(self, q: np.ndarray, T: np.ndarray) -> None:
        """Raise on a zero leg length q_i (n,), or on a non-finite pose (NaN or inf reaches every q_i)."""
        if not (q.min() >= 1e-9 and q.max() < math.inf):
            require_finite(self.robot.name, "pose", T[:3].ravel().tolist())
            raise KinematicsError(f"{self.robot.name}: a leg has zero length")

    def lines(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u (n, 3), h (n, 3)) of the leg axes at pose T, base frame."""
        if self.analytic:
            d = self._b @ T[:3, :3].T + T[:3, 3] - self._a
            q = np.sqrt(np.einsum("ij,ij->i", d, d))
            self._check_lengths(q, T)
            u = d / q[:, None]
            return u, cross_rows(self._a, u)
        return self.robot.leg_lines(T)

    def jacobians(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(u, h, M_u (n, 3, dof), M_h (n, 3, dof)) at pose T, base frame, for a mobile-frame twist."""
        if self.analytic:
            R = T[:3, :3]
            d = self._b @ R.T + T[:3, 3] - self._a
            q = np.sqrt(np.einsum("ij,ij->i", d, d))
            self._check_lengths(q, T)
            u = d / q[:, None]
            G = np.einsum("ab,nbk->nak", R, self._G_m)  # Ḃ_i = R (v + ω × b_i), base frame
            proj = np.eye(3) - u[:, :, None] * u[:, None, :]
            Mu = np.einsum("nab,nbk->nak", proj, G) / q[:, None, None]  # u̇ = (I − uuᵀ) Ḃ / q
            Mh = np.einsum("nab,nbk->nak", skew_batch(self._a), Mu)  # h = A × u with A fixed
            return u, cross_rows(self._a, u), Mu, Mh
        if self.planar_two_leg:
            return self._planar_two_leg(T)
        if self.par4:
            return self._par4(T)
        u, h = self.robot.leg_lines(T)
        n, dof = u.shape[0], len(self._axes)
        Mu = np.empty((n, 3, dof))
        Mh = np.empty((n, 3, dof))
        for k, (Ep, Em) in enumerate(self._perturb):
            up, hp = self.robot.leg_lines(T @ Ep)
            um, hm = self.robot.leg_lines(T @ Em)
            Mu[:, :, k] = (up - um) / (2 * _FD_STEP)
            Mh[:, :, k] = (hp - hm) / (2 * _FD_STEP)
        return u, h, Mu, Mh

    def _planar_two_leg(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Five-bar / PRRRP (paper 003 §3): the distal link B_i(q_i)→C; u̇_i = (I − uuᵀ)(Ċ − B_i' q̇_i)/l2_i
        (eq 25 for any proximal element) with q̇ = D_inv τ, and ḣ_i = Ḃ_i × u_i + B_i × u̇_i."""
        robot = self.robot
        assert isinstance(robot, PlanarTwoLegRobot)
        q = robot.ikm(T)
        B2 = robot.proximal_points(q)
        dB2 = robot.proximal_derivatives(q)
        R2 = np.asarray(T[:2, :2], dtype=float)  # Ċ = R·(vx, vy) in the fixed plane
        d2 = T[:2, 3] - B2
        l2 = np.sqrt(np.einsum("ij,ij->i", d2, d2))
        u2 = d2 / l2[:, None]
        denom = np.einsum("ij,ij->i", u2, dB2)
        if np.any(np.abs(denom) < 1e-12):
            raise KinematicsError(f"{robot.name}: Type 1 singularity, D_inv undefined")
        D = (u2 @ R2) / denom[:, None]  # (2 legs, 2 dof): q̇_i = u_iᵀĊ / (u_iᵀB_i')
        Bdot2 = dB2[:, :, None] * D[:, None, :]  # (2, 2, dof)
        proj = np.eye(2) - u2[:, :, None] * u2[:, None, :]
        Mu2 = np.einsum("nab,nbk->nak", proj, R2[None, :, :] - Bdot2) / l2[:, None, None]
        n = B2.shape[0]
        u = np.zeros((n, 3))
        u[:, :2] = u2
        B = np.zeros((n, 3))
        B[:, :2] = B2
        Mu = np.zeros((n, 3, 2))
        Mu[:, :2] = Mu2
        Bdot = np.zeros((n, 3, 2))
        Bdot[:, :2] = Bdot2
        h = cross_rows(B, u)
        # ḣ = Ḃ × u + B × u̇ = −[u]× Ḃ + [B]× u̇
        Mh = -np.einsum("nab,nbk->nak", skew_batch(u), Bdot) + np.einsum("nab,nbk->nak", skew_batch(B), Mu)
        return u, h, Mu, Mh

    def _par4(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Par4 (paper 001 §7.3, Table V): the observed forearm bar A¹_1i → A¹_2i of length L.

        The upper end moves with the nacelle: Ȧ¹_2i = R v + (z × ED_i) ω_z/κ (chains on the rod turn
        with the nacelle angle θ = φ/κ, the others translate); the lower end with the arm:
        Ȧ¹_1i = l y_p0i q̇_i, q̇ = D_inv τ (eq 41). Then u̇ = (I − uuᵀ)(Ȧ¹_2i − Ȧ¹_1i)/L (eq 26) and
        ḣ = Ȧ¹_1i × u + A¹_1i × u̇.
        """
        robot = self.robot
        assert isinstance(robot, Par4Robot)
        q = robot.ikm(T)
        bars = robot.observed_bars(T, q)
        lower, upper = bars[:, 0], bars[:, 1]
        L = robot.forearm_length_m
        u = (upper - lower) / L
        _, y = robot.arm_directions(q)
        ED = robot.rod_vectors(robot.nacelle_angle(T))
        n = u.shape[0]
        G_up = np.empty((n, 3, 4))
        G_up[:, :, :3] = T[:3, :3]
        G_up[:, :, 3] = (
            cross_rows(np.broadcast_to(np.array([0.0, 0.0, 1.0]), ED.shape), ED) / robot.amplification
        )
        l_y = robot.arm_length_m * y
        denom = np.einsum("ij,ij->i", u, l_y)
        if np.any(np.abs(denom) < 1e-12):
            raise KinematicsError(f"{robot.name}: serial singularity (a forearm is aligned with its arm)")
        D = np.einsum("na,nak->nk", u, G_up) / denom[:, None]  # q̇_i = u·Ȧ¹_2i / (l u·y)
        A1dot = l_y[:, :, None] * D[:, None, :]
        proj = np.eye(3) - u[:, :, None] * u[:, None, :]
        Mu = np.einsum("nab,nbk->nak", proj, G_up - A1dot) / L
        Mh = -np.einsum("nab,nbk->nak", skew_batch(u), A1dot) + np.einsum(
            "nab,nbk->nak", skew_batch(lower), Mu
        )
        return u, cross_rows(lower, u), Mu, Mh


def transform_lines(a_T_b: np.ndarray, u_b: np.ndarray, h_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Plücker lines (k, 3)+(k, 3) from frame b to frame a: u' = R u, h' = R h + t × u'."""
    R, t = a_T_b[:3, :3], a_T_b[:3, 3]
    u = u_b @ R.T
    return u, h_b @ R.T + cross_rows(np.broadcast_to(t, u.shape), u)


def transform_line_jacobians(
    a_T_b: np.ndarray, Mu_b: np.ndarray, Mh_b: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Interaction matrices (k, 3, dof) of lines from frame b to a fixed frame a."""
    R, t = a_T_b[:3, :3], a_T_b[:3, 3]
    Mu = np.einsum("ab,nbk->nak", R, Mu_b)
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    Mh = np.einsum("ab,nbk->nak", R, Mh_b) + np.einsum("ab,nbk->nak", tx, Mu)
    return Mu, Mh


def _edge_parts(u: np.ndarray, h: np.ndarray, radius: float) -> tuple[np.ndarray, ...]:
    rho = np.sqrt(np.einsum("ij,ij->i", h, h))
    if np.any(rho <= radius):
        raise KinematicsError("a leg axis passes within one radius of the camera centre: no limb edges")
    hh = h / rho[:, None]
    s = radius / rho
    c = np.sqrt(1.0 - s * s)
    w = cross_rows(u, hh)
    return rho, hh, s, c, w


def edges_from_lines(u: np.ndarray, h: np.ndarray, radius: float) -> np.ndarray:
    """Limb-edge normals (k, 2, 3) of cylinders of ``radius`` (m) around lines (u, h), camera frame (eqs 6–7)."""
    _, hh, s, c, w = _edge_parts(u, h, radius)
    ch, sw = c[:, None] * hh, s[:, None] * w
    return np.stack([-ch - sw, ch - sw], axis=1)


def edge_jacobians(
    u: np.ndarray, h: np.ndarray, radius: float, Mu: np.ndarray, Mh: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(edges (k, 2, 3), L (k, 2, 3, dof)): limb-edge normals and ṅ = L τ, camera frame."""
    rho, hh, s, c, w = _edge_parts(u, h, radius)
    ch, sw = c[:, None] * hh, s[:, None] * w
    edges = np.stack([-ch - sw, ch - sw], axis=1)
    P = np.eye(3) - hh[:, :, None] * hh[:, None, :]
    hhT = hh[:, :, None] * hh[:, None, :]
    # ∂n/∂u = sinθ [ĥ]×;  ∂n/∂h = σ (sin²θ/(cosθ ρ) ĥĥᵀ + cosθ/ρ P) + sinθ/ρ (w ĥᵀ − [u]× P)
    dn_du = s[:, None, None] * skew_batch(hh)
    sym = (s * s / (c * rho))[:, None, None] * hhT + (c / rho)[:, None, None] * P
    common = (s / rho)[:, None, None] * (
        w[:, :, None] * hh[:, None, :] - np.einsum("nab,nbc->nac", skew_batch(u), P)
    )
    Lu = np.einsum("nab,nbk->nak", dn_du, Mu)
    L1 = Lu + np.einsum("nab,nbk->nak", common - sym, Mh)
    L2 = Lu + np.einsum("nab,nbk->nak", common + sym, Mh)
    return edges, np.stack([L1, L2], axis=1)


def edges_to_image(
    K: np.ndarray, edges: np.ndarray, L: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """Camera-frame edge normals (…, 3) → image-frame ones (paper 001 eq 12: ᶦᵐn = K⁻ᵀn/‖K⁻ᵀn‖), and
    their interaction matrices (…, 3, dof) (eqs 30–32: ᶦᵐL = ‖Kᵀ ᶦᵐn‖ (I − ᶦᵐn ᶦᵐnᵀ) K⁻ᵀ ᶜL).

    ``K`` maps normalized camera coordinates to the image frame: the intrinsic matrix (pixels), or
    paper 003 §2.1's conditioned pixels (origin at the centre, unit ≈ half the image).
    """
    M = np.linalg.inv(np.asarray(K, dtype=float)).T  # K⁻ᵀ
    v = edges @ M.T
    norm = np.sqrt(np.einsum("...i,...i->...", v, v))
    n_im = v / norm[..., None]
    if L is None:
        return n_im, None
    P = np.eye(3) - n_im[..., :, None] * n_im[..., None, :]
    L_im = np.einsum("...ab,bc,...ck->...ak", P, M, L) / norm[..., None, None]
    return n_im, L_im


def lines_from_edges(edges: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Leg axes (u (k, 3), h (k, 3)) from the two limb-edge normals (k, 2, 3) of cylinders of ``radius``.

    u = n¹ × n² / ‖·‖ (paper 003 eq 8); ĥ ∝ n² − n¹ and ‖n¹ + n²‖ = 2 sinθ = 2R/ρ (from eqs 6–7).
    Paper 003 eq 13 writes the closest point as D ∝ +(n¹ + n²); with eqs 6, 7 and 9 as printed the
    consistent sign is D = ρ u × ĥ ∝ −(n¹ + n²), used here (a round-trip test checks it).
    """
    n1, n2 = edges[:, 0], edges[:, 1]
    u = cross_rows(n1, n2)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    diff = n2 - n1
    hh = diff / np.linalg.norm(diff, axis=1, keepdims=True)
    two_sin = np.linalg.norm(n1 + n2, axis=1)
    rho = 2.0 * radius / np.maximum(two_sin, 1e-15)
    return u, hh * rho[:, None]


def intersect_two_lines(u1: np.ndarray, h1: np.ndarray, u2: np.ndarray, h2: np.ndarray) -> np.ndarray:
    """The common point (3,) of two coplanar Plücker lines (u, h = P × u), paper 003 eq 33:
    C = ((−h1·N) u2 + (h2·N) u1 + (h1·u2) N) / ((u1 × u2)·N), N the coordinate axis that makes the
    denominator largest. This is how paper 003 rebuilds the five-bar's end-effector from its two legs
    with no other geometric parameter; raises at its singularity (parallel or equal lines)."""
    c = np.cross(u1, u2)
    k = int(np.argmax(np.abs(c)))
    if abs(c[k]) < 1e-12:
        raise KinematicsError("the two leg lines are parallel: no intersection (Type 2 singularity)")
    N = np.zeros(3)
    N[k] = 1.0
    return (-(h1 @ N) * u2 + (h2 @ N) * u1 + (h1 @ u2) * N) / c[k]


# -- pose features (paper 000) ------------------------------------------------------------------


def pose_error(platform_T_target: np.ndarray) -> np.ndarray:
    """s = (ᵐt_m*, θu) (6,) of the target frame seen from the current platform frame (m, rad)."""
    return np.concatenate([platform_T_target[:3, 3], rotvec_fast(platform_T_target[:3, :3])])


def inverse_left_jacobian_so3(theta_u: np.ndarray) -> np.ndarray:
    """L_ω = J_l⁻¹(θu) (3, 3): d(θu)/dt for a left perturbation of the rotation."""
    theta = float(np.linalg.norm(theta_u))
    W = np.array(
        [[0.0, -theta_u[2], theta_u[1]], [theta_u[2], 0.0, -theta_u[0]], [-theta_u[1], theta_u[0], 0.0]]
    )
    if theta < 1e-8:
        return np.eye(3) - 0.5 * W + (W @ W) / 12.0
    coef = 1.0 / theta**2 - (1.0 + np.cos(theta)) / (2.0 * theta * np.sin(theta))
    return np.eye(3) - 0.5 * W + coef * (W @ W)


def pose_interaction(s: np.ndarray) -> np.ndarray:
    """L(s) (6, 6) with ṡ = L·τ for s = (ᵐt_m*, θu) and τ the current platform's twist (paper 000 eq 12).

    From d(ᵐT_m*)/dt = −τ̂·ᵐT_m*: ṫ = −v + [t]×ω and d(θu)/dt = −L_ω ω.
    """
    t = s[:3]
    L = np.zeros((6, 6))
    L[:3, :3] = -np.eye(3)
    L[:3, 3:] = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    L[3:, 3:] = -inverse_left_jacobian_so3(s[3:])
    return L
