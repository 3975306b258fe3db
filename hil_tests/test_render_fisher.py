"""The Cramér–Rao bound of a leg's direction on the rendered frames (jointfree.sim_backends.render_fisher).

Measured (default view, 1024×768, home pose, plain background, 1 DN read noise drawn independently per
seed, the refinement's pixels): Par4 legs 1 and 3 bound 0.56 / 0.47 mrad; the oracle fit (the renderer
as the model, the rest of the scene known) over 30 seeds: RMS 0.55 / 0.52 mrad (efficiency 1.03 /
0.82: the bound is attained); tracker → limb_profile.refine_legs over 20 seeds: RMS 1.30 / 1.31 mrad
(efficiency 0.19 / 0.13 — what its own unknowns, the per-leg shading and the background knots, and its
model's bias cost). The per robot / pose / leg table: benchmarks/leg_direction_bound.py.
"""

from __future__ import annotations

import math
from dataclasses import replace
from functools import lru_cache

import numpy as np
import pytest

pytest.importorskip("jointfree.sim_backends.camera_render", reason="the renderer is not built yet")

from jointfree.robots import load_robot
from jointfree.sim_backends.camera_render import Renderer, RenderOptions
from jointfree.sim_backends.render_fisher import (
    LegFisher,
    expected_max,
    expose_independent,
    oracle_fit,
    pixel_information,
    prob_within,
    refined_direction_errors,
    refinement_mask,
)
from jointfree.vision.camera_setup import default_camera_setup

PLAIN = RenderOptions(background="plain")


@lru_cache(maxsize=4)
def _fisher(name: str, options: RenderOptions | None = None) -> tuple[LegFisher, np.ndarray, np.ndarray]:
    """The robot's LegFisher at the default view and its home pose, legs (base frame)."""
    robot = load_robot(name)
    lf = LegFisher(default_camera_setup(robot), robot.leg_radius_m, options=options)
    return lf, robot.home_T, robot.leg_segments(robot.home_T)


def test_pixel_information_of_a_rounded_reading() -> None:
    """The exact information of an 8-bit reading: 1/(σ² + 1/12) (Sheppard) to within 0.7 % at σ =
    0.5 DN and 1e-5 from σ = 1 DN (measured), less than the unrounded 1/σ², and periodic in μ."""
    mu = np.linspace(40.0, 41.0, 101)
    for sigma, rtol in ((0.5, 0.01), (0.7, 1e-3), (1.0, 1e-4), (2.0, 1e-4), (5.0, 1e-4)):
        q = pixel_information(mu, sigma)
        add = 1.0 / (sigma**2 + 1.0 / 12.0)
        assert np.all(q < 1.0 / sigma**2)
        assert np.allclose(q, add, rtol=rtol), (sigma, q.min() / add, q.max() / add)
    assert np.allclose(pixel_information(mu + 7.0, 1.0), pixel_information(mu, 1.0))
    with pytest.raises(ValueError):
        pixel_information(np.array([254.5]), 1.0)  # saturation is not modelled


def test_bound_is_insensitive_to_the_finite_difference_step() -> None:
    """Central differences of the float32 radiance: the bound within 5 % for half steps of 0.005 to
    0.1 px (measured: within 4 %, most legs within 0.5 %)."""
    for name, leg in (("par4", 1), ("gough_stewart", 4)):
        lf, T, seg = _fisher(name)
        s = [lf.leg_bound(T, seg, leg, step_px=h).sigma_rad for h in (0.005, 0.02, 0.1)]
        assert np.all(np.isfinite(s)) and s[1] > 0
        assert max(s) / min(s) < 1.05, (name, leg, s)


def test_bound_scales_with_the_read_noise() -> None:
    """Without rounding the bound is exactly ∝ σ; with it ∝ √(σ² + 1/12) to within 1 %."""
    lf, T, seg = _fisher("par4")
    g1 = lf.leg_bound(T, seg, 3, read_noise_dn=1.0, information="gaussian").sigma_rad
    g2 = lf.leg_bound(T, seg, 3, read_noise_dn=2.0, information="gaussian").sigma_rad
    assert g2 / g1 == pytest.approx(2.0, rel=1e-9)
    q1 = lf.leg_bound(T, seg, 3, read_noise_dn=1.0).sigma_rad
    q2 = lf.leg_bound(T, seg, 3, read_noise_dn=2.0).sigma_rad
    assert q2 / q1 == pytest.approx(math.sqrt((4.0 + 1.0 / 12.0) / (1.0 + 1.0 / 12.0)), rel=0.01)
    assert q1 / g1 == pytest.approx(math.sqrt(1.0 + 1.0 / 12.0), rel=0.01)


def test_more_pixels_or_fewer_unknowns_never_raise_the_bound() -> None:
    """Information only adds: the refinement's pixels ⊂ the limb region ⊂ the whole frame, and a
    nuisance (the appearance: albedo, ambient, background level, light direction; the ends' positions
    along the axis) can only raise the bound.
    Also: away from the ends the axial positions carry no information (the limbs' bound is the same
    with them unknown), and with the ends known the whole frame's bound is far lower — the ends then
    fix the depth tilt (an artefact of knowing where the leg ends: a real estimator does not)."""
    lf, T, seg = _fisher("par4")
    nuis = ("leg_albedo_dn", "ambient", "background_dn")
    for leg in (0, 2):
        b_all = lf.leg_bound(T, seg, leg, mask="all").sigma_rad
        b_all_ax = lf.leg_bound(T, seg, leg, mask="all", nuisance=("axial",)).sigma_rad
        b_limbs = lf.leg_bound(T, seg, leg, mask="limbs").sigma_rad
        b_limbs_ax = lf.leg_bound(T, seg, leg, mask="limbs", nuisance=("axial",)).sigma_rad
        b_stretch = lf.leg_bound(T, seg, leg, mask="stretch").sigma_rad
        b_nuis = lf.leg_bound(T, seg, leg, mask="stretch", nuisance=nuis).sigma_rad
        b_light = lf.leg_bound(T, seg, leg, mask="stretch", nuisance=(*nuis, "light")).sigma_rad
        eps = 1e-9
        assert b_all <= b_all_ax + eps <= b_limbs + 2 * eps <= b_stretch + 3 * eps <= b_nuis + 4 * eps
        assert b_nuis <= b_light + eps
        assert b_limbs_ax == pytest.approx(b_limbs, rel=1e-3)
        assert b_all < 0.3 * b_all_ax


def test_prob_within_and_expected_max_against_samples() -> None:
    rng = np.random.default_rng(0)
    covs = [np.diag([0.2e-6, 1.0e-6]), np.array([[0.5e-6, 0.2e-6], [0.2e-6, 0.3e-6]])]
    samples = [rng.multivariate_normal(np.zeros(2), c, 200_000) for c in covs]
    norms = [np.linalg.norm(s, axis=1) for s in samples]
    for c, n in zip(covs, norms):
        assert prob_within(c, 1e-3) == pytest.approx(float(np.mean(n <= 1e-3)), abs=0.005)
    assert expected_max(covs) == pytest.approx(float(np.mean(np.maximum(*norms))), rel=0.01)


@pytest.mark.parametrize("legs", [[1, 3]])
def test_bound_is_attained_by_an_oracle_and_respected_by_the_refinement(legs: list[int]) -> None:
    """Monte Carlo on the Par4's home frame (plain background, 1 DN read noise, independent noise per
    seed): the oracle ML fit (renderer as model, everything else known) reaches the bound (pooled
    efficiency measured 0.92 over 30 seeds, 0.88 over these 16: the depth component's variance from 16
    draws is within [0.5, 1.6]× its expectation with probability ≈ 0.96), and the refinement's RMS
    direction error is above it (measured over these 6 seeds 1.17 / 0.96 mrad: 2.1× the bound)."""
    lf, T, seg = _fisher("par4", PLAIN)
    seg_cam = lf.cam_segments(T, seg)
    mu = lf.radiance(T, seg)
    bounds, oracle_ms = [], []
    for leg in legs:
        mask = refinement_mask(lf.renderer.model, seg_cam, leg, lf.radius_m, [lf.plate_cam(T)]).mask
        b = lf.leg_bound(T, seg, leg, mask=mask, information="additive")
        e = np.array(
            [
                oracle_fit(lf, T, seg, leg, expose_independent(mu, 1.0, np.random.default_rng(s)), mask)
                for s in range(16)
            ]
        )
        bounds.append(b.sigma_rad)
        oracle_ms.append(float(np.mean(np.sum(e**2, axis=1))))
        # Its lateral component is far better determined than the depth one, as the bound says.
        assert np.std(e[:, 0]) < 0.1 * np.std(e[:, 1])
    eff = sum(b * b for b in bounds) / sum(oracle_ms)
    assert 0.5 < eff < 1.6, f"oracle efficiency {eff:.2f}"
    err, ok = refined_direction_errors(lf, T, seg, legs, list(range(6)))
    assert ok.all()
    rms = np.sqrt(np.mean(np.sum(err**2, axis=2), axis=0))  # (legs,)
    for leg, r, b in zip(legs, rms, bounds):
        assert r >= b, f"leg {leg}: refinement RMS {r * 1e3:.2f} below the bound {b * 1e3:.2f} mrad"


def test_oracle_on_the_renderers_independent_frames_is_unbiased() -> None:
    """The renderer's own frames with ``RenderOptions.independent_noise`` (30 frames of the Par4's home
    pose, plain background, 1 DN): the oracle fit's mean direction error is within 3 of its standard
    errors on both components of legs 1 and 3 (measured |z| ≤ 1.9), its efficiency as above (measured 0.93). (With
    the default noise bank the same 30 frames give leg 1 a depth-component mean of −0.44 mrad, z = −4.2:
    two frames' noise fields are shifted copies with probability 1/4, see camera_render's Sensor.)"""
    lf, T, seg = _fisher("par4", PLAIN)
    seg_cam = lf.cam_segments(T, seg)
    r = Renderer(lf.setup, lf.radius_m, None, replace(PLAIN, independent_noise=True), seed=lf.seed)
    bounds, ms = [], []
    for leg in (1, 3):
        mask = refinement_mask(lf.renderer.model, seg_cam, leg, lf.radius_m, [lf.plate_cam(T)]).mask
        e = np.array(
            [oracle_fit(lf, T, seg, leg, r.render(T, seg, np.random.default_rng(s)), mask) for s in range(30)]
        )
        z = e.mean(axis=0) / (e.std(axis=0, ddof=1) / math.sqrt(len(e)))
        assert np.all(np.abs(z) < 3.0), (leg, z)
        bounds.append(lf.leg_bound(T, seg, leg, mask=mask, information="additive").sigma_rad)
        ms.append(float(np.mean(np.sum(e**2, axis=1))))
    eff = sum(b * b for b in bounds) / sum(ms)
    assert 0.5 < eff < 1.6, f"oracle efficiency {eff:.2f}"
