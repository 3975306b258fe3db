"""Joint-free self-calibration of the Par4 (issue 8, "for Par4, the analogous limit configurations").

Simulation: true geometry = the seeded perturbed Par4 (``--truth perturbed``), config = nominal, paper
000's pose noise (0.5 mm, 1 mrad per frame), the default 600 frames, the default 4-level grid. The
identifiable parameters per arm are the sphere centres A = E_lo − c, B = E_hi − c and the forearm
length L (see :mod:`jointfree.control.calibration.par4`).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from jointfree import load_robot
from jointfree.cli import main
from jointfree.control.calibration import par4 as p4
from jointfree.control.calibration.data import CalibrationResult, LimitRecording
from jointfree.control.calibration.procedure import DEFAULT_FRAMES, PAPER_POSE_NOISE, simulate_limit_recording
from jointfree.control.calibration.run import run_calibration
from jointfree.control.kinematics.par4 import Par4Robot
from jointfree.control.laws import make_law
from jointfree.control.laws.kinematic_sim import GeometricFeatureCamera, KinematicPlant, run_closed_loop
from jointfree.errors import CalibrationError
from jointfree.vision.camera_setup import default_camera_setup


@pytest.fixture(scope="module")
def nominal() -> Par4Robot:
    robot = load_robot("par4")
    assert isinstance(robot, Par4Robot)
    return robot


@pytest.fixture(scope="module")
def truth(nominal: Par4Robot) -> p4.Truth:
    return p4.make_par4_truth(nominal, "perturbed")


@pytest.fixture(scope="module")
def recording(nominal: Par4Robot, truth: p4.Truth) -> LimitRecording:
    return simulate_limit_recording(
        nominal, truth, np.random.default_rng(0), pose_noise=PAPER_POSE_NOISE, frames=DEFAULT_FRAMES,
        true_configurations=p4.true_par4_configurations(nominal, truth),
    )  # fmt: skip


@pytest.fixture(scope="module")
def results(recording: LimitRecording, nominal: Par4Robot) -> dict[str, CalibrationResult]:
    return {m: p4.PAR4_LIMIT_METHODS[m](recording, nominal) for m in ("pairs", "joint-values")}


def _centres(res: CalibrationResult) -> tuple[np.ndarray, np.ndarray]:
    return np.stack([res.base_joints_m, res.platform_joints_m], 1), np.stack(
        [res.base_std_m, res.platform_std_m], 1
    )


def test_reachable_configurations_and_the_skipped_ones_are_named(recording: LimitRecording) -> None:
    all_stops = [lab for lab in recording.labels if set(lab) <= {"+", "-"}]
    skipped_all_stops = [s for s in recording.skipped if set(s.split(": ")[0]) <= {"+", "-"}]
    assert len(all_stops) + len(skipped_all_stops) == 16
    # The nacelle angle (±45°) bounds the Par4: only the rotation-free sixteenths are reachable.
    assert sorted(all_stops) == sorted(["----", "--++", "-++-", "+--+", "++--", "++++"])
    for entry in skipped_all_stops:
        assert "nacelle angle" in entry
    # The grid adds configurations with the other arms between their stops: every arm gets enough.
    for i in range(4):
        at = recording.limit_mask[:, i]
        assert np.count_nonzero(at & recording.at_max[:, i]) >= 8
        assert np.count_nonzero(at & ~recording.at_max[:, i]) >= 8
    assert recording.n_configurations + len(recording.skipped) == len(
        p4.grid_configurations(p4.DEFAULT_LEVELS)
    )


@pytest.mark.parametrize("method", ["pairs", "joint-values"])
def test_identified_parameters_lie_within_3_reported_std_of_the_truth(
    results: dict[str, CalibrationResult], truth: p4.Truth, method: str
) -> None:
    res = results[method]
    d_true, L_true = p4.truth_centres(truth)
    d, std = _centres(res)
    z = np.abs(d - d_true) / std
    assert z.max() <= 3, z.max()
    zL = np.abs(np.array(res.extra["forearm_lengths_m"]) - L_true) / np.array(
        res.extra["forearm_lengths_std_m"]
    )
    assert zL.max() <= 3, zL
    # The identifiability check passed with a well-conditioned data set.
    assert res.condition.max() < 100


HONESTY_SEEDS = range(8)


def honesty_band(n_fits: int) -> tuple[float, float]:
    """Accepted RMS of (estimate − truth)/σ over ``n_fits`` independent arm fits.

    With honest σ, z² averages to 1 (Student-t with ≥ 30 residual dof: within a few %), and the mean of
    z² over N independent values has a standard deviation of √(2/N). The coordinates of one arm's fit
    are correlated, so N counts fits (arms × seeds), not coordinates — conservative. The band is 3 of
    those standard deviations on z², as an RMS: 32 fits give [0.50, 1.32]; σ 2× too small gives 2.
    """
    sd = np.sqrt(2.0 / n_fits)
    return float(np.sqrt(max(0.0, 1 - 3 * sd))), float(np.sqrt(1 + 3 * sd))


@pytest.fixture(scope="module")
def z_over_seeds(nominal: Par4Robot, truth: p4.Truth) -> dict[str, dict[str, np.ndarray | list[bool]]]:
    """z = (estimate − truth)/σ of the centres (seeds, 4, 2, 3) and of L (seeds, 4), per method."""
    tc = p4.true_par4_configurations(nominal, truth)  # cached: the seeds only redraw the pose noise
    d_true, L_true = p4.truth_centres(truth)
    out: dict[str, dict[str, np.ndarray | list[bool]]] = {}
    for method in p4.PAR4_METHODS:
        zc, zl, flags, offsets = [], [], [], []
        for seed in HONESTY_SEEDS:
            rec = simulate_limit_recording(
                nominal, truth, np.random.default_rng(seed), true_configurations=tc
            )
            res = p4.PAR4_LIMIT_METHODS[method](rec, nominal)
            d, std = _centres(res)
            zc.append((d - d_true) / std)
            L = np.array(res.extra["forearm_lengths_m"])
            zl.append((L - L_true) / np.array(res.extra["forearm_lengths_std_m"]))
            bias = res.extra.get("model_bias")
            flags.append(bool(bias["flagged"]) if bias else False)
            if bias:
                offsets.append(np.array([bias["offset"], bias["offset_std"]]))
        out[method] = {
            "centres": np.stack(zc),
            "L": np.stack(zl),
            "flags": flags,
            "offsets": np.array(offsets),
        }
    return out


def _rms(z: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(z))))


@pytest.mark.parametrize("method", ["pairs", "joint-values"])
def test_reported_std_are_honest_over_noise_seeds(
    z_over_seeds: dict[str, dict[str, np.ndarray | list[bool]]], method: str
) -> None:
    lo, hi = honesty_band(4 * len(HONESTY_SEEDS))
    z = z_over_seeds[method]
    assert lo <= _rms(np.asarray(z["centres"])) <= hi, (_rms(np.asarray(z["centres"])), lo, hi)
    assert lo <= _rms(np.asarray(z["L"])) <= hi, (_rms(np.asarray(z["L"])), lo, hi)
    assert not any(z["flags"])  # no assumed limit, no bias test


def test_rough_limits_std_cover_the_stop_angle_error_and_the_bias_is_flagged(
    z_over_seeds: dict[str, dict[str, np.ndarray | list[bool]]], truth: p4.Truth
) -> None:
    """The nominal stop angles are off by the truth's offsets δ_i; the reported σ include the stated prior
    σ_p (default 3 mrad), so z ≈ δ_i/σ_p where the bias dominates: the RMS z is honest up to
    max(1, RMS(δ/σ_p)) (1.4 for this truth; it was 4.6 on the centres and 5.7 on L without the prior)."""
    _, hi = honesty_band(4 * len(HONESTY_SEEDS))
    delta = truth.joint_offsets_m
    bound = hi * max(1.0, _rms(delta / p4.DEFAULT_STOP_ANGLE_STD_RAD))
    z = z_over_seeds["rough-limits"]
    assert _rms(np.asarray(z["centres"])) <= bound, (_rms(np.asarray(z["centres"])), bound)
    assert _rms(np.asarray(z["L"])) <= bound, (_rms(np.asarray(z["L"])), bound)
    # The data contradict the nominal stops (several mrad, far beyond the pose noise): flagged every time,
    # and the offset the data prefer is the true one within its own noise.
    assert all(z["flags"])
    offsets = np.asarray(z["offsets"])  # (seeds, 2, 4): estimate, std
    assert np.abs((offsets[:, 0] - delta) / offsets[:, 1]).max() <= 4


def test_rough_limits_without_a_stop_error_is_not_flagged(nominal: Par4Robot) -> None:
    """Nominal truth: the stop angles are exact, the offset test sees only noise."""
    truth = p4.make_par4_truth(nominal, "nominal")
    tc = p4.true_par4_configurations(nominal, truth)
    rec = simulate_limit_recording(nominal, truth, np.random.default_rng(4), true_configurations=tc)
    res = p4.calibrate_par4_rough_limits(rec, nominal)
    bias = res.extra["model_bias"]
    assert not bias["flagged"], bias
    assert bias["unit"] == "rad" and bias["prior_std"] == p4.DEFAULT_STOP_ANGLE_STD_RAD
    # Without the prior the σ shrink to the pose noise's alone.
    bare = p4.calibrate_par4_rough_limits(rec, nominal, stop_std_rad=0.0)
    assert np.all(bare.base_std_m < res.base_std_m)


def test_true_configurations_cache_key_and_copies(nominal: Par4Robot, truth: p4.Truth) -> None:
    a = p4.true_par4_configurations(nominal, truth)
    a.poses[:] = 0.0  # a caller changing its copy must not change the cache
    b = p4.true_par4_configurations(nominal, truth)
    assert np.all(b.poses[:, 3, 3] == 1.0) and b.poses is not a.poses
    # Every input of the readings is in the key: the joint offsets and the workspace limits too.
    base = p4._fingerprint(nominal, truth, p4.DEFAULT_LEVELS)
    robot = truth.robot
    assert isinstance(robot, Par4Robot)
    changed = [
        replace(truth, joint_offsets_m=truth.joint_offsets_m + 1e-3),
        replace(truth, robot=replace(robot, nacelle_angle_limit_rad=robot.nacelle_angle_limit_rad - 0.1)),
        replace(truth, robot=replace(robot, elbow=-robot.elbow)),
        replace(truth, robot=replace(robot, forearm_width_m=robot.forearm_width_m + 0.01)),
    ]
    keys = {p4._fingerprint(nominal, t, p4.DEFAULT_LEVELS) for t in changed}
    assert base not in keys and len(keys) == len(changed)
    assert p4._fingerprint(nominal, truth, 3) != base


def test_pairs_and_joint_values_agree(results: dict[str, CalibrationResult]) -> None:
    """Same recorded poses, one method without and one with joint values: paper 000's 0.3 mm."""
    dp, _ = _centres(results["pairs"])
    dj, _ = _centres(results["joint-values"])
    assert np.linalg.norm(dp - dj, axis=2).max() <= 3e-4


def test_largest_error_vs_truth(
    results: dict[str, CalibrationResult], truth: p4.Truth, nominal: Par4Robot
) -> None:
    """≤ 0.3 mm: the largest reported σ is < 0.1 mm per coordinate with 600 frames, so a 3-σ error on every
    coordinate of a centre is ≤ √3·0.3 mm and the typical largest of 8 centres ≈ 2.5 σ·√(3)/… ≈ 0.2 mm."""
    d_true, _ = p4.truth_centres(truth)
    d, std = _centres(results["pairs"])
    assert std.max() < 1e-4
    err = np.linalg.norm(d - d_true, axis=2).max()
    assert err <= 3e-4, err
    # …and worth it: the nominal model's centres are off by several millimetres.
    assert np.linalg.norm(p4.sphere_centres(nominal) - d_true, axis=2).max() > 5e-3


def test_ill_posed_data_are_refused(recording: LimitRecording, nominal: Par4Robot, truth: p4.Truth) -> None:
    # Only the 16 all-at-a-stop configurations (6 reachable): 3 poses per stop, 7 unknowns per arm.
    strict = simulate_limit_recording(
        nominal, truth, np.random.default_rng(1), frames=10,
        true_configurations=p4.true_par4_configurations(nominal, truth, levels=2),
    )  # fmt: skip
    with pytest.raises(CalibrationError, match="need more"):
        p4.calibrate_par4_pairs(strict, nominal)
    # Arm 1 never at its upper stop.
    keep = ~(recording.limit_mask[:, 0] & recording.at_max[:, 0])
    one_sided = LimitRecording(
        poses=recording.poses[keep], at_max=recording.at_max[keep], at_limit=recording.limit_mask[keep],
        labels=[lab for lab, k in zip(recording.labels, keep) if k],
    )  # fmt: skip
    with pytest.raises(CalibrationError, match="arm 1: pairs need at least 3 configurations at each stop"):
        p4.calibrate_par4_pairs(one_sided, nominal)
    # Enough poses but all the same: the sphere centres are not determined (rank deficient).
    m = 20
    same = LimitRecording(
        poses=np.repeat(recording.poses[:1], m, axis=0),
        at_max=np.tile([True, False, False, False], (m, 1)) ^ (np.arange(m)[:, None] % 2 == 0),
        labels=[str(k) for k in range(m)],
    )
    with pytest.raises(CalibrationError, match=r"does not determine|ill-conditioned|diverged"):
        p4.calibrate_par4_pairs(same, nominal)
    # The joint-values comparison method needs joint readings.
    with pytest.raises(CalibrationError, match="no joint values"):
        p4.calibrate_par4_joint_values(replace(recording, joint_values=None), nominal)


def test_completed_model_reproduces_the_centres_and_the_truth_ikm(
    results: dict[str, CalibrationResult], truth: p4.Truth, nominal: Par4Robot, tmp_path: Path
) -> None:
    res = results["pairs"]
    run = run_calibration(nominal, "pairs", frames=DEFAULT_FRAMES, seed=0, out_path=tmp_path / "p.toml")
    robot = load_robot(tmp_path / "p.toml")
    assert isinstance(robot, Par4Robot) and robot.name == "par4_calibrated"
    assert run.report["out"] == str(tmp_path / "p.toml")
    c = p4.sphere_centres(robot)
    # Same seed, same recording: the file's model passes exactly through the identified centres.
    np.testing.assert_allclose(c[:, 0], res.base_joints_m, atol=1e-9)
    np.testing.assert_allclose(c[:, 1], res.platform_joints_m, atol=1e-9)
    # Its IKM (arm angle turned from the lower stop) and D_inv match the truth better than nominal's.
    poses = nominal.sample_poses(np.random.default_rng(3), 100, spread=0.8, margin=0.05)
    true_lo = truth.robot.joint_limits[:, 0]
    err_cal, err_nom, derr_cal, derr_nom = [], [], [], []
    for T in poses:
        q_true = p4.stroke_from_lower_stop(truth.robot, T, true_lo)
        err_cal.append(np.abs(p4.stroke_from_lower_stop(robot, T) - q_true).max())
        err_nom.append(np.abs(p4.stroke_from_lower_stop(nominal, T) - q_true).max())
        D = truth.robot.dinv(T)
        derr_cal.append(np.abs(robot.dinv(T) - D).max() / np.abs(D).max())
        derr_nom.append(np.abs(nominal.dinv(T) - D).max() / np.abs(D).max())
    assert max(err_cal) < 0.1 * max(err_nom), (max(err_cal), max(err_nom))
    assert max(err_cal) < 1e-3  # rad: 0.4 mm at the arm tip
    assert max(derr_cal) < 0.1 * max(derr_nom)


def test_arm_circle_completion_inverts_the_sphere_centres(nominal: Par4Robot) -> None:
    rng = np.random.default_rng(5)
    for _ in range(5):
        robot = replace(
            nominal,
            motor_angles_rad=nominal.motor_angles_rad + rng.normal(0, 0.01, 4),
            attachments_m=nominal.attachments_m + rng.normal(0, 0.003, (4, 3)),
            joint_limits=nominal.joint_limits + rng.normal(0, 0.01, (4, 1)),
        )
        robot.motor_points_m = 0.275 * np.stack(
            [np.cos(robot.motor_angles_rad), np.sin(robot.motor_angles_rad), np.zeros(4)], axis=1
        )
        c = p4.sphere_centres(robot)
        for i in range(4):
            arm = p4.arm_circle_through(c[i, 0], c[i, 1], robot.arm_length_m, nominal.joint_limits[i])
            assert abs(np.angle(np.exp(1j * (arm.azimuth_rad - robot.motor_angles_rad[i])))) < 1e-9
            np.testing.assert_allclose(arm.stops_rad, robot.joint_limits[i], atol=1e-9)
            np.testing.assert_allclose(arm.a_m, robot.motor_points_m[i] - robot.attachments_m[i], atol=1e-12)


def test_calibrated_model_servoes_the_true_plant(nominal: Par4Robot, tmp_path: Path) -> None:
    """The written file runs in the control loop (fast kinematic loop, pose law, true plant = the truth)."""
    run_calibration(nominal, "pairs", frames=200, seed=2, out_path=tmp_path / "c.toml")
    model = load_robot(tmp_path / "c.toml")
    truth = p4.perturbed_par4(nominal)
    setup = default_camera_setup(model)
    home = model.components(model.home_T)
    start = model.pose(home + np.array([0.05, -0.04, 0.03, 0.2]))
    target = model.pose(home + np.array([-0.03, 0.02, -0.02, -0.1]))
    law = make_law("pose", model, setup, target, gain=4.0)
    trace = run_closed_loop(
        law, KinematicPlant(truth, start), GeometricFeatureCamera(truth, setup), duration_s=1.5, rate_hz=50
    )
    assert trace.stop_reason is None, trace.stop_message
    pos, rot = trace.errors_to(target)
    assert pos[-1] < 0.01 * pos[0] and rot[-1] < 0.01 * rot[0]


def test_cli_json_and_the_written_file(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    out_file, rec_file = tmp_path / "par4_cal.toml", tmp_path / "rec.json"
    code = main(
        ["calibrate", "--robot", "par4", "--sim", "--method", "pairs", "--frames", "50", "--seed", "3", "--json",
         "--out", str(out_file), "--record", str(rec_file)]
    )  # fmt: skip
    captured = capsys.readouterr()
    assert code == 0, captured.err
    report = json.loads(captured.out)
    for key in ("method", "n_configurations", "residual_rms", "legs", "max_error_vs_truth_m"):
        assert key in report
    assert report["method"] == "pairs" and report["truth"] == "perturbed"
    assert report["truth_name"] == f"perturbed (seed {p4.PAR4_TRUTH_SEED})"
    assert "E_i(lower stop) - c_i" in report["A_meaning"] and "upper stop" in report["B_meaning"]
    assert len(report["all_at_a_stop"]) == 6
    assert report["n_configurations"] + len(report["skipped"]) == len(
        p4.grid_configurations(p4.DEFAULT_LEVELS)
    )
    assert len(report["legs"]) == 4
    for i, leg in enumerate(report["legs"], start=1):
        assert leg["leg"] == i
        for key in ("A", "B", "A_std_m", "B_std_m"):
            assert len(leg[key]) == 3 and all(isinstance(v, float) for v in leg[key])
        assert abs(leg["forearm_length_m"] - 0.825) < 0.005
    # 50 frames: σ ≈ √12 × the 600-frame one; still far better than the nominal model.
    assert report["max_error_vs_truth_m"] < 0.2 * report["nominal_max_error_vs_truth_m"]
    robot = load_robot(out_file)
    c = p4.sphere_centres(robot)  # type: ignore[arg-type]
    np.testing.assert_allclose(c[:, 0], [leg["A"] for leg in report["legs"]], atol=1e-9)
    # The recording (with which arms sat at a stop) round-trips and calibrates the same without the simulator.
    code = main(["calibrate", "--robot", "par4", "--data", str(rec_file), "--method", "pairs", "--json"])
    data_report = json.loads(capsys.readouterr().out)
    assert code == 0 and "max_error_vs_truth_m" not in data_report
    np.testing.assert_allclose(
        [leg["A"] for leg in data_report["legs"]], [leg["A"] for leg in report["legs"]], atol=1e-12
    )


def test_cli_json_reports_the_rough_limits_bias(capsys: pytest.CaptureFixture[str], truth: p4.Truth) -> None:
    code = main(
        ["calibrate", "--robot", "par4", "--sim", "--method", "rough-limits", "--frames", "100", "--json"]
    )
    captured = capsys.readouterr()
    assert code == 0, captured.err
    report = json.loads(captured.out)
    bias = report["model_bias"]
    assert bias["flagged"] and bias["unit"] == "rad" and bias["prior_std"] == p4.DEFAULT_STOP_ANGLE_STD_RAD
    # The largest true stop offset (arm 3, −6.7 mrad) is far beyond the noise: flagged, and found.
    worst = int(np.argmax(np.abs(truth.joint_offsets_m)))
    assert worst + 1 in bias["flagged_legs"]
    leg = report["legs"][worst]
    assert (
        abs(leg["stop_offset_estimate_rad"] - truth.joint_offsets_m[worst])
        <= 4 * leg["stop_offset_estimate_std_rad"]
    )


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--method", "differential", "--sim"], "not available"),
        (["--method", "pairs", "--sim", "--truth", "real"], "no measured Par4 geometry"),
        (["--method", "pairs", "--sim", "--levels", "2"], "need more"),
        (["--method", "joint-values", "--sim", "--drivers"], "not available through the drivers"),
    ],
)
def test_cli_refuses_with_one_line(capsys: pytest.CaptureFixture[str], argv: list[str], message: str) -> None:
    code = main(["calibrate", "--robot", "par4", "--frames", "5", *argv])
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err


@pytest.mark.slow
def test_through_the_drivers_arms_reach_their_stops_with_no_joint_read(nominal: Par4Robot) -> None:
    """The production CANopen bank on the HIL world (plant = the perturbed Par4, hard stops, simulated CiA
    402 drives that fault when an arm hits a stop faster than 0.01 rad/s): every arm is pushed into its
    stop, the stall is seen from the camera alone, nothing reads a joint."""
    from jointfree.control.calibration.drive_procedure import record_in_hil_world

    rec, true_robot, forbidden = record_in_hil_world(
        nominal,
        truth="perturbed",
        rng=np.random.default_rng(1),
        pose_noise=PAPER_POSE_NOISE,
        frames=20,
        configurations=[(0, 0, 0, 0), (0, 0, 0, 3), (3, 3, 3, 3), (0, 0, 3, 3)],
        levels=4,
    )
    assert all(not reads for reads in forbidden.values()), forbidden
    assert rec.joint_values is None
    assert rec.labels == ["----", "++++", "--++"]
    assert len(rec.skipped) == 1 and rec.skipped[0].startswith("---+: ") and "predicted" in rec.skipped[0]
    # With every arm at a stop the pose is the true one (any path leads there), within the noise of 20 frames.
    assert isinstance(true_robot, Par4Robot)
    expected = p4.true_par4_configurations(nominal, p4.make_par4_truth(nominal, "perturbed"), levels=4)
    for label, T in zip(rec.labels, rec.poses):
        T_true = expected.poses[expected.labels.index(label)]
        err_m = float(np.linalg.norm(T[:3, 3] - T_true[:3, 3]))
        assert err_m < 5 * PAPER_POSE_NOISE[0] / np.sqrt(20) * np.sqrt(3), (label, err_m)
