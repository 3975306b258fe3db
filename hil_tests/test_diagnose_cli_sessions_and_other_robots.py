"""``jointfree diagnose``: the JSON keys of issue 9, ``--out`` read back by the simulator's effects loader,
``--plot`` images, session folders as input, and the same method on other robot kinds (planar cable
robot, five-bar, Par4, PRRRP) and on a geometric error (the "real" hexapod of the shared data)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import jointfree.cli
from jointfree.cli import main as cli_main
from jointfree.control.diagnosis.csv_input import read_diagnosis_csv
from jointfree.control.diagnosis.generator import generate_session, write_csv
from jointfree.control.diagnosis.report import diagnose
from jointfree.control.session import SessionWriter
from jointfree.robots import load_robot
from jointfree.sim_backends.effects import EffectSpec, load_effects

REAL = Path(__file__).resolve().parents[1].parent / "shared/data/real"


@pytest.fixture(autouse=True)
def _only_diagnose_command(monkeypatch):
    # The real entry point with only this command group: another group's import problem must not
    # decide these tests.
    monkeypatch.setattr(jointfree.cli, "COMMAND_MODULES", ("jointfree.cli.diagnose",))


@pytest.fixture(scope="module")
def two_effects_csv(tmp_path_factory) -> Path:
    robot = load_robot("gough_stewart")
    specs = [EffectSpec("backlash", 4, 0.0008), EffectSpec("delay", None, 0.03)]
    s = generate_session(robot, specs, np.random.default_rng(5), duration_s=25)
    return write_csv(s, tmp_path_factory.mktemp("cli") / "two.csv")


def test_json_keys_out_file_and_plots(two_effects_csv, tmp_path, capsys):
    out = tmp_path / "diagnosed.toml"
    plots = tmp_path / "plots"
    code = cli_main(
        [
            "diagnose",
            str(two_effects_csv),
            "--robot",
            "gough_stewart",
            "--json",
            "--out",
            str(out),
            "--plot",
            str(plots),
        ]
    )
    assert code == 0
    res = json.loads(capsys.readouterr().out)
    for key in ("effects", "rms_before_m", "rms_after_m", "gain", "unexplained"):
        assert key in res
    for e in res["effects"]:
        assert set(e) >= {"type", "actuator", "value", "unit", "ci95"}
        assert len(e["ci95"]) == 2
    named = {(e["type"], e["actuator"]) for e in res["effects"]}
    assert named == {("backlash", 4), ("delay", None)}
    assert res["gain"] == pytest.approx(1 - res["rms_after_m"] / res["rms_before_m"])
    assert res["gain"] > 0.5
    # --out: the simulator reads back exactly what was identified.
    specs = load_effects(out)
    assert {(s.type, s.actuator) for s in specs} == named
    by = {(e["type"], e["actuator"]): e["value"] for e in res["effects"]}
    for s in specs:
        assert s.value == pytest.approx(by[(s.type, s.actuator)])
    pngs = sorted(p.name for p in plots.glob("*.png"))
    assert pngs == [
        "residual_at_reversals.png",
        "residual_vs_time.png",
        "residual_vs_velocity.png",
        "xcorr_vs_lag.png",
    ]
    for p in plots.glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000


def test_text_output_names_the_effects(two_effects_csv, capsys):
    assert cli_main(["diagnose", str(two_effects_csv), "--robot", "gough_stewart"]) == 0
    text = capsys.readouterr().out
    assert "backlash" in text and "delay" in text and "gain" in text


def _lag_session(folder: Path, config: dict) -> None:
    """A session folder whose commands and poses show a 50 ms lag on actuator 2 (generated with the
    shipped hexapod), recorded under ``config``."""
    robot = load_robot("gough_stewart")
    s = generate_session(
        robot,
        [EffectSpec("lag", 2, 0.05)],
        np.random.default_rng(9),
        duration_s=25,
        cmd_rate_hz=100,
        cam_rate_hz=100,
    )
    with SessionWriter(folder, config) as w:
        for i, (t, c) in enumerate(zip(s.t_cmd_s, s.qdot_cmd)):
            rec: dict = {"cycle": i, "t": float(t), "qdot_cmd": c.tolist()}
            if i < s.t_pose_s.size:
                rec["frame_t"] = float(s.t_pose_s[i])
                rec["pose"] = s.pose[i].tolist()
            w.write_cycle(rec)
        w.finish({"cycles": int(s.t_cmd_s.size)})


def test_session_folder_with_its_robot(tmp_path, capsys):
    robot = load_robot("gough_stewart")
    folder = tmp_path / "session"
    config = {"robot": {"name": robot.name, "source": robot.source, "n_legs": robot.n_legs, "dof": robot.dof}}
    _lag_session(folder, config)
    assert cli_main(["diagnose", str(folder), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert [(e["type"], e["actuator"]) for e in res["effects"]] == [("lag", 2)]
    assert res["effects"][0]["value"] == pytest.approx(0.05, rel=0.1)
    assert res["source"] == str(folder)
    assert res["model_used"] == f"the session's robot ({robot.source})"


def test_a_session_recorded_with_a_model_is_replayed_with_that_model(tmp_path, capsys):
    """``sim --model FILE``: the commands were computed in the model's joint space, so diagnose loads the
    model's file; a model that cannot be loaded (built in memory) falls back to the robot and says so."""
    robot = load_robot("gough_stewart")
    model_file = tmp_path / "hexapod_model.toml"
    text = Path(robot.source).read_text()
    model_file.write_text(text.replace('name = "gough_stewart"', 'name = "hexapod_model"', 1))
    base = {"robot": {"name": robot.name, "source": robot.source, "n_legs": robot.n_legs, "dof": robot.dof}}
    _lag_session(
        tmp_path / "with-file",
        {**base, "model": {"name": "hexapod_model", "source": str(model_file), "same_as_robot": False}},
    )
    assert cli_main(["diagnose", str(tmp_path / "with-file"), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["robot"] == "hexapod_model" and str(model_file) in res["model_used"]
    assert [(e["type"], e["actuator"]) for e in res["effects"]] == [("lag", 2)]

    derived = {
        "name": robot.name,
        "source": f"in-memory, derived from {robot.source}",
        "same_as_robot": False,
    }
    _lag_session(tmp_path / "in-memory", {**base, "model": derived})
    assert cli_main(["diagnose", str(tmp_path / "in-memory")]) == 0
    printed = " ".join(capsys.readouterr().out.split())  # rich wraps long lines
    assert f"model: the session's robot ({robot.source})" in printed
    assert "cannot be loaded" in printed and "in-memory, derived from" in printed


@pytest.mark.parametrize(
    ("name", "specs", "options"),
    [
        ("cable_planar", [], {}),
        ("cable_planar", [EffectSpec("delay", None, 0.04)], {}),
        # Revolute joints, workspaces that are no box in joint space: excited in pose space.
        ("five_bar", [EffectSpec("backlash", 2, 0.004)], {"space": "pose", "excursion": 0.2}),
        ("par4", [EffectSpec("lag", 3, 0.04)], {"space": "pose", "excursion": 0.2}),
        ("prrrp", [EffectSpec("deadband", 1, 0.002)], {}),
    ],
    ids=["cable-clean", "cable-delay", "five-bar-backlash", "par4-lag", "prrrp-deadband"],
)
def test_other_robot_kinds(name, specs, options, tmp_path):
    robot = load_robot(name)
    s = generate_session(robot, specs, np.random.default_rng(1), duration_s=20, **options)
    dg = diagnose(read_diagnosis_csv(write_csv(s, tmp_path / f"{name}.csv")), robot)
    assert [(e["type"], e["actuator"]) for e in dg.effects] == [(x.type, x.actuator) for x in specs]
    revolute = name in ("five_bar", "par4")
    for e, x in zip(dg.effects, specs):
        assert e["value"] == pytest.approx(x.value, rel=0.2)
        if x.type in ("backlash", "deadband"):
            assert e["unit"].startswith("rad" if revolute else "m"), e
    if specs:
        assert dg.gain > 0.5


def test_a_geometric_error_is_named_geometric_not_an_actuator_effect(tmp_path):
    if not (REAL / "hexapod_geometry.json").is_file():
        pytest.skip(f"needs the real hexapod geometry in {REAL}")
    from jointfree.sim_backends.plant import truth_robot

    robot = load_robot("gough_stewart")
    truth, _ = truth_robot(robot, "real")
    s = generate_session(robot, [], np.random.default_rng(3), duration_s=25, truth=truth)
    dg = diagnose(read_diagnosis_csv(write_csv(s, tmp_path / "geo.csv")), robot)
    types = {e["type"] for e in dg.effects}
    assert types == {"geometric"}, dg.effects
    assert dg.specs() == []  # nothing for the simulator's effects file: geometry is the calibration's job
    assert dg.gain > 0.5
