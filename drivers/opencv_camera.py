"""An OpenCV camera: a V4L2 device (/dev/videoN), a video file, or an image sequence, behind the
:class:`jointfree.drivers.camera.Camera` protocol.

Live devices are opened with ``cv2.VideoCapture(path, cv2.CAP_V4L2)`` and the requested resolution,
frame rate, FourCC (MJPG, YUYV…) and exposure; what the driver accepted is read back and kept in
:attr:`OpenCvCamera.settings` (a request the device ignores is reported, never assumed). A grabber
thread keeps only the newest frame: a frame overwritten before :meth:`OpenCvCamera.read` took it is a
*drop* (a gap in ``seq``), a read that waits longer than its timeout returns None and counts a
*timeout*. Timestamps are taken on the run's clock right after the grab.

Files and image sequences replay the same way, one frame per read, without a thread. An image sequence
(a folder, or a glob) is ordered by the number in each file name when every name has one — then a
missing number (left09, left11) is a drop, as it would be on a live camera. Frames are delivered grey
(uint8, H×W), as the vision code expects.
"""

from __future__ import annotations

import glob as globmod
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from jointfree.clock import Clock
from jointfree.drivers.camera import CameraStats, Frame
from jointfree.errors import CameraError, ConfigError

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"}
VIDEO_SUFFIXES = {".mp4", ".avi", ".mkv", ".mov", ".webm", ".mjpeg", ".mjpg", ".m4v"}
FOURCCS = ("MJPG", "YUYV", "YUY2", "GREY", "H264", "NV12")


@dataclass
class CameraSettings:
    """Requested vs. accepted settings (the values read back from the device; None = not readable)."""

    requested: dict[str, object]
    actual: dict[str, object]
    accepted: dict[str, bool]


def _to_grey(img: np.ndarray) -> np.ndarray:
    if img.ndim == 2:
        return img if img.dtype == np.uint8 else cv2.convertScaleAbs(img)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


def _numbered(paths: list[Path]) -> list[tuple[int, Path]] | None:
    nums = []
    for p in paths:
        m = re.search(r"(\d+)(?!.*\d)", p.stem)
        if m is None:
            return None
        nums.append((int(m[1]), p))
    if len({n for n, _ in nums}) != len(nums):
        return None
    return sorted(nums)


class OpenCvCamera:
    """A camera on a V4L2 device, a video file or an image sequence.

    Args:
        source: ``/dev/videoN``, an integer N, a video file, a folder of images, or a glob of images.
        clock: the run's clock; frame timestamps are ``clock.now()`` right after each grab.
        width, height, fps, fourcc, exposure: requested device settings (devices only); ``exposure`` in
            the driver's units (V4L2: 100 µs steps) switches auto exposure off.
        loop: replay a file or sequence forever instead of ending.
    """

    def __init__(
        self,
        source: str | int | Path,
        clock: Clock,
        *,
        width: int | None = None,
        height: int | None = None,
        fps: float | None = None,
        fourcc: str | None = None,
        exposure: float | None = None,
        loop: bool = False,
    ) -> None:
        self.clock = clock
        self.loop = loop
        self._stats = CameraStats()
        self._cap: cv2.VideoCapture | None = None
        self._files: list[tuple[int, Path]] = []
        self._index = 0
        self._seq = -1
        self._thread: threading.Thread | None = None
        self._cond = threading.Condition()
        self._latest: Frame | None = None
        self._running = False
        self._grab_error: str | None = None
        self.ended = False
        self._seq_offset = 0  # replay with loop=True: seq keeps counting across restarts
        self._seq_base = 0
        requested = {"width": width, "height": height, "fps": fps, "fourcc": fourcc, "exposure": exposure}
        self.settings = CameraSettings(
            requested={k: v for k, v in requested.items() if v is not None}, actual={}, accepted={}
        )
        if fourcc is not None and (len(fourcc) != 4 or fourcc.upper() not in FOURCCS):
            raise ConfigError("camera", "fourcc", f"expected one of {', '.join(FOURCCS)}, got {fourcc!r}")
        for key, val in (("width", width), ("height", height), ("fps", fps)):
            if val is not None and not val > 0:
                raise ConfigError("camera", key, f"expected a positive number, got {val}")

        self.kind, self.name = self._classify(source)
        if self.kind == "device":
            self._open_device(width, height, fps, fourcc, exposure)
        elif self.kind == "video":
            cap = cv2.VideoCapture(self.name)
            if not cap.isOpened():
                raise CameraError(f"{self.name}: OpenCV cannot open this video file")
            self._cap = cap
            self.settings.actual = self._read_back(cap)
        else:
            if not self._files:
                raise CameraError(f"{self.name}: no images found")

    # -- Camera protocol -------------------------------------------------------------------------
    @property
    def stats(self) -> CameraStats:
        return self._stats

    def read(self, timeout_s: float) -> Frame | None:
        """The next frame, or None after ``timeout_s`` (live) / at the end of a replay (counted as a timeout)."""
        if self.kind == "device":
            return self._read_live(timeout_s)
        frame = self._read_replay()
        if frame is None:
            self._stats.timeouts += 1
            return None
        self._stats.record(frame.seq)
        return frame

    def close(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def __enter__(self) -> OpenCvCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- opening ---------------------------------------------------------------------------------
    def _classify(self, source: str | int | Path) -> tuple[str, str]:
        if isinstance(source, int) or (isinstance(source, str) and source.isdigit()):
            return "device", f"/dev/video{int(source)}"
        s = str(source)
        if s.startswith("/dev/"):
            return "device", s
        p = Path(s)
        if p.is_dir():
            files = sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
        elif any(ch in s for ch in "*?["):
            files = sorted(Path(q) for q in globmod.glob(s) if Path(q).suffix.lower() in IMAGE_SUFFIXES)
        elif p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES:
            files = [p]
        elif p.is_file():
            return "video", s
        else:
            raise CameraError(f"{s}: no such device, file, folder or image pattern")
        numbered = _numbered(files)
        self._files = numbered if numbered is not None else list(enumerate(files))
        return "sequence", s

    def _open_device(
        self,
        width: int | None,
        height: int | None,
        fps: float | None,
        fourcc: str | None,
        exposure: float | None,
    ) -> None:
        if not Path(self.name).exists():
            raise CameraError(f"{self.name}: no such video device")
        cap = cv2.VideoCapture(self.name, cv2.CAP_V4L2)
        if not cap.isOpened():
            raise CameraError(f"{self.name}: cannot open with V4L2 (busy, or not a capture device)")
        acc = self.settings.accepted
        # FourCC first: on V4L2 the resolution/rate choices depend on the pixel format.
        if fourcc is not None:
            acc["fourcc"] = bool(cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*fourcc.upper())))
        if width is not None:
            acc["width"] = bool(cap.set(cv2.CAP_PROP_FRAME_WIDTH, width))
        if height is not None:
            acc["height"] = bool(cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height))
        if fps is not None:
            acc["fps"] = bool(cap.set(cv2.CAP_PROP_FPS, fps))
        if exposure is not None:
            # V4L2 through OpenCV: auto exposure 1 = manual, 3 = aperture priority (auto).
            manual = bool(cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1))
            acc["exposure"] = manual and bool(cap.set(cv2.CAP_PROP_EXPOSURE, exposure))
        self._cap = cap
        self.settings.actual = self._read_back(cap)
        self._running = True
        self._thread = threading.Thread(target=self._grab_loop, name=f"camera {self.name}", daemon=True)
        self._thread.start()

    @staticmethod
    def _read_back(cap: cv2.VideoCapture) -> dict[str, object]:
        code = int(cap.get(cv2.CAP_PROP_FOURCC))
        fourcc = "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4)) if code > 0 else None
        return {
            "width": int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) or None,
            "height": int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) or None,
            "fps": float(cap.get(cv2.CAP_PROP_FPS)) or None,
            "fourcc": fourcc,
            "exposure": float(cap.get(cv2.CAP_PROP_EXPOSURE)),
            "frame_count": int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or None,
        }

    # -- live ------------------------------------------------------------------------------------
    def _grab_loop(self) -> None:
        assert self._cap is not None
        failures = 0
        while self._running:
            ok, img = self._cap.read()
            t = self.clock.now()
            if not ok or img is None:
                failures += 1
                if failures >= 50:
                    self._grab_error = "the device stopped delivering frames"
                    with self._cond:
                        self._cond.notify_all()
                    return
                time.sleep(0.01)
                continue
            failures = 0
            self._seq += 1
            frame = Frame(seq=self._seq, timestamp_s=t, image=_to_grey(img))
            with self._cond:
                self._latest = frame  # an untaken older frame is overwritten: a drop, seen as a seq gap
                self._cond.notify_all()

    def _read_live(self, timeout_s: float) -> Frame | None:
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            while self._latest is None:
                if self._grab_error is not None:
                    raise CameraError(f"{self.name}: {self._grab_error}")
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    self._stats.timeouts += 1
                    return None
                self._cond.wait(remaining)
            frame, self._latest = self._latest, None
        self._stats.record(frame.seq)
        return frame

    # -- replay ----------------------------------------------------------------------------------
    def _read_replay(self) -> Frame | None:
        if self.kind == "video":
            assert self._cap is not None
            pos = int(self._cap.get(cv2.CAP_PROP_POS_FRAMES))
            ok, img = self._cap.read()
            if (not ok or img is None) and self.loop and pos > 0:
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                self._seq_offset = self._seq_offset + pos
                pos = 0
                ok, img = self._cap.read()
            if not ok or img is None:
                self.ended = True
                return None
            seq = pos + self._seq_offset
            return Frame(seq=seq, timestamp_s=self.clock.now(), image=_to_grey(img))
        while True:
            if self._index >= len(self._files):
                if not self.loop:
                    self.ended = True
                    return None
                self._index = 0
                self._seq_base += self._files[-1][0] + 1
            number, path = self._files[self._index]
            self._index += 1
            loaded = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if loaded is None:
                # A corrupt or unreadable file is a lost frame, reported as such (a seq gap), not hidden.
                self._stats.extra["unreadable"] = self._stats.extra.get("unreadable", 0) + 1
                continue
            return Frame(seq=number + self._seq_base, timestamp_s=self.clock.now(), image=_to_grey(loaded))
