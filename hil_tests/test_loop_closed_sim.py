"""The closed loop end to end on the simulator: simulated camera → law → production CanopenBank → virtual
CAN → simulated CiA 402 drives with friction → plant. Converges, reads no encoder, records a complete
session, and is deterministic for a seed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from jointfree.cli.report import plot_session, session_summary
from jointfree.control.runner import FaultSpec, SimConfig, motion_frames_after, run_sim
from jointfree.control.session import read_session, session_to_diagnosis_csv


@pytest.fixture(scope="module")
def pose_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    folder = tmp_path_factory.mktemp("pose") / "session"
    out = run_sim(
        SimConfig(camera="geometric", duration_s=4.0, pose_noise=(0.0005, 0.001), seed=3), session_dir=folder
    )
    return out.summary, folder


def test_pose_servoing_converges_through_the_virtual_can_bus(pose_run: tuple[dict, Path]) -> None:
    s, _ = pose_run
    assert s["converged"] and s["stop_reason"] == "converged"
    # the plant's truth (never seen by the controller): below the paper's λ = 8 result of 0.6 mm / 3 mrad
    assert s["error_source"] == "simulator truth"
    assert s["final_position_error_m"] < 0.6e-3 and s["final_orientation_error_rad"] < 3e-3
    assert 0.5 < s["time_to_converge_s"] < 3.0
    assert s["missed_cycles"] == 0 and s["frames_dropped"] == 0


def test_no_position_or_velocity_actual_value_is_ever_read(pose_run: tuple[dict, Path]) -> None:
    s, _ = pose_run
    assert s["forbidden_reads"] == 0


def test_the_session_is_complete_and_reads_back(pose_run: tuple[dict, Path], tmp_path: Path) -> None:
    s, folder = pose_run
    session = read_session(folder)
    assert session.summary is not None and session.summary["cycles"] == s["cycles"]
    running = [c for c in session.cycles if c["state"] == "running"]
    stopped = [c for c in session.cycles if c["state"] == "stopped"]
    assert len(running) == s["cycles"]  # convergence is judged after the cycle's command
    assert stopped and all(c["qdot_cmd"] == [0.0] * 6 for c in stopped)  # the tail after the stop
    assert session.config["law"]["name"] == "pose" and session.config["robot"]["n_legs"] == 6
    msgs = list(session.can_messages())
    # configuration (SDO), then per cycle 6 RPDOs + SYNC + 6 TPDOs, heartbeats
    assert sum(1 for m in msgs if 0x201 <= m.arbitration_id <= 0x206) >= 6 * s["cycles"]
    assert sum(1 for m in msgs if 0x601 <= m.arbitration_id <= 0x606) > 50
    assert not motion_frames_after(msgs, range(1, 7), s["stop_time_s"])  # only zeros after the stop
    summary = session_summary(session)
    assert summary["complete"] and summary["can_frames_logged"] == len(msgs)
    paths = plot_session(session, tmp_path / "plots")
    assert [Path(p).name for p in paths] == ["errors.png", "joint_velocities.png", "trajectory.png"]
    assert all(Path(p).stat().st_size > 10_000 for p in paths)
    rows = session_to_diagnosis_csv(folder, tmp_path / "d.csv")
    assert rows >= s["cycles"]
    header = (tmp_path / "d.csv").read_text().splitlines()[0]
    assert header == "t,qdot_cmd_1,qdot_cmd_2,qdot_cmd_3,qdot_cmd_4,qdot_cmd_5,qdot_cmd_6,x,y,z,rx,ry,rz"


def test_the_commanded_velocities_drive_the_truth_not_a_shortcut(pose_run: tuple[dict, Path]) -> None:
    """The measured pose follows the plant's truth (within the pose noise): the loop really closes
    through the drives."""
    _, folder = pose_run
    session = read_session(folder)
    pose, true = session.column("pose"), session.column("true_pose")
    ok = np.all(np.isfinite(pose), axis=1)
    assert ok.sum() > 20
    assert np.max(np.abs(pose[ok, :3] - true[ok, :3])) < 5e-3  # 0.5 mm σ noise
    assert np.linalg.norm(true[0, :3] - true[-1, :3]) > 0.05  # it moved ~9 cm


def test_same_seed_same_run_byte_for_byte(tmp_path: Path) -> None:
    cfg = dict(camera="geometric", duration_s=1.0, pose_noise=(0.0005, 0.001), seed=11, converge_hold_s=None)
    run_sim(SimConfig(**cfg), session_dir=tmp_path / "a")
    run_sim(SimConfig(**cfg), session_dir=tmp_path / "b")
    for name in ("cycles.jsonl", "can.log", "config.toml"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    other = run_sim(SimConfig(**{**cfg, "seed": 12}), session_dir=tmp_path / "c")
    assert other.summary["cycles"] > 0
    assert (tmp_path / "a" / "cycles.jsonl").read_bytes() != (tmp_path / "c" / "cycles.jsonl").read_bytes()


def test_same_seed_same_run_byte_for_byte_with_frame_loss_and_a_drive_fault(tmp_path: Path) -> None:
    """Frame loss draws from the seeded generator at every frame and a drive fault stops the loop: the
    same seed must still give the same cycles and the same CAN traffic, byte for byte (the pump thread
    is stopped before the first cycle, so no frame is handled at a scheduler-chosen moment)."""
    faults = ("can-loss@0.2:0.1", "drive-fault@0.7:3")
    cfg = dict(camera="geometric", duration_s=1.2, seed=5, converge_hold_s=None)
    runs = {
        name: run_sim(
            SimConfig(**{**cfg, "seed": seed}, inject=[FaultSpec.parse(f) for f in faults]),
            session_dir=tmp_path / name,
        ).summary
        for name, seed in (("a", 5), ("b", 5), ("c", 6))
    }
    assert runs["a"]["stop_reason"] == runs["b"]["stop_reason"] == "drive-fault"
    assert runs["a"]["faults"] == list(faults)
    for name in ("cycles.jsonl", "can.log"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    # without camera noise the seed only draws the lost frames: another seed loses other frames
    assert (tmp_path / "a" / "can.log").read_bytes() != (tmp_path / "c" / "can.log").read_bytes()


def test_leg_edge_servoing_converges_on_the_geometric_camera(tmp_path: Path) -> None:
    out = run_sim(
        SimConfig(camera="geometric", law="leg-edge", duration_s=5.0, pixel_noise_px=0.1),
        session_dir=tmp_path / "s",
    )
    s = out.summary
    assert s["converged"], s
    assert s["final_position_error_m"] < 1e-3 and s["final_orientation_error_rad"] < 5e-3
    assert s["max_condition_number"] < 500


@pytest.mark.parametrize("robot", ["gough_stewart", "par4"])
def test_leg_edge_servoing_on_rendered_images_converges_from_a_large_displacement(
    robot: str, tmp_path: Path
) -> None:
    # Paper 001 Fig. 15 (hexapod) and §7.3 (Par4): the edge tracker on rendered frames feeds the law, the
    # production CANopen bank drives the simulated drives; errors are the simulator's truth.
    from jointfree.control.runner import default_start_target
    from jointfree.robots import load_robot

    model = load_robot(robot)
    start, target = default_start_target(model)
    assert np.linalg.norm(start[:3] - target[:3]) > 0.05  # a large displacement, not a nudge
    out = run_sim(
        SimConfig(robot=robot, camera="rendered", law="leg-edge", duration_s=4.0), session_dir=tmp_path
    )
    s = out.summary
    assert s["converged"], s
    assert s["final_position_error_m"] < 3e-3 and s["final_orientation_error_rad"] < 1e-2
    assert s["forbidden_reads"] == 0
