"""Each actuator effect reproduces its definition; stepwise and batch agree; files round-trip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from jointfree.config import configs_dir
from jointfree.errors import ConfigError
from jointfree.sim_backends.effects import (
    EFFECT_TYPES,
    ActuatorEffects,
    EffectSpec,
    load_effects,
    simulate_effects,
    write_effects,
)

DT = 1e-3


def _run_stepwise(specs: list[EffectSpec], cmd: np.ndarray, dt: float = DT) -> np.ndarray:
    """Joint displacement at step boundaries (k, n) from a stepwise run of cmd[0..k-2]."""
    k, n = cmd.shape
    fx = ActuatorEffects(specs, n, dt)
    q = np.zeros((k, n))
    for i in range(k - 1):
        q[i + 1] = q[i] + fx.step(cmd[i]) * dt
    return q


def _triangle_cmd(k: int, period_steps: int, speed: float) -> np.ndarray:
    """Velocity ±speed switching every half period: a triangle in motor position."""
    i = np.arange(k)
    return np.where((i // (period_steps // 2)) % 2 == 0, speed, -speed)


def test_no_effect_is_pure_integration() -> None:
    t = np.arange(500) * DT
    cmd = np.column_stack([np.sin(t * 7.0), np.cos(t * 3.0)])
    q = simulate_effects([], t, cmd)
    expected = np.vstack([[0.0, 0.0], np.cumsum(cmd[:-1] * DT, axis=0)])
    np.testing.assert_allclose(q, expected, atol=1e-15)


def test_delay_shifts_the_command_integer_and_fractional() -> None:
    t = np.arange(300) * DT
    c = np.zeros(300)
    c[50:] = 0.01  # step at 50 ms
    for d in (0.020, 0.0205):
        q = simulate_effects([EffectSpec("delay", None, d)], t, c[:, None])[:, 0]
        # v(t) = c(t − d): displacement at t = 0.01·max(t − 0.05 − d, 0)
        exact = 0.01 * np.maximum(t - 0.050 - d, 0.0)
        np.testing.assert_allclose(q, exact, atol=1e-12)


def test_lag_is_the_first_order_step_response() -> None:
    tau = 0.05
    t = np.arange(400) * DT
    q = simulate_effects([EffectSpec("lag", 1, tau)], t, np.full((400, 1), 0.02))[:, 0]
    # τ·v̇ + v = c with v(0) = 0, c = 0.02: q(t) = c·(t − τ(1 − e^{−t/τ}))
    exact = 0.02 * (t - tau * (1.0 - np.exp(-t / tau)))
    np.testing.assert_allclose(q, exact, atol=1e-12)


def test_gain_deadband_saturation_pointwise() -> None:
    t = np.arange(6) * DT
    c = np.array([[0.001], [0.003], [-0.003], [0.02], [-0.02], [0.0]])
    cases = {
        "gain": (0.9, 0.9 * c[:, 0]),
        "deadband": (0.002, np.sign(c[:, 0]) * np.maximum(np.abs(c[:, 0]) - 0.002, 0.0)),
        "saturation": (0.01, np.clip(c[:, 0], -0.01, 0.01)),
    }
    for etype, (value, v_expected) in cases.items():
        q = simulate_effects([EffectSpec(etype, None, value)], t, c)[:, 0]
        np.testing.assert_allclose(np.diff(q) / DT, v_expected[:-1], atol=1e-12, err_msg=etype)


def test_triangle_through_backlash_loses_b_at_each_reversal() -> None:
    b = 0.0008
    k, period, speed = 4001, 1000, 0.01  # 5 mm amplitude triangle, 4 periods
    cmd = _triangle_cmd(k, period, speed)[:, None]
    t = np.arange(k) * DT
    q = simulate_effects([EffectSpec("backlash", 1, b)], t, cmd)[:, 0]
    motor = np.concatenate([[0.0], np.cumsum(cmd[:-1, 0] * DT)])
    # Joint never further than b/2 from the motor, and moves only when the play is taken up.
    assert np.all(np.abs(motor - q) <= b / 2 + 1e-12)
    dq = np.diff(q)
    gap = np.abs(motor - q)[1:]
    assert np.all((np.abs(dq) < 1e-15) | (gap >= b / 2 - 1e-12))
    # Motor travel of each half period is speed·T/2 = 5 mm; the joint travels 5 mm − b after a reversal.
    half = period // 2
    joint_travel = [q[(j + 1) * half] - q[j * half] for j in range(1, 8)]
    np.testing.assert_allclose(np.abs(joint_travel), speed * half * DT - b, atol=1e-12)
    # First motion from the centred play loses b/2 only.
    np.testing.assert_allclose(q[half], speed * half * DT - b / 2, atol=1e-12)


def test_backlash_pause_is_not_a_reversal() -> None:
    cmd = np.concatenate([np.full(100, 0.01), np.zeros(50), np.full(100, 0.01)])[:, None]
    t = np.arange(cmd.shape[0]) * DT
    q = simulate_effects([EffectSpec("backlash", None, 0.0004)], t, cmd)[:, 0]
    np.testing.assert_allclose(q[-1], 0.01 * 199 * DT - 0.0002, atol=1e-12)


def test_order_gain_before_saturation_and_deadband() -> None:
    # gain 2 then saturation 0.01: v = clip(2c, ±0.01); with c = 0.008 → 0.01 (not 0.016)
    t = np.arange(3) * DT
    specs = [EffectSpec("saturation", None, 0.01), EffectSpec("gain", None, 2.0)]
    q = simulate_effects(specs, t, np.full((3, 1), 0.008))[:, 0]
    np.testing.assert_allclose(np.diff(q) / DT, 0.01)
    # gain then deadband: v = dz(2c) = 2·0.008 − 0.004
    specs = [EffectSpec("deadband", None, 0.004), EffectSpec("gain", None, 2.0)]
    q = simulate_effects(specs, t, np.full((3, 1), 0.008))[:, 0]
    np.testing.assert_allclose(np.diff(q) / DT, 0.012)


def test_composition_per_actuator_and_common() -> None:
    specs = [EffectSpec("gain", None, 0.5), EffectSpec("gain", 2, 0.5), EffectSpec("delay", 2, 0.003)]
    t = np.arange(20) * DT
    q = simulate_effects(specs, t, np.full((20, 3), 0.01))
    np.testing.assert_allclose(q[-1], [0.005 * 19 * DT, 0.0025 * 16 * DT, 0.005 * 19 * DT], atol=1e-15)


def test_stepwise_and_batch_agree_with_every_effect() -> None:
    rng = np.random.default_rng(3)
    k, n = 3000, 3
    cmd = np.repeat(rng.uniform(-0.02, 0.02, size=(k // 50, n)), 50, axis=0)
    specs = [
        EffectSpec("delay", None, 0.0125),
        EffectSpec("lag", None, 0.02),
        EffectSpec("lag", 3, 0.01),
        EffectSpec("gain", 2, 0.95),
        EffectSpec("deadband", None, 0.001),
        EffectSpec("saturation", 1, 0.012),
        EffectSpec("backlash", None, 0.0005),
        EffectSpec("backlash", 2, 0.0003),
    ]
    t = np.arange(k) * DT
    q_batch = simulate_effects(specs, t, cmd)
    q_step = _run_stepwise(specs, cmd)
    np.testing.assert_allclose(q_batch, q_step, atol=1e-12)


def test_batch_cycle_samples_on_the_plant_grid_equal_stepwise() -> None:
    # A 20 ms control cycle on the 1 ms plant: samples on every 20th grid point.
    rng = np.random.default_rng(5)
    c_cycle = rng.uniform(-0.01, 0.01, size=(60, 2))
    specs = [
        EffectSpec("delay", None, 0.0035),
        EffectSpec("lag", None, 0.03),
        EffectSpec("backlash", 2, 4e-4),
    ]
    q_cycle = simulate_effects(specs, np.arange(60) * 0.020, c_cycle)
    fine = np.repeat(c_cycle, 20, axis=0)[: 59 * 20 + 1]
    q_fine = _run_stepwise(specs, fine)
    np.testing.assert_allclose(q_cycle, q_fine[::20], atol=1e-12)


def test_batch_off_grid_samples_error_is_bounded() -> None:
    # Wall-clock samples with jitter: internal 1 ms grid; integration error ≤ |Δc|·dt/4, not cumulative.
    rng = np.random.default_rng(7)
    t = np.cumsum(np.concatenate([[0.0], rng.uniform(0.018, 0.022, 99)]))
    c = rng.uniform(-0.01, 0.01, size=(100, 2))
    q0 = simulate_effects([], t, c)
    exact0 = np.vstack([[0, 0], np.cumsum(c[:-1] * np.diff(t)[:, None], axis=0)])
    bound = np.max(np.abs(np.diff(c, axis=0))) * DT / 4
    assert np.max(np.abs(q0 - exact0)) <= bound + 1e-15
    q = simulate_effects([EffectSpec("backlash", None, 0.0004), EffectSpec("lag", None, 0.03)], t, c)
    assert q.shape == (100, 2)
    assert np.max(np.abs(q - q0)) > 1e-4  # the effects do act


def test_files_round_trip(tmp_path: Path) -> None:
    specs = [EffectSpec(t, (i % 3) or None, 0.001 * (i + 1)) for i, t in enumerate(EFFECT_TYPES)]
    path = tmp_path / "fx.toml"
    write_effects(path, specs)
    assert load_effects(path) == specs


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ('[[effect]]\ntype = "friction"\nvalue = 1.0\n', "effect[0].type"),
        ('[[effect]]\ntype = "gain"\n', "effect[0].value"),
        ('[[effect]]\ntype = "backlash"\nvalue = -0.1\n', "effect[0].value"),
        ('[[effect]]\ntype = "saturation"\nvalue = 0\n', "effect[0].value"),
        ('[[effect]]\ntype = "gain"\nvalue = 1.0\nactuator = 0\n', "effect[0].actuator"),
        ('[[effect]]\ntype = "gain"\nvalue = 1.0\nactuater = 2\n', "effect[0].actuater"),
        ('[[effects]]\ntype = "gain"\nvalue = 1.0\n', "effects"),
        ("[[effect]\n", "not valid TOML"),
    ],
)
def test_bad_files_raise_config_error(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=needle.replace("[", r"\[").replace("]", r"\]")):
        load_effects(path)


def test_actuator_out_of_range_names_it() -> None:
    with pytest.raises(ConfigError, match="actuator 7 does not exist"):
        ActuatorEffects([EffectSpec("gain", 7, 1.0)], 6, DT)


def test_shipped_examples_load() -> None:
    files = sorted((configs_dir() / "effects").glob("*.toml"))
    assert files, "no shipped effects examples"
    loaded = {f.stem: load_effects(f) for f in files}
    assert loaded["ideal"] == []
    assert loaded["backlash_leg4"] == [EffectSpec("backlash", 4, 0.0008)]
    assert [s.type for s in loaded["hexapod_paper_5_3"]][:2] == ["delay", "lag"]


def test_step_many_is_bit_identical_to_single_steps() -> None:
    # Every effect at once, a fractional delay and two lag stages on one actuator: k steps in one call
    # must leave exactly the state and give exactly the velocities of k calls of step().
    specs = [
        EffectSpec("delay", None, 0.0045),
        EffectSpec("lag", None, 0.02),
        EffectSpec("lag", 2, 0.005),
        EffectSpec("gain", 3, 0.95),
        EffectSpec("deadband", None, 0.0005),
        EffectSpec("saturation", 5, 0.004),
        EffectSpec("backlash", 4, 0.0008),
    ]
    single, many = ActuatorEffects(specs, 6), ActuatorEffects(specs, 6)
    rng = np.random.default_rng(0)
    for _ in range(40):
        k = int(rng.integers(1, 30))
        held = rng.integers(-5, 6, 6) * 0.002
        cmd = held if rng.random() < 0.5 else rng.integers(-5, 6, (k, 6)) * 0.002  # held or per step
        per_step = np.broadcast_to(cmd, (k, 6))
        expected = np.array([single.step(c) for c in per_step])
        np.testing.assert_array_equal(many.step_many(cmd, k), expected)
        np.testing.assert_array_equal(many.motor_m, single.motor_m)
        np.testing.assert_array_equal(many.joint_m, single.joint_m)
    assert np.any(single.joint_m != single.motor_m)  # the play was exercised
