"""Refined leg-direction error (tracker → jointfree.vision.limb_profile.refine_legs → paper 003 eq 8) as a
function of the view: the default camera of the hexapod and the Par4 (1024×768, default appearance)
moved along the line to the legs' centroid to a fraction of its distance (``--factors``), or moved to
frame only the k legs nearest it (``--framed``), orientation kept.

Usage: ``python3 benchmarks/leg_direction_vs_view.py [--poses N] [--factors 1,0.85,0.7] [--framed 3,2] [--json]``.
The measurement is :func:`jointfree.vision.view_conditioning.measure_view` (hil_tests/test_edge_tracker_rendered.py
uses it too).
"""

from __future__ import annotations

import argparse
import json

from jointfree.vision.view_conditioning import measure_view


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=6)
    ap.add_argument("--factors", default="1,0.85,0.7")
    ap.add_argument("--framed", default="3,2", help="numbers of nearest legs to frame (empty: none)")
    ap.add_argument("--robots", default="gough_stewart,par4")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = []
    for name in args.robots.split(","):
        views: list[tuple[int | None, float]] = [(None, float(x)) for x in args.factors.split(",") if x]
        views += [(int(x), 1.0) for x in args.framed.split(",") if x]
        for k, f in views:
            row = {"robot": name, **measure_view(name, k, f, args.poses)}
            rows.append(row)
            if not args.json:
                print(
                    f"{name:14s} {'×' + format(f, 'g') if k is None else 'legs ' + str(k):8s} d={row['distance_m']:.3f} m  in view {row['in_view']:3d}  "
                    f"both {row['both']:3d}  refined {row['refined']:3d} (min/pose {row['min_legs_per_pose']})  "
                    f"dir med {row['dir_median_mrad']:.2f} max {row['dir_max_mrad']:.2f} mrad  "
                    f"edge med {row['edge_median_px']:.4f} max {row['edge_max_px']:.4f} px  "
                    f"‖h‖/R med {row['h_over_r_median']:.0f} max {row['h_over_r_max']:.0f}",
                    flush=True,
                )
    if args.json:
        print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
