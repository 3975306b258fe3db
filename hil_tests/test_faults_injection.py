"""Issue 10 fault injection on the simulator: every fault stops the loop (or, where the law can, it goes
on), fast, on the virtual clock; after the stop only zero or quick-stop commands reach the bus; the
session is complete up to the fault and `jointfree report` reads it.

Latency is measured on the virtual clock from the fault to the first stop command on the bus (the
session's can.log). Camera at 30 fps (period 33.3 ms), drives' heartbeat every 100 ms, supervisor
heartbeat timeout 350 ms."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from jointfree.cli.report import session_summary
from jointfree.control.runner import FaultSpec, SimConfig, motion_frames_after, run_sim
from jointfree.control.session import read_session
from jointfree.robots import load_robot

PERIOD = 1.0 / 30.0
PLANT_STEP = 0.001  # the loop's cycles fall on whole plant steps (1 ms) at or after each frame
T_FAULT = 0.6


def _run(tmp_path: Path, *specs: str, **kw: Any) -> tuple[dict[str, Any], Any, int]:
    cfg = SimConfig(
        camera="geometric",
        duration_s=kw.pop("duration_s", 2.0),
        inject=[FaultSpec.parse(s) for s in specs],
        **kw,
    )
    out = run_sim(cfg, session_dir=tmp_path / "s")
    return out.summary, read_session(tmp_path / "s"), out.exit_code


def _check_stopped_cleanly(s: dict[str, Any], session: Any, n: int = 6) -> list[Any]:
    """Common to every stop: exit 1, a stop command on the bus, only zeros after it, a readable log."""
    msgs = list(session.can_messages())
    assert s["stop_time_s"] is not None
    assert not motion_frames_after(msgs, range(1, n + 1), s["stop_time_s"])
    # complete up to the fault: one cycle per frame from the start to the stop, none missing
    running = [c for c in session.cycles if c["state"] == "running"]
    ts = np.array([c["t"] for c in running])
    assert ts[0] < 0.05 and np.all(np.diff(ts) < 1.5 * PERIOD)
    t_fault = s["fault_time_s"] if s["fault_time_s"] is not None else s["stop_decision_time_s"]
    assert ts[-1] >= t_fault - PERIOD - 1e-9
    rep = session_summary(session)
    assert rep["complete"] and rep["stop_reason"] == s["stop_reason"]
    return msgs


def test_camera_stall_halts_within_one_control_plus_one_frame_period(tmp_path: Path) -> None:
    s, session, code = _run(tmp_path, f"camera-stall@{T_FAULT}")
    assert code == 1 and s["stop_reason"] == "camera-stall" and s["stop_kind"] == "halt"
    assert s["fault_time_s"] == pytest.approx(T_FAULT)
    assert 0 < s["stop_latency_s"] <= 2 * PERIOD + 1e-9
    _check_stopped_cleanly(s, session)


def test_lost_pattern_halts_pose_servoing_after_one_bridged_frame(tmp_path: Path) -> None:
    """One frame without the pattern is bridged (nothing new is sent, like a late frame); the second
    one halts: within the frame timeout (2 periods)."""
    s, session, code = _run(tmp_path, f"tracking-lost@{T_FAULT}:pattern")
    assert code == 1 and s["stop_reason"] == "tracking-lost" and "pattern" in s["stop_message"]
    assert PERIOD - 1e-9 <= s["stop_latency_s"] <= 2 * PERIOD + PLANT_STEP + 1e-9
    bridged = [c for c in session.cycles if c["state"] == "running" and c["qdot_cmd"] is None]
    assert len(bridged) == 1 and any("bridged" in e for e in bridged[0]["events"])
    _check_stopped_cleanly(s, session)


def test_a_lost_leg_is_tolerated_where_the_law_has_redundant_legs(tmp_path: Path) -> None:
    """Hexapod leg-edge servoing: 6 legs, any 5 still give the interaction matrix full rank → it goes on."""
    s, session, code = _run(tmp_path, f"tracking-lost@{T_FAULT}:2", law="leg-edge", duration_s=5.0)
    assert code == 0 and s["converged"] and s["stop_reason"] == "converged"
    after = [c for c in session.cycles if c["state"] == "running" and c["frame_t"] >= T_FAULT]
    assert after and all(c["lost_legs"] == [2] for c in after)  # it really ran without leg 2
    assert s["final_position_error_m"] < 2e-3


def test_a_lost_leg_halts_where_the_law_has_no_redundant_leg(tmp_path: Path) -> None:
    """Five-bar leg-direction servoing: 2 legs for 2 DOF, losing one leaves the law rank deficient → halt."""
    s, session, code = _run(tmp_path, f"tracking-lost@{T_FAULT}:1", robot="five_bar", law="leg-direction")
    assert code == 1 and s["stop_reason"] == "tracking-lost" and "leg(s) 1" in s["stop_message"]
    assert 0 <= s["stop_latency_s"] <= 2 * PERIOD + PLANT_STEP + 1e-9
    _check_stopped_cleanly(s, session, n=2)


def test_nan_features_halt_and_never_reach_a_drive(tmp_path: Path) -> None:
    s, session, code = _run(tmp_path, f"nan-features@{T_FAULT}")
    assert code == 1 and s["stop_reason"] == "nan-features"
    assert 0 <= s["stop_latency_s"] <= PERIOD + 1e-9
    cmds = np.array([c["qdot_cmd"] for c in session.cycles])
    assert np.all(np.isfinite(cmds))
    _check_stopped_cleanly(s, session)


@pytest.mark.parametrize(
    ("kind", "reasons"), [("drive-fault", {"drive-fault"}), ("emcy", {"emcy", "drive-fault"})]
)
def test_a_fault_on_one_drive_quick_stops_every_drive(tmp_path: Path, kind: str, reasons: set[str]) -> None:
    s, session, code = _run(tmp_path, f"{kind}@{T_FAULT}:3")
    assert code == 1 and s["stop_reason"] in reasons and s["stop_kind"] == "quick_stop"
    assert "node 3" in s["stop_message"]
    assert 0 < s["stop_latency_s"] <= PERIOD + PLANT_STEP + 1e-9
    msgs = _check_stopped_cleanly(s, session)
    quick = {
        m.arbitration_id - 0x200
        for m in msgs
        if 0x201 <= m.arbitration_id <= 0x206
        and m.timestamp >= s["stop_time_s"]
        and (m.data[0] & 0x86) == 0x02
    }
    assert quick == {1, 2, 3, 4, 5, 6}  # CiA 402 quick-stop controlword to every drive
    assert all(st != "OPERATION_ENABLED" for st in s["drive_states_at_end"])


def test_heartbeat_loss_of_one_drive_stops_every_drive(tmp_path: Path) -> None:
    s, session, code = _run(tmp_path, f"heartbeat-loss@{T_FAULT}:2")
    assert code == 1 and s["stop_reason"] == "heartbeat-loss" and "node 2" in s["stop_message"]
    # the last heartbeat came ≤ 100 ms before the fault; detected once older than 350 ms, at a frame
    assert 0.25 - 1e-9 <= s["stop_latency_s"] <= 0.35 + PERIOD + 1e-9
    _check_stopped_cleanly(s, session)
    assert all(st != "OPERATION_ENABLED" for st in s["drive_states_at_end"])


def test_can_frame_delay_keeps_converging(tmp_path: Path) -> None:
    s, _, code = _run(tmp_path, "can-delay@0:5", duration_s=4.0)
    assert code == 0 and s["converged"] and s["final_position_error_m"] < 1e-3


def test_can_frame_loss_converges_or_stops_with_a_reason(tmp_path: Path) -> None:
    s, session, code = _run(tmp_path, "can-loss@0:10", duration_s=4.0, seed=1)
    if code == 0:
        assert s["converged"]
    else:
        assert s["stop_reason"] in {"heartbeat-loss", "emcy", "drive-fault"} and s["stop_message"]
        _check_stopped_cleanly(s, session)


def test_bus_off_stops_and_reports(tmp_path: Path) -> None:
    s, session, code = _run(tmp_path, f"bus-off@{T_FAULT}")
    assert code == 1 and s["stop_reason"] == "bus-off" and "bus-off" in s["stop_message"]
    # nothing can be sent on a bus that is off: the loop detects it at its next command, and the
    # drives stop on their own (their communication-error reaction, 0x6007 → quick stop)
    assert s["stop_decision_time_s"] - T_FAULT <= PERIOD + PLANT_STEP + 1e-9
    assert s["stop_time_s"] is None and "BusError" in s["stop_error"]
    assert all(st != "OPERATION_ENABLED" for st in s["drive_states_at_end"])
    assert session_summary(session)["complete"]


def test_a_leg_driven_toward_its_limit_is_refused_before_the_limit(tmp_path: Path) -> None:
    robot = load_robot("gough_stewart")
    hi = float(robot.joint_limits[0, 1])
    # a target with every leg 1.5 mm below its upper limit…
    target = robot.components(robot.fkm(np.full(robot.n_legs, hi - 0.0015), robot.home_T))
    q_t = robot.ikm(robot.pose(target))
    assert np.all(q_t < hi) and np.all(q_t > hi - 0.003)
    s, session, code = _run(tmp_path, target=target, limits={"joint_margin": 0.003}, duration_s=4.0)
    # …inside the 3 mm margin: the supervisor refuses to drive a leg further toward its limit
    assert code == 1 and s["stop_reason"] == "joint-limit" and "refused before the limit" in s["stop_message"]
    true_q = np.array(
        [robot.ikm(robot.pose(robot.components(_pose44(c["true_pose"])))) for c in session.cycles]
    )
    assert np.max(true_q) < hi  # the limit was never reached
    _check_stopped_cleanly(s, session)


def _pose44(six: list[float]) -> np.ndarray:
    from jointfree.control.kinematics.base import pose_from_rotvec

    return pose_from_rotvec(np.asarray(six[:3]), np.asarray(six[3:]))


def test_commands_beyond_the_velocity_limit_are_scaled_keeping_their_direction(tmp_path: Path) -> None:
    s, session, _ = _run(tmp_path, gain=20.0, limits={"max_joint_velocity": 0.005}, duration_s=3.0)
    assert s["min_command_scale"] < 0.5
    rows = [c for c in session.cycles if c["state"] == "running" and c["qdot_law"] is not None]
    cmd = np.array([c["qdot_cmd"] for c in rows])
    law = np.array([c["qdot_law"] for c in rows])
    assert np.max(np.abs(cmd)) <= 0.005 + 1e-12
    scaled = np.max(np.abs(law), axis=1) > 0.005
    assert scaled.sum() > 5
    cos = np.sum(cmd[scaled] * law[scaled], axis=1) / (
        np.linalg.norm(cmd[scaled], axis=1) * np.linalg.norm(law[scaled], axis=1)
    )
    assert np.all(cos > 1 - 1e-9)


def test_approaching_a_controller_singularity_slows_then_stops(tmp_path: Path) -> None:
    """Five-bar leg-direction servoing toward (0.104, 0.036) m crosses its hidden robot's singularity
    (paper 003 §5.2): the conditioning monitor slows the command down, then stops with a reason."""
    s, session, code = _run(
        tmp_path,
        robot="five_bar",
        law="leg-direction",
        start=[0.0, 0.196],
        target=[0.104, 0.036],
        duration_s=6.0,
    )
    assert code == 1 and s["stop_reason"] == "singularity", s
    slowed = [c for c in session.cycles if any("slowed" in e for e in c.get("events", []))]
    assert slowed and slowed[0]["t"] < s["stop_decision_time_s"]
    conds = [c["cond_law"] for c in session.cycles if c.get("cond_law") is not None]
    assert max(conds) > 200  # the law's monitor slows from cond 200 and stops at 2000
