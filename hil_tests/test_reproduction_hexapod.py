"""Paper 000 §5.3 (pose servoing) and paper 001 Fig. 15 (leg edges) on the hexapod, re-measured.

Kinematic closed loop with pose noise 0.5 mm / 1 mrad and an actuator deadband (friction); see
jointfree.control.reproductions for the setup and for what is taken from the paper.
"""

from __future__ import annotations

import numpy as np
import pytest

from jointfree.control import reproductions as rep


@pytest.fixture(scope="module")
def pose_runs() -> dict[str, rep.Run]:
    runs = rep.hexapod_pose_servo(duration_s=8.0, only=("λ=3", "λ=8", "adaptive+limit (ours)"))
    return {r.label: r for r in runs}


def test_start_is_paper_000_table_1_distance_from_the_target(pose_runs: dict[str, rep.Run]) -> None:
    r = pose_runs["λ=3"]
    d_t, d_r = rep.pose_distance(r.base_T_start, r.base_T_target)
    assert d_t == pytest.approx(0.0942, abs=0.0005) and d_r == pytest.approx(0.312, abs=0.002)


def test_lambda_3_converges_to_the_paper_s_accuracy(pose_runs: dict[str, rep.Run]) -> None:
    p, o = pose_runs["λ=3"].final_errors
    assert p < 0.003 and o < 0.010  # paper 000 Table 1: 1.7 mm, 8 mrad


def test_lambda_8_is_at_least_as_accurate_as_the_paper(pose_runs: dict[str, rep.Run]) -> None:
    p, o = pose_runs["λ=8"].final_errors
    assert p <= 0.0006 and o <= 0.003  # paper 000 Fig. 8: 0.6 mm, 3 mrad


def test_ours_reaches_lambda_8_accuracy_without_overshoot_within_the_speed_limit(
    pose_runs: dict[str, rep.Run],
) -> None:
    r = pose_runs["adaptive+limit (ours)"]
    p, o = r.final_errors
    assert p <= 0.0006 and o <= 0.003
    assert np.max(np.abs(r.trace.qdot)) <= 0.1 + 1e-12
    quiet = r.extra["noise_free"]
    assert quiet.trace.overshoot_m(quiet.base_T_start, quiet.base_T_target) < 5e-5
    assert r.time_to(0.1) < 1.5


def test_the_path_is_a_screw(pose_runs: dict[str, rep.Run]) -> None:
    # translation and rotation decoupled (paper 000 Fig. 6): the platform stays within a few mm of
    # the ideal decoupled screw over a 94 mm path, friction included
    for r in pose_runs.values():
        assert r.extra["noise_free"].screw_path_deviation_m() < 0.003
        assert r.screw_path_deviation_m() < 0.004


def test_hexapod_leg_edge_servoing_converges_from_a_large_displacement() -> None:
    r = rep.hexapod_leg_edge(duration_s=3.0)
    assert r.trace.stop_reason is None, r.trace.stop_message
    p, o = r.final_errors
    assert p < 0.0005 and o < 0.002


def test_whole_command_limit_keeps_the_screw_where_saturating_drives_bend_it() -> None:
    runs = {r.label: r for r in rep.hexapod_pose_servo_shipped_effects(duration_s=6.0)}
    for lam in ("λ=3", "λ=8"):
        bent, kept = runs[lam].screw_path_deviation_m(), runs[f"{lam}, limit"].screw_path_deviation_m()
        assert kept < 0.5 * bent
        assert runs[f"{lam}, limit"].final_errors[0] < 0.001
