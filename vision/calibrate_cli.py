"""``jointfree camera calibrate IMAGES… --pattern chessboard|circles --size 9x6 --square 0.025
[--out FILE] [--json]``: intrinsic calibration from image files.

The command group module (``jointfree.cli.camera``) adds the subcommand and calls :func:`add_arguments`
on its parser and :func:`run` as its function. ``--out`` writes a camera TOML whose ``[intrinsics]``
table :meth:`jointfree.vision.camera_model.CameraModel.from_file` reads (and ``[camera]`` configs use).
"""

from __future__ import annotations

import argparse
import glob
import re
from pathlib import Path

from jointfree.errors import CalibrationError, ConfigError
from jointfree.vision.calibration import CalibrationPattern, calibrate_images
from jointfree.vision.pattern_pose import Chessboard, CircleGrid


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``camera calibrate``."""
    parser.add_argument("images", nargs="+", metavar="IMAGE", help="image files (globs are expanded)")
    parser.add_argument(
        "--pattern", choices=("chessboard", "circles"), default="chessboard", help="calibration target"
    )
    parser.add_argument(
        "--size",
        required=True,
        help="inner corners (chessboard) or circles (grid) per row x per column, e.g. 9x6",
    )
    parser.add_argument(
        "--square",
        type=float,
        default=0.025,
        help="chessboard square side or circle spacing, m (default 0.025; intrinsics do not depend on it)",
    )
    parser.add_argument(
        "--asymmetric", action="store_true", help="circles: OpenCV's asymmetric (staggered) grid"
    )
    parser.add_argument("--out", help="write the intrinsics as a camera TOML file ([intrinsics] table)")
    parser.add_argument("--json", action="store_true", help="print JSON")


def parse_size(text: str) -> tuple[int, int]:
    """``"9x6"`` → (9, 6); a clear error otherwise."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX×,]\s*(\d+)\s*", text)
    if not m or int(m.group(1)) < 2 or int(m.group(2)) < 2:
        raise ConfigError(
            "command line", "--size", f"expected COLSxROWS with both >= 2 (e.g. 9x6), got {text!r}"
        )
    return int(m.group(1)), int(m.group(2))


def _expand(patterns: list[str]) -> list[str]:
    files: list[str] = []
    for p in patterns:
        matches = sorted(glob.glob(p)) if any(c in p for c in "*?[") else [p]
        if not matches:
            raise CalibrationError(f"no file matches {p!r}")
        files.extend(matches)
    return files


def pattern_from_args(args: argparse.Namespace) -> CalibrationPattern:
    cols, rows = parse_size(args.size)
    if not (args.square > 0):
        raise ConfigError("command line", "--square", f"expected a positive length in m, got {args.square}")
    if args.pattern == "chessboard":
        return Chessboard(cols, rows, float(args.square))
    return CircleGrid(cols, rows, float(args.square), asymmetric=bool(args.asymmetric))


def run(args: argparse.Namespace) -> int:
    """Calibrate, print the result (rich table or JSON), write ``--out``. Exit 0; errors raise
    :class:`CalibrationError`/:class:`ConfigError`, which the CLI prints as one line (exit 2)."""
    pattern = pattern_from_args(args)
    files = _expand(list(args.images))
    result = calibrate_images(files, pattern)
    out_path = None
    if args.out:
        out_path = result.write_toml(Path(args.out))
    if args.json:
        from jointfree.cli.common import print_json

        data = result.to_json_dict()
        data["out"] = str(out_path) if out_path else None
        print_json(data)
        return 0
    from rich.console import Console
    from rich.table import Table

    console = Console()
    cam = result.camera
    table = Table(title=f"camera calibration: {result.n_views} views, RMS {result.rms_px:.3f} px")
    table.add_column("parameter")
    table.add_column("value", justify="right")
    table.add_column("std", justify="right")
    for key, value in (("fx", cam.fx), ("fy", cam.fy), ("cx", cam.cx), ("cy", cam.cy)):
        table.add_row(f"{key} (px)", f"{value:.3f}", f"{result.std.get(key, float('nan')):.3f}")
    for key, value in zip(("k1", "k2", "p1", "p2", "k3"), cam.dist):
        table.add_row(key, f"{value:.6f}", f"{result.std.get(key, float('nan')):.6f}")
    console.print(table)
    views = Table(title="per-view RMS reprojection error")
    views.add_column("view")
    views.add_column("RMS (px)", justify="right")
    for name, err in zip(result.views, result.per_view_rms_px):
        views.add_row(Path(name).name, f"{err:.3f}")
    for name, why in result.rejected:
        views.add_row(Path(name).name, f"[yellow]refused: {why}[/yellow]")
    console.print(views)
    if out_path:
        console.print(f"wrote {out_path}")
    return 0
