"""The HIL world runs the production CANopen master (CanopenBank) against simulated drives and a plant.

Lock-step on a virtual clock: the controller sends RPDOs + SYNC, then ``world.step``; the legs must
move exactly as the batch effects model says for those commands, the same seed must give the same
run, injected faults must reach the master, and no position/velocity actual value is ever read.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from jointfree.clock import VirtualClock
from jointfree.control.runner import NotifierBarrier
from jointfree.drivers.canopen_bank import CanopenBank
from jointfree.robots import load_robot
from jointfree.sim_backends.cia402_drive import (
    EMCY_BUS_OFF_RECOVERED,
    EMCY_GENERIC,
    EMCY_HEARTBEAT,
    EMCY_MOTOR_BLOCKED,
)
from jointfree.sim_backends.effects import EffectSpec, simulate_effects
from jointfree.sim_backends.hil import HilWorld, builtin_drive_type

_channels = itertools.count()
CYCLE = 0.01  # 100 Hz control cycle on the 1 kHz plant


@dataclass
class Rig:
    world: HilWorld
    bank: CanopenBank
    clock: VirtualClock
    # waits until the bank's notifier thread has handled every frame on the bus, as the servo loop
    # does in lock-step: heartbeats are stamped when handled, so a notifier running behind the world
    # (the world steps faster than it drains) would stamp old heartbeats as fresh
    settle: Callable[[], None]
    sender: can.BusABC


def _rig(**world_kwargs: object) -> Rig:
    # The built-in drive type runs cyclic synchronous velocity: no ramp, so joint motion is exactly
    # the effects model's. Tests of the shipped/vendor drive types pass drive_type themselves.
    world_kwargs.setdefault("drive_type", builtin_drive_type(load_robot("gough_stewart")))
    channel = f"hil-world-{next(_channels)}"
    clock = VirtualClock()
    world = HilWorld("gough_stewart", channel=channel, clock=clock, **world_kwargs)
    # Generous bus timeouts: the test machine is shared (these are waits, not timing assertions).
    bank = CanopenBank(
        world.axes, clock, interface="virtual", channel=channel, sdo_timeout_s=2.0, state_timeout_s=20.0
    )
    bank.enable()
    sender = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    return Rig(world, bank, clock, NotifierBarrier(bank.network, sender).wait, sender)


@pytest.fixture
def make_rig() -> Iterator[Callable[..., Rig]]:
    rigs: list[Rig] = []

    def make(**kw: object) -> Rig:
        rigs.append(_rig(**kw))
        return rigs[-1]

    yield make
    for r in rigs:
        r.bank.close()
        r.world.close()
        r.sender.shutdown()


def _wait_for(cond: Callable[[], bool], what: str, timeout_s: float = 10.0) -> None:
    """Wait for the master's notifier thread to have seen a frame (a wait, not a timing assertion)."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"never happened: {what}")
        time.sleep(0.002)


def _commands(rng: np.random.Generator, k: int) -> np.ndarray:
    # Multiples of 624 rpm (2 mm/s at the leg with 26:1 and 5 mm): exactly representable, no rounding.
    return rng.integers(-5, 6, size=(k, 6)) * 0.002


def _run(r: Rig, cmds: np.ndarray) -> np.ndarray:
    q = [r.world.true_joint_positions()]
    for c in cmds:
        r.bank.set_velocities(c)
        r.world.step(CYCLE)
        r.settle()
        q.append(r.world.true_joint_positions())
    return np.array(q)


def test_lockstep_joint_motion_equals_the_effects_model(make_rig: Callable[..., Rig]) -> None:
    specs = [
        EffectSpec("delay", None, 0.004),
        EffectSpec("lag", None, 0.02),
        EffectSpec("gain", 3, 0.95),
        EffectSpec("deadband", None, 0.0005),
        EffectSpec("backlash", 4, 0.0008),
    ]
    r = make_rig(effects=specs)
    cmds = _commands(np.random.default_rng(1), 60)
    q = _run(r, cmds)
    t = np.arange(len(cmds) + 1) * CYCLE
    expected = simulate_effects(specs, t, np.vstack([cmds, cmds[-1:]]))
    np.testing.assert_allclose(q - q[0], expected, atol=1e-12)
    assert r.world.t_s == pytest.approx(0.6)
    assert all(not reads for reads in r.world.forbidden_reads().values())


def test_same_seed_same_run_with_frame_loss(make_rig: Callable[..., Rig]) -> None:
    runs = []
    for _ in range(2):
        r = make_rig(seed=42, effects=[EffectSpec("lag", None, 0.01)])
        r.world.set_frame_loss(0.1, direction="in")
        q = _run(r, _commands(np.random.default_rng(2), 40))
        runs.append((q, r.world.simbus.stats.dropped_in))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1] > 0


def test_true_pose_follows_the_true_geometry(make_rig: Callable[..., Rig], real_data_dir: Path) -> None:
    r = make_rig(truth="real")
    _run(r, np.tile([0.002, -0.002, 0.004, 0.0, 0.002, -0.004], (20, 1)))
    T = r.world.true_pose()
    np.testing.assert_allclose(r.world.plant.truth.ikm(T), r.world.true_joint_positions(), atol=1e-9)
    assert np.max(np.abs(r.world.robot.ikm(T) - r.world.true_joint_positions())) > 5e-4


def test_injected_fault_reaches_the_master_and_stops_the_leg(make_rig: Callable[..., Rig]) -> None:
    r = make_rig()
    v = np.full(6, 0.004)
    _run(r, np.tile(v, (5, 1)))
    r.world.inject_fault(3, EMCY_GENERIC)
    r.world.step(0.05)  # fault reaction ramp (quick stop deceleration) and FAULT
    q_before = r.world.true_joint_positions()
    r.world.step(0.1)
    moved = r.world.true_joint_positions() - q_before
    assert moved[2] == 0.0 and np.all(moved[[0, 1, 3, 4, 5]] != 0.0)
    r.bank.halt()  # a SYNC: TPDOs carry the FAULT statusword
    r.world.step(CYCLE)
    _wait_for(lambda: r.bank.health().axes[2].state == "FAULT", "axis 3 reported in FAULT by its TPDO")
    h = r.bank.health().axes[2]
    assert h.state == "FAULT" and h.last_emcy is not None and h.last_emcy.code == EMCY_GENERIC


def test_hard_stop_at_speed_faults_with_motor_blocked(make_rig: Callable[..., Rig]) -> None:
    r = make_rig(stop_fault_speed_si=0.01)
    v = np.zeros(6)
    v[0] = 0.02  # to the upper stop at 20 mm/s
    hit = False
    for _ in range(300):
        r.bank.set_velocities(v)
        r.world.step(CYCLE)
        if r.world.stop_hits:
            hit = True
            break
    assert hit and r.world.stop_hits[0].actuator == 1
    assert r.world.drives[0].emcy_sent[-1][1] == EMCY_MOTOR_BLOCKED
    _wait_for(
        lambda: (e := r.bank.health().axes[0].last_emcy) is not None and e.code == EMCY_MOTOR_BLOCKED,
        "EMCY 0x7121 at the master",
    )


def test_slow_arrival_at_a_stop_only_pushes(make_rig: Callable[..., Rig]) -> None:
    robot = load_robot("gough_stewart")
    q0 = robot.ikm(robot.home_T)
    q0[0] = robot.joint_limits[0, 1] - 0.004  # 4 mm below the upper stop
    r = make_rig(stop_fault_speed_si=0.01, q0=q0)
    v = np.zeros(6)
    v[0] = 0.004
    for _ in range(200):
        r.bank.set_velocities(v)
        r.world.step(CYCLE)
    assert [h.actuator for h in r.world.stop_hits] == [1]
    d = r.world.drives[0]
    assert d.state.name == "OPERATION_ENABLED" and d.statusword & 0x0800  # internal limit active
    assert r.world.true_joint_positions()[0] == r.world.robot.joint_limits[0, 1]


def test_master_silence_stops_every_drive(make_rig: Callable[..., Rig]) -> None:
    r = make_rig()
    _run(r, np.tile(np.full(6, 0.004), (5, 1)))
    r.world.step(0.6)  # the controller hangs: no SYNC, no heartbeat (consumer time 300 ms)
    q = r.world.true_joint_positions()
    r.world.step(0.1)
    np.testing.assert_array_equal(r.world.true_joint_positions(), q)
    assert {d.state.name for d in r.world.drives} <= {"QUICK_STOP_ACTIVE", "SWITCH_ON_DISABLED"}


def test_one_drive_losing_its_heartbeat_is_seen_by_the_master(make_rig: Callable[..., Rig]) -> None:
    r = make_rig()
    _run(r, np.zeros((20, 6)))  # heartbeats at 100 and 200 ms
    r.world.set_heartbeat(2, False)
    _run(r, np.zeros((60, 6)))

    def ages() -> list[float | None]:
        return [a.heartbeat_age_s for a in r.bank.health().axes]

    # The clock stands still now; the master's notifier thread may still be working through the last
    # frames (it runs behind the world on a loaded machine): wait until it has seen them all.
    _wait_for(
        lambda: (
            (ages()[1] or 0) > 0.45
            and all(a is not None and a <= 0.11 for i, a in enumerate(ages()) if i != 1)
        ),
        "node 2's heartbeat stale (> 0.45 s) while the others stay fresh (≤ 0.11 s)",
    )


def test_frame_delay_acts_as_a_transport_delay(make_rig: Callable[..., Rig]) -> None:
    r = make_rig()
    r.world.set_frame_delay(3.0)
    cmds = _commands(np.random.default_rng(3), 30)
    q = _run(r, cmds)
    t = np.arange(len(cmds) + 1) * CYCLE
    expected = simulate_effects([EffectSpec("delay", None, 0.003)], t, np.vstack([cmds, cmds[-1:]]))
    np.testing.assert_allclose(q - q[0], expected, atol=1e-12)


def test_bus_off_quick_stops_and_recovers_with_emcy(make_rig: Callable[..., Rig]) -> None:
    r = make_rig()
    _run(r, np.tile(np.full(6, 0.004), (5, 1)))
    r.world.bus_off(0.2, node_id=4)
    r.world.step(0.1)
    assert r.world.drives[3].state.name in ("QUICK_STOP_ACTIVE", "SWITCH_ON_DISABLED")
    assert r.world.drives[0].state.name == "OPERATION_ENABLED"
    r.world.step(0.15)
    assert r.world.drives[3].emcy_sent[-1][1] == EMCY_BUS_OFF_RECOVERED
    _wait_for(
        lambda: (e := r.bank.health().axes[3].last_emcy) is not None and e.code == EMCY_BUS_OFF_RECOVERED,
        "EMCY 0x8140 at the master",
    )


@pytest.mark.parametrize(
    "drive_type", ["jointfree_sim", "maxon_epos4_50_15", "nanotec_c5e", "ros2_cia402_slave"]
)
def test_vendor_dictionaries_in_profile_velocity_with_their_ramps(
    make_rig: Callable[..., Rig], drive_type: str, real_data_dir: object
) -> None:
    """The production bank drives the shipped and the real vendor dictionaries (pv, ramps 0x6083 as the
    bank set them from the drive type's limits)."""
    r = make_rig(drive_type=drive_type)
    assert {d.mode for d in r.world.drives} == {3}
    v = np.array([0.004, -0.004, 0.002, 0.0, 0.0, 0.002])  # whole rpm at the motor: no rounding
    q0 = r.world.true_joint_positions()
    T = 1.0
    for _ in range(round(T / CYCLE)):
        r.bank.set_velocities(v)
        r.world.step(CYCLE)
    dq = r.world.true_joint_positions() - q0
    for j in (0, 1, 2, 5):
        d = r.world.drives[j]
        accel_raw = d.value(0x6083, 0, 0) or 0
        # A linear ramp to v loses v·t_ramp/2 of travel (t_ramp = |v|/a), exact to one 1 ms step.
        t_ramp = abs(v[j] * d.scaling.raw_per_joint_si) / accel_raw if accel_raw else 0.0
        expected = v[j] * (T - t_ramp / 2)
        assert dq[j] == pytest.approx(expected, abs=abs(v[j]) * 1e-3), (j, t_ramp)
    assert dq[3] == dq[4] == 0.0
    assert all(not reads for reads in r.world.forbidden_reads().values())


def test_default_world_uses_the_shipped_drive_type() -> None:
    world = HilWorld("gough_stewart", channel=f"hil-world-{next(_channels)}", pump_thread=False)
    try:
        assert {a.drive.name for a in world.axes} == {"jointfree_sim"}
        assert world.nodes == [1, 2, 3, 4, 5, 6]
    finally:
        world.close()


def _scripted_run(
    r: Rig,
) -> tuple[np.ndarray, list[tuple[float, str, int, bytes]], list[object], list[object]]:
    """Ramps, a leg into its hard stop at speed, then controller silence (heartbeat loss, quick stop)."""
    r.world.simbus.trace = []
    cmds = _commands(np.random.default_rng(5), 30)
    cmds[20:, 0] = 0.02  # leg 1 to its upper stop at 20 mm/s
    q = [_run(r, cmds)]
    for _ in range(300):
        if r.world.stop_hits:
            break
        r.bank.set_velocities(cmds[-1])
        r.world.step(CYCLE)
    r.world.step(0.5)  # no SYNC, no master heartbeat: consumer timeout on every drive
    q.append(r.world.true_joint_positions()[None, :])
    emcy = [d.emcy_sent for d in r.world.drives]
    return np.vstack(q), r.world.simbus.trace, emcy, [r.world.stop_hits]


def test_batched_quiet_steps_give_the_same_run_as_single_steps(make_rig: Callable[..., Rig]) -> None:
    # The shipped drive type runs profile velocity: its ramps span several plant steps between SYNCs.
    specs = [
        EffectSpec("delay", None, 0.0025),
        EffectSpec("lag", None, 0.01),
        EffectSpec("backlash", 4, 0.0008),
    ]
    runs: list[tuple[np.ndarray, list[Any], list[Any], list[Any]]] = []
    plant_steps = []
    for batch in (True, False):
        r = make_rig(drive_type="jointfree_sim", effects=specs)
        if not batch:
            r.world.MAX_BATCH_STEPS = 1  # every plant step on its own
        calls = [0]

        def counted(v: np.ndarray, _f: Any = r.world.plant.step, _calls: list[int] = calls) -> Any:
            _calls[0] += 1
            return _f(v)

        r.world.plant.step = counted
        runs.append(_scripted_run(r))
        plant_steps.append((calls[0], r.world.plant.t_s))
    (q_b, trace_b, emcy_b, hits_b), (q_s, trace_s, emcy_s, hits_s) = runs
    np.testing.assert_array_equal(q_b, q_s)
    assert trace_b == trace_s  # every frame, both ways, at the same virtual time with the same bytes
    assert emcy_b == emcy_s and hits_b == hits_s and hits_b[0]
    assert any(code == EMCY_MOTOR_BLOCKED for _t, code, _r in emcy_b[0])
    assert all(any(code == EMCY_HEARTBEAT for _t, code, _r in e) for e in emcy_b)
    (single_calls_b, t_b), (single_calls_s, t_s) = plant_steps
    assert t_b == t_s and single_calls_s == round(t_s / 1e-3)  # one call per step without batching
    assert single_calls_b < single_calls_s / 3  # most steps really were batched


def test_a_pump_thread_that_does_not_stop_is_kept_and_never_doubled(make_rig: Callable[..., Rig]) -> None:
    """stop_thread whose join times out keeps the thread: start() must not run a second pump beside
    it; once it has ended, stop/start work again."""
    import threading

    from jointfree.errors import BusError

    simbus = make_rig().world.simbus
    inside, release = threading.Event(), threading.Event()
    real_pump = simbus.pump

    def blocked_pump() -> int:
        inside.set()
        release.wait(30.0)  # a handler stuck in a pump (bounded, so a failing test cannot hang)
        return real_pump()

    simbus.stop_thread()
    simbus.pump = blocked_pump  # type: ignore[method-assign]
    simbus.start()
    assert inside.wait(10.0)
    simbus.stop_thread(join_timeout_s=0.01)
    assert simbus.thread_alive
    with pytest.raises(BusError, match="did not stop"):
        simbus.start()
    release.set()
    simbus.stop_thread(join_timeout_s=10.0)
    assert not simbus.thread_alive
    simbus.pump = real_pump  # type: ignore[method-assign]
    simbus.start()
    assert simbus.thread_alive
    simbus.stop_thread()
    assert not simbus.thread_alive


def test_after_the_pump_stops_the_lockstep_bank_refuses_calls_that_wait_for_answers(
    make_rig: Callable[..., Rig],
) -> None:
    from jointfree.control.runner import BLOCKING_BANK_CALLS, _refuse_blocking_calls
    from jointfree.errors import BusError

    r = make_rig()
    r.world.simbus.stop_thread()
    _refuse_blocking_calls(r.bank)
    for name in BLOCKING_BANK_CALLS:
        with pytest.raises(BusError, match=rf"{name}\(\) waits for the drives' answers"):
            getattr(r.bank, name)(*([0, 0x6041] if name == "sdo_read" else []))
    # what the loop does after enable only sends, and still works in lock-step
    r.bank.set_velocities(np.full(6, 0.002))
    r.world.step(CYCLE)
    r.bank.halt()
    r.world.step(CYCLE)
    assert all(a.state == "OPERATION_ENABLED" for a in r.bank.health().axes)
