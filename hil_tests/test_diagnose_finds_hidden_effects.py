"""Issue 9's required tests: an effect hidden in a generated hexapod session is named exactly — type,
actuator (or all), value within 20 %, held-out gain ≥ 50 % — a clean session names nothing, and two
effects at once are both found.

The generator (``jointfree.control.diagnosis.generator``) draws the effect from the seed (delay
10–80 ms, lag 20–100 ms, gain 0.9–1.1 outside ±3 %, deadband 0.5–3 mm/s, backlash 0.2–1.5 mm; one
actuator or all), runs the commands through the simulator's effects at 1 kHz, takes the true pose by
FK, adds camera noise (0.1 mm, 0.5 mrad), runs commands at 200 Hz and the camera at 100 Hz with a
random phase, and writes the lab CSV that is read back here. The criteria are
``confusion.judge``: the same ones that produce the confusion matrix of the README.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jointfree.control.diagnosis.confusion import hidden_effects, judge, run_trial
from jointfree.control.diagnosis.csv_input import read_diagnosis_csv
from jointfree.control.diagnosis.generator import Session, generate_session, write_csv
from jointfree.control.diagnosis.report import diagnose
from jointfree.control.kinematics.base import pose_from_rotvec
from jointfree.robots import load_robot
from jointfree.sim_backends.effects import EffectSpec

SINGLE_SEEDS = range(16)
DOUBLE_SEEDS = range(5)
CLEAN_SEEDS = range(3)


@pytest.fixture(scope="module")
def hexapod():
    return load_robot("gough_stewart")


def test_the_seeds_cover_every_effect_type_and_both_scopes():
    hidden = [hidden_effects("single", s, 6)[0] for s in SINGLE_SEEDS]
    assert {h.type for h in hidden} == {"delay", "lag", "gain", "deadband", "backlash"}
    assert any(h.actuator is None for h in hidden) and any(h.actuator is not None for h in hidden)


@pytest.mark.parametrize("seed", SINGLE_SEEDS)
def test_one_hidden_effect_is_named_with_actuator_value_and_gain(seed, hexapod):
    trial, dg = run_trial(seed, "single", hexapod)
    assert trial.ok, f"{trial.hidden}: {trial.why}; named {trial.found}"
    # The reported interval contains the reported value, in the type's SI unit.
    h = trial.hidden[0]
    e = dg.effects[0]
    lo, hi = e["ci95"]
    assert lo <= e["value"] <= hi
    assert e["unit"] == {"delay": "s", "lag": "s", "gain": "1", "deadband": "m/s", "backlash": "m"}[h.type]


@pytest.mark.parametrize("seed", CLEAN_SEEDS)
def test_a_clean_session_names_no_effect(seed, hexapod):
    trial, dg = run_trial(seed, "clean", hexapod)
    assert trial.found == [], trial.found
    assert dg.gain == 0.0
    assert "nothing above the camera noise" in dg.unexplained


@pytest.mark.parametrize("seed", DOUBLE_SEEDS)
def test_two_hidden_effects_are_both_found(seed, hexapod):
    trial, _ = run_trial(seed, "double", hexapod)
    assert len(trial.hidden) == 2
    assert trial.ok, f"{trial.hidden}: {trial.why}; named {trial.found}"


@pytest.mark.parametrize(
    "hidden",
    [
        [EffectSpec("saturation", 2, 0.02)],
        [EffectSpec("deadband", 3, 0.001), EffectSpec("backlash", 3, 0.0005)],
    ],
    ids=["saturation", "two-on-one-actuator"],
)
def test_saturation_and_two_effects_on_one_actuator(hidden, hexapod, tmp_path):
    s = generate_session(hexapod, hidden, np.random.default_rng(4), duration_s=25)
    dg = diagnose(read_diagnosis_csv(write_csv(s, tmp_path / "s.csv")), hexapod)
    ok, why = judge(hidden, dg)
    assert ok, f"{why}; named {dg.effects}"


def test_a_disturbance_outside_the_vocabulary_is_not_named_but_said_unexplained(hexapod, tmp_path):
    """A 0.4 mm, 0.8 Hz oscillation of leg 3 (no effect type makes that): nothing named, actuator 3
    reported above the noise."""
    s = generate_session(hexapod, [], np.random.default_rng(8), duration_s=25, sigma_t_m=0.0, sigma_r_rad=0.0)
    rng = np.random.default_rng(1)
    poses = []
    T = hexapod.home_T
    for t, p in zip(s.t_pose_s, s.true_pose):
        q = hexapod.ikm(pose_from_rotvec(p[:3], p[3:]))
        q[2] += 0.0004 * np.sin(2 * np.pi * 0.8 * t)
        T = hexapod.fkm(q, T)
        R = Rotation.from_matrix(T[:3, :3]) * Rotation.from_rotvec(rng.normal(0.0, 5e-4, 3))
        poses.append(np.concatenate([T[:3, 3] + rng.normal(0.0, 1e-4, 3), R.as_rotvec()]))
    disturbed = Session(s.t_cmd_s, s.qdot_cmd, s.t_pose_s, np.array(poses), s.true_pose, [])
    dg = diagnose(read_diagnosis_csv(write_csv(disturbed, tmp_path / "d.csv")), hexapod)
    assert dg.effects == []
    assert "actuator 3" in dg.unexplained
    above = {p["actuator"]: p["unexplained_above_noise_m"] for p in dg.per_actuator}
    assert above[3] > 0.2e-3
    assert all(above[j] < 0.06e-3 for j in above if j != 3)
