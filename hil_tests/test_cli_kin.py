"""``jointfree kin ik|fk`` through ``jointfree.cli.main``: right numbers, JSON, and bad input → exit 2 with
one clear line and no traceback."""

from __future__ import annotations

import json

import numpy as np
import pytest

from jointfree import load_robot
from jointfree.cli import main


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize(
    ("robot", "pose"),
    [
        ("gough_stewart", "0.01,-0.02,0.58,0.02,-0.01,0.05"),
        ("par4", "0.12,0.03,-0.78,0.4"),
        ("five_bar", "0.03,0.2"),
        ("prrrp", "0.02,0.26"),
        ("cable_planar", "0.1,-0.05,0.1"),
    ],
)
def test_ik_then_fk_roundtrip_through_the_cli(
    capsys: pytest.CaptureFixture[str], robot: str, pose: str
) -> None:
    code, out, err = run(capsys, "kin", "ik", "--robot", robot, f"--pose={pose}", "--json")
    assert code == 0, err
    ik = json.loads(out)
    model = load_robot(robot)
    expected_q = model.ikm(model.pose([float(v) for v in pose.split(",")]))
    np.testing.assert_allclose(ik["q"], expected_q, atol=1e-12)
    assert np.array(ik["dinv"]).shape == (model.n_legs, model.dof)
    q_text = ",".join(f"{v:.15g}" for v in ik["q"])
    # "--q=…": a list that starts with a minus sign would otherwise read as an option.
    code, out, err = run(capsys, "kin", "fk", "--robot", robot, f"--q={q_text}", "--json")
    assert code == 0, err
    fk = json.loads(out)
    np.testing.assert_allclose(fk["pose"], [float(v) for v in pose.split(",")], atol=1e-9)
    assert fk["ikm_residual"] < 1e-9


def test_ik_table_output(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "kin", "ik", "--robot", "five_bar", "--pose", "0,0.196")
    assert code == 0
    assert "five_bar" in out and "cond(D_inv)" in out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["kin", "ik", "--robot", "gough_stewart", "--pose", "0,0,0.6"], "--pose: expected 6 numbers, got 3"),
        (["kin", "ik", "--robot", "five_bar", "--pose", "0,abc"], "--pose: expected comma-separated numbers"),
        (["kin", "ik", "--robot", "five_bar", "--pose", "0,nan"], "--pose: expected finite numbers"),
        (["kin", "ik", "--robot", "five_bar", "--pose", "0,0.9"], "out of reach"),
        (["kin", "ik", "--robot", "no_such_robot", "--pose", "0,0"], "not a shipped robots config"),
        (["kin", "fk", "--robot", "gough_stewart", "--q", "0.6,0.6"], "--q: expected 6 numbers, got 2"),
        (
            ["kin", "fk", "--robot", "gough_stewart", "--q", "0.05,0.05,0.05,0.05,0.05,0.05"],
            "did not converge",
        ),
        (["kin", "fk", "--robot", "prrrp", "--q=-0.6,0.6"], "did not converge"),
        (
            ["kin", "fk", "--robot", "five_bar", "--q", "1.7,1.3", "--guess", "1,2,3"],
            "--guess: expected 2 numbers",
        ),
    ],
)
def test_bad_input_exits_2_with_one_line(
    capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    code, out, err = run(capsys, *argv)
    assert code == 2
    assert message in err
    assert "Traceback" not in err + out
    assert len(err.strip().splitlines()) == 1


def test_bad_robot_file_exits_2(capsys: pytest.CaptureFixture[str], tmp_path) -> None:  # type: ignore[no-untyped-def]
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "b"\nkind = "gough_stewart"\n[geometry]\nbase_joints = [[0, 0, 0]]\n')
    code, _out, err = run(capsys, "kin", "ik", "--robot", str(bad), "--pose", "0,0,0.6,0,0,0")
    assert code == 2
    assert f"{bad}: geometry.base_joints: expected 6 rows of 3 numbers, got 1" in err
    assert "Traceback" not in err


def test_missing_required_option_is_argparse_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["kin", "ik", "--robot", "five_bar"])
    assert info.value.code == 2
    assert "--pose" in capsys.readouterr().err
