"""The renderer's output frames (issue 11): ``Renderer.render`` recycles a frame it handed out only
once nothing references it any more — a frame, or a view of it, that a caller holds is never written
again — and the recycled frames are the frames a fresh array per call gives, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from jointfree.control.kinematics.base import inverse_pose
from jointfree.robots import load_robot
from jointfree.sim_backends.camera_render import Renderer, RenderOptions, plate_outline_for
from jointfree.vision.camera_setup import default_camera_setup


def _renderer(seed: int = 5) -> tuple[Renderer, list[np.ndarray], list[np.ndarray]]:
    """A hexapod renderer as the simulated camera builds it, and 5 poses with their leg segments."""
    robot = load_robot("gough_stewart")
    setup = default_camera_setup(robot)
    seg = robot.leg_segments(robot.home_T)
    inv = inverse_pose(robot.home_T)
    outline = plate_outline_for(setup, seg[:, 1] @ inv[:3, :3].T + inv[:3, 3], 2.0 * robot.leg_radius_m)
    renderer = Renderer(setup, robot.leg_radius_m, outline, RenderOptions(), seed=seed)
    poses = [robot.home_T, *robot.sample_poses(np.random.default_rng(4), 4)]
    return renderer, poses, [robot.leg_segments(T) for T in poses]


def test_a_held_frame_or_view_is_never_written_again() -> None:
    """Frames (and a view of one) kept by the caller keep their content over many later frames; a
    released frame's memory is reused (the pool works at all)."""
    renderer, poses, segs = _renderer()
    rng = np.random.default_rng(0)
    held = renderer.render(poses[0], segs[0], rng)
    held_copy = held.copy()
    view = renderer.render(poses[1], segs[1], rng)[100:300, 200:500]  # only a view survives
    view_copy = view.copy()
    released_ids = set()
    for i in range(12):
        k = 2 + i % 3
        out = renderer.render(poses[k], segs[k], rng)
        assert out is not held and out is not view.base
        released_ids.add(id(out))
        del out
    np.testing.assert_array_equal(held, held_copy)
    np.testing.assert_array_equal(view, view_copy)
    # Released frames were recycled: far fewer distinct buffers than frames.
    assert len(released_ids) < 12


@pytest.mark.parametrize("keep", [0, 2])
def test_recycled_frames_equal_fresh_ones(keep: int) -> None:
    """The same frames bit for bit as with a new array per call (the previous code), whether the caller
    keeps the last ``keep`` frames or none."""
    pooled, poses, segs = _renderer()
    fresh, _, _ = _renderer()
    fresh._new_frame = lambda src: src.copy()  # type: ignore[method-assign]
    rng_a, rng_b = np.random.default_rng(9), np.random.default_rng(9)
    kept: list[np.ndarray] = []
    order = [0, 1, 2, 3, 4, 4, 3, 2, 1, 0, 0]  # 4 → 4 and 0 → 0: the at-rest path too
    for k in order:
        a = pooled.render(poses[k], segs[k], rng_a)
        b = fresh.render(poses[k], segs[k], rng_b)
        np.testing.assert_array_equal(a, b)
        assert a.dtype == np.uint8 and a.flags.c_contiguous and a.flags.writeable
        kept.append(a)
        del kept[: max(len(kept) - keep, 0)]


def test_a_frame_made_read_only_then_dropped_is_recycled_without_error() -> None:
    """A consumer guarding a frame (``flags.writeable = False``) and then dropping it: the next frames
    render (the pool owns the memory) and equal a fresh renderer's."""
    renderer, poses, segs = _renderer()
    fresh, _, _ = _renderer()
    rng, rng_fresh = np.random.default_rng(3), np.random.default_rng(3)
    for i in range(6):
        k = i % len(poses)
        out = renderer.render(poses[k], segs[k], rng)
        want = fresh.render(poses[k], segs[k], rng_fresh).copy()
        assert np.array_equal(out, want)
        out.flags.writeable = False
        del out
