"""Benchmark of the rendering camera (issue 11): wall and CPU time per rendered frame.

``render_timing(quick)`` renders the hexapod and the Par4 seen by their default camera (1024×768,
default :class:`~jointfree.sim_backends.camera_render.RenderOptions`: textured background, sensor noise,
lens blur, the chessboard plate) at home and at poses sampled over the workspace, with the renderer built
as the simulated camera builds it (plate outline from the platform's attachment points), and times
``Renderer.render``: radiance, lens blur and exposure, the simulated camera's work per frame. The poses
are independent random samples, walked forwards then backwards, so no two consecutive frames are equal
and the renderer's at-rest cache never hits: this is the cost of a moving robot. The budget is about
1–1.5 ms per frame: the simulator must run ≥ 10× real time with a 25–30 fps rendered camera, the vision
and the law sharing the rest.

Keys (s per frame): ``render_median_s_<robot>``, ``render_p99_s_<robot>`` (wall, ``perf_counter``),
``render_cpu_median_s_<robot>``, ``render_cpu_p99_s_<robot>`` (process CPU time) and
``render_n_<robot>``, for ``<robot>`` in ``hexapod``, ``par4``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

ROBOTS = {"hexapod": "gough_stewart", "par4": "par4"}


def _frame_source(robot_name: str, n_poses: int, seed: int = 2) -> tuple[Callable[[], np.ndarray], int]:
    """A renderer built as :class:`~jointfree.sim_backends.sim_camera.SimCamera` builds it, and a function
    that renders the next pose of a ping-pong walk over home + ``n_poses`` sampled poses → (H, W) uint8."""
    from jointfree.control.kinematics.base import inverse_pose
    from jointfree.robots import load_robot
    from jointfree.sim_backends.camera_render import Renderer, RenderOptions, plate_outline_for
    from jointfree.vision.camera_setup import default_camera_setup

    robot = load_robot(robot_name)
    setup = default_camera_setup(robot)
    seg = robot.leg_segments(robot.home_T)
    inv = inverse_pose(robot.home_T)
    platform_points = seg[:, 1] @ inv[:3, :3].T + inv[:3, 3]
    outline = plate_outline_for(setup, platform_points, 2.0 * robot.leg_radius_m)
    renderer = Renderer(setup, robot.leg_radius_m, outline, RenderOptions(), seed=0)
    poses = [robot.home_T, *robot.sample_poses(np.random.default_rng(seed), n_poses)]
    segments = [robot.leg_segments(T) for T in poses]
    order = list(range(len(poses))) + list(range(len(poses) - 2, 0, -1))
    rng = np.random.default_rng(0)
    state = {"i": 0}

    def next_frame() -> np.ndarray:
        k = order[state["i"] % len(order)]
        state["i"] += 1
        return renderer.render(poses[k], segments[k], rng)

    return next_frame, len(poses)


def _time_frames(next_frame: Callable[[], np.ndarray], n: int, warmup: int) -> dict[str, float]:
    for _ in range(warmup):
        next_frame()
    wall = np.empty(n)
    cpu = np.empty(n)
    for i in range(n):
        c0 = time.process_time()
        t0 = time.perf_counter()
        next_frame()
        wall[i] = time.perf_counter() - t0
        cpu[i] = time.process_time() - c0
    return {
        "median": float(np.median(wall)),
        "p99": float(np.percentile(wall, 99)),
        "cpu_median": float(np.median(cpu)),
        "cpu_p99": float(np.percentile(cpu, 99)),
    }


def render_timing(quick: bool) -> dict[str, Any]:
    """Per-frame time of ``Renderer.render`` (default options, 1024×768) for the hexapod and the Par4.

    Args:
        quick: 60 timed frames per robot over 8 poses (else 400 over 24).

    Returns:
        ``render_median_s_<robot>``, ``render_p99_s_<robot>``, ``render_cpu_median_s_<robot>``,
        ``render_cpu_p99_s_<robot>`` (s per frame) and ``render_n_<robot>`` (frames timed), for
        ``<robot>`` in ``hexapod``, ``par4``.
    """
    n, n_poses = (60, 7) if quick else (400, 23)
    out: dict[str, Any] = {}
    for key, name in ROBOTS.items():
        next_frame, n_unique = _frame_source(name, n_poses)
        # Warm-up: one pass over every pose (print textures are cached per scale on first use).
        t = _time_frames(next_frame, n, warmup=2 * n_unique)
        for stat, value in t.items():
            out[f"render_{stat}_s_{key}"] = value
        out[f"render_n_{key}"] = n
    return out


if __name__ == "__main__":  # pragma: no cover - a manual run: python3 -m jointfree.sim_backends.render_bench
    import json
    import sys

    print(json.dumps(render_timing("--quick" in sys.argv), indent=1))
