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
from jointfree.control.laws.fastpath import CameraLegModel, edge_model, gn_step, move, skew
from jointfree.control.laws.gains import Gain
from jointfree.control.laws.interaction import LineModel, edges_to_image, lines_from_edges, skew_batch
from jointfree.control.laws.limits import Limits
from jointfree.errors import ConfigError, KinematicsError
from jointfree.vision.features import Measurement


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
        self.line_model = LineModel(robot)
        n = robot.n_legs
        self.legs = np.arange(n) if legs is None else np.asarray(sorted(set(int(i) for i in legs)))
        if self.legs.size == 0 or self.legs.min() < 0 or self.legs.max() >= n:
            raise ConfigError(
                f"law {self.name}", "legs", f"leg indices must lie in 0..{n - 1}, got {list(self.legs)}"
            )
        self._all_legs = len(self.legs) == n
        # the camera frame is needed by the model before Law.__init__ computes the desired features
        extrinsics = CameraExtrinsics.from_setup(camera) if camera is not None else CameraExtrinsics()
        self.cam_model = CameraLegModel(robot, extrinsics.cam_T_base, self.legs)
        camera = extrinsics
        self.estimator_iterations = int(estimator_iterations)
        self._initial_guess = np.array(
            robot.home_T if initial_guess_T is None else initial_guess_T, dtype=float
        )
        self._T_est: np.ndarray | None = None
        super().__init__(robot, camera, base_T_target, gain=gain, limits=limits, monitor=monitor)
        if self.camera.mount != "eye_to_hand":
            raise ConfigError(
                f"law {self.name}", "camera.mount", "leg-observation laws need a fixed (eye-to-hand) camera"
            )
        s_d, J_d = self.model_features(self.base_T_target)
        self._refuse_if_uncontrollable(self._interaction(J_d, s_d), self.describe_features())

    # -- model side -----------------------------------------------------------------------------
    def describe_features(self) -> str:
        return self.required_features

    def _camera_lines(self, T: np.ndarray) -> tuple[np.ndarray, ...]:
        """(u, h (legs, 3), M_u, M_h (legs, 3, dof)) of the observed legs at T, camera frame."""
        return self.cam_model.jacobians(T)

    def model_features(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s (legs, vectors_per_leg, 3), J (legs, vectors_per_leg, 3, dof)) predicted at pose T, camera frame."""
        raise NotImplementedError

    def measured_features(self, m: Measurement) -> tuple[np.ndarray, np.ndarray]:
        """(s (legs, vectors_per_leg, 3), valid (legs, vectors_per_leg) bool) from a measurement."""
        raise NotImplementedError

    def _desired(self, base_T_target: np.ndarray) -> np.ndarray:
        s, _ = self.model_features(base_T_target)
        # e = s × s_d = −[s_d]× s and N = −[s_d]× J: the same matrix every frame, kept
        self._neg_skew_d = -skew(s) if self.geodesic else None
        return s

    def estimator_features(self, m: Measurement) -> tuple[Any, np.ndarray, np.ndarray]:
        """(model function T → (s, J), measured s, valid) the pose estimate fits; default: the law's own."""
        s, valid = self.measured_features(m)
        return self.model_features, s, valid

    def _interaction(self, J: np.ndarray, s_d: np.ndarray) -> np.ndarray:
        """N (rows, dof) for the error e(s, s_d), given the features' interaction J (…, 3, dof)."""
        # geodesic: e = s × s_d → ė = −[s_d]× ṡ;  difference: ė = ṡ
        N = -np.einsum("...ab,...bk->...ak", skew_batch(s_d), J) if self.geodesic else J
        return N.reshape(-1, J.shape[-1])

    # -- per frame ------------------------------------------------------------------------------
    def reset(self) -> None:
        super().reset()
        self._T_est = None

    def estimate_pose(
        self, model: Any, s_meas: np.ndarray, rows: np.ndarray | None, what: str
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Gauss–Newton fit of ``model(T) → (s, J)`` to measured features; returns (T̂, s(T̂), J(T̂)).
        ``rows``: boolean mask of the valid feature rows, or None when every row is valid."""
        cold = self._T_est is None
        T = self._initial_guess.copy() if self._T_est is None else self._T_est
        # Warm: at least ``estimator_iterations`` steps, more (≤ 10) while a step still exceeds
        # 1e-4 (0.1 mm or 0.1 mrad: the robot moved fast between frames). The interaction J of the
        # last evaluation is reused for the law — at most that last small step away from T̂ — so a
        # frame costs one model evaluation when the robot is slow, two or three when it is fast.
        max_iter = 50 if cold else 10
        min_iter = 1 if cold else max(1, self.estimator_iterations)
        target = s_meas.reshape(-1) if rows is None else s_meas.reshape(-1)[rows]
        axes = self._twist_axes
        dof = len(axes)
        for it in range(max_iter):
            s, J = model(T)
            if rows is None:
                r = target - s.reshape(-1)
                step = gn_step(J.reshape(-1, dof), r)
            else:
                r = target - s.reshape(-1)[rows]
                step = gn_step(J.reshape(-1, dof)[rows], r)
            norm = math.sqrt(float(step @ step))
            if norm < 1e-10 or (not cold and it + 1 >= min_iter and norm < 1e-4):
                if norm >= 1e-10:
                    T = move(T, step, axes)
                break
            if norm > 0.1:  # damped: keeps a cold start from jumping to another assembly mode
                step *= 0.1 / norm
            T = move(T, step, axes)
        rms = math.sqrt(float(r @ r) / r.size) if r.size else math.inf
        if not rms <= self.max_estimate_rms:
            self._T_est = None
            raise StepFailure(
                STOP_POSE_ESTIMATE,
                f"the robot model does not fit the measured {what} (RMS residual {rms:.3g})",
            )
        self._T_est = T
        return T, s, J

    def _step(self, measurement: Measurement) -> Step:
        s_meas, valid = self.measured_features(measurement)
        dof = self.robot.dof
        rows: np.ndarray | None = None  # None: every row (all features valid, no fancy indexing)
        if not valid.all():
            rows = np.repeat(valid.reshape(-1), 3)
            legs_seen = int(np.sum(np.any(valid, axis=1)))
            if np.sum(rows) < dof or legs_seen == 0:
                raise StepFailure(STOP_TRACKING, f"only {legs_seen} of {len(self.legs)} legs measured")
        elif 3 * valid.size < dof:
            raise StepFailure(STOP_TRACKING, f"only {len(self.legs)} of {len(self.legs)} legs measured")
        model, s_est, valid_est = self.estimator_features(measurement)
        try:
            if model == self.model_features:  # bound methods: equal, never identical
                T_hat, _, J = self.estimate_pose(model, s_est, rows, self.required_features)
            else:
                rows_est = None if valid_est.all() else np.repeat(valid_est.reshape(-1), 3)
                T_hat, _, J_est = self.estimate_pose(model, s_est, rows_est, "leg lines")
                J = self._interaction_from_estimator(J_est, T_hat)
        except KinematicsError as exc:
            # the features put the robot at (or beyond) its workspace boundary — a Type 1
            # singularity, a leg out of reach: a workspace stop, not a tracking problem
            self._T_est = None
            raise StepFailure(
                STOP_KINEMATICS, f"the pose estimate reached the workspace boundary: {exc}"
            ) from None
        M = self._neg_skew_d
        if M is not None:  # geodesic: e = s × s_d = −[s_d]× s, N = −[s_d]× J
            e = np.einsum("...ab,...b->...a", M, s_meas).reshape(-1)
            N = np.matmul(M, J).reshape(-1, dof)
        else:
            e = (s_meas - self._desired_features).reshape(-1)
            N = J.reshape(-1, dof)
        if rows is None:
            return Step(error=e, N=N, base_T_platform=T_hat)
        return Step(error=e[rows], N=N[rows], base_T_platform=T_hat)

    def _interaction_from_estimator(self, J_est: np.ndarray, T_hat: np.ndarray) -> np.ndarray:
        """The law's feature interaction at T̂ when the estimate fitted other features (default: evaluate)."""
        return self.model_features(T_hat)[1]

    def _legs_array(self, name: str, a: np.ndarray | None, shape_tail: tuple[int, ...]) -> np.ndarray:
        if a is None:
            raise StepFailure(STOP_TRACKING, f"the measurement has no {name}")
        a = np.asarray(a, dtype=float)
        if a.shape != (self.robot.n_legs, *shape_tail):
            raise StepFailure(
                "bad_measurement", f"{name} has shape {a.shape}, expected {(self.robot.n_legs, *shape_tail)}"
            )
        return a if self._all_legs else a[self.legs]

    def _edges_valid(self, m: Measurement) -> np.ndarray:
        if m.edge_valid is None:
            return np.ones((len(self.legs), 2), dtype=bool)
        v = np.asarray(m.edge_valid, dtype=bool)
        if v.shape != (self.robot.n_legs, 2):
            raise StepFailure(
                "bad_measurement", f"edge_valid has shape {v.shape}, expected {(self.robot.n_legs, 2)}"
            )
        return v if self._all_legs else v[self.legs]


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
        super().__init__(*args, **kwargs)

    def _line_features(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u_c, h_c, Mu_c, Mh_c = self._camera_lines(T)
        return np.stack([u_c, h_c], axis=1), np.stack([Mu_c, Mh_c], axis=1)

    def _interaction_from_estimator(self, J_est: np.ndarray, T_hat: np.ndarray) -> np.ndarray:
        if J_est.shape[1] == 2:  # fitted the lines (u, h): the direction rows M_u are already there
            return J_est[:, :1]
        return super()._interaction_from_estimator(J_est, T_hat)

    def estimator_features(self, m: Measurement) -> tuple[Any, np.ndarray, np.ndarray]:
        has_lines = (m.directions is not None and m.moments is not None) or m.edges is not None
        if self.pose_from == "directions" or (self.pose_from == "auto" and not has_lines):
            return super().estimator_features(m)
        if not has_lines:
            raise StepFailure(STOP_TRACKING, "pose_from='lines' but the measurement has no moments or edges")
        s, valid = _measured_lines(self, m)
        return self._line_features, s, valid

    # cond(N) of leg directions is ~5–40 over the shipped robots' workspaces (hexapod, Par4,
    # five-bar) and grows without bound at the hidden robot's singularities; paper 003's Table 1
    # targets, picked "near" one, sit at 400–600, where 1 px of noise already costs 10–40 mm.
    interaction_thresholds = (50.0, 500.0)

    def describe_features(self) -> str:
        return "leg directions"

    def model_features(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u_c, _, Mu_c, _ = self._camera_lines(T)
        return u_c[:, None, :], Mu_c[:, None, :, :]

    def measured_features(self, m: Measurement) -> tuple[np.ndarray, np.ndarray]:
        if m.directions is not None:
            u = self._legs_array("directions", m.directions, (3,))
            valid = np.ones((len(self.legs), 1), dtype=bool)
            if m.edge_valid is not None:
                valid[:, 0] = np.all(self._edges_valid(m), axis=1)
        else:
            edges = self._legs_array("directions (or edges)", m.edges, (2, 3))
            u, _ = lines_from_edges(edges, self.robot.leg_radius_m)
            valid = np.all(self._edges_valid(m), axis=1)[:, None]
        return u[:, None, :], valid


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

    def model_features(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u_c, h_c, Mu_c, Mh_c = self._camera_lines(T)
        edges, L = edge_model(u_c, h_c, self.robot.leg_radius_m, Mu_c, Mh_c)
        if self.image_K is not None:
            n_im, L_im = edges_to_image(self.image_K, edges, L)
            assert L_im is not None
            return n_im, L_im
        return edges, L

    def measured_features(self, m: Measurement) -> tuple[np.ndarray, np.ndarray]:
        edges = self._legs_array("edges", m.edges, (2, 3))
        valid = self._edges_valid(m)
        if self.image_K is not None:
            safe = np.where(valid[..., None], edges, np.array([1.0, 0.0, 0.0]))  # lost edges may hold zeros
            edges = edges_to_image(self.image_K, safe)[0]
        return edges, valid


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
    max_estimate_rms = 0.05

    def describe_features(self) -> str:
        return "leg lines (Plücker coordinates)"

    def model_features(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u_c, h_c, Mu_c, Mh_c = self._camera_lines(T)
        return np.stack([u_c, h_c], axis=1), np.stack([Mu_c, Mh_c], axis=1)

    def measured_features(self, m: Measurement) -> tuple[np.ndarray, np.ndarray]:
        return _measured_lines(self, m)


def _measured_lines(law: LegLaw, m: Measurement) -> tuple[np.ndarray, np.ndarray]:
    """Measured leg lines (legs, 2, 3) = (u, h) and validity (legs, 2), from directions+moments or edges."""
    if m.directions is not None and m.moments is not None:
        u = law._legs_array("directions", m.directions, (3,))
        h = law._legs_array("moments", m.moments, (3,))
        ok = np.ones(len(law.legs), dtype=bool)
        if m.edge_valid is not None:
            ok = np.all(law._edges_valid(m), axis=1)
    else:
        edges = law._legs_array("lines (directions and moments, or edges)", m.edges, (2, 3))
        ok = np.all(law._edges_valid(m), axis=1)
        dummy = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # lost legs: any finite stand-in, masked below
        u, h = lines_from_edges(np.where(ok[:, None, None], edges, dummy), law.robot.leg_radius_m)
    return np.stack([u, h], axis=1), np.stack([ok, ok], axis=1)
