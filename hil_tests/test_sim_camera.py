"""SimCamera behaves like a real camera behind the drivers' Camera protocol, on the virtual clock:
sequence numbers and capture timestamps, lock-step reads, and each effect as configured — latency
(frames describe the past), drops, timestamp jitter, a stall, a frozen camera, an occluded leg,
exposure changes, motion blur — and the same seed gives the same frames."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from jointfree.clock import VirtualClock, WallClock
from jointfree.config import load_toml
from jointfree.drivers.camera import Frame
from jointfree.errors import ConfigError
from jointfree.robots import load_robot
from jointfree.sim_backends.camera_render import RenderOptions
from jointfree.sim_backends.sim_camera import (
    CameraFault,
    SimCamera,
    SimCameraConfig,
    make_sim_camera,
    sim_config_from_section,
)
from jointfree.vision.camera_setup import default_camera_setup

ROBOT = load_robot("gough_stewart")
TWIST = np.array([0.02, -0.01, 0.005, 0.0, 0.0, 0.1])  # a slow screw motion from home


def _truth(clock: VirtualClock) -> Callable[[], tuple[float, np.ndarray]]:
    def truth() -> tuple[float, np.ndarray]:
        t = clock.now()
        return t, ROBOT.move(ROBOT.home_T, TWIST, t)

    return truth


def _run(cam: SimCamera, clock: VirtualClock, until_s: float, dt: float = 0.001) -> list[Frame]:
    """A lock-step loop: plant steps of dt, poll each step, read when a frame is due."""
    frames = []
    while clock.now() < until_s - 1e-12:
        clock.advance(dt)
        cam.poll()
        if clock.now() >= cam.next_frame_time() - 1e-12:
            f = cam.read(0.0)
            if f is not None:
                frames.append(f)
    return frames


def _camera(clock: VirtualClock, **cfg: Any) -> SimCamera:
    setup = default_camera_setup(ROBOT)
    return SimCamera(ROBOT, setup, _truth(clock), clock, SimCameraConfig(**cfg))


def test_frames_have_sequence_numbers_capture_timestamps_and_measurements() -> None:
    clock = VirtualClock()
    cam = _camera(clock, fps=20.0)
    frames = _run(cam, clock, 1.0)
    assert [f.seq for f in frames] == list(range(len(frames)))
    assert len(frames) in (20, 21)
    np.testing.assert_allclose([f.timestamp_s for f in frames], np.arange(len(frames)) / 20.0, atol=1e-12)
    for f in frames:
        assert f.image is None and f.measurement is not None and f.measurement.timestamp_s == f.timestamp_s
    assert cam.stats.frames == len(frames) and cam.stats.drops == 0
    cam.close()


def test_lock_step_read_returns_only_the_frame_due_now() -> None:
    clock = VirtualClock()
    cam = _camera(clock, fps=10.0)
    assert cam.read(0.0) is not None  # frame 0 is due at t = 0
    assert cam.next_frame_time() == pytest.approx(0.1)
    clock.advance(0.05)
    assert cam.read(0.5) is None  # a virtual clock never waits: a timeout, counted
    assert cam.stats.timeouts == 1
    clock.advance(0.05)
    f = cam.read(0.0)
    assert f is not None and f.seq == 1


def test_latency_frames_describe_the_past() -> None:
    clock = VirtualClock()
    cam = _camera(clock, fps=25.0, latency_s=0.06)
    assert cam.read(0.0) is None  # frame 0 (captured at 0) arrives at 0.06
    frames = _run(cam, clock, 1.0)
    setup = cam.setup
    for f in frames:
        t_cap = f.seq / 25.0
        assert f.timestamp_s == pytest.approx(t_cap)
        assert f.measurement is not None and f.measurement.cam_T_pattern is not None
        # The content is the pose at capture time, not at delivery time.
        np.testing.assert_allclose(
            f.measurement.cam_T_pattern,
            setup.cam_T_pattern(ROBOT.move(ROBOT.home_T, TWIST, t_cap)),
            atol=1e-6,
        )
    # Delivery: each frame was read at the first plant step at or after capture + latency.
    assert frames[0].seq == 0 and cam.true_pose_of(frames[-1].seq) is not None


def test_drops_follow_the_configured_rate_and_show_as_sequence_gaps() -> None:
    clock = VirtualClock()
    cam = _camera(clock, fps=100.0, drop_rate=0.3, seed=5)
    frames = _run(cam, clock, 3.0)
    seqs = [f.seq for f in frames]
    lost = seqs[-1] + 1 - len(seqs)
    assert 60 <= lost <= 120  # 300 frames at p = 0.3: 90 ± 3σ (σ ≈ 8)
    assert cam.stats.drops == lost
    assert cam.stats.extra["lost_in_camera"] == lost and "superseded" not in cam.stats.extra


def test_timestamp_jitter_has_the_configured_spread() -> None:
    clock = VirtualClock()
    cam = _camera(clock, fps=100.0, jitter_s=0.002)
    frames = _run(cam, clock, 4.0)
    err = np.array([f.timestamp_s - f.seq / 100.0 for f in frames])
    assert np.std(err) == pytest.approx(0.002, rel=0.2)
    assert np.abs(err).max() <= 3 * 0.002 + 1e-12


def test_stall_delivers_nothing_for_its_duration() -> None:
    clock = VirtualClock()
    cam = _camera(clock, fps=50.0)
    cam.inject(CameraFault("stall", 0.5, 0.8))
    frames = _run(cam, clock, 1.2)
    times = np.array([f.timestamp_s for f in frames])
    assert not np.any((times >= 0.5) & (times < 0.8))
    assert np.any(times >= 0.8)  # the camera comes back
    assert cam.stats.drops == 15  # 0.3 s at 50 fps, seen as a sequence gap


def test_frozen_camera_repeats_old_content_under_new_sequence_numbers() -> None:
    clock = VirtualClock()
    cam = _camera(clock, fps=20.0, mode="both")
    cam.inject_fault("freeze", 0.3, 0.3)
    frames = _run(cam, clock, 0.8)
    frozen = [f for f in frames if 0.3 <= f.timestamp_s < 0.6]
    before = [f for f in frames if f.timestamp_s < 0.3][-1]
    after = [f for f in frames if f.timestamp_s >= 0.6]
    assert len(frozen) == 6 and len({f.seq for f in frozen}) == 6
    for f in frozen:
        assert f.image is not None and before.image is not None
        assert np.array_equal(f.image, before.image)
        assert f.measurement is not None and before.measurement is not None
        np.testing.assert_array_equal(f.measurement.edges, before.measurement.edges)
        assert f.measurement.timestamp_s == f.timestamp_s
    assert after and after[0].image is not None and not np.array_equal(after[0].image, before.image)


def test_occluded_leg_is_lost_for_a_while_and_hidden_in_the_image() -> None:
    clock = VirtualClock()
    cam = _camera(clock, fps=10.0, mode="both")
    setup = cam.setup
    # The leg nearest to the camera: nothing stands between it and its card.
    cTb = setup.cam_T_base(ROBOT.home_T)
    depth = (ROBOT.leg_segments(ROBOT.home_T).mean(axis=1) @ cTb[:3, :3].T + cTb[:3, 3])[:, 2]
    leg = int(np.argmin(depth))
    cam.inject_fault("occlude", 0.2, 0.3, leg=leg + 1)
    frames = _run(cam, clock, 0.7)
    others = [i for i in range(ROBOT.n_legs) if i != leg]
    for f in frames:
        assert f.measurement is not None and f.measurement.edge_valid is not None
        hidden = 0.2 <= f.timestamp_s < 0.5
        assert f.measurement.edge_valid[leg].any() == (not hidden)
        assert f.measurement.edge_valid[others].all()
    # In the image, the middle of the leg shows the occluding card instead of the leg.
    f_occ, f_free = frames[3], frames[6]
    for f, expect_card in ((f_occ, True), (f_free, False)):
        pose = cam.true_pose_of(f.seq)
        assert pose is not None and f.image is not None
        seg = ROBOT.leg_segments(pose[1])[leg]
        mid = setup.cam_T_base(pose[1]) @ np.append(seg.mean(axis=0), 1.0)
        u, v = np.round(setup.model.project(mid[:3][None])[0]).astype(int)
        level = float(f.image[v - 1 : v + 2, u - 1 : u + 2].mean())
        assert (abs(level - cam.config.render.occluder_dn) < 10) == expect_card


def test_exposure_change_scales_the_image() -> None:
    clock = VirtualClock()
    cam = _camera(clock, fps=10.0, mode="rendered", render=RenderOptions(sensor_noise_dn=0.0))
    cam.inject_fault("exposure", 0.15, 0.1, value=0.5)
    frames = _run(cam, clock, 0.35)
    normal, dark = frames[1], frames[2]
    assert normal.image is not None and dark.image is not None
    ratio = float(dark.image.mean()) / float(normal.image.mean())
    assert ratio == pytest.approx(0.5, abs=0.02)


def test_motion_blur_averages_the_exposure() -> None:

    clock = VirtualClock()
    fast = np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])  # 0.3 m/s: 6 mm during a 20 ms exposure

    def truth() -> tuple[float, np.ndarray]:
        return clock.now(), ROBOT.move(ROBOT.home_T, fast, clock.now())

    opts = RenderOptions(sensor_noise_dn=0.0, background="plain")
    setup = default_camera_setup(ROBOT)
    blur = SimCamera(
        ROBOT,
        setup,
        truth,
        clock,
        SimCameraConfig(mode="rendered", fps=10.0, exposure_time_s=0.02, blur_samples=8, render=opts),
    )
    frames = _run(blur, clock, 0.15)
    f = frames[1]
    assert f.image is not None
    r = blur.renderer
    assert r is not None
    t = f.timestamp_s
    sharp_end = r.expose(
        r.render_radiance(truth_at(t, fast), ROBOT.leg_segments(truth_at(t, fast))), np.random.default_rng(0)
    )
    mid = truth_at(t - 0.01, fast)
    sharp_mid = r.expose(r.render_radiance(mid, ROBOT.leg_segments(mid)), np.random.default_rng(0))
    d_end = np.abs(f.image.astype(float) - sharp_end).mean()
    d_mid = np.abs(f.image.astype(float) - sharp_mid).mean()
    assert d_mid < d_end  # the blurred frame is centred on the middle of the exposure
    assert d_mid > 0  # and it is not a sharp frame


def truth_at(t: float, twist: np.ndarray) -> np.ndarray:
    return ROBOT.move(ROBOT.home_T, twist, t)


@pytest.mark.parametrize("mode", ["geometric", "rendered"])
def test_same_seed_gives_the_same_frames_whatever_the_polling(mode: str) -> None:
    def record(seed: int, dt: float) -> list[Frame]:
        clock = VirtualClock()
        cam = _camera(clock, fps=20.0, mode=mode, seed=seed, jitter_s=0.001, drop_rate=0.2)
        cam.config  # noqa: B018 - the config is part of the camera's identity
        return _run(cam, clock, 0.3, dt)

    a, b, c = record(1, 0.001), record(1, 0.0025), record(2, 0.001)
    assert [f.seq for f in a] == [f.seq for f in b]
    for fa, fb in zip(a, b):
        assert fa.timestamp_s == fb.timestamp_s
        if mode == "rendered":
            assert fa.image is not None and fb.image is not None and np.array_equal(fa.image, fb.image)
        else:
            assert fa.measurement is not None and fb.measurement is not None
            np.testing.assert_allclose(fa.measurement.edges, fb.measurement.edges, atol=1e-9)
    assert [f.timestamp_s for f in a] != [f.timestamp_s for f in c]


def test_effects_and_faults_from_config() -> None:
    setup = default_camera_setup(ROBOT)
    text_root = {
        "sim": {
            "mode": "geometric",
            "fps": 40.0,
            "latency": 0.05,
            "noise": {"border_round_px": 1.0, "pixel_px": 0.2},
            "fault": [
                {"kind": "stall", "start": 0.2, "duration": 0.1},
                {"kind": "occlude", "start": 0.0, "leg": 3},
            ],
        }
    }
    from jointfree.config import Section

    cfg = sim_config_from_section(Section(text_root["sim"], source="test.toml", path="sim"))
    assert cfg.fps == 40.0 and cfg.latency_s == 0.05 and cfg.noise.border_round_px == 1.0
    f0 = cfg.faults[0]
    assert (f0.kind, f0.start_s, f0.end_s, f0.leg) == ("stall", 0.2, pytest.approx(0.3), None)
    assert cfg.faults[1].leg == 3 and math.isinf(cfg.faults[1].end_s)
    clock = VirtualClock()
    cam = SimCamera(ROBOT, setup, _truth(clock), clock, cfg)
    frames = _run(cam, clock, 0.5)
    assert all(
        f.measurement is not None
        and f.measurement.edge_valid is not None
        and not f.measurement.edge_valid[2].any()
        for f in frames
    )
    assert not [f for f in frames if 0.2 <= f.timestamp_s < 0.3]
    for bad, key in (
        ({"fps": -1.0}, "fps"),
        ({"modes": "x"}, "modes"),
        ({"fault": [{"kind": "melt", "start": 0}]}, "kind"),
    ):
        with pytest.raises(ConfigError, match=key):
            sim_config_from_section(Section(bad, source="bad.toml", path="sim"))


def test_render_options_from_config_and_their_refusals() -> None:
    from jointfree.config import Section

    cfg = sim_config_from_section(
        Section(
            {"mode": "rendered", "render": {"independent_noise": True, "light_dir": [0.0, 0.0, -2.0]}},
            source="test.toml",
            path="sim",
        )
    )
    assert cfg.render.independent_noise is True and cfg.render.light_dir == (0.0, 0.0, -2.0)
    assert sim_config_from_section(Section({}, source="t.toml", path="sim")).render.independent_noise is False
    for bad, key in (
        ({"light_dir": [0.0, 0.0, 0.0]}, "light_dir"),
        ({"light_dir": [1.0, 2.0]}, "light_dir"),
        ({"independent_noise": "yes"}, "independent_noise"),
    ):
        with pytest.raises(ConfigError, match=key):
            sim_config_from_section(Section({"render": bad}, source="bad.toml", path="sim"))


def test_shipped_camera_configs_load_and_run(tmp_path: Path) -> None:
    clock = VirtualClock()
    for name in ("default", "industrial_1024"):
        cam = make_sim_camera(ROBOT, _truth(clock), clock, camera=name, fps=5.0)
        assert cam.read(0.0) is not None or cam.config.latency_s > 0
    p = tmp_path / "cam.toml"
    p.write_text('mount = "eye_to_hand"\n[sim]\nmode = "geometric"\nlatncy = 0.1\n')
    with pytest.raises(ConfigError, match="latncy"):
        make_sim_camera(ROBOT, _truth(clock), clock, camera=str(p))
    assert load_toml(p).has("sim")


def test_wall_clock_read_waits_for_the_next_frame() -> None:
    clock = WallClock()

    def truth() -> tuple[float, np.ndarray]:
        return clock.now(), ROBOT.home_T

    cam = SimCamera(ROBOT, default_camera_setup(ROBOT), truth, clock, SimCameraConfig(fps=50.0))
    first = cam.read(1.0)
    second = cam.read(1.0)
    assert first is not None and second is not None and second.seq > first.seq


def test_a_late_poll_delivers_the_newest_frame_and_counts_the_rest_as_lost() -> None:
    clock = VirtualClock()
    cam = _camera(clock, fps=20.0, mode="rendered")
    clock.advance(0.5)  # nobody polled for 0.5 s: frames 0..10 are due
    f = cam.read(0.0)
    assert f is not None and f.seq == 10 and f.timestamp_s == pytest.approx(0.5)
    assert cam.stats.frames == 1 and cam.stats.last_seq == 10
    assert cam.stats.extra["superseded"] == 10 and cam.stats.extra["captured"] == 1
    clock.advance(0.05)
    g = cam.read(0.0)
    assert g is not None and g.seq == 11


def test_bad_faults_and_a_bad_truth_are_clear_errors() -> None:
    clock = VirtualClock()
    cam = _camera(clock)
    with pytest.raises(ConfigError, match=r"legs 1\.\.6"):
        cam.inject_fault("occlude", 0.0, leg=7)
    with pytest.raises(ConfigError, match="kind"):
        cam.inject_fault("melt", 0.0)
    with pytest.raises(ConfigError, match="before start"):
        cam.inject_fault("stall", 1.0, -0.5)
    bad = SimCamera(ROBOT, cam.setup, lambda: (clock.now(), ROBOT.home_T), clock)
    bad._truth = lambda: (0.0, np.full((4, 4), np.nan))  # a broken plant
    from jointfree.errors import CameraError

    with pytest.raises(CameraError, match="truth"):
        bad.read(0.0)
