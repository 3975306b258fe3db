"""Feeding the identified model back into the command (issue 9, "Beyond", command side): against a
plant with the effect (the simulator's own effects), the compensated commands move the joints as
asked; the delay that no velocity command can undo is left alone and said."""

from __future__ import annotations

import numpy as np
import pytest

from jointfree.control.diagnosis.compensation import Compensator, open_loop_error
from jointfree.control.diagnosis.csv_input import read_diagnosis_csv
from jointfree.control.diagnosis.generator import excitation, generate_session, write_csv
from jointfree.control.diagnosis.report import diagnose
from jointfree.robots import load_robot
from jointfree.sim_backends.effects import EffectSpec, simulate_effects


@pytest.fixture(scope="module")
def hexapod():
    return load_robot("gough_stewart")


@pytest.fixture(scope="module")
def commands(hexapod):
    return excitation(hexapod, np.random.default_rng(0), 30.0, 50.0)


@pytest.mark.parametrize(
    ("specs", "left"),
    [
        ([EffectSpec("deadband", None, 0.002)], 0.02),
        ([EffectSpec("gain", None, 0.93)], 0.02),
        ([EffectSpec("backlash", None, 0.001)], 0.2),
    ],
    ids=["deadband", "gain", "backlash"],
)
def test_compensation_removes_most_of_the_open_loop_error(specs, left, commands):
    t, c = commands
    before = open_loop_error(specs, t, c, compensate=False)
    after = open_loop_error(specs, t, c, compensate=True)
    assert before > 3e-4
    assert after < left * before, (before, after)


def test_no_effect_means_the_commands_are_untouched(commands):
    t, c = commands
    comp = Compensator([], c.shape[1], float(t[1] - t[0]))
    sent = np.vstack([comp.step(row) for row in c])
    assert np.array_equal(sent, c)


def test_delay_is_not_compensated_in_the_command_and_is_said():
    comp = Compensator([EffectSpec("delay", None, 0.02), EffectSpec("deadband", 1, 0.001)], 2, 0.02)
    assert [s.type for s in comp.ignored] == ["delay"]
    assert np.array_equal(comp.step(np.zeros(2)), np.zeros(2))  # a halt stays a halt


def test_identified_effects_fed_back_cut_the_error_against_the_true_plant(hexapod, commands, tmp_path):
    truth = [EffectSpec("deadband", 3, 0.0015), EffectSpec("backlash", 3, 0.0008)]
    s = generate_session(hexapod, truth, np.random.default_rng(2), duration_s=25)
    dg = diagnose(read_diagnosis_csv(write_csv(s, tmp_path / "s.csv")), hexapod)
    identified = dg.specs()
    assert {(x.type, x.actuator) for x in identified} == {("deadband", 3), ("backlash", 3)}
    t, c = commands
    before = open_loop_error(truth, t, c, compensate=False)
    comp = Compensator(identified, c.shape[1], float(t[1] - t[0]))
    sent = np.vstack([comp.step(row) for row in c])
    # The plant is the truth; the compensator only knows what diagnosis identified.
    q = simulate_effects(truth, t, sent, dt_s=1e-3)
    asked = np.vstack([np.zeros((1, c.shape[1])), np.cumsum(c[:-1] * np.diff(t)[:, None], axis=0)])
    err = q - asked
    window = np.floor((t - t[0]) / 2.0).astype(int)
    for w in np.unique(window):
        err[window == w] -= err[window == w].mean(axis=0)
    after = float(np.sqrt(np.mean(err**2)))
    assert after < 0.3 * before, (before, after)
