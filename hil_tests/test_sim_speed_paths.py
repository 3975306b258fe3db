"""The simulator's fast paths compute what the straightforward ones do, and the controller's own model.

Issue 11 made the simulator faster; every shortcut it took is checked here against the way it replaced:

* the fast closed loop's plant batches its 1 kHz effect steps between frames — bit-identical to the
  stepwise loop, also across a hard stop;
* the loop's rotation vector and angle in closed form — scipy's to rounding, over the whole range;
* the virtual CAN channel copies frames with the ``Message`` constructor — the same frames python-can's
  ``VirtualBus`` delivers;
* the geometric camera's ray/cylinder test by dot products — the cross-product formula it replaced;
* the simulator's own camera (rendered images + the loop's vision) runs in the fast loop.

And ``SimConfig.model``: the controller uses the model while the world keeps its robot and truth.
No timing is asserted (``jointfree bench`` measures speed).
"""

from __future__ import annotations

import uuid
from pathlib import Path

import can
import numpy as np
import pytest
from can.interfaces.virtual import VirtualBus
from scipy.spatial.transform import Rotation

from jointfree import load_robot
from jointfree.control.kinematics.base import rotation_angle, rotation_from_rotvec, rotvec_from_pose
from jointfree.control.kinematics.distance_leg import DistanceLegRobot
from jointfree.control.laws.kinematic_sim import (
    GeometricFeatureCamera,
    KinematicPlant,
    SimulatedCameraFeatures,
    run_closed_loop,
)
from jointfree.control.loop import pose_errors
from jointfree.control.runner import (
    SimConfig,
    build_law,
    geometry_sha256,
    prepare_sim,
    rendered_vision,
    run_sim,
)
from jointfree.errors import ConfigError
from jointfree.sim_backends import camera_geometric as cg
from jointfree.sim_backends.effects import EffectSpec
from jointfree.sim_backends.hil import VirtualChannelBus

HEXAPOD = "gough_stewart"


# -- the fast loop's plant ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    "effects",
    [
        [EffectSpec("deadband", None, 2e-4)],
        [
            EffectSpec("delay", None, 0.0035),
            EffectSpec("lag", None, 0.02),
            EffectSpec("gain", 2, 0.8),
            EffectSpec("deadband", None, 1e-4),
            EffectSpec("saturation", None, 0.045),
            EffectSpec("backlash", None, 2e-4),
        ],
    ],
    ids=["friction", "all-effects"],
)
def test_batched_plant_steps_equal_the_stepwise_loop_bit_for_bit(effects: list[EffectSpec]) -> None:
    robot = load_robot(HEXAPOD)
    fast = KinematicPlant(robot, robot.home_T, effects=effects)
    slow = KinematicPlant(robot, robot.home_T, effects=effects)
    slow._advance_free = lambda *_: False  # type: ignore[method-assign]  # always the stepwise loop
    rng = np.random.default_rng(3)
    hi = robot.joint_limits[0, 1]
    batched = held = 0
    for k in range(100):
        # Small random commands; a long push on leg 1 in between reaches its hard stop, where the
        # batch gives way to the stepwise loop.
        c = rng.normal(0.0, 2e-3, 6)
        if 20 <= k < 80:
            c[0] = 0.05
        fast.advance(c, 1 / 30)
        slow.advance(c, 1 / 30)
        held += int(fast.q[0] == hi)
        batched += int(np.all((fast.q > robot.joint_limits[:, 0]) & (fast.q < robot.joint_limits[:, 1])))
        assert np.array_equal(fast.q, slow.q), k
        assert np.array_equal(fast.T, slow.T), k
        assert np.array_equal(fast.effects.motor_m, slow.effects.motor_m), k  # type: ignore[union-attr]
    assert held > 5  # the stop was reached and held for a while …
    assert batched > 20  # … and the other periods ran batched


# -- closed-form rotations ---------------------------------------------------------------------------
def test_closed_form_rotation_vector_and_angle_match_scipy_over_the_whole_range() -> None:
    """kinematics.base's closed forms (Rodrigues both ways, the angle) against scipy, from 0 to π."""
    rng = np.random.default_rng(0)
    for angle in (0.0, 1e-12, 1e-7, 1e-3, 0.3, 1.5, 2.9, 3.1, np.pi - 1e-6):
        for _ in range(50):
            axis = rng.normal(size=3)
            w = axis / np.linalg.norm(axis) * angle
            T = np.eye(4)
            T[:3, :3] = Rotation.from_rotvec(w).as_matrix()
            ref = Rotation.from_matrix(T[:3, :3]).as_rotvec()
            assert np.allclose(rotvec_from_pose(T), ref, rtol=1e-12, atol=1e-15), angle
            assert np.abs(rotation_from_rotvec(w) - T[:3, :3]).max() < 1e-15, angle
            assert abs(rotation_angle(T[:3, :3]) - np.linalg.norm(ref)) < 1e-12
    A, B = np.eye(4), np.eye(4)
    B[:3, :3] = Rotation.from_rotvec([0.0, 0.0, 0.25]).as_matrix()
    B[:3, 3] = [0.003, 0.004, 0.0]
    pos, rot = pose_errors(B, A)
    assert pos == pytest.approx(0.005) and rot == pytest.approx(0.25, abs=1e-15)


# -- the virtual CAN channel -------------------------------------------------------------------------
def test_virtual_channel_bus_delivers_what_python_can_virtual_bus_does() -> None:
    channel = f"jointfree-test-{uuid.uuid4().hex[:10]}"
    fast = VirtualChannelBus(channel=channel, receive_own_messages=False, preserve_timestamps=True)
    plain = VirtualBus(channel=channel, receive_own_messages=False, preserve_timestamps=True)
    listener = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        frames = [
            can.Message(arbitration_id=0x201, data=b"\x0f\x00\x10\x27\x00\x00", is_extended_id=False),
            can.Message(arbitration_id=0x080, data=b"", is_extended_id=False, timestamp=1.5),
            can.Message(arbitration_id=0x581, is_remote_frame=True, dlc=8, is_extended_id=False),
            can.Message(arbitration_id=0x12345, data=b"\x01", is_extended_id=True),
        ]
        got = []
        for sender in (fast, plain):
            for m in frames:
                sender.send(m)
            got.append([listener.recv(timeout=1.0) for _ in frames])
        for a, b in zip(*got):
            assert a is not None and b is not None
            assert a.equals(b, timestamp_delta=None)  # id, data, dlc, flags, channel
            assert a.is_rx and b.is_rx and a.timestamp == b.timestamp
        # Each receiver gets its own copy: changing it changes nothing the sender or others hold.
        got[0][0].data[0] = 0xFF
        assert frames[0].data[0] == 0x0F
        assert plain.recv(timeout=1.0).data[0] == 0x0F  # the fast bus's first frame, as plain saw it
    finally:
        for b in (fast, plain, listener):
            b.shutdown()


# -- the geometric camera's occlusion test -----------------------------------------------------------
def _hidden_by_cylinders_by_cross_products(
    points: np.ndarray, p0: np.ndarray, u: np.ndarray, lengths: np.ndarray, radius: float, own: np.ndarray
) -> np.ndarray:
    """The formula the camera used before (cross products of (k, m, n, 3) arrays), as the reference."""
    r = points[:, :, None, :]
    U, P0 = u[:, None], p0[:, None]
    a = np.cross(r, U)
    hm = np.cross(P0, U)
    A, B = np.sum(a * a, -1), np.sum(a * hm, -1)
    C = np.sum(hm * hm, -1) - radius**2
    disc = B * B - A * C
    ok = (disc > 0) & (A > 1e-18)
    t = (B - np.sqrt(np.where(ok, disc, 0.0))) / np.where(ok, A, 1.0)
    s = np.sum((t[..., None] * r - P0) * U, -1)
    hit = ok & (t > 1e-6) & (t < 1.0 - 1e-6) & (s >= 0) & (s <= lengths[:, None])
    hit[:, np.arange(points.shape[1]), own] = False
    return np.any(hit, axis=2)


def test_ray_cylinder_occlusion_by_dot_products_equals_the_cross_product_formula() -> None:
    rng = np.random.default_rng(7)
    k, m, n = 40, 96, 6
    points = rng.normal(0.0, 0.3, (k, m, 3)) + np.array([0.0, 0.0, 0.9])
    p0 = rng.normal(0.0, 0.2, (k, n, 3)) + np.array([0.0, 0.0, 0.7])
    u = rng.normal(size=(k, n, 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    lengths = rng.uniform(0.1, 0.5, (k, n))
    own = rng.integers(0, n, m)
    fast = cg._hidden_by_cylinders(points, p0, u, lengths, 0.05, own)
    ref = _hidden_by_cylinders_by_cross_products(points, p0, u, lengths, 0.05, own)
    assert 0.05 < ref.mean() < 0.95  # both outcomes are exercised
    assert np.array_equal(fast, ref)


# -- the simulator's camera in the fast loop ---------------------------------------------------------
def test_the_fast_loop_runs_on_rendered_frames_through_the_loops_own_vision() -> None:
    cfg = SimConfig(robot=HEXAPOD, law="pose", camera="rendered")
    prep = prepare_sim(cfg)
    robot, setup = prep.robot, prep.setup
    fps = 1.0 / prep.period
    law = build_law(cfg, robot, setup, prep.target_T, None)
    cam = SimulatedCameraFeatures(
        robot, setup, rendered_vision("pose", robot, setup, [law], None), fps=fps, start_T=prep.start_T
    )
    plant = KinematicPlant(robot, prep.start_T, effects=prep.effects)
    trace = run_closed_loop(law, plant, cam, duration_s=4 / fps, rate_hz=fps)
    assert trace.stop_reason is None and len(trace.t_s) == 5
    # The pattern pose measured on the rendered frames drives the platform towards the target.
    pos0, _ = pose_errors(trace.base_T_platform[0], prep.target_T)
    pos1, _ = pose_errors(trace.base_T_platform[-1], prep.target_T)
    assert pos1 < pos0
    # The geometric mode of the same camera gives the simulator's features (the frame's measurement):
    # the pattern pose of the true pose, as the fast loop's own geometric camera computes it.
    geo = SimulatedCameraFeatures(robot, setup, mode="geometric", fps=fps, start_T=prep.start_T)
    m = geo.measure(prep.start_T, 0.0)
    ref = GeometricFeatureCamera(robot, setup).measure(prep.start_T, 0.0)
    assert np.allclose(m.cam_T_pattern, ref.cam_T_pattern, atol=1e-12)
    with pytest.raises(Exception, match="no frame"):
        geo.measure(prep.start_T, 0.5 / fps)  # off the camera's frame grid


def test_the_fast_loop_leg_edge_vision_tracks_rendered_legs() -> None:
    cfg = SimConfig(robot=HEXAPOD, law="leg-edge", camera="rendered")
    prep = prepare_sim(cfg)
    robot, setup = prep.robot, prep.setup
    law = build_law(cfg, robot, setup, prep.target_T, prep.start_T)
    vision = rendered_vision("leg-edge", robot, setup, [law], prep.start_T)
    cam = SimulatedCameraFeatures(robot, setup, vision, fps=1.0 / prep.period, start_T=prep.start_T)
    meas = cam.measure(prep.start_T, 0.0)
    truth = GeometricFeatureCamera(robot, setup).measure(prep.start_T, 0.0)
    valid = np.all(meas.edge_valid, axis=1)
    assert valid.sum() >= 5
    # Every tracked edge is the true one (sign-free): within a few mrad of the exact normal.
    dots = np.abs(np.sum(meas.edges[valid] * truth.edges[valid], axis=-1))
    assert np.all(dots > np.cos(5e-3))


# -- the controller's own model ----------------------------------------------------------------------
def _shifted(robot: DistanceLegRobot, seed: int, sigma_m: float) -> DistanceLegRobot:
    rng = np.random.default_rng(seed)
    return robot.with_joints(
        robot.base_joints_m + rng.normal(0.0, sigma_m, robot.base_joints_m.shape),
        robot.platform_joints_m + rng.normal(0.0, sigma_m, robot.platform_joints_m.shape),
    )


def _landing_m(robot: DistanceLegRobot, **kw: object) -> float:
    """True final position error of a leg-edge run from 20 mm / 0.05 rad off home to home, m."""
    home = robot.components(robot.home_T)
    cfg = SimConfig(
        robot=robot,
        law="leg-edge",
        start=home + np.array([0.012, -0.01, 0.012, 0.03, -0.02, 0.04]),
        target=home,
        camera="geometric",
        duration_s=4.0,
        converge_hold_s=None,
        tail_s=0.0,
        **kw,  # type: ignore[arg-type]
    )
    out = run_sim(cfg)
    assert out.summary["stop_reason"] == "duration", out.summary["stop_message"]
    assert out.summary["forbidden_reads"] == 0
    return float(out.summary["final_position_error_m"])  # against the simulator's truth


def test_the_controller_uses_its_model_while_the_world_keeps_its_robot_and_truth() -> None:
    nominal = load_robot(HEXAPOD)
    assert isinstance(nominal, DistanceLegRobot)
    other = _shifted(nominal, 5, 2e-3)  # joint centres ~2 mm off: what a calibration corrects
    # Leg-edge servoing lands where the TRUE robot shows the MODEL's target features.
    exact = _landing_m(nominal)  # model = world = truth
    wrong_model = _landing_m(nominal, model=other)  # the controller believes the shifted geometry
    right_model = _landing_m(nominal, truth=other, model=other)  # the truth IS the shifted geometry
    wrong_for_truth = _landing_m(nominal, truth=other)  # nominal model of a shifted truth
    assert exact < 1e-3 and right_model < 1e-3
    assert wrong_model > 3 * exact and wrong_for_truth > 3 * right_model
    assert wrong_model > 2e-3 and wrong_for_truth > 2e-3


def test_the_true_platform_starts_at_the_start_pose_and_the_summary_names_the_model() -> None:
    nominal = load_robot(HEXAPOD)
    assert isinstance(nominal, DistanceLegRobot)
    other = _shifted(nominal, 6, 2e-3)
    first: list[dict] = []
    cfg = SimConfig(
        robot=nominal, truth=other, model=other, camera="geometric", duration_s=0.1, converge_hold_s=None
    )
    out = run_sim(cfg, on_cycle=lambda rec: first.append(rec) if not first else None)
    start = prepare_sim(cfg).start_T
    true0 = np.asarray(first[0]["true_pose"])
    assert np.allclose(true0[:3], start[:3, 3], atol=1e-9)
    assert np.allclose(true0[3:], rotvec_from_pose(start), atol=1e-9)
    # an in-memory model derived from the robot's file is said to be derived, not the file's
    assert out.summary["model"] == f"{other.name} (in-memory, derived from {nominal.source})"
    assert out.summary["model_geometry_sha256"] == geometry_sha256(other) != geometry_sha256(nominal)
    assert out.summary["robot"] == nominal.name


def test_the_session_records_a_derived_model_with_its_geometry(tmp_path: Path) -> None:
    """config.toml's [model] of a model built in memory (``with_joints``) holds "derived" and the whole
    geometry (hash checked); a model object equal to its file, or the file itself, is that file."""
    import tomllib

    nominal = load_robot(HEXAPOD)
    assert isinstance(nominal, DistanceLegRobot)
    derived = _shifted(nominal, 7, 1e-3)
    copy = nominal.with_joints(nominal.base_joints_m, nominal.platform_joints_m)
    records = {}
    for name, model in (("derived", derived), ("copy", copy), ("file", str(nominal.source))):
        cfg = SimConfig(robot=nominal, model=model, camera="geometric", duration_s=0.05, converge_hold_s=None)
        run_sim(cfg, session_dir=tmp_path / name)
        records[name] = tomllib.loads((tmp_path / name / "config.toml").read_text())["model"]
    d = records["derived"]
    assert d["derived"] is True and d["source"] == f"in-memory, derived from {nominal.source}"
    assert np.allclose(d["geometry"]["base_joints_m"], derived.base_joints_m, rtol=0, atol=0)
    assert d["geometry_sha256"] == geometry_sha256(derived) != geometry_sha256(nominal)
    for name in ("copy", "file"):
        assert "derived" not in records[name] and "geometry" not in records[name]
        assert records[name]["source"] == nominal.source
        assert records[name]["geometry_sha256"] == geometry_sha256(nominal)


def test_a_model_of_another_machine_is_refused_before_anything_is_built() -> None:
    with pytest.raises(ConfigError, match="--model"):
        prepare_sim(SimConfig(robot=HEXAPOD, model="five_bar", camera="geometric"))


@pytest.mark.parametrize("option", ["--start", "--target"])
def test_a_pose_outside_the_models_limits_is_refused_naming_the_model(option: str) -> None:
    """The supervisor enforces the MODEL's limits: a start or target inside the robot's limits but not
    the model's is refused before anything is built, and the message says it is the model's."""
    from dataclasses import replace

    nominal = load_robot(HEXAPOD)
    cfg = SimConfig(robot=nominal, camera="geometric")
    prepared = prepare_sim(cfg)  # inside the robot's own limits
    this, other = (prepared.start_T, prepared.target_T)[:: 1 if option == "--start" else -1]
    q_this, q_other = nominal.ikm(this), nominal.ikm(other)
    i = int(np.argmax(np.abs(q_this - q_other)))  # the leg whose stroke can hold one pose and not the other
    limits = np.array(nominal.joint_limits, dtype=float)
    limits[i, 0 if q_this[i] < q_other[i] else 1] = 0.5 * (q_this[i] + q_other[i])
    narrow = replace(nominal, joint_limits=limits)
    poses = {"start": prepared.start_c, "target": prepared.target_c}  # the same poses for every run
    with pytest.raises(ConfigError, match=rf"{option}.*leg {i + 1} of the controller's model") as exc:
        prepare_sim(SimConfig(robot=nominal, model=narrow, camera="geometric", **poses))
    assert "the robot" not in str(exc.value)
    with pytest.raises(
        ConfigError, match=rf"{option}.*leg {i + 1} of the robot \("
    ):  # the world's own limits
        prepare_sim(SimConfig(robot=narrow, camera="geometric", **poses))
