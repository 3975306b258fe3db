"""The loop vision's Python around its compiled calls (issue 11, session 6) gives what it gave before.

Proves: the RANSAC draws kept as a buffer and a moving index (:meth:`EdgeTracker._draws`) are the
generator's stream in order, given-back draws included, and an array handed out never changes
afterwards; the LegFrame of :meth:`EdgeTracker.track_leg_frame`, whose fields are made when first
read, holds the views of its frame's outputs (the same objects at every read, settable, picklable,
the prediction only when the frame is left to the caller); :class:`RenderedLegVision` reading the
outputs itself, its ``last_result`` made when read, gives bit for bit the Measurements, results and
learned state of the same vision fed plain LegFrames (the branch a stand-in tracker takes) over a
rendered sweep that loses edges, hides legs behind the plate and re-acquires with LSD.
"""

from __future__ import annotations

import dataclasses
import pickle
import types
from typing import Any

import numpy as np
import pytest

from jointfree.control.runner import RenderedLegVision, default_start_target
from jointfree.robots import load_robot
from jointfree.sim_backends.sim_camera import frames_at_poses
from jointfree.vision import edge_tracker as et
from jointfree.vision.camera_setup import load_camera_setup

_FIELDS = [f.name for f in dataclasses.fields(et.LegFrame)]


@pytest.fixture(scope="module")
def hexapod() -> Any:
    robot = load_robot("gough_stewart")
    return robot, load_camera_setup(robot)


@pytest.fixture(scope="module")
def frames(hexapod: Any) -> list[tuple[np.ndarray, Any]]:
    """(true pose, rendered frame) along a sweep that moves legs behind the plate and loses edges."""
    robot, setup = hexapod
    start, target = default_start_target(robot)
    alphas = list(np.linspace(1.3, -0.5, 10)) + list(np.linspace(-0.5, 1.3, 4))
    poses = [robot.pose(target + a * (start - target)) for a in alphas]
    return list(zip(poses, frames_at_poses(robot, setup, poses, mode="rendered", fps=30.0)))


def test_draws_are_the_stream_in_order_and_never_change_once_handed_out(hexapod: Any) -> None:
    _, setup = hexapod
    tracker = et.EdgeTracker(setup.model)
    ref = np.random.default_rng(tracker.params.seed).random(12 * 32 * 40)
    got: list[np.ndarray] = []
    handed: list[tuple[np.ndarray, np.ndarray]] = []  # (array handed out, a copy at that time)
    for k in range(30):  # past several refills of the buffer
        m = 12 if k % 3 else 5
        d = tracker._draws(m, 32)
        handed.append((d, d.copy()))
        if k % 7 == 3:
            tracker._give_back(d)  # the frame left to track(): drawn again next call
            continue
        got.append(d.ravel())
    stream = np.concatenate(got)
    assert np.array_equal(stream, ref[: stream.size])
    assert all(np.array_equal(d, was) for d, was in handed)
    assert all(d.flags.c_contiguous and d.dtype == np.float64 for d, _ in handed)


def test_the_frame_legframe_holds_its_outputs_views(hexapod: Any, frames: Any) -> None:
    robot, setup = hexapod
    vision = RenderedLegVision(robot, setup, [], frames[0][0])
    seen = {"tracked": 0, "left": 0}
    for _, frame in frames:
        vision(frame)
        seg_cam, plate_cam, occluders = vision._geometry[0](vision.T_guess, *vision._geometry[1])
        tracker = vision.tracker
        polarity, blur, age = tracker._polarity, tracker._blur_edge, tracker._blur_age
        lf = tracker.track_leg_frame(
            frame.image,
            seg_cam,
            vision.radius_m,
            [plate_cam],
            vision.last,
            vision.last_valid,
            vision.legs.lonely_jump_px,
            occluders,
        )
        status, params, layout, out_f, out_b, _ = lf._outputs
        assert params is tracker.params
        pred, ext, fresh, mask = layout.prediction(out_f, out_b)
        for name, want in (("predicted", pred), ("extents", ext), ("fresh", fresh), ("site_mask", mask)):
            got = getattr(lf, name)
            assert got is getattr(lf, name)  # made once
            assert np.shares_memory(got, out_f if got.dtype == np.float64 else out_b)
            assert got.shape == want.shape and np.array_equal(got, want, equal_nan=True), name
        if status != 0:
            seen["left"] += 1
            assert all(getattr(lf, name) is None for name in _FIELDS[4:])
            # Nothing learned; the draws given back.
            assert tracker._polarity is polarity and tracker._blur_age == age
            assert tracker._blur_edge is blur and tracker._draw_at == 0
        else:
            seen["tracked"] += 1
            edges, valid, u, h, nxt = layout.features(out_f, out_b)
            for name, want in (("edges", edges), ("directions", u), ("moments", h), ("next_prediction", nxt)):
                assert np.array_equal(getattr(lf, name), want), name
            res = lf.result
            assert isinstance(res, et._FrameTrackResult) and res is lf.result
            assert np.array_equal(res.valid.reshape(valid.shape), valid)
            assert len(res.reason) == res.valid.size
            # A copy carries every field; a field set replaces it.
            copy = pickle.loads(pickle.dumps(lf))
            for name in _FIELDS:
                a, b = getattr(lf, name), getattr(copy, name)
                if isinstance(a, np.ndarray):
                    assert np.array_equal(a, b, equal_nan=True), name
            assert copy.result.reason == res.reason
            lf.edges = np.zeros_like(edges)
            assert not lf.edges.any() and edges.any()
        # Put the vision's own state back (this call was an extra frame of the tracker's).
        tracker.reset()
    assert seen["tracked"] and seen["left"]


def _plain(lf: et.LegFrame) -> et.LegFrame:
    """The same LegFrame as the plain dataclass, its fields made now (what a stand-in would give)."""
    return et.LegFrame(**{name: getattr(lf, name) for name in _FIELDS})


def test_vision_reading_outputs_is_bit_identical_to_the_plain_legframe_branch(
    hexapod: Any, frames: Any
) -> None:
    robot, setup = hexapod
    rng = np.random.default_rng(9)
    laws = [types.SimpleNamespace(_T_est=None), types.SimpleNamespace(_T_est=None)]
    fast = RenderedLegVision(robot, setup, [laws[0]], frames[0][0])
    plain = RenderedLegVision(robot, setup, [laws[1]], frames[0][0])
    track_leg_frame = plain.tracker.track_leg_frame
    plain.tracker.track_leg_frame = lambda *a: _plain(track_leg_frame(*a))  # type: ignore[method-assign]
    lazy_frames = 0
    for k, (T, frame) in enumerate(frames * 2):
        T_est = T.copy()
        T_est[:3, 3] += rng.normal(0.0, 0.002, 3)
        for law in laws:
            law._T_est = T_est if k % 3 else None
        ma, mb = fast(frame), plain(frame)
        lazy = type(fast._last_result) is not type(plain._last_result)  # a LegFrame, not a result
        lazy_frames += lazy
        for name in ("timestamp_s", "cam_T_pattern", "quality", "reprojection_error_px"):
            assert getattr(ma, name) == getattr(mb, name), (k, name)
        for name in ("edges", "edge_valid", "directions", "moments"):
            a, b = getattr(ma, name), getattr(mb, name)
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), (k, name)
        a, b = fast.last_result, plain.last_result
        assert fast.last_result is a  # made once, on the first read
        assert type(a) is type(b) and a.reason == b.reason, k
        for name in ("normals", "valid", "n_sites", "n_inliers", "inlier_ratio", "residual_px", "jump_px"):
            assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), (k, name)
        assert np.array_equal(a.candidates_px, b.candidates_px, equal_nan=True), k
        assert np.array_equal(a.inlier_mask, b.inlier_mask), k
        assert np.array_equal(fast.last, plain.last) and np.array_equal(fast.last_valid, plain.last_valid)
        for name in ("_polarity", "_blur_edge", "_blur_age", "_frame", "lsd_runs"):
            assert np.array_equal(getattr(fast.tracker, name), getattr(plain.tracker, name)), (k, name)
    assert np.array_equal(fast.tracker._draws(12, 32), plain.tracker._draws(12, 32))
    # Both branches ran: frames of the one call, and frames re-acquired with LSD.
    assert 0 < lazy_frames < 2 * len(frames) and fast.tracker.lsd_runs > 0
    # Setting last_result replaces the pending one.
    fast(frames[1][1])
    fast.last_result = None
    assert fast.last_result is None


def test_a_wrapper_that_edits_the_legframe_is_honoured(hexapod: Any, frames: Any) -> None:
    """A wrapper of track_leg_frame that reads or sets the returned LegFrame's fields: the vision takes
    its fields (the plain branch), so an edit shows in the Measurement; ``result = None`` leaves the
    frame to the tracker's own path, as for a stand-in. And last_result, read late or twice, is the
    last frame's."""
    robot, setup = hexapod
    law = types.SimpleNamespace(_T_est=None)
    vision = RenderedLegVision(robot, setup, [law], frames[0][0])
    track_leg_frame = vision.tracker.track_leg_frame
    edit: dict[str, Any] = {}

    def wrapped(*a: Any) -> et.LegFrame:
        lf = track_leg_frame(*a)
        for name, value in edit.items():
            setattr(lf, name, value(lf) if callable(value) else value)
        return lf

    vision.tracker.track_leg_frame = wrapped  # type: ignore[method-assign]
    m0 = vision(frames[0][1])
    assert m0.edge_valid.any()
    edit["directions"] = lambda lf: np.full_like(lf.directions, 7.0)
    m1 = vision(frames[1][1])
    assert np.all(m1.directions == 7.0)
    first = vision.last_result
    assert first is vision.last_result  # the same object when read again
    edit.clear()
    edit["result"] = None  # leave this frame to the tracker's own path
    m2 = vision(frames[2][1])
    assert m2.edges.shape == m1.edges.shape
    assert vision.last_result is not first  # the newest frame's result
