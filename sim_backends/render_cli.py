"""``jointfree sim render``: one rendered frame of a robot at a pose, written as an image for a person.

The sim command module wires it: ``add_render_arguments(parser)`` adds the options to a sub-parser and
``run_render(args)`` does the work (exit code 0; bad input raises a JointfreeError with one clear line).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from jointfree.cli.common import parse_floats, print_json
from jointfree.control.kinematics.base import inverse_pose
from jointfree.errors import ConfigError, KinematicsError
from jointfree.robots import load_robot
from jointfree.sim_backends.camera_geometric import true_features
from jointfree.sim_backends.camera_render import Renderer, RenderOptions, plate_outline_for
from jointfree.sim_backends.sim_camera import sim_config_for
from jointfree.vision.camera_setup import MOUNTS, PATTERN_KINDS, default_camera_setup, load_camera_setup


def add_render_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``jointfree sim render``."""
    parser.add_argument("--robot", default="gough_stewart", help="shipped robot name or robot TOML path")
    parser.add_argument(
        "--pose",
        help="pose components, comma-separated, in the robot's order (e.g. x,y,z,rx,ry,rz); default: home",
    )
    parser.add_argument(
        "--camera",
        help="configs/cameras name or camera TOML path (default: the robot's [camera] or a computed view)",
    )
    parser.add_argument(
        "--mount", choices=MOUNTS, help="for the computed view: eye_to_hand (default) or eye_in_hand"
    )
    parser.add_argument(
        "--pattern", choices=PATTERN_KINDS, help="for the computed view: the pattern on the plate"
    )
    parser.add_argument("--out", required=True, help="image file to write (.png recommended)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the background texture and sensor noise")
    parser.add_argument(
        "--noise-dn", type=float, help="sensor read noise σ, grey levels (default from config: 1)"
    )
    parser.add_argument(
        "--background", choices=("plain", "textured"), help="background (default from config)"
    )
    parser.add_argument("--gain", type=float, default=None, help="exposure gain (default from config: 1)")
    parser.add_argument(
        "--occlude",
        type=int,
        action="append",
        default=[],
        metavar="LEG",
        help="hide a leg (1-based) behind a card; repeatable",
    )
    parser.add_argument(
        "--json", action="store_true", help="print a JSON summary (camera, visible legs, timing)"
    )


def run_render(args: argparse.Namespace) -> int:
    """Render one frame as ``args`` says and write it to ``args.out``."""
    robot = load_robot(args.robot)
    if args.pose:
        comps = parse_floats(args.pose, "--pose", robot.dof)
        T = robot.pose(comps)
    else:
        T = robot.home_T
    try:
        q = robot.ikm(T)
    except KinematicsError as exc:
        raise ConfigError(
            "command line", "--pose", f"no robot configuration reaches this pose ({exc})"
        ) from None
    if not np.all(robot.within_limits(q)):
        print(
            f"jointfree sim render: note: the pose puts joints outside their limits: {np.round(q, 4).tolist()}",
            file=sys.stderr,
        )
    if args.camera is not None:
        for opt in ("mount", "pattern"):
            if getattr(args, opt) is not None:
                raise ConfigError(
                    "command line", f"--{opt}", "cannot be combined with --camera: set it in the camera file"
                )
        setup = load_camera_setup(robot, args.camera)
    elif args.mount is not None or args.pattern is not None:
        setup = default_camera_setup(
            robot, mount=args.mount or "eye_to_hand", pattern_kind=args.pattern or "chessboard"
        )
    else:
        setup = load_camera_setup(robot)
    cfg = sim_config_for(setup)
    r = cfg.render
    try:
        opts = RenderOptions(
            background=args.background or r.background,
            background_dn=r.background_dn,
            sensor_noise_dn=r.sensor_noise_dn if args.noise_dn is None else float(args.noise_dn),
            ambient=r.ambient,
            optics_blur_px=r.optics_blur_px,
        )
    except ValueError as exc:
        raise ConfigError("command line", "--noise-dn", str(exc)) from None
    gain = cfg.gain if args.gain is None else float(args.gain)
    if not gain > 0:
        raise ConfigError("command line", "--gain", f"expected a positive number, got {args.gain}")
    for leg in args.occlude:
        if not 1 <= leg <= robot.n_legs:
            raise ConfigError(
                "command line", "--occlude", f"{robot.name} has legs 1..{robot.n_legs}, got {leg}"
            )
    out = Path(args.out)
    if not out.parent.is_dir():
        raise ConfigError("command line", "--out", f"folder {out.parent} does not exist")
    seg_home = robot.leg_segments(robot.home_T)
    inv = inverse_pose(robot.home_T)
    outline = plate_outline_for(setup, seg_home[:, 1] @ inv[:3, :3].T + inv[:3, 3], 2.0 * robot.leg_radius_m)
    renderer = Renderer(setup, robot.leg_radius_m, outline, opts, seed=args.seed)
    seg = robot.leg_segments(T)
    t0 = time.perf_counter()
    image = renderer.render(
        T,
        seg,
        np.random.default_rng(args.seed),
        gain=gain,
        occluded_legs={leg - 1: 1.0 for leg in args.occlude},
    )
    render_ms = 1e3 * (time.perf_counter() - t0)
    try:
        ok = cv2.imwrite(str(out), image)
    except cv2.error as exc:
        raise ConfigError("command line", "--out", f"cannot write {out}: {exc}") from None
    if not ok:
        raise ConfigError("command line", "--out", f"cannot write {out} (unknown image extension?)")
    feats = true_features(setup, robot.leg_radius_m, seg, T, outline)
    legs_visible = [
        i + 1 for i in range(robot.n_legs) if feats.edge_valid[0, i].all() and (i + 1) not in args.occlude
    ]
    summary = {
        "out": str(out),
        "robot": robot.name,
        "pose": robot.components(T).tolist(),
        "image_size": [setup.model.width, setup.model.height],
        "legs_visible": legs_visible,
        "pattern_visible": bool(feats.pattern_visible[0]),
        "render_ms": render_ms,
        "camera": setup.describe(),
    }
    if args.json:
        print_json(summary)
    else:
        print(
            f"wrote {out} ({setup.model.width}×{setup.model.height}, {robot.name}, pose {np.round(robot.components(T), 4).tolist()}): "
            f"legs visible {legs_visible}, pattern {'visible' if summary['pattern_visible'] else 'not visible'}, "
            f"{render_ms:.1f} ms"
        )
    return 0
