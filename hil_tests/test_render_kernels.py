"""The renderer's compiled kernels (issue 11) draw the same frames as the numpy code they replace.

* Against the numpy paths kept for this test (``Renderer._reference_kernels``: the leg pixels — limb
  coverage, end ramps, shading, the z-buffered composite — and the row spans, the code the renderer ran
  before the kernels): identical float32 radiance and identical uint8 frames, bit for bit, with the
  banded and the dense limb coverage, an occluding card, a gain other than 1, lens distortion.
* Against the frames the renderer drew before the kernels existed: statistics of those frames
  (computed once with that code, on this sequence, and written below) — the exact sums of the seeded
  uint8 frames and of a position-weighted copy of them, and the sums of the float32 radiance.
"""

from __future__ import annotations

import numpy as np
import pytest

from jointfree.control.kinematics.base import ParallelRobot, inverse_pose
from jointfree.robots import load_robot
from jointfree.sim_backends import camera_render
from jointfree.sim_backends.camera_render import Renderer, RenderOptions, plate_outline_for
from jointfree.vision.camera_setup import CameraSetup, default_camera_setup, load_camera_setup

CASES = [("gough_stewart", "default"), ("par4", "default"), ("gough_stewart", "industrial_1024")]


def _setup(name: str, camera: str) -> tuple[ParallelRobot, CameraSetup]:
    robot = load_robot(name)
    return robot, default_camera_setup(robot) if camera == "default" else load_camera_setup(robot, camera)


def _renderer(robot: ParallelRobot, setup: CameraSetup, options: RenderOptions, reference: bool) -> Renderer:
    """As the simulated camera builds it; ``reference``: the numpy paths (the canvas's too)."""
    seg = robot.leg_segments(robot.home_T)
    inv = inverse_pose(robot.home_T)
    outline = plate_outline_for(setup, seg[:, 1] @ inv[:3, :3].T + inv[:3, 3], 2.0 * robot.leg_radius_m)
    r = Renderer(setup, robot.leg_radius_m, outline, options, seed=3)
    for part in (r, r._canvas):
        if part is not None:
            part._reference_kernels = reference
    return r


def _sequence(robot: ParallelRobot, r: Renderer, n: int = 13) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Seeded uint8 frames and radiance over home + sampled poses, an occluding card on every 5th
    frame from the 4th, a gain of 1.3 on every 6th from the 6th."""
    poses = [robot.home_T, *robot.sample_poses(np.random.default_rng(5), 12)][:n]
    rng = np.random.default_rng(7)
    frames, radiance = [], []
    for i, T in enumerate(poses):
        seg = robot.leg_segments(T)
        occluded = {1: 0.3} if i % 5 == 3 else None
        gain = 1.3 if i % 6 == 5 else 1.0
        frames.append(r.render(T, seg, rng, gain=gain, occluded_legs=occluded))
        radiance.append(r.render_radiance(T, seg, occluded_legs=occluded))
    return frames, radiance


@pytest.mark.parametrize(("name", "camera"), CASES)
@pytest.mark.parametrize("dense", [False, True])
def test_kernels_draw_the_numpy_paths_frames_bit_for_bit(
    name: str, camera: str, dense: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    if dense:
        monkeypatch.setattr(camera_render, "_BAND_MIN_SLOPE", 2.0)  # no limb qualifies: dense everywhere
    robot, setup = _setup(name, camera)
    n = 7 if dense else 13
    got_u8, got_rad = _sequence(robot, _renderer(robot, setup, RenderOptions(), reference=False), n)
    want_u8, want_rad = _sequence(robot, _renderer(robot, setup, RenderOptions(), reference=True), n)
    for k in range(n):
        assert float(np.abs(got_rad[k] - got_rad[0]).max()) > 50.0 or k == 0  # the robot moved
        np.testing.assert_array_equal(got_rad[k], want_rad[k])
        np.testing.assert_array_equal(got_u8[k], want_u8[k])


# Statistics of the first 4 frames of _sequence drawn by the renderer before its kernels (numpy only):
# sum of the uint8 frame, sum of the uint8 frame weighted by (flat pixel index mod 251), sum of the
# radiance in float64.
BEFORE = {
    ("gough_stewart", "default"): (
        [50705008, 50608261, 51557699, 50432695],
        [6337434724, 6322980042, 6443629582, 6304541325],
        [50706196.92207754, 50608048.665320754, 51556264.87823522, 50432549.08314359],
    ),
    ("par4", "default"): (
        [45439505, 45593920, 45031276, 44826458],
        [5679623230, 5698906970, 5625754446, 5604345621],
        [45440355.40293729, 45593027.513512015, 45030118.71372831, 44825966.36644018],
    ),
    ("gough_stewart", "industrial_1024"): (
        [50461395, 50369786, 51272266, 50201861],
        [6306371727, 6294028874, 6410163239, 6277782690],
        [50462492.67603719, 50369622.159582496, 51270887.055265784, 50201564.20831144],
    ),
}


@pytest.mark.parametrize(("name", "camera"), CASES)
def test_frames_are_those_of_the_renderer_before_its_kernels(name: str, camera: str) -> None:
    robot, setup = _setup(name, camera)
    frames, radiance = _sequence(robot, _renderer(robot, setup, RenderOptions(), reference=False), 4)
    sums, weighted, rad_sums = BEFORE[(name, camera)]
    w = (np.arange(frames[0].size) % 251).reshape(frames[0].shape)
    for k in range(4):
        assert int(frames[k].astype(np.int64).sum()) == sums[k]
        assert int((frames[k].astype(np.int64) * w).sum()) == weighted[k]
        # float32 radiance summed in float64 in the same order: the same value to the last bits.
        assert float(radiance[k].astype(np.float64).sum()) == pytest.approx(rad_sums[k], rel=1e-12, abs=0)
