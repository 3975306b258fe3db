"""Paper 003 (five-bar, PRRRP): leg directions vs Plücker lines, re-measured with 1 px rounding."""

from __future__ import annotations

import numpy as np
import pytest

from jointfree.control import reproductions as rep


@pytest.fixture(scope="module")
def table() -> list[tuple[rep.Run, rep.Run]]:
    # The worst of five starts 0.5 mm apart: one start's leg-direction error is a sample of chatter
    # (a last-bit change of the arithmetic moved target 4 from 15 mm to 0.2 mm); the line-based runs
    # must reach every target from every start.
    return rep.five_bar_table_worst()


def _err(run: rep.Run, target: tuple[float, float]) -> float:
    return float(np.linalg.norm(run.final_pose[:2, 3] - np.asarray(target)))


def test_line_based_servoing_reaches_every_table_1_target_within_2_mm(
    table: list[tuple[rep.Run, rep.Run]],
) -> None:
    for (_, line), target in zip(table, rep.FIVE_BAR_TARGETS):
        assert line.trace.stop_reason is None, line.trace.stop_message
        assert _err(line, target) <= 0.002


def test_leg_direction_servoing_is_less_accurate_near_its_hidden_singularity(
    table: list[tuple[rep.Run, rep.Run]],
) -> None:
    e1 = [_err(d, t) for (d, _), t in zip(table, rep.FIVE_BAR_TARGETS)]
    e2 = [_err(line, t) for (_, line), t in zip(table, rep.FIVE_BAR_TARGETS)]
    assert all(a > b for a, b in zip(e1, e2))
    assert sum(a > 0.004 for a in e1) >= 3  # paper 003 Table 1: 16–47 mm


def test_crossing_the_hidden_robot_singularity() -> None:
    runs = rep.five_bar_crossing()
    target = rep.FIVE_BAR_CROSSING_TARGET
    assert _err(runs["leg-direction, bare"], target) > 0.02  # does not reach the target
    stopped = runs["leg-direction, monitor+limit"]
    # Stopped at the hidden singularity: by the conditioning monitor, or — when the chatter carries the
    # pose estimate past the model's reach before cond(N) crosses its threshold — as a kinematics stop;
    # either way cond(N) was climbing through the hundreds (measured 487 and 575).
    assert stopped.trace.stop_reason in ("controller_singularity", "kinematics"), stopped.trace.stop_message
    assert np.nanmax(np.asarray(stopped.trace.cond_interaction, dtype=float)) > 300
    assert _err(stopped, target) > 0.02
    for key in ("line, bare", "line, monitor+limit"):
        assert runs[key].trace.stop_reason is None
        assert _err(runs[key], target) <= 0.002


def test_prrrp_refuses_leg_directions_and_servos_lines() -> None:
    refusal, run = rep.prrrp()
    assert "law leg-direction" in refusal and "cannot control" in refusal
    assert run.trace.stop_reason is None
    assert _err(run, rep.PRRRP_TARGET) <= 0.002
