"""Soak: machine time on the virtual clock through the real stack (HIL world, simulated CiA 402 drives,
production CanopenBank, geometric camera, supervisor), cycling random targets with random faults and
recoveries. Every fault must be stopped for its own reason, no cycle may be missed outside a camera
stall, and memory must not grow (tracemalloc).

CI runs 240 s of machine time (camera at 5 fps, plant at 50 ms steps: the code paths of every other run)
in about a minute; ``JOINTFREE_SOAK_S=3600`` runs the hour (≈ 10–20 min of wall time: the simulated
camera's geometric features cost ~10 ms a frame).
"""

from __future__ import annotations

import os
import tracemalloc
import uuid
from collections import Counter

import numpy as np

from jointfree.clock import VirtualClock
from jointfree.control.laws import make_law, parse_gain
from jointfree.control.loop import LoopOptions, PoseEstimator, ServoLoop
from jointfree.control.runner import (
    ControllerClock,
    FaultableVirtualBus,
    FaultSpec,
    FaultyVision,
    LockstepWorld,
    NotifierBarrier,
    VirtualCanTap,
    _apply_world_fault,
    _geometric_measure,
    _limits_for,
)
from jointfree.control.supervisor import Supervisor
from jointfree.drivers.canopen_bank import CanopenBank
from jointfree.robots import load_robot
from jointfree.sim_backends.effects import EffectSpec
from jointfree.sim_backends.hil import HilWorld
from jointfree.sim_backends.sim_camera import make_sim_camera
from jointfree.vision.camera_setup import load_camera_setup

MACHINE_S = float(os.environ.get("JOINTFREE_SOAK_S", "240"))
FPS = 5.0
PLANT_DT = 0.05
EPISODE_S = 12.0
FAULTS = ("drive-fault", "emcy", "heartbeat-loss", "camera-stall", "nan-features", "tracking-lost")
EXPECTED = {
    "drive-fault": {"drive-fault"},
    "emcy": {"emcy", "drive-fault"},
    "heartbeat-loss": {"heartbeat-loss"},
    "camera-stall": {"camera-stall"},
    "nan-features": {"nan-features"},
    "tracking-lost": {"tracking-lost"},
}


def test_an_hour_of_random_targets_faults_and_recoveries() -> None:
    rng = np.random.default_rng(2024)
    robot = load_robot("gough_stewart")
    setup = load_camera_setup(robot)
    clock = VirtualClock()
    channel = f"jointfree-soak-{uuid.uuid4().hex[:8]}"
    world = HilWorld(
        robot,
        channel=channel,
        clock=clock,
        effects=[EffectSpec("deadband", None, 2e-4)],
        dt_s=PLANT_DT,
        seed=1,
    )
    ctrl_clock = ControllerClock(clock)
    ctrl_bus = FaultableVirtualBus(channel)
    tap = VirtualCanTap(channel)  # marker sender; its queue is drained every plant step (no growth)
    camera = make_sim_camera(
        world.plant.truth,
        lambda: (world.t_s, world.true_pose()),
        clock,
        setup=setup,
        mode="geometric",
        fps=FPS,
        seed=3,
    )
    bank = CanopenBank(world.axes, ctrl_clock, bus=ctrl_bus)
    barrier = NotifierBarrier(bank.network, tap.bus)
    period = 1.0 / FPS
    stats: Counter[str] = Counter()
    outcomes: list[tuple[str, str]] = []
    try:
        bank.configure()
        bank.enable()
        targets = robot.sample_poses(rng, 400, spread=0.5, margin=0.008)
        episode = 0
        baseline = None
        tracemalloc.start()
        while clock.now() < MACHINE_S:
            episode += 1
            target = targets[episode % len(targets)]
            fault = None
            if episode % 2 == 0:  # every other episode carries a fault, at a random time
                kind = FAULTS[int(rng.integers(len(FAULTS)))]
                t_fault = clock.now() + float(rng.uniform(0.5, 3.0))
                arg = {
                    "drive-fault": "3",
                    "emcy": "5",
                    "heartbeat-loss": "2",
                    "camera-stall": "1.0",
                    "tracking-lost": "pattern",
                }.get(kind)
                fault = FaultSpec(kind, t_fault, arg)
            vision = FaultyVision(_geometric_measure)
            lockstep = LockstepWorld(
                world,
                camera,
                barrier,
                lambda f: _apply_world_fault(f, world, ctrl_bus),
                [fault] if fault else [],
                tap=tap,
                controller_clock=ctrl_clock,
            )
            if fault is not None and fault.kind == "camera-stall":
                camera.inject_fault("stall", fault.t_s, 1.0)
            elif fault is not None and fault.kind == "nan-features":
                vision.nan_from = fault.t_s
            elif fault is not None and fault.kind == "tracking-lost":
                vision.pattern_lost_from = fault.t_s
            law = make_law("pose", robot, setup, target, gain=parse_gain(3.0))
            limits = _limits_for(robot, law, "pose", period, {}, "soak")
            limits.heartbeat_timeout_s = 0.35
            loop = ServoLoop(
                robot=robot,
                clock=ctrl_clock,
                camera=camera,
                measure=vision,
                law=law,
                bank=bank,
                supervisor=Supervisor(limits),
                pose_of=PoseEstimator(robot, setup.base_T_cam, setup.platform_T_pattern),
                target_T=target,
                options=LoopOptions(
                    period_s=period,
                    duration_s=EPISODE_S,
                    converge_hold_s=None if fault else 1.0,
                    tail_s=0.4,
                    disable_at_end=False,
                ),
                world=lockstep,
                keep_alive=bank.service,
                can_tap=lockstep,  # drained and dropped: the soak keeps no session
            )
            res = loop.run()
            reason = res.stop.reason if res.stop else "none"
            stats[reason] += 1
            if fault is None:
                outcomes.append(("none", reason))
                assert reason in ("converged", "duration"), (episode, reason, res.stop)
                assert res.missed_cycles == 0 and res.frames_dropped == 0
            else:
                outcomes.append((fault.kind, reason))
                assert reason in EXPECTED[fault.kind], (episode, fault, res.stop)
                if fault.kind != "camera-stall":
                    assert res.missed_cycles == 0
                # recovery: the cause goes away, faults are reset deliberately, drives enabled again
                camera.clear_faults()
                for node in world.nodes:
                    world.clear_fault(node)
                    world.set_heartbeat(node, True)
                for _ in range(2):  # a moment for the drives to settle; the master heartbeat goes on
                    bank.service()
                    lockstep.step(period)
                bank.enable(reset_faults=True)
            if episode == 6:
                baseline = tracemalloc.take_snapshot()
        current = tracemalloc.take_snapshot()
        tracemalloc.stop()
    finally:
        bank.close()
        world.close()
        ctrl_bus.shutdown()
        tap.close()
    assert baseline is not None
    growth = sum(s.size_diff for s in current.compare_to(baseline, "filename"))
    faults = [o for o in outcomes if o[0] != "none"]
    print(
        f"soak: {clock.now():.0f} s machine time, {len(outcomes)} episodes, {len(faults)} faults, outcomes {dict(stats)}, memory growth {growth / 1e3:.0f} kB"
    )
    assert clock.now() >= MACHINE_S
    assert len(faults) >= 20 and all(r in EXPECTED[k] for k, r in faults)  # every fault stopped
    assert growth < 2_000_000, f"memory grew by {growth} bytes"
