"""``jointfree camera check|calibrate``: open a camera, grab frames, report rate and losses; calibrate.

``check`` works on a V4L2 device (``--device /dev/video0`` or ``0``) and equally on a video file or an
image sequence (a folder or a glob), which is how it is tested. ``calibrate`` is provided by
:mod:`jointfree.vision.calibrate_cli` (``add_arguments(parser)``, ``run(args) -> int``), imported only
when the camera commands are built; if it is missing, the command says so and exits 2.
"""

from __future__ import annotations

import argparse
import importlib
import time
from pathlib import Path
from typing import Any

import cv2
from rich.console import Console
from rich.table import Table

from jointfree.cli.common import print_json
from jointfree.clock import WallClock
from jointfree.errors import CameraError, ConfigError, JointfreeError

CALIBRATE_MODULE = "jointfree.vision.calibrate_cli"


class CalibrationUnavailable(JointfreeError):
    """The camera calibration command's module is missing or broken."""


def register(sub: argparse._SubParsersAction) -> None:
    cam = sub.add_parser("camera", help="camera commissioning: check a camera, calibrate it")
    csub = cam.add_subparsers(dest="camera_command", metavar="check|calibrate", required=True)

    chk = csub.add_parser(
        "check", help="open, grab N frames, report fps, drops and timeouts, save a snapshot"
    )
    chk.add_argument(
        "--device", required=True, help="/dev/videoN, N, a video file, an image folder or a glob"
    )
    chk.add_argument("--frames", type=int, default=30, help="frames to grab (default 30)")
    chk.add_argument("--width", type=int)
    chk.add_argument("--height", type=int)
    chk.add_argument("--fps", type=float)
    chk.add_argument("--fourcc", help="MJPG, YUYV, …")
    chk.add_argument("--exposure", type=float, help="manual exposure in the driver's units (V4L2: 100 µs)")
    chk.add_argument("--timeout", type=float, default=1.0, help="seconds to wait for each frame (default 1)")
    chk.add_argument(
        "--snapshot",
        default="camera_snapshot.png",
        help="where to save the last frame (default ./camera_snapshot.png)",
    )
    chk.add_argument("--json", action="store_true", help="print JSON")
    chk.set_defaults(func=_check)

    cal = csub.add_parser("calibrate", help="camera intrinsics from pattern views (vision module)")
    try:
        module = importlib.import_module(CALIBRATE_MODULE)
        module.add_arguments(cal)
        cal.set_defaults(func=module.run)
    except Exception as exc:  # missing or broken: only this command is affected
        reason = f"{type(exc).__name__}: {exc}"
        cal.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)

        def unavailable(args: argparse.Namespace, reason: str = reason) -> int:
            raise CalibrationUnavailable(
                f"camera calibration is not available ({CALIBRATE_MODULE}: {reason})"
            )

        cal.set_defaults(func=unavailable)


def _check(args: argparse.Namespace) -> int:
    from jointfree.drivers.opencv_camera import OpenCvCamera

    if not 0 < args.frames <= 100000:
        raise ConfigError("command line", "--frames", f"expected 1…100000, got {args.frames}")
    if not 0 < args.timeout <= 60:
        raise ConfigError("command line", "--timeout", f"expected 0 < seconds <= 60, got {args.timeout}")
    clock = WallClock()
    cam = OpenCvCamera(
        args.device,
        clock,
        width=args.width,
        height=args.height,
        fps=args.fps,
        fourcc=args.fourcc,
        exposure=args.exposure,
    )
    last = None
    first_t = last_t = None
    delivered = 0
    t0 = time.monotonic()
    try:
        for _ in range(args.frames):
            frame = cam.read(args.timeout)
            if frame is None:
                if cam.kind != "device" and cam.ended:
                    break
                continue
            delivered += 1
            last = frame
            first_t = frame.timestamp_s if first_t is None else first_t
            last_t = frame.timestamp_s
        elapsed = time.monotonic() - t0
    finally:
        cam.close()
    if last is None or last.image is None:
        raise CameraError(f"{args.device}: no frame within {args.timeout:g} s")
    snap = Path(args.snapshot)
    if not cv2.imwrite(str(snap), last.image):
        raise CameraError(f"{snap}: could not write the snapshot")
    fps = (
        (delivered - 1) / (last_t - first_t)
        if delivered > 1 and last_t and first_t is not None and last_t > first_t
        else None
    )
    st = cam.stats
    out: dict[str, Any] = {
        "device": args.device,
        "kind": cam.kind,
        "frames": st.frames,
        "drops": st.drops,
        "timeouts": st.timeouts,
        "unreadable": int(st.extra.get("unreadable", 0)),
        "first_seq": None if st.last_seq is None else st.last_seq - st.frames - st.drops + 1,
        "last_seq": st.last_seq,
        "fps_measured": fps,
        "elapsed_s": elapsed,
        "width": int(last.image.shape[1]),
        "height": int(last.image.shape[0]),
        "requested": cam.settings.requested,
        "accepted": cam.settings.accepted,
        "actual": cam.settings.actual,
        "snapshot": str(snap),
    }
    if args.json:
        print_json(out)
        return 0
    table = Table(title=f"camera {args.device} ({cam.kind})", show_header=False)
    table.add_column("key")
    table.add_column("value")
    for k, v in out.items():
        if k == "fps_measured":
            v = "—" if v is None else f"{v:.1f}"
        table.add_row(k, str(v))
    Console().print(table)
    return 0
