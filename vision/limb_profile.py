"""Model-based refinement of a leg's two limb edges from its whole shaded cross-section (paper 003 eq 8).

A gradient-peak edge tracker (:mod:`jointfree.vision.edge_tracker`) finds each limb of a Lambert-shaded
cylinder biased inward by a few hundredths of a pixel (the brightness just inside a limb rises like
√distance: the surface normal turns fast there), and a leg's direction from its two limbs (eq 8,
u = n¹ × n² / ‖n¹ × n²‖) amplifies an edge error by ‖h‖/R (30–220 on the project's robots). This module
fits, per leg, an image-formation model of the whole leg — both limbs, the shading between them and
the background on either side — to the grey pixels around it, starting from the tracker's lines.

Model (undistorted pinhole camera, pixel centres at integers; all in pixels and grey levels DN):

* Geometry: the two limb lines, each the tracker's line moved along its own normal by an offset that
  varies linearly along the leg (2 DOF per limb, 4 per leg: the cylinder's own 4 DOF in the image).
* Coverage: each pixel's area on the inner side of each limb line, exactly (the box filter of a
  straight edge over the unit pixel square, a trapezoid CDF), the two multiplied (legs wider than
  2 px: no pixel is crossed by both limbs).
* Shading: a Lambertian cylinder under a distant light plus ambient light. At lateral image position
  between the limbs the visible surface normal has angle φ from the line of sight with
  sin φ = cosθ · (d² − d¹)/(d¹ + d²) (d^j: the pixel's distance to limb j; exact under orthographic
  viewing; cosθ = √(1 − (R/‖h‖)²) from the angle between the two interpretation planes accounts for
  perspective: the visible arc is π − 2θ), and I = A + max(0, B cos φ + C sin φ) — A the ambient
  part, (B, C) the light's components in the cross-section plane, all three fitted (shared along the
  leg: a distant light and a straight axis give every cross-section the same normals). The shading is
  evaluated at the pixel centre (point-sampled, as the project's renderer does). A physical pixel
  integrates it instead, and the two differ in apparent edge position by up to ≈ 0.07 px (measured on
  1-D profiles, :func:`profile_model` ``supersample``; hil_tests/test_limb_profile.py): on a real
  camera this model must integrate the shading over the pixel too (not done here in 2-D).
* Background: on each side of the leg, a level and a slope across the leg per knot along it, linearly
  interpolated between knots every ``knot_px`` (a textured wall: only its values within ≈ 2 px of the
  limb matter, through the pixel's partial coverage and the lens blur); ``background_order`` 2 adds a
  curvature (measured: better without noise — Par4 max 2.0 → 1.4 mrad — no gain with 1 DN noise).
* Lens: the camera's point-spread function, a sampled Gaussian of σ ``psf_sigma_px``, applied to the
  modelled (unblurred) scene. By default σ is known (a calibrated camera parameter — the simulator's
  ``RenderOptions.optics_blur_px``, sampled out to 3σ as it does). It matters: 0.1 px off and the
  Par4's directions fall back to 4–6 mrad median. ``fit_psf`` fits σ per leg as well (measured: back
  to 0.70 ± 0.003 px from a start of 0.6–0.9, directions as with the true σ, at about twice the cost).

Fit: :func:`scipy.optimize.least_squares` (trust-region reflective with LSMR steps on a sparse
Jacobian, soft-L1 loss so that a few pixels of something unmodelled do not pull the lines) over the 4
line DOF, the 3 shading coefficients and the background (≈ 500 unknowns for a 250 px leg), on the
pixels from ``outside_px`` outside one limb to the same outside the other, between the leg's ends
(less a margin for the end caps), not within ``occlusion_margin_px`` of another leg's predicted
silhouette or of a given occluder (the plate), nor near the image border. The scene is modelled only
at the pixels the PSF reaches from a residual pixel and blurred by a sparse matrix; the Jacobian is
analytic in the background (linear in it) and by forward differences in the 7 others; a weak
smoothness prior between background knots settles the knots no residual pixel sees.

Measured on the simulator's frames (hil_tests/test_edge_tracker_rendered.py, 6 poses, default
appearance: textured background, Lambert shading, 1 DN noise; tracker → refined): hexapod directions
median 3.7 → 0.30 mrad, max 12.7 → 2.0 mrad, edges median 0.066 → 0.004 px; Par4 median 21 → 1.0 mrad,
max 78 → 2.8 mrad, edges median 0.16 → 0.0045 px. Without noise on a plain background the maximum is
0.4 / 0.9 mrad: what is left on the default frames is the read noise and the background texture.
Cost: ≈ 0.3–0.6 s CPU per leg (2–3.5 s per hexapod frame, ≈ 1 s per Par4 frame) — a refinement to run
when asked (a calibration, a static pose), not in the servo loop.

A leg is refined only when the fit can be trusted; otherwise it keeps the tracker's lines and
``refined`` is False with a reason: a limb not measured, a distorted camera (not supported: the
limb lines would be curves), too short a clear stretch of both limbs, no convergence, a large residual,
a large uncertainty, a large move from the tracker's lines (a refinement corrects the tracker's bias
of 0.03–0.24 px, it does not find a new edge: ``LimbFitParams.max_shift_px``). Never a silently wrong line.
"""

from __future__ import annotations

import math
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import scipy.optimize
import scipy.sparse

from jointfree.vision.camera_model import CameraModel
from jointfree.vision.lines import limb_segments

__all__ = [
    "LegRefinement",
    "LimbFitParams",
    "box_coverage",
    "leg_outline_px",
    "polygon_mask",
    "profile_model",
    "refine_leg",
    "refine_legs",
]


@dataclass(frozen=True)
class LimbFitParams:
    """Tuning of :func:`refine_leg` (pixels, grey levels DN of an 8-bit image).

    Attributes:
        psf_sigma_px: σ of the camera's Gaussian point-spread function, px (a calibrated camera
            parameter; 0: the pixel's box filter only).
        outside_px: residual pixels reach this far outside each limb, px (the background's support).
        knot_px: spacing of the background knots along the leg, px.
        end_margin_px: pixels this far (plus the leg's half width) from a projected end of the axis are
            not used (end caps, the joints).
        occlusion_margin_px: pixels this near another leg's predicted silhouette or an occluder's image
            are not used, px (the prediction's error plus the blur's reach).
        border_px: pixels this near the image border are not used, px.
        min_extent_ratio: the clear stretch of both limbs must cover at least this fraction of the
            leg's length inside the image...
        min_extent_px: ...and at least this many px. The residual errors that are not read noise (the
            background texture the knots do not follow — the renderer's 16 px octave —, the shading
            model) vary along the leg on a scale of ≈ 16 px; 80 px spans 5 such periods. Over a
            shorter stretch they do not average and the independent-pixel σ is too small: measured,
            a Par4 leg with a 50 px stretch 0.10 px off at σ 0.017 px (≈ 6σ); the shortest stretch
            of a correctly refined leg on the tests' frames is 100 px (hexapod) / 120 px (Par4).
        loss_scale_dn: soft-L1 scale of the residuals, DN (the noise plus small model errors).
        max_rms_dn: refuse a fit whose robust residual RMS exceeds this, DN.
        max_sigma_px: refuse a fit whose limb-line standard deviation (at the ends of the clear
            stretch, from the Jacobian) exceeds this, px.
        max_shift_px: refuse a fit that moves a limb line farther than this from the tracker's, px:
            twice the largest correction a correct fit made on the tests' frames (the tracker's
            shading bias on the Par4's 8–12 px legs: 0.24 px; hexapod 0.17 px) — a larger move is a
            different edge, not a correction.
        max_nfev: function evaluations allowed to the fit.
        background_order: the background across the leg, per knot and side: 1 level + slope, 2 also a
            curvature (in the distance outside the limb, px).
        fit_psf: also fit the PSF's σ per leg, starting from ``psf_sigma_px`` (reported in
            ``LegRefinement.psf_sigma_px``).
        smooth_weight: weight of the background's smoothness prior (first differences between knots,
            DN⁻¹·DN: a 1 DN step between knots costs as much as a 0.05 DN pixel residual).
    """

    psf_sigma_px: float = 0.7
    outside_px: float = 3.5
    knot_px: float = 3.0
    end_margin_px: float = 4.0
    occlusion_margin_px: float = 4.0
    border_px: float = 3.0
    min_extent_ratio: float = 0.5
    min_extent_px: float = 80.0
    loss_scale_dn: float = 3.0
    max_rms_dn: float = 4.0
    max_sigma_px: float = 0.02
    max_shift_px: float = 0.5
    max_nfev: int = 200
    smooth_weight: float = 0.05
    background_order: int = 1
    fit_psf: bool = False

    def __post_init__(self) -> None:
        if not 0.0 <= self.psf_sigma_px <= 5.0:
            raise ValueError(f"LimbFitParams: psf_sigma_px must be in [0, 5], got {self.psf_sigma_px}")
        if self.outside_px < 1.0 or self.knot_px < 1.0:
            raise ValueError("LimbFitParams: outside_px and knot_px must be >= 1 px")


@dataclass
class LegRefinement:
    """Refined limb edges of one leg or of all legs of a frame.

    Attributes:
        edges: (2, 3) or (n, 2, 3) unit interpretation-plane normals (camera frame), oriented as the
            input; the tracker's own where not refined.
        refined: () or (n,) bool: the model fit was trusted and replaced the tracker's lines.
        sigma_px: (2,) or (n, 2) standard deviation of each refined limb line at the farther projected
            end of the leg (extrapolated past the clear stretch), px (NaN where not refined).
        shift_px: (2,) or (n, 2) largest move of each limb line from the tracker's over the clear stretch,
            px (NaN where not refined).
        rms_dn: () or (n,) robust RMS residual of the fit, DN (NaN where no fit ran).
        reason: why each leg was not refined ("" when refined).
        psf_sigma_px: () or (n,) the fitted PSF σ, px, with ``LimbFitParams.fit_psf`` (NaN otherwise).
    """

    edges: np.ndarray
    refined: np.ndarray
    sigma_px: np.ndarray
    shift_px: np.ndarray
    rms_dn: np.ndarray
    reason: list[str] = field(default_factory=list)
    psf_sigma_px: np.ndarray = field(default_factory=lambda: np.array(np.nan))


def box_coverage(d: np.ndarray, ca: Any, cb: Any) -> np.ndarray:
    """Area of the unit pixel square on the inner side of a straight edge at signed distance ``d`` px
    from the pixel centre (> 0 inside), the edge's unit normal having |components| ``ca``, ``cb``: the
    CDF of the square's projection on the normal, the convolution of two boxes of widths ca and cb (a
    trapezoid). Any shapes that broadcast; float64."""
    a = np.maximum(ca, cb)
    b = np.maximum(np.minimum(ca, cb), 1e-9)
    full = 0.5 * (a + b)
    lin = 0.5 * (a - b)
    dc = np.clip(d, -full, full)
    acc = np.square(dc + full) - np.square(np.maximum(dc + lin, 0.0)) - np.square(np.maximum(dc - lin, 0.0))
    return np.asarray(acc * (0.5 / (a * b)))


def _psf_kernel(sigma_px: float, taps: int = 0) -> np.ndarray:
    """(k,) float64 sampled Gaussian PSF (1-D factor), out to 3σ from the centre pixel's edge (or
    ``taps`` long)."""
    if sigma_px <= 0:
        return np.ones(1)
    k = taps or 2 * max(math.ceil(3.0 * sigma_px - 0.5), 1) + 1
    return np.asarray(cv2.getGaussianKernel(k, sigma_px, cv2.CV_64F).ravel())


def _shade(d1: np.ndarray, d2: np.ndarray, cos_t: float, A: float, B: float, C: float) -> np.ndarray:
    """Lambert + ambient shading of a cylinder at pixels with limb distances d1, d2 (px, > 0 inside):
    A + max(0, B cos φ + C sin φ), sin φ = cosθ·(d² − d¹)/(d¹ + d²) clipped to [−1, 1]."""
    lat = np.clip(cos_t * (d2 - d1) / np.maximum(d1 + d2, 1e-3), -1.0, 1.0)
    return np.asarray(A + np.maximum(B * np.sqrt(1.0 - lat * lat) + C * lat, 0.0))


def profile_model(
    s_px: np.ndarray,
    left_px: float,
    right_px: float,
    shading: tuple[float, float, float],
    background: tuple[float, float, float, float],
    *,
    psf_sigma_px: float = 0.7,
    cos_theta: float = 1.0,
    supersample: int = 1,
) -> np.ndarray:
    """1-D version of the model across a leg perpendicular to an axis-aligned image (a vertical leg):
    the grey level (DN) of pixels centred at ``s_px`` (consecutive integers, (m,)) with limb edges at
    ``left_px`` < ``right_px``; ``shading`` (A, B, C); ``background`` (level left, slope left, level
    right, slope right) with slopes per px away from the limb. ``supersample`` > 1 integrates the
    shading over the pixel (that many samples) instead of sampling it at the centre. The PSF is the
    sampled Gaussian of :func:`refine_leg` (its 1-D factor: an axis-aligned edge is separable)."""
    s = np.asarray(s_px, dtype=float)
    A, B, C = shading
    bl, sl, br, sr = background
    n = max(int(supersample), 1)
    sub = (np.arange(n) + 0.5) / n - 0.5
    if n == 1:
        d1, d2 = s - left_px, right_px - s
        cov = box_coverage(d1, 1.0, 0.0) * box_coverage(d2, 1.0, 0.0)
        lit = cov * _shade(d1, d2, cos_theta, A, B, C)
    else:
        x = s[:, None] + sub
        d1, d2 = x - left_px, right_px - x
        # Each sub-interval's own exact coverage (continuous in the edges), its shading at its centre.
        part = np.clip(n * d1 + 0.5, 0.0, 1.0) * np.clip(n * d2 + 0.5, 0.0, 1.0)
        lit = np.mean(part * _shade(np.maximum(d1, 0.0), np.maximum(d2, 0.0), cos_theta, A, B, C), axis=1)
        cov = np.mean(part, axis=1)
    mid = 0.5 * (left_px + right_px)
    bg = np.where(s < mid, bl + sl * (left_px - s), br + sr * (s - right_px))
    img = lit + (1.0 - cov) * bg
    k = _psf_kernel(psf_sigma_px)
    r = len(k) // 2
    padded = np.pad(img, r, mode="edge")
    return np.asarray(np.convolve(padded, k, mode="valid"))


@dataclass
class _LegProblem:
    """The fixed part of one leg's fit: the modelled pixels (the residual pixels and their PSF
    neighbours), the blur from them to the residual pixels, the tracker's lines, background knots."""

    U: np.ndarray  # (M,) pixel u of the modelled pixels
    V: np.ndarray  # (M,)
    t: np.ndarray  # (M,) their position along the leg, px
    blur: scipy.sparse.csr_matrix  # (N, M) the PSF from the modelled pixels to the residual pixels
    obs: np.ndarray  # (N,) observed grey levels at the residual pixels
    lines: np.ndarray  # (2, 3) tracker's pixel lines, (a, b) unit, > 0 inside
    t_dir: np.ndarray  # (2,) unit image direction along the leg
    t_c: float  # centre of the clear stretch along t, px
    t_half: float  # half its length, px
    t_knot0: float
    n_knots: int
    n_comp: int  # background terms per knot and side: level, slope[, curvature]
    knot_px: float
    cos_t: float
    res_uv: np.ndarray  # (N, 2) pixel (u, v) of the residual pixels (diagnostics)
    smooth: scipy.sparse.csr_matrix  # (n_smooth, n_params) weighted first differences of the background
    tap_ids: np.ndarray | None = None  # fitting the PSF: each entry of ``blur``'s data → its kernel tap
    taps: int = 0  # fitting the PSF: the kernel's length

    @property
    def n_bg(self) -> int:
        return 2 * self.n_comp * self.n_knots

    def blur_at(self, x: np.ndarray) -> scipy.sparse.csr_matrix:
        """The PSF matrix for parameters ``x`` (its last entry σ when the PSF is fitted)."""
        if self.tap_ids is None:
            return self.blur
        k = _psf_kernel(min(max(float(x[-1]), 0.2), 3.0), self.taps)
        G = self.blur.copy()
        G.data = np.outer(k, k).ravel()[self.tap_ids]
        return G


def _scene(
    p: _LegProblem, x: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The modelled scene before the lens at the modelled pixels for parameters ``x``
    [δ₁, q₁, δ₂, q₂, A, B, C, background (2 sides × n_knots × (level, slope))] → (image (M,), and for
    the background's Jacobian: 1 − coverage, the side (0: nearer limb 1), the distance outside the
    nearer limb (px), the knot position (M,) each)."""
    tau = (p.t - p.t_c) / p.t_half
    d = []
    ab = []
    for j in range(2):
        a, b, c = p.lines[j]
        off, q = x[2 * j], x[2 * j + 1]
        ga = a - q * p.t_dir[0] / p.t_half
        gb = b - q * p.t_dir[1] / p.t_half
        g = math.hypot(ga, gb)
        d.append((a * p.U + b * p.V + c - off - q * tau) / g)
        ab.append((abs(ga) / g, abs(gb) / g))
    d1, d2 = d
    cov = box_coverage(d1, *ab[0]) * box_coverage(d2, *ab[1])
    shade = _shade(d1, d2, p.cos_t, x[4], x[5], x[6])
    bgp = x[7 : 7 + p.n_bg].reshape(2, p.n_knots, p.n_comp)
    kf = np.clip((p.t - p.t_knot0) / p.knot_px, 0.0, p.n_knots - 1.000001)
    k0 = kf.astype(np.intp)
    w = kf - k0
    side = (d1 >= d2).astype(np.intp)  # 0: nearer limb 1, 1: nearer limb 2
    out_dist = np.where(side == 0, -d1, -d2)
    bg = np.zeros_like(w)
    power = np.ones_like(w)
    for c in range(p.n_comp):
        bg += ((1.0 - w) * bgp[side, k0, c] + w * bgp[side, k0 + 1, c]) * power
        power = power * out_dist
    uncov = 1.0 - cov
    return cov * shade + uncov * bg, uncov, side, out_dist, kf


def _residuals(x: np.ndarray, p: _LegProblem) -> np.ndarray:
    """The pixel residuals (N,), DN, then the background's smoothness terms."""
    return np.concatenate([p.blur_at(x) @ _scene(p, x)[0] - p.obs, p.smooth @ x])


def _smoothness(n_knots: int, n_comp: int, weight: float, n_params: int) -> scipy.sparse.csr_matrix:
    """``weight`` × the first differences between neighbouring background knots (each side, level and
    slope): a weak prior that only settles knots no residual pixel sees (behind an occluder, past the
    clear stretch) — without it their parameters are free and the trust region misreads their scale."""
    rows, cols, vals = [], [], []
    r = 0
    for side in range(2):
        for comp in range(n_comp):
            for k in range(n_knots - 1):
                c = 7 + (side * n_knots + k) * n_comp + comp
                rows += [r, r]
                cols += [c, c + n_comp]
                vals += [-weight, weight]
                r += 1
    return scipy.sparse.csr_matrix((vals, (rows, cols)), shape=(r, n_params))


# LSMR's tolerance in each trust-region step (its default: measured, 1e-8 gives the same lines to 1e-4 px).
_LSMR_TOL = 1e-6

# Finite-difference steps of the line (px) and shading (DN) parameters in the Jacobian.
_FD_STEP = np.array([1e-6, 1e-6, 1e-6, 1e-6, 1e-5, 1e-5, 1e-5])


def _jacobian(x: np.ndarray, p: _LegProblem) -> scipy.sparse.csr_matrix:
    """(N, n_params) Jacobian: forward differences for the 7 line and shading parameters; analytic for
    the background (linear in it: the PSF applied to (1 − coverage) × its interpolation weights)."""
    m0, uncov, side, out_dist, kf = _scene(p, x)
    G = p.blur_at(x)
    cols = []
    for i in range(7):
        xi = x.copy()
        xi[i] += _FD_STEP[i]
        cols.append((_scene(p, xi)[0] - m0) / _FD_STEP[i])
    dense = G @ np.column_stack(cols)
    k0 = kf.astype(np.intp)
    w = kf - k0
    nc = p.n_comp
    base = 7 + (side * p.n_knots + k0) * nc
    M = p.U.size
    rows = np.repeat(np.arange(M), 2 * nc)
    col = np.column_stack([base + c for c in range(2 * nc)]).ravel()
    powers = [uncov * out_dist**c for c in range(nc)]
    val = np.column_stack([*(pw * (1 - w) for pw in powers), *(pw * w for pw in powers)]).ravel()
    D = scipy.sparse.csr_matrix((val, (rows, col)), shape=(M, x.size))
    J = G @ D
    blocks = [scipy.sparse.csr_matrix(dense), J[:, 7 : 7 + p.n_bg]]
    if p.tap_ids is not None:  # the PSF's σ, last: forward difference through the blur only
        xs = x.copy()
        xs[-1] += 1e-6
        blocks.append(scipy.sparse.csr_matrix(((p.blur_at(xs) @ m0 - G @ m0) / 1e-6)[:, None]))
    pixels = scipy.sparse.hstack(blocks, format="csr")
    return scipy.sparse.vstack([pixels, p.smooth], format="csr")


def _blur_matrix(
    use: np.ndarray, kernel: np.ndarray
) -> tuple[scipy.sparse.csr_matrix, np.ndarray, np.ndarray]:
    """The sampled separable PSF ``kernel`` (k,) from the pixels it reaches to the residual pixels
    ``use`` (h, w) bool of a box → ((N, M) sparse matrix, (M,) flat box indices of the modelled pixels,
    the kernel tap (row-major in the k × k kernel) of each of the matrix's stored entries).
    The residual pixels must lie at least the kernel's radius inside the box."""
    w = use.shape[1]
    r = len(kernel) // 2
    ry, rx = np.nonzero(use)
    dy, dx = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
    wts = np.outer(kernel, kernel).ravel()
    yy = (ry[:, None] + dy.ravel()).ravel()
    xx = (rx[:, None] + dx.ravel()).ravel()
    flat = yy * w + xx
    model_idx, col = np.unique(flat, return_inverse=True)
    N = ry.size
    G = scipy.sparse.csr_matrix(
        (np.tile(wts, N), (np.repeat(np.arange(N), wts.size), col.ravel())), shape=(N, model_idx.size)
    )
    # Which kernel tap each stored entry is (the sparse format reorders them): to re-weight for a new σ.
    ids = scipy.sparse.csr_matrix(
        (np.tile(np.arange(wts.size) + 1.0, N), (np.repeat(np.arange(N), wts.size), col.ravel())),
        shape=(N, model_idx.size),
    )
    return G, model_idx, np.rint(ids.data - 1.0).astype(np.intp)


def _unrefined(edges: np.ndarray, reason: str, rms: float = math.nan) -> LegRefinement:
    nan2 = np.full(2, np.nan)
    return LegRefinement(
        np.array(edges, dtype=float), np.array(False), nan2, nan2.copy(), np.array(rms), [reason]
    )


def polygon_mask(shape: tuple[int, int], polys_px: list[np.ndarray], grow_px: float) -> np.ndarray:
    """(h, w) bool: pixels inside any of the convex polygons (k, 2) px, grown by ``grow_px``."""
    m: np.ndarray = np.zeros(shape, np.uint8)
    for poly in polys_px:
        if len(poly) >= 3 and np.all(np.isfinite(poly)):
            cv2.fillConvexPoly(m, np.round(poly * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
    if grow_px > 0 and m.any():
        r = math.ceil(grow_px)
        m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    return m.astype(bool)


def leg_outline_px(camera: CameraModel, axis_cam: np.ndarray, radius_m: float) -> np.ndarray | None:
    """(4, 2) px quadrilateral of a leg's silhouette (its two limb segments) from its axis end points
    (2, 3), camera frame, or None when it cannot be projected."""
    a, b = axis_cam
    u = (b - a) / max(float(np.linalg.norm(b - a)), 1e-12)
    # The end caps reach past the axis ends by up to R along the axis (a disc seen obliquely).
    lim = limb_segments((a - radius_m * u)[None], (b + radius_m * u)[None], radius_m)[0]  # (2, 2, 3)
    if not np.all(np.isfinite(lim)) or np.any(lim[..., 2] <= 1e-6):
        return None
    px = camera.project(lim.reshape(-1, 3)).reshape(2, 2, 2)
    return np.array([px[0, 0], px[0, 1], px[1, 1], px[1, 0]])


def refine_leg(
    image: np.ndarray,
    camera: CameraModel,
    edges: np.ndarray,
    axis_cam: np.ndarray,
    radius_m: float,
    *,
    excluded: np.ndarray | None = None,
    params: LimbFitParams | None = None,
) -> LegRefinement:
    """Refine one leg's two limb edges by fitting the shaded-cylinder image model (module docstring).

    Args:
        image: (H, W) grey image (uint8 or float), DN.
        camera: the camera model (undistorted: a distorted camera is refused, the leg left unrefined).
        edges: (2, 3) the tracker's limb normals n¹, n² (camera frame, unit, either orientation).
        axis_cam: (2, 3) the leg's axis end points (camera frame, m) — the model's prediction: only the
            leg's extent is taken from it.
        radius_m: leg radius, m.
        excluded: (H, W) bool, pixels not to use (other legs, the plate), or None.
        params: tuning.

    Returns:
        A :class:`LegRefinement` with (2, 3) edges, oriented as ``edges``.
    """
    p_ = params or LimbFitParams()
    edges = np.asarray(edges, dtype=float)
    if edges.shape != (2, 3) or not np.all(np.isfinite(edges)) or np.any(np.linalg.norm(edges, axis=1) < 0.5):
        return _unrefined(np.nan_to_num(edges), "limb not measured")
    if camera.has_distortion:
        return _unrefined(edges, "distorted camera not supported")
    H, W = image.shape[:2]
    lines = camera.normal_to_pixel_line(edges)  # (2, 3), (a, b) unit
    ends_px = camera.project(np.asarray(axis_cam, dtype=float))
    if not np.all(np.isfinite(ends_px)) or not np.all(np.isfinite(lines)):
        return _unrefined(edges, "leg not projectable")
    mid = ends_px.mean(axis=0)
    sign = np.sign(lines[:, 0] * mid[0] + lines[:, 1] * mid[1] + lines[:, 2])
    if np.any(sign == 0):
        return _unrefined(edges, "axis on a limb line")
    lines = lines * sign[:, None]  # > 0 on the leg's side of each limb
    nd = lines[0, :2] - lines[1, :2]  # the inner normals point at each other
    nd /= np.linalg.norm(nd)
    t_dir = np.array([-nd[1], nd[0]])
    t_ends = np.sort(ends_px @ t_dir)
    width_px = float(lines[0] @ [*mid, 1.0] + lines[1] @ [*mid, 1.0])
    if width_px < 3.0:
        return _unrefined(edges, "leg narrower than 3 px")
    half_w = 0.5 * width_px
    t_lo = t_ends[0] + half_w + p_.end_margin_px
    t_hi = t_ends[1] - half_w - p_.end_margin_px
    if t_hi - t_lo < p_.min_extent_px:
        return _unrefined(edges, "leg too short")
    # The box: the band around the leg over [t_lo, t_hi], grown by the blur's reach.
    # Fitting the PSF: a kernel long enough for σ up to 1.5× the calibrated one.
    taps = 2 * max(math.ceil(4.5 * p_.psf_sigma_px - 0.5), 1) + 1 if p_.fit_psf and p_.psf_sigma_px > 0 else 0
    kernel = _psf_kernel(p_.psf_sigma_px, taps)
    reach = len(kernel) // 2 + 1
    corners = []
    for tt in (t_lo, t_hi):
        c = mid + (tt - float(mid @ t_dir)) * t_dir
        for ss in (-1.0, 1.0):
            corners.append(c + ss * (half_w + p_.outside_px + 2.0) * nd)
    cp = np.array(corners)
    r0 = max(math.floor(cp[:, 1].min()) - reach, 0)
    r1 = min(math.ceil(cp[:, 1].max()) + reach + 1, H)
    c0 = max(math.floor(cp[:, 0].min()) - reach, 0)
    c1 = min(math.ceil(cp[:, 0].max()) + reach + 1, W)
    if r1 - r0 < 4 or c1 - c0 < 4:
        return _unrefined(edges, "outside the image")
    V, U = np.mgrid[r0:r1, c0:c1].astype(float)
    t = t_dir[0] * U + t_dir[1] * V
    d1 = lines[0, 0] * U + lines[0, 1] * V + lines[0, 2]
    d2 = lines[1, 0] * U + lines[1, 1] * V + lines[1, 2]
    use = (d1 >= -p_.outside_px) & (d2 >= -p_.outside_px) & (t >= t_lo) & (t <= t_hi)
    bd = p_.border_px
    use &= (np.abs(U - 0.5 * (W - 1)) <= 0.5 * (W - 1) - bd) & (
        np.abs(V - 0.5 * (H - 1)) <= 0.5 * (H - 1) - bd
    )
    if excluded is not None:
        use &= ~excluded[r0:r1, c0:c1]
    # The clear stretch: along t, where both limbs have their edge pixels in use.
    edge1 = use & (np.abs(d1) < 1.0)
    edge2 = use & (np.abs(d2) < 1.0)
    if edge1.sum() < 10 or edge2.sum() < 10:
        return _unrefined(edges, "limb hidden")
    bins = np.arange(math.floor(t_lo), math.ceil(t_hi) + 1.0, 2.0)
    h1 = np.histogram(t[edge1], bins)[0] > 0
    h2 = np.histogram(t[edge2], bins)[0] > 0
    both = h1 & h2
    inside_len = float(both.size * 2.0)
    clear = float(both.sum() * 2.0)
    if clear < p_.min_extent_px or clear < p_.min_extent_ratio * inside_len:
        return _unrefined(edges, f"clear stretch {clear:.0f} of {inside_len:.0f} px")
    tb = bins[:-1][both]
    t_c = 0.5 * (float(tb.min()) + float(tb.max()) + 2.0)
    t_half = max(0.5 * (float(tb.max()) + 2.0 - float(tb.min())), 1.0)
    # The box must hold every pixel the PSF reaches from a residual pixel.
    r = len(kernel) // 2
    if r > 0:
        use[:r], use[-r:], use[:, :r], use[:, -r:] = False, False, False, False
    # Background knots over the box's t range (every modelled pixel needs its two knots).
    tmin, tmax = float(t.min()), float(t.max())
    n_knots = math.ceil((tmax - tmin) / p_.knot_px) + 2
    img = np.asarray(image[r0:r1, c0:c1], dtype=float)
    blur, model_idx, tap_ids = _blur_matrix(use, kernel)
    n_par = 7 + 2 * (p_.background_order + 1) * n_knots + (1 if taps else 0)
    cos_t = _cos_theta(edges)
    Uf, Vf = U.ravel()[model_idx], V.ravel()[model_idx]
    prob = _LegProblem(
        Uf, Vf, t_dir[0] * Uf + t_dir[1] * Vf, blur, img[use], lines, t_dir, t_c, t_half,
        tmin, n_knots, p_.background_order + 1, p_.knot_px, cos_t, np.column_stack([U[use], V[use]]),
        _smoothness(n_knots, p_.background_order + 1, p_.smooth_weight, n_par),
        tap_ids if taps else None, taps,
    )  # fmt: skip
    x0 = _initial(prob, img, d1, d2, t, use, p_.psf_sigma_px)
    try:
        with _one_blas_thread():
            sol = _fit(prob, x0, p_)
            tau_end = float(np.max(np.abs(t_ends - t_c))) / t_half
            sigma = _line_sigma(sol, float(np.std(sol.fun[: prob.obs.size])), max(tau_end, 1.0))
    except (ValueError, np.linalg.LinAlgError) as exc:
        return _unrefined(edges, f"fit failed: {exc}")
    r = sol.fun[: prob.obs.size]
    rms = float(
        np.sqrt(np.mean(p_.loss_scale_dn**2 * 2.0 * (np.sqrt(1.0 + (r / p_.loss_scale_dn) ** 2) - 1.0)))
    )
    if sol.status <= 0:
        return _unrefined(edges, "fit did not converge", rms)
    if not rms <= p_.max_rms_dn:
        return _unrefined(edges, f"residual {rms:.1f} DN", rms)
    x = sol.x
    shift = np.array([abs(x[0]) + abs(x[1]), abs(x[2]) + abs(x[3])])
    if not np.all(shift <= p_.max_shift_px):
        return _unrefined(edges, f"moved {shift.max():.2f} px from the tracker", rms)
    if not np.all(sigma <= p_.max_sigma_px):
        return _unrefined(edges, f"uncertain: σ {np.nanmax(sigma):.3f} px", rms)
    new_lines = np.empty((2, 3))
    for j in range(2):
        a, bb, c = lines[j]
        off, q = x[2 * j], x[2 * j + 1]
        ga, gb = a - q * t_dir[0] / t_half, bb - q * t_dir[1] / t_half
        new_lines[j] = (ga, gb, c - off + q * t_c / t_half)
    n_new = camera.pixel_line_to_normal(new_lines)
    # Oriented as the input; never zeroed (np.sign(0) would, for a normal ⟂ the input, still flagged).
    n_new *= np.where(np.sum(n_new * edges, axis=1) < 0.0, -1.0, 1.0)[:, None]
    psf = float(x[-1]) if prob.tap_ids is not None else math.nan
    return LegRefinement(n_new, np.array(True), sigma, shift, np.array(rms), [""], np.array(psf))


def _fit(prob: _LegProblem, x0: np.ndarray, p_: LimbFitParams) -> Any:
    """The robust least-squares fit of one leg (trust-region reflective, sparse steps by LSMR)."""
    return scipy.optimize.least_squares(
        _residuals,
        x0,
        jac=_jacobian,
        args=(prob,),
        loss="soft_l1",
        f_scale=p_.loss_scale_dn,
        x_scale="jac",
        tr_solver="lsmr",
        tr_options={"atol": _LSMR_TOL, "btol": _LSMR_TOL},
        max_nfev=p_.max_nfev,
        xtol=1e-8,
        ftol=1e-8,
    )


def _one_blas_thread() -> AbstractContextManager[object]:
    """Single-threaded BLAS while fitting, when threadpoolctl is installed (as
    jointfree.control.diagnosis.report): LSMR makes thousands of BLAS calls on ~10⁴-long vectors, where
    a multi-threaded OpenBLAS on a busy machine mostly spins (measured: 2 s → 10–30 s CPU per frame)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def _cos_theta(edges: np.ndarray) -> float:
    """cosθ of a leg from its two limb normals: the planes meet at π − 2θ, |n¹·n²| = cos 2θ."""
    c2 = min(
        abs(float(edges[0] @ edges[1])) / float(np.linalg.norm(edges[0]) * np.linalg.norm(edges[1])), 1.0
    )
    return math.sqrt(0.5 * (1.0 + c2))


def _initial(
    p: _LegProblem,
    img: np.ndarray,
    d1: np.ndarray,
    d2: np.ndarray,
    t: np.ndarray,
    use: np.ndarray,
    sigma0_px: float,
) -> np.ndarray:
    """Start: the tracker's lines; shading by linear least squares on the leg's interior (away from
    the limbs, where the blur does not reach the background); background levels per knot from the
    nearest pixels outside each limb, slopes 0."""
    x = np.zeros(p.smooth.shape[1])
    if p.tap_ids is not None:
        x[-1] = sigma0_px
    inner = use & (d1 > 2.0) & (d2 > 2.0)
    if inner.sum() >= 6:
        lat = np.clip(p.cos_t * (d2 - d1) / np.maximum(d1 + d2, 1e-3), -1.0, 1.0)[inner]
        M = np.column_stack([np.ones(lat.size), np.sqrt(1.0 - lat * lat), lat])
        x[4:7] = np.linalg.lstsq(M, img[inner], rcond=None)[0]
    else:
        x[4] = (
            float(np.median(img[use & (d1 > 0) & (d2 > 0)])) if (use & (d1 > 0) & (d2 > 0)).any() else 128.0
        )
    bg = x[7 : 7 + p.n_bg].reshape(2, p.n_knots, p.n_comp)
    kk = np.clip(np.rint((t - p.t_knot0) / p.knot_px).astype(np.intp), 0, p.n_knots - 1)
    for side, dd in ((0, d1), (1, d2)):
        out = use & (dd < -1.5)
        level = float(np.median(img[out])) if out.any() else 50.0
        bg[side, :, 0] = level
        if out.any():
            sums = np.bincount(kk[out], img[out], p.n_knots)
            cnt = np.bincount(kk[out], None, p.n_knots)
            have = cnt > 0
            bg[side, have, 0] = sums[have] / cnt[have]
    return x


def _line_sigma(sol: Any, sigma_dn: float, tau_end: float) -> np.ndarray:
    """(2,) standard deviation of each limb line at the farther projected end of the leg (τ = ±
    ``tau_end`` ≥ 1: the line extrapolated past its clear stretch, where the leg's direction is used),
    px, from the Jacobian at the solution (Gauss–Newton covariance, residual σ ``sigma_dn``).

    It treats the pixels' residuals as independent. Measured on the rendered frames (default
    appearance, both robots, 6 poses): the sandwich covariance with the residuals' empirical 2-D
    autocovariance (Bartlett weights, lags up to 4 px) is 0.80–0.94 of this one — the texture and
    shading errors do not correlate along the lines' influence weights on the clear stretches the
    fit accepts — and |error|/σ has median 1.0 (hexapod) / 1.1 (Par4). What it misses is a short
    stretch (the Par4 leg 0.10 px off at σ 0.017 px had 50 px): refused by ``min_extent_px``."""
    J = sol.jac
    JtJ = (J.T @ J).toarray() if scipy.sparse.issparse(J) else np.asarray(J.T @ J)
    try:
        cov = np.linalg.pinv(JtJ)[:4, :4] * float(sigma_dn) ** 2
    except np.linalg.LinAlgError:
        return np.full(2, np.inf)
    out = np.empty(2)
    for j in range(2):
        c = cov[2 * j : 2 * j + 2, 2 * j : 2 * j + 2]
        # displacement off + q·τ: its variance at τ = ±tau_end, the larger of the two
        out[j] = math.sqrt(max(c[0, 0] + tau_end**2 * c[1, 1] + 2.0 * tau_end * abs(c[0, 1]), 0.0))
    return out


def refine_legs(
    image: np.ndarray,
    camera: CameraModel,
    edges: np.ndarray,
    edge_valid: np.ndarray,
    segments_cam: np.ndarray,
    radius_m: float,
    *,
    occluders_cam: list[np.ndarray] | None = None,
    params: LimbFitParams | None = None,
) -> LegRefinement:
    """Refine every leg of a frame whose two limbs the tracker measured (:func:`refine_leg`).

    Args:
        image: (H, W) grey image, DN.
        camera: the camera model.
        edges: (n, 2, 3) the tracker's limb normals (camera frame).
        edge_valid: (n, 2) bool, the tracker's valid flags (a leg is refined only with both).
        segments_cam: (n, 2, 3) the legs' predicted axis end points (camera frame, m): each leg's extent,
            and the other legs' silhouettes whose pixels (grown by ``occlusion_margin_px``) it does not use.
        radius_m: leg radius, m.
        occluders_cam: planar convex polygons ((k, 3) vertices each, camera frame, m), e.g. the plate,
            whose images are not used either.
        params: tuning.

    Returns:
        A :class:`LegRefinement` with (n, 2, 3) edges (zeros where the tracker's edge was lost).
    """
    p_ = params or LimbFitParams()
    n = len(edges)
    H, W = image.shape[:2]
    seg = np.asarray(segments_cam, dtype=float)
    outlines = [leg_outline_px(camera, seg[i], radius_m) for i in range(n)]
    polys = []
    for poly in occluders_cam or []:
        P = np.asarray(poly, dtype=float)
        if np.all(P[:, 2] > 1e-6):
            polys.append(camera.project(P))
    base = polygon_mask((H, W), polys, p_.occlusion_margin_px)
    out_edges = np.array(edges, dtype=float)
    refined = np.zeros(n, bool)
    sigma = np.full((n, 2), np.nan)
    shift = np.full((n, 2), np.nan)
    rms = np.full(n, np.nan)
    psf = np.full(n, np.nan)
    reasons = []
    valid = np.asarray(edge_valid, dtype=bool)
    for i in range(n):
        if not valid[i].all():
            reasons.append("limb not measured")
            continue
        others = [o for j, o in enumerate(outlines) if j != i and o is not None]
        excl = base | polygon_mask((H, W), others, p_.occlusion_margin_px)
        res = refine_leg(image, camera, edges[i], seg[i], radius_m, excluded=excl, params=p_)
        out_edges[i] = res.edges
        refined[i] = bool(res.refined)
        sigma[i], shift[i], rms[i], psf[i] = res.sigma_px, res.shift_px, res.rms_dn, res.psf_sigma_px
        reasons.append(res.reason[0])
    return LegRefinement(out_edges, refined, sigma, shift, rms, reasons, psf)
