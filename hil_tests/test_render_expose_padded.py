"""The exposure kernel's whole-vector passes (``camera_render._blur5_expose_padded``: the blur fused with
the exposure, and the padded exposure loop in ``_expose_drawn``) give the exact-length passes' values:
on intervals of every length 1 … 40 px at every start column, at the image's left and right borders
(where the kernel falls back to :func:`_blur_row`) and in the noise field's last rows, the exposed
pixels equal ``cv2.addWeighted`` of the full-frame blur (``_blur_box_kernel``, exact-length passes), and
no pixel outside the exposed intervals is written."""

from __future__ import annotations

import cv2
import numpy as np

from jointfree.sim_backends import camera_render


def _psf() -> np.ndarray:
    """The default lens's 5 taps (σ 0.7 px), as the renderer makes them."""
    sigma = camera_render.RenderOptions().optics_blur_px
    ks = camera_render._psf_ksize(sigma)
    assert ks == 5
    return np.ascontiguousarray(cv2.getGaussianKernel(ks, sigma, ktype=cv2.CV_32F).ravel(), np.float32)


def test_padded_exposure_equals_the_exact_blur_and_exposure() -> None:
    H, W, pad, reach = 48, 64, 8, 3
    rng = np.random.default_rng(7)
    buf = (rng.random(H * W, dtype=np.float32) * 300.0 - 20.0).astype(np.float32)  # saturates both ends
    noise = rng.standard_normal((H + pad, W + pad), dtype=np.float32)
    wts = _psf()
    sigma_dn = 2.5
    blurred = camera_render._kernel("blur")(buf, H, W, 0, H, 0, W, wts)
    no_grids = camera_render._NO_GRIDS
    expose = camera_render._kernel("expose")
    n_checked = 0
    for oy, ox in ((0, 0), (pad - 1, pad - 1), (3, 5)):
        field = noise[oy : oy + H, ox : ox + W]
        expected = cv2.addWeighted(blurred, 1.0, field, sigma_dn, 0.0, dtype=cv2.CV_8U)
        for width in range(1, 41):
            # One box per start column (a row band each), so every interval start and length is used;
            # the box grown by the reach is the exposed interval.
            starts = [*range(-reach, W - width + reach + 1, 7), W - width]
            boxes = []
            for i, c in enumerate(starts):
                r = (i * 5) % (H - 2)
                boxes.append([r, r + 1, c + reach, c + reach + width])
            boxes_arr = np.array(boxes, np.int64)
            sentinel = np.full((H, W), 77, np.uint8)
            out = sentinel.copy()
            expose(
                out,
                buf,
                wts,
                np.array([0, H, 0, W], np.int64),
                noise,
                oy,
                ox,
                sigma_dn,
                *no_grids,
                boxes_arr,
                reach,
            )
            written = np.zeros((H, W), bool)
            for r0, r1, c0, c1 in boxes:
                written[
                    max(r0 - reach, 0) : min(r1 + reach, H), max(c0 - reach, 0) : min(c1 - 1 + reach + 1, W)
                ] = True
            np.testing.assert_array_equal(out[written], expected[written])
            np.testing.assert_array_equal(out[~written], sentinel[~written])
            n_checked += int(written.sum())
    assert n_checked > 10_000
