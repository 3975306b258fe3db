"""The fused fast path of the laws (control/laws/fastpath.py) computes what the straightforward way does.

:class:`StraightforwardLaw` below is the "straightforward way" of issue 11, written for every law and
robot family: per-leg and per-feature Python loops with ``np.cross``/``np.outer``, ``numpy.linalg.pinv``
of the stacked matrices (each Gauss–Newton step of the pose estimate and N⁺e), ``np.linalg.cond`` for
the monitor, scipy's SE(3) exponential through ``robot.move``; the leg lines and their base-frame
velocities come from :class:`jointfree.control.laws.interaction.LineModel` (checked against finite
differences in test_laws_interaction_matrices.py). Same warm-started estimate and stopping rule as the
laws. Every law on every robot, over the same frames from the same cold start, must give the same
twist, q̇, error and condition numbers to ~1e-9 relative, and stop for the same reasons. The benchmark
(`jointfree bench`) may reuse this class as its peer.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from jointfree.control.kinematics.base import inverse_pose, pose_from_rotvec, rotvec_from_pose, se3_exp
from jointfree.control.laws import LAWS, LegDirectionLaw, LegEdgeLaw, make_law
from jointfree.control.laws.fastpath import (
    CameraLegModel,
    edge_model,
    gn_step,
    lsq_twist,
    matrix_cond,
    measurement_finite,
    move,
    square_solve,
)
from jointfree.control.laws.interaction import (
    LineModel,
    edge_jacobians,
    inverse_left_jacobian_so3,
    transform_line_jacobians,
    transform_lines,
)
from jointfree.control.laws.kinematic_sim import GeometricFeatureCamera
from jointfree.errors import JointfreeError
from jointfree.robots import load_robot
from jointfree.vision.camera_setup import default_camera_setup
from jointfree.vision.features import Measurement
from jointfree.vision.lines import lines_from_edges

ROBOTS = ("gough_stewart", "par4", "five_bar", "prrrp", "cable_planar")


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


class StraightforwardLaw:
    """One law step the straightforward way (see module docstring); constant gain, no limits."""

    def __init__(self, law: Any) -> None:
        self.law = law
        self.robot = law.robot
        self.name = law.name
        self.lam = float(law.gain(1.0))
        self.cam_T_base = law.camera.cam_T_base
        self.legs = [int(i) for i in getattr(law, "legs", range(self.robot.n_legs))]
        self.lines_model = LineModel(self.robot)
        self.T_est: np.ndarray | None = None
        self.T_guess = np.array(getattr(law, "_initial_guess", self.robot.home_T), dtype=float)
        self.image_K = getattr(law, "image_K", None)
        self.s_d = None if self.name == "pose" else self.features(law.base_T_target, self.kind())[0]

    def kind(self) -> str:
        return {"leg-direction": "directions", "leg-edge": "edges", "line": "lines"}[self.name]

    # -- model: per-leg loops -------------------------------------------------------------------
    def features(self, T: np.ndarray, kind: str) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Per feature (leg-major): the 3-vector s and its (3, dof) interaction J, camera frame."""
        u_b, h_b, Mu_b, Mh_b = self.lines_model.jacobians(T)
        R, t = self.cam_T_base[:3, :3], self.cam_T_base[:3, 3]
        radius = self.robot.leg_radius_m
        s: list[np.ndarray] = []
        J: list[np.ndarray] = []
        for i in self.legs:
            u = R @ u_b[i]
            h = R @ h_b[i] + np.cross(t, u)
            Mu = R @ Mu_b[i]
            Mh = R @ Mh_b[i] + _skew(t) @ Mu
            if kind == "directions":
                s.append(u)
                J.append(Mu)
            elif kind == "lines":
                s += [u, h]
                J += [Mu, Mh]
            else:
                rho = np.linalg.norm(h)
                if rho <= radius:
                    raise JointfreeError("a leg axis passes within one radius of the camera centre")
                hh = h / rho
                sn = radius / rho
                cs = math.sqrt(1.0 - sn * sn)
                w = np.cross(u, hh)
                P = np.eye(3) - np.outer(hh, hh)
                dn_du = sn * _skew(hh)
                sym = sn * sn / (cs * rho) * np.outer(hh, hh) + cs / rho * P
                common = sn / rho * (np.outer(w, hh) - _skew(u) @ P)
                for sign in (-1.0, 1.0):
                    n = sign * cs * hh - sn * w
                    L = dn_du @ Mu + (common + sign * sym) @ Mh
                    if self.image_K is not None:  # paper 001 eqs 12, 30–32
                        Minv = np.linalg.inv(self.image_K).T
                        v = Minv @ n
                        n_im = v / np.linalg.norm(v)
                        L = (np.eye(3) - np.outer(n_im, n_im)) @ Minv @ L / np.linalg.norm(v)
                        n = n_im
                    s.append(n)
                    J.append(L)
        return s, J

    def leg_line(self, m: Measurement, i: int, both: bool) -> tuple[np.ndarray, np.ndarray]:
        """Leg i's measured (u, h): given, or from its two edges (zeros, unused, when one is lost)."""
        if m.directions is not None and (m.moments is not None or m.edges is None):
            return np.asarray(m.directions[i]), np.asarray(m.moments[i]) if m.moments is not None else None
        assert m.edges is not None
        if not both:
            return np.zeros(3), np.zeros(3)
        u, h = lines_from_edges(np.asarray(m.edges[i : i + 1], dtype=float), self.robot.leg_radius_m)
        return u[0], h[0]

    def measured(self, m: Measurement, kind: str) -> tuple[list[np.ndarray], list[bool]]:
        s: list[np.ndarray] = []
        ok: list[bool] = []
        for i in self.legs:
            both = bool(m.edge_valid is None or np.all(m.edge_valid[i]))
            if kind == "directions":
                s.append(self.leg_line(m, i, both)[0])
                ok.append(both)
            elif kind == "lines":
                u, h = self.leg_line(m, i, both)
                s += [u, h]
                ok += [both, both]
            else:
                assert m.edges is not None
                for j in range(2):
                    n = np.asarray(m.edges[i, j], dtype=float)
                    valid = bool(m.edge_valid is None or m.edge_valid[i, j])
                    if self.image_K is not None:
                        v = np.linalg.inv(self.image_K).T @ (n if valid else np.array([1.0, 0.0, 0.0]))
                        n = v / np.linalg.norm(v)
                    s.append(n)
                    ok.append(valid)
        return s, ok

    def estimate(self, m: Measurement, kind: str) -> tuple[np.ndarray, list[np.ndarray]]:
        """Gauss–Newton on the features ``kind``; returns (T̂, J of the last evaluation)."""
        s_meas, ok = self.measured(m, kind)
        cold = self.T_est is None
        T = self.T_guess.copy() if self.T_est is None else self.T_est
        for _ in range(50 if cold else 10):
            s, J = self.features(T, kind)
            r = np.concatenate([s_meas[k] - s[k] for k in range(len(s)) if ok[k]])
            Js = np.vstack([J[k] for k in range(len(J)) if ok[k]])
            step = np.linalg.pinv(Js) @ r
            norm = float(np.linalg.norm(step))
            if norm < 1e-10 or (not cold and norm < 1e-4):
                if norm >= 1e-10:
                    T = self.robot.move(T, step)
                break
            if norm > 0.1:
                step = step * 0.1 / norm
            T = self.robot.move(T, step)
        rms = float(np.sqrt(np.mean(r * r)))
        limit = 0.05 if self.name == "line" else 0.02
        if not rms <= limit:
            self.T_est = None
            raise RuntimeError("pose_estimate_failed")
        self.T_est = T
        return T, J

    def compute(self, m: Measurement) -> dict[str, Any]:
        arrays = (m.cam_T_pattern, m.edges, m.directions, m.moments)
        if not all(np.all(np.isfinite(a)) for a in arrays if a is not None):
            return {"stop": "bad_measurement"}
        try:
            return self._compute(m)
        except RuntimeError as exc:
            return {"stop": str(exc)}

    def _compute(self, m: Measurement) -> dict[str, Any]:
        robot = self.robot
        if self.name == "pose":
            assert m.cam_T_pattern is not None
            T = self.law.camera.base_T_platform_from_pattern(m.cam_T_pattern)
            d = inverse_pose(T) @ self.law.base_T_target
            e_full = np.concatenate([d[:3, 3], rotvec_from_pose(d)])
            L = np.zeros((6, 6))
            L[:3, :3] = -np.eye(3)
            L[:3, 3:] = _skew(e_full[:3])
            L[3:, 3:] = -inverse_left_jacobian_so3(e_full[3:])
            ax = list(robot.twist_axes)
            e, N = e_full[ax], L[np.ix_(ax, ax)]
        else:
            kind = self.kind()
            s_meas, ok = self.measured(m, kind)
            if 3 * sum(ok) < robot.dof or not any(ok):
                return {"stop": "tracking_lost"}
            if self.name == "leg-direction" and (m.moments is not None or m.edges is not None):
                T, J_lines = self.estimate(m, "lines")  # LegDirectionLaw(pose_from="auto")
                J = J_lines[0::2]
            else:
                T, J = self.estimate(m, kind)
            assert self.s_d is not None
            rows = [k for k in range(len(s_meas)) if ok[k]]
            if self.name == "line":
                e = np.concatenate([s_meas[k] - self.s_d[k] for k in rows])
                N = np.vstack([J[k] for k in rows])
            else:
                e = np.concatenate([np.cross(s_meas[k], self.s_d[k]) for k in rows])
                N = np.vstack([-_skew(self.s_d[k]) @ J[k] for k in rows])
        tau = np.linalg.pinv(N) @ e
        D = robot.dinv(T)
        cond_n, cond_d = float(np.linalg.cond(N)), float(np.linalg.cond(D))
        slowdown, reason, _ = self.law.monitor.assess(cond_n, cond_d)
        if reason is not None:
            return {"stop": reason, "error": e}
        twist = -self.lam * slowdown * tau
        return {
            "stop": None,
            "twist": twist,
            "qdot": D @ twist,
            "error": e,
            "cond_n": cond_n,
            "cond_d": cond_d,
        }


def _frames(robot: Any, setup: Any, noisy: bool, n: int = 8) -> list[Measurement]:
    """Measurements along a straight path from an offset pose to home (fixed seed)."""
    cam = GeometricFeatureCamera(
        robot,
        setup,
        pixel_noise_px=0.3 if noisy else 0.0,
        round_px=noisy,
        rng=np.random.default_rng(7),
    )
    home = robot.components(robot.home_T)
    offset = 0.2 * robot.workspace_half_range() * np.array([1.0, -0.7, 0.5, 0.8, -0.6, 0.4][: robot.dof])
    return [cam.measure(robot.pose(home + a * offset), 0.04 * k) for k, a in enumerate(np.linspace(1, 0, n))]


def _cases() -> list[tuple[str, str, dict[str, Any]]]:
    out: list[tuple[str, str, dict[str, Any]]] = [(r, law, {}) for r in ROBOTS for law in LAWS]
    out += [("gough_stewart", "leg-edge", {"legs": [0, 1, 2, 4]}), ("par4", "leg-edge", {"legs": [0, 1, 3]})]
    out += [("gough_stewart", "leg-edge", {"image_K": "camera"})]
    return out


def _law_and_reference(
    robot_name: str, law_name: str, options: dict[str, Any]
) -> tuple[Any, Any, Any, StraightforwardLaw]:
    """(robot, camera setup, law, its straightforward reference); skips where the law refuses the robot."""
    robot = load_robot(robot_name)
    setup = default_camera_setup(robot)
    opts = dict(options)
    if opts.get("image_K") == "camera":
        opts["image_K"] = setup.model.K
    if law_name != "pose":
        opts["initial_guess_T"] = robot.home_T @ pose_from_rotvec(np.full(3, 1e-3), np.zeros(3))
    try:
        law = make_law(law_name, robot, setup, robot.home_T, gain=2.0, **opts)
    except JointfreeError:
        pytest.skip(f"{law_name} cannot control {robot_name} (refused at construction, tested elsewhere)")
    return robot, setup, law, StraightforwardLaw(law)


@pytest.mark.parametrize("noisy", [False, True], ids=["clean", "rounded"])
@pytest.mark.parametrize(("robot_name", "law_name", "options"), _cases())
def test_each_law_matches_the_straightforward_way(
    robot_name: str, law_name: str, options: dict[str, Any], noisy: bool
) -> None:
    robot, setup, law, ref = _law_and_reference(robot_name, law_name, options)
    frames = _frames(robot, setup, noisy)
    got: dict[str, list[np.ndarray]] = {"twist": [], "qdot": [], "error": []}
    want: dict[str, list[np.ndarray]] = {"twist": [], "qdot": [], "error": []}
    for m in frames + frames[::-1]:
        ours, theirs = law.compute(m), ref.compute(m)
        assert ours.stop_reason == theirs["stop"], (ours.stop_message, theirs["stop"])
        if theirs["stop"] is not None:
            continue
        for key in got:
            got[key].append(getattr(ours, key))
            want[key].append(theirs[key])
        assert ours.cond_interaction == pytest.approx(theirs["cond_n"], rel=1e-7)
        assert ours.cond_dinv == pytest.approx(theirs["cond_d"], rel=1e-9)
    # clean frames all command motion; with 1 px rounding some laws stop (for the same reason, above:
    # the planar cable robot's lines do not fit its model within the RMS bound at 1 px)
    assert noisy or len(got["qdot"]) == 2 * len(frames)
    if not got["qdot"]:
        return
    for key in got:
        # relative to the run's largest value: near the target the command itself is ~1e-16
        w = np.array(want[key])
        np.testing.assert_allclose(
            np.array(got[key]), w, rtol=0, atol=1e-9 * float(np.max(np.abs(w))), err_msg=key
        )


def _lose(m: Measurement, lost: tuple[int, ...], fill: float, edges_only: bool) -> Measurement:
    """``m`` with edges lost (``lost``: a leg, or a leg and an edge) as the edge tracker hands them
    over: flagged in ``edge_valid``, their data (and the lines of every leg with a lost edge) ``fill``."""
    assert m.edges is not None and m.directions is not None and m.moments is not None
    valid = np.ones(m.edges.shape[:2], dtype=bool) if m.edge_valid is None else m.edge_valid.copy()
    valid[lost] = False
    both = valid.all(axis=1)[:, None]
    return dataclasses.replace(
        m,
        edges=np.where(valid[..., None], m.edges, fill),
        edge_valid=valid,
        directions=None if edges_only else np.where(both, m.directions, fill),
        moments=None if edges_only else np.where(both, m.moments, fill),
    )


@pytest.mark.parametrize(
    "variant", ["zeroed", "zeroed-edges-only", "nan"], ids=["zeroed", "edges-only", "nan"]
)
@pytest.mark.parametrize(("robot_name", "law_name", "options"), [c for c in _cases() if c[1] != "pose"])
def test_each_leg_law_matches_the_straightforward_way_with_lost_edges_and_legs(
    robot_name: str, law_name: str, options: dict[str, Any], variant: str
) -> None:
    """The masked paths (valid rows, ``_edges_valid``, the stand-ins of lost legs' edges): frames lose
    edge 2 of the first leg, or the whole last leg (of the robot, observed or not), or nothing, in
    turn; the rest as in the test above. NaN-filled losses stop every law as a bad measurement."""
    robot, setup, law, ref = _law_and_reference(robot_name, law_name, options)
    fill = math.nan if variant == "nan" else 0.0
    losses: list[tuple[int, ...] | None] = [None, (0, 1), (robot.n_legs - 1,)]
    frames = []
    for k, m in enumerate(_frames(robot, setup, noisy=False, n=9)):
        lost = losses[k % 3]
        frames.append(m if lost is None else _lose(m, lost, fill, variant == "zeroed-edges-only"))
    got: list[np.ndarray] = []
    want: list[np.ndarray] = []
    stops: set[str | None] = set()
    for m in frames + frames[::-1]:
        ours, theirs = law.compute(m), ref.compute(m)
        assert ours.stop_reason == theirs["stop"], (ours.stop_message, theirs["stop"])
        stops.add(theirs["stop"])
        if theirs["stop"] is None:
            got.append(ours.qdot)
            want.append(theirs["qdot"])
            assert ours.cond_interaction == pytest.approx(theirs["cond_n"], rel=1e-7)
    if variant == "nan":
        assert "bad_measurement" in stops
    w = np.array(want)
    assert w.size, "no frame commanded motion"
    np.testing.assert_allclose(np.array(got), w, rtol=0, atol=1e-9 * float(np.max(np.abs(w))))


# -- the kernels one by one ------------------------------------------------------------------------


@pytest.mark.parametrize("name", ROBOTS)
def test_camera_leg_model_and_edges_match_the_base_frame_chain(name: str) -> None:
    robot = load_robot(name)
    setup = default_camera_setup(robot)
    cam_T_base = inverse_pose(setup.base_T_cam)
    lm = LineModel(robot)
    for legs in (np.arange(robot.n_legs), np.arange(1, robot.n_legs)):
        model = CameraLegModel(robot, cam_T_base, legs)
        for T in robot.sample_poses(np.random.default_rng(3), 3, spread=0.5):
            u, h, Mu, Mh = lm.jacobians(T)
            want = (*transform_lines(cam_T_base, u[legs], h[legs]),)
            want += transform_line_jacobians(cam_T_base, Mu[legs], Mh[legs])
            got = model.jacobians(T)
            for a, b in zip(got, want):
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-13 * np.max(np.abs(b)))
            e_want, L_want = edge_jacobians(*want[:2], robot.leg_radius_m, *want[2:])
            e_got, L_got = edge_model(*got[:2], robot.leg_radius_m, *got[2:])
            np.testing.assert_allclose(e_got, e_want, rtol=0, atol=1e-14)
            np.testing.assert_allclose(L_got, L_want, rtol=0, atol=1e-13 * np.max(np.abs(L_want)))


def test_small_solvers_match_numpy_including_rank_deficient() -> None:
    rng = np.random.default_rng(0)
    for trial in range(20):
        N: np.ndarray = rng.normal(size=(12 + trial, 6)) * np.logspace(0, -(trial % 3), 6)
        e: np.ndarray = np.asarray(rng.normal(size=N.shape[0]))
        want = np.linalg.pinv(N) @ e
        tau, cond = lsq_twist(N, e)
        np.testing.assert_allclose(tau, want, rtol=1e-9, atol=1e-12 * np.max(np.abs(want)))
        np.testing.assert_allclose(gn_step(N, e), want, rtol=1e-9, atol=1e-12 * np.max(np.abs(want)))
        assert cond == pytest.approx(np.linalg.cond(N), rel=1e-8)
        assert matrix_cond(N) == pytest.approx(np.linalg.cond(N), rel=1e-12)
        S = N[:6]
        x, c = square_solve(S, e[:6])
        np.testing.assert_allclose(x, np.linalg.solve(S, e[:6]), rtol=1e-9)
        assert c == pytest.approx(np.linalg.cond(S), rel=1e-12)
    # ill-conditioned (cond 1e5): as the original normal-equation solve (eigh of NᵀN) does
    for _ in range(5):
        N = rng.normal(size=(18, 6)) * np.logspace(0, -5, 6)
        e = rng.normal(size=18)
        w, V = np.linalg.eigh(N.T @ N)
        want = V @ ((V.T @ (N.T @ e)) / w)
        np.testing.assert_allclose(lsq_twist(N, e)[0], want, rtol=1e-12)
        np.testing.assert_allclose(gn_step(N, e), want, rtol=1e-6)
    # a repeated column: the pseudo-inverse drops the lost direction, and so do ours
    N = rng.normal(size=(18, 6))
    N[:, 5] = N[:, 4]
    e = rng.normal(size=18)
    want = np.linalg.pinv(N) @ e
    np.testing.assert_allclose(lsq_twist(N, e)[0], want, atol=1e-10)
    np.testing.assert_allclose(gn_step(N, e), want, atol=1e-10)
    assert square_solve(np.ones((3, 3)), np.ones(3))[1] == math.inf
    np.testing.assert_array_equal(square_solve(np.ones((3, 3)), np.ones(3))[0], 0.0)


def test_move_is_the_se3_exponential() -> None:
    rng = np.random.default_rng(1)
    for scale in (0.0, 1e-9, 1e-3, 0.5, 2.5):
        T = pose_from_rotvec(rng.normal(size=3), rng.normal(size=3))
        x = rng.normal(size=6) * scale
        np.testing.assert_allclose(move(T, x, range(6)), T @ se3_exp(x), atol=1e-14)
        np.testing.assert_allclose(
            move(T, x[[0, 1, 5]], (0, 1, 5)), T @ se3_exp(x * [1, 1, 0, 0, 0, 1]), atol=1e-14
        )


def test_measurement_finite_finds_nan_and_inf_and_survives_overflowing_sums() -> None:
    ok = np.ones((6, 2, 3))
    assert measurement_finite(None, ok, None)
    with np.errstate(over="ignore"):
        assert measurement_finite(np.full((4, 4), 1e308))  # the sum overflows; every entry is finite
    for bad in (np.nan, np.inf, -np.inf):
        a = ok.copy()
        a[3, 1, 2] = bad
        assert not measurement_finite(ok, a)


def test_leg_law_classes_keep_their_features() -> None:
    """The fast path lives under the same classes and options as before (no hidden second law)."""
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    assert isinstance(make_law("leg-edge", robot, setup, robot.home_T), LegEdgeLaw)
    law = make_law("leg-direction", robot, setup, robot.home_T, pose_from="directions")
    assert isinstance(law, LegDirectionLaw) and law.pose_from == "directions"
