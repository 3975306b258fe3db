"""Issue 8 item 4d: servoing the "real" simulated hexapod with the self-calibrated model lands measurably
closer to the target than with the nominal model, for the laws whose landing point the model sets.

The hexapod is calibrated once (pairs method, ``--truth real``, paper 000's pose noise 0.5 mm / 1 mrad
per frame, default frames) into a calibrated robot TOML; then the same task runs through the whole
closed loop (CiA 402 drives on a python-can virtual channel, CanopenBank, geometric camera) against the
same true plant, once per model (:mod:`jointfree.control.calibration.servo_comparison`). Errors are
against the simulator's truth. Both numbers of every pair are recorded (``record_property``, and
printed with ``-s``).

Measured (4 s runs, this file; the module's table has 6 s runs and a third task): the nominal joint
centres are up to 6.1 mm from the truth, the calibrated ones 0.19 mm. Leg-edge servoing lands
13.6 / 25.7 mm and 261 / 216 mrad off with the nominal model (tasks paper / lift-turn), 0.13 / 0.15 mm
and 0.3 / 0.6 mrad with the calibrated one; leg-direction servoing (paper) 3.3 mm / 43 mrad vs
0.24 mm / 1.0 mrad. The leg features are poorly conditioned along one tilt of this nearly-vertical-leg
hexapod (leg-edge interaction at the target: smallest singular value 0.09, 1/130 of the largest),
which amplifies the model error into the landing. Pose servoing (pattern pose, eye-to-hand) lands
0.115 mm / 0.26 mrad off with either model: its landing does not depend on the leg geometry, only its
path does.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from jointfree import load_robot
from jointfree.control.calibration import servo_comparison as sc
from jointfree.control.kinematics.base import ParallelRobot
from jointfree.errors import ConfigError

REAL_DATA_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
pytestmark = pytest.mark.skipif(
    not (REAL_DATA_DIR / "hexapod_geometry.json").is_file(),
    reason=f"the real hexapod geometry (truth 'real') is not at {REAL_DATA_DIR}",
)

DURATION_S = 4.0  # λ = 2 from 94 mm / 0.31 rad: e^-8, the transient is below 0.05 mm by then
TASKS = {t.name: t for t in sc.DEFAULT_TASKS}


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    nominal = load_robot("gough_stewart")
    path = tmp_path_factory.mktemp("servo_cmp") / "gough_stewart_calibrated.toml"
    calibrated, report = sc.calibrate_to_file(nominal, path, seed=0)
    return {
        "nominal": nominal,
        "calibrated": calibrated,
        "report": report,
        "path": path,
        "runs": {},  # (law, task) → (nominal, calibrated) landings, shared by the tests
    }


RecordProperty = Callable[[str, object], None]


def run_pair(models: dict[str, object], law: str, task: sc.ServoTask) -> tuple[sc.Landing, sc.Landing]:
    runs = models["runs"]
    assert isinstance(runs, dict)
    if (law, task.name) in runs:
        return runs[(law, task.name)]
    nominal = models["nominal"]
    assert isinstance(nominal, ParallelRobot)
    out = []
    for label in ("nominal", "calibrated"):
        model = models[label]
        assert isinstance(model, ParallelRobot)
        out.append(
            sc.servo_landing(
                model,
                law,
                nominal.pose(task.start),
                nominal.pose(task.target),
                world_robot=nominal,
                truth="real",
                duration_s=DURATION_S,
                seed=task.seed,
                model_label=label,
                task_label=task.name,
            )
        )
    runs[(law, task.name)] = (out[0], out[1])
    return out[0], out[1]


def record(record_property: RecordProperty, n: sc.Landing, k: sc.Landing) -> None:
    for r in (n, k):
        key = f"{r.law}_{r.task}_{r.model}"
        record_property(f"{key}_landing_position_error_m", r.landing_position_error_m)
        record_property(f"{key}_landing_orientation_error_rad", r.landing_orientation_error_rad)
        record_property(f"{key}_final_position_error_m", r.final_position_error_m)
        record_property(f"{key}_final_orientation_error_rad", r.final_orientation_error_rad)
        print(
            f"{key}: landing {r.landing_position_error_m * 1e3:.3f} mm {r.landing_orientation_error_rad * 1e3:.2f} "
            f"mrad, final {r.final_position_error_m * 1e3:.3f} mm {r.final_orientation_error_rad * 1e3:.2f} mrad "
            f"({r.stop_reason})"
        )


def test_the_calibrated_file_is_the_accurate_model(models: dict[str, object]) -> None:
    """The premise: the nominal joint centres are millimetres off the truth, the calibrated ones not."""
    report = models["report"]
    assert isinstance(report, dict)
    assert report["nominal_max_error_vs_truth_m"] > 5e-3
    assert report["max_error_vs_truth_m"] < 0.5e-3
    calibrated = models["calibrated"]
    assert isinstance(calibrated, ParallelRobot)
    assert calibrated.name == "gough_stewart_calibrated"  # the file load_robot read back, not the nominal


# (law, task, position ratio, orientation ratio) the calibrated landing must beat the nominal one by.
# The joint-centre error drops 30-fold (6 mm → 0.2 mm); the leg-edge landing must drop by at least a
# third of that (measured: 100–300×). Leg directions land less repeatably along their weak direction
# (the calibrated landing wanders by 1–11 mrad with the pixel noise and the slow convergence there;
# measured ratios 4–14), hence the smaller factors.
LEG_CASES = [
    ("leg-edge", "paper", 10.0, 10.0),
    ("leg-edge", "lift-turn", 10.0, 10.0),
    ("leg-direction", "paper", 3.0, 5.0),
]


@pytest.mark.parametrize(("law", "task", "pos_ratio", "rot_ratio"), LEG_CASES)
def test_leg_servoing_lands_closer_with_the_calibrated_model(
    models: dict[str, object],
    record_property: RecordProperty,
    law: str,
    task: str,
    pos_ratio: float,
    rot_ratio: float,
) -> None:
    n, k = run_pair(models, law, TASKS[task])
    record(record_property, n, k)
    assert n.ran_to_end and k.ran_to_end, (n.stop_message, k.stop_message)
    # The nominal model's error shows in the landing (at least a third of the 6 mm geometry error) …
    assert n.landing_position_error_m > 2e-3
    # … and the calibrated model removes most of it, in position and orientation.
    assert k.landing_position_error_m * pos_ratio < n.landing_position_error_m
    assert k.landing_orientation_error_rad * rot_ratio < n.landing_orientation_error_rad
    assert k.landing_position_error_m < 1.5e-3
    # The last cycle tells the same story as the tail mean (the noise is far below the gap).
    assert k.final_position_error_m * pos_ratio < n.final_position_error_m


def test_nominal_leg_edge_believes_it_arrived_while_it_did_not(
    models: dict[str, object], record_property: RecordProperty
) -> None:
    """The controller's own estimate goes through the model: with the nominal model it reports the
    target reached (measured error < 2 mm) while the truth is 10+ mm away — only the truth shows it."""
    n, k = run_pair(models, "leg-edge", TASKS["paper"])
    record(record_property, n, k)
    assert n.measured_position_error_m is not None and n.measured_position_error_m < 2e-3
    assert n.landing_position_error_m > 5 * n.measured_position_error_m


def test_pose_servoing_lands_the_same_with_either_model(
    models: dict[str, object], record_property: RecordProperty
) -> None:
    """Pose servoing measures the pattern pose (eye-to-hand) and servos it: the leg model enters only
    D_inv, i.e. the path; the landing is the same with both models (same camera noise, seed)."""
    n, k = run_pair(models, "pose", TASKS["paper"])
    record(record_property, n, k)
    assert n.ran_to_end and k.ran_to_end
    for r in (n, k):
        assert r.landing_position_error_m < 0.5e-3
        assert r.landing_orientation_error_rad < 2e-3
    assert abs(n.landing_position_error_m - k.landing_position_error_m) < 0.2e-3
    assert abs(n.landing_orientation_error_rad - k.landing_orientation_error_rad) < 0.5e-3


def test_a_task_outside_the_workspace_is_refused_before_anything_moves(models: dict[str, object]) -> None:
    nominal = models["nominal"]
    assert isinstance(nominal, ParallelRobot)
    far = nominal.pose([0.0, 0.0, 0.40, 0.0, 0.0, 0.0])  # legs far shorter than their stops
    with pytest.raises(ConfigError, match="start"):
        sc.servo_landing(nominal, "leg-edge", far, nominal.home_T, world_robot=nominal)


def test_unknown_law_is_refused_before_calibrating(capsys: pytest.CaptureFixture[str]) -> None:
    assert sc.main(["--laws", "magic"]) == 2
    err = capsys.readouterr().err
    assert "unknown law" in err and "magic" in err and len(err.strip().splitlines()) == 1


def test_the_table_has_both_models_and_the_ratio() -> None:
    cmp = sc.Comparison(calibration={"method": "pairs", "n_configurations": 18, "frames": 600,
                                     "pose_noise": [5e-4, 1e-3], "max_error_vs_truth_m": 2e-4,
                                     "nominal_max_error_vs_truth_m": 6e-3})  # fmt: skip
    for model, err in (("nominal", 0.01), ("calibrated", 0.001)):
        cmp.landings.append(
            sc.Landing(
                "leg-edge", model, "paper", err, err, err, err, None, None, True, True, "duration", "", 10
            )
        )
    text = sc.format_table(cmp)
    assert "nominal 6.00 mm" in text and "calibrated 0.200 mm" in text
    row = next(line for line in text.splitlines() if line.startswith("leg-edge"))
    assert "10.000" in row and "1.000" in row and "10.0" in row
    assert np.isclose(cmp.worst("leg-edge", "calibrated"), 0.001)
