"""The renderer's one-call frame path (issue 11: ``_draw_frame_compiled`` draws the reset, the legs and the
plate of an undistorted frame in one compiled call; the exposure prefetches the next row) renders the
frames the renderer rendered before it, bit for bit.

* Recorded: digests (SHA-256 of the bytes of every uint8 frame, and of every 5th frame's float32
  radiance) of long sequences of a *moving* robot — a slow walk between sampled poses, as in a closed
  loop, so that consecutive frames' leg grids overlap and the reset, the at-rest cache (a repeated
  pose every 17th frame), the z-buffer between legs that cross, occluding cards (every 23rd frame) and
  a gain other than 1 (every 31st) are all exercised — for the hexapod and the Par4 on their default
  camera, the hexapod on the distorted ``industrial_1024`` camera (its undistorted canvas takes the
  one-call path) and on the eye-in-hand AprilTag camera, a noiseless Par4 and the dense limb coverage.
  They were computed with the code before this change (git c804893) and did not move.
* In process: the one-call path against the numpy reference paths (``Renderer._reference_kernels``:
  a Python call per leg and per plate, the numpy reset) on the same walks — the same uint8 frames bit
  for bit — and on the two cases where the compiled frame stops and hands one object to a Python path
  and then continues: a leg whose end hugs the near plane, a plate outline with a sharp corner.
"""

from __future__ import annotations

import hashlib
import itertools
import platform

import numpy as np
import pytest

from jointfree.control.kinematics.base import ParallelRobot, inverse_pose
from jointfree.robots import load_robot
from jointfree.sim_backends import camera_render
from jointfree.sim_backends.camera_render import Renderer, RenderOptions, plate_outline_for
from jointfree.vision.camera_setup import CameraSetup, default_camera_setup, load_camera_setup


def _setup(name: str, camera: str) -> tuple[ParallelRobot, CameraSetup]:
    robot = load_robot(name)
    return robot, default_camera_setup(robot) if camera == "default" else load_camera_setup(robot, camera)


def _renderer(
    robot: ParallelRobot, setup: CameraSetup, options: RenderOptions, reference: bool = False
) -> Renderer:
    """As the simulated camera builds it; ``reference``: the numpy paths (the canvas's too)."""
    seg = robot.leg_segments(robot.home_T)
    inv = inverse_pose(robot.home_T)
    outline = plate_outline_for(setup, seg[:, 1] @ inv[:3, :3].T + inv[:3, 3], 2.0 * robot.leg_radius_m)
    r = Renderer(setup, robot.leg_radius_m, outline, options, seed=3)
    for part in (r, r._canvas):
        if part is not None:
            part._reference_kernels = reference
    return r


def _walk(robot: ParallelRobot, n: int, seed: int = 21) -> list[np.ndarray]:
    """``n`` poses of a slow walk (40 steps between consecutive samples, home first)."""
    rng = np.random.default_rng(seed)
    ends = [robot.home_T, *robot.sample_poses(rng, 1 + n // 40)]
    comps = [robot.components(T) for T in ends]
    out = []
    for a, b in itertools.pairwise(comps):
        for s in np.linspace(0.0, 1.0, 40, endpoint=False):
            out.append(robot.pose(a + s * (b - a)))
    return out[:n]


def _frames(robot: ParallelRobot, r: Renderer, n: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The walk's seeded uint8 frames (a repeated pose every 17th frame from the 9th, a card on one leg
    every 23rd from the 11th, a gain of 1.25 every 31st from the 30th) and every 5th frame's radiance."""
    rng = np.random.default_rng(7)
    poses = _walk(robot, n)
    frames, radiance = [], []
    for i, T in enumerate(poses):
        if i % 17 == 9:
            T = poses[i - 1]  # at rest: the same scene again
        seg = robot.leg_segments(T)
        occluded = {i % len(seg): 0.4} if i % 23 == 11 else None
        gain = 1.25 if i % 31 == 30 else 1.0
        frames.append(r.render(T, seg, rng, gain=gain, occluded_legs=occluded))
        if i % 5 == 0:
            radiance.append(r.render_radiance(T, seg, occluded_legs=occluded))
    return frames, radiance


def _digest(arrays: list[np.ndarray]) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(a.tobytes())
    return h.hexdigest()[:16]


# (robot, camera, frames, options, dense limb coverage) → digests of the uint8 frames and of the
# radiance, from the code before the one-call path (see the module docstring).
RECORDED = [
    ("gough_stewart", "default", 240, RenderOptions(), False, "2183481da69e503e", "3ab8acd37b7c7ded"),
    ("par4", "default", 240, RenderOptions(), False, "c0e2eb89aa8eb094", "e920a893b0b0e358"),
    ("gough_stewart", "industrial_1024", 240, RenderOptions(), False, "250cc6cce108479e", "a426762873359a92"),
    (
        "gough_stewart",
        "eye_in_hand_apriltag",
        240,
        RenderOptions(),
        False,
        "abf6fc9c3a9888d0",
        "e2bd3fc4c6b8ff79",
    ),
    (
        "par4",
        "default",
        120,
        RenderOptions(sensor_noise_dn=0.0),
        False,
        "cdc1b64472a9c5ac",
        "7006ef16a7d87ff1",
    ),
    ("gough_stewart", "default", 60, RenderOptions(), True, "51b82dd9f15b3d98", "e29fa435223f027a"),
]


#: What the digests were recorded with: OpenCV's warp/remap, numpy's BLAS and numba's code generation
#: may round differently elsewhere (another SIMD path), so elsewhere the test is skipped — the
#: in-process comparisons below hold on every machine.
RECORDED_WITH = {"numpy": "2.4.6", "opencv": "5.1.0", "numba": "0.68.1", "cpu": "Intel(R) Xeon(R) Processor"}


def _recorded_environment_differs() -> str:
    import cv2
    import numba

    from jointfree.bench import machine_description

    here = {"numpy": np.__version__, "opencv": cv2.__version__, "numba": numba.__version__}
    diff = [
        f"{k} {here[k]} (recorded with {v})" for k, v in RECORDED_WITH.items() if k in here and here[k] != v
    ]
    if not machine_description().startswith(RECORDED_WITH["cpu"]) or platform.machine() != "x86_64":
        diff.append(f"CPU {machine_description()} (recorded on {RECORDED_WITH['cpu']})")
    return "; ".join(diff)


@pytest.mark.parametrize(("name", "camera", "n", "options", "dense", "want_u8", "want_rad"), RECORDED)
def test_frames_of_a_moving_robot_are_those_recorded_before_the_one_call_path(
    name: str,
    camera: str,
    n: int,
    options: RenderOptions,
    dense: bool,
    want_u8: str,
    want_rad: str,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    if why := _recorded_environment_differs():
        pytest.skip(f"digests recorded elsewhere: {why}")
    if dense:
        monkeypatch.setattr(camera_render, "_BAND_MIN_SLOPE", 2.0)  # no limb qualifies: dense everywhere
    robot, setup = _setup(name, camera)
    frames, radiance = _frames(robot, _renderer(robot, setup, options), n)
    # The walk moves the robot: frames differ from one another (not a sequence of one image).
    assert len({f.tobytes() for f in frames[:: max(n // 20, 1)]}) > 10
    assert _digest(frames) == want_u8
    assert _digest(radiance) == want_rad


@pytest.mark.parametrize("name", ["gough_stewart", "par4"])
def test_one_call_path_draws_the_reference_paths_frames_bit_for_bit(name: str) -> None:
    """Over 200 frames of the walk: the one-call path and the numpy reference paths (a Python call per
    object) give the same uint8 frames and the same radiance."""
    robot, setup = _setup(name, "default")
    got_u8, got_rad = _frames(robot, _renderer(robot, setup, RenderOptions()), 200)
    want_u8, want_rad = _frames(robot, _renderer(robot, setup, RenderOptions(), reference=True), 200)
    for k in range(200):
        np.testing.assert_array_equal(got_u8[k], want_u8[k])
    for k in range(len(got_rad)):
        np.testing.assert_array_equal(got_rad[k], want_rad[k])


def _scene_frames(r: Renderer, robot: ParallelRobot, segments: list[np.ndarray]) -> list[np.ndarray]:
    rng = np.random.default_rng(5)
    return [r.render(robot.home_T, seg, rng) for seg in segments]


def test_a_leg_hugging_the_near_plane_is_drawn_in_order_by_the_general_path() -> None:
    """A thick leg crossing the near plane (the compiled frame stops there: status 2), between legs
    drawn by the compiled frame: the same frames as the reference paths, and the thick leg is drawn."""
    robot, setup = _setup("gough_stewart", "default")
    opts = RenderOptions()
    cam_T_base = setup.cam_T_base(robot.home_T)
    base_T_cam = inverse_pose(cam_T_base)
    home = robot.leg_segments(robot.home_T)
    # A leg from behind the camera (clipped at the near plane, z = 2 cm) out at 45° to the side, off
    # the optical axis by more than its radius: a corner of its near end lies behind the camera.
    near = np.array([[-0.03, 0.03, 0.0], [-0.03 + 0.6 * 0.5**0.5, 0.03, 0.6 * 0.5**0.5]])
    near_base = near @ base_T_cam[:3, :3].T + base_T_cam[:3, 3]
    segments = [np.concatenate([home[:3], near_base[None], home[3:]]) for _ in range(1)]
    segments += [s + 0.002 * k for k, s in enumerate(segments * 3, start=1)]  # moving a little
    fast, ref = (Renderer(setup, 0.03, options=opts, seed=2) for _ in range(2))
    ref._reference_kernels = True
    # The compiled leg kernel hands this leg over (status 2).
    prm = fast._leg_params()
    color = np.zeros(setup.model.width * setup.model.height, np.float32)
    status = camera_render._draw_leg_jit(
        color, np.zeros_like(color), near[0].copy(), near[1].copy(), prm, np.zeros((0, 4), np.int64)
    )[0]
    assert status == 2
    got, want = _scene_frames(fast, robot, segments), _scene_frames(ref, robot, segments)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
    no_leg = Renderer(setup, 0.03, options=opts, seed=2).render(
        robot.home_T, segments[0][[0, 1, 2, 4, 5, 6]], np.random.default_rng(5)
    )
    assert int(np.count_nonzero(got[0] != no_leg)) > 2000  # the thick leg is there


def test_a_plate_with_a_sharp_corner_is_drawn_in_order_by_the_dense_path() -> None:
    """A plate outline with a 20° corner (the compiled frame stops at the plate: why 2; the dense
    coverage, then the compiled frame again for the legs after it): the same frames as the
    reference paths."""
    robot, setup = _setup("par4", "default")
    opts = RenderOptions()
    sharp = np.array([[-0.06, -0.02], [0.06, 0.0], [-0.06, 0.02]])  # a thin triangle (≈ 19° corner)
    fast, ref = (Renderer(setup, robot.leg_radius_m, sharp, opts, seed=4) for _ in range(2))
    ref._reference_kernels = True
    poses = _walk(robot, 12, seed=3)
    segments = [robot.leg_segments(T) for T in poses]
    rng_f, rng_r = np.random.default_rng(9), np.random.default_rng(9)
    dense_calls = []
    coverage = fast._plate_coverage

    def counted(*a: object, **k: object) -> np.ndarray:
        dense_calls.append(1)
        return coverage(*a, **k)  # type: ignore[arg-type]

    fast._plate_coverage = counted  # type: ignore[method-assign]
    for T, seg in zip(poses, segments):
        np.testing.assert_array_equal(fast.render(T, seg, rng_f), ref.render(T, seg, rng_r))
    assert len(dense_calls) == len(poses)  # every frame's plate took the dense path


def test_a_frame_that_fails_half_drawn_leaves_nothing_behind() -> None:
    """An exception in the middle of a frame (here the plate's set-up, after the reset of the last
    frame was scheduled) must not leave its half-drawn legs or the last frame's drawing in the buffer:
    the next frame is the one a fresh renderer draws, and an unchanged scene is drawn again, not
    taken from the at-rest cache."""
    robot, setup = _setup("gough_stewart", "default")
    poses = _walk(robot, 3, seed=8)
    hit, fresh = (_renderer(robot, setup, RenderOptions()) for _ in range(2))
    hit.render(poses[0], robot.leg_segments(poses[0]), np.random.default_rng(1))
    real_plate = hit._draw_plate

    def failing(*a: object, **k: object) -> object:
        raise RuntimeError("plate set-up failed")

    hit._draw_plate = failing  # type: ignore[method-assign]
    with pytest.raises(RuntimeError, match="plate set-up failed"):
        hit.render(poses[1], robot.leg_segments(poses[1]), np.random.default_rng(2))
    hit._draw_plate = real_plate  # type: ignore[method-assign]
    for T in (poses[1], poses[2]):
        seg = robot.leg_segments(T)
        np.testing.assert_array_equal(
            hit.render(T, seg, np.random.default_rng(3)), fresh.render(T, seg, np.random.default_rng(3))
        )
        np.testing.assert_array_equal(hit.render_radiance(T, seg), fresh.render_radiance(T, seg))
