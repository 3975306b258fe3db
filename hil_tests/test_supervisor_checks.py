"""The supervisor's checks one by one: each problem latches a stop with its reason, and a stop stays."""

from __future__ import annotations

import numpy as np
import pytest

from jointfree.config import Section
from jointfree.control.supervisor import (
    CommandCheck,
    StopDecision,
    Supervisor,
    SupervisorLimits,
    limits_from_section,
)
from jointfree.drivers.bank import AxisHealth, BankHealth, EmcyRecord
from jointfree.errors import ConfigError
from jointfree.vision.features import Measurement


def _limits(**kw: object) -> SupervisorLimits:
    base: dict[str, object] = dict(
        frame_timeout_s=0.05,
        max_joint_velocity=np.full(3, 0.01),
        joint_lower=np.full(3, 0.5),
        joint_upper=np.full(3, 0.7),
        joint_margin=np.full(3, 0.005),
        lookahead_s=0.04,
    )
    base.update(kw)
    return SupervisorLimits(**base)


def test_frame_timeout_trips_camera_stall_only_after_the_timeout() -> None:
    sup = Supervisor(_limits())
    sup.start(0.0)
    assert sup.check_frame(0.02, 0.02) is None
    assert sup.check_frame(None, 0.06) is None  # 40 ms since the last frame < 50 ms
    stop = sup.check_frame(None, 0.07)
    assert isinstance(stop, StopDecision) and stop.reason == "camera-stall" and stop.kind == "halt"


def test_stop_is_latched_the_first_reason_wins() -> None:
    sup = Supervisor(_limits())
    sup.start(0.0)
    first = sup.trip("tracking-lost", "x", 1.0)
    second = sup.trip("drive-fault", "y", 2.0)
    assert second is first and sup.stop is not None and sup.stop.reason == "tracking-lost"


def test_nan_features_and_lost_pattern_and_lost_legs() -> None:
    m = Measurement(0.0, cam_T_pattern=np.full((4, 4), np.nan))
    s = Supervisor(_limits())
    assert s.check_measurement(m, 0.0).reason == "nan-features"
    s = Supervisor(_limits(needs_pattern=True))
    assert s.check_measurement(Measurement(0.0), 0.0).reason == "tracking-lost"
    ev = np.ones((3, 2), bool)
    ev[1, 0] = False
    tolerant = Supervisor(_limits(max_lost_legs=1))
    assert tolerant.check_measurement(Measurement(0.0, edge_valid=ev), 0.0) is None
    strict = Supervisor(_limits(max_lost_legs=0))
    stop = strict.check_measurement(Measurement(0.0, edge_valid=ev), 0.0)
    assert stop is not None and stop.reason == "tracking-lost" and "leg(s) 2" in stop.message


def _health(**axis_kw: object) -> BankHealth:
    axes = [
        AxisHealth(axis=i, name=f"node {i + 1}", state="OPERATION_ENABLED", fault=False, heartbeat_age_s=0.01)
        for i in range(3)
    ]
    a = axes[1]
    axes[1] = AxisHealth(**{**a.__dict__, **axis_kw})
    return BankHealth(timestamp_s=1.0, axes=tuple(axes))


@pytest.mark.parametrize(
    ("kw", "reason"),
    [
        ({"fault": True, "state": "FAULT", "fault_code": 0x7300}, "drive-fault"),
        ({"last_emcy": EmcyRecord(code=0x8611, timestamp_s=0.5)}, "emcy"),
        ({"heartbeat_age_s": 0.8}, "heartbeat-loss"),
    ],
)
def test_drive_problems_quick_stop_every_drive(kw: dict[str, object], reason: str) -> None:
    sup = Supervisor(_limits(heartbeat_timeout_s=0.5))
    sup.start(0.0)
    assert sup.check_health(_health(), 1.0) is None
    stop = sup.check_health(_health(**kw), 1.0)
    assert (
        stop is not None and stop.reason == reason and stop.kind == "quick_stop" and "node 2" in stop.message
    )


def test_an_emcy_from_before_the_start_and_a_reset_emcy_are_not_faults() -> None:
    sup = Supervisor(_limits())
    sup.start(1.0)
    assert sup.check_health(_health(last_emcy=EmcyRecord(code=0x8611, timestamp_s=0.5)), 1.2) is None
    assert sup.check_health(_health(last_emcy=EmcyRecord(code=0x0000, timestamp_s=1.1)), 1.2) is None


def test_joint_limit_refused_before_the_limit_and_only_toward_it() -> None:
    sup = Supervisor(_limits())
    q = np.array([0.6, 0.6, 0.696])  # leg 3 is 4 mm from its upper limit: inside the 5 mm margin
    out = sup.filter_command(np.array([0.001, 0.0, -0.001]), q_est=q, cond=None, dt_s=0.02, now_s=0.0)
    assert isinstance(out, CommandCheck)  # moving away from the limit is fine
    stop = sup.filter_command(np.array([0.0, 0.0, 0.001]), q_est=q, cond=None, dt_s=0.02, now_s=0.1)
    assert isinstance(stop, StopDecision) and stop.reason == "joint-limit" and "leg 3" in stop.message
    # and a measured pose already beyond a limit stops at once
    sup2 = Supervisor(_limits())
    assert sup2.check_pose(None, np.array([0.6, 0.49, 0.6]), 0.0).reason == "joint-limit"


def test_velocity_limit_scales_the_whole_command_keeping_its_direction() -> None:
    sup = Supervisor(_limits())
    cmd = np.array([0.04, -0.02, 0.005])
    out = sup.filter_command(cmd, q_est=None, cond=None, dt_s=0.02, now_s=0.0)
    assert isinstance(out, CommandCheck)
    assert np.max(np.abs(out.qdot)) == pytest.approx(0.01)
    assert out.qdot / np.linalg.norm(out.qdot) == pytest.approx(cmd / np.linalg.norm(cmd))
    assert out.scale == pytest.approx(0.25) and "velocity limit" in out.events[0]


def test_acceleration_limit_scales_the_change() -> None:
    sup = Supervisor(_limits(max_joint_accel=np.full(3, 0.1)))
    sup.filter_command(np.zeros(3), q_est=None, cond=None, dt_s=0.02, now_s=0.0)
    out = sup.filter_command(np.array([0.01, 0.0, 0.0]), q_est=None, cond=None, dt_s=0.02, now_s=0.02)
    assert isinstance(out, CommandCheck) and out.qdot[0] == pytest.approx(0.002)


def test_approaching_a_singularity_slows_then_stops() -> None:
    sup = Supervisor(_limits(cond_slow=100.0, cond_stop=1000.0))
    cmd = np.array([0.005, 0.0, 0.0])
    speeds = []
    for cond in (50.0, 200.0, 550.0, 900.0):
        out = sup.filter_command(cmd, q_est=None, cond=cond, dt_s=0.02, now_s=0.0)
        assert isinstance(out, CommandCheck)
        speeds.append(out.qdot[0])
    assert speeds[0] == pytest.approx(0.005) and speeds[0] > speeds[1] > speeds[2] > speeds[3] > 0
    stop = sup.filter_command(cmd, q_est=None, cond=1200.0, dt_s=0.02, now_s=0.1)
    assert isinstance(stop, StopDecision) and stop.reason == "singularity"


def test_a_non_finite_command_is_never_passed_on() -> None:
    sup = Supervisor(_limits())
    stop = sup.filter_command(np.array([0.0, np.inf, 0.0]), q_est=None, cond=None, dt_s=0.02, now_s=0.0)
    assert isinstance(stop, StopDecision) and stop.reason == "nan-command"


def test_limits_from_a_config_table_and_its_errors() -> None:
    jl = np.array([[0.5, 0.7]] * 3)
    sec = Section(
        {"max_joint_velocity": [0.01, 0.02, 0.03], "cond_slow": 50.0, "cond_stop": 500.0},
        source="s.toml",
        path="limits",
    )
    lim = limits_from_section(
        sec, n=3, joint_limits=jl, frame_period_s=0.02, dof=3, needs_pattern=True, default_max_lost_legs=0
    )
    assert lim.max_joint_velocity.tolist() == [0.01, 0.02, 0.03] and lim.frame_timeout_s == pytest.approx(
        0.04
    )
    for bad, match in (
        ({"max_joint_velocty": 1.0}, "unknown key"),
        ({"max_joint_velocity": [1.0]}, "expected 3 numbers"),
        ({"cond_slow": 10.0, "cond_stop": 5.0}, "must be above cond_slow"),
        ({"workspace_lower": [0, 0, 0]}, "go together"),
    ):
        with pytest.raises(ConfigError, match=match):
            limits_from_section(
                Section(bad, source="s.toml", path="limits"),
                n=3,
                joint_limits=jl,
                frame_period_s=0.02,
                dof=3,
                needs_pattern=False,
                default_max_lost_legs=0,
            )
