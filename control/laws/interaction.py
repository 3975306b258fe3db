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

import numpy as np

from jointfree.control.kinematics.base import ParallelRobot, rotvec_from_pose, se3_exp
from jointfree.control.kinematics.distance_leg import DistanceLegRobot
from jointfree.errors import KinematicsError

_FD_STEP = 1e-6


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
            G = np.concatenate([np.broadcast_to(np.eye(3), (len(self._b), 3, 3)), -skew_batch(self._b)], axis=2)
            self._G_m = np.ascontiguousarray(G[:, :, self._axes])

    def lines(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u (n, 3), h (n, 3)) of the leg axes at pose T, base frame."""
        if self.analytic:
            d = self._b @ T[:3, :3].T + T[:3, 3] - self._a
            q = np.sqrt(np.einsum("ij,ij->i", d, d))
            if np.any(q < 1e-9):
                raise KinematicsError(f"{self.robot.name}: a leg has zero length")
            u = d / q[:, None]
            return u, np.cross(self._a, u)
        return self.robot.leg_lines(T)

    def jacobians(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(u, h, M_u (n, 3, dof), M_h (n, 3, dof)) at pose T, base frame, for a mobile-frame twist."""
        if self.analytic:
            R = T[:3, :3]
            d = self._b @ R.T + T[:3, 3] - self._a
            q = np.sqrt(np.einsum("ij,ij->i", d, d))
            if np.any(q < 1e-9):
                raise KinematicsError(f"{self.robot.name}: a leg has zero length")
            u = d / q[:, None]
            G = np.einsum("ab,nbk->nak", R, self._G_m)  # Ḃ_i = R (v + ω × b_i), base frame
            proj = np.eye(3) - u[:, :, None] * u[:, None, :]
            Mu = np.einsum("nab,nbk->nak", proj, G) / q[:, None, None]  # u̇ = (I − uuᵀ) Ḃ / q
            Mh = np.einsum("nab,nbk->nak", skew_batch(self._a), Mu)  # h = A × u with A fixed
            return u, np.cross(self._a, u), Mu, Mh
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


def transform_lines(a_T_b: np.ndarray, u_b: np.ndarray, h_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Plücker lines (k, 3)+(k, 3) from frame b to frame a: u' = R u, h' = R h + t × u'."""
    R, t = a_T_b[:3, :3], a_T_b[:3, 3]
    u = u_b @ R.T
    return u, h_b @ R.T + np.cross(t, u)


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
    w = np.cross(u, hh)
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
    common = (s / rho)[:, None, None] * (w[:, :, None] * hh[:, None, :] - np.einsum("nab,nbc->nac", skew_batch(u), P))
    Lu = np.einsum("nab,nbk->nak", dn_du, Mu)
    L1 = Lu + np.einsum("nab,nbk->nak", common - sym, Mh)
    L2 = Lu + np.einsum("nab,nbk->nak", common + sym, Mh)
    return edges, np.stack([L1, L2], axis=1)


def lines_from_edges(edges: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Leg axes (u (k, 3), h (k, 3)) from the two limb-edge normals (k, 2, 3) of cylinders of ``radius``.

    u = n¹ × n² / ‖·‖ (paper 003 eq 8); ĥ ∝ n² − n¹ and ‖n¹ + n²‖ = 2 sinθ = 2R/ρ (from eqs 6–7).
    Paper 003 eq 13 writes the closest point as D ∝ +(n¹ + n²); with eqs 6, 7 and 9 as printed the
    consistent sign is D = ρ u × ĥ ∝ −(n¹ + n²), used here (a round-trip test checks it).
    """
    n1, n2 = edges[:, 0], edges[:, 1]
    u = np.cross(n1, n2)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    diff = n2 - n1
    hh = diff / np.linalg.norm(diff, axis=1, keepdims=True)
    two_sin = np.linalg.norm(n1 + n2, axis=1)
    rho = 2.0 * radius / np.maximum(two_sin, 1e-15)
    return u, hh * rho[:, None]


# -- pose features (paper 000) ------------------------------------------------------------------


def pose_error(platform_T_target: np.ndarray) -> np.ndarray:
    """s = (ᵐt_m*, θu) (6,) of the target frame seen from the current platform frame (m, rad)."""
    return np.concatenate([platform_T_target[:3, 3], rotvec_from_pose(platform_T_target)])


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
