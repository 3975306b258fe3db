"""The self-calibration methods (paper 000 eqs 19, 20, 29, 30): exact on exact data, the pairs solution
minimises eq 30 itself, the reported standard deviations are honest, and ill-posed data is refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.stats import t as student_t

from jointfree import load_robot
from jointfree.control.calibration.data import CalibrationResult, LimitRecording
from jointfree.control.calibration.methods import (
    calibrate_differential,
    calibrate_joint_values,
    calibrate_pairs,
    calibrate_rough_limits,
    pairs_cost,
)
from jointfree.control.calibration.procedure import (
    PAPER_POSE_NOISE,
    TrueConfigurations,
    Truth,
    make_truth,
    real_joint_offsets,
    simulate_differential_recording,
    simulate_limit_recording,
    true_limit_configurations,
)
from jointfree.control.kinematics.distance_leg import DistanceLegRobot
from jointfree.errors import CalibrationError, DataError

RealSetup = tuple[Truth, TrueConfigurations]
REAL_DATA_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


@pytest.fixture(scope="module")
def hexapod() -> DistanceLegRobot:
    robot = load_robot("gough_stewart")
    assert isinstance(robot, DistanceLegRobot)
    return robot


@pytest.fixture(scope="module")
def real_setup(hexapod: DistanceLegRobot) -> RealSetup:
    if not REAL_DATA_DIR.is_dir():
        pytest.skip(f"real reference data not found at {REAL_DATA_DIR}")
    truth = make_truth(hexapod, "real")
    return truth, true_limit_configurations(hexapod, truth)


def max_error(result: CalibrationResult, truth: Truth) -> float:
    eA, eB = result.errors_vs(truth.robot.base_joints_m, truth.robot.platform_joints_m)
    return float(max(eA.max(), eB.max()))


def test_exact_poses_give_the_exact_truth(hexapod: DistanceLegRobot, real_setup: RealSetup) -> None:
    truth, tc = real_setup
    rec = simulate_limit_recording(
        hexapod, truth, np.random.default_rng(0), pose_noise=(0.0, 0.0), frames=1, true_configurations=tc
    )
    pairs = calibrate_pairs(rec, hexapod)
    jv = calibrate_joint_values(rec, hexapod)
    assert max_error(pairs, truth) < 1e-8
    assert max_error(jv, truth) < 1e-8
    assert jv.joint_offsets_m is not None and pairs.limit_lengths_m is not None
    np.testing.assert_allclose(jv.joint_offsets_m, real_joint_offsets(), atol=1e-9)
    # The pairs method finds the true leg lengths at the stops without any joint value.
    np.testing.assert_allclose(
        pairs.limit_lengths_m, hexapod.joint_limits + real_joint_offsets()[:, None], atol=1e-9
    )
    # Rough limits: the nominal stops are wrong by the joint offsets (up to 4.8 mm), and so is the result.
    rough = calibrate_rough_limits(rec, hexapod)
    assert max_error(rough, truth) > 1e-3


def test_exact_differential_data_converges_with_the_step(
    hexapod: DistanceLegRobot, real_setup: RealSetup
) -> None:
    truth, tc = real_setup
    errors = []
    for step in (0.001, 0.00025):
        rec = simulate_differential_recording(
            hexapod,
            truth,
            np.random.default_rng(0),
            pose_noise=(0.0, 0.0),
            frames=1,
            joint_step_m=step,
            true_configurations=tc,
        )
        errors.append(max_error(calibrate_differential(rec, hexapod), truth))
    # The twist of a finite step stands for the instantaneous one: the model error is O(step²), so a
    # 4× smaller step gives ≈ 16× less error (measured: 0.28 mm → 0.015 mm).
    assert errors[1] < errors[0] / 8
    assert errors[1] < 5e-5


def test_pairs_solution_minimises_eq30_literally(hexapod: DistanceLegRobot, real_setup: RealSetup) -> None:
    truth, tc = real_setup
    rec = simulate_limit_recording(
        hexapod, truth, np.random.default_rng(3), frames=50, true_configurations=tc
    )
    counts = rec.at_max.sum(axis=0)
    assert np.any(counts != rec.n_configurations - counts)  # unequal groups: the √n_g weights matter
    res = calibrate_pairs(rec, hexapod)
    A, B = res.base_joints_m, res.platform_joints_m
    c0 = pairs_cost(rec, A, B)
    h = 1e-6
    for k in range(3):
        for which in ("A", "B"):
            for sign in (1.0, -1.0):
                dA, dB = np.zeros_like(A), np.zeros_like(B)
                (dA if which == "A" else dB)[:, k] = sign * h
                assert np.all(pairs_cost(rec, A + dA, B + dB) >= c0 * (1 - 1e-9))


def test_reported_standard_deviations_are_honest(hexapod: DistanceLegRobot, real_setup: RealSetup) -> None:
    """Over 10 noise draws, |error|/std follows the distribution it should.

    σ is estimated from m − p residual degrees of freedom, so error/std is Student-t distributed with
    m − p dof: the fractions within 1 and 3 std must match it to within 3 binomial standard deviations.
    """
    truth, tc = real_setup
    z = []
    for seed in range(10):
        rec = simulate_limit_recording(
            hexapod, truth, np.random.default_rng(seed), frames=200, true_configurations=tc
        )
        res = calibrate_pairs(rec, hexapod)
        z.append(np.abs(res.base_joints_m - truth.robot.base_joints_m) / res.base_std_m)
        z.append(np.abs(res.platform_joints_m - truth.robot.platform_joints_m) / res.platform_std_m)
    zz = np.concatenate([v.ravel() for v in z])
    dof = tc.poses.shape[0] - 8  # A, B and the two limit lengths per leg
    for k in (1.0, 3.0):
        expected = float(student_t.cdf(k, dof) - student_t.cdf(-k, dof))
        sd = np.sqrt(expected * (1 - expected) / zz.size)
        observed = float(np.mean(zz <= k))
        assert abs(observed - expected) <= 3 * sd + 1e-9, (k, observed, expected)


def test_rough_limits_std_cover_the_limit_error_and_the_bias_is_flagged(
    hexapod: DistanceLegRobot, real_setup: RealSetup
) -> None:
    """The nominal limits are off by the real joint offsets q0 (up to 4.8 mm); the reported σ include the
    stated prior σ_p (default 3 mm), so z ≈ |S·q0|/|S|·σ_p where the bias dominates. Over 6 noise seeds
    the RMS z stays below 3σ of an honest mean z² (36 leg fits: √(1 + 3·√(2/36)) = 1.32) times
    max(1, RMS(q0/σ_p)) (0.96 for the real offsets); it was 7.9 (largest 25) without the prior."""
    truth, tc = real_setup
    q0 = real_joint_offsets()
    z, flagged, offsets = [], [], []
    for seed in range(6):
        rec = simulate_limit_recording(hexapod, truth, np.random.default_rng(seed), true_configurations=tc)
        res = calibrate_rough_limits(rec, hexapod)
        z.append((res.base_joints_m - truth.robot.base_joints_m) / res.base_std_m)
        z.append((res.platform_joints_m - truth.robot.platform_joints_m) / res.platform_std_m)
        bias = res.extra["model_bias"]
        flagged.append(bias["flagged"])
        offsets.append((np.array(bias["offset"]) - q0) / np.array(bias["offset_std"]))
    rms = float(np.sqrt(np.mean(np.square(z))))
    bound = float(np.sqrt(1 + 3 * np.sqrt(2 / 36))) * max(1.0, float(np.sqrt(np.mean((q0 / 3e-3) ** 2))))
    assert rms <= bound, (rms, bound)
    # The data contradict the nominal limits beyond the pose noise, and say by how much: the real q0.
    assert all(flagged)
    assert np.abs(offsets).max() <= 4


def test_rough_limits_with_the_true_limits_is_not_flagged(
    hexapod: DistanceLegRobot, real_setup: RealSetup
) -> None:
    truth, tc = real_setup
    rec = simulate_limit_recording(hexapod, truth, np.random.default_rng(2), true_configurations=tc)
    exact = hexapod.joint_limits + real_joint_offsets()[:, None]
    res = calibrate_rough_limits(rec, hexapod, limits_m=exact, limit_std_m=0.0)
    assert not res.extra["model_bias"]["flagged"], res.extra["model_bias"]
    eA, eB = res.errors_vs(truth.robot.base_joints_m, truth.robot.platform_joints_m)
    assert max(eA.max(), eB.max()) < 1e-3
    with pytest.raises(CalibrationError, match="limit_std_m"):
        calibrate_rough_limits(rec, hexapod, limit_std_m=-1.0)


def test_std_shrinks_like_one_over_sqrt_frames(hexapod: DistanceLegRobot, real_setup: RealSetup) -> None:
    truth, tc = real_setup
    s = []
    for frames in (25, 400):
        rec = simulate_limit_recording(
            hexapod, truth, np.random.default_rng(1), frames=frames, true_configurations=tc
        )
        s.append(float(np.median(calibrate_pairs(rec, hexapod).base_std_m)))
    assert 2.5 < s[0] / s[1] < 6.0  # √(400/25) = 4


def pure_translations(hexapod: DistanceLegRobot, m: int) -> LimitRecording:
    rng = np.random.default_rng(0)
    poses = np.stack([hexapod.home_T.copy() for _ in range(m)])
    poses[:, :3, 3] += rng.normal(0, 0.01, (m, 3))
    at_max = rng.integers(0, 2, (m, 6)).astype(bool)
    at_max[0], at_max[1] = False, True
    return LimitRecording(poses=poses, at_max=at_max, labels=[str(i) for i in range(m)], joint_values=None)


def test_rotation_free_data_is_refused_as_not_identifiable(hexapod: DistanceLegRobot) -> None:
    """With R_j = I only A_i − B_i enters |R_j B_i + t_j − A_i|: A_i and B_i cannot be separated."""
    with pytest.raises(CalibrationError, match=r"leg 1: .*(rank|ill-conditioned)"):
        calibrate_pairs(pure_translations(hexapod, 40), hexapod)
    with pytest.raises(CalibrationError, match=r"leg 1: .*(rank|ill-conditioned)"):
        calibrate_rough_limits(pure_translations(hexapod, 40), hexapod)


def test_too_few_configurations_and_missing_data_are_refused(
    hexapod: DistanceLegRobot, real_setup: RealSetup
) -> None:
    truth, tc = real_setup
    rec = simulate_limit_recording(
        hexapod, truth, np.random.default_rng(0), frames=10, true_configurations=tc
    )
    few = LimitRecording(poses=rec.poses[:6], at_max=rec.at_max[:6], labels=rec.labels[:6], joint_values=None)
    with pytest.raises(CalibrationError, match=r"equations for .* unknowns|at least 2 configurations"):
        calibrate_pairs(few, hexapod)
    with pytest.raises(CalibrationError, match="no joint values"):
        calibrate_joint_values(few, hexapod)
    one_side = LimitRecording(
        poses=rec.poses, at_max=np.zeros_like(rec.at_max), labels=rec.labels, joint_values=None
    )
    with pytest.raises(CalibrationError, match=r"leg 1: pairs need at least 2 configurations at each limit"):
        calibrate_pairs(one_side, hexapod)


def test_recording_save_load_roundtrip_and_bad_files(
    tmp_path: Path, hexapod: DistanceLegRobot, real_setup: RealSetup
) -> None:
    truth, tc = real_setup
    rec = simulate_limit_recording(hexapod, truth, np.random.default_rng(0), frames=5, true_configurations=tc)
    path = tmp_path / "rec.json"
    rec.save(path)
    back = LimitRecording.load(path)
    np.testing.assert_array_equal(back.poses, rec.poses)
    np.testing.assert_array_equal(back.at_max, rec.at_max)
    assert back.labels == rec.labels and back.skipped == rec.skipped
    bad = tmp_path / "bad.json"
    bad.write_text('{"kind": "limit_recording", "poses": [[1, 2]], "at_max": [[0]], "labels": ["x"]}')
    with pytest.raises(DataError, match=r"bad\.json|expected poses"):
        LimitRecording.load(bad)
    bad.write_text("not json")
    with pytest.raises(DataError, match="not a JSON recording"):
        LimitRecording.load(bad)
    with pytest.raises(DataError, match="no such file"):
        LimitRecording.load(tmp_path / "absent.json")


def test_paper_noise_is_the_default() -> None:
    assert PAPER_POSE_NOISE == (5e-4, 1e-3)
