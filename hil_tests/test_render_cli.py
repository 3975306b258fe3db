"""``jointfree sim render`` writes a viewable frame of each shipped robot and refuses bad input with
one clear error (the options are wired by cli/sim.py through add_render_arguments / run_render)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from jointfree.errors import ConfigError, JointfreeError
from jointfree.sim_backends.render_cli import add_render_arguments, run_render


def _parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_render_arguments(p)
    return p.parse_args(argv)


@pytest.mark.parametrize("name", ["gough_stewart", "par4", "five_bar", "prrrp", "cable_planar"])
def test_render_writes_a_frame_of_each_robot(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str
) -> None:
    out = tmp_path / f"{name}.png"
    assert run_render(_parse(["--robot", name, "--out", str(out), "--json"])) == 0
    img = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.shape == (768, 1024) and img.dtype == np.uint8
    assert img.std() > 5  # not a blank frame
    summary = json.loads(capsys.readouterr().out)
    assert summary["pattern_visible"] and len(summary["legs_visible"]) >= 1


def test_render_at_a_pose_with_options(tmp_path: Path) -> None:
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    base = [
        "--robot",
        "gough_stewart",
        "--pose",
        "0.02,0,0.58,0.05,0,0.1",
        "--background",
        "plain",
        "--noise-dn",
        "0",
    ]
    run_render(_parse([*base, "--out", str(a)]))
    run_render(_parse([*base, "--out", str(b), "--occlude", "1", "--pattern", "apriltag"]))
    ia, ib = cv2.imread(str(a), 0), cv2.imread(str(b), 0)
    assert ia is not None and ib is not None and not np.array_equal(ia, ib)


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["--pose", "1,2"], "--pose"),
        (["--pose", "0,0,0.57,nan,0,0"], "--pose"),
        (["--occlude", "7"], "--occlude"),
        (["--camera", "default", "--pattern", "apriltag"], "--pattern"),
        (["--gain", "0"], "--gain"),
    ],
)
def test_render_bad_input_is_one_clear_error(tmp_path: Path, argv: list[str], option: str) -> None:
    with pytest.raises(ConfigError) as exc:
        run_render(_parse(["--out", str(tmp_path / "x.png"), *argv]))
    assert exc.value.key == option


def test_render_unwritable_output_and_unknown_robot(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="--out"):
        run_render(_parse(["--out", str(tmp_path / "no" / "x.png")]))
    with pytest.raises(JointfreeError):
        run_render(_parse(["--robot", "no_such_robot", "--out", str(tmp_path / "x.png")]))
