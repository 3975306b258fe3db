"""The rendering camera: grey images of the robot's cylindrical legs and its patterned plate.

Frames: the camera frame (OpenCV axes), metres; pixel centres at integers. Every object is drawn at
native resolution with analytic anti-aliasing (no supersampling), with a z-buffer so that a leg in
front hides the one behind (paper 001 §8).

* Undistorted drawing. On an ideal pinhole, every quantity the renderer needs at a pixel is an affine
  function of the pixel (u, v), or a ratio of two: the signed distance to a limb line or an outline edge
  (the image of a plane through the camera centre), the inverse depth of a plane, the plate coordinates
  (a homography). So objects are drawn with a few whole-array operations on their own pixels only, and
  the z-buffer holds inverse depths (affine: no division per pixel).
* Lens distortion: the scene is drawn on an undistorted canvas (same K, grown to the undistorted
  footprint of the image) and bent by one ``cv2.remap`` through a map computed once per camera from
  ``cv2.undistortPoints`` (iterated), over the box that was drawn only — a straight leg is curved in the
  image as it is in a real one.
* Legs: finite cylinders of radius R. Their silhouette is bounded by the two limb edges of paper 003
  eqs 6–7 (interpretation-plane normals n¹, n²); the pixels are exact row spans of the silhouette, laid
  out as a sheared grid (one column per image row, no mask); each pixel's coverage of each limb is the
  exact area of the pixel square on the inner side of the limb line (box filter), evaluated only in the
  first and last pixels of every span where it can differ from 1, so a rendered edge sits where the
  analytic projection puts it, to a small fraction of a pixel (the limb-edge test: ≤ 0.3 px; measured
  ≤ 0.02 px on the hexapod). The ends are the lines through the images of the end points across the
  axis, with a 1 px ramp. Depth: the plane through the axis facing the camera. Shading is Lambert +
  ambient with the surface normal taken from the pixel's lateral position between the two limbs (exact
  under orthographic viewing, within 0.002 of N·L at the default views).
* Plate and pattern: a convex plate in the pattern plane, its outline anti-aliased from the signed
  distance to its nearest edge (evaluated in a band along the outline; cv2.fillConvexPoly inside); the
  print (chessboard or AprilTag 36h11 cells from ``cv2.aruco.generateImageMarker``) is a texture (about
  2 texels per pixel, cached per scale) box-filtered over the pixel's footprint on the plate, warped by
  one ``cv2.warpPerspective``.
* Background: plain or a smooth random texture (static: made once); optional occluders (a card in
  front of a leg).
* Lens: a Gaussian point-spread function (``optics_blur_px``, default 0.7 px; the taps of
  ``cv2.getGaussianKernel``), the renderer's own separable blur (:func:`_blur_row`: float32, the same
  value at a pixel whatever box or interval it is computed in — ``cv2.GaussianBlur``'s last bit
  depends on the box's position and width). The scene is drawn on the unblurred background into a
  persistent buffer (reset only where the last frame drew) and blurred only where it can differ from
  the background (in :meth:`Renderer.render`: the drawn pixels grown by the lens's reach, fused with
  their exposure; :meth:`Renderer.render_radiance`: the drawn box); the rest of the frame is the
  background blurred once by the same blur — together exactly the full-frame blur of the scene (and
  ``cv2.GaussianBlur``'s to float32 rounding: ≤ 1e-4 DN).
* Sensor: exposure gain, Gaussian read noise, rounding to uint8 with saturation, in one
  ``cv2.addWeighted``. The read noise, by default, comes from a seeded bank of 4 stored noise fields
  shifted at random by < 64 px (a full-frame normal draw per frame would cost more than the whole
  render), and :meth:`Renderer.render` exposes only where the blurred frame can differ from the
  background — the drawn pixels grown by the lens's reach, per object and image row
  (:func:`_expose_drawn`, ``cv2.addWeighted``'s arithmetic); elsewhere the frame is one of a bank of 16
  pre-exposed background frames (each from one of the 4 fields at a fixed shift), drawn at random.
  Within a frame that is the right noise (i.i.d. pixels, σ; √(σ² + 1/12) with the rounding). Between
  frames it is not independent (hil_tests/test_render_noise_independence.py measures it, at σ = 1 DN
  on the hexapod's home pose): pixel by pixel the noise of two frames is uncorrelated near what was
  drawn (the mean of N frames has σ/√N there), but two frames' noise fields are, with probability
  ≈ 1/4, shifted copies of one another (among any 5 frames, two are) — a statistic pooled along a leg
  (a direction estimate) is then correlated from frame to frame although no pixel is (an ideal fit of a
  Par4 leg over 30 frames of one pose: a spurious 0.44 mrad mean error, 4 of its standard errors); and
  the background repeats: two frames share it with probability 1/16 and its temporal mean over N frames
  keeps √(1/16 + 15/(16N)) σ in expectation (measured 0.33 σ at N = 16, 0.27 σ at N = 64), never less
  than σ/4 whatever N. ``RenderOptions.independent_noise`` draws every frame's noise afresh instead —
  i.i.d. normals from the frame's generator over the whole frame, background included, the same σ,
  rounding and saturation (two frames: |r| < 0.01, no shifted copies; the mean of N frames σ/√N
  everywhere) — for multi-frame studies (averaging, Monte Carlo over frames of one pose), at ≈ 11 ms a
  1024×768 frame (the normal draw: more than the rest of the render).
* Frame to frame: the same scene as the last frame (a robot at rest, bit for bit) is not drawn again;
  only its sensor noise is new. The drawing buffer and the z-buffer are reset only where the last frame
  wrote (a leg's grid rows, the plate's and the cards' boxes).
* Compiled kernels (numba, ``cache=True``, compiled or loaded once per process when the first renderer
  is built): a frame's drawing on an undistorted camera in one call (:func:`_draw_frame_compiled`: the
  buffers' reset, :func:`_reset_rows`, then the legs and the plate in depth order), each leg
  :func:`_draw_leg_compiled` (its set-up, then its row spans, :func:`_span_rows`, and its pixels,
  :func:`_leg_pixels`: limb coverage, end ramps, shading, z-buffered composite), the plate's outline
  coverage and composite (:func:`_plate_draw`; the composite alone, :func:`_plate_pixels`, after the
  dense coverage of an outline with a sharp corner), the lens blur and exposure
  (:func:`_expose_drawn`) and the blur of a box (:func:`_blur_box_kernel`). Each does the
  float operations of the numpy code it replaced in the same order — but for the legs' float64 set-up,
  where numpy's small products (BLAS) and Python's ``math.hypot`` may round the last bit differently:
  ``hil_tests/test_render_kernels.py`` checks the radiance to 1e-6 relative and the uint8 frames to
  1 DN on ≤ 1e-5 of the pixels against that numpy code kept as the reference path
  (``Renderer._reference_kernels``) — measured: the same frames bit for bit — and against statistics
  of frames drawn before the kernels.

Cost (CPU, 1024×768, default options, ``jointfree.sim_backends.render_bench``; a 2-core VM shared with
other work): see that module. Before the kernels, numpy's per-call cost (≈ 100 calls per leg) dominated:
7.8–9 ms a hexapod frame; with the pixel kernels ≈ 2.5–3 ms; with the whole legs, the plate outline and
the exposure compiled ≈ 1.5–1.9 ms (the par4 ≈ 1.1–1.3 ms): the legs ≈ 0.45 ms (their pixels
≈ 5 ns each), the plate ≈ 0.45 ms (print warp and set-up in Python ≈ 0.3), the lens blur of the drawn
box ≈ 0.25 ms, the exposure ≈ 0.2 ms, the buffers' reset ≈ 0.15 ms. The blur fused into the exposure,
over the exposed pixels only (≈ 105k of the hexapod's ≈ 250k-pixel drawn box): ≈ 0.3 ms for both
(≈ 3 ns a pixel, mostly per-interval loop overhead on row intervals of a few tens of pixels); its
passes over whole 8-lane vectors (:func:`_blur5_expose_padded`, the same values): the kernel alone on
warm data 0.56 → 0.33 ms, in the render ≈ −0.07 ms a hexapod frame (there its noise-bank and buffer
reads miss the cache). With the next row's noise and buffer lines prefetched (:func:`_prefetch`: image
rows are 4 kB apart, which the hardware prefetchers do not follow) the exposure in the render
0.41 → 0.32 ms a hexapod frame; the same prefetch in the legs, the plate and the reset paid nothing
(±1–3 %, dropped). The legs, the plate and the reset in one compiled call instead of eight calls and
the Python bookkeeping between them: ≈ −0.1 ms a frame (the drawing itself costs the same).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, replace
from typing import Any, NamedTuple

import cv2
import numpy as np

from jointfree.control.kinematics.base import inverse_pose
from jointfree.vision.camera_model import CameraModel
from jointfree.vision.camera_setup import CameraSetup

_NOISE_BANK = 4
_NOISE_PAD = 64
_PLATE_BAND_PX = 2  # half-width of the plate outline's band (see Renderer._plate_coverage)
_COS_30 = math.cos(math.radians(30.0))
# A leg's limb coverage is evaluated in bands along its row spans when both limb lines have |∂d/∂u| at
# least this (else over the whole span; see Renderer._draw_leg_undistorted).
_BAND_MIN_SLOPE = 0.35
_EXPOSED_BANK = 16  # pre-exposed background frames (see Renderer.render)
# Prefiltered print textures kept (see Renderer._print_texture): a walk over 25 sampled poses uses 16
# (scale, footprint) keys; 8 missed half the frames there (≈ 0.1 ms a miss). At most ≈ 0.3 MB each.
_TEX_CACHE = 32
_FRAME_POOL = 4  # output frames Renderer.render recycles once nothing else holds them (see _new_frame)
# No leg grid drawn: (row starts, rows per grid, width per grid), see Renderer._restore.
_NO_GRIDS = (np.zeros(0, np.intp), np.zeros(0, np.int64), np.zeros(0, np.int64))


@dataclass(frozen=True)
class RenderOptions:
    """Appearance of the scene and of the sensor (grey levels in DN of the 8-bit output).

    Attributes:
        background: ``plain`` or ``textured``.
        background_dn: mean background level.
        leg_albedo_dn: level of a leg surface facing the light.
        plate_albedo_dn: level of the bare plate; white and black of the print are ``print_white_dn``
            and ``print_black_dn``.
        ambient: fraction of light that does not depend on the surface orientation.
        sensor_noise_dn: σ of the Gaussian read noise (0: none).
        independent_noise: draw every frame's read noise afresh — i.i.d. standard normals (float32)
            from the frame's generator over the whole frame, background included (no stored noise
            fields, no pre-exposed background frames), the same σ, rounding and saturation — so that
            frames are independent given the scene and the mean of N frames has σ/√N of read noise
            everywhere and for any statistic. Use it for multi-frame studies: averaging frames, a Monte
            Carlo over frames of one pose (bias, variance, efficiency against a bound). Slower: a
            full-frame normal draw and exposure per frame (≈ 11 ms at 1024×768, against ≈ 0.5–2 ms for
            the whole default render). The default (False) takes each frame's noise from a bank of 4
            stored fields shifted at random by < 64 px and the background far from what was drawn from
            16 pre-exposed frames: right within a frame (i.i.d. pixels, σ) and pixel by pixel near what
            was drawn, but two frames' noise are shifted copies with probability ≈ 1/4 (statistics
            pooled over many pixels, e.g. along a leg, are correlated between frames) and the
            background's temporal mean never falls below σ/4 — see the module docstring (Sensor).
        optics_blur_px: σ of the lens's point-spread function, a Gaussian, px (0: an ideal lens; the
            pixel's own box filter remains). Real lenses blur by 0.5–1 px; without any, cv2.cornerSubPix
            shows a sub-pixel-phase bias of up to 0.08 px on a perfectly box-filtered chessboard.
        occluder_dn: level of an occluding card.
        light_dir: the direction from the scene towards the light, camera frame (x right, y down, z
            forward; any length but 0: normalised by the renderer) — a surface of outward normal n is lit
            in proportion to clip(n·L, 0, 1), plus the ambient part. Default: a light near the camera
            (−z: towards it), a little to its left, with much ambient light (a lab's diffuse lighting):
            the legs show a gentle gradient. A hard side light makes the brightness
            rise steeply just inside the dark limb, which pulls a gradient-peak edge tracker inward by up
            to 0.4 px on thin legs (measured with the project's LegEdgeTracker); the default keeps it
            under 0.25 px.
    """

    background: str = "textured"
    background_dn: float = 55.0
    leg_albedo_dn: float = 215.0
    plate_albedo_dn: float = 120.0
    print_white_dn: float = 235.0
    print_black_dn: float = 20.0
    ambient: float = 0.65
    sensor_noise_dn: float = 1.0
    optics_blur_px: float = 0.7
    occluder_dn: float = 90.0
    light_dir: tuple[float, float, float] = (-0.15, 0.05, -1.0)
    independent_noise: bool = False

    def __post_init__(self) -> None:
        if self.background not in ("plain", "textured"):
            raise ValueError(f"RenderOptions: background must be plain or textured, got {self.background!r}")
        if not 0.0 <= self.ambient <= 1.0:
            raise ValueError(f"RenderOptions: ambient must be in [0, 1], got {self.ambient}")
        if self.sensor_noise_dn < 0:
            raise ValueError(f"RenderOptions: sensor_noise_dn must be >= 0, got {self.sensor_noise_dn}")
        if not 0.0 <= self.optics_blur_px <= 10.0:
            raise ValueError(f"RenderOptions: optics_blur_px must be in [0, 10], got {self.optics_blur_px}")
        light = np.asarray(self.light_dir, dtype=np.float64)
        if light.shape != (3,) or not np.all(np.isfinite(light)) or not np.any(light != 0.0):
            raise ValueError(
                f"RenderOptions: light_dir must be 3 finite numbers, not all 0, got {self.light_dir!r}"
            )


def _box_coverage(
    d: np.ndarray, ca: np.ndarray | np.floating | float, cb: np.ndarray | np.floating | float
) -> np.ndarray:
    """Exact box filter of a straight edge: the area of a unit pixel square on the inner side of a line
    at signed distance ``d`` px from its centre, i.e. the CDF at ``d`` of the square's projection on
    the line normal (|components| ``ca``, ``cb``) — the convolution of two boxes of widths a = max,
    b = min, a trapezoid: CDF = ΣQ/(2ab) with Q(x) = max(x, 0)², dense (no band selection).
    b is floored at 0.005 (an axis-aligned edge: the same linear ramp within 1e-3) so that 1/(ab) stays
    finite; d is clipped to ±(a + b)/2 first so that float32 cancellation stays below 1e-4."""
    a = np.maximum(ca, cb)
    b = np.maximum(np.minimum(ca, cb), 0.005)
    full = np.float32(0.5) * (a + b)
    lin = np.float32(0.5) * (a - b)
    dc = _clamp(d, -full, full)
    acc = np.square(dc + full)
    acc -= np.square(np.maximum(dc + lin, 0.0))
    acc -= np.square(np.maximum(dc - lin, 0.0))
    return np.asarray(acc * (np.float32(0.5) / (a * b)), dtype=np.float32)


def _clamp(x: np.ndarray, lo: Any, hi: Any, out: np.ndarray | None = None) -> np.ndarray:
    """min(max(x, lo), hi) elementwise (np.clip's Python-level dispatch costs several µs a call, more
    than the work on a leg's band)."""
    y = np.maximum(x, lo, out=out)
    return np.minimum(y, hi, out=y)


def _psf_ksize(sigma: float) -> int:
    """Odd kernel size of the lens PSF: out to 3σ (the outer pixel reaching r + ½), a truncated mass
    below 0.3 % — OpenCV's own choice for float images (8σ + 1) costs 40 % more for nothing visible."""
    return 2 * max(math.ceil(3.0 * sigma - 0.5), 1) + 1


def _box_kernel(width: float) -> np.ndarray:
    """(n, 1) float32 kernel of a box ``width`` samples wide (≥ 1), centred: n odd, the two end taps
    carry the fractional part — sepFilter2D with it is an exact box filter of a non-integer width."""
    if width <= 1.0:
        return np.ones((1, 1), np.float32)
    n = 2 * math.ceil((width - 1.0) / 2.0) + 1
    k = np.ones(n, np.float64)
    k[0] = k[-1] = (width - (n - 2)) / 2.0
    return (k / k.sum()).astype(np.float32).reshape(-1, 1)


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b for two (3,) vectors in plain floats (np.cross costs ~20 µs a call on 3-vectors)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _norm3(a: np.ndarray) -> float:
    return math.sqrt(float(a[0]) ** 2 + float(a[1]) ** 2 + float(a[2]) ** 2)


def _sub(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """a[idx] for a per-pixel array, a itself for a scalar (the undistorted camera's constant gradients)."""
    return a[idx] if np.ndim(a) else a


def _limb_pair(ux: float, uy: float, uz: float, hx: float, hy: float, hz: float, sin_t: float) -> np.ndarray:
    """The two limb normals of paper 003 eqs 6–7 (as :func:`jointfree.vision.lines.limb_normals`) from the
    unit axis direction u, the unit moment direction h̲ and sinθ = R/‖h‖, in plain floats → (2, 3)."""
    cos_t = math.sqrt(1.0 - sin_t * sin_t)
    wx, wy, wz = uy * hz - uz * hy, uz * hx - ux * hz, ux * hy - uy * hx  # u × h̲
    return np.array(
        [
            [-cos_t * hx - sin_t * wx, -cos_t * hy - sin_t * wy, -cos_t * hz - sin_t * wz],
            [cos_t * hx - sin_t * wx, cos_t * hy - sin_t * wy, cos_t * hz - sin_t * wz],
        ]
    )


def _leg_pixels_reference(
    color: np.ndarray,
    inv_depth: np.ndarray,
    row_start: np.ndarray,
    count: np.ndarray,
    K: int,
    q_slope: np.ndarray,
    q_base: np.ndarray,
    kb_l: int,
    band_base: np.ndarray,
    band_lines: np.ndarray,
    limb_ab: np.ndarray,
    shading: np.ndarray,
    first_in_box: bool,
) -> None:
    """The numpy path of :func:`_leg_pixels` (the renderer's code before the kernel, kept for the
    equivalence test only; ``Renderer._reference_kernels``). Same arguments, same result bit for bit."""
    ng = len(row_start)
    kk = np.arange(K, dtype=np.float32)
    idx = row_start[:, None] + np.arange(K, dtype=np.intp)
    Q = (q_slope[:, None] * kk)[:, None, :]  # (q, 1, K)
    Q = Q + q_base[:, :, None]  # (q, n, K)
    ramps = Q[:2]
    _clamp(ramps, np.float32(0.0), np.float32(1.0), out=ramps)
    if kb_l > 0:
        kb_r = band_lines.shape[0] - kb_l
        cov = np.less(kk, count[:, None]).astype(np.float32)
        pr = (count - np.float32(1.0))[:, None] - kk[:kb_r]  # (n, kb_r)
        pr = np.where(pr >= 0, pr, np.float32(K - 1))
        at = np.concatenate([np.broadcast_to(kk[:kb_l], (ng, kb_l)), pr], axis=1)
        d = at * band_lines[:, 0]
        d += band_base
        f = _box_coverage(d, np.abs(band_lines[:, 0]), np.abs(band_lines[:, 1]))
        cov[:, :kb_l] *= f[:, :kb_l]
        cf = cov.reshape(-1)
        flat = np.arange(ng)[:, None] * K + pr.astype(np.intp)
        cf[flat] *= f[:, kb_l:]
    else:
        cov = _box_coverage(Q[5], limb_ab[0], limb_ab[1])
        cov *= _box_coverage(Q[6], limb_ab[2], limb_ab[3])
    cov *= ramps[0]
    cov *= ramps[1]
    iz, lat, den = Q[2], Q[3], Q[4]
    np.maximum(den, np.float32(1e-3), out=den)
    lat /= den
    _clamp(lat, np.float32(-1.0), np.float32(1.0), out=lat)
    ndl = np.square(lat)
    np.subtract(np.float32(1.0), ndl, out=ndl)
    np.sqrt(ndl, out=ndl)
    ndl *= shading[0]
    lat *= shading[1]
    ndl += lat
    ndl = _clamp(ndl, np.float32(0.0), np.float32(1.0))
    ndl *= shading[2]
    ndl += shading[3]
    # Renderer._composite
    old = color[idx]
    if first_in_box:
        cov *= iz > 0
        dz = None
    else:
        dz = inv_depth[idx]
        cov *= iz > dz
    ndl -= old
    ndl *= cov
    ndl += old
    color[idx] = ndl
    taken = iz * (cov >= 0.5)
    inv_depth[idx] = taken if dz is None else np.maximum(dz, taken)


def _box_coverage_1(d: Any, ca: Any, cb: Any) -> Any:
    """:func:`_box_coverage` of one float32 value (the same float32 operations in the same order), for
    the compiled kernels: ``d``, ``ca``, ``cb`` float32 scalars → float32."""
    a = max(ca, cb)
    b = max(min(ca, cb), np.float32(0.005))
    full = np.float32(0.5) * (a + b)
    lin = np.float32(0.5) * (a - b)
    dc = min(max(d, -full), full)
    acc = (dc + full) * (dc + full)
    t = max(dc + lin, np.float32(0.0))
    acc -= t * t
    t = max(dc - lin, np.float32(0.0))
    acc -= t * t
    return acc * (np.float32(0.5) / (a * b))


def _box_coverage_consts(ca: Any, cb: Any) -> tuple[Any, Any, Any]:
    """The per-line part of :func:`_box_coverage_1` (float32 |components| ``ca``, ``cb``): its
    (a + b)/2, (a − b)/2 and ½/(ab), in its float32 operations; inlined."""
    a = max(ca, cb)
    b = max(min(ca, cb), np.float32(0.005))
    return np.float32(0.5) * (a + b), np.float32(0.5) * (a - b), np.float32(0.5) / (a * b)


def _box_coverage_pre(d: Any, full: Any, lin: Any, scale: Any) -> Any:
    """:func:`_box_coverage_1` at ``d`` from its per-line constants (:func:`_box_coverage_consts`):
    the same float32 operations in the same order, so the same value; inlined."""
    dc = min(max(d, -full), full)
    acc = (dc + full) * (dc + full)
    t = max(dc + lin, np.float32(0.0))
    acc -= t * t
    t = max(dc - lin, np.float32(0.0))
    acc -= t * t
    return acc * scale


def _leg_pixels(
    color: np.ndarray,
    inv_depth: np.ndarray,
    row_start: np.ndarray,
    count: np.ndarray,
    K: int,
    q_slope: np.ndarray,
    q_base: np.ndarray,
    kb_l: int,
    band_base: np.ndarray,
    band_lines: np.ndarray,
    limb_ab: np.ndarray,
    shading: np.ndarray,
    first_in_box: bool,
) -> None:
    """One leg's pixels: coverage, shading and the z-buffered over-composite, compiled (numba; the
    numpy path did ≈ 60 whole-array calls a leg on a few thousand pixels, its per-call cost dominant).

    Every float32 operation of the numpy path (:func:`_leg_pixels_reference`) is done in the same
    order, so the pixels are the same bit for bit. Grid pixel (j, k): image pixel ``row_start[j] + k``
    (flat), k = 0 … K − 1; each is visited once.

    Args:
        color, inv_depth: (H·W,) float32, the drawing buffer (DN) and the z-buffer (1/m), updated.
        row_start: (n,) intp flat index of every grid row's first pixel. count: (n,) float32 span lengths.
        K: grid width. q_slope: (q,) float32 per-pixel step along a row of every affine quantity, and
            q_base (q, n) float32 its value at k = 0: the two end ramps, 1/z, (d² − d¹)·cosθ, d¹ + d²,
            then (q = 7, dense) the two limb distances.
        kb_l: left band width (0: dense limb coverage from q_base[5:7]); band_base (n, kb) float32 and
            band_lines (kb, 3) float32: the band lines (left kb_l, then right) at k = 0 and their
            coefficients. limb_ab: (4,) float32 |a|, |b| of limb 1 then limb 2 (dense path).
        shading: (4,) float32 −w·L, −h̲·L, albedo·(1 − ambient), albedo·ambient.
        first_in_box: the z-buffer is known empty under the grid (depth test against 0).
    """
    zero, one, half = np.float32(0.0), np.float32(1.0), np.float32(0.5)
    kb_r = band_lines.shape[0] - kb_l
    # Row buffers padded to whole 8-lane vectors (see pass 1).
    cov_row = np.zeros(K + 8, np.float32)  # finite past the spans too
    iz_row = np.empty(K + 8, np.float32)
    shade_row = np.empty(K + 8, np.float32)
    # The band lines' box-filter constants, once per line rather than per row (the same float32
    # operations as _box_coverage_1's, so the same values): (a + b)/2, (a − b)/2, ½/(ab).
    bc = np.empty((band_lines.shape[0], 3), np.float32)
    for m in range(band_lines.shape[0]):
        bc[m, 0], bc[m, 1], bc[m, 2] = _box_coverage_consts(abs(band_lines[m, 0]), abs(band_lines[m, 1]))
    s0, s1, s2, s3, s4 = q_slope[0], q_slope[1], q_slope[2], q_slope[3], q_slope[4]
    w_l, h_l, s_mul, s_add = shading[0], shading[1], shading[2], shading[3]
    for j in range(row_start.shape[0]):
        cnt = count[j]
        base = np.uint64(row_start[j])  # unsigned: no negative-index check (vectorized)
        # The limb coverage of the row first (the band factors in the numpy path's order: left, right).
        if kb_l > 0:
            # Banded: coverage 0 past the span (k ≥ count), where the composite changes nothing.
            k_end: int = min(K, int(cnt))
            for k in range(k_end):
                cov_row[k] = one
            for k in range(min(kb_l, k_end)):
                d = np.float32(k) * band_lines[k, 0] + band_base[j, k]
                cov_row[k] *= _box_coverage_pre(d, bc[k, 0], bc[k, 1], bc[k, 2])
            for m in range(min(kb_r, k_end)):
                mm = kb_l + m
                d = (cnt - one - np.float32(m)) * band_lines[mm, 0] + band_base[j, mm]
                cov_row[k_end - 1 - m] *= _box_coverage_pre(d, bc[mm, 0], bc[mm, 1], bc[mm, 2])
        else:
            k_end = K
            s5, b5, s6, b6 = q_slope[5], q_base[5, j], q_slope[6], q_base[6, j]
            for k in range(K):
                kf = np.float32(k)
                c = _box_coverage_1(s5 * kf + b5, limb_ab[0], limb_ab[1])
                cov_row[k] = c * _box_coverage_1(s6 * kf + b6, limb_ab[2], limb_ab[3])
        b0, b1, b2, b3, b4 = q_base[0, j], q_base[1, j], q_base[2, j], q_base[3, j], q_base[4, j]
        # Pass 1, arithmetic only (no stores into the buffers: the compiler vectorizes it), over whole
        # 8-lane vectors: spans of a few tens of pixels otherwise spend most of it in the scalar
        # remainder loop; the values past k_end are never read (the same per-pixel operations, so the
        # same values where they are).
        for k in range((k_end + 7) // 8 * 8):
            kf = np.float32(k)
            cov = cov_row[k] * min(max(s0 * kf + b0, zero), one)  # the two end ramps
            cov_row[k] = cov * min(max(s1 * kf + b1, zero), one)
            iz_row[k] = s2 * kf + b2
            den = max(s4 * kf + b4, np.float32(1e-3))
            lat = min(max((s3 * kf + b3) / den, -one), one)
            ndl = np.sqrt(one - lat * lat) * w_l + lat * h_l
            shade_row[k] = min(max(ndl, zero), one) * s_mul + s_add
        # Pass 2: the z-buffered over-composite along the image row.
        for k in range(k_end):
            p = base + np.uint64(k)
            cov, iz, old = cov_row[k], iz_row[k], color[p]
            if first_in_box:
                cov = cov if iz > zero else cov * zero
                color[p] = (shade_row[k] - old) * cov + old
                inv_depth[p] = iz if cov >= half else iz * zero
            else:
                dz = inv_depth[p]
                cov = cov if iz > dz else cov * zero
                color[p] = (shade_row[k] - old) * cov + old
                inv_depth[p] = max(dz, iz if cov >= half else iz * zero)


def _span_rows(C: np.ndarray, v0: int, v1: int, W: int) -> tuple[Any, ...]:
    """:meth:`Renderer._span_grid` after its row range, compiled (numba): the pixels u of rows v = v0 …
    v1 with e0·u + e1·v + c ≥ 0 for every row (e0, e1, c) of ``C`` (k, 3) float64, within [0, W − 1],
    the rows trimmed to the first and last non-empty one → (any, row_start (n,) intp, rows (n,)
    float64, u0 (n,) float64, count (n,) float32, K, clipped, and the box r0, r1, c0, c1, inclusive).
    The numpy path's float64 operations in its order (``Renderer._reference_kernels``), so the same
    values."""
    k = C.shape[0]
    n = v1 - v0 + 1
    ulo = np.empty(n)
    uhi = np.empty(n)
    i0, i1 = -1, -1
    for j in range(n):
        v = np.float64(v0 + j)
        lo_j, hi_j, has_pos, has_neg = -np.inf, np.inf, False, False
        excluded = False
        for i in range(k):
            fi = C[i, 1] * v + C[i, 2]
            e = C[i, 0]
            if e > 1e-12:
                lo_j = max(lo_j, fi / -e)
                has_pos = True
            elif e < -1e-12:
                hi_j = min(hi_j, fi / -e)
                has_neg = True
            elif fi < 0:
                excluded = True
        lo = max(lo_j, 0.0) if has_pos else 0.0
        hi = min(hi_j, W - 1.0) if has_neg else W - 1.0
        if excluded:
            hi = -1.0
        ulo[j] = np.ceil(lo)
        uhi[j] = np.floor(hi)
        if uhi[j] >= ulo[j]:
            if i0 < 0:
                i0 = j
            i1 = j + 1
    if i0 < 0:
        e_i, e_f = np.zeros(0, np.intp), np.zeros(0)
        return False, e_i, e_f, e_f, np.zeros(0, np.float32), 0, False, 0, 0, 0, 0
    m = i1 - i0  # a convex region: no empty row in between
    rows = np.empty(m)
    count = np.empty(m)
    for j in range(m):
        rows[j] = np.float64(v0 + i0 + j)
        count[j] = (uhi[i0 + j] - ulo[i0 + j]) + 1.0
    K = np.int64(count.max())
    u_lo = ulo[i0:i1]
    u_max = u_lo.max()
    clipped = u_max > W - K  # some window must start before its span (the image's right border)
    u0 = np.minimum(u_lo, np.float64(W - K)) if clipped else u_lo.copy()
    c0 = np.int64(min(u_lo.min(), np.float64(W - K)))
    c1 = np.int64(min(u_max, np.float64(W - K))) + K - 1
    row_start = np.empty(m, np.intp)
    for j in range(m):
        row_start[j] = np.intp(rows[j] * W + u0[j])
    return (
        True,
        row_start,
        rows,
        u0,
        count.astype(np.float32),
        K,
        clipped,
        np.int64(rows[0]),
        np.int64(rows[-1]),
        c0,
        c1,
    )


def _plate_pixels(
    color: np.ndarray,
    inv_depth: np.ndarray,
    W: int,
    u0: int,
    v0: int,
    cov: np.ndarray,
    albedo: np.ndarray,
    light: float,
    iz_abc: np.ndarray,
) -> None:
    """The plate's z-buffered over-composite on its box, compiled (numba): the numpy/OpenCV path of
    :meth:`Renderer._draw_plate_undistorted` (``_reference_kernels``) in one pass, the same values —
    cv2.addWeighted on float32 works in float64 with its weight as a float32 (checked bit for bit by
    the kernels' test), cv2.multiply and cv2.add in float32. A pixel the outline does not cover (0)
    is left as it is, as the composite leaves it.

    Args:
        color, inv_depth: (H·W,) float32, the drawing buffer (DN) and the z-buffer (1/m), updated.
        W: image width. u0, v0: the box's first pixel. cov: (th, tw) float32 outline coverage.
        albedo: (th, tw) float32 print, DN. light: the shading factor (a float32 value). iz_abc: (3,)
        float32 a, b, c of 1/z = a·u + (c + b·v).
    """
    th, tw = cov.shape
    a, b, c = iz_abc[0], iz_abc[1], iz_abc[2]
    zero, half = np.float32(0.0), np.float32(0.5)
    for i in range(th):
        row = c + b * np.float32(v0 + i)
        base = np.uint64((v0 + i) * W + u0)  # unsigned: see _leg_pixels
        for j in range(tw):
            cv = cov[i, j]
            if cv == zero:
                continue
            p = base + np.uint64(j)
            iz = a * np.float32(u0 + j) + row
            cv = cv if iz > inv_depth[p] else cv * zero  # in front only
            old = color[p]
            color[p] = old + np.float32(np.float64(albedo[i, j]) * light - np.float64(old)) * cv
            if cv >= half:
                inv_depth[p] = iz


def _plate_lines_1(V: np.ndarray, px: np.ndarray, kinv: np.ndarray) -> tuple[np.ndarray, bool]:
    """:meth:`Renderer._plate_lines` for the compiled plate kernel (``kinv``: k00, k01, k02, k11,
    k12), the same float64 operations (numpy's mean over the vertices: a running sum, then a
    division; the 3-vector dot product only decides a sign)."""
    m = V.shape[0]
    cx, cy, cz = 0.0, 0.0, 0.0
    for i in range(m):
        cx += V[i, 0]
        cy += V[i, 1]
        cz += V[i, 2]
    cx, cy, cz = cx / m, cy / m, cz / m
    lines = np.empty((m, 3))
    for i in range(m):
        i1 = (i + 1) % m
        a0, a1, a2 = V[i, 0], V[i, 1], V[i, 2]
        b0, b1, b2 = V[i1, 0], V[i1, 1], V[i1, 2]
        n0, n1, n2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
        if n0 * cx + n1 * cy + n2 * cz > 0:
            n0, n1, n2 = -n0, -n1, -n2  # inside on the negative side
        la, lb, lc = _plane_line_1(n0, n1, n2, kinv)
        lines[i, 0], lines[i, 1], lines[i, 2] = la, lb, lc + 0.5
    sharp = False
    for i in range(m):
        ip, i1 = (i - 1) % m, (i + 1) % m
        ax, ay = px[ip, 0] - px[i, 0], px[ip, 1] - px[i, 1]
        bx, by = px[i1, 0] - px[i, 0], px[i1, 1] - px[i, 1]
        la, lb = math.hypot(ax, ay), math.hypot(bx, by)
        if min(la, lb) < 1.0 or (ax * bx + ay * by) > _COS_30 * la * lb:
            sharp = True  # a corner narrower than 30°, or a degenerate edge
    return lines, sharp


def _plate_draw(
    color: np.ndarray,
    inv_depth: np.ndarray,
    W: int,
    u0: int,
    v0: int,
    V: np.ndarray,
    px: np.ndarray,
    kinv: np.ndarray,
    albedo: np.ndarray,
    light: float,
    iz_abc: np.ndarray,
) -> bool:
    """The plate's outline coverage and its z-buffered composite on its box, compiled (numba): per
    box row, the outline's coverage clip(min over the edges of (signed distance + ½), 0, 1) in the
    float32 operations of :meth:`Renderer._plate_coverage`'s band (distance = a·x + b·y + off, box
    coordinates, float32), over the row's pixels within 1 px of the outline grown by ½ px (coverage 0
    elsewhere: some edge's distance is below −½), then :func:`_plate_pixels`'s composite. For outlines
    without corners narrower than 30° (the band path's condition: there the band and the fill give
    this value everywhere; else it returns False at once, drawing nothing). The edge lines from the
    outline as :meth:`Renderer._plate_lines` makes them (:func:`_plate_lines_1`).

    Args:
        color, inv_depth: (H·W,) float32, the drawing buffer (DN) and the z-buffer (1/m), updated.
        W: image width. u0, v0: the box's first pixel. V: (m, 3) float64 the outline, camera frame, m;
            px: (m, 2) float64 its image. kinv: (5,) float64 k00, k01, k02, k11, k12 of K⁻¹.
        albedo: (th, tw) float32 the warped print, DN (its shape is the box's). light: the shading
            factor (a float32 value). iz_abc: (3,) float32 a, b, c of 1/z = a·u + (c + b·v), image pixels.

    Returns:
        Whether the plate was drawn (False: a sharp corner, the caller takes the dense path).
    """
    lines_img, sharp = _plate_lines_1(V, px, kinv)
    if sharp:
        return False
    # The lines in the box's coordinates (signed distance + ½ at box pixel (x, y) = a·x + b·y + off),
    # as Renderer._plate_line_offsets.
    lines = np.empty_like(lines_img)
    for e in range(lines.shape[0]):
        lines[e, 0], lines[e, 1] = lines_img[e, 0], lines_img[e, 1]
        lines[e, 2] = lines_img[e, 2] + lines_img[e, 0] * u0 + lines_img[e, 1] * v0
    th, tw = albedo.shape
    m = lines.shape[0]
    la = np.empty(m, np.float32)
    lb = np.empty(m, np.float32)
    lo_ = np.empty(m, np.float32)
    for e in range(m):
        la[e], lb[e], lo_[e] = np.float32(lines[e, 0]), np.float32(lines[e, 1]), np.float32(lines[e, 2])
    a, b, c = iz_abc[0], iz_abc[1], iz_abc[2]
    zero, one, half = np.float32(0.0), np.float32(1.0), np.float32(0.5)
    cov = np.empty(tw, np.float32)
    for i in range(th):
        # The row's pixels where every edge's distance + ½ > −1.5 (outside: coverage 0), and those
        # where every one is > 2.5 (coverage 1 whatever the float32 rounding), float64, by ≥ 1 px
        # conservative either way.
        lo, hi, lo_in, hi_in = 0.0, tw - 1.0, 0.0, tw - 1.0
        yi = np.float64(i)
        for e in range(m):
            ea, f = lines[e, 0], lines[e, 1] * yi + lines[e, 2]
            if ea > 1e-12:
                lo = max(lo, -(f + 1.5) / ea)
                lo_in = max(lo_in, (2.5 - f) / ea)
            elif ea < -1e-12:
                hi = min(hi, -(f + 1.5) / ea)
                hi_in = min(hi_in, (2.5 - f) / ea)
            else:
                if f + 1.5 < 0:
                    hi = -1.0
                if f < 2.5:
                    hi_in = -1.0
        j0, j1 = np.int64(max(math.floor(lo) - 1, 0)), np.int64(min(math.ceil(hi) + 1, tw - 1))
        if j1 < j0:
            continue
        k0, k1 = max(np.int64(math.ceil(lo_in) + 1), j0), min(np.int64(math.floor(hi_in) - 1), j1)
        if k1 < k0:
            k0, k1 = j1 + 1, j1  # no interior: every pixel evaluated
        for j in range(j0, j1 + 1):
            cov[j] = np.float32(np.inf)
        for e in range(m):
            # a·x + b·y as numpy's float32 matmul gives it (OpenBLAS: fma(b, y, a·x), one rounding of
            # a float32 product, then an exact product added in one rounding — exact in float64, the
            # float64 sum rounds to the same float32 but in cases of vanishing probability), then + off.
            ae, be_y, oe = la[e], np.float64(lb[e]) * np.float64(i), lo_[e]
            for j in range(j0, k0):
                d = np.float32(np.float64(ae * np.float32(j)) + be_y) + oe
                cov[j] = min(cov[j], d)
            for j in range(k1 + 1, j1 + 1):
                d = np.float32(np.float64(ae * np.float32(j)) + be_y) + oe
                cov[j] = min(cov[j], d)
        row = c + b * np.float32(v0 + i)
        base = np.uint64((v0 + i) * W + u0)  # unsigned: see _leg_pixels
        # Branch-free (the compiler vectorizes it): where the coverage is 0 — outside the outline or
        # behind — the composite adds (…)·0 = +0 to a (positive, finite) level, which leaves it as it
        # was bit for bit, and the z-buffer keeps its value: what skipping the pixel did.
        alb_row = albedo[i]
        for j in range(j0, j1 + 1):
            uj = np.uint64(j)  # unsigned indices: no negative-index checks in the loop
            cv = min(max(cov[uj], zero), one)
            p = base + uj
            iz = a * np.float32(u0 + j) + row
            dz = inv_depth[p]
            cv = cv if iz > dz else cv * zero  # in front only
            old = color[p]
            color[p] = old + np.float32(np.float64(alb_row[uj]) * light - np.float64(old)) * cv
            inv_depth[p] = iz if cv >= half else dz
    return True


def _prefetch(arr: np.ndarray, i: int) -> None:
    """Hint the CPU to fetch element ``i`` of the 1-D array ``arr`` into its caches (no effect on any
    value). In Python a no-op; in the compiled kernels LLVM's ``llvm.prefetch`` (read, all cache
    levels), made by :func:`_prefetch_intrinsic` — the kernels read image rows 4 kB apart (another
    page each row), which the hardware prefetchers do not follow."""


def _prefetch_intrinsic() -> Any:
    """:func:`_prefetch` as a numba intrinsic (``numba.extending.intrinsic``: one ``llvm.prefetch``
    call on the element's address; ``i`` must lie in the array — the callers clamp it)."""
    import llvmlite.ir as llir
    from numba.core import cgutils, types
    from numba.extending import intrinsic

    @intrinsic
    def prefetch(typingctx: Any, arr: Any, i: Any) -> Any:
        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
            aty = signature.args[0]
            ary = context.make_array(aty)(context, builder, args[0])
            ptr = cgutils.get_item_pointer(context, builder, aty, ary, [args[1]], wraparound=False)
            i8p, i32 = llir.IntType(8).as_pointer(), llir.IntType(32)
            fnty = llir.FunctionType(llir.VoidType(), [i8p, i32, i32, i32])
            fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0i8")
            # (address, read = 0, locality 3 = keep in all levels, data cache = 1)
            builder.call(
                fn,
                [
                    builder.bitcast(ptr, i8p),
                    llir.Constant(i32, 0),
                    llir.Constant(i32, 3),
                    llir.Constant(i32, 1),
                ],
            )
            return context.get_dummy_value()

        return types.void(arr, i), codegen

    return prefetch


def _prefetch_span(arr: np.ndarray, start: int, n: int) -> None:
    """:func:`_prefetch` of the 64-byte lines of ``arr[start : start + n]`` (a float32 1-D array: 16
    values a line), the indices clamped into the array; inlined."""
    last = arr.shape[0] - 1
    for q in range(0, n + 15, 16):
        _prefetch(arr, min(max(start + q, 0), last))


def _reflect_row(i: int, n: int) -> int:
    """Index ``i`` of a row (or column) of ``n`` reflected at the borders as OpenCV's BORDER_REFLECT_101
    (−1 → 1, n → n − 2), for |i| < n − 1; inlined in :func:`_blur_row`."""
    if i < 0:
        return -i
    if i >= n:
        return 2 * n - 2 - i
    return i


def _blur5_vertical(
    buf: np.ndarray, H: int, W: int, r: int, lo: int, n: int, wts: np.ndarray, col: np.ndarray
) -> None:
    """The vertical pass of the 5-tap lens blur: ``col[i]`` = Σₜ wts[t]·buf[row r − 2 + t, column lo + i]
    for i < n (float32, the taps summed in order; rows past the image reflected), every read inside the
    image rows (the caller's contract). One loop over the interval with the five row offsets as
    scalars (no array: an allocation per interval costs more than its pixels). Shared by
    :func:`_blur_row` and :func:`_blur5_expose_padded`; inlined."""
    p0 = np.uint64(_reflect_row(r - 2, H) * W + lo)
    p1 = np.uint64(_reflect_row(r - 1, H) * W + lo)
    p2 = np.uint64(r * W + lo)
    p3 = np.uint64(_reflect_row(r + 1, H) * W + lo)
    p4 = np.uint64(_reflect_row(r + 2, H) * W + lo)
    w0, w1, w2, w3, w4 = wts[0], wts[1], wts[2], wts[3], wts[4]
    for i in range(n):
        u = np.uint64(i)
        acc = w0 * buf[p0 + u]
        acc += w1 * buf[p1 + u]
        acc += w2 * buf[p2 + u]
        acc += w3 * buf[p3 + u]
        acc += w4 * buf[p4 + u]
        col[i] = acc


def _blur_row(
    buf: np.ndarray, H: int, W: int, r: int, a: int, b: int, wts: np.ndarray, col: np.ndarray, out: np.ndarray
) -> None:
    """The lens blur of image row ``r`` at columns ``a`` … ``b`` (inclusive) of the drawing buffer ``buf``
    (H·W,) float32 → ``out[0 : b − a + 1]`` float32 (compiled, inlined in the kernels that call it).

    The separable Gaussian of taps ``wts`` (ks,) float32 (ks = 2g + 1, ``cv2.getGaussianKernel``'s):
    the vertical pass first, over rows r − g … r + g, into the scratch ``col`` (≥ b − a + ks) at
    columns a − g … b + g, then the horizontal pass; rows and columns past the image reflected as
    OpenCV's default border (BORDER_REFLECT_101: −1 → 1, W → W − 2). In float32, each pixel's taps
    summed in the order of ``wts`` — so a pixel's value does not depend on the interval or box it is
    computed in (``cv2.GaussianBlur``'s does, in the last bit: its vector loops' alignment), and the
    exposure of the drawn pixels alone (:func:`_expose_drawn`) equals the blur of a whole box
    (:func:`_blur_box_kernel`) and of the whole frame (the static background) exactly."""
    ks = wts.shape[0]
    g = ks // 2
    n = b - a + 1 + 2 * g
    lo = a - g
    inside = lo >= 0 and lo + n <= W
    if ks == 5 and inside:
        # The default lens (σ 0.7 px): both passes as one loop each over the interval (the general
        # loops below, one per tap, cost more in loop overhead than in arithmetic on intervals of a
        # few tens of pixels) — the same operations in the same order, so the same values.
        _blur5_vertical(buf, H, W, r, lo, n, wts, col)
        w0, w1, w2, w3, w4 = wts[0], wts[1], wts[2], wts[3], wts[4]
        for i in range(b - a + 1):
            acc = w0 * col[i]
            acc += w1 * col[i + 1]
            acc += w2 * col[i + 2]
            acc += w3 * col[i + 3]
            acc += w4 * col[i + 4]
            out[i] = acc
        return
    for t in range(ks):
        rr = r - g + t
        if rr < 0:
            rr = -rr
        elif rr >= H:
            rr = 2 * H - 2 - rr
        w = wts[t]
        if inside:
            base = np.uint64(rr * W + lo)  # unsigned: no negative-index check (vectorized)
            if t == 0:
                for i in range(n):
                    col[i] = w * buf[base + np.uint64(i)]
            else:
                for i in range(n):
                    col[i] += w * buf[base + np.uint64(i)]
        else:
            for i in range(n):
                c = lo + i
                if c < 0:
                    c = -c
                elif c >= W:
                    c = 2 * W - 2 - c
                x = w * buf[rr * W + c]
                col[i] = x if t == 0 else col[i] + x
    m = b - a + 1
    w0 = wts[0]
    for i in range(m):
        out[i] = w0 * col[i]
    for t in range(1, ks):
        w = wts[t]
        for i in range(m):
            out[i] += w * col[i + t]


def _blur5_expose_padded(
    buf: np.ndarray,
    H: int,
    W: int,
    r: int,
    a: int,
    b: int,
    wts: np.ndarray,
    col: np.ndarray,
    noise_flat: np.ndarray,
    nb: Any,
    s32: Any,
    out_dn: np.ndarray,
) -> None:
    """:func:`_blur_row` of the default lens (5 taps, ``wts`` (5,) float32) over columns ``a`` … ``b``
    of row ``r``, fused with :func:`_expose_drawn`'s exposure: saturate(rint(blurred + σ·noise)) into
    ``out_dn[0 : m8]`` uint8, the noise from ``noise_flat[nb + i]`` and σ = ``s32`` (float32). Both
    passes run over whole 8-lane vectors: m8 = b − a + 1 rounded up to a multiple of 8 (the values past
    b − a are of the pixels right of the interval, never stored in the frame), the vertical pass over
    ``col[0 : n8]`` (n8 = m8 + 4 rounded up to 8). On intervals of a few tens of pixels the scalar
    remainder loops of the exact-length passes cost more than their vector loops (measured: the
    exposure kernel 0.56 → 0.43 ms a hexapod frame), and the horizontal pass fused with the exposure
    keeps the blurred value in a register (0.385 → 0.33 ms on three stored hexapod frames). The same
    float32 operations in the same order at every pixel as the exact passes and the exposure loop,
    so the same values. Caller's contract: a − 2 ≥ 0 and a − 2 + n8 ≤ W (every read inside the rows
    of the image), nb + m8 ≤ the noise field's size, ``col`` ≥ n8 and ``out_dn`` ≥ m8 long; inlined
    in :func:`_expose_drawn`."""
    lo = a - 2
    m8 = (b - a + 1 + 7) // 8 * 8
    n8 = (m8 + 4 + 7) // 8 * 8
    _blur5_vertical(buf, H, W, r, lo, n8, wts, col)
    w0, w1, w2, w3, w4 = wts[0], wts[1], wts[2], wts[3], wts[4]
    one = np.float32(1.0)
    for i in range(m8):
        acc = w0 * col[i]
        acc += w1 * col[i + 1]
        acc += w2 * col[i + 2]
        acc += w3 * col[i + 3]
        acc += w4 * col[i + 4]
        # the exposure of _expose_drawn (row[q] * one + noise · σ, rint, saturate to uint8)
        x = acc * one + noise_flat[nb + np.uint64(i)] * s32
        x = np.rint(x)
        out_dn[i] = np.uint8(min(max(x, np.float32(0.0)), np.float32(255.0)))


def _blur_box_kernel(
    buf: np.ndarray, H: int, W: int, r0: int, r1: int, c0: int, c1: int, wts: np.ndarray
) -> np.ndarray:
    """The lens blur (:func:`_blur_row`) of the drawing buffer ``buf`` (H·W,) float32 over the box r0:r1,
    c0:c1 (half-open) → (r1 − r0, c1 − c0) float32, compiled (numba); the whole frame for the static
    background."""
    out = np.empty((r1 - r0, c1 - c0), np.float32)
    col = np.empty(c1 - c0 + wts.shape[0], np.float32)
    for r in range(r0, r1):
        _blur_row(buf, H, W, r, c0, c1 - 1, wts, col, out[r - r0])
    return out


def _expose_drawn(
    out: np.ndarray,
    buf: np.ndarray,
    wts: np.ndarray,
    box: np.ndarray,
    noise: np.ndarray,
    oy: int,
    ox: int,
    sigma_dn: float,
    row_start: np.ndarray,
    grid_len: np.ndarray,
    grid_K: np.ndarray,
    boxes: np.ndarray,
    reach: int,
) -> None:
    """Blur and expose what was drawn, compiled (numba): where the blurred frame can differ from the
    static background — every drawn pixel's neighbourhood of ``reach`` px (≥ the lens kernel's
    radius), per object and image row the hull of its grown spans, within the drawn ``box`` — the
    lens blur of the drawing buffer there (:func:`_blur_row`: those pixels only, not the whole box),
    then saturate(rint(radiance + σ·noise)) in float32, what ``cv2.addWeighted(part, 1.0, noise, σ, 0,
    dtype=CV_8U)`` computes (its float32 path: the product and the sum each rounded to float32,
    ``hil_tests/test_render_kernels.py`` checks it bit for bit); ``out`` keeps its values elsewhere
    (the exposed background).

    Args:
        out: (H, W) uint8 the frame, updated. buf: (H·W,) float32 the drawing buffer (unblurred
            radiance, DN). wts: (ks,) float32 the lens's taps (``[1]``: no lens). box: (4,) int64 r0,
            r1, c0, c1 half-open.
        noise: (H + pad, W + pad) float32 a field of the noise bank, image pixel (r, c) at
            (oy + r, ox + c). sigma_dn: σ of the read noise, DN.
        row_start, grid_len, grid_K: the legs' grids, as :func:`_reset_rows` takes them. boxes: (m, 4)
            int64 the other drawn boxes (r0, r1, c0, c1 half-open).
    """
    H, W = out.shape
    r0, r1, c0, c1 = box[0], box[1], box[2], box[3]
    n_grids = grid_len.shape[0]
    n_obj = n_grids + boxes.shape[0]
    lo = np.full((n_obj, H), W, np.int64)
    hi = np.full((n_obj, H), -1, np.int64)
    j = 0
    for o in range(n_grids):
        K = grid_K[o]
        for _ in range(grid_len[o]):
            v, u0 = row_start[j] // W, row_start[j] % W
            j += 1
            for r in range(max(v - reach, r0), min(v + reach + 1, r1)):
                lo[o, r] = min(lo[o, r], u0 - reach)
                hi[o, r] = max(hi[o, r], u0 + K - 1 + reach)
    for b in range(boxes.shape[0]):
        o = n_grids + b
        for r in range(max(boxes[b, 0] - reach, r0), min(boxes[b, 1] + reach, r1)):
            lo[o, r] = min(lo[o, r], boxes[b, 2] - reach)
            hi[o, r] = max(hi[o, r], boxes[b, 3] - 1 + reach)
    s32 = np.float32(sigma_dn)
    one = np.float32(1.0)
    a_ = np.empty(n_obj, np.int64)
    b_ = np.empty(n_obj, np.int64)
    # Scratch rows, padded for the whole-vector loops (_blur5_expose_padded's and the exposure's).
    col = np.empty(W + wts.shape[0] + 16, np.float32)  # _blur_row's scratch
    row = np.empty(W + 8, np.float32)  # the blurred radiance of an interval
    row_dn = np.empty(W + 8, np.uint8)  # its exposure
    noise_flat = noise.reshape(-1)
    out_flat = out.reshape(-1)
    noise_w = noise.shape[1]
    ks = wts.shape[0]
    for r in range(r0, r1):
        # The row's intervals, clipped to the box, sorted by start (insertion: a handful), merged.
        m = 0
        for o in range(n_obj):
            a, b = max(lo[o, r], c0), min(hi[o, r], c1 - 1)
            if b < a:
                continue
            i = m
            while i > 0 and a_[i - 1] > a:
                a_[i], b_[i] = a_[i - 1], b_[i - 1]
                i -= 1
            a_[i], b_[i] = a, b
            m += 1
        i = 0
        while i < m:
            a, b = a_[i], b_[i]
            while i + 1 < m and a_[i + 1] <= b + 1:
                i += 1
                b = max(b, b_[i])
            i += 1
            m8 = (b - a + 1 + 7) // 8 * 8
            # The exposure over whole 8-lane vectors into row_dn, then its b − a + 1 values into the
            # frame (the uint8 store must stop at b). Past b the values are garbage, never stored: the
            # blurred row there is of the pixels right of the interval (or stale); the noise read stays
            # inside the field (≤ 7 values past a row's end spill into the next row — checked, for a
            # field whose last row would be read: the renderer's pad of 64 never gets there).
            nb_i = (oy + r) * noise_w + ox + a
            if r + 1 < r1:
                # The next row's noise and the buffer row its vertical pass adds (in the cache by
                # then: measured −25 % of the kernel on a cold cache, the same values).
                _prefetch_span(noise_flat, nb_i + noise_w, b - a + 1)
                if r + 3 < H:
                    _prefetch_span(buf, (r + 3) * W + a - 2, b - a + 5)
            padded_noise = nb_i + m8 <= noise_flat.shape[0]
            nb = np.uint64(nb_i)
            if ks == 5 and a >= 2 and a - 2 + (m8 + 4 + 7) // 8 * 8 <= W and padded_noise:
                # the default lens: blur and exposure in one pass per interval (the same values)
                _blur5_expose_padded(buf, H, W, r, a, b, wts, col, noise_flat, nb, s32, row_dn)
            else:
                _blur_row(buf, H, W, r, a, b, wts, col, row)
                m_dn = m8 if padded_noise else b - a + 1
                for q in range(m_dn):  # (not i: the interval loop's index)
                    x = row[q] * one + noise_flat[nb + np.uint64(q)] * s32
                    x = np.rint(x)
                    row_dn[q] = np.uint8(min(max(x, np.float32(0.0)), np.float32(255.0)))
            ob = np.uint64(r * W + a)
            for q in range(b - a + 1):
                out_flat[ob + np.uint64(q)] = row_dn[q]


def _reset_rows(
    buf: np.ndarray,
    background: np.ndarray,
    inv_depth: np.ndarray,
    row_start: np.ndarray,
    grid_len: np.ndarray,
    grid_K: np.ndarray,
) -> None:
    """Undo the legs' grids (compiled, numba): the drawing buffer ``buf`` back to ``background`` and the
    z-buffer ``inv_depth`` back to 0 (all (H·W,) float32) at pixels ``row_start[j]`` … ``row_start[j] +
    K − 1`` of every grid row j, the only pixels :func:`_leg_pixels` writes. ``row_start`` (n,) intp:
    the grids' rows one after the other, ``grid_len`` (g,) int64 rows and ``grid_K`` (g,) int64 width
    of each grid."""
    j = 0
    for g in range(grid_len.shape[0]):
        K = grid_K[g]
        for _ in range(grid_len[g]):
            base = np.uint64(row_start[j])  # unsigned: see _leg_pixels
            for k in range(K):
                p = base + np.uint64(k)
                buf[p] = background[p]
                inv_depth[p] = 0.0
            j += 1


def _plane_line_1(n0: float, n1: float, n2: float, kinv: np.ndarray) -> tuple[float, float, float]:
    """:meth:`Renderer._plane_line_px` for the compiled leg kernel (``kinv``: k00, k01, k02, k11, k12)."""
    A = n0 * kinv[0]
    B = n0 * kinv[1] + n1 * kinv[3]
    C = n0 * kinv[2] + n1 * kinv[4] + n2
    g = math.hypot(A, B) + 1e-300
    return -A / g, -B / g, -C / g


def _draw_leg_compiled(
    color: np.ndarray,
    inv_depth: np.ndarray,
    P0: np.ndarray,
    P1: np.ndarray,
    prm: np.ndarray,
    prev_boxes: np.ndarray,
) -> tuple[int, np.ndarray, int, int, int, int, int]:
    """A leg on an undistorted camera, compiled (numba): the per-leg set-up of :meth:`Renderer._draw_leg`
    and :meth:`Renderer._draw_leg_undistorted` (frustum clip, limb normals, limb and end lines, rows,
    bands, affine quantities, shading) in the same float64 operations and order, then
    :func:`_span_rows` and :func:`_leg_pixels`. Where the Python path used numpy on 3-vectors or small
    matrices (``@``: BLAS, possibly fused multiply-adds) and ``math.hypot`` (Python's own), the results
    may differ in the last bit of a float64 — after the rounding to float32 of the per-pixel
    quantities, almost never (``hil_tests/test_render_kernels.py`` bounds the effect on the frames).

    Args:
        color, inv_depth: (H·W,) float32 drawing buffer (DN) and z-buffer (1/m), updated.
        P0, P1: (3,) float64 the leg's axis end points, camera frame, m.
        prm: (20,) float64 R (m); the frustum x0, x1, y0, y1; K⁻¹'s k00, k01, k02, k11, k12; K's
            f_y, c_y; H, W; the light (3,); ambient; leg albedo (DN); the band's minimum slope.
        prev_boxes: (m, 4) int64 the boxes (r0, r1, c0, c1, inclusive) drawn before in this frame.

    Returns:
        (status, row_start (n,) intp, K, r0, r1, c0, c1): status 0 nothing drawn, 1 drawn (the grid
        ``row_start``/K and the box), 2 an end hugs the near plane (the caller draws the general path).
    """
    R = prm[0]
    kinv = prm[5:10]
    H, W = np.int64(prm[12]), np.int64(prm[13])
    nothing = np.zeros(0, np.intp)
    # -- Renderer._clip_to_frustum (pad R)
    x0, x1, y0, y1 = prm[1], prm[2], prm[3], prm[4]
    p0x, p0y, p0z = P0[0], P0[1], P0[2]
    ddx, ddy, ddz = P1[0] - P0[0], P1[1] - P0[1], P1[2] - P0[2]
    t_lo, t_hi = 0.0, 1.0
    planes = np.array(
        [
            [1.0, 0.0, -x0, R],
            [-1.0, 0.0, x1, R],
            [0.0, 1.0, -y0, R],
            [0.0, -1.0, y1, R],
            [0.0, 0.0, 1.0, -0.02],
        ]
    )
    for i in range(5):
        qx, qy, qz, off = planes[i, 0], planes[i, 1], planes[i, 2], planes[i, 3]
        f0 = qx * p0x + qy * p0y + qz * p0z + off
        fd = qx * ddx + qy * ddy + qz * ddz
        if abs(fd) < 1e-15:
            if f0 < 0:
                return 0, nothing, 0, 0, 0, 0, 0
            continue
        t = -f0 / fd
        if fd > 0:
            t_lo = max(t_lo, t)
        else:
            t_hi = min(t_hi, t)
        if t_hi <= t_lo:
            return 0, nothing, 0, 0, 0, 0, 0
    ax, ay, az = p0x + t_lo * ddx, p0y + t_lo * ddy, p0z + t_lo * ddz
    bx, by, bz = p0x + t_hi * ddx, p0y + t_hi * ddy, p0z + t_hi * ddz
    # -- Renderer._draw_leg
    dx, dy, dz = bx - ax, by - ay, bz - az
    L = math.sqrt(dx * dx + dy * dy + dz * dz)
    if L < 1e-9:
        return 0, nothing, 0, 0, 0, 0, 0
    ux, uy, uz = dx / L, dy / L, dz / L
    hx, hy, hz = ay * uz - az * uy, az * ux - ax * uz, ax * uy - ay * ux
    hn = math.sqrt(hx * hx + hy * hy + hz * hz)
    if hn <= R * 1.0001:
        return 0, nothing, 0, 0, 0, 0, 0
    hux, huy, huz = hx / hn, hy / hn, hz / hn
    # _limb_pair
    sin_t = R / hn
    cos_l = math.sqrt(1.0 - sin_t * sin_t)
    wx, wy, wz = uy * huz - uz * huy, uz * hux - ux * huz, ux * huy - uy * hux
    l1 = _plane_line_1(-cos_l * hux - sin_t * wx, -cos_l * huy - sin_t * wy, -cos_l * huz - sin_t * wz, kinv)
    l2 = _plane_line_1(cos_l * hux - sin_t * wx, cos_l * huy - sin_t * wy, cos_l * huz - sin_t * wz, kinv)
    # -- Renderer._draw_leg_undistorted
    grow = 1.0
    C = np.empty((4, 3))
    C[0, 0], C[0, 1], C[0, 2] = l1[0], l1[1], l1[2] + grow
    C[1, 0], C[1, 1], C[1, 2] = l2[0], l2[1], l2[2] + grow
    ends = np.empty((2, 3))
    n_ends = 0
    for which in range(2):
        if which == 0:
            pax, pay, paz, pbx, pby, pbz = ax, ay, az, bx, by, bz
        else:
            pax, pay, paz, pbx, pby, pbz = bx, by, bz, ax, ay, az
        pn = math.sqrt(pax * pax + pay * pay + paz * paz)
        qx, qy, qz = pax / pn, pay / pn, paz / pn
        up = ux * qx + uy * qy + uz * qz
        nc0, nc1, nc2 = up * qx - ux, up * qy - uy, up * qz - uz
        if math.sqrt(nc0 * nc0 + nc1 * nc1 + nc2 * nc2) < 1e-9:
            continue  # seen end-on
        if nc0 * pbx + nc1 * pby + nc2 * pbz > 0:
            nc0, nc1, nc2 = -nc0, -nc1, -nc2
        e = _plane_line_1(nc0, nc1, nc2, kinv)
        ends[n_ends, 0], ends[n_ends, 1], ends[n_ends, 2] = e[0], e[1], e[2]
        C[2 + n_ends, 0], C[2 + n_ends, 1], C[2 + n_ends, 2] = e[0], e[1], e[2] + grow
        n_ends += 1
    if abs(ux) < 0.9:
        ex, ey, ez = 0.0, uz, -uy
    else:
        ex, ey, ez = -uz, 0.0, ux
    en = math.sqrt(ex * ex + ey * ey + ez * ez)
    ex, ey, ez = ex / en, ey / en, ez / en
    fy, fz = uz * ex - ux * ez, ux * ey - uy * ex
    fyv, cyv = prm[10], prm[11]
    v_lo, v_hi = np.inf, -np.inf
    for which in range(2):
        py_, pz_ = (ay, az) if which == 0 else (by, bz)
        for corner in range(4):
            sa = R if corner < 2 else -R
            sb = R if corner % 2 == 0 else -R
            cz = pz_ + sa * ez + sb * fz
            if cz <= 1e-3:
                return 2, nothing, 0, 0, 0, 0, 0
            v = fyv * (py_ + sa * ey + sb * fy) / cz + cyv
            v_lo, v_hi = min(v_lo, v), max(v_hi, v)
    # -- Renderer._span_grid
    v0 = max(np.int64(math.ceil(v_lo - grow)), np.int64(0))
    v1 = min(np.int64(math.floor(v_hi + grow)), H - np.int64(1))
    if v1 < v0:
        return 0, nothing, 0, 0, 0, 0, 0
    ok, row_start, v_rows, u_first, count, Kg, clipped, r0, r1, c0, c1 = _span_rows_jit(
        C[: 2 + n_ends], v0, v1, W
    )
    if not ok:
        return 0, nothing, 0, 0, 0, 0, 0
    ng = row_start.shape[0]
    if l1[0] > 0:
        left, right = l1, l2
    else:
        left, right = l2, l1
    kb_l = np.int64(math.ceil(1.71 / max(left[0], 1e-6)))
    kb_r = np.int64(math.ceil(1.71 / max(-right[0], 1e-6)))
    slope = prm[19]
    banded = (not clipped) and left[0] >= slope and right[0] <= -slope and Kg > max(kb_l, kb_r)
    # w = u × h̲ (D/‖D‖), as _cross3
    w0, w1, w2 = uy * huz - uz * huy, uz * hux - ux * huz, ux * huy - uy * hux
    cos_t = math.sqrt(max(1.0 - (R / hn) ** 2, 0.0))
    nq = 5 if banded else 7
    qa = np.empty((nq, 3))
    for i in range(2):
        if i < n_ends:
            qa[i, 0], qa[i, 1], qa[i, 2] = ends[i, 0], ends[i, 1], ends[i, 2] + 0.5
        else:
            qa[i, 0], qa[i, 1], qa[i, 2] = 0.0, 0.0, 10.0  # a missing end (seen end-on): no ramp
    scale = 1.0 / (w0 * ax + w1 * ay + w2 * az)  # 1/z of the plane through the axis facing the camera
    qa[2, 0] = scale * w0 * kinv[0]
    qa[2, 1] = scale * (w0 * kinv[1] + w1 * kinv[3])
    qa[2, 2] = scale * (w0 * kinv[2] + w1 * kinv[4] + w2)
    for c in range(3):
        qa[3, c] = cos_t * (l2[c] - l1[c])
        qa[4, c] = l1[c] + l2[c]
    if not banded:
        for c in range(3):
            qa[5, c] = l1[c]
            qa[6, c] = l2[c]
    q_slope = np.empty(nq, np.float32)
    q_base = np.empty((nq, ng), np.float32)
    for i in range(nq):
        q_slope[i] = np.float32(qa[i, 0])
        for j in range(ng):
            q_base[i, j] = np.float32(qa[i, 0] * u_first[j] + qa[i, 1] * v_rows[j] + qa[i, 2])
    if banded:
        nb = kb_l + kb_r
        band_base = np.empty((ng, nb), np.float32)
        lines32 = np.empty((nb, 3), np.float32)
        for m in range(nb):
            ln = left if m < kb_l else right
            lines32[m, 0], lines32[m, 1], lines32[m, 2] = (
                np.float32(ln[0]),
                np.float32(ln[1]),
                np.float32(ln[2]),
            )
            for j in range(ng):
                band_base[j, m] = np.float32(ln[0] * u_first[j] + ln[1] * v_rows[j] + ln[2])
        kb = kb_l
    else:
        band_base = np.zeros((0, 3), np.float32)
        lines32 = np.zeros((0, 3), np.float32)
        kb = np.int64(0)
    first = True
    for i in range(prev_boxes.shape[0]):
        a_, b_, c_, d_ = prev_boxes[i, 0], prev_boxes[i, 1], prev_boxes[i, 2], prev_boxes[i, 3]
        if a_ <= r1 and r0 <= b_ and c_ <= c1 and c0 <= d_:
            first = False
    lx, ly, lz, amb, albedo = prm[14], prm[15], prm[16], prm[17], prm[18]
    shading = np.empty(4, np.float32)
    shading[0] = np.float32(-w0 * lx + -w1 * ly + -w2 * lz)
    shading[1] = np.float32(-hux * lx + -huy * ly + -huz * lz)
    shading[2] = np.float32(albedo * (1.0 - amb))
    shading[3] = np.float32(albedo * amb)
    limb_ab = np.empty(4, np.float32)
    limb_ab[0], limb_ab[1] = np.float32(abs(l1[0])), np.float32(abs(l1[1]))
    limb_ab[2], limb_ab[3] = np.float32(abs(l2[0])), np.float32(abs(l2[1]))
    _leg_pixels_jit(
        color,
        inv_depth,
        row_start,
        count,
        Kg,
        q_slope,
        q_base,
        kb,
        band_base,
        lines32,
        limb_ab,
        shading,
        first,
    )
    return 1, row_start, Kg, r0, r1, c0, c1


def _draw_frame_compiled(
    color: np.ndarray,
    inv_depth: np.ndarray,
    background: np.ndarray,
    old_rows: np.ndarray,
    old_len: np.ndarray,
    old_K: np.ndarray,
    old_boxes: np.ndarray,
    segs: np.ndarray,
    prm: np.ndarray,
    prev_boxes: np.ndarray,
    start: int,
    plate_pos: int,
    plate_box: np.ndarray,
    V: np.ndarray,
    px: np.ndarray,
    kinv: np.ndarray,
    albedo: np.ndarray,
    light: float,
    iz_abc: np.ndarray,
) -> tuple[int, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A frame's drawing on an undistorted camera in one compiled call (numba; six legs and a plate
    cost ≈ 15 µs each in Python round trips and argument unboxing when drawn one call each): the
    reset of what the last frame drew, then the legs ``segs[start:]`` in their (far to near) order
    with the plate drawn before leg ``plate_pos`` — each leg :func:`_draw_leg_compiled`, the plate
    :func:`_plate_draw` — the same calls, in the same order, on the same inputs as one call each, so
    the same pixels. Stops early where a leg or the plate needs the Python path.

    Args:
        color, inv_depth: (H·W,) float32 drawing buffer (DN) and z-buffer (1/m), updated.
        background: (H·W,) float32 the unblurred background (the reset's source).
        old_rows, old_len, old_K: the last frame's leg grids, as :func:`_reset_rows` takes them
            (reset first: the buffer to ``background``, the z-buffer to 0). old_boxes: (b, 4) int64 its
            other boxes (r0, r1, c0, c1, half-open), reset likewise.
        segs: (n, 2, 3) float64 the legs' axis end points in drawing order, camera frame, m.
        prm: (20,) float64 the leg parameters (:func:`_draw_leg_compiled`).
        prev_boxes: (p, 4) int64 the boxes (inclusive) drawn before in this frame by the Python paths.
        start: the first leg to draw. plate_pos: the plate is drawn before leg ``plate_pos`` (== n:
            after the last; −1: no plate, or already drawn).
        plate_box: (4,) int64 the plate's box (v0, v1, u0, u1, inclusive). V, px, kinv, albedo, light,
            iz_abc: :func:`_plate_draw`'s arguments.

    Returns:
        (stop, why, boxes (k, 4) int64 inclusive, grid (k,) int64, rows (r,) intp, lens (g,) int64,
        Ks (g,) int64): the boxes drawn by this call in drawing order, ``grid[j]`` the index of box j's
        leg grid (−1: the plate) in ``lens``/``Ks``, the grids' row starts one after the other in
        ``rows``. ``why`` 0: done (stop = n); 1: leg ``stop`` hugs the near plane (the caller draws it
        by the general path, then continues from stop + 1); 2: the plate has a sharp corner (the
        caller draws it by the dense path, then continues from ``stop`` without the plate).
    """
    # The reset (Renderer._restore's, boxes first then grids: disjoint writes of the same values).
    W = np.int64(prm[13])
    for b in range(old_boxes.shape[0]):
        for r in range(old_boxes[b, 0], old_boxes[b, 1]):
            base = np.uint64(r * W)  # unsigned: see _leg_pixels
            for c in range(old_boxes[b, 2], old_boxes[b, 3]):
                p = base + np.uint64(c)
                color[p] = background[p]
                inv_depth[p] = 0.0
    _reset_rows_jit(color, background, inv_depth, old_rows, old_len, old_K)
    n = segs.shape[0]
    p0 = prev_boxes.shape[0]
    boxes = np.empty((p0 + n + 1, 4), np.int64)
    for b in range(p0):
        for c in range(4):
            boxes[b, c] = prev_boxes[b, c]
    nb = p0
    grid = np.empty(n + 1, np.int64)
    H = np.int64(prm[12])
    rows = np.empty(max(n, 1) * H, np.intp)
    lens = np.empty(n, np.int64)
    Ks = np.empty(n, np.int64)
    n_rows, n_grids = 0, 0
    stop, why = n, 0
    i = start
    while True:
        if i == plate_pos:
            if not _plate_draw_jit(
                color, inv_depth, W, plate_box[2], plate_box[0], V, px, kinv, albedo, light, iz_abc
            ):
                stop, why = i, 2
                break
            for c in range(4):
                boxes[nb, c] = plate_box[c]
            grid[nb - p0] = -1
            nb += 1
        if i >= n:
            break
        status, row_start, K, r0, r1, c0, c1 = _draw_leg_jit(
            color, inv_depth, segs[i, 0], segs[i, 1], prm, boxes[:nb]
        )
        if status == 2:
            stop, why = i, 1
            break
        if status == 1:
            boxes[nb, 0], boxes[nb, 1], boxes[nb, 2], boxes[nb, 3] = r0, r1, c0, c1
            grid[nb - p0] = n_grids
            nb += 1
            m = row_start.shape[0]
            for t in range(m):
                rows[n_rows + t] = row_start[t]
            lens[n_grids], Ks[n_grids] = m, K
            n_rows += m
            n_grids += 1
        i += 1
    return stop, why, boxes[p0:nb], grid[: nb - p0], rows[:n_rows], lens[:n_grids], Ks[:n_grids]


_KERNELS: dict[str, Any] = {}
# The compiled :func:`_span_rows` and :func:`_leg_pixels` as :func:`_draw_leg_compiled` calls them, and
# the compiled :func:`_draw_leg_compiled`, :func:`_plate_draw` and :func:`_reset_rows` as
# :func:`_draw_frame_compiled` calls them (set by _kernel before it compiles that kernel).
_span_rows_jit: Any = None
_leg_pixels_jit: Any = None
_draw_leg_jit: Any = None
_plate_draw_jit: Any = None
_reset_rows_jit: Any = None
_WARM = False


def _warm_kernels() -> None:
    """Compile (or load from numba's cache) and run every kernel once on a tiny input, once per process:
    a renderer's first frame then costs what the others do (the simulator builds its camera before
    it times the loop)."""
    global _WARM
    if _WARM:
        return
    f32 = np.float32
    color = np.zeros(4, f32)
    _kernel("leg")(
        color,
        np.zeros(4, f32),
        np.zeros(1, np.intp),
        np.ones(1, f32),
        2,
        np.zeros(7, f32),
        np.zeros((7, 1), f32),
        0,
        np.zeros((0, 3), f32),
        np.zeros((0, 3), f32),
        np.ones(4, f32),
        np.zeros(4, f32),
        True,
    )
    _kernel("span")(np.array([[1.0, 0.0, 0.0]]), 0, 1, 4)
    _kernel("span")(np.array([[1.0, 0.0, -9.0]]), 0, 1, 4)  # the empty result's types too
    _kernel("plate")(
        color, np.zeros(4, f32), 2, 0, 0, np.ones((2, 2), f32), np.ones((2, 2), f32), 1.0, np.ones(3, f32)
    )
    _kernel("reset")(
        color, np.zeros(4, f32), np.zeros(4, f32), np.zeros(1, np.intp), np.ones(1, np.int64), np.full(1, 2)
    )
    square = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, 1.0], [0.0, 1.0, 1.0]])
    kinv = np.array([1.0, 0.0, 0.0, 1.0, 0.0])
    _kernel("plate_draw")(
        color,
        np.zeros(4, f32),
        2,
        0,
        0,
        square,
        square[:, :2] * 4.0,
        kinv,
        np.ones((2, 2), f32),
        1.0,
        np.ones(3, f32),
    )
    i64 = np.int64
    _kernel("blur")(np.zeros(16, f32), 4, 4, 0, 4, 0, 4, np.ones(3, f32))
    _kernel("expose")(
        np.zeros((2, 2), np.uint8),
        np.zeros(4, f32),
        np.ones(1, f32),
        np.array([0, 2, 0, 2], i64),
        np.zeros((3, 3), f32),
        0,
        0,
        1.0,
        np.zeros(1, np.intp),
        np.ones(1, i64),
        np.full(1, 2),
        np.array([[0, 1, 0, 1]], i64),
        1,
    )
    prm = np.zeros(20)
    prm[0], prm[2], prm[4], prm[5], prm[8], prm[12], prm[13] = 0.01, 1.0, 1.0, 1.0, 1.0, 2.0, 2.0
    no_box = np.zeros((0, 4), i64)
    _kernel("frame")(
        color,
        np.zeros(4, f32),
        np.zeros(4, f32),
        *_NO_GRIDS,
        no_box,
        np.array([[[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]]),
        prm,
        no_box,
        0,
        -1,
        np.zeros(4, i64),
        square,
        square[:, :2] * 4.0,
        kinv,
        np.ones((2, 2), f32),
        1.0,
        np.ones(3, f32),
    )
    # OpenCV's first perspective warp in a process costs ≈ 5 ms (its set-up): here, not in a first frame.
    cv2.warpPerspective(
        np.ones((8, 8), f32), np.eye(3), (4, 4), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    )
    _WARM = True


def _kernel(name: str) -> Any:
    """The compiled kernel ``name``, compiled (or loaded from numba's on-disk cache) on first use.

    The 8 kernels: ``leg``: :func:`_leg_pixels`, ``span``: :func:`_span_rows`, ``plate``:
    :func:`_plate_pixels`, ``reset``: :func:`_reset_rows`, ``frame``: :func:`_draw_frame_compiled`,
    ``plate_draw``: :func:`_plate_draw`, ``expose``: :func:`_expose_drawn`, ``blur``:
    :func:`_blur_box_kernel`; and the helpers they inline or call, :func:`_draw_leg_compiled` (called
    by ``frame``), :func:`_box_coverage_1`, :func:`_box_coverage_consts`, :func:`_box_coverage_pre`,
    :func:`_plane_line_1`, :func:`_plate_lines_1`, :func:`_blur_row`, :func:`_blur5_expose_padded`,
    :func:`_prefetch_span` and the intrinsic :func:`_prefetch`. numba is imported
    here (~0.4 s, only a rendered camera needs it); every one goes through
    :func:`jointfree.numba_kernels.njit_cached` (``cache=True``, and without the cache — one
    :class:`~jointfree.numba_kernels.NumbaCacheWarning` — when no cache directory is writable).

    Input contract (why :func:`~jointfree.numba_kernels.as_f64` is not used here): the kernels take the
    renderer's own buffers — float32 radiance, z-buffer, background, noise bank; int64/intp grids;
    float64 leg parameters — each a renderer-owned, writable, C-contiguous array of exactly the dtype
    :func:`_warm_kernels` compiles with, so no second variant (seconds of compile) is ever built
    mid-run. A caller passing another dtype, a read-only view or a strided slice would break that.
    """
    fn = _KERNELS.get(name)
    if fn is None:
        import numba

        from jointfree.numba_kernels import njit_cached

        global _box_coverage_1, _box_coverage_consts, _box_coverage_pre
        if not isinstance(_box_coverage_1, numba.core.registry.CPUDispatcher):
            # The kernels call it: compiled too, and inlined (the kernels resolve it at compile time).
            _box_coverage_1 = njit_cached(inline="always", error_model="numpy")(_box_coverage_1)
            _box_coverage_consts = njit_cached(inline="always", error_model="numpy")(_box_coverage_consts)
            _box_coverage_pre = njit_cached(inline="always", error_model="numpy")(_box_coverage_pre)
        # error_model="numpy": no ZeroDivisionError check per division (every divisor here is bounded
        # away from 0), so the loops stay branch-free.
        global _plane_line_1, _span_rows_jit, _leg_pixels_jit, _plate_lines_1, _blur_row
        global _draw_leg_jit, _plate_draw_jit, _reset_rows_jit
        if not isinstance(_plane_line_1, numba.core.registry.CPUDispatcher):
            _plane_line_1 = njit_cached(inline="always", error_model="numpy")(_plane_line_1)
        global _reflect_row
        if not isinstance(_reflect_row, numba.core.registry.CPUDispatcher):
            _reflect_row = njit_cached(inline="always", error_model="numpy")(_reflect_row)
        global _blur5_vertical
        if not isinstance(_blur5_vertical, numba.core.registry.CPUDispatcher):
            _blur5_vertical = njit_cached(inline="always", error_model="numpy")(_blur5_vertical)
        if not isinstance(_blur_row, numba.core.registry.CPUDispatcher):
            _blur_row = njit_cached(inline="always", error_model="numpy")(_blur_row)
        global _prefetch, _prefetch_span
        if not isinstance(_prefetch_span, numba.core.registry.CPUDispatcher):
            _prefetch = _prefetch_intrinsic()
            _prefetch_span = njit_cached(inline="always", error_model="numpy")(_prefetch_span)
        global _blur5_expose_padded
        if not isinstance(_blur5_expose_padded, numba.core.registry.CPUDispatcher):
            _blur5_expose_padded = njit_cached(inline="always", error_model="numpy")(_blur5_expose_padded)
        if not isinstance(_plate_lines_1, numba.core.registry.CPUDispatcher):
            _plate_lines_1 = njit_cached(error_model="numpy")(_plate_lines_1)
        if name == "frame":
            # It calls these: compiled first (numba resolves a callee's global at compile time).
            _span_rows_jit = _kernel("span")
            _leg_pixels_jit = _kernel("leg")
            if _draw_leg_jit is None:
                _draw_leg_jit = njit_cached(error_model="numpy")(_draw_leg_compiled)
            _plate_draw_jit = _kernel("plate_draw")
            _reset_rows_jit = _kernel("reset")
        kernels: dict[str, Any] = {
            "leg": _leg_pixels,
            "span": _span_rows,
            "plate": _plate_pixels,
            "reset": _reset_rows,
            "frame": _draw_frame_compiled,
            "plate_draw": _plate_draw,
            "expose": _expose_drawn,
            "blur": _blur_box_kernel,
        }
        fn = njit_cached(error_model="numpy")(kernels[name])
        _KERNELS[name] = fn
    return fn


class _Plate(NamedTuple):
    """The plate's set-up for a frame (:meth:`Renderer._plate_setup`), its composite's arguments.

    Attributes:
        box: (4,) int64 v0, v1, u0, u1 (inclusive). V: (m, 3) float64 the outline, camera frame, m; px:
            (m, 2) float64 its image. albedo: (th, tw) float32 the warped print over the box, DN.
        light: the shading factor (a float32 value). iz_abc: (3,) float32 and abc: float64 a, b, c of
            1/z = a·u + b·v + c, image pixels.
    """

    box: np.ndarray
    V: np.ndarray
    px: np.ndarray
    albedo: np.ndarray
    light: float
    iz_abc: np.ndarray
    abc: tuple[float, float, float]


class Renderer:
    """Renders the robot seen by ``setup``'s camera (see module docstring).

    Args:
        setup: the camera setup (intrinsics with distortion, mount, pattern).
        radius_m: leg radius (TRUE geometry), m.
        plate_outline_pattern: (m, 2) convex outline of the plate in the pattern plane (pattern-frame x,
            y, m); default: the printed area with its white margin plus 10 %.
        options: appearance and sensor noise.
        seed: seed of the static background texture and of the noise bank.
    """

    def __init__(
        self,
        setup: CameraSetup,
        radius_m: float,
        plate_outline_pattern: np.ndarray | None = None,
        options: RenderOptions | None = None,
        seed: int = 0,
    ) -> None:
        self.setup = setup
        self.model = setup.model
        self.radius_m = float(radius_m)
        self.options = options or RenderOptions()
        W, H = self.model.width, self.model.height
        self.shape = (H, W)
        Ki = self.model.K_inv  # as plain floats, for the per-object set-up
        self._k_inv = (float(Ki[0, 0]), float(Ki[0, 1]), float(Ki[0, 2]), float(Ki[1, 1]), float(Ki[1, 2]))
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        px = np.column_stack([u.ravel(), v.ravel()])
        xy = self.model.normalize(px)
        self._x = xy[:, 0].astype(np.float32)
        self._y = xy[:, 1].astype(np.float32)
        # Jacobian of the normalized coordinates with respect to the pixel (per pixel with distortion).
        if self.model.has_distortion:
            X = xy[:, 0].reshape(H, W)
            Y = xy[:, 1].reshape(H, W)
            self._jxu = np.gradient(X, axis=1).ravel().astype(np.float32)
            self._jxv = np.gradient(X, axis=0).ravel().astype(np.float32)
            self._jyu = np.gradient(Y, axis=1).ravel().astype(np.float32)
            self._jyv = np.gradient(Y, axis=0).ravel().astype(np.float32)
        else:
            Ki = self.model.K_inv
            self._jxu = np.float32(Ki[0, 0])
            self._jxv = np.float32(Ki[0, 1])
            self._jyu = np.float32(0.0)
            self._jyv = np.float32(Ki[1, 1])
        # Undistorted normalized extent of the image, grown by 10 %: the frustum legs are clipped to.
        mx = 0.1 * (float(self._x.max()) - float(self._x.min()))
        my = 0.1 * (float(self._y.max()) - float(self._y.min()))
        self._frustum = (
            float(self._x.min()) - mx,
            float(self._x.max()) + mx,
            float(self._y.min()) - my,
            float(self._y.max()) + my,
        )
        # The light's unit direction (3,) float64, camera frame (see RenderOptions.light_dir).
        light = np.array(self.options.light_dir, dtype=np.float64)
        self._light = light / np.linalg.norm(light)
        rng = np.random.default_rng(seed)
        # The scene is drawn on the unblurred background; the lens blur then covers what was drawn, and
        # the static rest of the frame is the background blurred once, here.
        self._background_raw = self._make_background(rng)
        self._background = self._background_raw
        # The lens's taps (cv2.getGaussianKernel's, float32; [1]: no lens), see _blur_row.
        self._psf = np.ones(1, np.float32)
        if self.options.optics_blur_px > 0:
            ks = _psf_ksize(self.options.optics_blur_px)
            g1 = cv2.getGaussianKernel(ks, self.options.optics_blur_px, ktype=cv2.CV_32F)
            self._psf = np.ascontiguousarray(g1.ravel(), dtype=np.float32)
            # The static background blurred once by the renderer's own blur (as every drawn box is,
            # so that they join exactly).
            self._background = _kernel("blur")(self._background_raw.reshape(-1), H, W, 0, H, 0, W, self._psf)
        self._touched: list[tuple[int, int, int, int]] = []  # boxes drawn in the current frame
        # _touched as an int64 array for the leg kernel (see _touched_array): its buffer, the list it
        # mirrors and how many of its boxes are copied.
        self._touched_buf = np.zeros((16, 4), np.int64)
        self._touched_src: list[tuple[int, int, int, int]] | None = None
        self._touched_n = 0
        # z-buffer of inverse depths 1/z (1/m; 0: nothing drawn) — affine in the pixel for every plane, so
        # the fast paths test and store it without a division; see _draw.
        self._inv_depth = np.zeros(H * W, dtype=np.float32)
        # The noise bank only with noise drawn from it (the canvas of a distorted camera has none of its
        # own; independent noise is drawn per frame, see expose).
        self._banked_noise = self.options.sensor_noise_dn > 0 and not self.options.independent_noise
        self._noise_bank = (
            rng.standard_normal((_NOISE_BANK, H + _NOISE_PAD, W + _NOISE_PAD), dtype=np.float32)
            if self._banked_noise
            else np.zeros((0, 0, 0), np.float32)
        )
        # Frame buffers (see render): the radiance drawn in place, reset where the last frame drew; the
        # exposed-background bank, each frame's noise at its own fixed shift of the noise bank.
        self._radiance: np.ndarray | None = None
        self._dirty: list[tuple[int, int, int, int]] = []  # half-open boxes that differ from background
        # Leg grids (row starts, width) drawn in the last frame: the only pixels of the drawing buffer
        # and of the z-buffer a leg changed (reset there alone: its box can be 10× larger); by index of
        # the leg's box in _touched while a frame is drawn.
        self._dirty_grids: tuple[np.ndarray, np.ndarray, np.ndarray] = _NO_GRIDS
        self._grids: dict[int, tuple[np.ndarray, int]] = {}
        self._exposed_bg: list[np.ndarray | None] = [None] * _EXPOSED_BANK
        self._exposed_bg_shift = [
            (int(rng.integers(_NOISE_BANK)), *(int(v) for v in rng.integers(0, _NOISE_PAD, 2)))
            for _ in range(_EXPOSED_BANK)
        ]
        self._exposed_plain: np.ndarray | None = None
        # Output frames handed out by render, reused once nothing else references them (_new_frame).
        self._frames: list[np.ndarray] = []
        self._frame_sentinel = [np.zeros(0, np.uint8)]  # held by this list only (see _new_frame)
        # The last frame's scene (its inputs and _draw's result) and its lens-blurred box.
        self._last_scene: (
            tuple[
                tuple[bytes, bytes, tuple[tuple[int, float], ...]],
                tuple[np.ndarray, tuple[int, int, int, int] | None],
            ]
            | None
        ) = None
        self._lens_cache: tuple[tuple[int, int, int, int], tuple[np.ndarray, np.ndarray, int, int]] | None = (
            None
        )
        # The numpy reference paths instead of the compiled kernels (the equivalence tests only).
        self._reference_kernels = False
        sigma = self.options.optics_blur_px
        # How far the lens blur reaches past a drawn pixel, grown (see _draw_scene), px.
        self._reach = int(np.ceil(4.0 * sigma)) + 1 if sigma > 0 else 0
        self._leg_prm: np.ndarray | None = None  # the parameters of the compiled leg kernel, made once
        # The frame kernel's leg grids of this frame ((row starts, rows per grid, width per grid) per
        # call) and the indices in _touched of their boxes (see _draw_fast).
        self._frame_grids: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._grid_boxes: list[int] = []
        # The frame kernel's plate arguments when there is no plate (the types it is compiled for).
        f32 = np.float32
        self._no_plate = _Plate(
            np.zeros(4, np.int64), np.zeros((3, 3)), np.zeros((3, 2)), np.zeros((1, 1), f32), 1.0,
            np.zeros(3, f32), (0.0, 0.0, 0.0),
        )  # fmt: skip
        self._cam_T_base_fixed: np.ndarray | None = None  # eye-to-hand: cam_T_base, made once
        _warm_kernels()
        pat = setup.pattern
        hx, hy = pat.half_extent_m()
        if plate_outline_pattern is None:
            s = 1.1 if pat.kind != "none" else 1.0
            hx, hy = (max(hx, 0.02) * s, max(hy, 0.02) * s)
            plate_outline_pattern = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        hull = cv2.convexHull(np.asarray(plate_outline_pattern, dtype=np.float32)).reshape(-1, 2)
        self.plate_outline = hull.astype(np.float64)
        # The outline in the pattern plane as 3-D points (z = 0), made once (see _draw_plate).
        self._outline3 = np.column_stack([self.plate_outline, np.zeros(len(self.plate_outline))])
        self._k_inv_arr = np.array(self._k_inv)  # the plate kernel's K⁻¹ entries
        self._plate_shift = np.eye(3)  # the plate box's offset, set per frame (see _draw_plate_undistorted)
        self._grid, self._cell_m, self._grid_origin = self._make_print_grid()
        self._tex_cache: dict[tuple[int, float, float], np.ndarray] = {}  # print textures by texels per cell
        self._canvas: Renderer | None = None
        if self.model.has_distortion:
            self._make_canvas(seed)
        if self._canvas is None:
            self._radiance = self._background_raw.copy()  # the drawing buffer, now (see _restore)
        if self._banked_noise:
            # The exposed-background bank now (a static table, as the noise bank: ≈ 0.7 ms a frame, which
            # a short run would otherwise pay in its first frames).
            for j in range(_EXPOSED_BANK):
                self._exposed_background(j)

    # -- static parts ---------------------------------------------------------------------------
    def _make_background(self, rng: np.random.Generator) -> np.ndarray:
        H, W = self.shape
        o = self.options
        if o.background == "plain":
            return np.full(self.shape, o.background_dn, dtype=np.float32)
        img = np.zeros(self.shape, dtype=np.float32)
        # A few octaves of blurred noise: a wall / floor texture with edges weaker than the legs'.
        for scale, amp in ((64, 14.0), (16, 6.0), (4, 3.0)):
            small = rng.standard_normal((H // scale + 2, W // scale + 2)).astype(np.float32)
            img += amp * cv2.resize(small, (W, H), interpolation=cv2.INTER_CUBIC)
        return np.asarray(o.background_dn + img, dtype=np.float32)

    def _make_print_grid(self) -> tuple[np.ndarray, float, np.ndarray]:
        """The print as a grid of cells with reflectance levels (DN), padded with plate cells; cell size,
        and the pattern-frame (x, y) of the grid's top-left corner."""
        pat = self.setup.pattern
        o = self.options
        if pat.kind == "chessboard":
            nx, ny = pat.cols + 1, pat.rows + 1  # squares
            j, i = np.meshgrid(np.arange(nx), np.arange(ny))
            board = np.where((i + j) % 2 == 0, o.print_black_dn, o.print_white_dn)
            cell = pat.square_m
        elif pat.kind == "apriltag":
            d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
            marker = cv2.aruco.generateImageMarker(d, pat.tag_id, pat.tag_cells, borderBits=1)
            board = np.where(marker > 127, o.print_white_dn, o.print_black_dn)
            cell = pat.tag_size_m / pat.tag_cells
        else:
            board = np.zeros((0, 0))
            cell = 0.01
        ny, nx = board.shape
        # One ring of white margin (part of the print), then rings of bare plate (index clipping).
        g = np.full((ny + 6, nx + 6), o.plate_albedo_dn, dtype=np.float32)
        if board.size:
            g[2:-2, 2:-2] = o.print_white_dn
            g[3:-3, 3:-3] = board
        origin = np.array([-(nx + 6) * cell / 2.0, -(ny + 6) * cell / 2.0])
        return g, float(cell), origin

    # -- per-frame ------------------------------------------------------------------------------
    def _mask_indices(self, pts_cam: np.ndarray, halfwidth_px: float, closed: bool) -> np.ndarray:
        """Flat indices of the pixels within ``halfwidth_px`` of the distorted image of the polyline
        (closed: the filled polygon) through ``pts_cam`` (m, 3) camera-frame points (all z > 0)."""
        H, W = self.shape
        px = self.model.project(pts_cam)
        if not np.all(np.isfinite(px)):
            return np.zeros(0, dtype=np.intp)
        hw = min(int(np.ceil(halfwidth_px)), max(H, W))
        x0 = max(int(np.floor(px[:, 0].min())) - hw, 0)
        x1 = min(int(np.ceil(px[:, 0].max())) + hw, W - 1)
        y0 = max(int(np.floor(px[:, 1].min())) - hw, 0)
        y1 = min(int(np.ceil(px[:, 1].max())) + hw, H - 1)
        if x1 < x0 or y1 < y0:
            return np.zeros(0, dtype=np.intp)
        mask = np.zeros((y1 - y0 + 1, x1 - x0 + 1), dtype=np.uint8)
        shift = 4
        pts = np.round((px - [x0, y0]) * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
        if closed:
            cv2.fillPoly(mask, [pts], 1, lineType=cv2.LINE_8, shift=shift)
        cv2.polylines(mask, [pts], closed, 1, thickness=2 * hw + 1, lineType=cv2.LINE_8, shift=shift)
        rr, cc = np.nonzero(mask)
        if rr.size:
            self._touched.append((y0, y1, x0, x1))  # the box the lens blur must cover
        return np.asarray((rr + y0) * W + (cc + x0), dtype=np.intp)

    def _line_distance(
        self, n: np.ndarray, idx: np.ndarray, x: np.ndarray, y: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Signed pixel distance (> 0 on the side where n·(x, y, 1) < 0) of the pixels to the image of
        the plane with normal ``n`` (3,), and the |components| of its pixel-space normal."""
        n = n.astype(np.float32)
        f = n[0] * x + n[1] * y + n[2]
        if self.model.has_distortion:
            gu = n[0] * self._jxu[idx] + n[1] * self._jyu[idx]
            gv = n[0] * self._jxv[idx] + n[1] * self._jyv[idx]
        else:
            gu = np.float32(n[0] * self._jxu + n[1] * self._jyu)
            gv = np.float32(n[0] * self._jxv + n[1] * self._jyv)
        g = np.sqrt(gu * gu + gv * gv) + np.float32(1e-20)
        return -f / g, np.abs(gu) / g, np.abs(gv) / g

    def _shade(self, normal_dot_light: np.ndarray, albedo: float) -> np.ndarray:
        """Lambert + ambient: albedo·(ambient + (1 − ambient)·clip(N·L, 0, 1)) → new float32 array, DN."""
        a = self.options.ambient
        ndl = _clamp(normal_dot_light, np.float32(0.0), np.float32(1.0))
        ndl *= np.float32(albedo * (1.0 - a))
        ndl += np.float32(albedo * a)
        return np.asarray(ndl, dtype=np.float32)

    def _span_grid(
        self, cons: list[tuple[float, float, float]], v_lo: float, v_hi: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, bool] | None:
        """The pixels (u, v) with e0·u + e1·v + c ≥ 0 for every (e0, e1, c) of ``cons``, rows
        ``v_lo``..``v_hi`` (a convex region, one span per image row), as a sheared grid: row j of the
        grid is image row v[j], pixels u0[j] … u0[j] + K − 1 with K the longest span, so that every span
        lies in its grid row, a per-pixel affine quantity is one broadcast (no mask, no np.repeat) and
        the composite's gathers and scatters run along image rows. The grid's extra pixels lie outside
        the region: the caller's coverage must be exactly 0 there (constraints grown by more than the
        box filter's reach). Returns (flat index of every grid row's first pixel (n,) intp, v (n,)
        float64, u0 (n,) float64, the span lengths (n,) float32, K, whether some window had to start
        before its span (at the image's right border)) or None (undistorted camera only). Compiled
        (:func:`_span_rows`) but for the reference path."""
        H, W = self.shape
        v0, v1 = max(math.ceil(v_lo), 0), min(math.floor(v_hi), H - 1)
        if v1 < v0:
            return None
        C = np.asarray(cons, dtype=np.float64)  # (k, 3)
        if self._reference_kernels:
            rows = np.arange(v0, v1 + 1, dtype=np.float64)
            f = C[:, 1:2] * rows
            f += C[:, 2:3]  # e1·v + c per constraint and row: the span is e0·u ≥ −f
            e0 = C[:, 0].tolist()
            pos = [i for i, e in enumerate(e0) if e > 1e-12]
            neg = [i for i, e in enumerate(e0) if e < -1e-12]
            # On v alone: empties the rows it excludes.
            flat = [i for i, e in enumerate(e0) if abs(e) <= 1e-12]
            lo = np.maximum((f[pos] / -C[pos, :1]).max(axis=0), 0.0) if pos else np.zeros_like(rows)
            hi = np.full_like(rows, W - 1.0)
            if neg:
                hi = np.minimum((f[neg] / -C[neg, :1]).min(axis=0), W - 1.0)
            if flat:
                hi[(f[flat] < 0).any(axis=0)] = -1.0
        else:
            ok, row_start, rows, u0, count32, K, clipped, *box = _kernel("span")(C, v0, v1, W)
            if not ok:
                return None
            self._touched.append(tuple(box))
            return row_start, rows, u0, count32, K, clipped
        ulo = np.ceil(lo)
        uhi = np.floor(hi)
        nz = np.flatnonzero(uhi >= ulo)
        if nz.size == 0:
            return None
        i0, i1 = int(nz[0]), int(nz[-1]) + 1  # a convex region: no empty row in between
        rows, ulo, uhi = rows[i0:i1], ulo[i0:i1], uhi[i0:i1]
        count = uhi - ulo
        count += 1.0
        K = int(count.max())
        u_max = float(ulo.max())
        clipped = u_max > W - K  # some window must start before its span (the image's right border)
        u0 = np.minimum(ulo, float(W - K)) if clipped else ulo
        u_lo = min(float(ulo.min()), float(W - K))
        self._touched.append((int(rows[0]), int(rows[-1]), int(u_lo), int(min(u_max, W - K)) + K - 1))
        start = rows * W
        start += u0
        return start.astype(np.intp), rows, u0, count.astype(np.float32), K, clipped

    def _plane_line_px(self, n: np.ndarray | tuple[float, float, float]) -> tuple[float, float, float]:
        """(a, b, c) of the signed pixel distance a·u + b·v + c (> 0 where n·(x, y, 1) < 0) to the image
        line of the plane through the camera centre with normal ``n`` (3,) — undistorted camera."""
        k00, k01, k02, k11, k12 = self._k_inv
        n0, n1, n2 = float(n[0]), float(n[1]), float(n[2])
        A = n0 * k00
        B = n0 * k01 + n1 * k11
        C = n0 * k02 + n1 * k12 + n2
        g = math.hypot(A, B) + 1e-300
        return -A / g, -B / g, -C / g

    def _affine_px(
        self, n: np.ndarray | tuple[float, float, float], scale: float
    ) -> tuple[float, float, float]:
        """(a, b, c) with a·u + b·v + c = scale·(n·(x, y, 1)) for an undistorted camera (x, y: the
        pixel's normalized coordinates), so that every plane-through-the-centre quantity is affine."""
        k00, k01, k02, k11, k12 = self._k_inv
        n0, n1, n2 = float(n[0]), float(n[1]), float(n[2])
        return (scale * n0 * k00, scale * (n0 * k01 + n1 * k11), scale * (n0 * k02 + n1 * k12 + n2))

    def _draw_leg_undistorted(
        self,
        P0: np.ndarray,
        P1: np.ndarray,
        n: np.ndarray,
        h_unit: np.ndarray,
        hn: float,
        color: np.ndarray,
        inv_depth: np.ndarray,
    ) -> bool:
        """The leg P0→P1 (camera frame, limb normals ``n`` (2, 3)) on an undistorted camera: its pixels
        as exact row spans, and every per-pixel quantity an affine function of the pixel (u, v) or a
        ratio of two — the limb distances (straight limb lines), the end lines, the inverse depth of the
        plane through the axis facing the camera. False when an end hugs the near plane (the caller
        then draws it by the general path)."""
        R = self.radius_m
        # Set-up in plain floats (numpy's per-call cost dominates on 3-vectors).
        ax, ay, az = P0.tolist()
        bx, by, bz = P1.tolist()
        dx, dy, dz = bx - ax, by - ay, bz - az
        L = math.sqrt(dx * dx + dy * dy + dz * dz)
        ux, uy, uz = dx / L, dy / L, dz / L
        u = np.array([ux, uy, uz])
        l1 = self._plane_line_px(n[0])
        l2 = self._plane_line_px(n[1])
        grow = 1.0  # the box filter reaches ≤ 0.71 px past a line
        cons = [(l1[0], l1[1], l1[2] + grow), (l2[0], l2[1], l2[2] + grow)]
        # The ends: lines through the images of P0 and P1, images of the planes through the camera
        # centre most across the axis; inside towards the other end; a 1 px coverage ramp.
        ends = []
        for (pax, pay, paz), (pbx, pby, pbz) in (((ax, ay, az), (bx, by, bz)), ((bx, by, bz), (ax, ay, az))):
            pn = math.sqrt(pax * pax + pay * pay + paz * paz)
            qx, qy, qz = pax / pn, pay / pn, paz / pn
            up = ux * qx + uy * qy + uz * qz
            nc = (up * qx - ux, up * qy - uy, up * qz - uz)
            if math.sqrt(nc[0] ** 2 + nc[1] ** 2 + nc[2] ** 2) < 1e-9:
                continue  # seen end-on
            if nc[0] * pbx + nc[1] * pby + nc[2] * pbz > 0:
                nc = (-nc[0], -nc[1], -nc[2])
            e = self._plane_line_px(nc)
            ends.append(e)
            cons.append((e[0], e[1], e[2] + grow))
        # Rows: the projection of the prism over the squares circumscribing the end discs.
        ex, ey, ez = (0.0, uz, -uy) if abs(ux) < 0.9 else (-uz, 0.0, ux)  # u × x̂ or u × ŷ
        en = math.sqrt(ex * ex + ey * ey + ez * ez)
        ex, ey, ez = ex / en, ey / en, ez / en
        fy, fz = uz * ex - ux * ez, ux * ey - uy * ex  # (u × e)_y, _z
        fyv, cyv = self.model.K[1, 1], self.model.K[1, 2]
        v_lo, v_hi = math.inf, -math.inf
        for py_, pz_ in ((ay, az), (by, bz)):
            for sa, sb in ((R, R), (R, -R), (-R, R), (-R, -R)):
                cz = pz_ + sa * ez + sb * fz
                if cz <= 1e-3:
                    return False
                v = fyv * (py_ + sa * ey + sb * fy) / cz + cyv
                v_lo, v_hi = min(v_lo, v), max(v_hi, v)
        grid = self._span_grid(cons, v_lo - grow, v_hi + grow)
        if grid is None:
            return True
        row_start, v_rows, u_first, count, Kg, clipped = grid
        ng = len(row_start)
        self._grids[len(self._touched) - 1] = (row_start, Kg)  # the pixels drawn (see _restore)
        # The limb on the left of every span (inside towards +u) and the one on its right.
        left, right = (l1, l2) if l1[0] > 0 else (l2, l1)
        # A limb's factor differs from 1 only where its distance is below the box filter's reach
        # (a + b)/2 ≤ 0.71 px; the span starts (ends) where the left (right) limb's distance is ≥ −1 px
        # (the grown constraint), and it grows by |a| per pixel along the span: so the left factor
        # lives in the first ⌈1.71/|a|⌉ pixels of every span and the right one in the last as many.
        kb_l = math.ceil(1.71 / max(left[0], 1e-6))
        kb_r = math.ceil(1.71 / max(-right[0], 1e-6))
        banded = (
            not clipped
            and left[0] >= _BAND_MIN_SLOPE
            and right[0] <= -_BAND_MIN_SLOPE
            and Kg > max(kb_l, kb_r)
        )
        # Every per-pixel quantity is affine, a·u + b·v + c = a·k + (a·u0 + b·v + c) down a grid column:
        # the per-column parts of all of them in one product, then one broadcast add.
        w = _cross3(u, h_unit)  # D/‖D‖: from the camera to the axis' closest point
        cos_t = math.sqrt(max(1.0 - (R / hn) ** 2, 0.0))
        far = (0.0, 0.0, 10.0)  # a missing end (seen end-on): no ramp
        quantities = [
            *((a, b, c + 0.5) for a, b, c in ends),
            *([far] * (2 - len(ends))),
            self._affine_px(w, 1.0 / float(w @ P0)),  # 1/z of the plane through the axis facing the camera
            tuple(cos_t * (q2 - q1) for q1, q2 in zip(l1, l2)),  # (d² − d¹)·cosθ
            tuple(q1 + q2 for q1, q2 in zip(l1, l2)),  # d¹ + d²
        ]
        if not banded:
            quantities += [l1, l2]
        M = np.empty((3, ng))  # (3, n): (u0, v, 1) of every grid row
        M[0] = u_first
        M[1] = v_rows
        M[2] = 1.0
        qa = np.asarray(quantities)
        if banded:
            lines = np.array([left] * kb_l + [right] * kb_r)  # (kb_l + kb_r, 3)
            # (n, kb_l + kb_r): the band lines at k = 0 (C order: the kernel is compiled for it).
            band_base = np.ascontiguousarray((lines @ M).T, dtype=np.float32)
            lines32 = lines.astype(np.float32)
        else:
            band_base = lines32 = np.zeros((0, 3), np.float32)
        r0, r1, c0, c1 = self._touched[-1]  # this leg's box (from _span_grid)
        first = not any(a <= r1 and r0 <= b and c <= c1 and c0 <= d for a, b, c, d in self._touched[:-1])
        a = self.options.ambient
        albedo = self.options.leg_albedo_dn
        shading = np.array(
            [-w @ self._light, -h_unit @ self._light, albedo * (1.0 - a), albedo * a], dtype=np.float32
        )
        args = (
            color,
            inv_depth,
            row_start,
            count,
            Kg,
            qa[:, 0].astype(np.float32),
            (qa @ M).astype(np.float32),  # (q, n): every quantity at k = 0 (the matmul as before)
            kb_l if banded else 0,
            band_base,
            lines32,
            np.array([abs(l1[0]), abs(l1[1]), abs(l2[0]), abs(l2[1])], dtype=np.float32),
            shading,
            first,
        )
        leg_pixels: Any = _leg_pixels_reference if self._reference_kernels else _kernel("leg")
        leg_pixels(*args)
        return True

    def _leg_params(self) -> np.ndarray:
        """The compiled leg kernel's parameters (20,) float64 (see :func:`_draw_leg_compiled`), made once;
        the band's minimum slope read per frame (the tests change it)."""
        if self._leg_prm is None:
            o = self.options
            self._leg_prm = np.array(
                [
                    self.radius_m,
                    *self._frustum,
                    *self._k_inv,
                    self.model.K[1, 1],
                    self.model.K[1, 2],
                    *self.shape,
                    *self._light,
                    o.ambient,
                    o.leg_albedo_dn,
                    0.0,
                ]
            )
        self._leg_prm[19] = _BAND_MIN_SLOPE
        return self._leg_prm

    def _draw_fast(
        self,
        seg: np.ndarray,
        order: list[int],
        cam_T_pattern: np.ndarray,
        color: np.ndarray,
        inv_depth: np.ndarray,
    ) -> None:
        """The frame on an undistorted camera, mostly in one compiled call (:func:`_draw_frame_compiled`):
        the reset of what the last frame drew, then the legs ``seg`` (n, 2, 3) (camera frame) and the
        plate (index −1) in ``order`` — the plate's print warped first (it reads no buffer) — with the
        general paths, in the same order, where a leg hugs the near plane or the plate outline has a
        sharp corner. Records the boxes in ``_touched`` and the leg grids in ``_frame_grids``."""
        old_boxes = np.array(self._dirty, dtype=np.int64).reshape(-1, 4)
        old_grids = self._dirty_grids
        self._dirty = []
        self._dirty_grids = _NO_GRIDS
        legs = [i for i in order if i >= 0]
        plate_pos = order.index(-1)  # the legs drawn before the plate
        plate = self._draw_plate(cam_T_pattern, color, inv_depth, defer=True)
        if plate is None:
            plate_pos = -1
            plate = self._no_plate
        segs = seg[legs]  # (n, 2, 3) float64, C order: drawing order
        prm = self._leg_params()
        bg = self._background_raw.reshape(-1)
        start = 0
        while True:
            stop, why, boxes, grid, rows, lens, Ks = _kernel("frame")(
                color,
                inv_depth,
                bg,
                *old_grids,
                old_boxes,
                segs,
                prm,
                self._touched_array(),
                start,
                plate_pos,
                plate.box,
                plate.V,
                plate.px,
                self._k_inv_arr,
                plate.albedo,
                plate.light,
                plate.iz_abc,
            )
            old_grids, old_boxes = _NO_GRIDS, old_boxes[:0]  # reset once
            n0 = len(self._touched)
            self._touched.extend(boxes.tolist())
            if len(lens):
                self._frame_grids.append((rows, lens, Ks))
                self._grid_boxes.extend(n0 + j for j, g in enumerate(grid.tolist()) if g >= 0)
            if why == 0:
                return
            if why == 1:  # an end hugs the near plane: the general path
                self._draw_leg(segs[stop, 0], segs[stop, 1], color, inv_depth)
                start = stop + 1
            else:  # a sharp corner: the dense outline coverage
                self._touched.append(tuple(plate.box.tolist()))
                self._draw_plate_prepared(plate, color, inv_depth, banded=False)
                plate_pos, start = -1, stop

    def _touched_array(self) -> np.ndarray:
        """The boxes drawn so far in this frame (``_touched``) as an (m, 4) int64 C-contiguous array — a
        view of a buffer kept up to date incrementally: ``_touched`` only grows within a frame (a new
        list each frame), and ``np.array`` of the whole list before every leg cost ≈ 3 µs a leg."""
        touched, n = self._touched, len(self._touched)
        if self._touched_src is not touched:
            self._touched_src, self._touched_n = touched, 0
        if self._touched_buf.shape[0] < n:
            grown = np.zeros((2 * n, 4), np.int64)
            grown[: self._touched_n] = self._touched_buf[: self._touched_n]
            self._touched_buf = grown
        buf = self._touched_buf
        for i in range(self._touched_n, n):
            buf[i] = touched[i]
        self._touched_n = n
        return buf[:n]

    def _draw_leg(self, P0: np.ndarray, P1: np.ndarray, color: np.ndarray, inv_depth: np.ndarray) -> None:
        R = self.radius_m
        clipped = self._clip_to_frustum(P0, P1, R)
        if clipped is None:
            return
        P0, P1 = clipped
        d = P1 - P0
        # Scalar set-up in plain floats: numpy's per-call cost dominates on 3-vectors.
        dx, dy, dz = float(d[0]), float(d[1]), float(d[2])
        L = math.sqrt(dx * dx + dy * dy + dz * dz)
        if L < 1e-9:
            return
        ux, uy, uz = dx / L, dy / L, dz / L
        px_, py_, pz_ = float(P0[0]), float(P0[1]), float(P0[2])
        hx, hy, hz = py_ * uz - pz_ * uy, pz_ * ux - px_ * uz, px_ * uy - py_ * ux
        hn = math.sqrt(hx * hx + hy * hy + hz * hz)
        if hn <= R * 1.0001:
            return  # the camera is inside the cylinder: no limbs, nothing sensible to draw
        u = np.array([ux, uy, uz])
        h = np.array([hx, hy, hz])
        n = _limb_pair(ux, uy, uz, hx / hn, hy / hn, hz / hn, R / hn)  # paper 003 eqs 6–7, (2, 3)
        if not self.model.has_distortion and self._draw_leg_undistorted(
            P0, P1, n, h / hn, hn, color, inv_depth
        ):
            return
        # Conservative mask: the outline of the silhouette (the two limb lines, the axis extended by R
        # past each end for the caps), sampled so that distortion bends it, grown by 2 px.
        lam = np.linspace(-R / L, 1.0 + R / L, 9)[:, None]
        side0 = P0 + R * n[0] + lam * d
        side1 = P0 + R * n[1] + lam * d
        outline = np.concatenate([side0, side1[::-1]])
        if np.any(outline[:, 2] <= 1e-3):
            outline = np.concatenate([P0 + lam.clip(0, 1) * d])  # hugging the near plane: axis only
            idx = self._mask_indices(outline, self.model.fx * R / 0.02 + 2.0, closed=False)
        else:
            idx = self._mask_indices(outline, 2.0, closed=True)
        if idx.size == 0:
            return
        x, y = self._x[idx], self._y[idx]
        d1, ca1, cb1 = self._line_distance(n[0], idx, x, y)
        d2, ca2, cb2 = self._line_distance(n[1], idx, x, y)
        cov = _box_coverage(d1, ca1, cb1)
        cov *= _box_coverage(d2, ca2, cb2)
        # Depth: the ray r = (x, y, 1)'s closest approach to the axis (t = depth z; within R of the
        # surface, which is all the z-buffer needs), and the axial coordinate s there.
        up = np.float32(u @ P0)
        ru = np.float32(ux) * x + np.float32(uy) * y + np.float32(uz)
        rr = x * x + y * y + np.float32(1.0)
        rp = np.float32(px_) * x + np.float32(py_) * y + np.float32(pz_)
        t = (rp - ru * up) / np.maximum(rr - ru * ru, np.float32(1e-12))
        s = t * ru - up
        # End caps: coverage along the axis with about a pixel of ramp, only near the two ends.
        end_px = self._axial_m_per_px(P0, u, L)
        near_end = np.flatnonzero((s < 2.0 * end_px) | (s > L - 2.0 * end_px))
        if near_end.size:
            sn, tn = s[near_end], t[near_end]
            ds = (
                tn
                / np.float32(self.model.fx)
                / np.maximum(
                    np.sqrt(np.maximum(1.0 - ru[near_end] ** 2 / rr[near_end], 0.0)), np.float32(0.2)
                )
            )
            cov[near_end] *= np.clip(sn / ds + 0.5, 0.0, 1.0) * np.clip(
                (np.float32(L) - sn) / ds + 0.5, 0.0, 1.0
            )
        # Shading: the surface normal from the lateral position between the two limbs (paper 003
        # eqs 6–7: at limb j the normal is n^j; at the middle it points at the camera, −D/‖D‖), Lambert.
        h_unit = h / hn  # hn = ‖h‖ > R from the set-up above
        w = _cross3(u, h_unit)  # D/‖D‖: from the camera to the axis' closest point
        cos_t = math.sqrt(max(1.0 - (R / hn) ** 2, 0.0))
        lat = (d2 - d1) / np.maximum(d1 + d2, np.float32(1e-3)) * np.float32(cos_t)  # sin ψ, + towards limb 1
        lat = np.clip(lat, -1.0, 1.0)
        lt = self._light
        shade = self._shade(
            np.sqrt(1.0 - lat * lat) * np.float32(-w @ lt) + lat * np.float32(-h_unit @ lt),
            self.options.leg_albedo_dn,
        )
        # Inverse depth for the z-buffer; where t ≤ 0 (behind the camera) it stays ≤ 0: never in front.
        self._composite(idx, cov, shade, np.divide(np.float32(1.0), t), color, inv_depth)

    def _axial_m_per_px(self, P0: np.ndarray, u: np.ndarray, L: float) -> float:
        """An upper bound of the axial length (m) one pixel spans near the ends of the axis P0 + s u."""
        worst = 0.0
        for P in (P0, P0 + L * u):
            dist = _norm3(P)
            sin_a = _norm3(_cross3(P / max(dist, 1e-9), u))
            worst = max(worst, dist / self.model.fx / max(sin_a, 0.2))
        return 2.0 * worst

    def _clip_to_frustum(
        self, P0: np.ndarray, P1: np.ndarray, pad_m: float
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """The part of segment P0→P1 (camera frame) inside the view frustum grown by ``pad_m`` and 10 %
        (Liang–Barsky on 5 planes), or None. Keeps the projections of what is drawn finite and inside
        the domain where the distortion model is meaningful."""
        x0, x1, y0, y1 = self._frustum
        p0x, p0y, p0z = P0.tolist()
        dx, dy, dz = (P1 - P0).tolist()
        t_lo, t_hi = 0.0, 1.0
        # Half-spaces a·P + off ≥ 0: four side planes through the camera centre, and z ≥ 2 cm
        # (plain floats: numpy's per-call cost dominates on 3-vectors).
        for (px_, py_, pz_), off in (
            ((1.0, 0.0, -x0), pad_m),
            ((-1.0, 0.0, x1), pad_m),
            ((0.0, 1.0, -y0), pad_m),
            ((0.0, -1.0, y1), pad_m),
            ((0.0, 0.0, 1.0), -0.02),
        ):
            f0 = px_ * p0x + py_ * p0y + pz_ * p0z + off
            fd = px_ * dx + py_ * dy + pz_ * dz
            if abs(fd) < 1e-15:
                if f0 < 0:
                    return None
                continue
            t = -f0 / fd
            if fd > 0:
                t_lo = max(t_lo, t)
            else:
                t_hi = min(t_hi, t)
            if t_hi <= t_lo:
                return None
        d = P1 - P0
        return P0 + t_lo * d, P0 + t_hi * d

    def _composite(
        self,
        idx: np.ndarray,
        cov: np.ndarray,
        value: np.ndarray,
        iz: np.ndarray,
        color: np.ndarray,
        inv_depth: np.ndarray,
        *,
        first_in_box: bool = False,
    ) -> None:
        """Over-composite ``value`` with coverage ``cov`` at the flat pixel indices ``idx`` where the
        surface (inverse depth ``iz``, 1/m) is in front of the z-buffer ``inv_depth`` (inverse depths, 0:
        empty); a pixel it covers at least half takes that surface's inverse depth. All arrays of
        ``idx``'s shape; ``cov`` and ``value`` are consumed. ``first_in_box``: nothing was drawn in this
        frame where ``idx`` points (the z-buffer is 0 there), so the depth test is skipped."""
        old = color[idx]
        if first_in_box:
            cov *= iz > 0  # in front of the camera
            dz = None
        else:
            dz = inv_depth[idx]
            cov *= iz > dz  # in front only (iz ≤ 0: behind the camera, never)
        value -= old
        value *= cov
        value += old
        color[idx] = value
        # cov ≥ ½ implies in front (iz > dz): the new value is max(dz, iz) there, dz elsewhere.
        taken = iz * (cov >= 0.5)
        inv_depth[idx] = taken if dz is None else np.maximum(dz, taken)

    def _print_texture(
        self, texels_per_cell: float, box_cells: tuple[float, float]
    ) -> tuple[np.ndarray, int]:
        """The print as a texture for :meth:`_draw_plate_undistorted`: k texels per cell (k ≈
        ``texels_per_cell`` quantized in 10 % steps), box-filtered over ``box_cells`` (the pixel's
        footprint along the plate's x and y, in cells, as the general path's footprint) with fractional
        box kernels — the pixel's own box filter, done once per scale (cached) instead of per pixel.
        Returns (texture, k)."""
        g = self._grid
        ny, nx = g.shape
        k = round(1.1 ** round(math.log(max(texels_per_cell, 1.0)) / math.log(1.1)))
        # (np.clip's values, with plain min/max: np.clip costs µs a call on a scalar.)
        k = int(min(max(k, 1), max(1, 3000 // max(nx, ny))))  # at most ~3000 texels across
        # The footprint in texels, in quarter-texel steps (at most one cell, as the general path).
        wx, wy = (round(4.0 * min(max(float(b), 1e-3), 1.0) * k) / 4.0 for b in box_cells)
        key = (k, wx, wy)
        tex = self._tex_cache.get(key)
        if tex is None:
            tex = np.repeat(np.repeat(g, k, axis=0), k, axis=1)
            tex = cv2.sepFilter2D(tex, -1, _box_kernel(wx), _box_kernel(wy), borderType=cv2.BORDER_REPLICATE)
            if len(self._tex_cache) >= _TEX_CACHE:
                self._tex_cache.pop(next(iter(self._tex_cache)))
            self._tex_cache[key] = tex
        return tex, k

    def _plate_setup(
        self, Rm: np.ndarray, O: np.ndarray, V: np.ndarray, NO: float | None = None
    ) -> _Plate | None:
        """The plate on an undistorted camera, dense over its bounding box, up to its composite (which
        :meth:`_draw_plate_prepared` does; nothing here reads or writes a buffer): its box, the print by
        one ``cv2.warpPerspective`` of the cached prefiltered texture (the plane → image map is a
        homography), its shading, the exact depth of the plane (1/z affine in the pixel); the coverage
        of its outline (from the signed distance to its nearest edge, affine per edge) is the
        composite's. ``V`` (m, 3): the outline in the camera frame; ``NO``: N·O (the plate normal's dot
        product with its origin), when the caller has it. None: the box is outside the image.
        (``cv2.fillConvexPoly`` with LINE_AA was tried for the outline: it grows the polygon by about
        half a pixel, 45 DN steps along the outline against the exact path.)"""
        H, W = self.shape
        h = V @ self.model.K.T  # the pinhole projection (all z > 0: checked by the caller)
        px = h[:, :2] / h[:, 2:]
        # The box of the image outline: min/max over a handful of vertices in plain floats (exact, as
        # numpy's reductions; those cost µs a call).
        pu, pv = px[:, 0].tolist(), px[:, 1].tolist()
        lo_u, lo_v, hi_u, hi_v = min(pu), min(pv), max(pu), max(pv)
        u0 = max(math.floor(lo_u) - 1, 0)
        u1 = min(math.ceil(hi_u) + 1, W - 1)
        v0 = max(math.floor(lo_v) - 1, 0)
        v1 = min(math.ceil(hi_v) + 1, H - 1)
        if u1 < u0 or v1 < v0:
            return None
        tw, th = u1 - u0 + 1, v1 - v0 + 1
        N = Rm[:, 2]
        if NO is None:
            NO = float(N @ O)
        # Box pixel (i, j) → ray r = K⁻¹(u0 + i, v0 + j, 1) → plane point t·r, t = N·O / N·r → pattern
        # (x, y) = Rᵀ(t r − O): homogeneous rows (N·O) Rᵀ − (RᵀO) Nᵀ over Nᵀ.
        RtO = Rm.T @ O
        # Rows (N·O) Rᵀ[:2] − (RᵀO)[:2] Nᵀ, then Nᵀ (np.vstack's values): one product per term and one
        # difference per entry, as numpy's elementwise arrays computed them, in plain floats.
        r_rows, (t0, t1, _), n_row = Rm.T.tolist(), RtO.tolist(), N.tolist()
        Hq = np.array(
            [
                [NO * r - t0 * n for r, n in zip(r_rows[0], n_row)],
                [NO * r - t1 * n for r, n in zip(r_rows[1], n_row)],
                n_row,
            ]
        )
        shift = self._plate_shift  # the box's offset (u0, v0) as a translation (3, 3)
        shift[0, 2], shift[1, 2] = u0, v0
        Hq = Hq @ self.model.K_inv @ shift
        # The pixel's footprint on the plate at its centre (as the general path, per pixel there):
        # |∂q/∂u| + |∂q/∂v| along the plate's x and y, from the homography, m.
        cell = self._cell_m
        ho = self.model.K @ O
        pc = (float(ho[0] / ho[2]) - u0, float(ho[1] / ho[2]) - v0)
        q3 = np.array([[pc[0], pc[1], 1.0], [pc[0] + 1.0, pc[1], 1.0], [pc[0], pc[1] + 1.0, 1.0]]) @ Hq.T
        # q = q3[:, :2] / q3[:, 2:] and foot = |q1 − q0| + |q2 − q0| in plain floats (the same float64
        # operations as numpy's on these 2-vectors, without their per-call cost).
        (x0, y0, w0), (x1, y1, w1), (x2, y2, w2) = q3.tolist()
        qx0, qy0, qx1, qy1, qx2, qy2 = x0 / w0, y0 / w0, x1 / w1, y1 / w1, x2 / w2, y2 / w2
        foot = (abs(qx1 - qx0) + abs(qx2 - qx0), abs(qy1 - qy0) + abs(qy2 - qy0))
        # About 2 texels per pixel along the finer axis (the bilinear tent adds ½ px; 2, 4 and 8
        # texels/px give the same solvePnP errors over 12 poses as the per-pixel path, 2 the smallest).
        tex, k = self._print_texture(2.0 * cell / max(min(foot), 1e-9), (foot[0] / cell, foot[1] / cell))
        tau = cell / k
        ox, oy = float(self._grid_origin[0]), float(self._grid_origin[1])
        to_tex = np.array(
            [[1.0 / tau, 0.0, -ox / tau - 0.5], [0.0, 1.0 / tau, -oy / tau - 0.5], [0.0, 0.0, 1.0]]
        )
        albedo: np.ndarray = cv2.warpPerspective(
            tex,
            to_tex @ Hq,
            (tw, th),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=float(self.options.plate_albedo_dn),
        )
        # _shade of one value, in numpy float32 scalars (the same float32 operations as its arrays').
        amb = self.options.ambient
        ndl = min(max(np.float32(float(-N @ self._light)), np.float32(0.0)), np.float32(1.0))
        light = float(ndl * np.float32(1.0 - amb) + np.float32(amb))
        # 1/z = N·r / N·O, affine in the pixel.
        a, b, c = self._affine_px(N, 1.0 / NO)
        box = np.array([v0, v1, u0, u1], dtype=np.int64)
        return _Plate(box, V, px, albedo, light, np.array([a, b, c], dtype=np.float32), (a, b, c))

    def _draw_plate_prepared(
        self, plate: _Plate, color: np.ndarray, inv_depth: np.ndarray, banded: bool = True
    ) -> None:
        """The composite of the plate set up by :meth:`_plate_setup` (its box already in ``_touched``):
        compiled, the edge lines, the outline's coverage and the composite in one pass
        (:func:`_plate_draw`; ``banded`` False: known to fail, a sharp corner), else the dense
        coverage (:meth:`_plate_coverage`) and the compiled composite; the numpy/OpenCV path for the
        reference renderer."""
        H, W = self.shape
        v0, v1, u0, u1 = (int(x) for x in plate.box)
        V, px, albedo, light, iz_abc = plate.V, plate.px, plate.albedo, plate.light, plate.iz_abc
        a, b, c = plate.abc
        # The edge lines, the coverage and the composite in one compiled pass (no band, no fill: see
        # _plate_draw); a sharp corner takes the dense path below.
        if (
            not self._reference_kernels
            and banded
            and _kernel("plate_draw")(
                color, inv_depth, W, u0, v0, V, px, self._k_inv_arr, albedo, light, iz_abc
            )
        ):
            return
        th, tw = albedo.shape
        cov = self._plate_coverage(V, px, u0, v0, th, tw)
        if not self._reference_kernels:
            _kernel("plate")(color, inv_depth, W, u0, v0, cov, albedo, light, iz_abc)
            return
        ct = color.reshape(H, W)[v0 : v1 + 1, u0 : u1 + 1]
        zt = inv_depth.reshape(H, W)[v0 : v1 + 1, u0 : u1 + 1]
        iz = np.add(
            (np.float32(a) * np.arange(u0, u1 + 1, dtype=np.float32))[None, :],
            (np.float32(c) + np.float32(b) * np.arange(v0, v1 + 1, dtype=np.float32))[:, None],
        )
        cov *= np.greater(iz, zt)  # in front only (iz > 0 wherever the plate covers: it faces the camera)
        # ct += cov·(light·albedo − ct), the z-buffer takes the plate where it covers at least half —
        # OpenCV's loops on the box's strided view (numpy's are 3× slower there; copyto/where 20×).
        part = cv2.multiply(cv2.addWeighted(albedo, light, ct, -1.0, 0.0), cov)
        cv2.add(ct, part, dst=ct)
        cv2.copyTo(iz, np.greater_equal(cov, np.float32(0.5)).view(np.uint8), zt)

    def _plate_coverage(
        self, V: np.ndarray, px: np.ndarray, u0: int, v0: int, th: int, tw: int
    ) -> np.ndarray:
        """Coverage (th, tw) float32 of the plate outline over the box at (u0, v0): the signed distance to
        the nearest edge + ½, clipped to [0, 1] (the edges are planes through the camera centre: affine
        in the pixel; a 1 px ramp, the box filter of an axis-aligned edge, symmetric for any: the outline
        stays where the geometry puts it). ``V`` (m, 3): the outline, camera frame; ``px`` (m, 2): its
        image. The distance is evaluated only in a band of ±``_PLATE_BAND_PX`` px around the outline
        (cv2.polylines); inside it the coverage is 1 (cv2.fillConvexPoly), outside 0. Exact where every
        corner of the image outline is wider than 2·asin(1 / (2·band)) (24° for the 2.5 px band; the
        narrower case evaluates the whole box)."""
        lines, sharp = self._plate_lines(V, px)
        if sharp:
            # A sharp or degenerate corner: the dense evaluation over the box.
            cu = np.arange(u0, u0 + tw, dtype=np.float32)
            cv_ = np.arange(v0, v0 + th, dtype=np.float32)
            cov = np.full((th, tw), np.inf, np.float32)
            for la, lb, lc in lines:
                de = (np.float32(la) * cu)[None, :] + (np.float32(lc) + np.float32(lb) * cv_)[:, None]
                np.minimum(cov, de, out=cov)
            return np.clip(cov, 0.0, 1.0, out=cov)
        pts = np.round((px - [u0, v0]) * 16.0).astype(np.int32)
        cov = np.zeros((th, tw), np.float32)
        cv2.fillConvexPoly(cov, pts, 1.0, lineType=cv2.LINE_8, shift=4)
        band = np.zeros((th, tw), np.uint8)
        cv2.polylines(band, [pts], True, 1, thickness=2 * _PLATE_BAND_PX + 1, lineType=cv2.LINE_8, shift=4)
        nz = cv2.findNonZero(band)
        if nz is not None:
            q = nz.reshape(-1, 2)
            # Signed distances to every edge line + ½, (m, n), the box offset folded into the constants
            # (the minimum over the outer axis: numpy reduces a short inner axis 10× slower).
            off = self._plate_line_offsets(lines, u0, v0)
            de = lines[:, :2].astype(np.float32) @ q.T.astype(np.float32)
            de += off.astype(np.float32)[:, None]
            cov.reshape(-1)[q[:, 1] * tw + q[:, 0]] = _clamp(de.min(axis=0), 0.0, 1.0)
        return cov

    @staticmethod
    def _plate_line_offsets(lines: np.ndarray, u0: int, v0: int) -> np.ndarray:
        """(m,) float64 the constants of the edge lines ``lines`` (m, 3) in the coordinates of the box
        at image pixel (u0, v0)."""
        return np.asarray(lines[:, 2] + lines[:, 0] * u0 + lines[:, 1] * v0)

    def _plate_lines(self, V: np.ndarray, px: np.ndarray) -> tuple[np.ndarray, bool]:
        """The plate outline's edge lines (m, 3) float64, a·u + b·v + c = signed distance + ½ (> 0
        inside, image pixels), from ``V`` (m, 3) the outline in the camera frame and ``px`` (m, 2) its
        image; and whether a corner of the image outline is narrower than 30° (or an edge shorter
        than 1 px)."""
        m = len(V)
        centre = V.mean(axis=0)
        lines = np.empty((m, 3))
        for i in range(m):
            ne = _cross3(V[i], V[(i + 1) % m])
            if float(ne @ centre) > 0:
                ne = -ne  # inside on the negative side
            lines[i] = self._plane_line_px(ne)
        lines[:, 2] += 0.5
        # The image outline's corners (plain floats: a handful of vertices).
        pl = px.tolist()
        sharp = False
        for i in range(m):
            (x0, y0), (x1, y1), (x2, y2) = pl[i - 1], pl[i], pl[(i + 1) % m]
            ax, ay, bx, by = x0 - x1, y0 - y1, x2 - x1, y2 - y1
            la, lb = math.hypot(ax, ay), math.hypot(bx, by)
            if min(la, lb) < 1.0 or (ax * bx + ay * by) > _COS_30 * la * lb:
                sharp = True  # a corner narrower than 30°, or a degenerate edge
        return lines, sharp

    def _draw_plate(
        self, cam_T_pattern: np.ndarray, color: np.ndarray, inv_depth: np.ndarray, defer: bool = False
    ) -> _Plate | None:
        """The plate at ``cam_T_pattern``; ``defer``: set up only (:meth:`_plate_setup`, its box not
        recorded), for the frame kernel to draw → its set-up, or None (nothing to draw, or drawn)."""
        Rm, O = cam_T_pattern[:3, :3], cam_T_pattern[:3, 3]
        N = Rm[:, 2]  # plate normal (into the plate, away from the printed face)
        NO = float(N @ O)
        if NO <= 0:
            return None  # seen from behind or edge-on
        V = self._outline3 @ Rm.T + O  # (m, 3) camera frame
        if min(V[:, 2].tolist()) <= 1e-3:  # (np.any's Python-level set-up costs µs)
            return None
        # A lens with distortion renders on its undistorted canvas (see _make_canvas): never here.
        plate = self._plate_setup(Rm, O, V, NO)
        if plate is None or defer:
            return plate
        self._touched.append(tuple(plate.box.tolist()))
        self._draw_plate_prepared(plate, color, inv_depth)
        return None

    def _draw_occluder(
        self, P0: np.ndarray, P1: np.ndarray, fraction: float, color: np.ndarray, inv_depth: np.ndarray
    ) -> None:
        """A flat card in front of the middle ``fraction`` of the leg P0→P1 (camera frame), facing the camera."""
        a = P0 + (0.5 - fraction / 2) * (P1 - P0)
        b = P0 + (0.5 + fraction / 2) * (P1 - P0)
        if a[2] <= 0.05 or b[2] <= 0.05:
            return
        # The card sits at 80 % of the leg's distance; it spans the leg's width three times over.
        a, b = 0.8 * a, 0.8 * b
        dirn = b - a
        side = np.cross(dirn, (a + b) / 2)
        side *= 3.0 * 0.8 * self.radius_m / max(float(np.linalg.norm(side)), 1e-12)
        V = np.array([a - side, b - side, b + side, a + side])
        px = self.model.project(V)
        if not np.all(np.isfinite(px)):
            return
        mask = np.zeros(self.shape, dtype=np.uint8)
        cv2.fillConvexPoly(mask, np.round(px * 16).astype(np.int32), 255, lineType=cv2.LINE_AA, shift=4)
        idx = np.flatnonzero(mask)
        if idx.size:
            ys, xs = idx // self.shape[1], idx % self.shape[1]
            self._touched.append((int(ys.min()), int(ys.max()), int(xs.min()), int(xs.max())))
        cov = mask.ravel()[idx].astype(np.float32) / 255.0
        iz = np.full(idx.size, 1.0 / float(np.mean(V[:, 2])), np.float32)
        self._composite(
            idx, cov, np.full(idx.size, self.options.occluder_dn, np.float32), iz, color, inv_depth
        )

    def _make_canvas(self, seed: int) -> None:
        """A lens with distortion: an undistorted renderer (same K, a canvas grown to the undistorted
        footprint of the image) draws the scene with the fast straight-line paths, and one
        ``cv2.remap`` through the map computed here (each image pixel's undistorted position, from
        ``cv2.undistortPoints`` as the per-pixel rays) bends it, over the box that was drawn only. The
        canvas's background is this image's background undistorted, so that the remapped box joins it."""
        H, W = self.shape
        K = self.model.K
        mu = K[0, 0] * self._x + K[0, 1] * self._y + K[0, 2]
        mv = K[1, 1] * self._y + K[1, 2]
        # A canvas at most 3× the image (a wild distortion model far outside its valid domain).
        mu = np.clip(mu, -W, 2 * W)
        mv = np.clip(mv, -H, 2 * H)
        off_u, off_v = math.floor(float(mu.min())) - 2, math.floor(float(mv.min())) - 2
        Wc, Hc = math.ceil(float(mu.max())) - off_u + 3, math.ceil(float(mv.max())) - off_v + 3
        Kc = K.copy()
        Kc[0, 2] -= off_u
        Kc[1, 2] -= off_v
        model_c = CameraModel(Kc, np.zeros(5), Wc, Hc)
        self._map_u = np.asarray(mu - off_u, dtype=np.float32).reshape(H, W)
        self._map_v = np.asarray(mv - off_v, dtype=np.float32).reshape(H, W)
        canvas = Renderer(
            replace(self.setup, model=model_c),
            self.radius_m,
            self.plate_outline,
            replace(self.options, optics_blur_px=0.0, sensor_noise_dn=0.0),
            seed=seed,
        )
        # Canvas pixel → normalized (undistorted) → this camera's (distorted) pixel.
        uc, vc = np.meshgrid(np.arange(Wc, dtype=np.float64), np.arange(Hc, dtype=np.float64))
        Kci = model_c.K_inv
        xn = Kci[0, 0] * uc + Kci[0, 1] * vc + Kci[0, 2]
        yn = Kci[1, 1] * vc + Kci[1, 2]
        pd = self.model.project(np.column_stack([xn.ravel(), yn.ravel(), np.ones(xn.size)]))
        pd = np.where(np.isfinite(pd), pd, -10.0).astype(np.float32)
        canvas._background = canvas._background_raw = cv2.remap(
            self._background_raw,
            pd[:, 0].reshape(Hc, Wc),
            pd[:, 1].reshape(Hc, Wc),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        canvas._radiance = canvas._background_raw.copy()  # its drawing buffer on its new background
        self._canvas = canvas

    def _remapped_box(
        self, touched: list[tuple[int, int, int, int]], margin: int
    ) -> tuple[int, int, int, int]:
        """(r0, r1, c0, c1), half-open, of this image that the canvas boxes ``touched`` (inclusive) map
        to, grown by ``margin`` px: the distorted image of the union box's boundary, sampled."""
        assert self._canvas is not None
        H, W = self.shape
        t = np.array(touched)
        r0, r1, c0, c1 = int(t[:, 0].min()), int(t[:, 1].max()), int(t[:, 2].min()), int(t[:, 3].max())
        s = np.linspace(0.0, 1.0, 33)
        us = np.concatenate([c0 + s * (c1 - c0), np.full(33, c1), c1 - s * (c1 - c0), np.full(33, c0)])
        vs = np.concatenate([np.full(33, r0), r0 + s * (r1 - r0), np.full(33, r1), r1 - s * (r1 - r0)])
        Kci = self._canvas.model.K_inv
        pts = np.column_stack(
            [Kci[0, 0] * us + Kci[0, 1] * vs + Kci[0, 2], Kci[1, 1] * vs + Kci[1, 2], np.ones(us.size)]
        )
        pd = self.model.project(pts)
        pd = pd[np.all(np.isfinite(pd), axis=1)]
        if len(pd) == 0:
            return 0, H, 0, W
        return (
            max(math.floor(float(pd[:, 1].min())) - margin, 0),
            min(math.ceil(float(pd[:, 1].max())) + margin + 1, H),
            max(math.floor(float(pd[:, 0].min())) - margin, 0),
            min(math.ceil(float(pd[:, 0].max())) + margin + 1, W),
        )

    def _restore(self, depth: bool = False) -> np.ndarray:
        """The persistent drawing buffer (H, W) float32 DN — the unblurred scene — reset to the unblurred
        background where the last frame drew (only there: a full-frame copy per frame would cost a
        third of the frame's budget); ``depth``: the z-buffer reset to 0 there too."""
        if self._radiance is None:
            self._radiance = self._background_raw.copy()  # lazily: a canvas gets its background late
        buf = self._radiance
        d2 = self._inv_depth.reshape(self.shape)
        for r0, r1, c0, c1 in self._dirty:
            buf[r0:r1, c0:c1] = self._background_raw[r0:r1, c0:c1]
            if depth:
                d2[r0:r1, c0:c1] = 0.0
        if len(self._dirty_grids[1]):
            flat_buf, flat_bg = buf.reshape(-1), self._background_raw.reshape(-1)
            _kernel("reset")(flat_buf, flat_bg, self._inv_depth, *self._dirty_grids)
        self._dirty = []
        self._dirty_grids = _NO_GRIDS
        return buf

    def _lens(self, buf: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
        """The lens blur of the drawing buffer over ``box`` (r0, r1, c0, c1, half-open) → (r1 − r0,
        c1 − c0) float32, read-only: :func:`_blur_box_kernel` reading the buffer around the box, so
        that it equals the full-frame blur of the buffer there exactly (the border rule applies at the
        image's edges only, as for the static background). Kept until the buffer is redrawn."""
        return self._lens_src(buf, box)[0]

    def _lens_src(
        self, buf: np.ndarray, box: tuple[int, int, int, int]
    ) -> tuple[np.ndarray, np.ndarray, int, int]:
        """:meth:`_lens` → (the blurred box, the C-contiguous array it is a view of, the image row and
        column of that array's first pixel)."""
        if self._lens_cache is not None and self._lens_cache[0] == box:
            return self._lens_cache[1]
        blurred = self._blur_box(buf, box)
        self._lens_cache = (box, blurred)
        return blurred

    def _blur_box(
        self, buf: np.ndarray, box: tuple[int, int, int, int]
    ) -> tuple[np.ndarray, np.ndarray, int, int]:
        r0, r1, c0, c1 = box
        sigma = self.options.optics_blur_px
        if sigma <= 0:
            return buf[r0:r1, c0:c1], buf, 0, 0
        H, W = self.shape
        blurred = _kernel("blur")(buf.reshape(-1), H, W, r0, r1, c0, c1, self._psf)
        return blurred, blurred, r0, c0

    def _draw(
        self,
        base_T_platform: np.ndarray,
        segments_base: np.ndarray,
        occluded_legs: dict[int, float] | None,
    ) -> tuple[np.ndarray, tuple[int, int, int, int] | None]:
        """Draw the frame's scene into the persistent drawing buffer, unblurred → (buffer (H, W) float32
        DN, the half-open box (r0, r1, c0, c1) outside which the blurred frame is the static blurred
        background — everything drawn, grown by the lens kernel's reach — or None when nothing was
        drawn). The buffer is valid until the next call. The same scene as the last call (bit for bit:
        a robot at rest) is not drawn again — only the sensor noise changes between such frames."""
        key = (
            np.asarray(base_T_platform, dtype=np.float64).tobytes(),
            np.asarray(segments_base, dtype=np.float64).tobytes(),
            tuple(sorted((occluded_legs or {}).items())),
        )
        if self._last_scene is not None and self._last_scene[0] == key:
            return self._last_scene[1]
        self._lens_cache = None
        self._last_scene = None
        try:
            drawn = self._draw_scene(base_T_platform, segments_base, occluded_legs)
        except BaseException:
            # Half a frame may be drawn and not recorded: the next frame resets the whole buffer.
            H, W = self.shape
            self._dirty, self._dirty_grids = [(0, H, 0, W)], _NO_GRIDS
            raise
        self._last_scene = (key, drawn)
        return drawn

    def _draw_scene(
        self,
        base_T_platform: np.ndarray,
        segments_base: np.ndarray,
        occluded_legs: dict[int, float] | None,
    ) -> tuple[np.ndarray, tuple[int, int, int, int] | None]:
        """:meth:`_draw` without the check for an unchanged scene."""
        H, W = self.shape
        reach = self._reach  # int(np.ceil(4.0 * sigma)) + 1, made once
        if self._canvas is not None:
            # Distortion: draw on the undistorted canvas, remap what was drawn into this image.
            canvas_img, _ = self._canvas._draw(base_T_platform, segments_base, occluded_legs)
            img = self._restore()
            self._touched = []
            if not self._canvas._touched:
                return img, None
            r0, r1, c0, c1 = self._remapped_box(self._canvas._touched, 2 + reach)
            self._touched = [(r0, r1 - 1, c0, c1 - 1)]
            img[r0:r1, c0:c1] = cv2.remap(
                canvas_img,
                self._map_u[r0:r1, c0:c1],
                self._map_v[r0:r1, c0:c1],
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REPLICATE,
            )
            self._dirty = [(r0, r1, c0, c1)]
            return img, (r0, r1, c0, c1)
        # The drawing buffer and the z-buffer persist between frames: only what the last frame drew is
        # reset — the boxes of its plate, cards and general-path legs, the grids of its fast-path legs
        # (every write lies in one of them); by the frame kernel on the fast path (see _draw_fast).
        fast = not self._reference_kernels and not self.model.has_distortion
        if fast:
            if self._radiance is None:
                self._radiance = self._background_raw.copy()
            img = self._radiance
        else:
            img = self._restore(depth=True)
        color = img.reshape(-1)
        inv_depth = self._inv_depth
        self._touched = []
        self._grids = {}
        self._frame_grids = []
        self._grid_boxes = []
        if self.setup.mount == "eye_to_hand":
            # A fixed camera: its pose in the base frame once (setup.cam_T_base's value, every frame).
            if self._cam_T_base_fixed is None:
                self._cam_T_base_fixed = self.setup.cam_T_base(base_T_platform)
            cam_T_base = self._cam_T_base_fixed
        else:
            cam_T_base = self.setup.cam_T_base(base_T_platform)
        seg = segments_base @ cam_T_base[:3, :3].T + cam_T_base[:3, 3]
        cam_T_pattern = cam_T_base @ self.setup.base_T_pattern_at(base_T_platform)
        # Far to near, so that partially covered edge pixels composite in the right order; the
        # z-buffer settles the rest (legs that cross in depth).
        # (The mean depth of a leg's ends as np.mean gives it: (z0 + z1) / 2.)
        items: list[tuple[float, int]] = [
            ((z0 + z1) / 2.0, i) for i, (z0, z1) in enumerate(seg[:, :, 2].tolist())
        ]
        items.append((float(cam_T_pattern[2, 3]), -1))
        order = [i for _, i in sorted(items, reverse=True)]
        if fast:
            self._draw_fast(seg, order, cam_T_pattern, color, inv_depth)
        else:
            for i in order:
                if i < 0:
                    self._draw_plate(cam_T_pattern, color, inv_depth)
                else:
                    self._draw_leg(seg[i, 0], seg[i, 1], color, inv_depth)
        for i, frac in (occluded_legs or {}).items():
            if 0 <= i < len(seg) and frac > 0:
                self._draw_occluder(seg[i, 0], seg[i, 1], min(float(frac), 1.2), color, inv_depth)
        self._record_dirty()
        if not self._touched:
            return img, None
        rows_0, rows_1, cols_0, cols_1 = zip(*self._touched)  # Python ints: no array for 7 boxes
        r0, r1 = max(int(min(rows_0)) - reach, 0), min(int(max(rows_1)) + reach + 1, H)
        c0, c1 = max(int(min(cols_0)) - reach, 0), min(int(max(cols_1)) + reach + 1, W)
        return img, (r0, r1, c0, c1)

    def _record_dirty(self) -> None:
        """What this frame drew, for the next frame's reset and this frame's exposure: ``_dirty`` the
        boxes (half-open) of the plate, the cards and the general-path legs, ``_dirty_grids`` the
        fast-path legs' grids (those of the frame kernel, then of the per-leg path)."""
        grid_boxes = set(self._grid_boxes) | self._grids.keys() if self._grids else self._grid_boxes
        self._dirty = [
            (r0, r1 + 1, c0, c1 + 1)
            for i, (r0, r1, c0, c1) in enumerate(self._touched)
            if i not in grid_boxes
        ]
        parts = list(self._frame_grids)
        if self._grids:
            grids = list(self._grids.values())
            parts.append(
                (
                    np.concatenate([rs for rs, _ in grids]),
                    np.array([len(rs) for rs, _ in grids], dtype=np.int64),
                    np.array([K for _, K in grids], dtype=np.int64),
                )
            )
        if len(parts) == 1:
            self._dirty_grids = parts[0]
        elif parts:
            self._dirty_grids = (
                np.concatenate([p[0] for p in parts]),
                np.concatenate([p[1] for p in parts]),
                np.concatenate([p[2] for p in parts]),
            )

    def render_radiance(
        self,
        base_T_platform: np.ndarray,
        segments_base: np.ndarray,
        occluded_legs: dict[int, float] | None = None,
    ) -> np.ndarray:
        """Noise-free image (H, W) float32 in DN at the TRUE pose, legs ``segments_base`` (n, 2, 3) in the
        base frame (TRUE geometry), lens blur included. ``occluded_legs``: 0-based leg → fraction of its
        length hidden by a card. A new array (the caller owns it); :meth:`render` avoids the copy."""
        return self._compose(*self._draw(base_T_platform, segments_base, occluded_legs))

    def _compose(self, buf: np.ndarray, box: tuple[int, int, int, int] | None) -> np.ndarray:
        """The blurred frame (H, W) float32 from the drawing buffer and its drawn box (see _draw)."""
        out = self._background.copy()
        if box is not None:
            r0, r1, c0, c1 = box
            out[r0:r1, c0:c1] = self._lens(buf, box)
        return out

    def _exposed_background(self, j: int) -> np.ndarray:
        """Background frame ``j`` of the exposed-background bank, (H, W) uint8: the static (blurred)
        background with read noise from the noise bank at a fixed shift, exposed at gain 1, made when the
        renderer is built. See :meth:`render`."""
        e = self._exposed_bg[j]
        if e is None:
            H, W = self.shape
            k, oy, ox = self._exposed_bg_shift[j]
            e = cv2.addWeighted(
                self._background,
                1.0,
                self._noise_bank[k, oy : oy + H, ox : ox + W],
                float(self.options.sensor_noise_dn),
                0.0,
                dtype=cv2.CV_8U,
            )
            self._exposed_bg[j] = e
        return e

    def expose(self, radiance: np.ndarray, rng: np.random.Generator, gain: float = 1.0) -> np.ndarray:
        """Sensor: exposure ``gain``, read noise (σ = ``options.sensor_noise_dn``), rounding → (H, W) uint8.
        The noise: a field of the noise bank at a random shift, or with ``options.independent_noise``
        (H, W) fresh standard normals (float32) from ``rng``."""
        H, W = self.shape
        s = self.options.sensor_noise_dn
        if s > 0:
            if self._banked_noise:
                k = int(rng.integers(_NOISE_BANK))
                oy, ox = (int(v) for v in rng.integers(0, _NOISE_PAD, 2))
                noise = self._noise_bank[k, oy : oy + H, ox : ox + W]
            else:
                noise = rng.standard_normal((H, W), dtype=np.float32)
            # One pass: gain, noise, rounding with saturation to [0, 255] (below 0 only noise on
            # near-black pixels) — OpenCV's saturate_cast, as the separate steps gave.
            return cv2.addWeighted(radiance, float(gain), noise, float(s), 0.0, dtype=cv2.CV_8U)
        img = radiance * np.float32(gain)
        np.maximum(img, 0.0, out=img)
        return cv2.convertScaleAbs(img)

    def _new_frame(self, src: np.ndarray) -> np.ndarray:
        """A copy of ``src`` (H, W) uint8 that the caller owns: one of the frames this renderer handed out
        before when nothing references it any more (no frame, view or buffer of it is alive elsewhere:
        its reference count is the pool's own), else a new array (kept in the pool, up to
        ``_FRAME_POOL``). A frame a caller still holds (the array, a view, a memoryview, a buffer) is never
        written again; a weak reference or a raw data pointer does not hold it (CPython's reference count). Why: a fresh 768 kB
        array per frame costs its page faults (the allocator returns freed blocks of this size to the
        system), ≈ 40 µs a frame more than a copy into memory already mapped."""
        # An object that only a list holds, counted the same way: the interpreter's own references
        # (the expression's temporary, the call's argument) cancel whatever its version counts.
        unreferenced = sys.getrefcount(self._frame_sentinel[0])
        for i in range(len(self._frames)):
            if sys.getrefcount(self._frames[i]) == unreferenced:
                frame = self._frames[i]
                # A caller may have made it read-only before dropping it; the pool owns its data.
                frame.flags.writeable = True
                np.copyto(frame, src)
                return frame
        frame = src.copy()
        if len(self._frames) < _FRAME_POOL:
            self._frames.append(frame)
        return frame

    def render(
        self,
        base_T_platform: np.ndarray,
        segments_base: np.ndarray,
        rng: np.random.Generator,
        *,
        gain: float = 1.0,
        occluded_legs: dict[int, float] | None = None,
    ) -> np.ndarray:
        """One grey uint8 frame (H, W): :meth:`render_radiance` then :meth:`expose`, without their
        full-frame float passes. Away from what was drawn this frame (farther than the lens's reach) the
        radiance is the static background, so there the exposed frame at gain 1 is one of
        ``_EXPOSED_BANK`` pre-exposed background frames (chosen at random: the background's read noise
        cycles through that many fields, each a proper draw — so the mean of many frames keeps at
        least σ/√_EXPOSED_BANK = σ/4 of read noise there, see the module docstring); near what was
        drawn it is exposed with noise from the noise bank at a random shift, as :meth:`expose` does
        (:func:`_expose_drawn`). Other gains take the general path, and so does
        ``options.independent_noise`` (the whole frame composed and exposed with fresh noise)."""
        buf, box = self._draw(base_T_platform, segments_base, occluded_legs)
        s = self.options.sensor_noise_dn
        if gain != 1.0 or (s > 0 and not self._banked_noise):
            # (Independent noise: a fresh full-frame draw, exposed over the whole frame.)
            return self.expose(self._compose(buf, box), rng, gain)
        if s > 0:
            out = self._new_frame(self._exposed_background(int(rng.integers(_EXPOSED_BANK))))
        else:
            if self._exposed_plain is None:
                self._exposed_plain = self.expose(self._background, rng, 1.0)
            out = self._new_frame(self._exposed_plain)
        if box is not None:
            r0, r1, c0, c1 = box
            if s > 0:
                # Only where the blurred frame can differ from the background (the drawn pixels grown
                # by the lens's reach), blurred there only; elsewhere the bank's exposed background.
                k = int(rng.integers(_NOISE_BANK))
                oy, ox = (int(v) for v in rng.integers(0, _NOISE_PAD, 2))
                _kernel("expose")(
                    out,
                    buf.reshape(-1),
                    self._psf,
                    np.array(box, dtype=np.int64),
                    self._noise_bank[k],
                    oy,
                    ox,
                    float(s),
                    *self._dirty_grids,
                    np.array(self._dirty, dtype=np.int64).reshape(-1, 4),
                    self._reach,
                )
            else:
                part = self._lens(buf, box)
                out[r0:r1, c0:c1] = cv2.convertScaleAbs(np.maximum(part, 0.0))
        return out


def plate_outline_for(setup: CameraSetup, robot_platform_points: np.ndarray, margin_m: float) -> np.ndarray:
    """A plate outline in the pattern plane: the convex hull of the platform's leg attachment points
    ``robot_platform_points`` (k, 3, platform frame) and of the printed area, grown by ``margin_m``.
    Eye-in-hand setups (pattern on the base) get the printed area only."""
    hx, hy = setup.pattern.half_extent_m()
    hx, hy = max(hx, 0.01) + margin_m, max(hy, 0.01) + margin_m
    pts = [np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])]
    if setup.mount == "eye_to_hand" and setup.platform_T_pattern is not None and len(robot_platform_points):
        pattern_T_platform = inverse_pose(setup.platform_T_pattern)
        q = robot_platform_points @ pattern_T_platform[:3, :3].T + pattern_T_platform[:3, 3]
        c = q[:, :2]
        centre = c.mean(axis=0)
        grow = c - centre
        norms = np.linalg.norm(grow, axis=1, keepdims=True)
        c = c + np.where(norms > 1e-9, grow / np.maximum(norms, 1e-9) * margin_m, 0.0)
        pts.append(c)
    return np.concatenate(pts)
