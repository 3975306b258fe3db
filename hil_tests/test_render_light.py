"""The renderer's light (``RenderOptions.light_dir``, jointfree.sim_backends.camera_render)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from jointfree.robots import load_robot
from jointfree.sim_backends.camera_render import Renderer, RenderOptions
from jointfree.vision.camera_setup import default_camera_setup

ROBOT = load_robot("gough_stewart")
SETUP = default_camera_setup(ROBOT)
QUIET = RenderOptions(sensor_noise_dn=0.0)


def _radiance(options: RenderOptions) -> np.ndarray:
    r = Renderer(SETUP, ROBOT.leg_radius_m, None, options, seed=0)
    return r.render_radiance(ROBOT.home_T, ROBOT.leg_segments(ROBOT.home_T))


@pytest.mark.parametrize("bad", [(0.0, 0.0, 0.0), (math.nan, 0.0, -1.0), (math.inf, 0.0, 1.0), (1.0, 2.0)])
def test_light_dir_is_validated(bad: tuple[float, ...]) -> None:
    with pytest.raises(ValueError, match="light_dir"):
        RenderOptions(light_dir=bad)  # type: ignore[arg-type]


def test_light_dir_is_a_direction_towards_the_light() -> None:
    """Only its direction counts (normalised); the default is the renderer's former fixed light, the
    unit (−0.15, 0.05, −1)/‖·‖; lit from behind the scene (+z) every surface facing the camera gets
    the ambient part only — the brightest pixel is then the print's white × ambient."""
    default = _radiance(QUIET)
    np.testing.assert_array_equal(
        default, _radiance(RenderOptions(sensor_noise_dn=0.0, light_dir=(-0.3, 0.1, -2.0)))
    )
    r = Renderer(SETUP, ROBOT.leg_radius_m, None, QUIET, seed=0)
    want = np.array([-0.15, 0.05, -1.0]) / np.linalg.norm([-0.15, 0.05, -1.0])
    np.testing.assert_array_equal(r._light, want)
    behind = _radiance(RenderOptions(sensor_noise_dn=0.0, light_dir=(0.0, 0.0, 1.0)))
    assert float(behind.max()) == pytest.approx(QUIET.print_white_dn * QUIET.ambient, abs=1e-3)
    side = _radiance(RenderOptions(sensor_noise_dn=0.0, light_dir=(1.0, 0.0, -0.2)))
    moved = np.abs(side - default) > 1.0
    assert int(np.count_nonzero(moved)) > 1000  # the legs' and the plate's shading changed
