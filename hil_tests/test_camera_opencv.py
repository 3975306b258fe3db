"""OpenCvCamera replays real image sequences and video files through the camera protocol: sequence
numbers, clock timestamps, drops (a missing file number), timeouts at the end, unreadable frames
reported; ``jointfree camera check`` reports them and saves a snapshot. A live V4L2 device is tested
when JOINTFREE_CAMERA_DEVICE names one."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from jointfree.cli import main
from jointfree.clock import VirtualClock, WallClock
from jointfree.drivers.opencv_camera import OpenCvCamera
from jointfree.errors import CameraError, ConfigError

CHESS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real" / "opencv_chessboard"


@pytest.fixture
def chess() -> Path:
    if not CHESS.is_dir():
        pytest.skip(f"real chessboard images not found at {CHESS}")
    return CHESS


def test_real_sequence_seq_timestamps_and_the_missing_frame(chess: Path) -> None:
    clock = VirtualClock()
    cam = OpenCvCamera(chess, clock)
    seqs, stamps = [], []
    while (f := cam.read(0.1)) is not None:
        assert f.image is not None and f.image.dtype == np.uint8 and f.image.shape == (480, 640)
        seqs.append(f.seq)
        stamps.append(f.timestamp_s)
        clock.advance(0.05)
    assert seqs == [1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14]  # there is no left10.jpg
    assert stamps == pytest.approx([0.05 * i for i in range(13)])
    st = cam.stats
    assert (st.frames, st.drops, st.timeouts) == (13, 1, 1)
    assert cam.ended
    ref = cv2.imread(str(chess / "left01.jpg"), cv2.IMREAD_GRAYSCALE)
    first = OpenCvCamera(chess / "left01.jpg", clock).read(0.1)
    assert first is not None and ref is not None and np.array_equal(first.image, ref)


def test_glob_and_loop(chess: Path) -> None:
    cam = OpenCvCamera(str(chess / "left0[1-3].jpg"), VirtualClock(), loop=True)
    frames = [cam.read(0.1) for _ in range(7)]
    seqs = [f.seq for f in frames if f is not None]
    assert seqs == [1, 2, 3, 5, 6, 7, 9]  # seq keeps counting across restarts; 4 and 8 never existed
    assert cam.stats.timeouts == 0


def test_unreadable_file_is_a_reported_drop(tmp_path: Path) -> None:
    for i in range(4):
        cv2.imwrite(str(tmp_path / f"f{i:03d}.png"), np.full((8, 8), 40 * i, np.uint8))
    (tmp_path / "f002.png").write_bytes(b"not a png")
    cam = OpenCvCamera(tmp_path, VirtualClock())
    seqs = []
    while (f := cam.read(0.1)) is not None:
        seqs.append(f.seq)
    assert seqs == [0, 1, 3]
    assert cam.stats.drops == 1 and cam.stats.extra["unreadable"] == 1


def test_video_file_replay(tmp_path: Path) -> None:
    path = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 20.0, (64, 48))
    if not w.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG video")
    for i in range(10):
        img = np.zeros((48, 64, 3), np.uint8)
        img[:, : 6 * i + 1] = 255
        w.write(img)
    w.release()
    clock = VirtualClock()
    cam = OpenCvCamera(path, clock)
    frames = []
    while (f := cam.read(0.1)) is not None:
        frames.append(f)
        clock.advance(0.05)
    assert [f.seq for f in frames] == list(range(10))
    assert frames[0].image is not None and frames[0].image.shape == (48, 64)
    # The white band grows by 6 px per frame: the frames come back in order.
    widths = [int((f.image[24] > 128).sum()) for f in frames if f.image is not None]
    assert widths == sorted(widths) and widths[-1] > widths[0]
    assert cam.settings.actual["frame_count"] == 10
    assert cam.stats.timeouts == 1


def test_bad_sources_are_camera_errors(tmp_path: Path) -> None:
    with pytest.raises(CameraError, match="no such"):
        OpenCvCamera(tmp_path / "nothing_here", WallClock())
    with pytest.raises(CameraError, match="no images"):
        OpenCvCamera(tmp_path, WallClock())
    with pytest.raises(CameraError, match="no such video device"):
        OpenCvCamera("/dev/video99", WallClock())
    (tmp_path / "x.avi").write_bytes(b"garbage")
    with pytest.raises(CameraError, match="cannot open"):
        OpenCvCamera(tmp_path / "x.avi", WallClock())
    with pytest.raises(ConfigError, match="fourcc"):
        OpenCvCamera(tmp_path, WallClock(), fourcc="XVID1")


def test_camera_check_cli(chess: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    snap = tmp_path / "snap.png"
    rc = main(
        ["camera", "check", "--device", str(chess), "--frames", "20", "--snapshot", str(snap), "--json"]
    )
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert (out["frames"], out["drops"], out["first_seq"], out["last_seq"]) == (13, 1, 1, 14)
    saved = cv2.imread(str(snap), cv2.IMREAD_GRAYSCALE)
    ref = cv2.imread(str(chess / "left14.jpg"), cv2.IMREAD_GRAYSCALE)
    assert saved is not None and ref is not None and np.array_equal(saved, ref)
    rc = main(["camera", "check", "--device", "/dev/video99"])
    err = capsys.readouterr().err
    assert rc == 2 and "/dev/video99" in err and "Traceback" not in err


@pytest.mark.hardware
@pytest.mark.skipif(
    not os.environ.get("JOINTFREE_CAMERA_DEVICE"), reason="set JOINTFREE_CAMERA_DEVICE=/dev/videoN"
)
def test_live_v4l2_device() -> None:
    dev = os.environ["JOINTFREE_CAMERA_DEVICE"]
    with OpenCvCamera(dev, WallClock(), width=640, height=480, fourcc="MJPG") as cam:
        frames = [cam.read(2.0) for _ in range(10)]
    got = [f for f in frames if f is not None]
    assert got and all(f.image is not None and f.image.ndim == 2 for f in got)
    assert [f.seq for f in got] == sorted(f.seq for f in got)
    assert cam.stats.frames == len(got)
