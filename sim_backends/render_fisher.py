"""Cramér–Rao lower bound of a leg's direction on the simulator's rendered frames (issue 6).

For a frame of :class:`~jointfree.sim_backends.camera_render.Renderer` at a pose, this module computes,
per leg, the smallest covariance any unbiased estimator of the leg's axis can reach from the frame's
pixels, and propagates it to the leg's direction u (paper 003 eq 8 estimates u from the two limbs).

Observation model (what :meth:`Renderer.render` does at gain 1): pixel p reads
y_p = clip(round(μ_p + σ n_p), 0, 255), μ the noise-free radiance after the lens
(:meth:`Renderer.render_radiance`, float32 DN), n_p independent standard normals (i.i.d. within a
frame; from frame to frame only with ``RenderOptions.independent_noise``), σ =
``RenderOptions.sensor_noise_dn``. The pixels are independent given
μ, so the Fisher information of the parameters θ is

    F = Σ_p I(μ_p) (∂μ_p/∂θ)(∂μ_p/∂θ)ᵀ,

I(μ) the information about μ of one rounded Gaussian reading. ``information``: ``"quantized"`` (the
default, exact for the 8-bit reading: I(μ) = Σ_k p_k'(μ)²/p_k(μ) over the grey levels k, tabulated
over the fractional part of μ — it is periodic in μ away from saturation), ``"additive"``
(1/(σ² + 1/12): rounding as an independent uniform error) or ``"gaussian"`` (1/σ², no rounding). The
quantized and additive ones agree to 1e-5 from σ = 1 DN (0.7 % at 0.5 DN; measured).

Parameters θ (camera frame, m): the leg axis's 4 line DOF — each end point P0, P1 of the leg's segment
moved along two directions perpendicular to the axis: h̲ (the unit moment P0 × u / ‖·‖, normal to the
plane through the camera centre and the axis: a move across the leg in the image) and e = u × h̲ (in
that plane: mostly along the line of sight, seen only through the leg's width and shading). Their
image derivatives are central finite differences of :meth:`Renderer.render_radiance` with only that
leg moved (the z-buffer, the other legs and the plate as rendered). Everything else is known — the
background (texture included), the light, the albedo, the other legs, the ends' positions along the
axis — so the bound is a LOWER bound, valid even for an estimator that knows the scene. Optionally
(``nuisance``) global appearance scalars are unknown too (``RenderOptions`` fields, e.g. the leg
albedo, the ambient fraction, the background level: their derivatives from renderers with those
options changed; ``"light"``: the light's direction, 2 DOF — with the albedo and the ambient fraction
the leg's whole Lambert + ambient shading, as the refinement fits it per leg: the "shading-free"
bound) and the ends' positions along the axis (``"axial"``); the bound on θ is then the Schur
complement's inverse, (F⁻¹)_θθ. On the refinement's pixels the global scalars act as the leg's own; on
the whole frame the other legs and the plate pin them down.

Direction: u = (P1 − P0)/L, so δu = ((a₁ − a₀) h̲ + (b₁ − b₀) e)/L for θ = (a₀, b₀, a₁, b₁) —
the tangent-plane covariance C = A F⁻¹ Aᵀ (2×2, in the basis (h̲, e)), cov(u) = [h̲ e] C [h̲ e]ᵀ (3×3),
and the angle's σ = √(trace C) (rad; the RMS of the angle between the estimated and true direction).

Pixels (``mask``): ``"all"`` — every pixel (the ends and the pixels beside other legs included: the
absolute bound for this frame), ``"limbs"`` — the leg's band away from its ends, nothing else
excluded, or ``"stretch"`` — the pixels :func:`jointfree.vision.limb_profile.
refine_leg` fits (:func:`refinement_mask`: between ``outside_px`` outside each limb, along the leg
less the end margins, not near another leg's silhouette or the plate, nor the image border), computed
here from the true limb lines: the bound for an estimator restricted to the refinement's data.

The per-leg bounds give, for an efficient (unbiased, CRLB-reaching) estimator, the probability that a
leg's angle error is within a tolerance (:func:`prob_within`: the error is a 2-D Gaussian in the
tangent plane) and the expected largest error over a frame's legs (:func:`expected_max`).

Validation (hil_tests/test_render_fisher.py; Monte Carlo on the home frame, plain background, 1 DN
noise drawn independently per seed by :func:`expose_independent` — not the renderer's noise bank, whose
frames are correlated, see there): the oracle fit (:func:`oracle_fit`: the renderer as the model, the
rest of the scene known) attains the bound — hexapod legs 4, 5 over 80 seeds efficiency 1.13 / 0.93
(bound² / mean squared error), Par4 legs 1, 3 over 30 seeds 1.03 / 0.82 —, and tracker →
limb_profile.refine_legs stays above it: over 20 seeds efficiency 0.46 / 0.31 (hexapod) and 0.19 /
0.13 (Par4) against the appearance-known bound, 0.57 / 0.48 and 0.66 / 0.34 against the shading-free
one (the refinement fits the shading and the background per leg, and its model has a small bias).

Measured at the default view (1024×768, default appearance: textured background, Lambert shading,
1 DN, 8-bit; the 6 poses of hil_tests/test_edge_tracker_rendered.py; benchmarks/leg_direction_bound.py),
σ median / max over the legs the refinement can take (a clear stretch ≥ 80 px and ≥ half the leg):

=======  =====================  ===============  ==================  ================================
robot    whole frame, ends free  stretch          stretch, shading    P(every leg within 1 mrad in all
         (appearance known)      (appear. known)  free                6 frames): ends free / stretch /
                                                                      shading free
=======  =====================  ===============  ==================  ================================
hexapod  0.20 / 0.28 mrad        0.22 / 0.36      0.29 / 0.66         0.999 / 0.98 / 0.52
Par4     0.48 / 1.08 (3 > 1)     0.54 / 1.16 (4)  1.02 / 1.42 (11)    0.083 / 0.038 / 0.0002
=======  =====================  ===============  ==================  ================================

(refinement measured on the same frames: hexapod median 0.30 / max 2.0 mrad, Par4 1.03 / 2.81.) With
the ends' positions along the axis known the whole-frame bound falls to 0.01–0.05 (hexapod) and
0.02–0.5 mrad (Par4): the images of the ends then fix the depth tilt — a cue of the renderer's flat
end cuts at exactly known positions, not of a leg ending in joints. So at 1 DN read noise no unbiased
estimator of a Par4 leg's direction from its image is within 1 mrad on every leg of these frames with
a useful probability (its leg 0 — 8 px wide, ‖h‖/R ≈ 215 — has σ ≈ 1.0–1.1 mrad even with the
appearance known; P(every leg of a frame within 1 mrad) 0.59–0.86); for the hexapod it is (σ ≤ 0.36
mrad with the appearance known, ≤ 0.66 with the shading unknown), and the refinement's 2 mrad maximum
is its own loss (efficiency, model bias, the texture), not the noise's. The bound is local and for
unbiased estimators of one frame: N frames with independent noise divide it by √N, and a prior (the
kinematic model's prediction) is not covered.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np
import scipy.integrate
import scipy.special

from jointfree.sim_backends.camera_render import Renderer, RenderOptions
from jointfree.vision.camera_model import CameraModel
from jointfree.vision.camera_setup import CameraSetup
from jointfree.vision.limb_profile import leg_outline_px, polygon_mask
from jointfree.vision.lines import limb_normals

__all__ = [
    "LegBound",
    "LegFisher",
    "LegGeometry",
    "expected_max",
    "expose_independent",
    "leg_dof_basis",
    "oracle_fit",
    "pixel_information",
    "prob_within",
    "refined_direction_errors",
    "refinement_mask",
]

# Fisher information of a rounded reading, tabulated over frac(μ) (see pixel_information).
_TABLE_N = 512


@lru_cache(maxsize=16)
def _quantized_table(sigma_dn: float) -> np.ndarray:
    """(_TABLE_N + 1,) I(μ) of y = round(μ + σn) for μ = k/_TABLE_N, k = 0 … _TABLE_N (DN⁻²):
    Σ_levels p'(μ)²/p(μ), p = Φ((l + ½ − μ)/σ) − Φ((l − ½ − μ)/σ), over levels within 12σ + 2."""
    mu = np.arange(_TABLE_N + 1) / _TABLE_N
    span = math.ceil(12.0 * sigma_dn) + 2
    lev = np.arange(-span, span + 1, dtype=float)[None, :]
    a = (lev - 0.5 - mu[:, None]) / sigma_dn
    b = (lev + 0.5 - mu[:, None]) / sigma_dn
    p = 0.5 * (scipy.special.erfc(-b / math.sqrt(2.0)) - scipy.special.erfc(-a / math.sqrt(2.0)))
    dp = (np.exp(-0.5 * a * a) - np.exp(-0.5 * b * b)) / (math.sqrt(2.0 * math.pi) * sigma_dn)
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(p > 1e-300, dp * dp / p, 0.0)
    return np.asarray(terms.sum(axis=1))


def pixel_information(mu_dn: np.ndarray, read_noise_dn: float, information: str = "quantized") -> np.ndarray:
    """Fisher information about μ of one pixel's reading, per pixel (DN⁻²), same shape as ``mu_dn``.

    ``"quantized"``: y = round(μ + σn) exactly (tabulated over frac(μ), linear interpolation; μ must
    lie in [3σ, 255 − 3σ]: no saturation — asserted); ``"additive"``: 1/(σ² + 1/12); ``"gaussian"``:
    1/σ². σ = ``read_noise_dn`` > 0."""
    if read_noise_dn <= 0:
        raise ValueError("pixel_information: the read noise must be > 0 (without it the bound is 0)")
    mu = np.asarray(mu_dn, dtype=float)
    if information == "gaussian":
        return np.full(mu.shape, 1.0 / read_noise_dn**2)
    if information == "additive":
        return np.full(mu.shape, 1.0 / (read_noise_dn**2 + 1.0 / 12.0))
    if information != "quantized":
        raise ValueError(f"pixel_information: unknown information {information!r}")
    lo, hi = 3.0 * read_noise_dn, 255.0 - 3.0 * read_noise_dn
    if mu.size and not (mu.min() >= lo and mu.max() <= hi):
        raise ValueError(f"pixel_information: μ outside [{lo:g}, {hi:g}] DN (saturation not modelled)")
    table = _quantized_table(float(read_noise_dn))
    frac = (mu - np.floor(mu)) * _TABLE_N
    k = np.minimum(frac.astype(np.intp), _TABLE_N - 1)
    w = frac - k
    return np.asarray((1.0 - w) * table[k] + w * table[k + 1])


def leg_dof_basis(P0: np.ndarray, P1: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The leg's 4 line DOF (camera frame): → (dirs (4, 2, 3): the unit move of [P0, P1] for each DOF
    a₀, b₀, a₁, b₁ — a along h̲, b along e = u × h̲, at end 0 then end 1 —, the tangent basis (2, 3)
    [h̲, e], A (2, 4): δu in that basis = A θ, m⁻¹)."""
    d = np.asarray(P1, float) - np.asarray(P0, float)
    L = float(np.linalg.norm(d))
    u = d / L
    h = np.cross(P0, u)
    hu = h / np.linalg.norm(h)
    e = np.cross(u, hu)
    dirs = np.zeros((4, 2, 3))
    dirs[0, 0], dirs[1, 0], dirs[2, 1], dirs[3, 1] = hu, e, hu, e
    A = np.array([[-1.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 1.0]]) / L
    return dirs, np.stack([hu, e]), A


@dataclass(frozen=True)
class LegGeometry:
    """A leg's image geometry: ``width_px`` between the limbs at the axis midpoint, ``length_px`` of
    the projected axis, ``h_over_r`` = ‖h‖/R (distance of the camera centre from the axis over R), the
    refinement's clear stretch ``clear_px`` (along the leg, both limbs' edge pixels usable) and
    ``inside_px`` (its range inside the image), and the residual pixels ``mask`` (H, W) bool."""

    width_px: float
    length_px: float
    h_over_r: float
    clear_px: float
    inside_px: float
    mask: np.ndarray


def refinement_mask(
    camera: CameraModel,
    segments_cam: np.ndarray,
    leg: int,
    radius_m: float,
    occluders_cam: list[np.ndarray] | None = None,
    *,
    outside_px: float = 3.5,
    end_margin_px: float = 4.0,
    occlusion_margin_px: float = 4.0,
    border_px: float = 3.0,
    psf_radius_px: int = 2,
    exclude_others: bool = True,
) -> LegGeometry:
    """The pixels :func:`jointfree.vision.limb_profile.refine_leg` fits for leg ``leg`` (its defaults,
    ``LimbFitParams``), from the TRUE limb lines instead of the tracker's (they differ by < 0.25 px):
    from ``outside_px`` outside one limb to the same outside the other, along the leg between its
    projected axis ends less half its width and ``end_margin_px``, not within ``occlusion_margin_px``
    of another leg's silhouette or an occluder's image, not within ``border_px`` of the image border
    nor within the PSF's radius of the fit's box (``exclude_others`` False: other legs and occluders not
    excluded — the leg's whole limb region, what an estimator knowing the scene could use away from the
    ends). ``segments_cam`` (n, 2, 3) axis end points, camera
    frame, m; ``occluders_cam``: planar convex polygons ((k, 3), camera frame)."""
    H, W = camera.height, camera.width
    seg = np.asarray(segments_cam, dtype=float)
    P0, P1 = seg[leg]
    u = (P1 - P0) / np.linalg.norm(P1 - P0)
    h = np.cross(P0, u)
    edges = limb_normals(u[None], h[None], radius_m)[0]
    lines = camera.normal_to_pixel_line(edges)
    ends_px = camera.project(seg[leg])
    mid = ends_px.mean(axis=0)
    lines = lines * np.sign(lines[:, 0] * mid[0] + lines[:, 1] * mid[1] + lines[:, 2])[:, None]
    nd = lines[0, :2] - lines[1, :2]
    nd /= np.linalg.norm(nd)
    t_dir = np.array([-nd[1], nd[0]])
    t_ends = np.sort(ends_px @ t_dir)
    width = float(lines[0] @ [*mid, 1.0] + lines[1] @ [*mid, 1.0])
    t_lo = t_ends[0] + 0.5 * width + end_margin_px
    t_hi = t_ends[1] - 0.5 * width - end_margin_px
    V, U = np.mgrid[0:H, 0:W].astype(float)
    t = t_dir[0] * U + t_dir[1] * V
    d1 = lines[0, 0] * U + lines[0, 1] * V + lines[0, 2]
    d2 = lines[1, 0] * U + lines[1, 1] * V + lines[1, 2]
    use = (d1 >= -outside_px) & (d2 >= -outside_px) & (t >= t_lo) & (t <= t_hi)
    use &= (np.abs(U - 0.5 * (W - 1)) <= 0.5 * (W - 1) - border_px) & (
        np.abs(V - 0.5 * (H - 1)) <= 0.5 * (H - 1) - border_px
    )
    others = [
        leg_outline_px(camera, seg[j], radius_m) for j in range(len(seg)) if j != leg and exclude_others
    ]
    polys = [o for o in others if o is not None]
    for poly in (occluders_cam or []) if exclude_others else []:
        P = np.asarray(poly, dtype=float)
        if np.all(P[:, 2] > 1e-6):
            polys.append(camera.project(P))
    use &= ~polygon_mask((H, W), polys, occlusion_margin_px)
    # The image border as the fit's box sees it (the PSF's radius inside the frame).
    r = psf_radius_px
    use[:r], use[H - r :], use[:, :r], use[:, W - r :] = False, False, False, False
    # The clear stretch, as refine_leg judges it (2 px bins along the leg with both limbs' edge pixels).
    bins = np.arange(math.floor(t_lo), math.ceil(t_hi) + 1.0, 2.0)
    if bins.size >= 2:
        h1 = np.histogram(t[use & (np.abs(d1) < 1.0)], bins)[0] > 0
        h2 = np.histogram(t[use & (np.abs(d2) < 1.0)], bins)[0] > 0
        inside, clear = float((bins.size - 1) * 2.0), float((h1 & h2).sum() * 2.0)
    else:
        inside = clear = 0.0
    return LegGeometry(
        width_px=width,
        length_px=float(np.linalg.norm(ends_px[1] - ends_px[0])),
        h_over_r=float(np.linalg.norm(h)) / radius_m,
        clear_px=clear,
        inside_px=inside,
        mask=use,
    )


@dataclass(frozen=True)
class LegBound:
    """The CRLB of one leg's direction in one frame.

    Attributes:
        leg: leg index.
        sigma_rad: √trace of the tangent-plane covariance: the RMS angle error of an efficient
            unbiased estimator, rad.
        cov_tangent: (2, 2) covariance of δu in the basis ``basis``, rad².
        cov_u: (3, 3) covariance of u, camera frame.
        basis: (2, 3) [h̲, e] (see module docstring).
        sigma_lines_px: (4,) σ of each DOF (a₀, b₀, a₁, b₁) as an image displacement at its end, px
            (the depth DOF b: its metres × f/z — a move along the line of sight barely shows).
        fisher: (k, k) Fisher information of θ (first 4, m⁻²) and the nuisance, in that order.
        n_pixels: pixels used with a non-zero derivative.
        mask: ``"all"`` or ``"stretch"`` (or ``"custom"``).
        nuisance: names of the nuisance parameters.
    """

    leg: int
    sigma_rad: float
    cov_tangent: np.ndarray
    cov_u: np.ndarray
    basis: np.ndarray
    sigma_lines_px: np.ndarray
    fisher: np.ndarray
    n_pixels: int
    mask: str
    nuisance: tuple[str, ...]


class LegFisher:
    """The image derivatives and Fisher information of a renderer's frames (see module docstring).

    Args:
        setup: camera setup of the frames (undistorted or not: only renders are used).
        radius_m: leg radius, m.
        options: the frames' appearance (its ``sensor_noise_dn`` is the default read noise; the
            derivatives are of the noise-free radiance).
        seed: the renderer's seed (the background texture: the same as the frames').
        plate_outline_pattern: as :class:`Renderer`'s.
        step_px: finite-difference half step: the image displacement of a moved end point, px (the
            depth DOF moves by the same metres as the lateral one; it is insensitive in 0.005–0.1 px,
            hil_tests/test_render_fisher.py).
    """

    def __init__(
        self,
        setup: CameraSetup,
        radius_m: float,
        options: RenderOptions | None = None,
        seed: int = 0,
        plate_outline_pattern: np.ndarray | None = None,
        step_px: float = 0.02,
    ) -> None:
        self.setup = setup
        self.radius_m = float(radius_m)
        self.options = options or RenderOptions()
        self.seed = seed
        self._outline = plate_outline_pattern
        self.step_px = float(step_px)
        # The derivatives need the radiance only: a renderer without a noise bank.
        self.renderer = self._renderer(replace(self.options, sensor_noise_dn=0.0))
        self._nuisance_renderers: dict[tuple[str, float], Renderer] = {}
        self._deriv_cache: dict[tuple[object, ...], tuple[np.ndarray, tuple[int, int, int, int]]] = {}

    def _renderer(self, options: RenderOptions) -> Renderer:
        return Renderer(self.setup, self.radius_m, self._outline, options=options, seed=self.seed)

    def cam_segments(self, base_T_platform: np.ndarray, segments_base: np.ndarray) -> np.ndarray:
        """(n, 2, 3) the legs' axis end points in the camera frame, m."""
        cT = self.renderer.setup.cam_T_base(base_T_platform)
        return np.asarray(segments_base @ cT[:3, :3].T + cT[:3, 3])

    def radiance(self, base_T_platform: np.ndarray, segments_base: np.ndarray) -> np.ndarray:
        """(H, W) float64 noise-free radiance μ (DN) after the lens."""
        return self.renderer.render_radiance(base_T_platform, segments_base).astype(np.float64)

    def _dofs(self, seg_cam: np.ndarray, leg: int, axial: bool) -> np.ndarray:
        """(k, 2, 3) the unit moves of leg ``leg``'s end points (camera frame) for its 4 line DOF, then
        with ``axial`` its ends along the axis (end 0, end 1)."""
        P0, P1 = seg_cam[leg]
        dirs, _, _ = leg_dof_basis(P0, P1)
        if axial:
            u = (P1 - P0) / np.linalg.norm(P1 - P0)
            ax = np.zeros((2, 2, 3))
            ax[0, 0], ax[1, 1] = u, u
            dirs = np.concatenate([dirs, ax])
        return dirs

    def moved_segments(
        self, base_T_platform: np.ndarray, segments_base: np.ndarray, leg: int, theta: np.ndarray
    ) -> np.ndarray:
        """(n, 2, 3) base-frame segments with leg ``leg``'s end points moved by ``theta`` (4,) m along
        its line DOF (the basis of the TRUE segments ``segments_base``, see :func:`leg_dof_basis`)."""
        seg_cam = self.cam_segments(base_T_platform, segments_base)
        R = self.renderer.setup.cam_T_base(base_T_platform)[:3, :3]
        dirs = self._dofs(seg_cam, leg, False)
        s = np.array(segments_base, dtype=float)
        s[leg] += np.tensordot(np.asarray(theta, float), dirs, axes=1) @ R  # camera-frame move → base
        return s

    def leg_derivatives(
        self,
        base_T_platform: np.ndarray,
        segments_base: np.ndarray,
        leg: int,
        step_px: float | None = None,
        axial: bool = False,
        box: tuple[int, int, int, int] | None = None,
    ) -> tuple[np.ndarray, tuple[int, int, int, int]]:
        """Central differences ∂μ/∂θ of the radiance for leg ``leg``'s 4 line DOF (m⁻¹·DN; the 2 along
        the axis too with ``axial``), in the basis of these segments → (derivatives (k, h, w) over the
        box where any is non-zero — or over ``box`` if given —, the box (r0, r1, c0, c1) half-open; an
        empty box when the leg is out of view)."""
        step = self.step_px if step_px is None else float(step_px)
        key = (
            np.asarray(base_T_platform, float).tobytes(),
            np.asarray(segments_base, float).tobytes(),
            leg,
            step,
            axial,
            box,
        )
        if key in self._deriv_cache:
            return self._deriv_cache[key]
        seg_cam = self.cam_segments(base_T_platform, segments_base)
        dirs = self._dofs(seg_cam, leg, axial)
        fx = float(self.renderer.model.fx)
        R = self.renderer.setup.cam_T_base(base_T_platform)[:3, :3]
        derivs = []
        for dof in dirs:
            end = int(np.argmax(np.linalg.norm(dof, axis=1)))
            h_m = step * float(seg_cam[leg, end, 2]) / fx  # metres that move the end's image by ``step`` px
            pair = []
            for sgn in (1.0, -1.0):
                s = np.array(segments_base, dtype=float)
                s[leg] += sgn * h_m * (dof @ R)  # the camera-frame move in the base frame
                pair.append(self.radiance(base_T_platform, s))
            derivs.append((pair[0] - pair[1]) / (2.0 * h_m))
        D = np.stack(derivs)
        if box is None:
            nz = np.any(D != 0.0, axis=0)
            if not nz.any():
                return D[:, :0, :0], (0, 0, 0, 0)
            rows, cols = np.nonzero(nz.any(axis=1))[0], np.nonzero(nz.any(axis=0))[0]
            box = (int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1)
        r0, r1, c0, c1 = box
        out = (D[:, r0:r1, c0:c1].copy(), box)
        if len(self._deriv_cache) >= 4:  # the last few legs (a leg's bounds with several masks)
            self._deriv_cache.pop(next(iter(self._deriv_cache)))
        self._deriv_cache[key] = out
        return out

    def nuisance_derivatives(
        self,
        base_T_platform: np.ndarray,
        segments_base: np.ndarray,
        names: tuple[str, ...],
        box: tuple[int, ...],
    ) -> np.ndarray:
        """(k, h, w) central differences of the radiance over ``box`` with respect to global scene
        scalars (the same seed: the same texture): ``RenderOptions`` fields ``names`` (per DN for
        levels, per unit for ``ambient``; changed by ±1 % of their value), and ``"light"``: the light's
        direction, 2 DOF (rad; turned by ±0.01 rad about two axes across it). With the leg albedo and
        the ambient fraction, the light's direction makes the leg's Lambert + ambient shading
        (A + B cos φ + C sin φ per leg in limb_profile's terms) unknown: the bound of an estimator that
        does not use the shading's level to tell the leg's tilt."""
        r0, r1, c0, c1 = box
        out = []
        for name in names:
            for key, dv, make in self._nuisance_variants(name):
                pair = []
                for sgn in (1.0, -1.0):
                    if (key, sgn) not in self._nuisance_renderers:
                        self._nuisance_renderers[(key, sgn)] = make(sgn)
                    img = self._nuisance_renderers[(key, sgn)].render_radiance(base_T_platform, segments_base)
                    pair.append(img[r0:r1, c0:c1].astype(np.float64))
                out.append((pair[0] - pair[1]) / (2.0 * dv))
        return np.stack(out) if out else np.zeros((0, r1 - r0, c1 - c0))

    def _nuisance_variants(self, name: str) -> list[tuple[str, float, Callable[[float], Renderer]]]:
        """(key, step, renderer for ± step) of each DOF of nuisance ``name`` (see nuisance_derivatives)."""
        quiet = replace(self.options, sensor_noise_dn=0.0)
        if name != "light":
            v = float(getattr(self.options, name))
            dv = 0.01 * max(abs(v), 1.0)
            return [(name, dv, lambda sgn: self._renderer(replace(quiet, **{name: v + sgn * dv})))]
        # The light's unit direction (3,), camera frame (RenderOptions.light_dir, normalised as the
        # renderer does), turned by ±dv about two axes perpendicular to it.
        L = np.asarray(self.options.light_dir, dtype=float)
        L = L / np.linalg.norm(L)
        a1 = np.cross(L, [0.0, 1.0, 0.0])
        a1 /= np.linalg.norm(a1)
        a2 = np.cross(L, a1)
        dv = 0.01

        def turned(axis: np.ndarray) -> Callable[[float], Renderer]:
            def make(sgn: float) -> Renderer:
                turned_dir = math.cos(dv) * L + sgn * math.sin(dv) * axis  # L turned by ±dv about L × axis
                x, y, z = (float(c) for c in turned_dir)
                return self._renderer(replace(quiet, light_dir=(x, y, z)))

            return make

        return [("light_1", dv, turned(a1)), ("light_2", dv, turned(a2))]

    def leg_bound(
        self,
        base_T_platform: np.ndarray,
        segments_base: np.ndarray,
        leg: int,
        *,
        read_noise_dn: float | None = None,
        mask: str | np.ndarray = "stretch",
        information: str = "quantized",
        nuisance: tuple[str, ...] = (),
        occluders_cam: list[np.ndarray] | None = None,
        step_px: float | None = None,
    ) -> LegBound:
        """The CRLB of leg ``leg``'s direction in the frame at ``base_T_platform`` (legs
        ``segments_base`` (n, 2, 3), base frame, TRUE geometry).

        Args:
            read_noise_dn: σ of the read noise, DN (default: the options').
            mask: ``"all"``, ``"stretch"`` (:func:`refinement_mask`, with ``occluders_cam`` — default:
                the renderer's plate at its pose), ``"limbs"`` (the leg's pixels up to 6 px outside
                its limbs, away from its ends by half its width, nothing else excluded) or an (H, W)
                bool array.
            information: per-pixel information model (:func:`pixel_information`).
            nuisance: unknown ``RenderOptions`` fields (global scalars) and/or ``"axial"`` (the two
                ends' positions along the axis).
            step_px: finite-difference half step (default: the instance's).
        """
        sigma = self.options.sensor_noise_dn if read_noise_dn is None else float(read_noise_dn)
        seg_cam = self.cam_segments(base_T_platform, segments_base)
        axial = "axial" in nuisance
        fields = tuple(n for n in nuisance if n != "axial")
        D, box = self.leg_derivatives(base_T_platform, segments_base, leg, step_px, axial)
        r0, r1, c0, c1 = box
        if fields and D.shape[1]:
            D = np.concatenate([D, self.nuisance_derivatives(base_T_platform, segments_base, fields, box)])
        if isinstance(mask, str):
            name = mask
            if mask == "all":
                use = np.ones(D.shape[1:], bool)
            elif mask in ("stretch", "limbs"):
                if occluders_cam is None:
                    occluders_cam = [self.plate_cam(base_T_platform)]
                cam = self.renderer.model
                if mask == "stretch":
                    geo = refinement_mask(cam, seg_cam, leg, self.radius_m, occluders_cam)
                else:  # the leg's whole limb region: nothing excluded, no end margin, wider band
                    geo = refinement_mask(
                        cam,
                        seg_cam,
                        leg,
                        self.radius_m,
                        None,
                        exclude_others=False,
                        outside_px=6.0,
                        end_margin_px=0.0,
                    )
                use = geo.mask[r0:r1, c0:c1]
            else:
                raise ValueError(f"leg_bound: unknown mask {mask!r}")
        else:
            name = "custom"
            use = np.asarray(mask, bool)[r0:r1, c0:c1]
        # Only pixels where a line DOF changes the image carry information about it.
        use = use & np.any(D[:4] != 0.0, axis=0)
        mu = self.radiance(base_T_platform, segments_base)[r0:r1, c0:c1][use]
        g = D[:, use]  # (k, N)
        w = pixel_information(mu, sigma, information)
        F = (g * w) @ g.T
        P0, P1 = seg_cam[leg]
        _, basis, A = leg_dof_basis(P0, P1)
        cov_theta = _inverse_block(F, 4)
        C = A @ cov_theta @ A.T if np.all(np.isfinite(cov_theta)) else np.diag([np.inf, np.inf])
        z = seg_cam[leg, [0, 0, 1, 1], 2]
        s_px = np.sqrt(np.maximum(np.diag(cov_theta), 0.0)) * float(self.renderer.model.fx) / z
        return LegBound(
            leg=leg,
            sigma_rad=float(math.sqrt(max(float(np.trace(C)), 0.0))),  # ∞ when not observable
            cov_tangent=C,
            cov_u=basis.T @ C @ basis,
            basis=basis,
            sigma_lines_px=s_px,
            fisher=F,
            n_pixels=int(use.sum()),
            mask=name,
            nuisance=tuple(nuisance),
        )

    def plate_cam(self, base_T_platform: np.ndarray) -> np.ndarray:
        """(k, 3) the renderer's plate outline at ``base_T_platform``, camera frame, m."""
        cT = self.renderer.setup.cam_T_pattern(base_T_platform)
        P = np.column_stack([self.renderer.plate_outline, np.zeros(len(self.renderer.plate_outline))])
        return np.asarray(P @ cT[:3, :3].T + cT[:3, 3])


def _inverse_block(F: np.ndarray, k: int) -> np.ndarray:
    """(k, k) the first block of F⁻¹ — the bound on the first k parameters with the rest nuisance:
    the inverse of the Schur complement F_θθ − F_θη F_ηη⁺ F_ηθ (a nuisance the pixels do not see, e.g.
    an end's position along the axis on pixels away from the ends, has no information and no coupling:
    the pseudo-inverse drops it). ∞ on the diagonal when the θ block is singular."""
    F = 0.5 * (F + F.T)
    S = F[:k, :k]
    if F.shape[0] > k:
        N = F[k:, k:]
        d = np.sqrt(np.maximum(np.diag(N), 0.0))
        keep = d > 0
        if keep.any():
            Dn = np.diag(1.0 / d[keep])
            Nn = Dn @ N[np.ix_(keep, keep)] @ Dn  # unit diagonal: the pseudo-inverse's cut is relative
            B = F[:k, k:][:, keep] @ Dn
            S = S - B @ np.linalg.pinv(Nn, rcond=1e-10, hermitian=True) @ B.T
    try:
        inv = np.linalg.inv(0.5 * (S + S.T))
    except np.linalg.LinAlgError:
        return np.diag(np.full(k, np.inf))
    if not np.all(np.isfinite(inv)) or np.any(np.diag(inv) <= 0):
        return np.diag(np.full(k, np.inf))
    return np.asarray(0.5 * (inv + inv.T))


def prob_within(cov_tangent: np.ndarray, tol_rad: float) -> float:
    """P(|e| ≤ ``tol_rad``) for a 2-D Gaussian angle error e ~ N(0, ``cov_tangent``) (2, 2), rad²:
    ∫ φ(z) (2Φ(√((r² − λ₁z²)/λ₂)) − 1) dz over |z| ≤ r/√λ₁ (λ the covariance's eigenvalues)."""
    lam = np.sort(np.linalg.eigvalsh(np.asarray(cov_tangent, float)))[::-1]
    l1, l2 = max(float(lam[0]), 1e-300), max(float(lam[1]), 1e-300)
    a = tol_rad / math.sqrt(l1)

    def f(z: float) -> float:
        inner = math.sqrt(max(tol_rad * tol_rad - l1 * z * z, 0.0) / l2)
        return math.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi) * math.erf(inner / math.sqrt(2.0))

    return float(min(2.0 * scipy.integrate.quad(f, 0.0, a, limit=200)[0], 1.0))


def expected_max(covs: list[np.ndarray]) -> float:
    """E[max over legs of |e_i|] (rad) for independent 2-D Gaussian angle errors of covariances
    ``covs`` ((2, 2) each): ∫₀^∞ (1 − Π P_i(r)) dr."""
    if not covs:
        return math.nan
    scale = max(math.sqrt(float(np.trace(c))) for c in covs)
    return float(
        scipy.integrate.quad(
            lambda r: 1.0 - math.prod(prob_within(c, r) for c in covs), 0.0, 8.0 * scale, limit=200
        )[0]
    )


def expose_independent(radiance_dn: np.ndarray, read_noise_dn: float, rng: np.random.Generator) -> np.ndarray:
    """(H, W) uint8 clip(round(μ + σn), 0, 255) with a fresh standard normal n (float64) per pixel: the
    sensor model of :meth:`Renderer.expose` with noise independent from frame to frame, for any
    radiance ``radiance_dn`` (H, W) DN and σ = ``read_noise_dn`` without a renderer of that σ.

    Why not the renderer's default frames for a Monte Carlo over seeds: their read noise is one of 4
    stored fields shifted by < 64 px (cheap, and right within a frame), so two frames' noise are
    shifted copies of each other with probability ≈ 1/4; an estimate that averages along a leg 200+ px
    long (its depth DOF) is then correlated from frame to frame (measured, the oracle fit of a Par4 leg
    over 30 seeds of ``Renderer.render``: a spurious 0.44 mrad mean error, 4 of its standard errors).
    ``RenderOptions(independent_noise=True)`` makes the renderer's own frames independent (the same
    model, float32 normals from the frame's generator); this function is kept for a radiance already
    rendered and because the recorded Monte Carlo results (module docstring, its test) are of its
    draws."""
    n = rng.standard_normal(radiance_dn.shape)
    return np.asarray(np.clip(np.rint(radiance_dn + read_noise_dn * n), 0.0, 255.0).astype(np.uint8))


def refined_direction_errors(
    fisher: LegFisher,
    base_T_platform: np.ndarray,
    segments_base: np.ndarray,
    legs: list[int],
    seeds: list[int],
    read_noise_dn: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Monte Carlo of the actual estimator: the frame's radiance (``fisher``'s options) exposed with
    independent read noise per seed (:func:`expose_independent`, ``np.random.default_rng(seed)``; σ
    default: the options'), the leg-edge tracker started from the true model, then
    :func:`jointfree.vision.limb_profile.refine_legs` on the legs ``legs`` only, then paper 003 eq 8 →
    (errors (len(seeds), len(legs), 2): the estimated minus the true direction in each leg's tangent
    basis [h̲, e] (rad; NaN where the leg was not refined), refined (len(seeds), len(legs)) bool)."""
    from jointfree.vision.edge_tracker import LegEdgeTracker
    from jointfree.vision.limb_profile import refine_legs
    from jointfree.vision.lines import direction_from_edges

    sigma = fisher.options.sensor_noise_dn if read_noise_dn is None else float(read_noise_dn)
    cam = fisher.renderer.model
    R = fisher.radius_m
    mu = fisher.radiance(base_T_platform, segments_base)
    seg_cam = fisher.cam_segments(base_T_platform, segments_base)
    plate = [fisher.plate_cam(base_T_platform)]
    errors = np.full((len(seeds), len(legs), 2), np.nan)
    refined = np.zeros((len(seeds), len(legs)), bool)
    for i, seed in enumerate(seeds):
        img = expose_independent(mu, sigma, np.random.default_rng(seed))
        meas = LegEdgeTracker(cam, R).track(img, 0.0, seg_cam, occluders_cam=plate)
        assert meas.edges is not None and meas.edge_valid is not None
        valid = np.zeros_like(meas.edge_valid)
        valid[legs] = meas.edge_valid[legs]
        ref = refine_legs(img, cam, meas.edges, valid, seg_cam, R, occluders_cam=plate)
        for j, leg in enumerate(legs):
            if not ref.refined[leg]:
                continue
            P0, P1 = seg_cam[leg]
            u = (P1 - P0) / np.linalg.norm(P1 - P0)
            est = direction_from_edges(ref.edges[leg][None])[0]
            est = est if est @ u > 0 else -est
            _, basis, _ = leg_dof_basis(P0, P1)
            errors[i, j] = basis @ (est - u)
            refined[i, j] = True
    return errors, refined


def oracle_fit(
    fisher: LegFisher,
    base_T_platform: np.ndarray,
    segments_base: np.ndarray,
    leg: int,
    image: np.ndarray,
    mask: np.ndarray,
    *,
    start_px: float = 0.05,
    iterations: int = 4,
) -> np.ndarray:
    """The maximum-likelihood estimate of leg ``leg``'s 4 line DOF by an estimator that knows the rest
    of the scene (the renderer itself as the model): Gauss–Newton on the pixels ``mask`` (H, W) bool of
    ``image`` (H, W) (uint8, the rendered frame), least squares (the additive-noise likelihood),
    started ``start_px`` off the truth on every DOF (image displacement) → the direction error (2,) in
    the true leg's tangent basis [h̲, e], rad. Efficient in the small-noise limit: it is how
    hil_tests/test_render_fisher.py checks that the bound is attained, not only respected."""
    seg_cam = fisher.cam_segments(base_T_platform, segments_base)
    P0, P1 = seg_cam[leg]
    _, _, A = leg_dof_basis(P0, P1)
    z = seg_cam[leg, [0, 0, 1, 1], 2]
    theta = start_px * z / float(fisher.renderer.model.fx)
    y = np.asarray(image, dtype=np.float64)
    for _ in range(iterations):
        s = fisher.moved_segments(base_T_platform, segments_base, leg, theta)
        D, box = fisher.leg_derivatives(base_T_platform, s, leg)
        r0, r1, c0, c1 = box
        use = mask[r0:r1, c0:c1] & np.any(D != 0.0, axis=0)
        res = (y - fisher.radiance(base_T_platform, s))[r0:r1, c0:c1][use]
        g = D[:, use]
        # The derivatives are in the moved segments' basis; to first order it is the true one's (the
        # moves are ≤ 0.1 px: the basis turns by ≪ 1 µrad).
        theta = theta + np.linalg.solve(g @ g.T, g @ res)
    return np.asarray(A @ theta)
