"""The Cramér–Rao lower bound of each leg's direction on the simulator's frames, against what the
refinement measures (issue 6: every leg within 1 mrad at 1024×768, hexapod and Par4).

Usage: ``python3 benchmarks/leg_direction_bound.py [--poses 6] [--seeds 10] [--no-mc]``.

Per robot, per pose (home, then ``sample_poses(default_rng(1), 5)``: the poses of
hil_tests/test_edge_tracker_rendered.py), per leg, at the default view (default appearance: textured
background, Lambert shading, 1 DN read noise, 8-bit): the CRLB σ of the direction (mrad,
jointfree.sim_backends.render_fisher) on the whole frame with the appearance known and the ends'
positions along the axis known ("ends known": ≈ 10× lower — the ends' images then fix the depth tilt,
which a leg ending in joints does not give) or unknown ("ends free": the bound for any unbiased
estimator that does not know where the leg ends), on the refinement's pixels ("stretch"), and on them
with the leg's shading unknown too ("shading-free": leg albedo, ambient fraction, light direction —
as the refinement, which fits the shading per leg), the refinement's error measured on that frame (tracker → limb_profile.refine_legs → eq 8, the
frames of test_edge_tracker_rendered.py), ‖h‖/R and the leg's width, px. Then the conclusion: how
many legs' bounds exceed 1 / 0.5 mrad, and the probability that an efficient estimator has every leg of
a frame — and of all the frames — within 1 mrad (2-D Gaussian errors, legs independent), and the
expected largest error per frame. With ``--seeds`` > 0, a Monte Carlo on the home frame, plain
background, independent 1 DN noise: the oracle fit (the renderer as the model) and the refinement
against the bound.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from jointfree.robots import load_robot
from jointfree.sim_backends.camera_geometric import true_features
from jointfree.sim_backends.camera_render import Renderer, RenderOptions
from jointfree.sim_backends.render_fisher import (
    LegFisher,
    expected_max,
    expose_independent,
    oracle_fit,
    prob_within,
    refined_direction_errors,
    refinement_mask,
)
from jointfree.vision.camera_setup import default_camera_setup
from jointfree.vision.edge_tracker import LegEdgeTracker
from jointfree.vision.limb_profile import refine_legs
from jointfree.vision.lines import direction_from_edges
from jointfree.vision.view_conditioning import view_poses


def measured_refined_errors(name: str, poses: list[np.ndarray]) -> list[np.ndarray]:
    """Per pose (n,) the refinement's direction error (rad, NaN where not refined) on the frames of
    hil_tests/test_edge_tracker_rendered.py (default appearance, renderer seed 0, rng(0) in order)."""
    robot = load_robot(name)
    setup = default_camera_setup(robot)
    cam = setup.model
    R = robot.leg_radius_m
    renderer = Renderer(setup, R, seed=0)
    rng = np.random.default_rng(0)
    out = []
    for T in poses:
        seg = robot.leg_segments(T)
        img = renderer.render(T, seg, rng)
        truth = true_features(setup, R, seg, T)
        cT = setup.cam_T_base(T)
        seg_cam = seg @ cT[:3, :3].T + cT[:3, 3]
        cP = setup.cam_T_pattern(T)
        plate = np.column_stack([renderer.plate_outline, np.zeros(len(renderer.plate_outline))])
        plate_cam = [plate @ cP[:3, :3].T + cP[:3, 3]]
        meas = LegEdgeTracker(cam, R).track(img, 0.0, seg_cam, occluders_cam=plate_cam)
        assert meas.edges is not None and meas.edge_valid is not None
        ref = refine_legs(img, cam, meas.edges, meas.edge_valid, seg_cam, R, occluders_cam=plate_cam)
        u = direction_from_edges(ref.edges)
        ang = np.arccos(np.clip(np.abs(np.sum(u * truth.directions[0], axis=1)), -1.0, 1.0))
        out.append(np.where(ref.refined, ang, np.nan))
    return out


SHADING = ("leg_albedo_dn", "ambient", "light")  # the leg's Lambert + ambient shading unknown


def _conclusion(name: str, label: str, sig: list[list[float]], covs: list[list[np.ndarray]]) -> None:
    """One CONCLUSION line: per-leg σ (rad) and tangent covariances, per frame."""
    s = np.array([x for row in sig for x in row])
    if not s.size:
        print(f"CONCLUSION {name} [{label}]: no leg")
        return
    p_frames = [math.prod(prob_within(c, 1e-3) for c in cc) for cc in covs]
    e_max = [expected_max(cc) for cc in covs]
    print(
        f"CONCLUSION {name} [{label}]: {s.size} legs, σ median {np.median(s) * 1e3:.2f} / max "
        f"{s.max() * 1e3:.2f} mrad; σ > 1 mrad: {int((s > 1e-3).sum())}, σ > 0.5 mrad: "
        f"{int((s > 0.5e-3).sum())}; efficient unbiased estimator: P(every leg within 1 mrad) per frame "
        f"{', '.join(f'{p:.2f}' for p in p_frames)}, in all {len(covs)} frames {math.prod(p_frames):.3g}; "
        f"E[largest error] per frame {', '.join(f'{m * 1e3:.2f}' for m in e_max)} mrad"
    )


def bound_table(name: str, n_poses: int) -> None:
    """The per-pose, per-leg table and the conclusion lines of robot ``name`` (see module docstring)."""
    robot = load_robot(name)
    setup = default_camera_setup(robot)
    lf = LegFisher(setup, robot.leg_radius_m)
    poses = view_poses(robot, n_poses)
    measured = measured_refined_errors(name, poses)
    print(
        f"\n{name}: default view, default appearance, 1 DN read noise, 8-bit; CRLB σ of the direction, mrad"
    )
    print(
        "  ends known / ends free: the whole frame, the appearance known, the ends' positions along the axis"
    )
    print(
        "  known / free; stretch: the refinement's pixels, appearance known; shading-free: the stretch with"
    )
    print("  the leg albedo, ambient fraction and light direction unknown; refined: the error measured")
    print("pose leg  ends known  ends free  stretch  shading-free  refined  ‖h‖/R  width px  clear/inside px")
    kinds = ("frame, ends free", "stretch", "stretch, shading free")
    sig: dict[tuple[str, bool], list[list[float]]] = {(k, r): [] for k in kinds for r in (False, True)}
    cov: dict[tuple[str, bool], list[list[np.ndarray]]] = {(k, r): [] for k in kinds for r in (False, True)}
    for k, T in enumerate(poses):
        seg = robot.leg_segments(T)
        seg_cam = lf.cam_segments(T, seg)
        for key in sig:
            sig[key].append([])
            cov[key].append([])
        for leg in range(robot.n_legs):
            geo = refinement_mask(lf.renderer.model, seg_cam, leg, lf.radius_m, [lf.plate_cam(T)])
            # As limb_profile.refine_leg's defaults: a clear stretch of >= 80 px and >= half the leg.
            refinable = geo.clear_px >= 80.0 and geo.clear_px >= 0.5 * geo.inside_px
            b_known = lf.leg_bound(T, seg, leg, mask="all")
            bounds = {
                "frame, ends free": lf.leg_bound(T, seg, leg, mask="all", nuisance=("axial",)),
                "stretch": lf.leg_bound(T, seg, leg, mask=geo.mask),
                "stretch, shading free": lf.leg_bound(T, seg, leg, mask=geo.mask, nuisance=SHADING),
            }
            s = {kk: b.sigma_rad * 1e3 for kk, b in bounds.items()}
            print(
                f"{k:4d} {leg:3d}  {b_known.sigma_rad * 1e3:10.3f}  {s['frame, ends free']:9.3f}  "
                f"{s['stretch']:7.3f}  {s['stretch, shading free']:12.3f}  {measured[k][leg] * 1e3:7.3f}  "
                f"{geo.h_over_r:5.0f}  {geo.width_px:8.1f}  {geo.clear_px:5.0f}/{geo.inside_px:.0f}"
                f"{'' if refinable else '  (not refinable)'}"
            )
            for kk, b in bounds.items():
                if not math.isfinite(b.sigma_rad):
                    continue
                for only in (False, True):
                    if refinable or not only:
                        sig[(kk, only)][-1].append(b.sigma_rad)
                        cov[(kk, only)][-1].append(b.cov_tangent)
    m = np.concatenate(measured)
    print(
        f"{name}: refined error measured median {np.nanmedian(m) * 1e3:.2f} / max {np.nanmax(m) * 1e3:.2f} "
        f"mrad over {int(np.isfinite(m).sum())} refined legs"
    )
    for kk in kinds:
        for only in (False, True):
            label = f"{kk}; {'the refinable legs' if only else 'every leg in view'}"
            _conclusion(name, label, sig[(kk, only)], cov[(kk, only)])


def monte_carlo(name: str, legs: list[int], seeds: int) -> None:
    """Oracle fit and refinement over ``seeds`` independent noise draws on the home frame, plain
    background: RMS against the bound (the appearance known, and shading-free) and the efficiency
    (bound² / mean squared error)."""
    robot = load_robot(name)
    setup = default_camera_setup(robot)
    lf = LegFisher(setup, robot.leg_radius_m, options=RenderOptions(background="plain"))
    T = robot.home_T
    seg = robot.leg_segments(T)
    seg_cam = lf.cam_segments(T, seg)
    mu = lf.radiance(T, seg)
    err, ok = refined_direction_errors(lf, T, seg, legs, list(range(seeds)))
    print(f"\n{name}: Monte Carlo, home pose, plain background, independent 1 DN noise, {seeds} seeds")
    print(
        "leg  CRLB  shading-free  oracle RMS  eff    refined RMS  eff  eff shading-free  refined mean (h, e)"
    )
    print("     mrad  mrad          mrad               mrad                               mrad")
    for j, leg in enumerate(legs):
        mask = refinement_mask(lf.renderer.model, seg_cam, leg, lf.radius_m, [lf.plate_cam(T)]).mask
        b = lf.leg_bound(T, seg, leg, mask=mask, information="additive").sigma_rad
        b_sf = lf.leg_bound(T, seg, leg, mask=mask, information="additive", nuisance=SHADING).sigma_rad
        e_or = np.array(
            [
                oracle_fit(lf, T, seg, leg, expose_independent(mu, 1.0, np.random.default_rng(s)), mask)
                for s in range(seeds)
            ]
        )
        rms_or = math.sqrt(float(np.mean(np.sum(e_or**2, axis=1))))
        e_ref = err[ok[:, j], j]
        rms_ref = math.sqrt(float(np.mean(np.sum(e_ref**2, axis=1)))) if len(e_ref) else math.nan
        mean = e_ref.mean(axis=0) * 1e3 if len(e_ref) else np.full(2, np.nan)
        print(
            f"{leg:3d}  {b * 1e3:4.2f}  {b_sf * 1e3:12.2f}  {rms_or * 1e3:10.3f}  {(b / rms_or) ** 2:4.2f}  "
            f"{rms_ref * 1e3:11.3f}  {(b / rms_ref) ** 2:4.2f}  {(b_sf / rms_ref) ** 2:16.2f}  "
            f"({mean[0]:.3f}, {mean[1]:.3f})  [{len(e_ref)}/{seeds} refined]"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=6)
    ap.add_argument("--seeds", type=int, default=10, help="Monte Carlo seeds (0: none)")
    args = ap.parse_args()
    t0 = time.process_time()
    for name in ("gough_stewart", "par4"):
        bound_table(name, args.poses)
    if args.seeds > 0:
        monte_carlo("gough_stewart", [4, 5], args.seeds)
        monte_carlo("par4", [1, 3], args.seeds)
    print(f"\n(CPU {time.process_time() - t0:.0f} s)")


if __name__ == "__main__":
    main()
