"""Read noise from frame to frame (jointfree.sim_backends.camera_render, ``RenderOptions.independent_noise``).

The noise of a frame is its uint8 reading minus the noise-free radiance (``Renderer.render_radiance``):
σ n plus the rounding, σ₁ = √(σ² + 1/12) per pixel at σ = 1 DN. Frames of one static pose (a robot
at rest: the scene is not redrawn, only the noise changes).

* ``independent_noise=True``: fresh i.i.d. normals per frame over the whole frame — two frames'
  noise uncorrelated pixel by pixel (whole frame and a leg's pixels) and at every shift (no shifted
  copies), the mean of N frames σ₁/√N, the same σ and rounding/saturation as the default.
* Default (the noise bank): what the module docstring says of it — within a frame the same σ₁;
  between frames uncorrelated pixel by pixel near what was drawn (the mean of N frames σ₁/√N on a
  leg's pixels) but the background is one of 16 pre-exposed frames, each made from one of 4 stored
  fields: among any 5 frames two have background noise that is a shifted copy of the other's (the
  pigeonhole on the 4 fields; measured cross-correlation at their shift difference 0.6–0.8 over the
  whole frame), and the background's temporal mean keeps √(1/16 + 15/(16N)) σ₁ in expectation (the
  16 frames drawn with replacement), never below σ₁/4 whatever N (Cauchy–Schwarz on the counts).
  Measured (seed below): N = 16 → 0.33 σ₁, N = 64 → 0.27 σ₁, against 0.25 / 0.125 independent.
"""

from __future__ import annotations

import math
from functools import lru_cache

import cv2
import numpy as np
import pytest

from jointfree.robots import load_robot
from jointfree.sim_backends.camera_render import Renderer, RenderOptions
from jointfree.vision.camera_setup import default_camera_setup, load_camera_setup

ROBOT = load_robot("gough_stewart")
HOME = ROBOT.home_T
SEG = ROBOT.leg_segments(HOME)
LEG = 4  # the hexapod leg with the most pixels at the default view (≈ 13k)
SIGMA_1 = math.sqrt(1.0 + 1.0 / 12.0)  # σ of the reading minus the radiance at σ = 1 DN (rounding)


def _renderer(independent: bool, camera: str = "default") -> Renderer:
    setup = default_camera_setup(ROBOT) if camera == "default" else load_camera_setup(ROBOT, camera)
    return Renderer(setup, ROBOT.leg_radius_m, None, RenderOptions(independent_noise=independent), seed=0)


@lru_cache(maxsize=1)
def _leg_pixels() -> np.ndarray:
    """(H, W) bool: the pixels leg ``LEG`` changes by > 0.5 DN at the home pose (its silhouette)."""
    r = Renderer(default_camera_setup(ROBOT), ROBOT.leg_radius_m, None, RenderOptions(sensor_noise_dn=0.0))
    with_leg = r.render_radiance(HOME, SEG).astype(np.float64)
    without = r.render_radiance(HOME, np.delete(SEG, LEG, axis=0)).astype(np.float64)
    return np.asarray(np.abs(with_leg - without) > 0.5)


def _drawn_pixels(r: Renderer) -> np.ndarray:
    """(H, W) bool: the pixels whose radiance at the home pose differs from the background by > 0.5 DN
    (the legs and the plate: ≈ 65k on the hexapod)."""
    return np.asarray(np.abs(r.render_radiance(HOME, SEG) - r._background) > 0.5)


def _noise(r: Renderer, n_frames: int, seed: int) -> np.ndarray:
    """(n_frames, H·W) float32: n_frames frames of the home pose minus its radiance, one generator."""
    mu = r.render_radiance(HOME, SEG)
    rng = np.random.default_rng(seed)
    return np.stack([(r.render(HOME, SEG, rng).astype(np.float32) - mu).ravel() for _ in range(n_frames)])


def _pair_correlations(n: np.ndarray) -> np.ndarray:
    """(m, m) Pearson correlations between the rows of ``n`` (m, p) (float64 sums)."""
    c = n.astype(np.float64)
    c -= c.mean(axis=1, keepdims=True)
    g = c @ c.T
    d = np.sqrt(np.diag(g))
    return np.asarray(g / np.outer(d, d))


def _max_shifted_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Largest circular cross-correlation of two (H, W) noise images over every shift (FFT): ≈ 1 −
    overlap loss when one is a shifted copy of the other, ≈ 5/√(H·W) for independent ones."""
    a = a - a.mean()
    b = b - b.mean()
    c = np.fft.irfft2(np.fft.rfft2(a) * np.conj(np.fft.rfft2(b)), s=a.shape)
    return float(c.max() / (a.size * a.std() * b.std()))


def test_independent_noise_frames_are_uncorrelated() -> None:
    """Two frames' noise: |r| < 0.01 over the whole frame (every pair of 16 frames; measured ≤ 0.002)
    and over a leg's pixels (its ≈ 13k pixels give one pair's r a spread of 0.009: the mean over the
    120 pairs below 0.01, each pair within 5 of its standard errors); no shifted copies."""
    r = _renderer(True)
    n = _noise(r, 16, seed=11)
    off = ~np.eye(16, dtype=bool)
    whole = _pair_correlations(n)[off]
    assert float(np.abs(whole).max()) < 0.01
    leg = _leg_pixels().ravel()
    k = int(np.count_nonzero(leg))
    on_leg = _pair_correlations(n[:, leg])[off]
    assert abs(float(on_leg.mean())) < 0.01
    assert float(np.abs(on_leg).max()) < 5.0 / math.sqrt(k)
    H, W = r.shape
    drawn = _drawn_pixels(r).ravel()
    for i, j in ((0, 1), (2, 3), (4, 5)):
        assert _max_shifted_correlation(n[i].reshape(H, W), n[j].reshape(H, W)) < 0.02
        masked = [(n[k] * drawn).reshape(H, W) for k in (i, j)]
        assert _max_shifted_correlation(*masked) < 0.03  # measured ≤ 0.012


def test_independent_noise_averages_down_as_one_over_root_n() -> None:
    """σ per frame √(σ² + 1/12) (as the default's), the mean of 16 frames σ₁/4 ± 10 % over the whole
    frame and over a leg's pixels (measured 0.250 / 0.252), of 64 frames σ₁/8 ± 10 %."""
    n = _noise(_renderer(True), 64, seed=12)
    leg = _leg_pixels().ravel()
    s1 = float(n.std())
    assert s1 == pytest.approx(SIGMA_1, rel=0.01)
    for m in (16, 64):
        mean = n[:m].mean(axis=0)
        assert float(mean.std()) / s1 == pytest.approx(1.0 / math.sqrt(m), rel=0.1)
        assert float(mean[leg].std()) / s1 == pytest.approx(1.0 / math.sqrt(m), rel=0.1)


def test_independent_noise_has_the_same_sensor_model() -> None:
    """The same exposure as the default (cv2.addWeighted: gain, σ·n, rounding with saturation to
    [0, 255]) with the normals drawn from the frame's generator: a frame equals that exposure of the
    radiance with the generator's next (H, W) float32 normals, bit for bit, at gain 1 and 1.3; a
    renderer's frames are reproducible from the seed; saturation at both ends."""
    r = _renderer(True)
    H, W = r.shape
    mu = r.render_radiance(HOME, SEG)
    for gain in (1.0, 1.3):
        rng = np.random.default_rng(5)
        frame = r.render(HOME, SEG, rng, gain=gain)
        normals = np.random.default_rng(5).standard_normal((H, W), dtype=np.float32)
        want = cv2.addWeighted(mu, gain, normals, 1.0, 0.0, dtype=cv2.CV_8U)
        np.testing.assert_array_equal(frame, want)
        again = r.render(HOME, SEG, np.random.default_rng(5), gain=gain)
        np.testing.assert_array_equal(frame, again)
    ramp = np.tile(np.linspace(-5.0, 260.0, W, dtype=np.float32), (H, 1))
    img = r.expose(ramp, np.random.default_rng(6))
    assert int(img[:, :5].max()) == 0 and int(img[:, -5:].min()) == 255
    inside = (ramp > 5.0) & (ramp < 250.0)
    dev = img.astype(np.float64)[inside] - ramp[inside]
    assert float(dev.std()) == pytest.approx(SIGMA_1, rel=0.02)


def test_independent_noise_on_a_distorted_camera() -> None:
    """The lens-distortion path (a canvas renderer without noise, remapped) with independent noise:
    two frames uncorrelated, the radiance unchanged by the option."""
    r = _renderer(True, "industrial_1024")
    ref = _renderer(False, "industrial_1024")
    np.testing.assert_array_equal(r.render_radiance(HOME, SEG), ref.render_radiance(HOME, SEG))
    n = _noise(r, 2, seed=13)
    assert abs(float(_pair_correlations(n)[0, 1])) < 0.01
    assert float(n.std()) == pytest.approx(SIGMA_1, rel=0.01)


def test_default_noise_bank_correlation_is_as_documented() -> None:
    """The default (the noise bank), as the module docstring states it: σ₁ per frame; near what was
    drawn the mean of N frames σ₁/√N on a leg's pixels (± 10 %); in the background a temporal mean of
    ≈ √(1/16 + 15/(16N)) σ₁ (± 15 %) and never below σ₁/4 (N = 16, 64; far above the independent
    σ₁/√N); among 6 frames at least one pair whose noise is a shifted copy of the other's over the
    whole frame (cross-correlation > 0.5 at some shift; measured: 6 of the 15 pairs, 0.63–0.78 — the
    background's field — and 3 more at 0.06, the same field on the drawn pixels only) and one on the
    drawn pixels alone (> 0.1; measured 3 pairs, 0.32–0.35; independent ≤ 0.012): the pigeonhole on
    the 4 fields, for the pre-exposed backgrounds and for the exposure near what was drawn alike."""
    r = _renderer(False)
    n = _noise(r, 64, seed=11)
    s1 = float(n.std())
    assert s1 == pytest.approx(SIGMA_1, rel=0.01)
    leg = _leg_pixels().ravel()
    # Background: the radiance is the static blurred background there (outside the drawn box).
    background = (r.render_radiance(HOME, SEG) == r._background).ravel() & ~leg
    assert np.count_nonzero(background) > 0.8 * background.size
    for m in (16, 64):
        mean = n[:m].mean(axis=0)
        assert float(mean[leg].std()) / s1 == pytest.approx(1.0 / math.sqrt(m), rel=0.1)
        bg = float(mean[background].std()) / s1
        assert bg == pytest.approx(math.sqrt(1.0 / 16.0 + 15.0 / (16.0 * m)), rel=0.15), (m, bg)
        assert bg > 0.24 and bg > 1.3 / math.sqrt(m)
    H, W = r.shape
    pairs = [(i, j) for i in range(6) for j in range(i)]
    shifted = [_max_shifted_correlation(n[i].reshape(H, W), n[j].reshape(H, W)) for i, j in pairs]
    assert max(shifted) > 0.5, shifted
    drawn = _drawn_pixels(r).ravel()
    on_drawn = [
        _max_shifted_correlation((n[i] * drawn).reshape(H, W), (n[j] * drawn).reshape(H, W)) for i, j in pairs
    ]
    assert max(on_drawn) > 0.1, on_drawn
