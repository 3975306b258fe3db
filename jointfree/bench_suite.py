"""Pipeline benchmarks registered into :mod:`jointfree.bench` (issue 11).

Every benchmark calls the production code paths — the simulated camera and renderer, the moving-edge
tracker through the loop's own ``RenderedLegVision``, ``pattern_pose`` through the loop's own pattern
measure, the laws built by ``make_law``, ``CanopenBank.set_velocities`` on a python-can virtual bus with
the simulated CiA 402 drives of ``HilWorld``, ``run_sim``, the calibration solver and ``diagnose``.
Only the *peers* are written here: the full-frame line detector matched to the legs and the
straightforward law step, each checked against the production result in the same run.

What is timed and what is not:

* per-frame pipelines: frames are rendered beforehand (the camera's work, not the controller's) along a
  converging path, then replayed forwards and backwards so that consecutive frames are always
  neighbours, as in a servo; the drives' side of the bus is pumped between cycles, untimed, with the
  simulator's background pump parked on its lock (its polling would otherwise be timed as ours);
* the simulator: simulated seconds / wall seconds of the fast closed loop without a bus
  (``sim_realtime_factor_*``) and of whole hardware-in-the-loop ``run_sim`` runs
  (``hil_realtime_factor_*``), see :func:`bench_sim_realtime`;
* calibration: the solve of a recorded 64-configuration campaign (the recording is simulated first);
* diagnosis: reading the CSV of a 60 s, 200 Hz session and ``diagnose`` (the session is generated
  once and cached in the temporary directory, keyed by its parameters and the generator's source).

Keys follow ``<what>_median_s`` / ``_p99_s`` (wall) and ``_cpu_median_s`` (process CPU time, which on a
shared machine is the better estimate of the cost). ``law_median_s`` is a dict robot → law → median
wall time, s; ``law_median_s_max`` is its largest entry and ``law_median_s_worst`` names it.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import tempfile
import time
import uuid
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jointfree.bench import benchmark, time_call, time_stages

HEXAPOD = "gough_stewart"
ROBOTS = ("gough_stewart", "par4", "five_bar", "prrrp", "cable_planar")
FPS = 30.0


# -------------------------------------------------------------------------------------------------
# Shared helpers
# -------------------------------------------------------------------------------------------------
def _converging_path(robot: Any, n: int, *, a0: float = 0.3, lam: float = 1.0) -> list[np.ndarray]:
    """``n`` poses of a servo converging at rate ``lam`` (1/s, at ``FPS``) from ``a0`` of the way between
    the default target and start (``jointfree sim``'s defaults) towards the target."""
    from jointfree.control.runner import default_start_target

    start, target = default_start_target(robot)
    out = []
    a = a0
    for _ in range(n):
        out.append(robot.pose(target + a * (start - target)))
        a *= 1.0 - lam / FPS
    return out


def _ping_pong(n: int) -> Iterator[int]:
    """0, 1, …, n−1, n−2, …, 1, 0, 1, … : consecutive indices are always neighbours."""
    if n == 1:
        while True:
            yield 0
    while True:
        yield from range(n - 1)
        yield from range(n - 1, 0, -1)


def _sim_frames(
    robot: Any, setup: Any, poses: Sequence[np.ndarray], *, mode: str, seed: int = 1
) -> list[Any]:
    """Frames of the simulated camera (``mode`` rendered/geometric/both) at ``poses``, one per 1/FPS."""
    from jointfree.sim_backends.camera_geometric import GeometricNoise
    from jointfree.sim_backends.sim_camera import frames_at_poses

    return frames_at_poses(robot, setup, poses, fps=FPS, mode=mode, seed=seed, noise=GeometricNoise())


@contextlib.contextmanager
def _enabled_bank(robot: Any) -> Iterator[tuple[Any, Any, Any]]:
    """A ``CanopenBank`` (the production master) on a virtual bus with the simulated drives of a
    ``HilWorld``, configured and enabled. Yields (bank, drain, receive): ``drain()`` lets the drives
    handle the frames sent so far (untimed: the drives' work; the simulator's background pump is parked
    on its lock meanwhile); ``receive()`` returns once the bank's notifier thread has handled what they
    answered (the statusword TPDOs — the controller's work, timed as the pipeline's first stage: left
    to run on its own it would land unseen inside whichever stage came next)."""
    from jointfree.clock import VirtualClock
    from jointfree.control.runner import NotifierBarrier
    from jointfree.drivers.canopen_bank import CanopenBank
    from jointfree.sim_backends.hil import HilWorld
    from jointfree.sim_backends.virtual_bus import SendOnlyVirtualBus, VirtualChannelBus

    channel = f"jointfree-bench-{uuid.uuid4().hex[:12]}"
    clock = VirtualClock()
    world = HilWorld(robot, channel=channel, clock=clock, q0=robot.ikm(robot.home_T))
    # The master's side of the virtual channel as the simulated runs open it (control/runner.py): the
    # same frames as python-can's VirtualBus, copied without ``copy.deepcopy``.
    bus = VirtualChannelBus(channel=channel, receive_own_messages=False)
    # The marker frames are only sent: a send-only bus, so that no copy of every frame queues up for it.
    marker_bus = SendOnlyVirtualBus(channel=channel)
    bank = None
    try:
        bank = CanopenBank(world.axes, clock, bus=bus)
        bank.configure()
        bank.enable()
        barrier = NotifierBarrier(bank.network, marker_bus)
        # The plant is never stepped: no motion, no stop, no fault; the drives only consume the frames.
        with world.simbus.lock:
            yield bank, world.simbus.pump, barrier.wait
    finally:
        if bank is not None:
            bank.close()
        world.close()
        bus.shutdown()
        marker_bus.shutdown()


def _n(quick: bool, quick_n: int, full_n: int) -> int:
    return quick_n if quick else full_n


# -------------------------------------------------------------------------------------------------
# The hexapod leg-edge pipeline per frame
# -------------------------------------------------------------------------------------------------
@benchmark("leg_edge_pipeline")
def bench_leg_edge_pipeline(quick: bool) -> dict[str, Any]:
    """Hexapod, 1024×768 rendered frames: the loop's RenderedLegVision (moving-edge tracking of the 12
    limb edges, LSD re-acquisition of lost ones) → leg-edge law with D_inv → 6 RPDOs + SYNC."""
    from jointfree.control.laws import make_law
    from jointfree.control.runner import RenderedLegVision
    from jointfree.robots import load_robot
    from jointfree.vision.camera_setup import load_camera_setup

    robot = load_robot(HEXAPOD)
    setup = load_camera_setup(robot)
    poses = _converging_path(robot, _n(quick, 12, 40))
    frames = _sim_frames(robot, setup, poses, mode="rendered")
    law = make_law("leg-edge", robot, setup, robot.home_T, gain=2.0, initial_guess_T=poses[0])
    vision = RenderedLegVision(robot, setup, [law], poses[0])
    order = _ping_pong(len(frames))
    valid: list[float] = []
    reacquired: list[bool] = []
    stops: list[str] = []
    zero = np.zeros(robot.n_legs)

    with _enabled_bank(robot) as (bank, drain, receive):

        def next_frame() -> Any:
            drain()
            return frames[next(order)]

        def handle_replies(frame: Any) -> Any:
            receive()
            return frame

        def track(frame: Any) -> Any:
            # The loop's vision runs the full-frame LSD re-acquisition whenever an edge was lost.
            lsd_runs_before = vision.tracker.lsd_runs
            m = vision(frame)
            reacquired.append(vision.tracker.lsd_runs > lsd_runs_before)
            valid.append(float(np.count_nonzero(m.edge_valid)))
            return m

        def control(m: Any) -> Any:
            out = law.compute(m)
            if out.stop_reason:
                stops.append(out.stop_reason)
            return out

        def send(out: Any) -> None:
            bank.set_velocities(zero if out.stop_reason else out.qdot)

        raw: dict[str, np.ndarray] = {}
        warmup = 3
        t = time_stages(
            [("receive", handle_replies), ("track", track), ("law", control), ("send", send)],
            n=_n(quick, 40, 400),
            warmup=warmup,
            setup=next_frame,
            samples=raw,
        )
    res: dict[str, Any] = {}
    res.update(t["total"].as_dict("leg_edge_pipeline"))
    res.update(t["track"].as_dict("leg_edge_tracking"))
    res.update(t["law"].as_dict("leg_edge_law_in_pipeline"))
    res.update(t["send"].as_dict("bank_send"))
    res.update(t["receive"].as_dict("bank_receive"))
    res["leg_edge_pipeline_image"] = f"{setup.model.width}x{setup.model.height}"
    res["leg_edge_pipeline_edges_valid_mean"] = float(np.mean(valid)) if valid else 0.0
    again = np.asarray(reacquired[warmup:], dtype=bool)
    res["leg_edge_pipeline_reacquire_fraction"] = float(np.mean(again)) if again.size else 0.0
    # The frames on which every edge was tracked (no full-frame re-acquisition): the tracker's own cost.
    tracked = ~again
    for what in ("wall", "cpu"):
        total = raw[what].sum(axis=1)[tracked]
        name = "leg_edge_pipeline_all_tracked_" + ("median_s" if what == "wall" else "cpu_median_s")
        res[name] = float(np.median(total)) if total.size else math.nan
    res["leg_edge_pipeline_law_stops"] = len(stops)
    res["leg_edge_pipeline_max_rate_hz"] = 1.0 / res["leg_edge_pipeline_median_s"]
    return res


# -------------------------------------------------------------------------------------------------
# The hexapod pose-servoing pipeline per frame
# -------------------------------------------------------------------------------------------------
@benchmark("pose_pipeline")
def bench_pose_pipeline(quick: bool) -> dict[str, Any]:
    """Hexapod, rendered frames: the loop's pattern measure (chessboard detection + solvePnP) → pose
    law (paper 000) with D_inv → 6 RPDOs + SYNC."""
    from jointfree.control.laws import make_law
    from jointfree.control.runner import _rendered_pattern_measure
    from jointfree.robots import load_robot
    from jointfree.vision.camera_setup import load_camera_setup

    robot = load_robot(HEXAPOD)
    setup = load_camera_setup(robot)
    poses = _converging_path(robot, _n(quick, 8, 30))
    frames = _sim_frames(robot, setup, poses, mode="rendered")
    measure = _rendered_pattern_measure(setup)
    law = make_law("pose", robot, setup, robot.home_T, gain=3.0)
    order = _ping_pong(len(frames))
    found: list[bool] = []
    zero = np.zeros(robot.n_legs)

    with _enabled_bank(robot) as (bank, drain, receive):

        def next_frame() -> Any:
            drain()
            return frames[next(order)]

        def handle_replies(frame: Any) -> Any:
            receive()
            return frame

        def detect(frame: Any) -> Any:
            m = measure(frame)
            found.append(m.cam_T_pattern is not None)
            return m

        def send(out: Any) -> None:
            bank.set_velocities(zero if out.stop_reason else out.qdot)

        t = time_stages(
            [("receive", handle_replies), ("detect", detect), ("law", law.compute), ("send", send)],
            n=_n(quick, 15, 150),
            warmup=2,
            setup=next_frame,
        )
    res: dict[str, Any] = {}
    res.update(t["total"].as_dict("pose_pipeline"))
    res.update(t["detect"].as_dict("pattern_detect_pnp"))
    res.update(t["law"].as_dict("pose_law_in_pipeline"))
    res["pose_pipeline_pattern"] = str(setup.pattern.kind)
    res["pose_pipeline_pattern_found_fraction"] = float(np.mean(found)) if found else 0.0
    return res


# -------------------------------------------------------------------------------------------------
# Each law alone, each robot
# -------------------------------------------------------------------------------------------------
def _time_law(law: Any, meas: Sequence[Any], n: int) -> Any:
    """``law.compute`` over ``meas`` in ping-pong order (the warm-started estimate sees a servo's motion)."""
    order = _ping_pong(len(meas))
    box: list[Any] = [meas[0]]

    def pick() -> None:
        box[0] = meas[next(order)]

    return time_call(lambda: law.compute(box[0]), n=n, warmup=5, setup=pick)


@benchmark("laws")
def bench_laws(quick: bool) -> dict[str, Any]:
    """``law.compute`` per law and robot on geometric-camera measurements along a converging path."""
    from jointfree.control.laws import LAWS, make_law
    from jointfree.errors import JointfreeError
    from jointfree.robots import load_robot
    from jointfree.vision.camera_setup import load_camera_setup

    med: dict[str, dict[str, float]] = {}
    p99: dict[str, dict[str, float]] = {}
    cpu: dict[str, dict[str, float]] = {}
    refused: dict[str, str] = {}
    for name in ROBOTS:
        robot = load_robot(name)
        setup = load_camera_setup(robot)
        poses = _converging_path(robot, 30)
        meas = [f.measurement for f in _sim_frames(robot, setup, poses, mode="geometric")]
        for law_name in LAWS:
            opts: dict[str, Any] = {"gain": 3.0 if law_name == "pose" else 2.0}
            if law_name != "pose":
                opts["initial_guess_T"] = poses[0]
            try:
                law = make_law(law_name, robot, setup, robot.home_T, **opts)
            except JointfreeError as exc:  # a law that cannot control this robot (paper 003 §1)
                refused[f"{name}/{law_name}"] = str(exc)
                continue
            t = _time_law(law, meas, _n(quick, 100, 1000))
            out = law.compute(meas[0])
            if out.stop_reason:
                refused[f"{name}/{law_name}"] = f"stopped: {out.stop_reason} {out.stop_message}"
            med.setdefault(name, {})[law_name] = t.median_s
            p99.setdefault(name, {})[law_name] = t.p99_s
            cpu.setdefault(name, {})[law_name] = t.cpu_median_s
    worst = max(((v, f"{r}/{k}") for r, d in med.items() for k, v in d.items()), default=(math.nan, ""))
    return {
        "law_median_s": med,
        "law_p99_s": p99,
        "law_cpu_median_s": cpu,
        "law_median_s_max": worst[0],
        "law_median_s_worst": worst[1],
        "law_not_measured": refused,
    }


# -------------------------------------------------------------------------------------------------
# Our law step vs the straightforward way
# -------------------------------------------------------------------------------------------------
def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


class StraightforwardLegEdgeLaw:
    """The hexapod leg-edge law step (paper 001 eqs 27–38) written the straightforward way: per-leg and
    per-edge Python loops with ``np.cross``/``np.outer``, ``numpy.linalg.pinv`` of the stacked matrices
    (the pose-estimate step and N⁺), ``np.linalg.cond`` for the monitor's condition numbers, scipy's
    ``se3_exp``. Same maths, same warm-started pose estimate and stopping rule as
    :class:`jointfree.control.laws.LegEdgeLaw` with a constant gain and no limits — the benchmark checks
    that both give the same q̇."""

    def __init__(self, law: Any) -> None:
        robot = law.robot
        self.robot = robot
        self.lam = float(law.gain(1.0))
        self.A = robot.base_joints_m
        self.B = robot.platform_joints_m
        self.R_cb = law.camera.cam_T_base[:3, :3]
        self.t_cb = law.camera.cam_T_base[:3, 3]
        self.radius = float(robot.leg_radius_m)
        self.T_est: np.ndarray | None = None
        self.T_guess = np.array(law._initial_guess, dtype=float)
        self.s_d, _ = self.features(robot.home_T if law.base_T_target is None else law.base_T_target)

    def features(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Edge normals (6, 2, 3) and their interaction matrices (6, 2, 3, 6) at T, camera frame."""
        R, t = T[:3, :3], T[:3, 3]
        s = np.zeros((6, 2, 3))
        J = np.zeros((6, 2, 3, 6))
        for i in range(6):
            d = R @ self.B[i] + t - self.A[i]
            q = np.linalg.norm(d)
            u = d / q
            G = R @ np.hstack([np.eye(3), -_skew(self.B[i])])
            Mu = (np.eye(3) - np.outer(u, u)) @ G / q
            h = np.cross(self.A[i], u)
            Mh = _skew(self.A[i]) @ Mu
            u_c = self.R_cb @ u
            h_c = self.R_cb @ h + np.cross(self.t_cb, u_c)
            Mu_c = self.R_cb @ Mu
            Mh_c = self.R_cb @ Mh + _skew(self.t_cb) @ Mu_c
            rho = np.linalg.norm(h_c)
            hh = h_c / rho
            sn = self.radius / rho
            cs = math.sqrt(1.0 - sn * sn)
            w = np.cross(u_c, hh)
            P = np.eye(3) - np.outer(hh, hh)
            dn_du = sn * _skew(hh)
            sym = sn * sn / (cs * rho) * np.outer(hh, hh) + cs / rho * P
            common = sn / rho * (np.outer(w, hh) - _skew(u_c) @ P)
            for j, sign in enumerate((-1.0, 1.0)):
                s[i, j] = sign * cs * hh - sn * w
                J[i, j] = dn_du @ Mu_c + (common + sign * sym) @ Mh_c
        return s, J

    def compute(self, edges: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """q̇ (6,) for measured edge normals (6, 2, 3) with validity (6, 2)."""
        from jointfree.control.kinematics.base import se3_exp

        rows = [(i, j) for i in range(6) for j in range(2) if valid[i, j]]
        cold = self.T_est is None
        T = self.T_guess if self.T_est is None else self.T_est
        # Cold: until converged (≤ 50 steps); warm: ≥ 1 step, more (≤ 10) while one exceeds 1e-4.
        for _ in range(50 if cold else 10):
            s, J = self.features(T)
            r = np.concatenate([edges[i, j] - s[i, j] for i, j in rows])
            Js = np.vstack([J[i, j] for i, j in rows])
            step = np.linalg.pinv(Js) @ r
            norm = np.linalg.norm(step)
            if norm < 1e-10 or (not cold and norm < 1e-4):
                if norm >= 1e-10:
                    T = T @ se3_exp(step)
                break
            if norm > 0.1:
                step = step * 0.1 / norm
            T = T @ se3_exp(step)
        self.T_est = T
        e = np.concatenate([np.cross(edges[i, j], self.s_d[i, j]) for i, j in rows])
        N = np.vstack([-_skew(self.s_d[i, j]) @ J[i, j] for i, j in rows])
        tau = np.linalg.pinv(N) @ e
        D = np.zeros((6, 6))
        for i in range(6):
            d = T[:3, :3] @ self.B[i] + T[:3, 3] - self.A[i]
            u_m = T[:3, :3].T @ (d / np.linalg.norm(d))
            D[i, :3] = u_m
            D[i, 3:] = np.cross(self.B[i], u_m)
        np.linalg.cond(N)  # the monitor's condition numbers, as the law computes them
        np.linalg.cond(D)
        return D @ (-self.lam * tau)


@benchmark("law_vs_straightforward")
def bench_law_vs_straightforward(quick: bool) -> dict[str, Any]:
    """Hexapod leg-edge law: ``LegEdgeLaw.compute`` vs :class:`StraightforwardLegEdgeLaw`, same frames."""
    from jointfree.control.laws import make_law
    from jointfree.robots import load_robot
    from jointfree.vision.camera_setup import load_camera_setup

    robot = load_robot(HEXAPOD)
    setup = load_camera_setup(robot)
    poses = _converging_path(robot, 30)
    meas = [f.measurement for f in _sim_frames(robot, setup, poses, mode="geometric")]
    law = make_law("leg-edge", robot, setup, robot.home_T, gain=2.0, initial_guess_T=poses[0])
    naive = StraightforwardLegEdgeLaw(law)
    # Same results first: both run over the same sequence from the same cold start.
    diff = 0.0
    for m in meas:
        ours = law.compute(m).qdot
        theirs = naive.compute(m.edges, m.edge_valid)
        diff = max(diff, float(np.max(np.abs(ours - theirs))))
    n = _n(quick, 200, 2000)
    order = _ping_pong(len(meas))
    box: list[Any] = []

    def pick() -> None:
        box.insert(0, meas[next(order)])
        del box[1:]

    ours_t = time_call(lambda: law.compute(box[0]), n=n, setup=pick)
    naive_t = time_call(lambda: naive.compute(box[0].edges, box[0].edge_valid), n=n, setup=pick)
    return {
        "law_step_ours_median_s": ours_t.median_s,
        "law_step_ours_cpu_median_s": ours_t.cpu_median_s,
        "law_step_straightforward_median_s": naive_t.median_s,
        "law_step_straightforward_cpu_median_s": naive_t.cpu_median_s,
        "law_vs_straightforward_speedup": naive_t.median_s / ours_t.median_s,
        "law_vs_straightforward_speedup_cpu": naive_t.cpu_median_s / ours_t.cpu_median_s,
        "law_vs_straightforward_max_qdot_diff": diff,
    }


# -------------------------------------------------------------------------------------------------
# Our tracker vs a full-frame detector matched to the legs
# -------------------------------------------------------------------------------------------------
def _line_error_px(n_meas: np.ndarray, ends_xy: np.ndarray, pixel_scale: float) -> float:
    """Largest distance (px) of the two true edge end points (2, 2) (normalized) from a measured line."""
    den = float(np.hypot(n_meas[0], n_meas[1]))
    d = np.abs(ends_xy @ n_meas[:2] + n_meas[2]) / den
    return float(np.max(d) * pixel_scale)


def match_segments(
    camera: Any,
    segments_px: np.ndarray,
    predicted: np.ndarray,
    extents_xy: np.ndarray,
    *,
    window_px: float,
    max_angle_rad: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """Full-frame segments (k, 2, 2) px → one line per predicted edge: the segments within ``window_px``
    and ``max_angle_rad`` of the prediction (m, 3) whose middle falls on the edge's extent (m, 2, 2)
    vote, length-weighted, for a total-least-squares line through their end points (normalized
    coordinates). Returns normals (m, 3) (oriented like the prediction; NaN when nothing matched) and
    valid (m,)."""
    m = predicted.shape[0]
    out = np.full((m, 3), np.nan)
    ok = np.zeros(m, dtype=bool)
    if len(segments_px) == 0:
        return out, ok
    xy = camera.normalize(segments_px.reshape(-1, 2)).reshape(-1, 2, 2)
    length = np.linalg.norm(segments_px[:, 1] - segments_px[:, 0], axis=1)
    seg_dir = xy[:, 1] - xy[:, 0]
    seg_dir /= np.linalg.norm(seg_dir, axis=1, keepdims=True)
    mid = xy.mean(axis=1)
    scale = camera.pixel_scale
    for i in range(m):
        line = predicted[i] / np.hypot(predicted[i, 0], predicted[i, 1])
        dist = np.abs(xy @ line[:2] + line[2]) * scale  # (k, 2) px
        ang = np.arcsin(np.clip(np.abs(seg_dir @ line[:2]), 0.0, 1.0))
        tdir = extents_xy[i, 1] - extents_xy[i, 0]
        tdir /= np.linalg.norm(tdir)
        t0, t1 = sorted((float(extents_xy[i, 0] @ tdir), float(extents_xy[i, 1] @ tdir)))
        tm = mid @ tdir
        near = (dist.max(axis=1) <= window_px) & (ang <= max_angle_rad) & (tm >= t0) & (tm <= t1)
        if not near.any():
            continue
        pts = xy[near].reshape(-1, 2)
        wts = np.repeat(length[near], 2)
        c = np.average(pts, axis=0, weights=wts)
        cov = ((pts - c) * wts[:, None]).T @ (pts - c)
        normal2 = np.linalg.eigh(cov)[1][:, 0]  # the direction of least spread
        n = np.array([normal2[0], normal2[1], -normal2 @ c])
        n /= np.linalg.norm(n)
        out[i] = n if n @ predicted[i] >= 0 else -n
        ok[i] = True
    return out, ok


@benchmark("tracker_vs_fullframe")
def bench_tracker_vs_fullframe(quick: bool) -> dict[str, Any]:
    """The moving-edge tracker (``EdgeTracker.track``, 12 edges) vs OpenCV's LSD and HoughLinesP over
    the full frame then matched to the legs, same rendered frames, same predictions (the previous
    frame's true edges; for the tracker also the sites the model predicts visible there, as the loop
    passes them), accuracy against the true edges of the frame."""
    import cv2

    from jointfree.control.runner import RenderedLegVision
    from jointfree.robots import load_robot
    from jointfree.vision.camera_setup import load_camera_setup
    from jointfree.vision.edge_tracker import EdgeTracker

    robot = load_robot(HEXAPOD)
    setup = load_camera_setup(robot)
    cam = setup.model
    poses = _converging_path(robot, _n(quick, 8, 25))
    frames = _sim_frames(robot, setup, poses, mode="both")
    geometry = RenderedLegVision(robot, setup, [], poses[0])  # its model edges: truth at the true pose
    truth = []
    masks = []  # the sites the model predicts visible (nearer legs, the plate), as the loop gives them
    for T, f in zip(poses, frames):
        normals, ext, seg_cam = geometry._model_edges(T)
        truth.append(
            (f.measurement.edges.reshape(-1, 3), f.measurement.edge_valid.reshape(-1), ext.reshape(-1, 2, 2))
        )
        masks.append(geometry._visible_sites(T, seg_cam, normals.reshape(-1, 3), ext.reshape(-1, 2, 2)))
    tracker = EdgeTracker(cam)
    search = float(tracker.params.search_px)
    lsd = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD)

    def detect_lsd(img: np.ndarray) -> np.ndarray:
        lines = lsd.detect(img)[0]
        return np.zeros((0, 2, 2)) if lines is None else lines.reshape(-1, 2, 2).astype(float)

    def detect_hough(img: np.ndarray) -> np.ndarray:
        edges = cv2.Canny(img, 30, 90)
        lines = cv2.HoughLinesP(edges, 1, np.pi / 720, threshold=40, minLineLength=25, maxLineGap=4)
        return np.zeros((0, 2, 2)) if lines is None else lines.reshape(-1, 2, 2).astype(float)

    methods: dict[str, Any] = {
        "tracker": lambda img, pred, ext, mask: _tracker_lines(tracker, img, pred, ext, mask),
        "lsd": lambda img, pred, ext, mask: match_segments(cam, detect_lsd(img), pred, ext, window_px=search),
        "hough": lambda img, pred, ext, mask: match_segments(
            cam, detect_hough(img), pred, ext, window_px=search
        ),
    }
    res: dict[str, Any] = {}
    reps = _n(quick, 1, 3)
    for name, fn in methods.items():
        errors: list[float] = []
        found = 0
        total = 0
        wall: list[float] = []
        cpu: list[float] = []
        for _ in range(reps):
            for k in range(1, len(frames)):
                pred, pred_ok, ext_prev = truth[k - 1]
                _, ok_true, ext_true = truth[k]
                use = pred_ok & ok_true
                c0, t0 = time.process_time(), time.perf_counter()
                normals, ok = fn(frames[k].image, pred, ext_prev, masks[k - 1])
                wall.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
                total += int(use.sum())
                for i in np.flatnonzero(use & ok):
                    found += 1
                    errors.append(_line_error_px(normals[i], ext_true[i], cam.pixel_scale))
        res[f"{name}_edge_median_s"] = float(np.median(wall))
        res[f"{name}_edge_cpu_median_s"] = float(np.median(cpu))
        res[f"{name}_edge_error_px_median"] = float(np.median(errors)) if errors else math.nan
        res[f"{name}_edge_error_px_p95"] = float(np.percentile(errors, 95)) if errors else math.nan
        res[f"{name}_edges_found_fraction"] = found / total if total else 0.0
    res["tracker_vs_fullframe_speedup"] = res["lsd_edge_median_s"] / res["tracker_edge_median_s"]
    res["tracker_vs_fullframe_speedup_cpu"] = res["lsd_edge_cpu_median_s"] / res["tracker_edge_cpu_median_s"]
    res["tracker_vs_hough_speedup"] = res["hough_edge_median_s"] / res["tracker_edge_median_s"]
    res["tracker_vs_fullframe_edges"] = int(frames[0].measurement.edges.shape[0] * 2)
    return res


def _tracker_lines(
    tracker: Any, img: np.ndarray, pred: np.ndarray, ext: np.ndarray, site_mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    r = tracker.track(img, pred, ext, site_mask=site_mask)
    return np.asarray(r.normals), np.asarray(r.valid)


# -------------------------------------------------------------------------------------------------
# The simulator
# -------------------------------------------------------------------------------------------------
SIM_WHAT = (
    "the simulator's closed loop without a bus (control/laws/kinematic_sim.run_closed_loop): plant "
    "(true joints integrated through the actuator effects - the default friction deadband - at 1 kHz, "
    "hard stops, FK of the true geometry once per frame) + camera + vision + law, at the camera's rate; "
    "geometric: GeometricFeatureCamera (the leg lines and pattern pose of the true pose, no image); "
    "rendered: the simulator's SimCamera rendering a grey image with the renderer, then the servo "
    "loop's own vision (pattern pose for pose servoing, the moving-edge tracker for leg-edge). Timed: "
    "the run_closed_loop call (plant, camera, renderer and law are built before)"
)
HIL_WHAT = (
    "the whole hardware-in-the-loop run (control/runner.run_sim): the same kind of plant at 1 kHz "
    "inside HilWorld, one simulated CiA 402 drive per leg (canopen LocalNode, SDO/NMT/heartbeat/EMCY, "
    "PDOs on SYNC) on a python-can virtual bus, the production CanopenBank with its notifier thread, "
    "the SimCamera (geometric features or rendered image) + the loop's vision, the law, the "
    "supervisor, the per-cycle record; steady: from the 2nd cycle to the last (no world building, EDS "
    "parsing or drive enabling)"
)


#: quick → camera → (simulated seconds per run, runs) of the simulator's closed loop
SIM_PLAN = {
    True: {"geometric": (3.0, 5), "rendered": (1.0, 1)},
    False: {"geometric": (3.0, 15), "rendered": (3.0, 3)},
}
#: quick → camera → simulated seconds of the one hardware-in-the-loop run per law
HIL_PLAN = {True: {"geometric": 2.0, "rendered": 0.5}, False: {"geometric": 5.0, "rendered": 2.0}}


def _fast_loop_parts(law_name: str, camera: str) -> tuple[Any, Any, Any, float]:
    """(law, plant, camera, fps) of one simulator closed loop (see ``SIM_WHAT``), the hexapod from
    ``jointfree sim``'s default start towards its default target, the runner's default effects."""
    from jointfree.control.laws.kinematic_sim import (
        GeometricFeatureCamera,
        KinematicPlant,
        SimulatedCameraFeatures,
    )
    from jointfree.control.runner import SimConfig, build_law, pose_estimator, prepare_sim, rendered_vision

    cfg = SimConfig(robot=HEXAPOD, law=law_name, camera=camera)
    prep = prepare_sim(cfg)
    robot, setup = prep.robot, prep.setup
    fps = 1.0 / prep.period
    geometric = GeometricFeatureCamera(robot, setup)
    # The leg laws' initial pose guess: the pattern pose of the first frame, as run_sim takes it.
    initial_T = pose_estimator(robot, setup)(geometric.measure(prep.start_T, 0.0))
    law = build_law(cfg, robot, setup, prep.target_T, initial_T)
    plant = KinematicPlant(robot, prep.start_T, effects=prep.effects, dt_s=1e-3)
    if camera == "geometric":
        return law, plant, geometric, fps
    vision = rendered_vision(law_name, robot, setup, [law], initial_T)
    cam = SimulatedCameraFeatures(robot, setup, vision, mode="rendered", fps=fps, start_T=prep.start_T)
    return law, plant, cam, fps


def _sim_loop_factor(law_name: str, camera: str, duration_s: float, repeats: int) -> tuple[float, float, str]:
    """Median (wall, CPU) real-time factor of ``repeats`` fast closed-loop runs, and a note on the last."""
    from jointfree.control.laws.kinematic_sim import run_closed_loop

    wall: list[float] = []
    cpu: list[float] = []
    note = ""
    for _ in range(repeats):
        law, plant, cam, fps = _fast_loop_parts(law_name, camera)
        c0, t0 = time.process_time(), time.perf_counter()
        trace = run_closed_loop(law, plant, cam, duration_s=duration_s, rate_hz=fps)
        w, c = time.perf_counter() - t0, time.process_time() - c0
        simulated = float(trace.t_s[-1]) + 1.0 / fps  # the last frame's command is held one period
        wall.append(simulated / w)
        cpu.append(simulated / c if c > 0 else math.nan)
        note = f"{len(trace.t_s)} frames at {fps:g} fps, stop: {trace.stop_reason or 'duration'}"
    return float(np.median(wall)), float(np.median(cpu)), note


@benchmark("sim_realtime")
def bench_sim_realtime(quick: bool) -> dict[str, Any]:
    """The simulator's speed as a multiple of real time (issue 11), two things measured apart:

    * ``sim_realtime_factor_<camera>`` — the simulator proper closing the loop (``SIM_WHAT``): plant
      with its effects at 1 kHz + camera (+ vision) + law, no bus;
    * ``hil_realtime_factor_<camera>`` — the whole hardware-in-the-loop run (``HIL_WHAT``): the same
      plus the simulated CiA 402 drives on the virtual CAN bus and the production bank.

    ``<camera>`` is ``geometric`` (features, no image) or ``rendered`` (grey images and vision). Each
    factor is simulated time over wall time for pose servoing (the README's main job); ``…_cpu`` over
    process CPU time (all threads); ``…_by_law`` / ``…_cpu_by_law`` for pose and leg-edge; the HIL's
    ``…_whole_run`` includes building the world, parsing the EDS files and enabling the drives.
    ``realtime_factor_measures`` says in words what each of the two includes; ``sim_runs_*`` /
    ``hil_runs_*`` what ran (frames or cycles, stop reason).
    """
    from jointfree.control.runner import SimConfig, run_sim

    # What each factor includes, in the JSON beside the numbers (the table prints it under them).
    res: dict[str, Any] = {
        "realtime_factor_measures": {"sim_realtime_factor": SIM_WHAT, "hil_realtime_factor": HIL_WHAT}
    }
    for camera, (duration, repeats) in SIM_PLAN[quick].items():
        wall: dict[str, float] = {}
        cpu: dict[str, float] = {}
        notes: dict[str, str] = {}
        for law in ("pose", "leg-edge"):
            wall[law], cpu[law], notes[law] = _sim_loop_factor(law, camera, duration, repeats)
        res[f"sim_realtime_factor_{camera}"] = wall["pose"]
        res[f"sim_realtime_factor_{camera}_cpu"] = cpu["pose"]
        res[f"sim_realtime_factor_{camera}_by_law"] = wall
        res[f"sim_realtime_factor_{camera}_cpu_by_law"] = cpu
        res[f"sim_runs_{camera}"] = notes

    for camera, duration in HIL_PLAN[quick].items():
        steady: dict[str, float] = {}
        steady_cpu: dict[str, float] = {}
        whole: dict[str, float] = {}
        hil_notes: dict[str, str] = {}
        for law in ("pose", "leg-edge"):
            marks: list[tuple[float, float, float]] = []

            def on_cycle(rec: dict[str, Any], marks: list[tuple[float, float, float]] = marks) -> None:
                marks.append((time.perf_counter(), time.process_time(), float(rec["t"])))

            out = run_sim(
                SimConfig(robot=HEXAPOD, law=law, camera=camera, duration_s=duration, converge_hold_s=None),
                on_cycle=on_cycle,
            )
            s = out.summary
            whole[law] = float(s["realtime_factor"])
            if len(marks) >= 3:
                (w0, c0, t0), (w1, c1, t1) = marks[1], marks[-1]
                steady[law] = (t1 - t0) / (w1 - w0)
                steady_cpu[law] = (t1 - t0) / (c1 - c0)
            else:
                steady[law] = steady_cpu[law] = math.nan
            hil_notes[law] = (
                f"{s['cycles']} cycles, {s['simulated_s']:.2f} s simulated, stop: {s['stop_reason']}"
            )
        res[f"hil_realtime_factor_{camera}"] = steady["pose"]
        res[f"hil_realtime_factor_{camera}_cpu"] = steady_cpu["pose"]
        res[f"hil_realtime_factor_{camera}_whole_run"] = whole["pose"]
        res[f"hil_realtime_factor_{camera}_by_law"] = steady
        res[f"hil_realtime_factor_{camera}_cpu_by_law"] = steady_cpu
        res[f"hil_runs_{camera}"] = hil_notes
    return res


@benchmark("render")
def bench_render(quick: bool) -> dict[str, Any]:
    """The simulated camera's renderer alone, per frame (``sim_backends/render_bench.py``: hexapod and
    Par4 at 1024×768, default appearance; ``render_median_s_<robot>``, ``render_cpu_median_s_<robot>``,
    …): the rendered simulator's first cost, beside its vision."""
    from jointfree.sim_backends.render_bench import render_timing

    return dict(render_timing(quick))


# -------------------------------------------------------------------------------------------------
# Calibration and diagnosis
# -------------------------------------------------------------------------------------------------
@benchmark("calibration")
def bench_calibration(quick: bool) -> dict[str, Any]:
    """The hexapod's limit-configuration solve (paper 000 eqs 19–21): the 2⁶ = 64 limit configurations
    are driven on the real hexapod's truth (those that meet a singularity are skipped, as on the
    robot), recorded with the paper's pose noise, then solved; timed: the solve, per method."""
    from jointfree.control.calibration.procedure import make_truth, simulate_limit_recording
    from jointfree.control.calibration.run import LIMIT_METHODS, solve
    from jointfree.control.kinematics.distance_leg import DistanceLegRobot
    from jointfree.robots import load_robot

    robot = load_robot(HEXAPOD)
    assert isinstance(robot, DistanceLegRobot)  # self-calibration is for distance-leg robots
    truth = make_truth(robot, "real")
    t0 = time.perf_counter()
    rec = simulate_limit_recording(robot, truth, np.random.default_rng(0), frames=_n(quick, 20, 600))
    record_s = time.perf_counter() - t0
    per: dict[str, float] = {}
    n_conf = 0
    for method in LIMIT_METHODS:

        def run(m: str = method) -> Any:
            return solve(rec, robot, m)

        t = time_call(run, n=_n(quick, 3, 10), warmup=1)
        per[method] = t.median_s
        n_conf = solve(rec, robot, method).n_configurations
    return {
        "calibration_s": max(per.values()),
        "calibration_s_by_method": per,
        "calibration_configurations_tried": 2**robot.n_legs,
        "calibration_configurations_reached": n_conf,
        "calibration_recording_simulation_s": record_s,
    }


def _diagnosis_csv(duration_s: float, rate_hz: float, seed: int) -> Path:
    """A generated session CSV (hexapod, backlash 0.8 mm on actuator 4), cached in the temp directory
    under a key of its parameters and the generator's and effects' sources (generation takes longer
    than the diagnosis itself)."""
    from jointfree.control.diagnosis import generator
    from jointfree.robots import load_robot
    from jointfree.sim_backends import effects
    from jointfree.sim_backends.effects import EffectSpec

    key = hashlib.sha256()
    for mod in (generator, effects):
        key.update(Path(str(mod.__file__)).read_bytes())
    key.update(f"{duration_s}/{rate_hz}/{seed}".encode())
    folder = Path(tempfile.gettempdir()) / "jointfree-bench-cache"
    folder.mkdir(exist_ok=True)
    path = folder / f"diagnosis-{key.hexdigest()[:16]}.csv"
    if not path.exists():
        robot = load_robot(HEXAPOD)
        session = generator.generate_session(
            robot,
            [EffectSpec("backlash", 4, 0.0008)],
            np.random.default_rng(seed),
            duration_s=duration_s,
            cmd_rate_hz=rate_hz,
            cam_rate_hz=rate_hz,
        )
        tmp = path.with_suffix(f".{uuid.uuid4().hex[:8]}.tmp")
        generator.write_csv(session, tmp)
        tmp.replace(path)  # atomic: a concurrent run never reads half a file
    return path


@benchmark("diagnose")
def bench_diagnose(quick: bool) -> dict[str, Any]:
    """``jointfree diagnose`` on a 60 s session at 200 Hz (commands and camera): read the CSV, replay,
    select effects, held-out gain. Timed once (quick) or three times (median)."""
    from jointfree.control.diagnosis.csv_input import read_diagnosis_csv
    from jointfree.control.diagnosis.report import diagnose
    from jointfree.robots import load_robot

    robot = load_robot(HEXAPOD)
    t0 = time.perf_counter()
    path = _diagnosis_csv(60.0, 200.0, 0)
    prep_s = time.perf_counter() - t0
    found: list[Any] = []

    def run() -> None:
        dg = diagnose(read_diagnosis_csv(path), robot)
        found[:] = [(e.get("type"), e.get("actuator")) for e in getattr(dg, "effects", [])]

    t = time_call(run, n=_n(quick, 1, 3), warmup=0)
    return {
        "diagnose_s": t.median_s,
        "diagnose_cpu_s": t.cpu_median_s,
        "diagnose_session": "60 s, 200 Hz commands and camera, hexapod, backlash 0.8 mm on actuator 4",
        "diagnose_found": ", ".join(f"{a} {b}" for a, b in found) or "nothing",
        "diagnose_session_generation_s": prep_s,
    }
