"""Issue 9 "Beyond", closed loop: the effects that diagnosis IDENTIFIES (generate → CSV → diagnose), fed
back as command compensation through the kinematic loop's command filter, improve the final accuracy
of reproduction a (hexapod pose servoing, pose noise 0.5 mm / 1 mrad) against a plant with the TRUE
effects; a clean plant yields nothing to compensate and the same result."""

from __future__ import annotations

import numpy as np
import pytest

from jointfree.control.diagnosis import closed_loop_gain as clg
from jointfree.control.diagnosis.compensation import Compensator
from jointfree.robots import load_robot
from jointfree.sim_backends.effects import EffectSpec

REP_A_PLANT = "db 7 mm/s + bl 0.8 mm leg 4"
BACKLASH_PLANT = "backlash 0.8 mm leg 4"
SERVO_S = 8.0  # λ = 3 leaves e^(−24) of the 94 mm start: converged, the rest is the plant's and the noise's


@pytest.fixture(scope="module")
def hexapod():
    return load_robot("gough_stewart")


@pytest.fixture(scope="module")
def identified(hexapod):
    return clg.identify(hexapod, clg.PLANTS[REP_A_PLANT], duration_s=15.0)


def test_diagnosis_identifies_the_plant_that_compensation_will_use(identified):
    got = {(s.type, s.actuator): s.value for s in identified}
    assert set(got) == {("deadband", None), ("backlash", 4)}
    assert got[("deadband", None)] == pytest.approx(0.007, rel=0.2)
    assert got[("backlash", 4)] == pytest.approx(0.0008, rel=0.2)


def test_compensation_cuts_the_friction_stall_at_lambda_3(hexapod, identified):
    truth = clg.PLANTS[REP_A_PLANT]
    p0, r0 = clg.servo_final_errors(hexapod, truth, None, gain=3.0, seed=0, duration_s=SERVO_S)
    p1, r1 = clg.servo_final_errors(hexapod, truth, identified, gain=3.0, seed=0, duration_s=SERVO_S)
    # measured (seeds 0–2, 10 s): 1.6 mm → 0.1 mm, 2.2 → 0.5 mrad; required: at least 70 % / 50 % less
    assert p0 > 1e-3, p0  # the stall is there without compensation
    assert p1 < 0.3 * p0, (p0, p1)
    assert r1 < 0.5 * r0, (r0, r1)


@pytest.fixture(scope="module")
def identified_backlash(hexapod):
    return clg.identify(hexapod, clg.PLANTS[BACKLASH_PLANT], duration_s=15.0)


@pytest.mark.parametrize("gain", [3.0, 8.0])
def test_compensation_cuts_the_backlash_orientation_error(hexapod, identified_backlash, gain):
    assert [(s.type, s.actuator) for s in identified_backlash] == [("backlash", 4)]
    truth = clg.PLANTS[BACKLASH_PLANT]
    p0, r0 = clg.servo_final_errors(hexapod, truth, None, gain=gain, seed=0, duration_s=SERVO_S)
    p1, r1 = clg.servo_final_errors(
        hexapod, truth, identified_backlash, gain=gain, seed=0, duration_s=SERVO_S
    )
    # measured (seeds 0–2, 10 s): 0.45 → 0.20 mrad (λ = 3), 0.79 → 0.38 mrad (λ = 8); required ≥ 30 % less.
    # Position is at the noise floor either way (0.10 / 0.17 mm): no worse than 0.05 mm.
    assert r1 < 0.7 * r0, (r0, r1)
    assert p1 < p0 + 5e-5, (p0, p1)


def test_clean_plant_identifies_nothing_and_compensation_changes_nothing(hexapod):
    found = clg.identify(hexapod, [], duration_s=15.0)
    assert found == []
    assert Compensator(found, hexapod.n_legs, 0.01).step(np.full(6, 1e-3)).tolist() == [1e-3] * 6
    without = clg.servo_final_errors(hexapod, [], None, gain=8.0, seed=1, duration_s=SERVO_S)
    with_ = clg.servo_final_errors(hexapod, [], found, gain=8.0, seed=1, duration_s=SERVO_S)
    assert with_ == without


def test_a_reversal_before_the_play_is_crossed_owes_only_what_was_crossed():
    # 1 mm play, centred at the start; extra speed capped at 1 mm / 40 ms = 25 mm/s, 10 ms periods.
    comp = Compensator([EffectSpec("backlash", 1, 0.001)], 1, 0.01, take_up_s=0.04)
    first = comp.step(np.array([1e-3]))[0]
    crossed = (first - 1e-3) * 0.01  # of the 0.5 mm to cross before the output moves up
    assert crossed == pytest.approx(0.00025)
    back = [comp.step(np.array([-1e-3]))[0] for _ in range(10)]
    extra_m = sum((-1e-3 - v) * 0.01 for v in back)
    # back over what was crossed, then the half play on the other side — not a full 1 mm
    assert extra_m == pytest.approx(crossed + 0.0005)
