"""The self-calibration procedure through the drivers: drive legs into their limits with no encoder.

For each limit configuration (each leg at its lower or upper stop), the procedure commands a slow
joint velocity towards the target stops through an :class:`~jointfree.drivers.bank.ActuatorBank`
(the CANopen bank on the simulator's virtual bus, or real drives), watches the camera pose, and
declares the configuration reached when the pose stops changing (a *stall*: every leg is pushing
against its stop). It then stops the legs, averages ``frames`` camera poses, and goes on. No joint
position or velocity is read at any point: joint values in the recording are None.

Order and safety. Configurations are visited in Gray-code order (one leg flips between neighbours:
short moves, paths that stay near known ground). Those the *nominal* model predicts unreachable (the
straight joint-space path from home meets a singularity) are skipped up front. While moving, a pose
that cannot be measured, or a nominal D_inv condition number above ``cond_stop`` (the robot is nearing
a singularity the truth has and the nominal model has not), aborts the move: the legs are driven back
for as long as they moved, the configuration is skipped and named.

Stall detection. Over the last ``stall_window_s`` of camera poses, the least-squares slopes of the
translation and of the rotation vector (relative to the window's first pose) must both be small:
``stall_speed_m_s`` and ``stall_rate_rad_s``. With 0.5 mm / 1 mrad noise per frame at 50 Hz over 1 s the
slope noise is ≈ 0.25 mm/s and 0.5 mrad/s, while a leg moving at v moves the platform by at least
v/2 in translation or v/(2·|B|) in rotation — the thresholds sit between.

The Par4 (:func:`record_par4_through_drives`) visits its grid configurations instead — some arms at a
stop, the others between — with the arms' positions estimated from the camera (the nominal IKM of the
measured pose) and a slow creep into the stops; see there.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from jointfree.clock import Clock
from jointfree.control.calibration.data import LimitRecording
from jointfree.control.calibration.procedure import (
    Progress,
    label,
    make_truth,
    true_limit_configurations,
)
from jointfree.control.kinematics.base import ParallelRobot
from jointfree.control.kinematics.distance_leg import DistanceLegRobot
from jointfree.control.kinematics.par4 import Par4Robot
from jointfree.drivers.bank import ActuatorBank
from jointfree.errors import CalibrationError, JointfreeError

PoseSource = Callable[[], np.ndarray]
"""One camera measurement of base_T_platform (4, 4); raises a JointfreeError when the pose is lost."""


def gray_order(n_legs: int) -> list[np.ndarray]:
    """The 2^n limit configurations in reflected Gray-code order: neighbours differ by one leg."""
    out = []
    for k in range(2**n_legs):
        g = k ^ (k >> 1)
        out.append(np.array([(g >> (n_legs - 1 - i)) & 1 for i in range(n_legs)], dtype=bool))
    return out


def predicted_reachable(nominal: DistanceLegRobot) -> tuple[set[str], list[str]]:
    """Labels the nominal model can reach from home, and the skipped ones with the reason."""
    tc = true_limit_configurations(nominal, make_truth(nominal, "nominal"))
    return set(tc.labels), [f"{s} (predicted by the nominal model)" for s in tc.skipped]


class PoseTrend:
    """Sliding window of (t, pose) samples and the slopes of translation and rotation over it."""

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self.samples: deque[tuple[float, np.ndarray]] = deque()

    def add(self, t_s: float, T: np.ndarray) -> None:
        self.samples.append((t_s, T))
        while self.samples and self.samples[0][0] < t_s - self.window_s - 1e-9:
            self.samples.popleft()

    def clear(self) -> None:
        self.samples.clear()

    def span_s(self) -> float:
        return self.samples[-1][0] - self.samples[0][0] if len(self.samples) > 1 else 0.0

    def slopes(self) -> tuple[float, float]:
        """(|dt/dt| m/s, |dθ/dt| rad/s) by least squares over the window."""
        t = np.array([s[0] for s in self.samples])
        poses = np.stack([s[1] for s in self.samples])
        R0 = Rotation.from_matrix(poses[0, :3, :3])
        rv = (Rotation.from_matrix(poses[:, :3, :3]) * R0.inv()).as_rotvec()
        A = np.stack([t - t.mean(), np.ones_like(t)], axis=1)
        coef, *_ = np.linalg.lstsq(A, np.hstack([poses[:, :3, 3], rv]), rcond=None)
        return float(np.linalg.norm(coef[0, :3])), float(np.linalg.norm(coef[0, 3:]))


def average_poses(poses: Sequence[np.ndarray]) -> np.ndarray:
    """Mean translation and scipy's rotation mean of a still pose measured several times."""
    P = np.stack(poses)
    out = np.eye(4)
    out[:3, :3] = Rotation.from_matrix(P[:, :3, :3]).mean().as_matrix()
    out[:3, 3] = P[:, :3, 3].mean(axis=0)
    return out


def hold_and_measure(
    bank: ActuatorBank,
    measure: PoseSource,
    advance: Callable[[float], None],
    n_legs: int,
    frames: int,
    camera_period_s: float,
) -> np.ndarray:
    """Hold still (zero velocities) and average ``frames`` camera poses, one per camera period."""
    shots = []
    for _ in range(frames):
        bank.set_velocities(np.zeros(n_legs))
        advance(camera_period_s)
        shots.append(measure())
    return average_poses(shots)


def _drive_recording(
    poses: list[np.ndarray],
    at_max_rows: list[np.ndarray],
    labels: list[str],
    skipped: list[str],
    frames: int,
    at_limit_rows: list[np.ndarray] | None,
    none_reached: str,
) -> LimitRecording:
    """The recording of a drive procedure: poses (4, 4) and at-max rows (n,) per reached configuration.

    No joint values (nothing read them); ``at_limit_rows`` None means every leg sat at a limit. Raises
    CalibrationError "<none_reached> was reached" when the list is empty.
    """
    if not poses:
        raise CalibrationError(f"{none_reached} was reached")
    return LimitRecording(
        poses=np.stack(poses),
        at_max=np.stack(at_max_rows),
        labels=labels,
        joint_values=None,
        skipped=skipped,
        frames=frames,
        at_limit=None if at_limit_rows is None else np.stack(at_limit_rows),
    )


def record_through_drives(
    nominal: DistanceLegRobot,
    bank: ActuatorBank,
    measure: PoseSource,
    advance: Callable[[float], None],
    clock: Clock,
    *,
    speed_si: float = 0.008,
    cycle_s: float = 0.02,
    frames: int = 600,
    camera_period_s: float = 1 / 30,
    stall_window_s: float = 1.0,
    stall_speed_m_s: float = 1.5e-3,
    stall_rate_rad_s: float = 3e-3,
    cond_stop: float = 500.0,
    settle_s: float = 0.2,
    configurations: Sequence[np.ndarray] | None = None,
    progress: Progress | None = None,
) -> LimitRecording:
    """Visit limit configurations through ``bank`` and record the averaged camera pose of each.

    Args:
        nominal: the robot model the controller has (only its limits and D_inv are used).
        bank: an enabled actuator bank; only ``set_velocities`` is called (zero at the end).
        measure: one camera measurement of base_T_platform per call.
        advance: let ``dt`` seconds pass (simulation: step the HIL world; live: sleep on the clock).
        clock: the run's clock (timestamps of the measurements).
        speed_si: joint speed towards the stops, m/s — slow enough not to fault a drive at the stop.
        configurations: which to visit (default: all, Gray order, minus the predicted unreachable).
    """
    if frames < 1:
        raise CalibrationError(f"frames must be >= 1, got {frames}")
    n = nominal.n_legs
    stroke = float(np.max(nominal.joint_limits[:, 1] - nominal.joint_limits[:, 0]))
    reachable, skipped = predicted_reachable(nominal)
    wanted = list(configurations) if configurations is not None else gray_order(n)
    plan = [c for c in wanted if label(c) in reachable]
    skipped = [s for s in skipped if s.split(":")[0] in {label(c) for c in wanted}]
    timeout_s = 1.5 * stroke / speed_si + stall_window_s + 2.0
    poses, at_max_rows, labels = [], [], []
    trend = PoseTrend(stall_window_s)
    total = len(plan)

    def stop_for(duration_s: float) -> None:
        t_end = clock.now() + duration_s
        while clock.now() < t_end - 1e-9:
            bank.set_velocities(np.zeros(n))
            advance(cycle_s)

    previous: np.ndarray | None = None  # the last configuration reached (None: home, mid-stroke)
    for k, at_max in enumerate(plan):
        name = label(at_max)
        if progress is not None:
            progress(k, total, name)
        qdot = np.where(at_max, speed_si, -speed_si)
        # Legs already at their target stop just push; only the others move (and must come back).
        moving = np.ones(n, dtype=bool) if previous is None else at_max != previous
        trend.clear()
        t_start = clock.now()
        reason = ""
        while True:
            bank.set_velocities(qdot)
            advance(cycle_s)
            try:
                T = measure()
            except JointfreeError as exc:
                reason = f"pose lost while moving ({exc})"
                break
            if np.linalg.cond(nominal.dinv(T)) > cond_stop:
                reason = f"nearing a singularity (cond D_inv > {cond_stop:g})"
                break
            trend.add(clock.now(), T)
            if trend.span_s() >= stall_window_s - 1e-9 and clock.now() - t_start >= stall_window_s:
                v, w = trend.slopes()
                if v < stall_speed_m_s and w < stall_rate_rad_s:
                    break
            if clock.now() - t_start > timeout_s:
                reason = f"no stall within {timeout_s:.1f} s"
                break
        moved_s = clock.now() - t_start
        if reason:
            # Back off along the way we came: the legs that moved, for as long as they moved.
            t_end = clock.now() + moved_s
            while clock.now() < t_end - 1e-9:
                bank.set_velocities(np.where(moving, -qdot, 0.0))
                advance(cycle_s)
            stop_for(settle_s)
            skipped.append(f"{name}: {reason}")
            continue
        stop_for(settle_s)
        poses.append(hold_and_measure(bank, measure, advance, n, frames, camera_period_s))
        at_max_rows.append(at_max)
        labels.append(name)
        previous = at_max
    bank.set_velocities(np.zeros(n))
    if progress is not None:
        progress(total, total, "done")
    return _drive_recording(poses, at_max_rows, labels, skipped, frames, None, "no limit configuration")


def record_par4_through_drives(
    nominal: Par4Robot,
    bank: ActuatorBank,
    measure: PoseSource,
    advance: Callable[[float], None],
    clock: Clock,
    *,
    levels: int = 3,
    speed_rad_s: float = 0.15,
    creep_rad_s: float = 0.008,
    creep_zone_rad: float = 0.04,
    overshoot_rad: float = 0.1,
    tolerance_rad: float = 0.02,
    cycle_s: float = 0.02,
    frames: int = 600,
    camera_period_s: float = 1 / 30,
    stall_window_s: float = 2.0,
    stall_speed_m_s: float = 5e-4,
    stall_rate_rad_s: float = 1e-3,
    cond_stop: float = 500.0,
    settle_s: float = 0.2,
    configurations: Sequence[Sequence[int]] | None = None,
    progress: Progress | None = None,
) -> LimitRecording:
    """The Par4 procedure through ``bank``: grid configurations, arms at a stop and arms between.

    No joint is read. The arms' positions come from the camera: q̂ = IKM of the nominal model at the
    measured pose (tilt dropped: the Par4 cannot tilt) — a few mrad off the truth, which does not
    matter: the pairs method uses only the arms at a stop, and those are pushed into the stop.

    For each configuration (grid index tuples, :func:`~jointfree.control.calibration.par4.grid_configurations`;
    default all those the nominal model reaches from home on a straight joint path):

    1. out: every arm heads for its goal along a straight line in (estimated) joint space at
       ``speed_rad_s`` — an arm meant for a stop aims ``overshoot_rad`` past it and creeps at
       ``creep_rad_s`` in the last ``creep_zone_rad`` (a drive faults if an arm hits a stop fast);
       an arm meant for a value between the stops stops within ``tolerance_rad`` of it;
    2. the configuration is reached when the pose is still (the stall detection of
       :func:`record_through_drives`); then the legs hold and ``frames`` poses are averaged. The
       thresholds are tighter than the hexapod's and the window longer: arms creeping into their stops
       together can move the nacelle as slowly as 1.3 mm/s (or turn it at 2.6 mrad/s) over the shipped
       Par4's grid — 2.6× the thresholds — while the slopes' noise over 2 s of 50 Hz poses at
       0.5 mm / 1 mrad per frame is ≈ 0.09 mm/s per axis and 0.17 mrad/s;
    3. back: all arms return to the home joint values the same way (with no stop to push into).

    A pose that cannot be measured, a nominal D_inv condition number above ``cond_stop`` or no stall
    within the time-out aborts the move: the commands sent are replayed backwards, the configuration is
    skipped and named.
    """
    from jointfree.control.calibration.par4 import (
        grid_configurations,
        grid_joint_values,
        grid_label,
        make_par4_truth,
        true_par4_configurations,
    )

    if frames < 1:
        raise CalibrationError(f"frames must be >= 1, got {frames}")
    n = 4
    lim = nominal.joint_limits
    predicted = true_par4_configurations(nominal, make_par4_truth(nominal, "nominal"), levels=levels)
    reachable = set(predicted.labels)
    wanted = [tuple(int(k) for k in c) for c in (configurations or grid_configurations(levels))]
    wanted_labels = {grid_label(c, levels) for c in wanted}
    plan = [c for c in wanted if grid_label(c, levels) in reachable]
    skipped = [
        f"{s} (predicted by the nominal model)" for s in predicted.skipped if s.split(":")[0] in wanted_labels
    ]
    q_home = nominal.ikm(nominal.home_T)
    stroke = float(np.max(lim[:, 1] - lim[:, 0]))
    timeout_s = stroke / speed_rad_s + (creep_zone_rad + overshoot_rad) / creep_rad_s + stall_window_s + 5.0
    trend = PoseTrend(stall_window_s)

    def estimate() -> tuple[np.ndarray, np.ndarray]:
        """(measured pose projected on the Par4's 4 DOF, q̂ by the nominal IKM); raises when lost."""
        T = nominal.pose(nominal.components(measure()))
        return T, nominal.ikm(T)

    def drive(goal: np.ndarray, pushing: np.ndarray, sent: list[np.ndarray]) -> str:
        """Drive towards ``goal`` (4,), the ``pushing`` arms into their stops; '' when still, else why not."""
        reached = np.zeros(n, dtype=bool)
        trend.clear()
        t_start = clock.now()
        qdot = np.zeros(n)
        while True:
            bank.set_velocities(qdot)
            sent.append(qdot)
            advance(cycle_s)
            try:
                T, q_hat = estimate()
                if np.linalg.cond(nominal.dinv(T)) > cond_stop:
                    return f"nearing a singularity (cond D_inv > {cond_stop:g})"
            except JointfreeError as exc:
                return f"pose lost while moving ({exc})"
            err = goal - q_hat
            reached |= ~pushing & (np.abs(err) < tolerance_rad)
            err = np.where(reached, 0.0, err)
            big = float(np.max(np.abs(err)))
            qdot = speed_rad_s * err / big if big > 0 else np.zeros(n)
            # Into a stop only slowly: the estimate says how far it is (to a few mrad).
            near = pushing & (np.abs(goal - q_hat) < creep_zone_rad + overshoot_rad)
            qdot = np.where(near, np.sign(err) * np.minimum(np.abs(qdot), creep_rad_s), qdot)
            trend.add(clock.now(), T)
            if np.all(reached | pushing) and clock.now() - t_start >= stall_window_s:
                if not np.any(pushing):
                    return ""
                if trend.span_s() >= stall_window_s - 1e-9:
                    v, w = trend.slopes()
                    if v < stall_speed_m_s and w < stall_rate_rad_s:
                        return ""
            if clock.now() - t_start > timeout_s:
                return f"no stall within {timeout_s:.1f} s"

    def replay_back(sent: list[np.ndarray]) -> None:
        for qdot in reversed(sent):
            bank.set_velocities(-qdot)
            advance(cycle_s)
        hold_and_measure(bank, measure, advance, n, max(1, round(settle_s / cycle_s)), cycle_s)

    poses, at_max_rows, at_limit_rows, labels = [], [], [], []
    total = len(plan)
    for k, index in enumerate(plan):
        name = grid_label(index, levels)
        if progress is not None:
            progress(k, total, name)
        idx = np.asarray(index)
        low, high = idx == 0, idx == levels - 1
        pushing = low | high
        goal = grid_joint_values(lim, index, levels)
        goal = np.where(low, lim[:, 0] - overshoot_rad, np.where(high, lim[:, 1] + overshoot_rad, goal))
        sent: list[np.ndarray] = []
        reason = drive(goal, pushing, sent)
        if reason:
            replay_back(sent)
            skipped.append(f"{name}: {reason}")
            continue
        bank.set_velocities(np.zeros(n))
        hold_and_measure(bank, measure, advance, n, max(1, round(settle_s / cycle_s)), cycle_s)
        T = hold_and_measure(bank, measure, advance, n, frames, camera_period_s)
        poses.append(nominal.pose(nominal.components(T)))
        at_max_rows.append(high)
        at_limit_rows.append(pushing)
        labels.append(name)
        back: list[np.ndarray] = []
        reason = drive(q_home, np.zeros(n, dtype=bool), back)
        if reason:
            replay_back(sent + back)  # undo the way back, then the way out
            if reason.startswith("pose lost"):
                raise CalibrationError(f"{name}: could not come back home ({reason})")
    bank.set_velocities(np.zeros(n))
    if progress is not None:
        progress(total, total, "done")
    return _drive_recording(
        poses, at_max_rows, labels, skipped, frames, at_limit_rows, "no Par4 configuration"
    )


_channel_counter = [0]  # unique virtual-bus channel names within one process


def record_in_hil_world(
    nominal: ParallelRobot,
    *,
    truth: str = "real",
    rng: np.random.Generator,
    pose_noise: tuple[float, float],
    frames: int,
    configurations: Sequence[Any] | None = None,
    progress: Progress | None = None,
    levels: int = 3,
) -> tuple[LimitRecording, ParallelRobot, dict[int, list[object]]]:
    """Run :func:`record_through_drives` (distance-leg robots) or :func:`record_par4_through_drives`
    against the simulator: a HIL world (plant + simulated CiA 402 drives on a virtual CAN bus,
    lock-step on a virtual clock) and the production CANopen bank.

    The camera is modelled as the plant's true pose plus ``pose_noise`` per frame (the rendered camera
    path belongs to the servo loop). Returns the recording, the true robot (for comparison only) and
    the drives' log of forbidden reads (position/velocity actual values — must stay empty). Par4:
    ``truth`` is ``nominal`` or ``perturbed`` (:func:`~jointfree.control.calibration.par4.make_par4_truth`),
    ``configurations`` grid index tuples (default: the ``levels`` grid), ``levels`` the grid's joint values per arm.
    """
    from jointfree.clock import VirtualClock
    from jointfree.control.calibration.procedure import measure_pose
    from jointfree.drivers.canopen_bank import CanopenBank
    from jointfree.sim_backends.hil import HilWorld

    clock = VirtualClock()
    _channel_counter[0] += 1
    channel = f"jointfree-calibrate-{id(clock)}-{_channel_counter[0]}"
    world_robot: ParallelRobot = nominal
    true_spec: str | ParallelRobot = truth
    if isinstance(nominal, Par4Robot):
        from jointfree.control.calibration.par4 import make_par4_truth

        # The plant's hard stops are its robot's joint limits: the perturbed Par4's stops are its own.
        world_robot = true_spec = make_par4_truth(nominal, truth).robot
    world = HilWorld(
        world_robot, channel=channel, clock=clock, truth=true_spec, seed=int(rng.integers(2**31))
    )
    try:
        bank = CanopenBank(world.axes, clock, interface="virtual", channel=channel)
        try:
            bank.configure()
            bank.enable()

            def measure() -> np.ndarray:
                return measure_pose(world.true_pose(), rng, pose_noise, 1)

            if isinstance(nominal, Par4Robot):
                recording = record_par4_through_drives(
                    nominal,
                    bank,
                    measure,
                    world.step,
                    clock,
                    levels=levels,
                    frames=frames,
                    configurations=None
                    if configurations is None
                    else [tuple(int(k) for k in c) for c in configurations],
                    progress=progress,
                )
            else:
                assert isinstance(nominal, DistanceLegRobot)
                recording = record_through_drives(
                    nominal,
                    bank,
                    measure,
                    world.step,
                    clock,
                    frames=frames,
                    configurations=configurations,
                    progress=progress,
                )
            bank.disable()
        finally:
            bank.close()
        true_robot = world.plant.truth
        forbidden: dict[int, list[object]] = {k: list(v) for k, v in world.forbidden_reads().items()}
        return recording, true_robot, forbidden
    finally:
        world.close()
