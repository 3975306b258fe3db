"""The compiled (numba) per-frame kernels of :mod:`jointfree.vision.edge_tracker` (issue 11).

Each takes and returns plain C-contiguous *writable* float64/float32/bool/int64 arrays and Python
scalars (the tracker's call sites pass them through :func:`jointfree.numba_kernels.as_f64` and a bool
twin, so that each kernel has one compiled variant per image dtype); shapes in the docstrings. They
compute what the tracker's numpy path (``EdgeTracker._sites``, ``_search``/``_step_refine``,
``_fit``/``_judge``; the visibility references in hil_tests/test_edge_tracker_fast_path.py) computes,
in the same arithmetic (float32 where that path is float32), site by site instead of as whole-array
operations: at 12 edges × 32 sites numpy's per-call overhead, not the arithmetic, was the cost.
hil_tests/test_edge_tracker_fast_path.py compares both paths. Others replace numpy or OpenCV calls of
the loop's vision with the same numbers, cheaper (hil_tests/test_edge_tracker_loop_kernels.py):
:func:`sample_into` (and :func:`sample_u8`) reads the search profiles of an 8-bit image as
``cv2.remap`` of :func:`maps` would (only the sites searched, only the rows the search reads),
:func:`leg_checks` decides the leg-level checks (residual outliers, limb pairs, lonely edges) in one
pass, :func:`loop_predict` runs the loop's per-frame prediction (model edges, prediction, visibility,
sites, measurability) in one call, and :func:`loop_frame` the loop's whole frame (prediction,
sampling straight into the summed profiles, search, fits, leg checks, features) in one call, its
results written into three flat arrays (each array a kernel returns costs ≈1 µs to box); the search
keeps each site's edge and limit instead of dividing per row, and computes the step-model
projections of a window all at once, each summed in its own order. Branch-free sums and selects
(adding 0.0, which leaves a sum started at +0.0 unchanged) replace data-dependent branches. The
tracker calls them with positional arguments (numba's keyword dispatch costs ~0.1 ms a call).

Importing this module compiles nothing (numba compiles each kernel on its first call, or loads it
from its on-disk cache) but imports numba (≈0.25 s): :mod:`edge_tracker` imports it lazily
(:func:`jointfree.numba_kernels.lazy_module`), and :func:`edge_tracker.warm_kernels` calls every
kernel once before a loop. ``error_model="numpy"``: a division by zero gives inf/NaN as in the numpy
path, which the checks then refuse.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np
from numba.extending import intrinsic

from jointfree.numba_kernels import njit_cached

if sys.byteorder != "little":  # _load_u16 reads two neighbouring bytes as one little-endian word
    raise ImportError("jointfree.vision.edge_kernels: the sampler assumes a little-endian CPU (x86, ARM)")


@njit_cached(error_model="numpy")
def sites(
    normals: np.ndarray,
    ends_in: np.ndarray,
    n_sites: int,
    kmat: np.ndarray,
    kinv: np.ndarray,
    bounds: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:meth:`EdgeTracker._sites` for a camera without distortion, with extents.

    normals (m, 3) predicted lines; ends_in (m, 2, 2) their normalized extents; kmat (3, 3) K;
    kinv (3, 3) K⁻¹; bounds (3,) = (lo, x_hi, y_hi) px of the in-image test.
    Returns xy (m, K, 2) normalized, px (m, K, 2) pixels, nrm (m, K, 2) and tan (m, K, 2) unit pixel
    normal and tangent, ok (m, K) bool (whole search window inside the image)."""
    m = normals.shape[0]
    K = n_sites
    xy = np.empty((m, K, 2))
    px = np.empty((m, K, 2))
    nrm = np.empty((m, K, 2))
    tan = np.empty((m, K, 2))
    ok = np.empty((m, K), np.bool_)
    lo, x_hi, y_hi = bounds[0], bounds[1], bounds[2]
    for i in range(m):
        a, b, c = normals[i, 0], normals[i, 1], normals[i, 2]
        s = np.sqrt(a * a + b * b)
        na, nb, nc = a / s, b / s, c / s
        # The extent slid onto the predicted line.
        x0, y0 = ends_in[i, 0, 0], ends_in[i, 0, 1]
        x1, y1 = ends_in[i, 1, 0], ends_in[i, 1, 1]
        d0 = x0 * na + y0 * nb + nc
        d1 = x1 * na + y1 * nb + nc
        x0, y0 = x0 - d0 * na, y0 - d0 * nb
        x1, y1 = x1 - d1 * na, y1 - d1 * nb
        # Pixel normal of the straight image line l = K⁻ᵀ n, and its tangent.
        l0 = a * kinv[0, 0] + b * kinv[1, 0] + c * kinv[2, 0]
        l1 = a * kinv[0, 1] + b * kinv[1, 1] + c * kinv[2, 1]
        ln = np.sqrt(l0 * l0 + l1 * l1)
        l0, l1 = l0 / ln, l1 / ln
        for k in range(K):
            t = (k + 0.5) / K
            x = x0 + t * (x1 - x0)
            y = y0 + t * (y1 - y0)
            xy[i, k, 0] = x
            xy[i, k, 1] = y
            u = kmat[0, 0] * x + kmat[0, 1] * y + kmat[0, 2]
            v = kmat[1, 1] * y + kmat[1, 2]
            px[i, k, 0] = u
            px[i, k, 1] = v
            nrm[i, k, 0] = l0
            nrm[i, k, 1] = l1
            tan[i, k, 0] = -l1
            tan[i, k, 1] = l0
            ok[i, k] = (
                (u >= lo) and (v >= lo) and (u <= x_hi) and (v <= y_hi) and np.isfinite(u) and np.isfinite(v)
            )
    return xy, px, nrm, tan, ok


@njit_cached(error_model="numpy")
def maps(
    px: np.ndarray, nrm: np.ndarray, tan: np.ndarray, ok: np.ndarray, steps32: np.ndarray, offs32: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The ``cv2.remap`` maps of :meth:`EdgeTracker._search`: px, nrm, tan (M, 2) float64 sites (a
    site not ok samples at the origin), ok (M,), steps32 (S,), offs32 (P,) float32 →
    map_x, map_y (S, P·M) float32 = site + step·normal + offset·tangent, in float32 as that path."""
    M = px.shape[0]
    S = steps32.shape[0]
    P = offs32.shape[0]
    mx = np.empty((S, P * M), np.float32)
    my = np.empty((S, P * M), np.float32)
    # Per site and profile: the float32 offset site + offset·tangent, then each row adds step·normal
    # (the rows are written contiguously).
    ox = np.empty(P * M, np.float32)
    oy = np.empty(P * M, np.float32)
    nx = np.empty(P * M, np.float32)
    ny = np.empty(P * M, np.float32)
    for i in range(M):
        bx = np.float32(px[i, 0]) if ok[i] else np.float32(0.0)
        by = np.float32(px[i, 1]) if ok[i] else np.float32(0.0)
        tx, ty = np.float32(tan[i, 0]), np.float32(tan[i, 1])
        for j in range(P):
            ox[j * M + i] = bx + offs32[j] * tx
            oy[j * M + i] = by + offs32[j] * ty
            nx[j * M + i] = np.float32(nrm[i, 0])
            ny[j * M + i] = np.float32(nrm[i, 1])
    for s in range(S):
        st = steps32[s]
        for c in range(P * M):
            mx[s, c] = st * nx[c] + ox[c]
            my[s, c] = st * ny[c] + oy[c]
    return mx, my


@intrinsic
def _load_u16(typingctx: Any, arr: Any, idx: Any) -> Any:
    """``_load_u16(arr, i)``: the bytes ``arr[i]`` and ``arr[i + 1]`` of a 1-D uint8 array as one
    little-endian uint16 (``arr[i] | arr[i + 1] << 8`` on x86 and ARM), one unaligned load, no bounds
    check (the caller's positions are inside). Two bilinear neighbours per load: the sampler's loads
    are its cost."""
    from llvmlite import ir
    from numba.core import cgutils, types

    sig = types.uint16(arr, idx)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]], wraparound=False)
        return builder.load(builder.bitcast(ptr, ir.IntType(16).as_pointer()), align=1)

    return sig, codegen


@njit_cached(error_model="numpy", inline="always")  # numba-IR inlined: no call per sample
def _bilinear_u8(img: np.ndarray, fx: np.float32, fy: np.float32) -> np.float32:
    """One sample of :func:`sample_into`, anywhere (the border replicated): the uint8 image (H, W) at
    the float32 position (fx, fy), px, interpolated and rounded as ``cv2.remap`` does."""
    H, W = img.shape
    fx0 = np.floor(fx)
    fy0 = np.floor(fy)
    a, b = fx - fx0, fy - fy0
    # Clamped as floats first: a position far outside would overflow an integer.
    x0 = int(min(max(fx0, np.float32(-1.0)), np.float32(W)))
    y0 = int(min(max(fy0, np.float32(-1.0)), np.float32(H)))
    x1, y1 = min(max(x0 + 1, 0), W - 1), min(max(y0 + 1, 0), H - 1)
    x0, y0 = min(max(x0, 0), W - 1), min(max(y0, 0), H - 1)
    p00, p01 = np.float32(img[y0, x0]), np.float32(img[y0, x1])
    p10, p11 = np.float32(img[y1, x0]), np.float32(img[y1, x1])
    v0 = p00 + a * (p01 - p00)
    v1 = p10 + a * (p11 - p10)
    v0 += b * (v1 - v0)
    return np.rint(v0)


@njit_cached(error_model="numpy")
def sample_into(
    img: np.ndarray,
    px: np.ndarray,
    nrm: np.ndarray,
    tan: np.ndarray,
    ok: np.ndarray,
    steps32: np.ndarray,
    offs32: np.ndarray,
    s0: int,
    s1: int,
    raw: np.ndarray,
    prof: np.ndarray,
) -> None:
    """The profiles of :meth:`EdgeTracker._search` read from a uint8 image ``img`` (H, W) as
    ``cv2.remap(img, *maps(...), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)`` reads them (bit
    for bit: hil_tests/test_edge_tracker_loop_kernels.py), without building the maps: px, nrm, tan (M, 2)
    float64 sites, ok (M,), steps32 (S,), offs32 (P,) float32; only the profile samples s0 ≤ s < s1
    (the search reads no others) of the sites ok. Written into ``raw`` (S, P·M) uint8, column j·M + i
    for profile j of site i, and/or ``prof`` (S, M) float32, the sum of site i's P profiles (what the
    search uses); a (0, 0) array for the one not wanted. Nothing else is written (the caller zeroes
    them).

    OpenCV's bilinear interpolation (4.11+, ``warp_common.scalar.hpp``): the float32 position (site +
    step·normal + offset·tangent, in float32 as :func:`maps`) splits into its floor and fraction (α, β);
    v = p₀₀ + α(p₀₁ − p₀₀) and p₁₀ + α(p₁₁ − p₁₀) are blended by β, in float32, and rounded half to
    even; a neighbour outside the image is the nearest border pixel (replicate). A site whose samples
    all lie a pixel inside the image (every site the tracker searches) is read in three passes over
    its P·(s1 − s0) samples — positions, the four neighbours (two 16-bit loads), the interpolation —
    of which the first and the last vectorize; the others sample by sample with the border rule.
    (Prefetching the next sites' rows was tried: slower on frames in the L3 cache, the bench's case.)"""
    H, W = img.shape
    flat = img.reshape(-1)
    M = px.shape[0]
    P = offs32.shape[0]
    n = s1 - s0
    if n <= 0:
        return
    N = P * n
    want_raw = raw.shape[0] > 0
    want_prof = prof.shape[0] > 0
    # Sample c = j·n + k: step s0 + k of profile j.
    sj = np.empty(N, np.float32)
    oj = np.empty(N, np.float32)
    for j in range(P):
        for k in range(n):
            sj[j * n + k] = steps32[s0 + k]
            oj[j * n + k] = offs32[j]
    ax = np.empty(N, np.float32)
    ay = np.empty(N, np.float32)
    # int32 offsets (the positions pass then vectorizes twice as wide), for an image of < 2³¹ pixels;
    # a larger one is read by the border path.
    at = np.empty(N, np.int32)
    W32 = np.int32(W)
    small = H * W < 2**31 - 1
    qa = np.empty(N, np.uint16)  # p₀₀ | p₀₁ << 8
    qb = np.empty(N, np.uint16)  # p₁₀ | p₁₁ << 8
    val = np.empty(N, np.float32)
    for i in range(M):
        if not ok[i]:
            continue
        bx, by = np.float32(px[i, 0]), np.float32(px[i, 1])
        tx, ty = np.float32(tan[i, 0]), np.float32(tan[i, 1])
        nx, ny = np.float32(nrm[i, 0]), np.float32(nrm[i, 1])
        # Positions are affine in the step and the offset: the four extreme samples bound the others
        # (a pixel of margin covers the rounding).
        inside = small
        for j in (0, P - 1):
            for k in (0, n - 1):
                fx = sj[k] * nx + (bx + offs32[j] * tx)
                fy = sj[k] * ny + (by + offs32[j] * ty)
                if not (fx >= 1.0 and fy >= 1.0 and fx <= W - 3.0 and fy <= H - 3.0):
                    inside = False
        if inside:
            for c in range(N):
                fx = sj[c] * nx + (bx + oj[c] * tx)
                fy = sj[c] * ny + (by + oj[c] * ty)
                fx0 = np.floor(fx)
                fy0 = np.floor(fy)
                ax[c] = fx - fx0
                ay[c] = fy - fy0
                at[c] = np.int32(fy0) * W32 + np.int32(fx0)
            for c in range(N):
                o = np.int64(at[c])
                qa[c] = _load_u16(flat, o)  # type: ignore[call-arg]  # (numba intrinsic: no typing context here)
                qb[c] = _load_u16(flat, o + W)
            for c in range(N):
                a16, b16 = qa[c], qb[c]
                p00, p01 = np.float32(a16 & 255), np.float32(a16 >> 8)
                p10, p11 = np.float32(b16 & 255), np.float32(b16 >> 8)
                v0 = p00 + ax[c] * (p01 - p00)
                v1 = p10 + ax[c] * (p11 - p10)
                v0 += ay[c] * (v1 - v0)
                val[c] = np.rint(v0)  # in 0 … 255 already
        else:
            for c in range(N):
                val[c] = _bilinear_u8(img, sj[c] * nx + (bx + oj[c] * tx), sj[c] * ny + (by + oj[c] * ty))
        if want_raw:
            for j in range(P):
                for k in range(n):
                    raw[s0 + k, j * M + i] = np.uint8(np.int32(val[j * n + k]))
        if want_prof:
            # The sum of the profiles in order, as the search summed the raw values (integers:
            # exact in float32 either way).
            for k in range(n):
                v = val[k]
                for j in range(1, P):
                    v += val[j * n + k]
                prof[s0 + k, i] = v


@njit_cached(error_model="numpy")
def sample_u8(
    img: np.ndarray,
    px: np.ndarray,
    nrm: np.ndarray,
    tan: np.ndarray,
    ok: np.ndarray,
    steps32: np.ndarray,
    offs32: np.ndarray,
    s0: int,
    s1: int,
) -> np.ndarray:
    """The profiles of :meth:`EdgeTracker._search` read from a uint8 image as :func:`sample_into` reads
    them (arguments as there). Returns raw (S, P·M) uint8, column j·M + i for profile j of site i; zero
    for the sites not ok and the samples outside s0 … s1 − 1 (the search ignores them)."""
    raw = np.zeros((steps32.shape[0], offs32.shape[0] * px.shape[0]), np.uint8)
    sample_into(img, px, nrm, tan, ok, steps32, offs32, s0, s1, raw, np.zeros((0, 0), np.float32))
    return raw


@njit_cached(error_model="numpy", inline="always")  # numba-IR inlined into search_prof
def _project(ut_t: np.ndarray, w: np.ndarray, acc: np.ndarray) -> None:
    """acc (C,) = Σ_q ut_t[q, c] · w[q], for ut_t (L, C) and w (L,), each sum taken in the order
    q = 0 … L − 1 from 0.0 (as a scalar loop per c would: the same float64 results)."""
    L, C = ut_t.shape
    for c in range(C):
        acc[c] = 0.0
    for q in range(L):
        wq = w[q]
        for c in range(C):
            acc[c] += ut_t[q, c] * wq


@njit_cached(error_model="numpy")
def search(
    raw: np.ndarray,
    pol: np.ndarray,
    ok: np.ndarray,
    lim32: np.ndarray,
    steps32: np.ndarray,
    n_search: int,
    pad: int,
    min_contrast: float,
    smooth_across: bool,
    step_px: float,
    ut_blur: np.ndarray,
    grid: np.ndarray,
    chosen: np.ndarray,
    force_choice: bool,
    n_sites: int,
    px: np.ndarray,
    nrm: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
    """:meth:`EdgeTracker._search` (one candidate per site) and :meth:`_step_refine` on the sampled
    profiles raw (S, 3·M) (uint8 from :func:`sample_u8`, or float32 from ``cv2.remap`` of :func:`maps`):
    their sum per site, then :func:`search_prof` (the other arguments and the results as there)."""
    S = steps32.shape[0]
    M = raw.shape[1] // 3
    prof = np.empty((S, M), np.float32)
    for s in range(S):
        for i in range(M):
            v = np.float32(raw[s, i])
            v += np.float32(raw[s, M + i])
            v += np.float32(raw[s, 2 * M + i])
            prof[s, i] = v
    return search_prof(
        prof,
        pol,
        ok,
        lim32,
        steps32,
        n_search,
        pad,
        min_contrast,
        smooth_across,
        step_px,
        ut_blur,
        grid,
        chosen,
        force_choice,
        n_sites,
        px,
        nrm,
        np.zeros((0, 0), np.uint8),
        nrm,
        np.zeros(0, np.float32),
        0,
        S,
    )


@njit_cached(error_model="numpy")
def search_prof(
    prof: np.ndarray,
    pol: np.ndarray,
    ok: np.ndarray,
    lim32: np.ndarray,
    steps32: np.ndarray,
    n_search: int,
    pad: int,
    min_contrast: float,
    smooth_across: bool,
    step_px: float,
    ut_blur: np.ndarray,
    grid: np.ndarray,
    chosen: np.ndarray,
    force_choice: bool,
    n_sites: int,
    px: np.ndarray,
    nrm: np.ndarray,
    img: np.ndarray,
    tan: np.ndarray,
    offs32: np.ndarray,
    d0: int,
    d1: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
    """:meth:`EdgeTracker._search` (one candidate per site) and :meth:`_step_refine` on the summed
    profiles prof (S, M) float32 (the three parallel profiles of each site added, :func:`search` or
    :func:`sample_into`).

    pol (M,) learned polarity per site; ok (M,)
    sites searched; lim32 (m,) float32 per-edge search limit, px (inf: none); ut_blur (B, 4·G, L) the
    step-model bases, per blur σ, (basis vector, offset δ), window sample; grid (G,) the offsets δ, px; chosen (m,) each edge's blur (−1: none yet);
    force_choice: choose every edge's blur afresh; px, nrm (M, 2) the sites and their pixel normals.
    img (H, W) uint8, tan (M, 2), offs32 (P,), d0, d1: when img is not empty, prof holds only the rows
    d0 … d1 − 1 (:func:`sample_into` of img; rows the derivative and the peak test need) and the
    step-model window rows of each candidate outside them are read here, from img, as
    :func:`sample_into` reads them; (0, 0): prof is complete.
    Returns cand_px (M, 2) the candidate points (site + s·normal, s its position along the normal,
    px; NaN for the sites without one); cand_ok (M,); sign (M,) float32 contrast sign; b_edge (m,) the
    blurs; chose: whether the blurs were chosen (then b_edge is the new choice)."""
    S = steps32.shape[0]
    M = prof.shape[1]
    m = M // n_sites
    n = n_search
    lo = pad - 3
    G = grid.shape[0]
    n_blurs = ut_blur.shape[0]
    L = ut_blur.shape[2]
    W = L // 2
    minc = np.float32(min_contrast)
    gscale = np.float32(1.0 / ((24.0 if smooth_across else 6.0) * step_px))
    n_g = S - 4
    # Derivative and score rows for all sites at once (contiguous rows: the loops vectorize).
    gvals = np.empty((n_g, M), np.float32)
    score = np.empty((n_g, M), np.float32)
    polf = np.empty(M, np.float32)
    for i in range(M):
        polf[i] = np.float32(pol[i])
    for k in range(n_g):
        if smooth_across:
            for i in range(M):
                d2 = prof[k + 4, i] - prof[k, i]
                gvals[k, i] = (np.float32(2.0) * (prof[k + 3, i] - prof[k + 1, i]) + d2) * gscale
        else:
            for i in range(M):
                gvals[k, i] = (prof[k + 3, i] - prof[k + 1, i]) * gscale
        for i in range(M):
            g = gvals[k, i]
            score[k, i] = abs(g) if polf[i] == 0 else g * polf[i]
    # Local maxima above the threshold within ±search (and the per-edge limit): the first strongest
    # of each site wins, as argmax over the rows.
    best = np.full(M, -np.inf, np.float32)
    idx = np.zeros(M, np.int64)
    # Each site's edge and search limit, once: an integer division per site and row is the slowest
    # operation of the search.
    edge_of = np.empty(M, np.int64)
    lim_site = np.empty(M, np.float32)
    for ee in range(m):
        for kk in range(n_sites):
            edge_of[ee * n_sites + kk] = ee
            lim_site[ee * n_sites + kk] = lim32[ee]
    for r in range(2 * n + 1):
        pos = abs(steps32[pad + r])
        for i in range(M):
            # Branch-free selects (the loop over the sites vectorizes).
            c = score[1 + lo + r, i]
            peak = (c >= score[lo + r, i]) & (c > score[2 + lo + r, i]) & (c >= minc) & (pos <= lim_site[i])
            take = peak & (c > best[i])
            best[i] = c if take else best[i]
            idx[i] = r if take else idx[i]
    j0 = np.empty(M, np.int64)
    cand_ok = np.empty(M, np.bool_)
    sign = np.empty(M, np.float32)
    for i in range(M):
        cand_ok[i] = best[i] > -np.inf and ok[i]
        gi = idx[i] + 1 + lo
        j0[i] = gi + 2
        g = gvals[gi, i]
        sign[i] = np.float32(1.0) if g > 0 else (np.float32(-1.0) if g < 0 else np.float32(0.0))
    if img.size > 0:
        # The window rows of the candidates (±W around j0) not sampled yet: only a peak near either
        # end of the search range reaches them.
        P = offs32.shape[0]
        for i in range(M):
            if not cand_ok[i]:
                continue
            for r in range(j0[i] - W, j0[i] + W + 1):
                if d0 <= r < d1:
                    continue
                bx, by = np.float32(px[i, 0]), np.float32(px[i, 1])
                tx, ty = np.float32(tan[i, 0]), np.float32(tan[i, 1])
                nx, ny = np.float32(nrm[i, 0]), np.float32(nrm[i, 1])
                st = steps32[r]
                v = np.float32(0.0)
                for j in range(P):
                    vj = _bilinear_u8(img, st * nx + (bx + offs32[j] * tx), st * ny + (by + offs32[j] * ty))
                    v = vj if j == 0 else v + vj
                prof[r, i] = v
    # Step model: windows, their energies, the residual curves.
    # Only for the sites with a candidate: the others' windows are never used.
    win = np.zeros((M, L))
    energy = np.zeros(M)
    for i in range(M):
        if not cand_ok[i]:
            continue
        mean = 0.0
        for q in range(L):
            w = np.float64(prof[j0[i] + q - W, i])
            win[i, q] = w
            mean += w
        mean /= L
        e = 0.0
        for q in range(L):
            w = win[i, q] - mean
            win[i, q] = w
            e += w * w
        energy[i] = e
    has_ok = np.zeros(m, np.bool_)
    for i in range(M):
        if cand_ok[i]:
            has_ok[edge_of[i]] = True
    choose = force_choice
    for e in range(m):
        if chosen[e] < 0 and has_ok[e]:
            choose = True
    b_edge = chosen.copy()
    # Projections of a window on the 4 basis vectors of each offset δ (rows q4·G + δ of ut_blur[b]),
    # each summed over the window samples in order — all 4·G of them at once per sample (the loop
    # over c vectorizes; each projection still adds its terms in the order q = 0 … L − 1).
    C4 = 4 * G
    ut_t = np.empty((n_blurs, L, C4))
    for b in range(n_blurs):
        for q in range(L):
            for c in range(C4):
                ut_t[b, q, c] = ut_blur[b, c, q]
    acc = np.empty(C4)
    if choose:
        total = np.zeros((n_blurs, m))
        for i in range(M):
            if cand_ok[i]:
                for b in range(n_blurs):
                    _project(ut_t[b], win[i], acc)
                    lo_r = np.inf
                    for gg in range(G):
                        p0, p1, p2, p3 = acc[gg], acc[G + gg], acc[2 * G + gg], acc[3 * G + gg]
                        r = energy[i] - (((p0 * p0 + p1 * p1) + p2 * p2) + p3 * p3)
                        if r < lo_r:
                            lo_r = r
                    total[b, edge_of[i]] += lo_r
        for e in range(m):
            if has_ok[e]:
                bb = 0
                for b in range(1, n_blurs):
                    if total[b, e] < total[bb, e]:
                        bb = b
                b_edge[e] = bb
    curve = np.empty(G)
    cand_px = np.empty((M, 2))
    for i in range(M):
        if not cand_ok[i]:  # no candidate here (not searched, or no peak)
            cand_px[i, 0] = cand_px[i, 1] = np.nan
            continue
        b = max(b_edge[edge_of[i]], 0)
        _project(ut_t[b], win[i], acc)
        for gg in range(G):
            p0, p1, p2, p3 = acc[gg], acc[G + gg], acc[2 * G + gg], acc[3 * G + gg]
            curve[gg] = energy[i] - (((p0 * p0 + p1 * p1) + p2 * p2) + p3 * p3)
        k = 0
        for gg in range(1, G):
            if curve[gg] < curve[k]:
                k = gg
        k = min(max(k, 1), G - 2)
        r0, rm, rp = curve[k], curve[k - 1], curve[k + 1]
        den = rm - 2.0 * r0 + rp
        frac = 0.5 * (rm - rp) / den if den > 0 else 0.0
        frac = min(max(frac, -0.5), 0.5)
        s_pos = np.float64(steps32[j0[i]]) + (grid[k] + frac * (grid[1] - grid[0]))
        cand_px[i, 0] = px[i, 0] + s_pos * nrm[i, 0]
        cand_px[i, 1] = px[i, 1] + s_pos * nrm[i, 1]
    return cand_px, cand_ok, sign, b_edge, choose


@njit_cached(error_model="numpy", inline="always")  # numba-IR inlined: no call per edge
def ransac_line(
    t: np.ndarray,
    d: np.ndarray,
    usable: np.ndarray,
    order: np.ndarray,
    count: int,
    rand_row: np.ndarray,
    thr: float,
) -> tuple[float, float]:
    """One edge's RANSAC of :meth:`EdgeTracker._fit` (a part of :func:`fit_judge`): t, d (K,) its
    candidates in the predicted line's frame, px; usable (K,); order (K,) the usable sites first
    (``count`` of them); rand_row (2H,) the uniform draws of the H point pairs; thr the inlier band,
    px. Returns the best hypothesis (α, β) of d = α + β·t (the first one when none scores)."""
    K = t.shape[0]
    H = rand_row.shape[0] // 2
    best_score = -np.inf
    a = np.nan
    b = np.nan
    first = True
    for h in range(H):
        pa = min(int(rand_row[h] * count), max(count - 1, 0))
        pb = min(int(rand_row[H + h] * count), max(count - 1, 0))
        ia = order[pa] if count > 0 else 0
        ib = order[pb] if count > 0 else 0
        ta, tb, da, db = t[ia], t[ib], d[ia], d[ib]
        beta = (db - da) / (tb - ta)  # a repeated site gives inf/NaN: that hypothesis never wins
        alpha = da - beta * ta
        support = 0
        rsum = 0.0
        for k in range(K):
            # Branch-free (an inlier test per candidate and hypothesis mispredicts half the time);
            # adding 0.0 for an outlier leaves the sum unchanged, bit for bit.
            r = abs(d[k] - alpha - beta * t[k])
            inl = (r < thr) & usable[k]
            support += inl
            rsum += r if inl else 0.0
        sc = support - rsum / (thr * (K + 1))
        if not np.isfinite(sc):
            sc = -np.inf
        if first or sc > best_score:
            best_score = sc
            a, b = alpha, beta
            first = False
    return a, b


@njit_cached(error_model="numpy", inline="always")  # numba-IR inlined: no call per edge
def refit_line(
    t: np.ndarray,
    d: np.ndarray,
    usable: np.ndarray,
    a: float,
    b: float,
    thr: float,
    min_inlier_px: float,
    inlier: np.ndarray,
    dist: np.ndarray,
    srt: np.ndarray,
) -> tuple[float, float, int]:
    """One edge's refits of :meth:`EdgeTracker._fit` (a part of :func:`fit_judge`) from the RANSAC
    line d = a + b·t: three rounds of inlier selection and least squares, the band tightened after
    the first to 3 σ of the inliers' scatter (σ from their median distance; never below
    ``min_inlier_px`` nor above ``thr``, px). t, d, usable (K,) as :func:`ransac_line`; inlier (K,)
    bool, written (the last round's inliers); dist, srt (K,) scratch. Returns (α, β, inlier count);
    β NaN when fewer than two inliers (or all at one t)."""
    K = t.shape[0]
    thr_e = thr
    n_in = 0
    for it in range(3):  # select inliers, least-squares refit
        for k in range(K):
            dist[k] = abs(d[k] - a - b * t[k]) if usable[k] else np.inf
        if it == 1:
            # Tighten to 3 σ of the inliers' scatter (σ from their median distance).
            nn = 0
            for k in range(K):
                if inlier[k]:
                    srt[nn] = dist[k]
                    nn += 1
            if nn > 0:
                srt[:nn].sort()
                med = srt[(nn - 1) // 2]
            else:
                med = np.inf
            sigma = 1.4826 * (med if (nn > 0 and np.isfinite(med)) else thr)
            thr_e = min(max(3.0 * sigma, min_inlier_px), thr)
        sw = 0.0
        st = 0.0
        sd = 0.0
        # Branch-free sums (adding 0.0 for an outlier: the same sums, bit for bit — a sum started at
        # +0.0 never becomes −0.0, so + 0.0 leaves it unchanged).
        for k in range(K):
            inl = dist[k] < thr_e
            inlier[k] = inl
            sw += 1.0 if inl else 0.0
            st += t[k] if inl else 0.0
            sd += d[k] if inl else 0.0
        sw1 = max(sw, 1.0)
        tm = st / sw1
        dm = sd / sw1
        stt = 0.0
        std = 0.0
        for k in range(K):
            inl = inlier[k]
            tc = t[k] - tm
            stt += tc * tc if inl else 0.0
            std += tc * d[k] if inl else 0.0
        b = std / stt if (sw >= 2 and stt > 0) else np.nan
        a = dm - b * tm
        n_in = int(sw)
    return a, b, n_in


@njit_cached(error_model="numpy")
def fit_judge(
    cand_px: np.ndarray,
    cand_ok: np.ndarray,
    pred: np.ndarray,
    kinv: np.ndarray,
    scale: float,
    rand: np.ndarray,
    xy_sites: np.ndarray,
    ok_image: np.ndarray,
    ok_visible: np.ndarray,
    have: np.ndarray,
    thr: float,
    min_inlier_px: float,
    limits: np.ndarray,
    sign: np.ndarray,
) -> tuple[np.ndarray, ...]:
    """:meth:`EdgeTracker._fit` and the numbers of :meth:`_judge`, one candidate per site, camera
    without distortion.

    cand_px (m, K, 2) candidate points, px; cand_ok (m, K); pred (m, 3) the predicted lines;
    kinv (3, 3) K⁻¹; scale px per normalized unit; rand (m, 2H) uniform draws for the RANSAC pairs;
    xy_sites (m, K, 2) normalized sites; ok_image (m, K) sites inside the image; ok_visible (m, K)
    those searched; have (m,) rows with a prediction; thr the inlier band, px; limits (5,) =
    (min_inliers, min_inlier_ratio, min_extent_ratio, max_residual_px, max_jump_px); sign (m, K) the
    candidates' contrast signs.
    Returns normals (m, 3) (NaN rows when lost), valid (m,), n_sites (m,), n_in (m,), ratio (m,),
    resid (m,) px, jump (m,) px, fitted (m,), extent_ratio (m,), inlier (m, K), polarity (m, K) the
    sign of each inlier site of a valid edge (0 elsewhere)."""
    m, K = cand_ok.shape
    t = np.zeros((m, K))
    d = np.zeros((m, K))
    usable = np.zeros((m, K), np.bool_)
    normals = np.empty((m, 3))
    valid = np.zeros(m, np.bool_)
    n_sites = np.zeros(m, np.int64)
    n_in_out = np.zeros(m, np.int64)
    ratio = np.zeros(m)
    resid = np.zeros(m)
    jump = np.zeros(m)
    fitted = np.zeros(m, np.bool_)
    extent_ratio = np.zeros(m)
    inlier = np.zeros((m, K), np.bool_)
    polarity = np.zeros((m, K))
    order = np.empty(K, np.int64)
    dist = np.empty(K)
    srt = np.empty(K)
    for i in range(m):
        s_ab = np.sqrt(pred[i, 0] * pred[i, 0] + pred[i, 1] * pred[i, 1])
        L0, L1, L2 = pred[i, 0] / s_ab, pred[i, 1] / s_ab, pred[i, 2] / s_ab
        # Candidates in the predicted line's frame, px: t along it, d across it.
        count = 0
        for k in range(K):
            if cand_ok[i, k]:
                u, v = cand_px[i, k, 0], cand_px[i, k, 1]
            else:
                u, v = 0.0, 0.0
            x = kinv[0, 0] * u + kinv[0, 1] * v + kinv[0, 2]
            y = kinv[1, 1] * v + kinv[1, 2]
            dd = (x * L0 + y * L1 + L2) * scale
            tt = (y * L0 - x * L1) * scale
            if cand_ok[i, k] and np.isfinite(dd) and np.isfinite(tt):
                usable[i, k] = True
                d[i, k] = dd
                t[i, k] = tt
                order[count] = k
                count += 1
        # RANSAC over point pairs (the same draws as the numpy path), then the refits.
        a, b = ransac_line(t[i], d[i], usable[i], order, count, rand[i], thr)
        a, b, n_in = refit_line(t[i], d[i], usable[i], a, b, thr, min_inlier_px, inlier[i], dist, srt)
        # Judge: support, scatter, extent, jump; the fitted normal.
        ns = 0
        nv = 0
        for k in range(K):
            ns += ok_image[i, k]
            nv += ok_visible[i, k]
        n_sites[i] = ns
        n_in_out[i] = n_in
        ratio[i] = n_in / max(nv, 1)
        fit = np.isfinite(b)
        fitted[i] = fit
        rr = 0.0
        ti_lo, ti_hi = np.inf, -np.inf
        ts_lo, ts_hi = np.inf, -np.inf
        for k in range(K):
            if inlier[i, k]:
                r = d[i, k] - a - b * t[i, k]
                rr += r * r
                ti_lo = min(ti_lo, t[i, k])
                ti_hi = max(ti_hi, t[i, k])
            if ok_image[i, k]:
                ts = (xy_sites[i, k, 1] * L0 - xy_sites[i, k, 0] * L1) * scale
                ts_lo = min(ts_lo, ts)
                ts_hi = max(ts_hi, ts)
        resid[i] = np.sqrt(rr / max(n_in, 1))
        span_in = ti_hi - ti_lo
        span_s = ts_hi - ts_lo
        extent_ratio[i] = span_in / span_s if (n_in >= 2 and span_s > 0) else 0.0
        e0 = (xy_sites[i, 0, 1] * L0 - xy_sites[i, 0, 0] * L1) * scale
        e1 = (xy_sites[i, K - 1, 1] * L0 - xy_sites[i, K - 1, 0] * L1) * scale
        jump[i] = max(abs(a + b * e0), abs(a + b * e1)) if fit else np.inf
        bb = b if fit else 0.0
        aa = a if fit else 0.0
        n0, n1, n2 = L0 + bb * L1, L1 - bb * L0, L2 - aa / scale
        nn3 = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        ok_i = (
            have[i]
            and fit
            and n_in >= limits[0]
            and ratio[i] >= limits[1]
            and extent_ratio[i] >= limits[2]
            and resid[i] <= limits[3]
            and jump[i] <= limits[4]
        )
        valid[i] = ok_i
        if ok_i:
            normals[i, 0], normals[i, 1], normals[i, 2] = n0 / nn3, n1 / nn3, n2 / nn3
            for k in range(K):
                if inlier[i, k]:
                    polarity[i, k] = sign[i, k]
        else:
            normals[i, :] = np.nan
    return normals, valid, n_sites, n_in_out, ratio, resid, jump, fitted, extent_ratio, inlier, polarity


@njit_cached(error_model="numpy")
def visible(
    edges: np.ndarray,
    ends_in: np.ndarray,
    segments: np.ndarray,
    n_sites: int,
    trim: float,
    margin: float,
    hulls: np.ndarray,
    hull_start: np.ndarray,
    planes: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`visible_site_mask`: sites (where :meth:`EdgeTracker.track` puts them) not hidden by a
    nearer leg nor by a polygon (the numpy reference is in hil_tests/test_edge_tracker_fast_path.py).

    edges (n, 2, 3) limb normals; ends_in (n, 2, 2, 2) their normalized extents; segments (n, 2, 3) axis
    segments, camera frame, m; margin normalized units; hulls (h, 2) the polygons' convex hulls in
    normalized coordinates, one after the other, polygon k from hull_start[k] to hull_start[k + 1];
    planes (p, 4) each polygon's plane (normal pn, pn·V₀). Returns (n·2, K) bool twice: not hidden by a
    nearer leg, hidden by a polygon."""
    n = edges.shape[0]
    K = n_sites
    legs_ok = np.ones((2 * n, K), np.bool_)
    behind = np.zeros((2 * n, K), np.bool_)
    # Per leg: its limbs with (a, b) unit, its axis ends (normalized) and depths.
    Ln = np.empty((n, 2, 3))
    ax = np.empty((n, 2))
    abv = np.empty((n, 2))
    ab2 = np.empty(n)
    for j in range(n):
        for e in range(2):
            s = np.sqrt(edges[j, e, 0] ** 2 + edges[j, e, 1] ** 2)
            for c in range(3):
                Ln[j, e, c] = edges[j, e, c] / s
        ax[j, 0] = segments[j, 0, 0] / segments[j, 0, 2]
        ax[j, 1] = segments[j, 0, 1] / segments[j, 0, 2]
        bx = segments[j, 1, 0] / segments[j, 1, 2]
        by = segments[j, 1, 1] / segments[j, 1, 2]
        abv[j, 0] = bx - ax[j, 0]
        abv[j, 1] = by - ax[j, 1]
        ab2[j] = max(abv[j, 0] ** 2 + abv[j, 1] ** 2, 1e-12)
    n_poly = planes.shape[0]
    # Outward unit normals and offsets of every hull edge.
    n_h = hulls.shape[0]
    hn = np.empty((n_h, 2))
    hc = np.empty(n_h)
    for k in range(n_poly):
        a0, a1 = hull_start[k], hull_start[k + 1]
        area2 = 0.0
        for v in range(a0, a1):
            w = v + 1 if v + 1 < a1 else a0
            area2 += hulls[v, 0] * hulls[w, 1] - hulls[w, 0] * hulls[v, 1]
        sgn = 1.0 if area2 > 0 else -1.0
        for v in range(a0, a1):
            w = v + 1 if v + 1 < a1 else a0
            ex, ey = hulls[w, 0] - hulls[v, 0], hulls[w, 1] - hulls[v, 1]
            nx, ny = ey * sgn, -ex * sgn
            s = np.sqrt(nx * nx + ny * ny)
            hn[v, 0], hn[v, 1] = nx / s, ny / s
            hc[v] = hn[v, 0] * hulls[v, 0] + hn[v, 1] * hulls[v, 1]
    for i in range(n):
        z0 = segments[i, 0, 2]
        dz = segments[i, 1, 2] - z0
        for e in range(2):
            a, b, c = edges[i, e, 0], edges[i, e, 1], edges[i, e, 2]
            s = np.sqrt(a * a + b * b)
            na, nb, nc = a / s, b / s, c / s
            x0, y0 = ends_in[i, e, 0, 0], ends_in[i, e, 0, 1]
            x1, y1 = ends_in[i, e, 1, 0], ends_in[i, e, 1, 1]
            d0 = x0 * na + y0 * nb + nc
            d1 = x1 * na + y1 * nb + nc
            x0, y0 = x0 - d0 * na, y0 - d0 * nb
            x1, y1 = x1 - d1 * na, y1 - d1 * nb
            for k in range(K):
                tk = (k + 0.5) / K
                x = x0 + tk * (x1 - x0)
                y = y0 + tk * (y1 - y0)
                # Depth of the site's own leg there (interpolated along the axis, trim included).
                z_site = z0 + (trim + (1.0 - 2.0 * trim) * tk) * dz
                hidden = False
                for j in range(n):
                    if j == i:
                        continue
                    s1 = x * Ln[j, 0, 0] + y * Ln[j, 0, 1] + Ln[j, 0, 2]
                    s2 = x * Ln[j, 1, 0] + y * Ln[j, 1, 1] + Ln[j, 1, 2]
                    t = ((x - ax[j, 0]) * abv[j, 0] + (y - ax[j, 1]) * abv[j, 1]) / ab2[j]
                    if s1 < margin and s2 < margin and t > -0.05 and t < 1.05:
                        zj = segments[j, 0, 2] + min(max(t, 0.0), 1.0) * (
                            segments[j, 1, 2] - segments[j, 0, 2]
                        )
                        if zj < z_site:
                            hidden = True
                            break
                legs_ok[2 * i + e, k] = not hidden
                for q in range(n_poly):
                    inside = True
                    for v in range(hull_start[q], hull_start[q + 1]):
                        if hn[v, 0] * x + hn[v, 1] * y - hc[v] >= margin:
                            inside = False
                            break
                    if inside:
                        z_poly = planes[q, 3] / (x * planes[q, 0] + y * planes[q, 1] + planes[q, 2])
                        if z_poly > 0 and z_poly < z_site:
                            behind[2 * i + e, k] = True
    return legs_ok, behind


@njit_cached(error_model="numpy")
def limb_pairs(
    normals: np.ndarray, valid: np.ndarray, pred: np.ndarray, ext: np.ndarray, scale: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The limb-pair check of :func:`leg_checks` (:meth:`LegEdgeTracker._leg_checks`, check 2): normals, pred (n, 2, 3) measured and
    predicted limbs, valid (n, 2), ext (n, 2, 2, 2) normalized extents, scale px per normalized unit.
    Returns seps, pseps (n, 2) px, the signed distance from the middle of each limb's extent (slid
    onto the measured / predicted line) to the other limb, and bad (n,) the legs that fail (both limbs
    valid, finite extents, and the limbs not on each other's inner side about the predicted width)."""
    n = normals.shape[0]
    seps = np.zeros((n, 2))
    pseps = np.zeros((n, 2))
    bad = np.zeros(n, np.bool_)
    Lm = np.empty((2, 3))
    Pm = np.empty((2, 3))
    mid = np.empty((2, 2))
    for i in range(n):
        if not (valid[i, 0] and valid[i, 1]):
            continue
        if not np.all(np.isfinite(ext[i])):
            continue
        for j in range(2):
            s = np.sqrt(normals[i, j, 0] ** 2 + normals[i, j, 1] ** 2)
            sp = np.sqrt(pred[i, j, 0] ** 2 + pred[i, j, 1] ** 2)
            for c in range(3):
                Lm[j, c] = normals[i, j, c] / s
                Pm[j, c] = pred[i, j, c] / sp
            mid[j, 0] = (ext[i, j, 0, 0] + ext[i, j, 1, 0]) / 2.0
            mid[j, 1] = (ext[i, j, 0, 1] + ext[i, j, 1, 1]) / 2.0
        ok = True
        for j in range(2):
            k = 1 - j
            dm = Lm[j, 0] * mid[j, 0] + Lm[j, 1] * mid[j, 1] + Lm[j, 2]
            dp = Pm[j, 0] * mid[j, 0] + Pm[j, 1] * mid[j, 1] + Pm[j, 2]
            mx, my = mid[j, 0] - dm * Lm[j, 0], mid[j, 1] - dm * Lm[j, 1]
            px, py = mid[j, 0] - dp * Pm[j, 0], mid[j, 1] - dp * Pm[j, 1]
            s_m = (Lm[k, 0] * mx + Lm[k, 1] * my + Lm[k, 2]) * scale
            s_p = (Pm[k, 0] * px + Pm[k, 1] * py + Pm[k, 2]) * scale
            seps[i, j] = s_m
            pseps[i, j] = s_p
            if not (s_m < 0 and abs(s_m) >= 0.5 * abs(s_p) - 2.0 and abs(s_m) <= 1.5 * abs(s_p) + 2.0):
                ok = False
        bad[i] = not ok
    return seps, pseps, bad


@njit_cached(error_model="numpy")
def leg_checks(
    normals: np.ndarray,
    valid: np.ndarray,
    residual: np.ndarray,
    jump: np.ndarray,
    pred: np.ndarray,
    ext: np.ndarray,
    confirmed: np.ndarray,
    scale: float,
    factor: float,
    floor_px: float,
    lonely_px: float,
) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """The decisions of :meth:`LegEdgeTracker._leg_checks` (which applies them and words the reasons):
    normals (n·2, 3) the tracked limbs; valid, residual, jump (n·2,) their flags, RMS residuals and
    jumps, px; pred (n, 2, 3), ext (n, 2, 2, 2) as :func:`limb_pairs`; confirmed (n, 2) the limbs
    valid in the last frame; scale px per normalized unit; factor, floor_px the residual test;
    lonely_px the largest jump of an edge whose other limb is lost.
    Returns why (n·2,) int64 — 0 kept, 1 residual > max(floor_px, factor × the valid edges' median),
    2 the leg's limbs inconsistent, 3 the other limb lost and this edge not valid in the last frame,
    4 the other limb lost and this edge jumped more than lonely_px —; the median residual (NaN with
    fewer than three valid edges: no residual test); seps, pseps (n, 2) of :func:`limb_pairs`, on the
    flags left by the residual test."""
    m = valid.shape[0]
    n = m // 2
    ok = valid.copy()
    why = np.zeros(m, np.int64)
    cnt = 0
    for k in range(m):
        cnt += ok[k]
    med = np.nan
    if cnt >= 3:
        r = np.empty(cnt)
        c = 0
        for k in range(m):
            if ok[k]:
                r[c] = residual[k]
                c += 1
        r.sort()
        h = cnt // 2
        med = r[h] if cnt % 2 else (r[h - 1] + r[h]) / 2.0
        limit = max(floor_px, factor * med)
        for k in range(m):
            if ok[k] and residual[k] > limit:
                ok[k] = False
                why[k] = 1
    # A pair needs both limbs valid: the normals of the edges just refused are never read.
    seps, pseps, bad = limb_pairs(normals.reshape(n, 2, 3), ok.reshape(n, 2), pred, ext, scale)
    for i in range(n):
        if bad[i]:
            for j in range(2):
                ok[2 * i + j] = False
                why[2 * i + j] = 2
    for i in range(n):
        for j in range(2):
            k = 2 * i + j
            if ok[k] and not ok[2 * i + 1 - j]:
                if not confirmed[i, j]:
                    why[k] = 3
                elif not (jump[k] <= lonely_px):
                    why[k] = 4
    return why, med, seps, pseps


@njit_cached(error_model="numpy")
def model_edges(seg_cam: np.ndarray, radius_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Limb normals and their normalized image extents of cylinders, as :func:`lines.limb_normals`
    and :func:`lines.limb_segments` without trim: seg_cam (n, 2, 3) axis segments, camera frame, m;
    radius_m (n,). Returns normals (n, 2, 3) (NaN for a leg containing the camera centre) and
    xy (n, 2 edges, 2 ends, 2) = the limb segment ends divided by their depth, NaN for an end at a
    depth ≤ 1e-6 m (at or behind the camera)."""
    n = seg_cam.shape[0]
    normals = np.empty((n, 2, 3))
    xy = np.empty((n, 2, 2, 2))
    for i in range(n):
        a = seg_cam[i, 0]
        b = seg_cam[i, 1]
        u0, u1, u2 = b[0] - a[0], b[1] - a[1], b[2] - a[2]
        un = np.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
        u0, u1, u2 = u0 / un, u1 / un, u2 / un
        # h = a × u (plucker_from_points), then limb_normals re-normalizes u (a no-op up to rounding).
        h0, h1, h2 = a[1] * u2 - a[2] * u1, a[2] * u0 - a[0] * u2, a[0] * u1 - a[1] * u0
        un2 = np.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
        u0, u1, u2 = u0 / un2, u1 / un2, u2 / un2
        d = np.sqrt(h0 * h0 + h1 * h1 + h2 * h2)
        R = radius_m[i]
        hn0, hn1, hn2 = h0 / d, h1 / d, h2 / d
        sin_t = R / d
        cos_t = np.sqrt(1.0 - sin_t**2)
        w0, w1, w2 = u1 * hn2 - u2 * hn1, u2 * hn0 - u0 * hn2, u0 * hn1 - u1 * hn0
        for j in range(2):
            sg = -1.0 if j == 0 else 1.0
            c = sg * cos_t
            nv0 = c * hn0 - sin_t * w0
            nv1 = c * hn1 - sin_t * w1
            nv2 = c * hn2 - sin_t * w2
            if not (d > R):
                nv0 = nv1 = nv2 = np.nan
            normals[i, j, 0], normals[i, j, 1], normals[i, j, 2] = nv0, nv1, nv2
            for e in range(2):
                p = seg_cam[i, e]
                z = p[2] + R * nv2
                if z > 1e-6:
                    xy[i, j, e, 0] = (p[0] + R * nv0) / z
                    xy[i, j, e, 1] = (p[1] + R * nv1) / z
                else:  # at or behind the camera: no image (as LegEdgeTracker.predict_from_segments)
                    xy[i, j, e, 0] = xy[i, j, e, 1] = np.nan
    return normals, xy


@njit_cached(error_model="numpy")
def measurable(vis: np.ndarray, inside: np.ndarray, min_inliers: int, min_extent_ratio: float) -> np.ndarray:
    """:func:`measurable_edges`: vis, inside (m, K) bool → (m,) bool."""
    m, K = vis.shape
    out = np.zeros(m, np.bool_)
    for i in range(m):
        nv = 0
        v_lo, v_hi, s_lo, s_hi = K, -1, K, -1
        for k in range(K):
            if inside[i, k]:
                s_lo = min(s_lo, k)
                s_hi = max(s_hi, k)
                if vis[i, k]:
                    nv += 1
                    v_lo = min(v_lo, k)
                    v_hi = max(v_hi, k)
        if s_hi < 0:
            span = 0.0
        elif v_hi < 0:
            span = -np.inf
        else:
            span = (v_hi - v_lo) / (s_hi - s_lo)  # inf or NaN for a single site, as there
        out[i] = nv >= min_inliers and span >= min_extent_ratio
    return out


@njit_cached(error_model="numpy")
def predict(last: np.ndarray, last_valid: np.ndarray, model: np.ndarray) -> np.ndarray:
    """Each edge's prediction: its last measurement (oriented like the model, :func:`lines.align_sign`)
    where it was valid, else the model. last, model (n, 2, 3); last_valid (n, 2) → (n, 2, 3)."""
    n = model.shape[0]
    out = model.copy()
    for i in range(n):
        for j in range(2):
            if last_valid[i, j]:
                dot = (
                    last[i, j, 0] * model[i, j, 0]
                    + last[i, j, 1] * model[i, j, 1]
                    + last[i, j, 2] * model[i, j, 2]
                )
                s = -1.0 if dot < 0 else 1.0  # a zero dot (or NaN) keeps the sign
                for c in range(3):
                    out[i, j, c] = last[i, j, c] * s
    return out


@njit_cached(error_model="numpy")
def leg_lines(
    normals: np.ndarray, valid: np.ndarray, radius_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Measurement's features from the tracked edges: normals (n, 2, 3) (any values where not
    valid), valid (n, 2), radius_m (n,). Returns edges (n, 2, 3), zero where not valid, and the axis
    direction u and moment h (n, 3) of each leg with both edges (:func:`lines.lines_from_edges`, eqs
    8, 12–13; NaN → 0 and ±inf → ±max as ``np.nan_to_num``), zero for the others."""
    n = normals.shape[0]
    edges = np.zeros((n, 2, 3))
    u = np.zeros((n, 3))
    h = np.zeros((n, 3))
    big = np.finfo(np.float64).max
    for i in range(n):
        for j in range(2):
            if valid[i, j]:
                for c in range(3):
                    edges[i, j, c] = normals[i, j, c]
        if not (valid[i, 0] and valid[i, 1]):
            continue
        a = edges[i, 0]
        b = edges[i, 1]
        # u = n¹ × n² / ‖·‖ (eq 8).
        c0, c1, c2 = a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]
        cn = np.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
        u0, u1, u2 = c0 / cn, c1 / cn, c2 / cn
        # D = −R / sinθ · (n¹ + n²)/‖n¹ + n²‖ with cosθ = ‖n¹ − n²‖ / 2 (eq 13), on unit normals.
        an = np.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
        bn = np.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2])
        a0, a1, a2 = a[0] / an, a[1] / an, a[2] / an
        b0, b1, b2 = b[0] / bn, b[1] / bn, b[2] / bn
        d0, d1, d2 = a0 - b0, a1 - b1, a2 - b2
        cos_t = min(max(np.sqrt(d0 * d0 + d1 * d1 + d2 * d2) / 2.0, 0.0), 1.0)
        sin_t = np.sqrt(1.0 - cos_t**2)
        s0, s1, s2 = a0 + b0, a1 + b1, a2 + b2
        sn = np.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
        f = -(radius_m[i] / sin_t)
        D0, D1, D2 = f * s0 / sn, f * s1 / sn, f * s2 / sn
        # h = D × u (eq 12).
        hv = (D1 * u2 - D2 * u1, D2 * u0 - D0 * u2, D0 * u1 - D1 * u0)
        uv = (u0, u1, u2)
        for c in range(3):
            x, y = uv[c], hv[c]
            u[i, c] = 0.0 if np.isnan(x) else min(max(x, -big), big)
            h[i, c] = 0.0 if np.isnan(y) else min(max(y, -big), big)
    return edges, u, h


@njit_cached(error_model="numpy")
def loop_predict(
    seg_cam: np.ndarray,
    radius_m: np.ndarray,
    last: np.ndarray,
    last_valid: np.ndarray,
    has_last: bool,
    hulls: np.ndarray,
    hull_start: np.ndarray,
    planes: np.ndarray,
    n_sites: int,
    margin: float,
    kmat: np.ndarray,
    kinv: np.ndarray,
    bounds: np.ndarray,
    min_inliers: int,
    min_extent_ratio: float,
) -> tuple[
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    bool,
]:
    """What the loop's vision (:class:`jointfree.control.runner.RenderedLegVision`) computes before it
    tracks, in one call of the kernels it made one by one: :func:`model_edges` of seg_cam (n, 2, 3)
    and radius_m (n,); the prediction (:func:`predict` of last (n, 2, 3), last_valid (n, 2) when
    has_last, else the model); the sites not hidden by a nearer leg nor by the polygons hulls,
    hull_start, planes (:func:`visible`, no trim, ``margin``); the tracker's sites on the prediction
    (:func:`sites` with kmat, kinv, bounds; none inside the image for a row without a prediction, as
    ``EdgeTracker.sites_in_image``); and the edges to re-acquire: not valid last frame and
    :func:`measurable` (min_inliers, min_extent_ratio).
    Returns model (n, 2, 3), extents (n, 2, 2, 2), pred (n, 2, 3), fresh (n, 2), mask (n·2, K), and
    the sites xy, px, nrm, tan (n·2, K, 2), in_image (n·2, K); have_all: every row has a finite
    prediction and extent (then the sites are those ``EdgeTracker.track`` computes)."""
    n = seg_cam.shape[0]
    model, ext = model_edges(seg_cam, radius_m)
    pred = predict(last, last_valid, model) if has_last else model.copy()
    legs_ok, behind = visible(pred, ext, seg_cam, n_sites, 0.0, margin, hulls, hull_start, planes)
    mask = legs_ok & ~behind
    flat = pred.reshape(2 * n, 3)
    flat_ext = ext.reshape(2 * n, 2, 2)
    xy, px, nrm, tan, ok = sites(flat, flat_ext, n_sites, kmat, kinv, bounds)
    have_all = True
    for i in range(2 * n):
        have = np.all(np.isfinite(flat[i])) and np.all(np.isfinite(flat_ext[i]))
        if not have:
            have_all = False
            ok[i, :] = False
    fresh = np.ones((n, 2), np.bool_)
    meas = measurable(mask, ok, min_inliers, min_extent_ratio)
    for i in range(n):
        for j in range(2):
            fresh[i, j] = (not (has_last and last_valid[i, j])) and meas[2 * i + j]
    return model, ext, pred, fresh, mask, xy, px, nrm, tan, ok, have_all


@njit_cached(error_model="numpy")
def loop_frame(
    img: np.ndarray,
    seg_cam: np.ndarray,
    radius_m: np.ndarray,
    last: np.ndarray,
    last_valid: np.ndarray,
    has_last: bool,
    hulls: np.ndarray,
    hull_start: np.ndarray,
    planes: np.ndarray,
    kmat: np.ndarray,
    kinv: np.ndarray,
    bounds: np.ndarray,
    iprm: np.ndarray,
    fprm: np.ndarray,
    limits: np.ndarray,
    steps32: np.ndarray,
    offs32: np.ndarray,
    ut_blur: np.ndarray,
    grid: np.ndarray,
    polarity: np.ndarray,
    chosen: np.ndarray,
    rand: np.ndarray,
    out_f: np.ndarray,
    out_b: np.ndarray,
    out_i: np.ndarray,
) -> int:
    """One frame of the loop's leg-edge vision in one call (``EdgeTracker.track_leg_frame``, which
    lays out the arguments and reads the results): :func:`loop_predict`; then, unless an edge is to
    be re-acquired or a prediction is missing, what ``EdgeTracker.track`` does with the kernels
    (:func:`sample_into` summing the profiles, :func:`search_prof`, :func:`fit_judge`), the leg-level
    checks (:func:`leg_checks`, applied: the edges refused lose their normal and residual) and the
    Measurement's features (:func:`leg_lines`) — the same arithmetic as those calls one by one.

    img (H, W) uint8; seg_cam … bounds as :func:`loop_predict`; iprm (8,) int64 = (K sites per edge,
    min_inliers, n_search, pad, first row, end row of the samples read, force_choice, smooth_across);
    fprm (10,) = (visibility margin, min_extent_ratio, min_contrast, step_px, inlier_px,
    min_inlier_px, px per normalized unit, residual factor, residual floor px, lonely_px);
    limits (5,), steps32, offs32, ut_blur, grid as :func:`search_prof` / :func:`fit_judge`; polarity
    (m·K,) learned polarities; chosen (m,) blurs; rand (m, 2H) the RANSAC draws.
    Writes out_f, out_b, out_i (float64, bool, int64; the layout of ``edge_tracker._FrameLayout``).
    Returns 0 (tracked), 1 (an edge to re-acquire: only the prediction is written) or 2 (a row
    without a finite prediction or extent: likewise)."""
    n = seg_cam.shape[0]
    m = 2 * n
    K = iprm[0]
    M = m * K
    _, ext, pred, fresh, mask, xy, px, nrm, tan, ok, have_all = loop_predict(
        seg_cam,
        radius_m,
        last,
        last_valid,
        has_last,
        hulls,
        hull_start,
        planes,
        K,
        fprm[0],
        kmat,
        kinv,
        bounds,
        iprm[1],
        fprm[1],
    )
    # out_f: pred 6n, ext 8n, normals 3m, ratio m, resid m, residual_px m, jump m, extent m,
    # cand_px 2M, edges 6n, u 3n, h 3n, next 6n, seps 2n, pseps 2n, med 1, polarity M.
    f = 0
    for v in pred.ravel():
        out_f[f] = v
        f += 1
    for v in ext.ravel():
        out_f[f] = v
        f += 1
    # out_b: fresh 2n, mask M, valid_fit m, valid m, fitted m, inlier M.
    b = 0
    any_fresh = False
    for v in fresh.ravel():
        out_b[b] = v
        any_fresh |= v
        b += 1
    for v in mask.ravel():
        out_b[b] = v
        b += 1
    if not have_all:
        return 2
    if any_fresh:
        return 1
    pxf = px.reshape(M, 2)
    nrmf = nrm.reshape(M, 2)
    searched = ok & mask
    okf = searched.reshape(M)
    # The rows the derivative and the peak test read (the step windows reach 1–2 rows further on
    # each side: search_prof reads those for the few peaks near either end of the range).
    pad, n_s, smooth = iprm[3], iprm[2], iprm[7] != 0
    d0 = pad - (3 if smooth else 2)
    d1 = pad + 2 * n_s + (4 if smooth else 3)
    tanf = tan.reshape(M, 2)
    prof = np.zeros((steps32.shape[0], M), np.float32)
    sample_into(img, pxf, nrmf, tanf, okf, steps32, offs32, d0, d1, np.zeros((0, 0), np.uint8), prof)
    lim32 = np.full(m, np.inf, np.float32)
    cand_px, cand_ok, sign, b_edge, chose = search_prof(
        prof,
        polarity,
        okf,
        lim32,
        steps32,
        n_s,
        pad,
        fprm[2],
        smooth,
        fprm[3],
        ut_blur,
        grid,
        chosen,
        iprm[6] != 0,
        K,
        pxf,
        nrmf,
        img,
        tanf,
        offs32,
        d0,
        d1,
    )
    have = np.ones(m, np.bool_)
    flat_pred = pred.reshape(m, 3)
    scale = fprm[6]
    normals, valid_fit, n_sites, n_in, ratio, resid, jump, fitted, extent_ratio, inlier, pol_new = fit_judge(
        cand_px.reshape(m, K, 2),
        cand_ok.reshape(m, K),
        flat_pred,
        kinv,
        scale,
        rand,
        xy,
        ok,
        searched,
        have,
        fprm[4],
        fprm[5],
        limits,
        sign.reshape(m, K),
    )
    residual_px = np.empty(m)
    for k in range(m):
        residual_px[k] = resid[k] if valid_fit[k] else np.nan
    confirmed = last_valid.copy() if has_last else np.zeros((n, 2), np.bool_)
    why, med, seps, pseps = leg_checks(
        normals, valid_fit, residual_px, jump, pred, ext, confirmed, scale, fprm[7], fprm[8], fprm[9]
    )
    valid = valid_fit.copy()
    for k in range(m):
        if why[k] != 0:
            valid[k] = False
            normals[k, :] = np.nan
            residual_px[k] = np.nan
    edges, u, h = leg_lines(normals.reshape(n, 2, 3), valid.reshape(n, 2), radius_m)
    for arr in (normals.ravel(), ratio, resid, residual_px, jump, extent_ratio, cand_px.ravel()):
        for v in arr:
            out_f[f] = v
            f += 1
    for arr in (edges.ravel(), u.ravel(), h.ravel()):
        for v in arr:
            out_f[f] = v
            f += 1
    # The next prediction: the measured edges where valid, this one elsewhere.
    for k in range(m):
        for c in range(3):
            out_f[f] = normals[k, c] if valid[k] else flat_pred[k, c]
            f += 1
    for arr in (seps.ravel(), pseps.ravel()):
        for v in arr:
            out_f[f] = v
            f += 1
    out_f[f] = med
    f += 1
    for v in pol_new.ravel():
        out_f[f] = v
        f += 1
    for arr in (valid_fit, valid, fitted, inlier.ravel()):
        for v in arr:
            out_b[b] = v
            b += 1
    # out_i: n_sites m, n_in m, why m, b_edge m, chose 1.
    i = 0
    for arr in (n_sites, n_in, why, b_edge):
        for v in arr:
            out_i[i] = v
            i += 1
    out_i[i] = 1 if chose else 0
    return 0


@intrinsic
def _fma(typingctx: Any, a: Any, b: Any, c: Any) -> Any:
    """``_fma(a, b, c)``: a·b + c rounded once (``llvm.fma.f64``; float64 arguments). OpenBLAS's dgemm
    kernels on x86-64 with FMA accumulate so (a₀b₀, then fma per term), hence :func:`_dot3`/:func:`_dot4`
    give numpy's ``@`` of small float64 matrices bit for bit there (elsewhere within an ulp)."""
    from numba.core import types

    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        return builder.fma(args[0], args[1], args[2])

    return sig, codegen


@njit_cached(error_model="numpy", inline="always")
def _dot3(a0: float, a1: float, a2: float, b0: float, b1: float, b2: float) -> float:
    """a·b of two 3-vectors, accumulated as numpy's ``@`` (OpenBLAS) does: a₀b₀, then fused terms."""
    return _fma(a2, b2, _fma(a1, b1, a0 * b0))  # type: ignore[call-arg]  # (numba intrinsic)


@njit_cached(error_model="numpy")
def frame_geometry(
    T: np.ndarray,
    base_m: np.ndarray,
    platform_m: np.ndarray,
    cam_T_base: np.ndarray,
    platform_T_pattern: np.ndarray,
    plate_pattern: np.ndarray,
    hull_idx: np.ndarray,
    hull_sign: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
    """The loop vision's per-frame geometry at the pose estimate T (4, 4) base_T_platform, in the
    arithmetic of the numpy it replaces (``RenderedLegVision``: the robot's ``leg_segments`` of a
    distance-leg robot, the camera and plate transforms, ``edge_tracker._polygon_arrays`` of the plate).

    base_m, platform_m (n, 3) the legs' joints (base, platform frames, m); cam_T_base, platform_T_pattern
    (4, 4); plate_pattern (k, 3) the plate outline (pattern frame, z = 0, its first three vertices
    not collinear); hull_idx (h,) int64 the vertices of its convex hull in the pattern plane, in order;
    hull_sign ±1 the sign of a hull's signed area in cv2.convexHull's order (its convention). Returns seg_cam (n, 2, 3) the axis segments and plate_cam (k, 3), camera frame, m; the plate
    as ``_polygon_arrays`` gives it — hulls (h, 2) normalized (float32-rounded, as cv2's), hull_start,
    planes (1, 4) or none when the plate is not wholly in front of the camera; the hull in cv2's
    orientation, from hull_idx[0] or hull_idx[-1] (:func:`visible` reads only its edges) — and ok:
    False when the projected hull is (nearly) degenerate, an edge-on plate (then the caller runs
    ``_polygon_arrays([plate_cam])`` itself)."""
    n = base_m.shape[0]
    seg = np.empty((n, 2, 3))
    seg_cam = np.empty((n, 2, 3))
    for i in range(n):
        for j in range(3):
            seg[i, 0, j] = base_m[i, j]
            p = platform_m[i]
            seg[i, 1, j] = _dot3(p[0], p[1], p[2], T[j, 0], T[j, 1], T[j, 2]) + T[j, 3]
        for e in range(2):
            for j in range(3):
                c = cam_T_base[j]
                seg_cam[i, e, j] = _dot3(seg[i, e, 0], seg[i, e, 1], seg[i, e, 2], c[0], c[1], c[2]) + c[3]
    # cam_T_pattern = cam_T_base @ (T @ platform_T_pattern), each a 4-term accumulation.
    M = np.empty((4, 4))
    C = np.empty((4, 4))
    for src, dst, rhs in ((T, M, platform_T_pattern), (cam_T_base, C, M)):
        for i in range(4):
            for j in range(4):
                s = src[i, 0] * rhs[0, j]
                for k in range(1, 4):
                    s = _fma(src[i, k], rhs[k, j], s)  # type: ignore[call-arg]  # (numba intrinsic)
                dst[i, j] = s
    k_v = plate_pattern.shape[0]
    plate_cam = np.empty((k_v, 3))
    z_min = np.inf
    for r in range(k_v):
        q = plate_pattern[r]
        for j in range(3):
            plate_cam[r, j] = _dot3(q[0], q[1], q[2], C[j, 0], C[j, 1], C[j, 2]) + C[j, 3]
        z_min = min(z_min, plate_cam[r, 2])
    h = hull_idx.shape[0]
    if not z_min > 1e-6 or h < 3:  # NaN fails too (not wholly in front: left out)
        return seg_cam, plate_cam, np.zeros((0, 2)), np.zeros(1, np.int64), np.zeros((0, 4)), h >= 3
    hulls = np.empty((h, 2))
    for v in range(h):
        r = hull_idx[v]
        hulls[v, 0] = np.float64(np.float32(plate_cam[r, 0] / plate_cam[r, 2]))
        hulls[v, 1] = np.float64(np.float32(plate_cam[r, 1] / plate_cam[r, 2]))
    area2 = 0.0
    for v in range(h):
        w = v + 1 if v + 1 < h else 0
        area2 += hulls[v, 0] * hulls[w, 1] - hulls[w, 0] * hulls[v, 1]
    planes = np.empty((1, 4))
    x0, y0, z0 = plate_cam[0, 0], plate_cam[0, 1], plate_cam[0, 2]
    e1x, e1y, e1z = plate_cam[1, 0] - x0, plate_cam[1, 1] - y0, plate_cam[1, 2] - z0
    e2x, e2y, e2z = plate_cam[2, 0] - x0, plate_cam[2, 1] - y0, plate_cam[2, 2] - z0
    pnx = e1y * e2z - e1z * e2y
    pny = e1z * e2x - e1x * e2z
    pnz = e1x * e2y - e1y * e2x
    planes[0, 0], planes[0, 1], planes[0, 2] = pnx, pny, pnz
    planes[0, 3] = pnx * x0 + pny * y0 + pnz * z0
    starts = np.zeros(2, np.int64)
    starts[1] = h
    if area2 * hull_sign < 0.0:  # seen from its other side: cv2's order is the reverse
        hulls = hulls[::-1].copy()
    # A plate (nearly) edge-on: cv2 may drop vertices it finds collinear; let it decide.
    return seg_cam, plate_cam, hulls, starts, planes, abs(area2) > 1e-6
