"""The papers' results, re-measured in the fast kinematic closed loop (``control/laws/kinematic_sim.py``).

``python3 -m jointfree.control.reproductions`` prints one table per case, measured beside the paper's
figure, with a sentence on where and why they differ. Every number is measured by the run; the
only number taken from a paper and used as an input is the friction of case a (see there).

Cases (issue 7 item 5):
 a. hexapod pose servoing from paper 000 Table 1's distance (0.0942 m, 0.312 rad), pose noise
    0.5 mm / 1 mrad, actuator deadband: λ = 3, λ = 8, the paper's adaptive gain, and ours;
 b. hexapod leg-edge servoing from the same large displacement (paper 001 Fig. 15);
 c. Par4 leg-edge servoing: translation along three axes plus a rotation about z (paper 001 §7.3);
 d. five-bar, paper 003 Table 1: leg-direction (case 1) vs line-based (case 2), 1 px rounding, t_f = 3 s;
 e. five-bar crossing the hidden-robot singularity to (0.104, 0.036) m (paper 003 §5.2);
 f. PRRRP: leg-direction refused as uncontrollable, line-based converges.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from jointfree.control.kinematics.base import ParallelRobot, inverse_pose, pose_from_rotvec
from jointfree.control.laws import AdaptiveGain, Limits, make_law
from jointfree.control.laws.base import CameraExtrinsics
from jointfree.control.laws.conditioning import NO_MONITOR, ConditioningMonitor
from jointfree.control.laws.gains import Gain
from jointfree.control.laws.interaction import pose_error
from jointfree.control.laws.kinematic_sim import (
    GeometricFeatureCamera,
    KinematicPlant,
    Trace,
    pose_distance,
    run_closed_loop,
)
from jointfree.errors import ConfigError
from jointfree.robots import load_robot
from jointfree.sim_backends.effects import EffectSpec
from jointfree.vision.camera_model import CameraModel
from jointfree.vision.camera_setup import default_camera_setup

# -- case a/b: the hexapod -----------------------------------------------------------------------
# Paper 000 gives the distance between start and target (Table 1: 0.0942 m, 0.312 rad), not the
# poses. This pair has exactly that distance (to 0.3 mm / 1 mrad after rounding) and keeps every
# leg ≥ 34 mm inside the ±50 mm stroke of configs/robots/gough_stewart.toml along the screw path.
HEXAPOD_START = (-0.026, 0.039, 0.559, 0.104, 0.051, 0.104)
HEXAPOD_TARGET = (0.013, -0.046, 0.569, -0.104, -0.051, -0.104)
# Paper 000 §5.3 blames "high friction in the actuators"; modelled as a velocity deadband
# (Coulomb friction of a velocity drive). Its value is the one input taken from the paper: 7 mm/s
# makes λ = 3's final position error come out near the paper's 1.7 mm; the other rows are predictions.
HEXAPOD_DEADBAND_M_S = 0.007
HEXAPOD_POSE_NOISE = (0.0005, 0.001)
PAPER_000 = {"λ=3": (1.7, 8.0), "λ=8": (0.6, 3.0), "adaptive (paper)": (0.7, 4.0)}

# -- case d/e: the five-bar of paper 003 §5 ----------------------------------------------------------
FIVE_BAR_START = (0.0, 0.196)
FIVE_BAR_TARGETS = ((-0.172, 0.030), (-0.050, 0.080), (0.036, 0.082), (0.092, 0.070), (0.193, 0.013))
FIVE_BAR_CROSSING_TARGET = (0.104, 0.036)
# Paper 003 Table 1: C_f1, C_f2, e1(t_f), e2(t_f) (m)
PAPER_003_TABLE_1 = (
    ((-0.157, 0.040), (-0.173, 0.031), 0.0184, 0.0013),
    ((-0.027, 0.083), (-0.050, 0.080), 0.0232, 0.0004),
    ((0.061, 0.078), (0.036, 0.083), 0.0255, 0.0007),
    ((0.107, 0.065), (0.092, 0.070), 0.0158, 0.0003),
    ((0.227, -0.020), (0.193, 0.013), 0.0471, 0.0001),
)
FIVE_BAR_GAIN = 5.0  # not given by the paper; λ = 5 leaves e^(−15) of the error at t_f = 3 s
FIVE_BAR_RATE_HZ = 100.0


def five_bar_camera() -> tuple[CameraExtrinsics, CameraModel]:
    """Paper 003 §5.1's pinhole camera: f = 1000 px, principal point (1024, 768) (a 2048×1536 image).

    The paper does not place it; here it looks straight down at the mechanism's plane from 1 m,
    above (0, 0.15) m — the middle of the workspace of Fig. 8 — so 1 px ≈ 1 mm in the plane.
    """
    K = np.array([[1000.0, 0.0, 1024.0], [0.0, 1000.0, 768.0], [0.0, 0.0, 1.0]])
    base_T_cam = np.eye(4)
    base_T_cam[1, 1] = base_T_cam[2, 2] = -1.0  # camera z = −base z: looking down
    base_T_cam[:3, 3] = [0.0, 0.15, 1.0]
    return CameraExtrinsics(base_T_cam=base_T_cam), CameraModel(K, np.zeros(5), 2048, 1536)


@dataclass
class Run:
    """One closed-loop run and its evaluation against the target (TRUE poses)."""

    label: str
    trace: Trace
    base_T_start: np.ndarray
    base_T_target: np.ndarray
    final_window_s: float = 1.0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def final_errors(self) -> tuple[float, float]:
        """Mean (position m, orientation rad) error over the last ``final_window_s`` of the run."""
        p, o = self.trace.errors_to(self.base_T_target)
        last = self.trace.t_s >= self.trace.t_s[-1] - self.final_window_s + 1e-9
        return float(np.mean(p[last])), float(np.mean(o[last]))

    @property
    def final_pose(self) -> np.ndarray:
        return self.trace.base_T_platform[-1]

    def time_to(self, fraction: float) -> float:
        """First time the position error falls below ``fraction`` of its initial value, s (nan if never)."""
        p, _ = self.trace.errors_to(self.base_T_target)
        hit = np.nonzero(p <= fraction * p[0])[0]
        return float(self.trace.t_s[hit[0]]) if hit.size else float("nan")

    def screw_path_deviation_m(self, until_fraction: float = 0.05) -> float:
        """Largest distance (m) of the true platform origin from the ideal screw of pose servoing,
        while the error is above ``until_fraction`` of the start.

        The ideal path keeps s = (ᵐt_m*, θu) on the segment σ·s0 (σ from 1 to 0): translation and
        rotation decoupled, both directions fixed in the current frame (paper 000 §3, §5.3).
        """
        s0 = pose_error(inverse_pose(self.base_T_start) @ self.base_T_target)
        sig = np.linspace(0.0, 1.0, 401)
        ideal = np.stack(
            [self.base_T_target @ inverse_pose(pose_from_rotvec(g * s0[:3], g * s0[3:])) for g in sig]
        )
        p, _ = self.trace.errors_to(self.base_T_target)
        worst = 0.0
        for T, pk in zip(self.trace.base_T_platform, p):
            if pk < until_fraction * p[0]:
                break
            worst = max(worst, float(np.min(np.linalg.norm(ideal[:, :3, 3] - T[:3, 3], axis=1))))
        return worst


def _run(
    robot: ParallelRobot,
    law_name: str,
    camera: Any,
    start: np.ndarray,
    target: np.ndarray,
    *,
    gain: Gain | float,
    duration_s: float,
    rate_hz: float,
    feature_camera: GeometricFeatureCamera,
    effects: list[EffectSpec] | None = None,
    label: str = "",
    **law_options: Any,
) -> Run:
    if law_name != "pose":
        law_options.setdefault("initial_guess_T", start)
    law = make_law(law_name, robot, camera, target, gain=gain, **law_options)
    plant = KinematicPlant(robot, start, effects=effects)
    trace = run_closed_loop(law, plant, feature_camera, duration_s=duration_s, rate_hz=rate_hz)
    return Run(label or law_name, trace, start, target)


# -- a ------------------------------------------------------------------------------------------------


def hexapod_pose_servo(
    *, duration_s: float = 10.0, rate_hz: float = 100.0, seed: int = 0, only: tuple[str, ...] | None = None
) -> list[Run]:
    """Case a: λ = 3, λ = 8, paper 000's adaptive gain, and ours (adaptive + a joint-velocity limit).

    Each run has a noise-free twin in ``run.extra["noise_free"]`` (same plant and gain) whose overshoot
    and screw-path deviation are the law's own. ``only`` selects variants by label.
    """
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    start, target = robot.pose(HEXAPOD_START), robot.pose(HEXAPOD_TARGET)
    effects = [EffectSpec("deadband", None, HEXAPOD_DEADBAND_M_S)]
    variants: list[tuple[str, Gain | float, Limits | None]] = [
        ("λ=3", 3.0, None),
        ("λ=8", 8.0, None),
        ("adaptive (paper)", AdaptiveGain(8.0, 0.8, 200.0), None),
        # ours: high gain near the target (friction), moderate far away, and a 0.1 m/s joint limit
        # that scales the whole command (keeps the screw) instead of letting the drives saturate.
        ("adaptive+limit (ours)", AdaptiveGain(15.0, 3.0, 20.0), Limits(max_joint_velocity=0.1)),
    ]
    runs = []
    for label, gain, limits in variants:
        if only is not None and label not in only:
            continue
        cam = GeometricFeatureCamera(
            robot, setup, pose_noise=HEXAPOD_POSE_NOISE, rng=np.random.default_rng(seed)
        )
        run = _run(
            robot,
            "pose",
            setup,
            start,
            target,
            gain=gain,
            duration_s=duration_s,
            rate_hz=rate_hz,
            feature_camera=cam,
            effects=effects,
            label=label,
            limits=limits,
        )
        # The same run without pose noise: its overshoot and path are the law's, not the noise's.
        quiet = _run(
            robot,
            "pose",
            setup,
            start,
            target,
            gain=gain,
            duration_s=duration_s,
            rate_hz=rate_hz,
            feature_camera=GeometricFeatureCamera(robot, setup),
            effects=effects,
            label=label,
            limits=limits,
        )
        run.extra["noise_free"] = quiet
        runs.append(run)
    return runs


SHIPPED_EFFECTS = (
    "hexapod_paper_5_3"  # configs/effects/: delay, lag, gain errors, deadband, saturation 20 mm/s, backlash
)
SHIPPED_SPEED_LIMIT_M_S = 0.018  # just under the effects' 20 mm/s saturation


def hexapod_pose_servo_shipped_effects(*, duration_s: float = 15.0, seed: int = 0) -> list[Run]:
    """Case a′: the same start and target with the simulator's shipped hexapod effects file, whose
    actuators saturate at 20 mm/s: λ = 3 and 8 with the drives saturating joint by joint, then with
    this project's whole-command limit just below the saturation (the direction, hence the screw, kept)."""
    from jointfree.config import resolve_config
    from jointfree.sim_backends.effects import load_effects

    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    start, target = robot.pose(HEXAPOD_START), robot.pose(HEXAPOD_TARGET)
    effects = load_effects(resolve_config(SHIPPED_EFFECTS, "effects"))
    lim = Limits(max_joint_velocity=SHIPPED_SPEED_LIMIT_M_S)
    runs = []
    for label, gain, limits in (
        ("λ=3", 3.0, None),
        ("λ=8", 8.0, None),
        ("λ=3, limit", 3.0, lim),
        ("λ=8, limit", 8.0, lim),
    ):
        cam = GeometricFeatureCamera(
            robot, setup, pose_noise=HEXAPOD_POSE_NOISE, rng=np.random.default_rng(seed)
        )
        runs.append(
            _run(
                robot,
                "pose",
                setup,
                start,
                target,
                gain=gain,
                duration_s=duration_s,
                rate_hz=100.0,
                feature_camera=cam,
                effects=effects,
                label=label,
                limits=limits,
            )
        )
    return runs


# -- b, c -------------------------------------------------------------------------------------------------


def hexapod_leg_edge(*, duration_s: float = 4.0, rate_hz: float = 50.0, seed: int = 0) -> Run:
    """Case b: leg-edge servoing of the hexapod from case a's large displacement, 0.1 px edge noise."""
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    start, target = robot.pose(HEXAPOD_START), robot.pose(HEXAPOD_TARGET)
    cam = GeometricFeatureCamera(robot, setup, pixel_noise_px=0.1, rng=np.random.default_rng(seed))
    return _run(
        robot,
        "leg-edge",
        setup,
        start,
        target,
        gain=3.0,
        duration_s=duration_s,
        rate_hz=rate_hz,
        feature_camera=cam,
    )


PAR4_START_OFFSET = (-0.06, 0.05, 0.04, 0.25)  # from home: x, y, z (m), θz (rad)
PAR4_TARGET_OFFSET = (0.04, -0.03, -0.03, -0.15)


def par4_leg_edge(*, duration_s: float = 3.0, rate_hz: float = 25.0, seed: int = 0) -> Run:
    """Case c: Par4 leg-edge servoing, translation along x, y, z plus a rotation about z (paper 001 §7.3,
    which ran at 15–20 fps), 0.1 px edge noise."""
    robot = load_robot("par4")
    setup = default_camera_setup(robot)
    home = robot.components(robot.home_T)
    start = robot.pose(home + np.asarray(PAR4_START_OFFSET))
    target = robot.pose(home + np.asarray(PAR4_TARGET_OFFSET))
    cam = GeometricFeatureCamera(robot, setup, pixel_noise_px=0.1, rng=np.random.default_rng(seed))
    return _run(
        robot,
        "leg-edge",
        setup,
        start,
        target,
        gain=3.0,
        duration_s=duration_s,
        rate_hz=rate_hz,
        feature_camera=cam,
    )


# -- d, e ---------------------------------------------------------------------------------------------------


def _five_bar_run(
    law_name: str,
    target_xy: tuple[float, float],
    monitor: ConditioningMonitor | None,
    limits: Limits | None = None,
    start_xy: tuple[float, float] = FIVE_BAR_START,
) -> Run:
    robot = load_robot("five_bar")
    ext, model = five_bar_camera()
    cam = GeometricFeatureCamera(robot, ext, model=model, round_px=True)
    return _run(
        robot,
        law_name,
        ext,
        robot.pose(start_xy),
        robot.pose(target_xy),
        gain=FIVE_BAR_GAIN,
        duration_s=3.0,
        rate_hz=FIVE_BAR_RATE_HZ,
        feature_camera=cam,
        monitor=monitor,
        limits=limits,
    )


#: start offsets (m) of :func:`five_bar_table_worst`: the leg-direction error at t_f is one sample of
#: a chatter that 1 px rounding drives (a last-bit change of the arithmetic moves it by mm), so its
#: accuracy is the worst over a few starts a fraction of a millimetre apart
FIVE_BAR_START_OFFSETS_M = ((0.0, 0.0), (5e-4, 0.0), (-5e-4, 0.0), (0.0, 5e-4), (0.0, -5e-4))


def five_bar_table_worst(monitor: ConditioningMonitor | None = NO_MONITOR) -> list[tuple[Run, Run]]:
    """Case d, robust to the chatter: per target of Table 1, (leg-direction, line) runs with the largest
    final error over the starts :data:`FIVE_BAR_START_OFFSETS_M` around ``FIVE_BAR_START``."""
    out = []
    for t in FIVE_BAR_TARGETS:
        worst = []
        for law in ("leg-direction", "line"):
            runs = [
                _five_bar_run(law, t, monitor, start_xy=(FIVE_BAR_START[0] + dx, FIVE_BAR_START[1] + dy))
                for dx, dy in FIVE_BAR_START_OFFSETS_M
            ]
            worst.append(max(runs, key=lambda r: float(np.linalg.norm(r.final_pose[:2, 3] - np.asarray(t)))))
        out.append((worst[0], worst[1]))
    return out


def five_bar_table(monitor: ConditioningMonitor | None = NO_MONITOR) -> list[tuple[Run, Run]]:
    """Case d: (leg-direction, line) runs per target of paper 003 Table 1 — without the conditioning
    monitor by default, as the paper's controllers had none."""
    return [
        (_five_bar_run("leg-direction", t, monitor), _five_bar_run("line", t, monitor))
        for t in FIVE_BAR_TARGETS
    ]


FIVE_BAR_JOINT_SPEED_RAD_S = 2.0  # the limit used in case e (scales the whole command)


def five_bar_crossing() -> dict[str, Run]:
    """Case e: to (0.104, 0.036) m across the hidden-robot singularity: as the paper (no monitor, no
    limit), and as this project runs it (the default monitor and a 2 rad/s joint-speed limit)."""
    lim = Limits(max_joint_velocity=FIVE_BAR_JOINT_SPEED_RAD_S)
    t = FIVE_BAR_CROSSING_TARGET
    return {
        "leg-direction, bare": _five_bar_run("leg-direction", t, NO_MONITOR),
        "leg-direction, monitor+limit": _five_bar_run("leg-direction", t, None, lim),
        "line, bare": _five_bar_run("line", t, NO_MONITOR),
        "line, monitor+limit": _five_bar_run("line", t, None, lim),
    }


# -- f ----------------------------------------------------------------------------------------------------------

PRRRP_TARGET = (0.12, 0.20)


def prrrp() -> tuple[str, Run]:
    """Case f: (the refusal message of leg-direction, the line-based run) on the PRRRP."""
    robot = load_robot("prrrp")
    setup = default_camera_setup(robot)
    target = robot.pose(PRRRP_TARGET)
    try:
        make_law("leg-direction", robot, setup, target)
        refusal = "NOT REFUSED"
    except ConfigError as exc:
        refusal = str(exc)
    model = getattr(setup, "model", None)
    cam = GeometricFeatureCamera(robot, setup, model=model, round_px=True)
    run = _run(
        robot,
        "line",
        setup,
        robot.home_T,
        target,
        gain=3.0,
        duration_s=3.0,
        rate_hz=100.0,
        feature_camera=cam,
    )
    return refusal, run


# -- report -------------------------------------------------------------------------------------------------------


def _xy(T: np.ndarray) -> str:
    return f"({T[0, 3]:+.3f}, {T[1, 3]:+.3f})"


def report() -> str:
    """Run every case and format the results table (plain text)."""
    out: list[str] = []
    w = out.append

    runs = hexapod_pose_servo()
    d0 = pose_distance(runs[0].base_T_start, runs[0].base_T_target)
    w(
        f"a. Hexapod pose servoing (paper 000 §5.3): start {d0[0]:.4f} m / {d0[1]:.3f} rad from the target "
        f"(paper 0.0942 / 0.312), pose noise 0.5 mm / 1 mrad, deadband {HEXAPOD_DEADBAND_M_S * 1e3:g} mm/s, 100 Hz, 10 s"
    )
    w(
        f"   {'gain':22s} {'final mm':>8s} {'mrad':>6s} {'paper mm/mrad':>13s} {'t90 s':>6s} {'overshoot mm':>12s} "
        f"{'off-screw mm':>12s} {'max |q̇| m/s':>11s} | {'noise-free: final mm':>20s} {'overshoot':>9s} {'off-screw':>9s}"
    )
    for r in runs:
        p, o = r.final_errors
        paper = PAPER_000.get(r.label)
        ps = f"{paper[0]:g} / {paper[1]:g}" if paper else "—"
        q = r.extra["noise_free"]
        w(
            f"   {r.label:22s} {p * 1e3:8.2f} {o * 1e3:6.2f} {ps:>13s} {r.time_to(0.1):6.2f} "
            f"{r.trace.overshoot_m(r.base_T_start, r.base_T_target) * 1e3:12.2f} {r.screw_path_deviation_m() * 1e3:12.2f} "
            f"{np.abs(r.trace.qdot).max():11.3f} | {q.final_errors[0] * 1e3:20.2f} "
            f"{q.trace.overshoot_m(q.base_T_start, q.base_T_target) * 1e3:9.2f} {q.screw_path_deviation_m() * 1e3:9.2f}"
        )
    w(
        "   Why they differ: the deadband was set from λ=3's 1.7 mm; λ=8 then lands well below the paper's 0.6 mm because"
    )
    w(
        "   the 0.5 mm pose noise times λ=8 dithers the legs through the deadband (the paper's real robot also had"
    )
    w(
        "   backlash and its orientation errors, 8/3 mrad, are not reproduced by a deadband alone). The paper's adaptive"
    )
    w(
        "   gain (λ∞ = 0.8 far away) stalls in this plant: 0.8·Δq falls inside the deadband while the pose is still"
    )
    w(
        "   ~35 mm off (the legs are nearly vertical: a sideways offset barely changes their lengths), long before"
    )
    w(
        "   exp(−200‖s‖) raises λ. Ours keeps λ ≥ 3 far away, 15 at the target, and a 0.1 m/s joint limit that scales the whole command."
    )
    w(
        "   Overshoot: largest excursion past the target along the approach (with noise, jitter included); off-screw:"
    )
    w("   largest distance of the platform from the ideal decoupled screw while the error is above 5 %.")
    w("")

    w(
        f"a′. Same, with the simulator's shipped effects ({SHIPPED_EFFECTS}.toml: 2 ms delay, 15 ms lag, gain errors, 0.2 mm/s"
    )
    w(
        f"    deadband, 20 mm/s saturation, 0.3 mm backlash), 15 s; 'limit' = whole-command joint limit {SHIPPED_SPEED_LIMIT_M_S * 1e3:g} mm/s"
    )
    w(f"   {'gain':22s} {'final mm':>8s} {'mrad':>6s} {'t90 s':>6s} {'off-screw mm':>12s}")
    for r in hexapod_pose_servo_shipped_effects():
        p, o = r.final_errors
        w(
            f"   {r.label:22s} {p * 1e3:8.2f} {o * 1e3:6.2f} {r.time_to(0.1):6.2f} {r.screw_path_deviation_m() * 1e3:12.2f}"
        )
    w(
        "   Saturating drives clip each joint separately and bend the path off the screw; scaling the whole command"
    )
    w("   keeps it. The small deadband here leaves sub-millimetre errors whatever the gain.")
    w("")

    b = hexapod_leg_edge()
    p, o = b.final_errors
    d = pose_distance(b.base_T_start, b.base_T_target)
    w(
        f"b. Hexapod leg-edge servoing (paper 001 Fig. 15), geometric edges + 0.1 px noise, λ=3, 50 Hz: from {d[0] * 1e3:.1f} mm / "
        f"{d[1] * 1e3:.0f} mrad → {p * 1e3:.3f} mm / {o * 1e3:.3f} mrad (mean of last 1 s); stop: {b.trace.stop_reason}; "
        f"max cond(N) {np.nanmax(b.trace.cond_interaction):.0f}. Paper: converges exponentially (no final numbers given)."
    )
    w("")

    c = par4_leg_edge()
    p, o = c.final_errors
    d = pose_distance(c.base_T_start, c.base_T_target)
    w(
        f"c. Par4 leg-edge servoing (paper 001 §7.3), translation x,y,z + rotation about z, 0.1 px noise, λ=3, 25 Hz: from "
        f"{d[0] * 1e3:.1f} mm / {d[1] * 1e3:.0f} mrad → {p * 1e3:.3f} mm / {o * 1e3:.3f} mrad after {c.trace.t_s[-1]:.0f} s; "
        f"stop: {c.trace.stop_reason}. Paper: errors and velocities converge to 0 (no final numbers given)."
    )
    w("")

    w(
        f"d. Five-bar, paper 003 Table 1: start {FIVE_BAR_START}, 1 px rounding of each edge's border points, λ={FIVE_BAR_GAIN:g}, "
        f"{FIVE_BAR_RATE_HZ:g} Hz, t_f = 3 s, no monitor (as the paper); ours: the worst of "
        f"{len(FIVE_BAR_START_OFFSETS_M)} starts 0.5 mm apart (one start's e1 is a sample of chatter)"
    )
    w(
        f"   {'C_d':17s} {'C_f1 ours':17s} {'C_f1 paper':17s} {'e1 ours mm':>10s} {'e1 paper':>8s} | {'C_f2 ours':17s} {'e2 ours mm':>10s} {'e2 paper':>8s}"
    )
    e1s, e2s = [], []
    for (r1, r2), (cf1, _cf2, e1p, e2p), tgt in zip(
        five_bar_table_worst(), PAPER_003_TABLE_1, FIVE_BAR_TARGETS
    ):
        e1 = float(np.linalg.norm(r1.final_pose[:2, 3] - np.asarray(tgt)))
        e2 = float(np.linalg.norm(r2.final_pose[:2, 3] - np.asarray(tgt)))
        e1s.append(e1)
        e2s.append(e2)
        note = f" (case 1 stopped: {r1.trace.stop_reason})" if r1.trace.stop_reason else ""
        w(
            f"   ({tgt[0]:+.3f}, {tgt[1]:+.3f}) {_xy(r1.final_pose):17s} ({cf1[0]:+.3f}, {cf1[1]:+.3f}) {e1 * 1e3:10.1f} "
            f"{e1p * 1e3:8.1f} | {_xy(r2.final_pose):17s} {e2 * 1e3:10.2f} {e2p * 1e3:8.1f}{note}"
        )
    w(
        f"   Measured: line-based ≤ {max(e2s) * 1e3:.1f} mm at all five (paper ≤ 1.3); leg-direction "
        f"{min(e1s[:4]) * 1e3:.0f}–{max(e1s[:4]) * 1e3:.0f} mm at the first four (paper 16–26 mm), "
        f"{e1s[4] * 1e3:.0f} mm at C_d5 (paper 47)."
    )
    w(
        "   Why they differ: e1 is 1 px quantization amplified by the hidden robot's near-singular mapping (cond(N)"
    )
    w(
        "   400–600 at these targets): the law chatters there and e1 is one sample of that chatter at t_f, so it depends"
    )
    w(
        "   on the camera placement and the gain, which the paper does not give. C_d5 lies just across the hidden"
    )
    w(
        "   singularity (q1 < q2 there, q1 > q2 at the start): our leg-direction law cannot cross it and runs to the edge"
    )
    w(
        "   of the workspace (the paper reports convergence 47 mm away). Without the paper's camera the e2 values"
    )
    w("   differ in detail but stay sub-millimetre.")
    w("")

    e = five_bar_crossing()
    w(
        f"e. Five-bar crossing the hidden-robot singularity to {FIVE_BAR_CROSSING_TARGET} m (paper 003 §5.2, Fig. 11)"
    )
    for label, r in e.items():
        err = float(np.linalg.norm(r.final_pose[:2, 3] - np.asarray(FIVE_BAR_CROSSING_TARGET)))
        stop = (
            f"stopped at {r.trace.stop_time_s:.2f} s: {r.trace.stop_reason}"
            if r.trace.stop_reason
            else "ran to t_f"
        )
        w(
            f"   {label:28s} final {_xy(r.final_pose)} error {err * 1e3:7.1f} mm, {stop}, max cond(N) {np.nanmax(r.trace.cond_interaction):.0f}"
        )
    w(
        "   Paper: leg-direction converges to another assembly mode of the hidden robot (directions reached, position"
    )
    w(
        "   not); line-based reaches the target. Here leg-direction does not reach it either: bare, it runs to the edge"
    )
    w(
        "   of the workspace (the real five-bar cannot assemble the hidden robot's other mode there) and stops when its"
    )
    w(
        f"   pose estimate leaves the workspace; with the default monitor and a {FIVE_BAR_JOINT_SPEED_RAD_S:g} rad/s joint limit it"
    )
    w(
        "   slows down as cond(N) grows and stops at the controller singularity. Line-based reaches the target either way."
    )
    w("")
    refusal, f = prrrp()
    err = float(np.linalg.norm(f.final_pose[:2, 3] - np.asarray(PRRRP_TARGET)))
    w("f. PRRRP (paper 003 §1): leg-direction → " + refusal)
    w(
        f"   line-based from {_xy(f.base_T_start)} to {PRRRP_TARGET}, 1 px rounding, λ=3, 3 s: final error {err * 1e3:.2f} mm, stop: {f.trace.stop_reason}"
    )
    return "\n".join(out)


def main() -> int:
    print(report())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
