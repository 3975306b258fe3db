"""Moving-edge tracking of straight edges (the limbs of cylindrical legs) in grey images.

In the spirit of ViSP's ``vpMe`` moving edges: from a *predicted* line (the model, or the last
measurement), sites are sampled along the predicted edge inside the image; at each site the image is
read along the edge normal over ±``search_px`` (bilinear, averaged over three parallel profiles to
smooth along the edge), the derivative of the profile is taken, and its strongest local extremum of the
expected polarity becomes the candidate edge point. Sub-pixel position: by default a blurred step with
its own linear trend on each side is fitted to the profile around the peak (precomputed orthonormal
bases, one blur per edge chosen from a small set) — the derivative peak alone leans towards a leg's
shading by ~0.1 px; ``subpixel="parabola"`` keeps the classic parabola through the peak. Candidate
points are undistorted first and expressed in the predicted line's own frame (t along it, d across
it, px), so that each edge's fit is a straight-line regression d = α + β·t — exact for a line in
normalized coordinates, whose result is directly the interpretation-plane normal n (camera frame):
RANSAC over the candidates (at most one point per site), then least squares on the inliers with a
band tightened to 3 σ of their scatter.

Cost: on an 8-bit image a compiled kernel reads the profiles of the sites searched exactly as
``cv2.remap`` (bilinear, border replicated) would, without building its maps (``cv2.remap`` samples
float32 images and the numpy path); the rest of a frame (sites, search,
step-model fit, RANSAC and refits, checks; the visibility of each site against the other legs and
the plate; the leg-level checks) runs in a few small compiled kernels (numba,
:mod:`jointfree.vision.edge_kernels`), site by site in the arithmetic of the numpy implementation they replaced (float32 where it is float32, the
same RANSAC draws): at 12 edges × 32 sites numpy's per-call overhead, not the arithmetic, was the
cost. The numpy path is kept for what the kernels do not cover (a distorted camera, several
candidates per site, the parabola sub-pixel fit); ``EdgeTracker.use_kernels = False`` forces it for
:meth:`EdgeTracker.track` and :meth:`EdgeTracker.sites_in_image` only (the visibility, model-edge,
prediction, leg-line and limb-pair functions are always compiled; their numpy references live in the
test), and hil_tests/test_edge_tracker_fast_path.py checks that both give the same edges, flags and
reasons. Importing this module does not import numba (≈0.25 s CPU): the first kernel call does;
:func:`warm_kernels` compiles (or loads from numba's cache) every kernel with the loop's types, to be
called before the drives are enabled.
No Python loop runs over sites or over tracked edges (only over the lost ones, to say why). The
loop's vision makes a whole frame — prediction, visibility, sampling, search, fits, leg checks,
features — in one compiled call (:meth:`EdgeTracker.track_leg_frame`), the same arithmetic as the
kernels one by one (hil_tests/test_edge_tracker_loop_kernels.py), unless an edge is to be re-acquired.

A fit is only reported valid when it is well supported — enough inlier sites, a large enough inlier
ratio (against the sites predicted visible) and extent along the edge (against every site in
the image, hidden ones included), a small residual — and when it stays near the prediction (no jump larger than
``max_jump_px``). Otherwise the edge is *lost*: its normal is NaN and its valid flag False; a lost
edge is never replaced by a guess. :meth:`EdgeTracker.reacquire` runs OpenCV's line segment detector
(LSD) on a box around the lost edges' predicted extents (the full frame without extents) to find a lost
edge again from segments near its prediction, and re-tracks it; an edge LSD failed to find is only
tracked from its prediction for the next ``reacquire_every`` frames (LSD costs ~50 ms full-frame).
:func:`visible_site_mask` gives the sites the model predicts visible, for ``track``'s ``site_mask``;
an edge too little of which is predicted visible inside the image to pass the checks
(:func:`measurable_edges`, judged like ``track``'s extent check) is out of sight, not lost, and LSD is
never run for it (the plate hiding a back leg would otherwise cost an LSD search every
``reacquire_every`` frames, for ever).

:class:`LegEdgeTracker` tracks both limbs of every leg and builds the :class:`Measurement`; from the
model it also knows which sites a nearer leg (or a given occluder such as the platform plate) hides
(paper 001 §8), limits the search to under half a thin leg's width, and refuses a leg whose two limbs
are inconsistent or an edge that fits far worse than the frame's others.

Polarity (dark→bright or bright→dark across the edge) is learned per site from the last valid fit,
like ViSP: along a leg the background can change, so the sign is kept per site, not per edge.
Orientation: a fitted line has no sign; each normal is flipped to agree with its prediction, because
the control laws use oriented normals (paper 003 eqs 6–7).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from jointfree.errors import CameraError
from jointfree.numba_kernels import as_f64, lazy_module
from jointfree.vision.camera_model import CameraModel
from jointfree.vision.features import Measurement
from jointfree.vision.lines import limb_normals, limb_segments, plucker_from_points

# Three parallel profiles, px along the edge tangent: smoothing along the edge, as ViSP's 2-D masks do.
_OFFS32 = np.array([-1.0, 0.0, 1.0], dtype=np.float32)
assert len(_OFFS32) == 3, "edge_kernels.search sums exactly three profiles per site"


@dataclass(frozen=True)
class EdgeTrackerParams:
    """Tuning of :class:`EdgeTracker` (pixels, grey levels of an 8-bit image).

    Attributes:
        sites_per_edge: sample sites along each predicted edge.
        search_px: half-length of the search along the normal, px (the largest motion between frames).
        min_contrast: smallest accepted |derivative| of the smoothed profile, grey levels per px.
        candidates_per_site: local extrema kept per site (the strongest is not always the leg's).
        ransac_hypotheses: random point pairs tried per edge.
        inlier_px: distance to the line of an inlier point, px (RANSAC and the first refit).
        min_inlier_px: the final refits keep points within 3 σ of the line (σ from the inliers' median
            distance), but never a tighter band than this, px.
        min_inliers: fewest inlier sites for a valid edge.
        min_inlier_ratio: fewest inlier sites / sites inside the image and not masked as hidden.
        min_extent_ratio: smallest span of the inliers along the edge / span of the sites.
        max_residual_px: largest RMS residual of the inliers, px.
        max_jump_px: largest distance between the predicted and the fitted line over the edge, px.
        margin_px: sites closer than this to the border are not used.
        learn_polarity: keep each site's contrast sign from the last valid fit and demand it next time.
        smooth_across: derivative of the [1 2 1]-smoothed profile instead of the plain central
            difference (more noise-robust, but leans more towards shading).
        step_px: spacing of the profile samples, px.
        detrend: ``parabola`` only: remove a linear baseline of the derivative around the peak.
        subpixel: ``step`` (blurred-step model fit, default) or ``parabola``.
        seed: RANSAC randomness (same seed → same result).
    """

    sites_per_edge: int = 32
    search_px: int = 8
    min_contrast: float = 6.0
    candidates_per_site: int = 1
    ransac_hypotheses: int = 16
    inlier_px: float = 1.0
    min_inlier_px: float = 0.3
    min_inliers: int = 8
    min_inlier_ratio: float = 0.4
    min_extent_ratio: float = 0.4
    max_residual_px: float = 1.0
    max_jump_px: float = 8.0
    margin_px: float = 3.0
    learn_polarity: bool = True
    smooth_across: bool = False
    step_px: float = 1.0
    detrend: bool = True
    subpixel: str = "step"
    seed: int = 0

    def __post_init__(self) -> None:
        if self.subpixel not in ("step", "parabola"):
            raise ValueError(
                f"EdgeTrackerParams: subpixel must be 'step' or 'parabola', got {self.subpixel!r}"
            )
        if self.sites_per_edge < 3 or self.search_px < 1 or self.ransac_hypotheses < 1:
            raise ValueError("EdgeTrackerParams: sites_per_edge >= 3, search_px >= 1, ransac_hypotheses >= 1")
        if not (0 < self.step_px <= 2.0 and self.inlier_px > 0 and self.min_inlier_px > 0):
            raise ValueError("EdgeTrackerParams: step_px in (0, 2], inlier_px and min_inlier_px > 0")


@dataclass
class EdgeTrackResult:
    """One frame's tracking of m edges.

    Attributes:
        normals: (m, 3) unit interpretation-plane normals in the camera frame (oriented like the
            prediction); NaN rows for lost edges.
        valid: (m,) bool.
        n_sites: (m,) sites inside the image.
        n_inliers: (m,) inlier sites of the fit.
        inlier_ratio: (m,) n_inliers / sites inside the image and not masked as hidden.
        residual_px: (m,) RMS distance of the inliers to the fitted line, px.
        jump_px: (m,) largest distance between predicted and fitted line over the edge's extent, px.
        reason: per edge, "" when valid, else why it was lost.
        inlier_mask: (m, K, C) which candidate points (K sites, C candidates each) are inliers.
        candidates_px: (m, K, C, 2) the candidate edge points in the (distorted) image; NaN where there
            is none (a site not searched — outside the image, masked as hidden, no prediction — or
            without a contrast peak).
    """

    normals: np.ndarray
    valid: np.ndarray
    n_sites: np.ndarray
    n_inliers: np.ndarray
    inlier_ratio: np.ndarray
    residual_px: np.ndarray
    jump_px: np.ndarray
    reason: list[str]
    inlier_mask: np.ndarray
    candidates_px: np.ndarray

    def inlier_px(self, i: int) -> np.ndarray:
        """(k, 2) the inlier points of edge ``i`` in the (distorted) image, for display and logs."""
        return self.candidates_px[i][self.inlier_mask[i]]

    def quality(self, prefix: str = "edge") -> dict[str, float]:
        """Named scalars for :attr:`Measurement.quality`."""
        ok = self.valid
        return {
            f"{prefix}_valid": float(np.count_nonzero(ok)),
            f"{prefix}_lost": float(np.count_nonzero(~ok)),
            f"{prefix}_inlier_ratio_min": float(np.min(self.inlier_ratio[ok])) if ok.any() else 0.0,
            f"{prefix}_residual_px_max": float(np.max(self.residual_px[ok])) if ok.any() else float("nan"),
        }


class _FrameTrackResult(EdgeTrackResult):
    """The EdgeTrackResult of :meth:`EdgeTracker.track_leg_frame`: its ``reason`` list is written when
    first read (or pickled), from the numbers the kernel gave — most frames nobody reads it, and
    formatting it every frame cost ~25 µs of the loop's ~1 ms budget. Reading or setting it behaves as
    the plain field does (the same strings; a list one may edit)."""

    # The arguments of _frame_reasons (its own fresh arrays of that frame), until reason is read. Code
    # that edits those arrays in place (n_sites, n_inliers, inlier_ratio, jump_px…) must read
    # ``reason`` first, as _copy_row does: the reasons are made from whatever the arrays hold then.
    _reason_args: tuple[Any, ...] | None = None

    @property  # the dataclass field, made on first read
    def reason(self) -> list[str]:
        args = self.__dict__.pop("_reason_args", None)
        if args is not None:
            self.__dict__["_reason"] = _frame_reasons(*args)
        reasons: list[str] = self.__dict__["_reason"]
        return reasons

    @reason.setter
    def reason(self, value: list[str]) -> None:
        self.__dict__.pop("_reason_args", None)
        self.__dict__["_reason"] = value

    def __getstate__(self) -> dict[str, Any]:
        self.reason  # noqa: B018  (made now: the state is plain data)
        return self.__dict__


@dataclass
class LegFrame:
    """One frame of :meth:`EdgeTracker.track_leg_frame` for n legs (m = 2n edges, K sites each).

    Attributes:
        predicted: (n, 2, 3) the edges' predictions (camera frame, oriented like the model).
        extents: (n, 2, 2, 2) their normalized extents.
        fresh: (n, 2) the edges to re-acquire (not measured last frame, measurable now).
        site_mask: (m, K) the sites predicted visible (not behind a nearer leg or an occluder).
        result: the tracked edges, leg-level checks applied; None when the frame was left to the
            caller (an edge to re-acquire, or a prediction missing).
        edges, directions, moments: the Measurement's features (:func:`leg_lines`), with ``result``.
        next_prediction: (n, 2, 3) the measured edges where valid, the prediction elsewhere.
    """

    predicted: np.ndarray
    extents: np.ndarray
    fresh: np.ndarray
    site_mask: np.ndarray
    result: EdgeTrackResult | None = None
    edges: np.ndarray | None = None
    directions: np.ndarray | None = None
    moments: np.ndarray | None = None
    next_prediction: np.ndarray | None = None


class _FrameLegFrame(LegFrame):
    """The LegFrame of :meth:`EdgeTracker.track_leg_frame`: its fields, views of the frame's own outputs
    (fresh arrays nothing writes again), are made when one is first read, and then behave as the plain
    fields do (the same objects at every read; settable). The loop's vision reads none of them — it
    takes ``_outputs`` (status, params, layout, out_f, out_b, out_i) and makes only the views its
    Measurement needs (measured: the Python after the compiled call 40 → 24 µs a frame)."""

    def __init__(  # not the dataclass's: the fields are made by _made()
        self,
        status: int,
        params: EdgeTrackerParams,
        layout: _FrameLayout,
        out_f: np.ndarray,
        out_b: np.ndarray,
        out_i: np.ndarray,
    ) -> None:
        self._outputs = (status, params, layout, out_f, out_b, out_i)
        self._fields: dict[str, Any] | None = None

    def _made(self) -> dict[str, Any]:
        """The fields, made on the first call: the prediction always, the rest when tracked."""
        fields = self._fields
        if fields is None:
            status, p, lay, out_f, out_b, out_i = self._outputs
            pred, ext, fresh, mask = lay.prediction(out_f, out_b)
            fields = {"predicted": pred, "extents": ext, "fresh": fresh, "site_mask": mask}
            fields.update(result=None, edges=None, directions=None, moments=None, next_prediction=None)
            if status == 0:
                edges, _, u, h, next_prediction = lay.features(out_f, out_b)
                fields.update(
                    result=lay.result(p, out_f, out_b, out_i),
                    edges=edges,
                    directions=u,
                    moments=h,
                    next_prediction=next_prediction,
                )
            self._fields = fields
        return fields


def _made_field(name: str) -> property:
    def get(self: _FrameLegFrame) -> Any:
        return self._made()[name]

    def put(self: _FrameLegFrame, value: Any) -> None:
        self._made()[name] = value

    return property(get, put, doc=f"LegFrame.{name}, made when first read.")


for _name in (
    "predicted",
    "extents",
    "fresh",
    "site_mask",
    "result",
    "edges",
    "directions",
    "moments",
    "next_prediction",
):
    setattr(_FrameLegFrame, _name, _made_field(_name))
del _name


class _FrameLayout:
    """Where ``edge_kernels.loop_frame`` writes each result in its float64, bool and int64 outputs
    (slices, in the kernel's order), for n legs and K sites per edge."""

    def __init__(self, n: int, K: int) -> None:
        self.n, self.K = n, K
        m, M = 2 * n, 2 * n * K
        sizes_f = [
            ("pred", 6 * n),
            ("ext", 8 * n),
            ("normals", 3 * m),
            ("ratio", m),
            ("resid", m),
            ("residual_px", m),
            ("jump", m),
            ("extent", m),
            ("cand_px", 2 * M),
            ("edges", 6 * n),
            ("u", 3 * n),
            ("h", 3 * n),
            ("next", 6 * n),
            ("seps", 2 * n),
            ("pseps", 2 * n),
            ("med", 1),
            ("polarity", M),
        ]
        sizes_b = [("fresh", m), ("mask", M), ("valid_fit", m), ("valid", m), ("fitted", m), ("inlier", M)]
        sizes_i = [("n_sites", m), ("n_in", m), ("why", m), ("b_edge", m), ("chose", 1)]
        self.all_rows = np.ones(m, bool)  # every row has a prediction (read only)
        self.f, self.size_f = self._slices(sizes_f)
        self.b, self.size_b = self._slices(sizes_b)
        self.i, self.size_i = self._slices(sizes_i)
        # Per-frame constants of EdgeTracker._run_leg_frame: sizes, shapes, the flag's index.
        self.m, self.M, self.mK, self.m1 = m, M, (m, K), (m,)
        self.chose = self.i["chose"].start

    def prediction(
        self, out_f: np.ndarray, out_b: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Views of one frame's outputs: predicted (n, 2, 3), extents (n, 2, 2, 2), fresh (n, 2),
        site_mask (m, K) (:class:`LegFrame`)."""
        n, f, b = self.n, self.f, self.b
        return (
            out_f[f["pred"]].reshape(n, 2, 3),
            out_f[f["ext"]].reshape(n, 2, 2, 2),
            out_b[b["fresh"]].reshape(n, 2),
            out_b[b["mask"]].reshape(self.m, self.K),
        )

    def features(
        self, out_f: np.ndarray, out_b: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Views of one tracked frame's outputs: the Measurement's edges (n, 2, 3), edge_valid (n, 2),
        directions (n, 3), moments (n, 3), and the next prediction (n, 2, 3)."""
        n, f = self.n, self.f
        return (
            out_f[f["edges"]].reshape(n, 2, 3),
            out_b[self.b["valid"]].reshape(n, 2),
            out_f[f["u"]].reshape(n, 3),
            out_f[f["h"]].reshape(n, 3),
            out_f[f["next"]].reshape(n, 2, 3),
        )

    def result(
        self, p: EdgeTrackerParams, out_f: np.ndarray, out_b: np.ndarray, out_i: np.ndarray
    ) -> _FrameTrackResult:
        """One tracked frame's EdgeTrackResult (views of its outputs; reasons worded when read,
        tuning ``p``)."""
        f, b, i = self.f, self.b, self.i
        m, K = self.m, self.K
        res = _FrameTrackResult(
            normals=out_f[f["normals"]].reshape(m, 3),
            valid=out_b[b["valid"]],
            n_sites=out_i[i["n_sites"]],
            n_inliers=out_i[i["n_in"]],
            inlier_ratio=out_f[f["ratio"]],
            residual_px=out_f[f["residual_px"]],
            jump_px=out_f[f["jump"]],
            reason=[],
            inlier_mask=out_b[b["inlier"]].reshape(m, K, 1),
            candidates_px=out_f[f["cand_px"]].reshape(m, K, 1, 2),
        )
        # The reasons, from this frame's own arrays (fresh outputs, never written again), when read.
        res._reason_args = (p, self, out_f, out_b, out_i)
        return res

    @staticmethod
    def _slices(sizes: list[tuple[str, int]]) -> tuple[dict[str, slice], int]:
        out: dict[str, slice] = {}
        at = 0
        for name, size in sizes:
            out[name] = slice(at, at + size)
            at += size
        return out, at


def measurable_edges(site_mask: Any, params: EdgeTrackerParams, in_image: Any = None) -> np.ndarray:
    """(m,) bool: the edges whose visible sites could pass :meth:`EdgeTracker.track`'s checks at all —
    at least ``min_inliers`` visible sites inside the image, spanning at least ``min_extent_ratio`` of
    the sites inside the image (track's extent check, same denominator). The others are predicted
    hidden: not lost, out of sight.

    Args:
        site_mask: (m, K) bool, the sites predicted visible (e.g. :func:`visible_site_mask`, which
            ignores the image bounds).
        params: the tracker's tuning.
        in_image: (m, K) bool, the sites inside the image (:meth:`EdgeTracker.sites_in_image`, for the
            predictions the mask was made for); None: all (then the span is judged over all K sites).
    """
    vis = np.asarray(site_mask, dtype=bool)
    vis = vis.reshape(vis.shape[0], -1)
    m, K = vis.shape
    inside = np.ones((m, K), bool) if in_image is None else np.asarray(in_image, dtype=bool).reshape(m, K)
    # Sites are evenly spaced along the edge: their index is their position t along it (the span of
    # the visible sites inside the image over that of the sites inside the image; compiled).
    out: np.ndarray = _kernel("measurable")(
        _as_bool(vis),
        _as_bool(inside),
        int(params.min_inliers),
        float(params.min_extent_ratio),
    )
    return out


def _span(mask: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(m,) extent max − min of ``t`` (m, N) over ``mask`` (m, N) per row; −inf for an empty row.
    Shared by :meth:`EdgeTracker.track`'s extent check and :func:`measurable_edges`."""
    return np.asarray(np.where(mask, t, -np.inf).max(axis=1) - np.where(mask, t, np.inf).min(axis=1))


def _unit2(v: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _check_image(image: Any, camera: CameraModel) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim != 2:
        raise CameraError(f"edge tracker: expected a grey H×W image, got shape {img.shape}")
    if img.shape != (camera.height, camera.width):
        raise CameraError(
            f"edge tracker: image is {img.shape[1]}×{img.shape[0]}, the camera model is {camera.width}×{camera.height}"
        )
    if img.dtype != np.uint8 and img.dtype != np.float32:
        img = img.astype(np.float32)
    if img.dtype != np.uint8 and not np.isfinite(img).all():
        # NaN/inf would turn into profile values that every check then has to survive; refuse it here.
        raise CameraError("edge tracker: the image has non-finite (NaN or inf) pixel values")
    return img


_PAD = 6  # extra profile samples on each side of the search range
_WIN = 4  # half-window of the step model, samples
# σ of the edge blur in a profile, px: the pixel box ⊗ bilinear sampling alone give ≈ 0.55; a real lens
# (or the simulator's optics) adds 0.5–1 px. Each edge picks the σ that fits its sites best.
_BLURS_PX = (0.55, 0.9, 1.4)
# Calls of :meth:`EdgeTracker.track` (not frames: LegEdgeTracker's first frame from the model and a
# re-acquisition each add one) between two choices of each edge's blur.
_BLUR_REFRESH = 30
# The leg-level residual check (LegEdgeTracker._leg_checks): an edge whose residual exceeds this many
# times the frame's median, and the floor, px, is lost.
_RESIDUAL_FACTOR = 4.0
_RESIDUAL_FLOOR_PX = 0.25


def _step_grid(step_px: float) -> np.ndarray:
    """Edge offsets δ tried by the step model, px (±0.8 sample around the derivative peak)."""
    return np.linspace(-0.8, 0.8, 9) * step_px


def _step_model_bases(step_px: float) -> np.ndarray:
    """(2W+1, B·G·4) orthonormal bases of the step model, one (2W+1, 4) block per edge blur σ of
    _BLURS_PX and offset δ of the grid, side by side: a window p fits the model (δ, σ) with residual
    ‖p‖² − ‖Uᵀp‖², so that one matrix product scores every blur and offset of every site at once."""
    from math import erf, sqrt

    t = np.arange(-_WIN, _WIN + 1) * step_px
    blocks = []
    for sigma in _BLURS_PX:
        for d in _step_grid(step_px):
            x = t - d
            phi = np.array([0.5 * (1.0 + erf(v / (sigma * sqrt(2.0)))) for v in x])
            A = np.column_stack([np.ones_like(x), np.minimum(x, 0.0), np.maximum(x, 0.0), phi])
            blocks.append(np.linalg.qr(A)[0])
    return np.ascontiguousarray(np.concatenate(blocks, axis=1))


# The compiled kernels (:mod:`jointfree.vision.edge_kernels`), imported with numba on first use.
_kernels = lazy_module("jointfree.vision.edge_kernels")


def _kernel(name: str) -> Any:
    """The compiled kernel ``edge_kernels.<name>`` (numba's dispatcher: ``.signatures``,
    ``.py_func``). Every argument is a C-contiguous writable array (:func:`as_f64`, :func:`_as_bool`)
    or a Python scalar, so that each kernel has one signature per image dtype (:func:`warm_kernels`
    compiles them, or loads them from numba's cache, before a loop)."""
    return getattr(_kernels(), name)


_I64_CHAR = np.dtype(np.int64).char  # the kernels' int64 arrays ("l" on Linux)

#: how many :meth:`EdgeTracker._draws` calls' worth of fresh draws one generator call makes
_DRAW_BATCH = 8


KERNEL_NAMES = (
    "sites",
    "sample_u8",
    "search",
    "fit_judge",
    "visible",
    "leg_checks",
    "model_edges",
    "measurable",
    "predict",
    "leg_lines",
    "loop_frame",
    "frame_geometry",
)
"""Every kernel of :mod:`jointfree.vision.edge_kernels` the tracker calls on the loop's (uint8) images, for
:func:`warm_kernels` and its tests (``ransac_line`` and ``refit_line`` are compiled into ``fit_judge``, ``limb_pairs`` into ``leg_checks``;
``maps`` builds the ``cv2.remap`` maps for float32 images only, compiled on their first use)."""


def _as_bool(a: Any) -> np.ndarray:
    """``a`` as a C-contiguous writable bool array (a read-only mask would compile another variant)."""
    if type(a) is np.ndarray and a.dtype == np.bool_ and a.flags.carray:
        return a
    return np.require(a, np.bool_, ("C", "W"))


def _sites_on(ends: np.ndarray, K: int) -> np.ndarray:
    """(m, 2, 2) segment ends → (m, K, 2) K evenly spaced sites (cell centres) along each."""
    t = (np.arange(K) + 0.5) / K
    return np.asarray(ends[:, None, 0] + t[None, :, None] * (ends[:, None, 1] - ends[:, None, 0]))


class EdgeTracker:
    """Tracks m straight edges frame after frame from predictions (see the module docstring).

    Args:
        camera: intrinsics of the images (their size must match).
        params: tuning.
    """

    def __init__(self, camera: CameraModel, params: EdgeTrackerParams | None = None) -> None:
        self.camera = camera
        self.params = params or EdgeTrackerParams()
        self._rng = np.random.default_rng(self.params.seed)
        self._polarity: np.ndarray | None = None  # (m, K) in {-1, 0, +1}
        self._blur_edge: np.ndarray | None = None  # (m,) index into _BLURS_PX per edge, −1: none yet
        self._blur_age = 0
        s = self.params.search_px
        self._set_steps(s)
        self._lsd: Any = None
        # Per-edge LSD back-off (see :meth:`reacquire`): an edge that LSD failed to re-acquire is not
        # searched with LSD again before ``reacquire_every`` frames (calls of :meth:`track`).
        self._frame = 0
        self._lsd_failed: np.ndarray | None = None  # (m,) frame of each edge's last failed LSD search
        self.reacquire_every = 10
        self.lsd_runs = 0  # how many times :meth:`reacquire` ran the line segment detector
        # The compiled kernels (same results as the numpy path, which serves distorted cameras,
        # several candidates per site, the parabola sub-pixel fit, and tests comparing both).
        self.use_kernels = True
        self._pixel_scale = float(camera.pixel_scale)
        # Writable copies of the (read-only) intrinsics for the kernels: a read-only array is another
        # numba type, i.e. another compiled variant.
        self._K = np.array(camera.K, dtype=np.float64)
        self._K_inv = np.array(camera.K_inv, dtype=np.float64)
        self._limits_of: tuple[EdgeTrackerParams, np.ndarray] | None = None  # (params, their limits)
        self._sites_memo: tuple[Any, tuple[np.ndarray, ...]] | None = None  # see :meth:`_sites`
        self._frame_layout: _FrameLayout | None = None  # see :meth:`track_leg_frame`
        self._loop_frame_kernel: Any = None  # edge_kernels.loop_frame, once it is first used
        # Draws made and not yet used: _draw_buf from _draw_at on (see :meth:`_draws`).
        self._draw_buf: np.ndarray | None = None
        self._draw_at = 0

    def _set_steps(self, search_px: int) -> None:
        h = self.params.step_px
        n = round(search_px / h)
        self._n_search = n
        # Profile positions along the normal, px: the search range ±n plus _PAD samples each side for
        # the derivative and the step-model window.
        self._steps = np.arange(-n - _PAD, n + _PAD + 1, dtype=float) * h
        self._steps32 = self._steps.astype(np.float32)
        # The profile rows the search reads (edge_kernels.search): the step-model window (±_WIN)
        # around the searched steps −n … n, i.e. rows _PAD − _WIN … _PAD + 2n + _WIN.
        assert _PAD >= _WIN >= 3, "the derivative, the peak test and the step window stay inside _PAD"
        self._row0, self._row1 = _PAD - _WIN, _PAD + 2 * n + _WIN + 1
        # The in-image test of _in_image as (lo, x_hi, y_hi), px, for the site kernel.
        lo = self.params.margin_px - 0.5 + self._steps[-1] + 1.5
        cam = self.camera
        self._bounds = np.array([lo, cam.width - 0.5 - lo, cam.height - 0.5 - lo])
        self._grid = _step_grid(h)
        self._n_grid = len(self._grid)
        # edge_kernels.loop_frame's integer and float parameters (see there); [6] is set per frame.
        p = self.params
        self._frame_iprm = np.array(
            [p.sites_per_edge, p.min_inliers, n, _PAD, self._row0, self._row1, 0, int(p.smooth_across)],
            dtype=np.int64,
        )
        self._frame_fprm = np.array(
            [
                visibility_margin(cam),
                p.min_extent_ratio,
                p.min_contrast,
                h,
                p.inlier_px,
                p.min_inlier_px,
                float(cam.pixel_scale),
                _RESIDUAL_FACTOR,
                _RESIDUAL_FLOOR_PX,
                0.0,  # lonely_px: per call
            ]
        )
        if self.params.subpixel == "step":
            U = _step_model_bases(h)  # (L, B·G·4), columns (σ, δ, basis vector)
            L_ = U.shape[0]
            # Rows (basis vector, σ, δ): the squared projections then sum over the first axis.
            self._step_UT = np.ascontiguousarray(U.reshape(L_, -1, 4).transpose(2, 1, 0).reshape(-1, L_))
            # The same per blur, (4·G, L) each, for frames where each edge keeps its blur.
            UT4 = self._step_UT.reshape(4, len(_BLURS_PX), -1, L_)
            self._step_UT_blur = [
                np.ascontiguousarray(UT4[:, b].reshape(-1, L_)) for b in range(len(_BLURS_PX))
            ]
            # For the search kernel: (σ, basis vector · G + δ, window sample).
            self._step_UT_kernel = np.ascontiguousarray(
                UT4.transpose(1, 0, 2, 3).reshape(len(_BLURS_PX), -1, L_)
            )

    def reset(self) -> None:
        """Forget the learned polarities and blurs (e.g. after re-initializing from the model)."""
        self._polarity = None
        self._blur_edge = None

    # -- sampling -----------------------------------------------------------------------------
    def _sites(self, normals: np.ndarray, extents_xy: np.ndarray | None) -> tuple[np.ndarray, ...]:
        """Sites along each predicted line: normalized points, pixels, pixel normal and tangent.

        Returns xy (m, K, 2), px (m, K, 2), nrm (m, K, 2), tan (m, K, 2), ok (m, K) bool.
        """
        cam, p = self.camera, self.params
        m, K = normals.shape[0], p.sites_per_edge
        if self._kernels_apply() and extents_xy is not None:
            nv = as_f64(normals)
            ends_in = as_f64(extents_xy).reshape(m, 2, 2)
            # The loop's vision asks for the same sites twice a frame (sites_in_image, then track):
            # the last ones are kept with their inputs (and bounds: search_px may change them).
            key = (nv.tobytes(), ends_in.tobytes(), self._bounds.tobytes(), K)
            if self._sites_memo is not None and self._sites_memo[0] == key:
                return self._sites_memo[1]
            # Positional: numba's keyword dispatch is slow (order: normals, ends_in, n_sites, kmat,
            # kinv, bounds).
            out: tuple[np.ndarray, ...] = _kernel("sites")(
                nv, ends_in, int(K), self._K, self._K_inv, self._bounds
            )
            # Shared with the next caller: track() and sites_in_image() never change them in place
            # (and the kernels take writable arrays: read-only ones would compile other variants).
            self._sites_memo = (key, out)
            return out
        if extents_xy is None:
            ends_px = cam.normal_to_border_points(normals)  # (m, 2, 2) undistorted pixels
            h = np.concatenate([ends_px, np.ones((m, 2, 1))], axis=-1) @ cam.K_inv.T
            with np.errstate(invalid="ignore", divide="ignore"):
                ends = h[..., :2] / h[..., 2:3]
        else:
            ends = np.asarray(extents_xy, dtype=float).reshape(m, 2, 2)
            # Snap the given extent onto the predicted line (its endpoints may come from the axis).
            nn = normals / np.linalg.norm(normals[:, :2], axis=1, keepdims=True)
            d = np.einsum("mek,mk->me", ends, nn[:, :2]) + nn[:, None, 2]
            ends = ends - d[..., None] * nn[:, None, :2]
        xy = _sites_on(ends, K)  # (m, K, 2)
        flat = xy.reshape(-1, 2)
        px = cam.denormalize(flat)
        if not cam.has_distortion:
            # Straight image line: its pixel normal is (a, b) of l = K⁻ᵀ n, pointing to n·(x, y, 1) > 0.
            l2 = (normals @ cam.K_inv)[:, :2]
            nrm_e = _unit2(l2)
            nrm = np.repeat(nrm_e, K, axis=0)
            tan = np.stack([-nrm[:, 1], nrm[:, 0]], axis=1)
        else:
            # Local pixel tangent and normal of the curved image of the line.
            line_dir = _unit2(ends[:, 1] - ends[:, 0])  # (m, 2) normalized coordinates
            eps = 1e-4
            tdir = np.repeat(line_dir, K, axis=0)
            tan = _unit2(cam.denormalize(flat + eps * tdir) - px)
            nrm = np.stack([-tan[:, 1], tan[:, 0]], axis=1)
            # Orient the pixel normal towards the positive side of the plane (n · (x, y, 1) > 0).
            n2 = np.repeat(normals[:, :2], K, axis=0)
            flip = np.sum(nrm * (cam.denormalize(flat + eps * _unit2(n2)) - px), axis=1) < 0
            nrm[flip] *= -1.0
        return (
            xy,
            px.reshape(m, K, 2),
            nrm.reshape(m, K, 2),
            tan.reshape(m, K, 2),
            self._in_image(px).reshape(m, K),
        )

    def _draws(self, m: int, cols: int) -> np.ndarray:
        """(m, cols) the next uniform draws of the tracker's generator (the RANSAC pairs): the ones
        handed back by :meth:`_give_back` first, then fresh ones — the same stream either way
        (``Generator.random`` draws one double after another). Fresh ones are drawn
        :data:`_DRAW_BATCH` calls' worth at a time (one generator call instead of eight: ~3 µs a frame
        of the loop's vision); those not yet used wait in ``_draw_buf`` from ``_draw_at`` on (a moving
        index: slicing the rest off every call cost ~1 µs more). The arrays returned are views of a
        buffer never written again (a new one is made when it runs out)."""
        need = m * cols
        buf, at = self._draw_buf, self._draw_at
        if buf is None or buf.size - at < need:
            fresh = self._rng.random(need * _DRAW_BATCH)
            buf = fresh if buf is None or at >= buf.size else np.concatenate([buf[at:], fresh])
            self._draw_buf, at = buf, 0
        self._draw_at = at + need
        return buf[at : at + need].reshape(m, cols)

    def _give_back(self, drawn: np.ndarray) -> None:
        """Return unused draws of :meth:`_draws` (the last ones taken): the next call takes them."""
        flat = drawn.reshape(-1)
        buf, at = self._draw_buf, self._draw_at
        rest = buf[at:] if buf is not None and at < buf.size else None
        self._draw_buf = flat.copy() if rest is None else np.concatenate([flat, rest])
        self._draw_at = 0

    def _kernels_apply(self) -> bool:
        """Whether :meth:`track` runs the compiled kernels: the default tuning (one candidate per
        site, the step-model fit) on a camera without distortion."""
        p = self.params
        return (
            self.use_kernels
            and not self.camera.has_distortion
            and p.candidates_per_site == 1
            and p.subpixel == "step"
        )

    def _in_image(self, px: np.ndarray) -> np.ndarray:
        """(M,) bool: the sites ``px`` (M, 2) whose whole search window lies inside the image (with
        ``margin_px``) — the sites :meth:`track` can use."""
        cam, p = self.camera, self.params
        reach = self._steps[-1] + 1.5
        lo = p.margin_px - 0.5 + reach
        ok = (
            (px[:, 0] >= lo)
            & (px[:, 1] >= lo)
            & (px[:, 0] <= cam.width - 0.5 - lo)
            & (px[:, 1] <= cam.height - 0.5 - lo)
        )
        return np.asarray(ok & np.all(np.isfinite(px), axis=1))

    def sites_in_image(self, predicted: Any, extents_xy: Any = None) -> np.ndarray:
        """(m, K) bool: which of :meth:`track`'s sites for ``predicted`` (m, 3) and ``extents_xy``
        (m, 2, 2) (as passed to it) lie inside the image — False for rows without a prediction. For
        :func:`measurable_edges`."""
        pred = as_f64(predicted).reshape(-1, 3)
        m, K = pred.shape[0], self.params.sites_per_edge
        ext = None if extents_xy is None else as_f64(extents_xy).reshape(m, 2, 2)
        have = np.isfinite(pred).all(axis=1)
        if ext is not None:
            have &= np.isfinite(ext).all(axis=(1, 2))
        if ext is not None and have.all():
            return self._sites(pred, ext)[4].copy()  # the caller's own (the sites are kept, see _sites)
        out = np.zeros((m, K), bool)
        if have.any():
            e = None if ext is None else ext[have]
            out[have] = self._sites(pred[have], e)[4]
        return out

    def _search(
        self,
        img: np.ndarray,
        px: np.ndarray,
        nrm: np.ndarray,
        tan: np.ndarray,
        ok: np.ndarray,
        pol: np.ndarray,
        limit_px: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Candidate edge points along each site's normal, all sites of all edges at once.

        Arrays are laid out profile-position-first, (S, M) for M = m·K sites: every step is then an
        operation on whole rows, which numpy vectorizes (reductions over a short last axis do not).

        Returns cand_px (m, K, C, 2), cand_ok (m, K, C) bool, cand_sign (m, K, C) contrast signs.
        """
        p = self.params
        m, K = ok.shape
        M = m * K
        steps = self._steps32
        S = len(steps)
        okf = ok.reshape(M)
        b = px.reshape(M, 2).astype(np.float32)
        b[~okf] = 0.0
        nv = nrm.reshape(M, 2).astype(np.float32)
        tv = tan.reshape(M, 2).astype(np.float32)
        # Sample positions (S steps, 3 parallel profiles, M sites): site + step·normal + offset·tangent.
        offs = _OFFS32
        P = len(offs)
        maps = []
        for c in (0, 1):
            mp = np.empty((S, P, M), np.float32)
            np.multiply(steps[:, None, None], nv[:, c], out=mp)
            mp += b[:, c] + offs[:, None] * tv[:, c]
            maps.append(mp.reshape(S, P * M))
        raw = cv2.remap(img, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        raw3 = raw.reshape(S, P, M)
        prof = raw3[:, 0].astype(np.float32)  # (S, M): P× the mean profile
        for j in range(1, P):
            prof += raw3[:, j]
        if P != 3:
            prof *= np.float32(3.0 / P)  # the thresholds are set for the sum of three
        h = p.step_px
        # Derivative per px (g[k] at profile index k + 2): the central difference, or that of the
        # [1 2 1]-smoothed profile, (2 (I₊₁ − I₋₁) + (I₊₂ − I₋₂)) / 8; /3 for the sum of three profiles.
        if p.smooth_across:
            g = (2.0 * (prof[3:-1] - prof[1:-3]) + (prof[4:] - prof[:-4])) * np.float32(1.0 / (24.0 * h))
        else:
            g = (prof[3:-1] - prof[1:-3]) * np.float32(1.0 / (6.0 * h))
        polf = pol.reshape(M).astype(np.float32)
        score = np.where(polf == 0, np.abs(g), g * polf)
        # Local maxima above the contrast threshold within ±search: rows lo … lo + 2n of score[1:-1]
        # (profile indices _PAD − n … _PAD + n, i.e. steps −n … +n).
        n = self._n_search
        lo = _PAD - 3
        inner = score[1 + lo : 2 + lo + 2 * n]
        is_peak = (
            (inner >= score[lo : 1 + lo + 2 * n])
            & (inner > score[2 + lo : 3 + lo + 2 * n])
            & (inner >= p.min_contrast)
        )
        if limit_px is not None:
            # Per-edge search limit (e.g. under half a thin leg's width, so an edge cannot jump to the
            # leg's other limb).
            pos = np.abs(steps[_PAD : _PAD + 2 * n + 1])
            lim = np.repeat(np.asarray(limit_px, dtype=np.float32), K)
            is_peak &= pos[:, None] <= lim
        masked = np.where(is_peak, inner, -np.inf)
        C = p.candidates_per_site
        cols = np.arange(M)
        idx = masked.argmax(axis=0)[None] if C == 1 else np.argpartition(-masked, C - 1, axis=0)[:C]
        cand_ok = (masked[idx, cols] > -np.inf) & okf  # (C, M)
        gi = idx + 1 + lo  # score index of the peak; its profile index is gi + 2
        if p.subpixel == "step":
            delta = self._step_refine(prof, gi + 2, cand_ok)
        else:
            delta = self._parabola(score, gi)
        s_pos = steps[gi + 2] + delta  # (C, M) px along the normal
        cand = px.reshape(1, M, 2) + s_pos[..., None] * nrm.reshape(1, M, 2)  # (C, M, 2)
        cand[~cand_ok] = np.nan  # a site not searched, or without a peak, has no candidate
        sign = np.sign(g[gi, cols])
        return (
            cand.transpose(1, 0, 2).reshape(m, K, C, 2),
            cand_ok.T.reshape(m, K, C),
            sign.T.reshape(m, K, C),
        )

    def _parabola(self, score: np.ndarray, gi: np.ndarray) -> np.ndarray:
        """Sub-pixel offset (px) of the derivative peak ``gi`` (C, M) of ``score`` (S', M): a parabola
        through it and its neighbours, optionally after removing a linear baseline (``detrend``)."""
        p = self.params
        cols = np.arange(score.shape[1])
        g0, gm, gp = score[gi, cols], score[gi - 1, cols], score[gi + 1, cols]
        if p.detrend:
            # The local slope of the profile on each side of the edge (shading of the leg, background
            # texture): a linear baseline through the derivative 3 samples before and after the peak.
            last = score.shape[0] - 1
            b_lo = score[np.clip(gi - 3, 0, last), cols]
            b_hi = score[np.clip(gi + 3, 0, last), cols]
            slope = (b_hi - b_lo) / 6.0
            mid = 0.5 * (b_lo + b_hi)
            gm, g0, gp = gm - (mid - slope), g0 - mid, gp - (mid + slope)
        den = gm - 2.0 * g0 + gp
        with np.errstate(invalid="ignore", divide="ignore"):
            delta = np.clip(np.where(den < 0, 0.5 * (gm - gp) / den, 0.0), -0.5, 0.5)
        return np.asarray(delta * p.step_px)

    def _step_refine(self, prof: np.ndarray, j0: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """Sub-pixel edge offset (px, from profile sample ``j0`` (C, M) of ``prof`` (S, M)) by fitting,
        in a ±_WIN window, a blurred step with its own straight-line trend on each side: I(t) = a +
        b₁·min(t−δ, 0) + b₂·max(t−δ, 0) + c·φ(t−δ). For each δ of a grid and blur σ of φ the four
        unknowns are linear: the residual is ‖p‖² − ‖Uᵀp‖² with precomputed orthonormal bases U, all
        (σ, δ) of all candidates in one matrix product. One blur per edge (the optics blur is shared
        along an edge: its candidates' best summed fit), then a parabola through the best three grid
        values gives δ. Unlike the derivative peak, this is not pulled by the shading inside a leg.
        ``ok`` (C, M): the candidates that count for the blur choice."""
        C_, M_ = j0.shape
        N = C_ * M_
        offs = np.arange(-_WIN, _WIN + 1)
        cols = np.tile(np.arange(M_), C_)
        win = prof[j0.reshape(1, N) + offs[:, None], cols].astype(np.float64)  # (L, N)
        win -= win.mean(axis=0)  # the constant is in the model: better conditioned
        Bn, G = len(_BLURS_PX), self._n_grid
        K = self.params.sites_per_edge
        m = M_ // K
        energy = (win * win).sum(axis=0)
        chosen = self._blur_edge  # (m,), −1: not chosen yet (no usable candidate so far)
        has_ok = ok.reshape(C_, m, K).any(axis=(0, 2))  # (m,) edges with a candidate that counts
        if chosen is not None and chosen.shape != (m,):
            chosen = None
        if chosen is None or self._blur_age >= _BLUR_REFRESH or bool(np.any((chosen < 0) & has_ok)):
            P = (self._step_UT @ win).reshape(4, Bn * G, N)
            res = (energy - (P * P).sum(axis=0)).reshape(Bn, G, N)
            best = res.min(axis=1) * ok.reshape(N)  # (B, N)
            b_edge = np.argmin(best.reshape(Bn, C_, m, K).sum(axis=(1, 3)), axis=0)  # (m,)
            # An edge without a usable candidate has no say on its blur: it keeps its last choice, or
            # stays unchosen (−1) until it has candidates; meanwhile blur 0 serves its candidates,
            # which do not count anyway.
            b_edge = np.where(has_ok, b_edge, -1 if chosen is None else chosen)
            b_site = np.tile(np.repeat(np.maximum(b_edge, 0), K), C_)
            curve = np.take_along_axis(res, b_site[None, None, :], axis=0)[0]  # (G, N)
            self._blur_edge, self._blur_age = b_edge, 0
        else:
            # The optics blur does not change from frame to frame: only each edge's own, chosen afresh
            # every _BLUR_REFRESH calls of track (and after a reset or a re-acquisition).
            self._blur_age += 1
            chosen = np.maximum(chosen, 0)
            used = np.unique(chosen)
            if len(used) == 1:
                P = (self._step_UT_blur[int(used[0])] @ win).reshape(4, G, N)
                curve = energy - (P * P).sum(axis=0)
            else:
                b_site = np.tile(np.repeat(chosen, K), C_)
                curve = np.empty((G, N))
                for b in used:
                    sel = np.flatnonzero(b_site == b)
                    P = (self._step_UT_blur[int(b)] @ win[:, sel]).reshape(4, G, len(sel))
                    curve[:, sel] = energy[sel] - (P * P).sum(axis=0)
        k = np.clip(np.argmin(curve, axis=0), 1, G - 2)
        n_idx = np.arange(N)
        r0, rm, rp = curve[k, n_idx], curve[k - 1, n_idx], curve[k + 1, n_idx]
        den = rm - 2.0 * r0 + rp
        with np.errstate(invalid="ignore", divide="ignore"):
            frac = np.clip(np.where(den > 0, 0.5 * (rm - rp) / den, 0.0), -0.5, 0.5)
        grid = self._grid
        return np.asarray(grid[k] + frac * (grid[1] - grid[0])).reshape(C_, M_)

    # -- fitting ------------------------------------------------------------------------------
    def _fit(
        self, t: np.ndarray, d: np.ndarray, ok: np.ndarray, K: int, C: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Robust line fits in each predicted line's own frame, vectorized over edges.

        Each candidate is (t, d): its position along the predicted line and its signed distance to it,
        px (normalized coordinates × pixel scale). A line near the prediction is d = α + β·t exactly, so
        each fit is a straight-line regression of d on t — distances are measured along the search
        normal, where the candidates' errors are. RANSAC over point pairs (at most one point per site
        counts), then weighted least squares on the inliers, with the band tightened to 3 σ of their
        scatter (σ from the median distance, never under ``min_inlier_px``).

        Args: t, d (m, K*C) px; ok (m, K*C) usable candidates.
        Returns α (m,) px, β (m,) (NaN where no fit) and inlier (m, K*C) bool.
        """
        p = self.params
        m, N = t.shape
        thr = p.inlier_px
        H = p.ransac_hypotheses
        rows = np.arange(m)[:, None]
        count = ok.sum(axis=1)
        order = np.argsort(~ok, axis=1, kind="stable")  # usable candidates first
        pick = (self._draws(m, 2 * H) * count[:, None]).astype(int)
        pick = np.minimum(pick, np.maximum(count - 1, 0)[:, None])
        ids = order[rows, pick]
        ta, tb = t[rows, ids[:, :H]], t[rows, ids[:, H:]]
        da, db = d[rows, ids[:, :H]], d[rows, ids[:, H:]]
        with np.errstate(invalid="ignore", divide="ignore"):
            beta = (db - da) / (tb - ta)  # a repeated site gives inf/NaN: that hypothesis never wins
            alpha = da - beta * ta
            r = np.abs(d[:, None, :] - alpha[..., None] - beta[..., None] * t[:, None, :])  # (m, H, N)
        inl = (r < thr) & ok[:, None, :]
        support = inl.sum(axis=-1) if C == 1 else inl.reshape(m, H, K, C).any(axis=-1).sum(axis=-1)
        # Ties broken by the summed inlier distance (a better-centred hypothesis wins).
        score = support - np.where(inl, r, 0.0).sum(axis=-1) / (thr * (N + 1))
        score = np.where(np.isfinite(score), score, -np.inf)
        best = np.argmax(score, axis=1)
        r1 = np.arange(m)
        a, b = alpha[r1, best], beta[r1, best]
        thr_e = np.full(m, thr)
        inlier = np.zeros((m, N), bool)
        for it in range(3):  # select inliers, least-squares refit (RANSAC is already close)
            dist = np.where(ok, np.abs(d - a[:, None] - b[:, None] * t), np.inf)
            if it == 1:
                # Tighten to the measured scatter (3 σ, σ from the inliers' median distance): a point
                # 0.8 px off near an occlusion would otherwise tilt the line, and the tilt grows along it.
                n_in = inlier.sum(axis=1)
                srt = np.sort(np.where(inlier, dist, np.inf), axis=1)
                med = srt[r1, np.maximum(n_in - 1, 0) // 2]
                sigma = 1.4826 * np.where((n_in > 0) & np.isfinite(med), med, thr)
                thr_e = np.clip(3.0 * sigma, p.min_inlier_px, thr)
            if C == 1:
                inlier = dist < thr_e[:, None]
            else:
                d3 = dist.reshape(m, K, C)
                inlier = ((d3 == d3.min(axis=-1, keepdims=True)) & (d3 < thr_e[:, None, None])).reshape(m, N)
            w = inlier.astype(float)
            sw = w.sum(axis=1)
            sw1 = np.maximum(sw, 1.0)
            tm = (w * t).sum(axis=1) / sw1
            dm = (w * d).sum(axis=1) / sw1
            tc = (t - tm[:, None]) * w
            stt = (tc * tc).sum(axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                b = np.where((sw >= 2) & (stt > 0), (tc * d).sum(axis=1) / stt, np.nan)
            a = dm - b * tm
        return a, b, inlier

    # -- public -------------------------------------------------------------------------------
    def track(
        self,
        image: Any,
        predicted: Any,
        extents_xy: Any = None,
        *,
        search_px: int | None = None,
        limit_px: Any = None,
        site_mask: Any = None,
    ) -> EdgeTrackResult:
        """Track m edges in ``image`` (grey H×W) from their predicted normals ``predicted`` (m, 3)
        (camera frame, oriented). ``extents_xy`` (m, 2, 2): optional normalized endpoints of the visible
        part of each edge (a leg is a segment, not an infinite line); default: the line's chord inside
        the image. Prediction rows that are NaN are reported lost ("no prediction"). ``limit_px`` (m,)
        or scalar: a tighter per-edge search half-range, px. ``site_mask`` (m, K) bool: sites allowed
        (False: known to be hidden, e.g. behind a nearer leg)."""
        img = _check_image(image, self.camera)
        self._frame += 1
        pred = as_f64(predicted).reshape(-1, 3)  # the kernels' layout (read-only inputs included)
        m = pred.shape[0]
        p = self.params
        K, C = p.sites_per_edge, p.candidates_per_site
        ext = None if extents_xy is None else as_f64(extents_xy).reshape(m, 2, 2)
        have = np.isfinite(pred).all(axis=1)
        if ext is not None:
            have &= np.isfinite(ext).all(axis=(1, 2))
        if not have.all():
            pred_safe = np.where(have[:, None], pred, np.array([1.0, 0.0, 0.0]))
            ext_safe = None if ext is None else np.where(have[:, None, None], ext, 0.0)
            if ext_safe is not None:
                ext_safe[~have, 1, 1] = 1e-3
        else:
            pred_safe, ext_safe = pred, ext
        if self._polarity is None or self._polarity.shape != (m, K) or not p.learn_polarity:
            self._polarity = np.zeros((m, K))
        if search_px is not None and search_px != p.search_px:
            self._set_steps(search_px)
        try:
            xy_sites, px, nrm, tan, ok = self._sites(pred_safe, ext_safe)
            ok = ok & have[:, None]  # a new array: the sites may be shared (see _sites)
            # The inlier ratio is judged against the sites predicted visible (a leg partly behind a
            # nearer one is still measured on its visible part); the extent against every site in the
            # image, so that an edge mostly hidden is lost rather than fitted on a short piece.
            ok_image = ok
            if site_mask is not None:
                ok = ok & np.asarray(site_mask, dtype=bool).reshape(m, K)
            lim = None if limit_px is None else np.broadcast_to(np.asarray(limit_px, dtype=float), (m,))
            if self._kernels_apply() and ext_safe is not None:
                return self._track_kernels(img, pred_safe, have, xy_sites, px, nrm, tan, ok_image, ok, lim)
            cand_px, cand_ok, cand_sign = self._search(img, px, nrm, tan, ok, self._polarity, lim)
        finally:
            if search_px is not None and search_px != p.search_px:
                self._set_steps(p.search_px)
        # Candidates in each predicted line's frame (normalized coordinates, scaled to px): t along the
        # line, d across it. Without distortion the pixel → normalized map is affine (no undistortion).
        scale = self.camera.pixel_scale
        with np.errstate(invalid="ignore", divide="ignore"):
            L = pred_safe / np.linalg.norm(pred_safe[:, :2], axis=1, keepdims=True)  # (m, 3)
        flat_ok = cand_ok.reshape(-1)
        xy = self.camera.normalize(np.where(flat_ok[:, None], cand_px.reshape(-1, 2), 0.0)).reshape(
            m, K * C, 2
        )
        d = (xy @ L[:, :2, None])[..., 0] + L[:, 2:3]
        t = xy[..., 1] * L[:, 0:1] - xy[..., 0] * L[:, 1:2]
        d *= scale
        t *= scale
        usable = cand_ok.reshape(m, K * C) & np.isfinite(d) & np.isfinite(t)
        d = np.where(usable, d, 0.0)
        t = np.where(usable, t, 0.0)
        a, b, inlier = self._fit(t, d, usable, K, C)
        t_sites = (xy_sites[..., 1] * L[:, 0:1] - xy_sites[..., 0] * L[:, 1:2]) * scale  # (m, K)
        return self._judge(pred, L, have, a, b, inlier, t, d, t_sites, ok_image, ok, cand_px, cand_sign)

    def _judge(
        self,
        pred: np.ndarray,
        L: np.ndarray,
        have: np.ndarray,
        a: np.ndarray,
        b: np.ndarray,
        inlier: np.ndarray,
        t: np.ndarray,
        d: np.ndarray,
        t_sites: np.ndarray,
        ok: np.ndarray,
        ok_visible: np.ndarray,
        cand_px: np.ndarray,
        cand_sign: np.ndarray,
    ) -> EdgeTrackResult:
        """Validity, quality and the fitted normals from the fits d = α + β·t in each predicted line's
        frame (``L`` (m, 3) the predicted lines, normalized coordinates, (a, b) unit)."""
        p = self.params
        m, K = ok.shape
        C = p.candidates_per_site
        scale = self.camera.pixel_scale
        n_sites = ok.sum(axis=1)
        n_in = inlier.sum(axis=1)
        ratio = n_in / np.maximum(ok_visible.sum(axis=1), 1)
        fitted = np.isfinite(b)
        r = np.where(inlier, d - a[:, None] - b[:, None] * t, 0.0)
        resid = np.sqrt((r * r).sum(axis=1) / np.maximum(n_in, 1))
        # Extent of the inliers along the line vs the extent of the sites in the image.
        span_in, span_s = _span(inlier, t), _span(ok, t_sites)
        with np.errstate(invalid="ignore", divide="ignore"):
            extent_ratio = np.where((n_in >= 2) & (span_s > 0), span_in / span_s, 0.0)
        # Jump: distance of the fitted line to the prediction at the two ends of the sites' extent.
        ends = t_sites[:, [0, -1]]
        jump = np.where(fitted, np.abs(a[:, None] + b[:, None] * ends).max(axis=1), np.inf)
        # The fitted line d = α + β t, i.e. (a + β b) x + (b − β a) y + c − α/scale = 0: its normal
        # keeps the prediction's orientation (β is small).
        bb = np.where(fitted, b, 0.0)
        lines = np.stack(
            [L[:, 0] + bb * L[:, 1], L[:, 1] - bb * L[:, 0], L[:, 2] - np.where(fitted, a, 0.0) / scale], 1
        )
        normals = lines / np.linalg.norm(lines, axis=1, keepdims=True)
        valid = (
            have
            & fitted
            & (n_in >= p.min_inliers)
            & (ratio >= p.min_inlier_ratio)
            & (extent_ratio >= p.min_extent_ratio)
            & (resid <= p.max_residual_px)
            & (jump <= p.max_jump_px)
        )
        reasons = self._reasons(valid, have, n_sites, fitted, n_in, ratio, extent_ratio, resid, jump)
        normals[~valid] = np.nan
        inl3 = inlier.reshape(m, K, C)
        if p.learn_polarity:
            # Each inlier site remembers its contrast sign; sites without an inlier become "either".
            site_sign = (cand_sign * inl3).sum(axis=-1)
            self._polarity = np.where(valid[:, None], np.sign(site_sign), 0.0)
        return EdgeTrackResult(
            normals=normals,
            valid=valid,
            n_sites=n_sites,
            n_inliers=n_in,
            inlier_ratio=ratio,
            residual_px=np.where(valid, resid, np.nan),
            jump_px=jump,
            reason=reasons,
            inlier_mask=inl3,
            candidates_px=cand_px,
        )

    def _reasons(
        self,
        valid: np.ndarray,
        have: np.ndarray,
        n_sites: np.ndarray,
        fitted: np.ndarray,
        n_in: np.ndarray,
        ratio: np.ndarray,
        extent_ratio: np.ndarray,
        resid: np.ndarray,
        jump: np.ndarray,
    ) -> list[str]:
        """Why each edge (m,) is lost ("" when valid), from the numbers of :meth:`_judge`."""
        return _loss_reasons(
            self.params, valid, have, n_sites, fitted, n_in, ratio, extent_ratio, resid, jump
        )

    def _judge_limits(self) -> np.ndarray:
        """(5,) the acceptance limits of :meth:`_judge` for the fit kernel, made once per params."""
        p = self.params
        if self._limits_of is None or self._limits_of[0] is not p:
            limits = [p.min_inliers, p.min_inlier_ratio, p.min_extent_ratio, p.max_residual_px, p.max_jump_px]
            self._limits_of = (p, np.array(limits, dtype=float))
        return self._limits_of[1]

    def _track_kernels(
        self,
        img: np.ndarray,
        pred_safe: np.ndarray,
        have: np.ndarray,
        xy_sites: np.ndarray,
        px: np.ndarray,
        nrm: np.ndarray,
        tan: np.ndarray,
        ok_image: np.ndarray,
        ok: np.ndarray,
        lim: np.ndarray | None,
    ) -> EdgeTrackResult:
        """The rest of :meth:`track` with the compiled kernels (see :meth:`_kernels_apply`): the same
        sampling (``cv2.remap``'s values), search, step-model fit, RANSAC draws, refits and checks as
        :meth:`_search`, :meth:`_fit` and :meth:`_judge`, site by site. Arguments as there: sites
        (m, K, 2) each, ``ok_image``/``ok`` (m, K) the sites in the image / searched, ``lim`` (m,)."""
        p = self.params
        m, K = ok.shape
        M = m * K
        okf = _as_bool(ok.reshape(M))
        px_f, nrm_f = px.reshape(M, 2), nrm.reshape(M, 2)
        if img.dtype == np.uint8:
            if not (img.flags.writeable and img.flags.c_contiguous):
                img = np.array(img, order="C")  # a read-only or strided image: another numba variant
            # The profiles read in the kernel, as cv2.remap reads them, and only those the search uses:
            # the rows of the step window around the search range, the sites searched.
            raw = _kernel("sample_u8")(
                img, px_f, nrm_f, tan.reshape(M, 2), okf, self._steps32, _OFFS32, self._row0, self._row1
            )
        else:
            mx, my = _kernel("maps")(px_f, nrm_f, tan.reshape(M, 2), okf, self._steps32, _OFFS32)
            raw = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if lim is None:
            # No per-edge limit: (m,) inf, made once per m (the search kernel only reads it).
            no_limit = self.__dict__.get("_no_limit32")
            if no_limit is None or no_limit.shape != (m,):
                no_limit = self.__dict__["_no_limit32"] = np.full(m, np.inf, np.float32)
            lim32 = no_limit
        else:
            lim32 = np.require(np.reshape(lim, m), np.float32, ("C", "W"))  # lim may be a broadcast view
        chosen = self._blur_edge
        fresh = chosen is None or chosen.shape != (m,)
        chosen_arr = np.full(m, -1, np.int64) if fresh else np.asarray(chosen, dtype=np.int64)
        assert self._polarity is not None
        # Positional (numba's keyword dispatch costs ~0.1 ms a call), in the order of the kernel's
        # signature: several neighbours share a type, so a swap would compile and run silently —
        # hil_tests/test_edge_tracker_fast_path.py compares the results with the numpy path.
        cand_px, cand_ok, sign, b_edge, chose = _kernel("search")(
            raw,
            as_f64(self._polarity).reshape(M),
            okf,
            lim32,
            self._steps32,
            int(self._n_search),
            _PAD,
            float(p.min_contrast),
            bool(p.smooth_across),
            float(p.step_px),
            self._step_UT_kernel,
            self._grid,
            chosen_arr,
            bool(fresh or self._blur_age >= _BLUR_REFRESH),
            int(K),
            px_f,
            nrm_f,
        )
        if chose:
            self._blur_edge, self._blur_age = b_edge, 0
        else:
            self._blur_age += 1
        rand = self._draws(m, 2 * p.ransac_hypotheses)
        out = _kernel("fit_judge")(  # positional, in the kernel's order (see above)
            cand_px.reshape(m, K, 2),
            cand_ok.reshape(m, K),
            as_f64(pred_safe),
            self._K_inv,
            self._pixel_scale,
            rand,
            xy_sites,
            _as_bool(ok_image),
            okf.reshape(m, K),
            _as_bool(have),
            float(p.inlier_px),
            float(p.min_inlier_px),
            self._judge_limits(),
            sign.reshape(m, K),
        )
        normals, valid, n_sites, n_in, ratio, resid, jump, fitted, extent_ratio, inlier, polarity = out
        reasons = self._reasons(valid, have, n_sites, fitted, n_in, ratio, extent_ratio, resid, jump)
        if p.learn_polarity:
            # Each inlier site remembers its contrast sign; sites without an inlier become "either".
            self._polarity = polarity
        return EdgeTrackResult(
            normals=normals,
            valid=valid,
            n_sites=n_sites,
            n_inliers=n_in,
            inlier_ratio=ratio,
            residual_px=np.where(valid, resid, np.nan),
            jump_px=jump,
            reason=reasons,
            inlier_mask=inlier.reshape(m, K, 1),
            candidates_px=cand_px.reshape(m, K, 1, 2),
        )

    # -- the loop's frame ------------------------------------------------------------------------
    def track_leg_frame(
        self,
        image: Any,
        segments_cam: Any,
        radius_m: Any,
        occluders_cam: Any,
        last: np.ndarray | None,
        last_valid: np.ndarray | None,
        lonely_jump_px: float,
        occluder_arrays: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> LegFrame:
        """One frame of the loop's leg-edge vision (:class:`jointfree.control.runner.RenderedLegVision`)
        in one compiled call (``edge_kernels.loop_frame``), with the results :meth:`track` and
        :meth:`LegEdgeTracker.check` would give (and the same learned state: polarities, blurs, RANSAC
        draws, frame count).

        The prediction of each of the n legs' edges is its last measurement ``last`` (n, 2, 3) where
        ``last_valid`` (n, 2) (None, None: none yet), else the model edge of the axis segments
        ``segments_cam`` (n, 2, 3) (camera frame, m; radii ``radius_m`` (n,) float64); the sites
        hidden by a nearer leg or by ``occluders_cam`` (planar convex polygons, camera frame) are not
        searched. When an edge not measured last frame is measurable now (it is to be re-acquired
        with LSD), or a prediction is not finite, only the prediction is made: ``result`` is None and
        the caller runs :meth:`reacquire` or :meth:`track` itself, then the leg checks. Otherwise
        the edges are tracked and the leg-level checks applied (``lonely_jump_px`` as
        :attr:`LegEdgeTracker.lonely_jump_px`), and the Measurement's features are made.

        ``occluder_arrays``: the occluders already as :func:`_polygon_arrays` makes them (the loop's
        vision has them from :func:`leg_frame_geometry`); then ``occluders_cam`` is not read.

        Only for a camera without distortion and the default search (see :meth:`_kernels_apply`) on
        a C-contiguous uint8 image of the camera's size: :meth:`frame_kernel_applies`."""
        hulls_starts_planes = occluder_arrays or _polygon_arrays(occluders_cam)
        status, lay, out_f, out_b, out_i = self._run_leg_frame(
            image, segments_cam, radius_m, last, last_valid, lonely_jump_px, hulls_starts_planes
        )
        # Its fields are made when first read (the loop's vision reads the outputs themselves).
        return _FrameLegFrame(status, self.params, lay, out_f, out_b, out_i)

    def _run_leg_frame(
        self,
        image: np.ndarray,
        segments_cam: Any,
        radius_m: Any,
        last: np.ndarray | None,
        last_valid: np.ndarray | None,
        lonely_jump_px: float,
        occluder_arrays: tuple[np.ndarray, np.ndarray, np.ndarray],
    ) -> tuple[int, _FrameLayout, np.ndarray, np.ndarray, np.ndarray]:
        """The compiled call of :meth:`track_leg_frame` (arguments as there; ``occluder_arrays`` as
        :func:`_polygon_arrays` makes them) and the state it learns: (status, layout, out_f, out_b,
        out_i) — this frame's own fresh outputs (never written again), read through the layout's
        :meth:`_FrameLayout.prediction`, :meth:`~_FrameLayout.features` and
        :meth:`~_FrameLayout.result`. status 0: tracked (the polarities, blurs and frame count are
        updated); otherwise only the prediction was made and the RANSAC draws are given back."""
        segments_cam = as_f64(segments_cam).reshape(-1, 2, 3)
        n = segments_cam.shape[0]
        radius_m = _radii(radius_m, n)
        p = self.params
        K = p.sites_per_edge
        lay = self._frame_layout
        if lay is None or lay.n != n or lay.K != K:
            lay = self._frame_layout = _FrameLayout(n, K)
        m = lay.m
        has_last = last is not None and last_valid is not None
        polarity = self._polarity
        if polarity is None or polarity.shape != lay.mK or not p.learn_polarity:
            polarity = self._polarity = np.zeros((m, K))
        chosen = self._blur_edge
        fresh_blur = chosen is None or chosen.shape != lay.m1
        chosen_arr: np.ndarray
        if chosen is None or fresh_blur:
            chosen_arr = np.full(m, -1, np.int64)
        elif chosen.dtype.char == _I64_CHAR:  # most frames: the last frame's own int64 output
            chosen_arr = chosen  # (np.asarray(…, dtype) would cost ~1 µs a frame to say so)
        else:
            chosen_arr = np.asarray(chosen, dtype=np.int64)
        # The RANSAC draws of this frame, as track() would draw them; given back when the frame is
        # left to track()/reacquire(), which then draw them.
        rand = self._draws(m, 2 * p.ransac_hypotheses)
        hulls, starts, planes = occluder_arrays
        out_f = np.empty(lay.size_f)
        out_b = np.empty(lay.size_b, np.bool_)
        out_i = np.empty(lay.size_i, np.int64)
        iprm = self._frame_iprm
        self._frame_fprm[9] = lonely_jump_px
        iprm[6] = 1 if (fresh_blur or self._blur_age >= _BLUR_REFRESH) else 0
        kernel = self._loop_frame_kernel
        if kernel is None:
            kernel = self._loop_frame_kernel = _kernel("loop_frame")
        status: int = kernel(  # positional, in the kernel's order (see _track_kernels)
            image,
            segments_cam,
            radius_m,
            as_f64(last) if has_last else np.zeros((n, 2, 3)),
            _as_bool(last_valid) if has_last else np.zeros((n, 2), np.bool_),
            has_last,
            hulls,
            starts,
            planes,
            self._K,
            self._K_inv,
            self._bounds,
            iprm,
            self._frame_fprm,
            self._judge_limits(),
            self._steps32,
            _OFFS32,
            self._step_UT_kernel,
            self._grid,
            as_f64(polarity).reshape(lay.M),
            chosen_arr,
            rand,
            out_f,
            out_b,
            out_i,
        )
        if status != 0:
            self._give_back(rand)
            return status, lay, out_f, out_b, out_i
        self._frame += 1
        if out_i[lay.chose]:
            self._blur_edge, self._blur_age = out_i[lay.i["b_edge"]], 0
        else:
            self._blur_age += 1
        if p.learn_polarity:
            self._polarity = out_f[lay.f["polarity"]].reshape(m, K)
        return status, lay, out_f, out_b, out_i

    def frame_kernel_applies(self, image: Any) -> bool:
        """Whether :meth:`track_leg_frame` can track ``image``: the compiled path (:meth:`_kernels_apply`)
        on a writable C-contiguous uint8 image of the camera's size."""
        cam = self.camera
        return (
            type(image) is np.ndarray
            and image.dtype.char == "B"  # uint8 (a char compare: ``== np.uint8`` costs ~0.3 µs a frame)
            and image.shape == (cam.height, cam.width)
            and image.flags.carray
            and self._kernels_apply()
        )

    # -- re-acquisition -----------------------------------------------------------------------
    def detect_segments(self, image: Any, roi: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """Line segments (k, 2, 2) in pixels (OpenCV's LSD), for re-acquisition: over the full frame,
        or only inside ``roi`` = (x0, y0, x1, y1) px (end exclusive; coordinates stay full-frame)."""
        img = _check_image(image, self.camera)
        if img.dtype != np.uint8:
            img = np.clip(img, 0, 255).astype(np.uint8)
        if self._lsd is None:
            self._lsd = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD)
        x0 = y0 = 0
        if roi is not None:
            x0, y0 = max(int(roi[0]), 0), max(int(roi[1]), 0)
            x1, y1 = min(int(roi[2]), img.shape[1]), min(int(roi[3]), img.shape[0])
            if x1 - x0 < 8 or y1 - y0 < 8:
                return np.zeros((0, 2, 2))
            img = np.ascontiguousarray(img[y0:y1, x0:x1])
        lines = self._lsd.detect(img)[0]
        if lines is None:
            return np.zeros((0, 2, 2))
        out = np.asarray(lines, dtype=float).reshape(-1, 2, 2)
        out[..., 0] += x0
        out[..., 1] += y0
        return out

    def _lsd_roi(self, pred: np.ndarray, ext: np.ndarray | None, which: np.ndarray, window_px: float) -> Any:
        """Pixel box (x0, y0, x1, y1) around the predicted extents of edges ``which``, grown by
        ``window_px`` (plus LSD's own margin); None when unknown (then the full frame is searched)."""
        cam = self.camera
        if ext is None:
            return None
        e = ext[which].reshape(-1, 2)
        if not np.all(np.isfinite(e)):
            return None
        px = cam.denormalize(e)
        if not np.all(np.isfinite(px)):
            return None
        g = window_px + 8.0
        lo = np.floor(px.min(axis=0) - g)
        hi = np.ceil(px.max(axis=0) + g) + 1
        return int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1])

    def reacquire(
        self,
        image: Any,
        predicted: Any,
        extents_xy: Any = None,
        lost: Any = None,
        *,
        window_px: float = 40.0,
        max_angle_rad: float = 0.15,
        min_length_px: float = 15.0,
        limit_px: Any = None,
        site_mask: Any = None,
        sight_mask: Any = None,
        site_mask_at: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> EdgeTrackResult:
        """Find lost edges again: LSD segments within ``window_px`` and ``max_angle_rad`` of each lost
        edge's prediction vote for a corrected line (length-weighted, the segment nearest the prediction
        wins), which is then tracked with the normal moving-edge search and judged as usual — so a
        re-acquired edge passes the same checks as a tracked one. Edges not in ``lost`` (default: all)
        are tracked from their prediction. ``limit_px`` and ``site_mask`` as for :meth:`track`.
        ``sight_mask`` (m, K) bool: the sites the model predicts visible *now*, which decide the lost
        edges that are out of sight (:func:`measurable_edges`: no LSD for them); default ``site_mask``.
        Give it apart when ``site_mask`` is only a guess that may be stale (e.g. built on old depths).
        ``site_mask_at``: the site mask for other predictions (m, 3) → (m, K); when given, the edges
        LSD found are tracked with the mask of their new lines (their sites moved with them), so that
        an edge found on the silhouette of a nearer leg is still masked there.
        """
        img = _check_image(image, self.camera)
        pred = as_f64(predicted).reshape(-1, 3)
        m = pred.shape[0]
        lost_mask = np.ones(m, bool) if lost is None else np.asarray(lost, dtype=bool).reshape(m)
        ext_all = None if extents_xy is None else as_f64(extents_xy).reshape(m, 2, 2)
        # Back-off: an edge that LSD failed to re-acquire less than ``reacquire_every`` frames ago (e.g.
        # one that stays hidden) is only tracked from its prediction this time. LSD runs on a box
        # around the due edges' predicted extents, not on the whole frame.
        if self._lsd_failed is None or self._lsd_failed.shape != (m,):
            self._lsd_failed = np.full(m, -(10**9))
        due = lost_mask & np.all(np.isfinite(pred), axis=1)
        due &= (self._frame - self._lsd_failed) >= int(self.reacquire_every)
        sight = site_mask if sight_mask is None else sight_mask
        if sight is not None and due.any():
            # An edge the model predicts (mostly) hidden — behind the plate or a nearer leg, or off the
            # frame — is out of sight, not lost: LSD could not make it pass the checks either, and is
            # not run for it.
            due &= measurable_edges(sight, self.params, self.sites_in_image(pred, ext_all))
        segs = np.zeros((0, 2, 2))
        if due.any():
            self.lsd_runs += 1
            segs = self.detect_segments(img, self._lsd_roi(pred, ext_all, due, window_px))
        cam = self.camera
        new_pred = pred.copy()
        found = np.zeros(m, bool)
        if len(segs):
            seg_len = np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1)
            segs = segs[seg_len >= min_length_px]
            seg_len = seg_len[seg_len >= min_length_px]
        if len(segs):
            seg_xy = cam.normalize(segs.reshape(-1, 2)).reshape(-1, 2, 2)
            seg_n = cam.normal_through(seg_xy[:, 0], seg_xy[:, 1])  # (k, 3)
            for i in np.flatnonzero(due):
                line = pred[i] / np.linalg.norm(pred[i, :2])
                d = np.abs(seg_xy @ line[:2] + line[2]) * cam.pixel_scale  # (k, 2) px
                seg_dir = _unit2(seg_xy[:, 1] - seg_xy[:, 0])
                ang = np.arcsin(np.clip(np.abs(seg_dir @ line[:2]), 0.0, 1.0))
                near = (d.max(axis=1) <= window_px) & (ang <= max_angle_rad)
                if extents_xy is not None:
                    ext = np.asarray(extents_xy, dtype=float).reshape(m, 2, 2)[i]
                    tdir = _unit2(ext[1] - ext[0])
                    t0, t1 = sorted((float(ext[0] @ tdir), float(ext[1] @ tdir)))
                    tm = seg_xy.mean(axis=1) @ tdir
                    near &= (tm >= t0) & (tm <= t1)
                if not near.any():
                    continue
                # The segment set nearest the prediction: cluster by offset, keep the best-supported.
                cand = np.flatnonzero(near)
                off = np.sum(seg_xy[cand].mean(axis=1) * line[:2], axis=1) + line[2]
                best = cand[np.argmin(np.abs(off) * cam.pixel_scale - 0.05 * seg_len[cand])]
                n_new = seg_n[best]
                new_pred[i] = n_new * (1.0 if n_new @ pred[i] >= 0 else -1.0)
                found[i] = True
        if found.any() and self._polarity is not None and self._polarity.shape[0] == m:
            # The polarity learned on a lost line is meaningless now; the blurs are chosen afresh.
            self._polarity[found] = 0.0
            self._blur_edge = None
        # The jump check now applies against the LSD line, itself within window_px of the prediction.
        # Edges searched by LSD in vain are reported lost; edges not due for LSD are tracked from
        # their prediction (and judged as usual).
        mask = site_mask
        if site_mask_at is not None and found.any():
            mask = site_mask_at(new_pred)
        res = self.track(
            img,
            np.where((due & ~found)[:, None], np.nan, new_pred),
            extents_xy,
            limit_px=limit_px,
            site_mask=mask,
        )
        for i in np.flatnonzero(due & ~found):
            res.reason[i] = "not re-acquired: no LSD segment near the prediction"
        self._lsd_failed[due & ~res.valid] = self._frame
        return res


def _polygon_arrays(polygons: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The planar convex ``polygons`` ((k, 3) vertices each, camera frame) as :func:`edge_kernels.visible`
    takes them: hulls (h, 2) in normalized coordinates (``cv2.convexHull``, in order), hull_start
    (p + 1,), planes (p, 4) = (pn, pn·V₀). Polygons not wholly in front of the camera, or degenerate,
    are left out. (Called every frame for the plate: few numpy calls, the plane in Python floats.)"""
    hulls: list[np.ndarray] = []
    planes: list[float] = []
    starts = [0]
    for poly in polygons if polygons is not None else ():
        V = np.asarray(poly, dtype=float).reshape(-1, 3)
        if len(V) < 3:
            continue
        z = V[:, 2]
        if not z.min() > 1e-6:  # NaN fails too, as (z > 1e-6).all() does
            continue
        hull = cv2.convexHull((V[:, :2] / V[:, 2:3]).astype(np.float32)).reshape(-1, 2).astype(float)
        if len(hull) < 3:
            continue
        (x0, y0, z0), (x1, y1, z1), (x2, y2, z2) = V[:3].tolist()
        e1 = (x1 - x0, y1 - y0, z1 - z0)
        e2 = (x2 - x0, y2 - y0, z2 - z0)
        pn = (e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0])
        planes += [pn[0], pn[1], pn[2], pn[0] * x0 + pn[1] * y0 + pn[2] * z0]
        hulls.append(hull)
        starts.append(starts[-1] + len(hull))
    return (
        (hulls[0] if len(hulls) == 1 else np.concatenate(hulls)) if hulls else np.zeros((0, 2)),
        np.array(starts, dtype=np.int64),
        np.array(planes, dtype=float).reshape(-1, 4),
    )


def plate_hull_order(outline_pattern: Any) -> np.ndarray:
    """(h,) int64: the vertices of the convex hull of a planar outline (k, 3) (pattern frame, z = 0),
    in order (``cv2.convexHull``), for :func:`leg_frame_geometry`."""
    xy = np.asarray(outline_pattern, dtype=float)[:, :2].astype(np.float32)
    return np.ascontiguousarray(cv2.convexHull(xy, returnPoints=False).reshape(-1), dtype=np.int64)


_CV2_HULL_SIGN: list[float] = []


def _cv2_hull_sign() -> float:
    """±1: the sign of the signed area (Σ xᵢyᵢ₊₁ − xᵢ₊₁yᵢ) of a hull in ``cv2.convexHull``'s order."""
    if not _CV2_HULL_SIGN:
        h = cv2.convexHull(np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)).reshape(-1, 2)
        area2 = sum(float(h[v, 0] * h[v - 3, 1] - h[v - 3, 0] * h[v, 1]) for v in range(4))
        _CV2_HULL_SIGN.append(1.0 if area2 > 0 else -1.0)
    return _CV2_HULL_SIGN[0]


def leg_frame_geometry(
    T: np.ndarray,
    base_m: np.ndarray,
    platform_m: np.ndarray,
    cam_T_base: np.ndarray,
    platform_T_pattern: np.ndarray,
    plate_pattern: np.ndarray,
    hull_idx: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """One compiled call (``edge_kernels.frame_geometry``) for the loop vision's per-frame geometry of a
    distance-leg robot at the pose estimate ``T`` (4, 4): the axis segments seg_cam (n, 2, 3) (the
    robot's ``leg_segments(T)`` in the camera frame), the plate outline plate_cam (k, 3) (camera frame,
    m) and the plate as :func:`_polygon_arrays` makes it (its hull from ``hull_idx``:
    :func:`plate_hull_order`) — numpy's arithmetic (OpenBLAS's fused products: bit for bit on x86-64
    with FMA, within an ulp elsewhere). base_m, platform_m (n, 3), cam_T_base, platform_T_pattern
    (4, 4), plate_pattern (k, 3): C-contiguous float64 (:func:`as_f64`), hull_idx int64."""
    seg_cam, plate_cam, hulls, starts, planes, ok = _kernel("frame_geometry")(
        as_f64(T),
        base_m,
        platform_m,
        cam_T_base,
        platform_T_pattern,
        plate_pattern,
        hull_idx,
        _cv2_hull_sign(),
    )
    return seg_cam, plate_cam, (hulls, starts, planes) if ok else _polygon_arrays([plate_cam])


def visibility_margin(camera: CameraModel) -> float:
    """How far outside a nearer leg's or an occluder's outline a site still counts as hidden,
    normalized units: the step window and a bit (the search reads that far across the edge)."""
    return (_WIN + 2) / camera.pixel_scale


def _hidden_kernel(
    camera: CameraModel,
    edges: np.ndarray,
    extents: np.ndarray,
    segments: np.ndarray,
    trim: float,
    K: int,
    polygons: Any,
) -> tuple[np.ndarray, np.ndarray]:
    """(n·2, K) not hidden by a nearer leg, (n·2, K) hidden by one of ``polygons``, for the sites of
    ``edges`` over ``extents`` with their legs' depths from ``segments`` (:func:`edge_kernels.visible`)."""
    n = edges.shape[0]
    hulls, starts, planes = _polygon_arrays(polygons)
    out: tuple[np.ndarray, np.ndarray] = _kernel("visible")(
        as_f64(edges).reshape(n, 2, 3),
        as_f64(extents).reshape(n, 2, 2, 2),
        as_f64(segments).reshape(n, 2, 3),
        int(K),
        float(trim),
        visibility_margin(camera),
        hulls,
        starts,
        planes,
    )
    return out


def _radii(radius_m: Any, n: int) -> np.ndarray:
    """(n,) float64 leg radii from a scalar or (n,) ``radius_m``, as the kernels take them: ``radius_m``
    itself when it already is such an array (the loop's vision passes one: ``np.broadcast_to`` alone
    costs more than the kernels it feeds)."""
    if type(radius_m) is np.ndarray and radius_m.shape == (n,) and radius_m.dtype.char == "d":
        return as_f64(radius_m)
    return as_f64(np.broadcast_to(np.asarray(radius_m, dtype=float), (n,)))


def model_limb_edges(segments_cam: Any, radius_m: Any) -> tuple[np.ndarray, np.ndarray]:
    """Model limb edges of cylinders from their axis segments (n, 2, 3) (camera frame, m) and radii
    (scalar or (n,)): the normals (n, 2, 3) of :func:`lines.limb_normals` and the normalized image
    extents (n, 2 edges, 2 ends, 2) of the untrimmed limb segments (:func:`lines.limb_segments`
    divided by their depth), in one compiled pass. NaN normals for a leg that contains the camera
    centre; NaN extents for limb ends at or behind the camera (depth ≤ 1e-6 m), as
    :meth:`LegEdgeTracker.predict_from_segments`."""
    seg = as_f64(segments_cam).reshape(-1, 2, 3)
    out: tuple[np.ndarray, np.ndarray] = _kernel("model_edges")(seg, _radii(radius_m, seg.shape[0]))
    return out


def predict_edges(last: Any, last_valid: Any, model: Any) -> np.ndarray:
    """The prediction of n legs' edges (n, 2, 3): the last measurement ``last`` where ``last_valid``
    (n, 2), oriented like the ``model`` edges (:func:`lines.align_sign`), the model elsewhere."""
    out: np.ndarray = _kernel("predict")(
        as_f64(last),
        _as_bool(last_valid),
        as_f64(model),
    )
    return out


def leg_lines(normals: Any, valid: Any, radius_m: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A Measurement's leg features from tracked edges (n, 2, 3) and their flags (n, 2): the edges
    with zeros where lost, and the axis direction u and moment h (n, 3) of each leg with both edges
    (:func:`lines.lines_from_edges`, non-finite values as ``np.nan_to_num``), zeros for the others."""
    nv = as_f64(normals)
    out: tuple[np.ndarray, np.ndarray, np.ndarray] = _kernel("leg_lines")(
        nv, _as_bool(valid), _radii(radius_m, nv.shape[0])
    )
    return out


def visible_site_mask(
    camera: CameraModel,
    segments_cam: Any,
    edges: Any,
    extents_xy: Any,
    *,
    sites_per_edge: int = 32,
    trim: float = 0.0,
    occluders_cam: Any = None,
) -> np.ndarray:
    """Which of :meth:`EdgeTracker.track`'s sites the model predicts visible, for its ``site_mask``.

    Args:
        camera: intrinsics.
        segments_cam: (n, 2, 3) leg axis segments, camera frame, m (their depth decides who hides whom).
        edges: (n, 2, 3) or (n·2, 3) predicted limb normals (the ones passed to ``track``).
        extents_xy: (n, 2, 2, 2) or (n·2, 2, 2) normalized extents of the edges (as passed to ``track``).
        sites_per_edge: K of the tracker's params.
        trim: the fraction of each axis the extents leave out at both ends (0 for full-length extents).
        occluders_cam: planar convex polygons ((k, 3) vertices each, camera frame, m), e.g. the plate.
    Returns:
        (n·2, K) bool, False where a nearer leg (or an occluder) hides the site.
    """
    seg = np.asarray(segments_cam, dtype=float).reshape(-1, 2, 3)
    n = seg.shape[0]
    e = np.asarray(edges, dtype=float).reshape(n, 2, 3)
    x = np.asarray(extents_xy, dtype=float).reshape(n, 2, 2, 2)
    legs_ok, behind = _hidden_kernel(camera, e, x, seg, trim, int(sites_per_edge), occluders_cam)
    return legs_ok & ~behind


class LegEdgeTracker:
    """Tracks the two limb edges of each of n cylindrical legs and turns them into a :class:`Measurement`.

    Predictions come from the robot model (leg axis segments in the camera frame, e.g.
    ``cam_T_base`` applied to ``robot.leg_segments(T)``) at start-up or re-initialization, and from the
    last measurement otherwise — or, given the model at the current pose each frame
    (:meth:`follow_model`), from it for the edges lost last frame. A lost edge is first searched again
    with the full-frame detector (:meth:`EdgeTracker.reacquire`) from its last prediction; if that
    fails it stays lost: flagged in ``edge_valid`` with zeros in the Measurement (as the simulator's
    geometric camera does). Which sites a nearer leg hides is predicted from the last model given:
    only a model of this frame calls an edge out of sight (see :meth:`track`).

    Args:
        camera: intrinsics.
        radius_m: leg radius, m (scalar or (n,)).
        params: moving-edge tuning.
        trim: fraction of each leg's length left out at both ends (joints and end caps are not limbs).
        reacquire: use the LSD fallback for lost edges.
        reacquire_every: at most one LSD search per this many frames (the first right away).
    """

    def __init__(
        self,
        camera: CameraModel,
        radius_m: Any,
        params: EdgeTrackerParams | None = None,
        *,
        trim: float = 0.08,
        reacquire: bool = True,
        reacquire_every: int = 10,
    ) -> None:
        if not 0.0 <= trim < 0.5:
            raise ValueError(f"LegEdgeTracker: trim must be in [0, 0.5), got {trim}")
        self.camera = camera
        self.radius_m = np.asarray(radius_m, dtype=float)
        if np.any(self.radius_m <= 0):
            raise ValueError("LegEdgeTracker: leg radius must be positive")
        self.tracker = EdgeTracker(camera, params)
        self.tracker.reacquire_every = 0  # this class rate-limits LSD itself (``reacquire_every``)
        self.trim = trim
        self.use_reacquire = reacquire
        self._edges: np.ndarray | None = None  # (n, 2, 3) last good (or model) edges
        self._extents: np.ndarray | None = None  # (n, 2, 2, 2) normalized extents of each edge
        self._segments: np.ndarray | None = None  # (n, 2, 3) model axis segments, camera frame
        # The segments were given for this frame (initialize/follow_model since the last track): only
        # then are their depths current enough to call an edge hidden by a nearer leg out of sight.
        self._segments_fresh = False
        self._confirmed: np.ndarray | None = None  # (n, 2) the last frame measured this edge
        self.lonely_jump_px = 1.5
        # The full-frame LSD costs ~50 ms at 1024×768: for an edge that stays hidden it runs at most
        # every ``reacquire_every`` frames, not every frame.
        self.reacquire_every = reacquire_every
        self._frames_since_lsd = reacquire_every
        self.last_result: EdgeTrackResult | None = None

    def _hidden_masks(
        self, occluders_cam: Any, edges: np.ndarray | None = None
    ) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(n·2, K) sites not hidden behind a nearer leg (None with fewer than two legs) and (n·2, K)
        sites behind one of the planar convex ``occluders_cam`` (None without); see
        :func:`visible_site_mask`. Sites on ``edges`` (n, 2, 3) (default: the current prediction),
        depths from ``self._segments``."""
        if self._segments is None or self._edges is None or self._extents is None:
            return None, None
        K = self.tracker.params.sites_per_edge
        e = self._edges if edges is None else edges
        legs, behind = _hidden_kernel(
            self.camera, e, self._extents, self._segments, self.trim, K, occluders_cam
        )
        return (legs if e.shape[0] >= 2 else None), (None if occluders_cam is None else behind)

    def _mask_at(self, predicted: np.ndarray, fallback: np.ndarray, occluders_cam: Any) -> np.ndarray:
        """(n·2, K) the sites not hidden (nearer legs, occluders) with the edges at ``predicted``
        (n·2, 3; rows with a NaN: at ``fallback``'s)."""
        p = np.where(np.isfinite(predicted).all(axis=1, keepdims=True), predicted, fallback)
        legs, behind = self._hidden_masks(occluders_cam, p.reshape(-1, 2, 3))
        ones = np.ones((p.shape[0], self.tracker.params.sites_per_edge), bool)
        return (ones if legs is None else legs) & (ones if behind is None else ~behind)

    def _widths_px(self, edges: np.ndarray, ext: np.ndarray) -> np.ndarray:
        """(n,) apparent width of each leg, px: distance from the middle of limb 1's extent to limb 2
        (inf where unknown, so that the search is then not limited)."""
        n = edges.shape[0]
        out = np.full(n, np.inf)
        with np.errstate(invalid="ignore", divide="ignore"):
            l1 = edges[:, 0] / np.linalg.norm(edges[:, 0, :2], axis=1, keepdims=True)
            l2 = edges[:, 1] / np.linalg.norm(edges[:, 1, :2], axis=1, keepdims=True)
            mid = ext[:, 0].mean(axis=1)  # (n, 2)
            on1 = mid - (np.sum(l1[:, :2] * mid, axis=1) + l1[:, 2])[:, None] * l1[:, :2]
            w = np.abs(np.sum(l2[:, :2] * on1, axis=1) + l2[:, 2]) * self.camera.pixel_scale
        good = np.isfinite(w)
        out[good] = w[good]
        return out

    def _leg_checks(self, res: EdgeTrackResult, pred: np.ndarray, ext: np.ndarray) -> None:
        """The leg-level checks, in place on ``res`` (compiled: :func:`edge_kernels.leg_checks`), in
        this order, each on the flags the previous one left:

        1. an edge that fits much worse than the frame's others (residual > 4 × the median of the
           valid edges' and > 0.25 px; with at least three valid edges) is mixing two lines — a leg
           crossing it, the plate behind it: lost;
        2. the two limbs of a leg must lie on the inner (negative) side of each other, apart by about
           the predicted width; otherwise one edge has locked onto the other limb (or onto something
           else) and both are declared lost: a leg is never reported from a wrong pair;
        3. an edge whose leg's other limb is lost cannot be cross-checked (a straight border parallel
           to the leg — a card, a shadow — would pass every test): it is kept only when it continues
           its own measurement of the last frame (``self._confirmed``; not a model prediction) by
           less than ``lonely_jump_px``.

        ``pred`` (n, 2, 3) the predicted limbs, ``ext`` (n, 2, 2, 2) their normalized extents."""
        n = pred.shape[0]
        confirmed = self._confirmed if self._confirmed is not None else np.zeros((n, 2), bool)
        why, med, seps, pseps = _kernel("leg_checks")(
            as_f64(res.normals),
            _as_bool(res.valid),
            as_f64(res.residual_px),
            as_f64(res.jump_px),
            as_f64(pred),
            as_f64(ext),
            _as_bool(confirmed),
            float(self.camera.pixel_scale),
            _RESIDUAL_FACTOR,
            _RESIDUAL_FLOOR_PX,
            float(self.lonely_jump_px),
        )
        if not why.any():
            return
        for k in np.flatnonzero(why).tolist():
            _invalidate(
                res, k, _check_reason(int(why[k]), k, float(res.residual_px[k]), float(med), seps, pseps)
            )

    def check(self, res: EdgeTrackResult, predicted: Any, extents_xy: Any, confirmed: Any = None) -> None:
        """The leg-level checks of :meth:`track`, in place on ``res`` (the n·2 edges, limb 1 and 2 of
        each leg in turn), for a caller that runs :class:`EdgeTracker` itself (the loop's vision):
        an edge fitting far worse than the frame's others, a leg whose limbs are inconsistent, an
        edge whose other limb is lost and that does not continue its own last measurement. A wrong
        pair (an edge locked onto a straight border near the leg) is lost, not reported.

        Args:
            res: the tracker's result for the n·2 edges.
            predicted: (n, 2, 3) the normals the edges were tracked from (camera frame).
            extents_xy: (n, 2, 2, 2) their normalized extents.
            confirmed: (n, 2) bool, the edges measured (valid) in the last frame; None: none.
        """
        pred = np.asarray(predicted, dtype=float).reshape(-1, 2, 3)
        n = pred.shape[0]
        self._confirmed = None if confirmed is None else np.asarray(confirmed, dtype=bool).reshape(n, 2)
        self._leg_checks(res, pred, np.asarray(extents_xy, dtype=float).reshape(n, 2, 2, 2))

    def predict_from_segments(self, segments_cam: Any) -> tuple[np.ndarray, np.ndarray]:
        """Model prediction: axis segments (n, 2, 3) in the camera frame, m → edges (n, 2, 3) and the
        normalized extents (n, 2, 2, 2) of each edge's visible part ([edge][start, end][x, y])."""
        seg = np.asarray(segments_cam, dtype=float).reshape(-1, 2, 3)
        a, b = seg[:, 0], seg[:, 1]
        a_t = a + self.trim * (b - a)
        b_t = b - self.trim * (b - a)
        u, h = plucker_from_points(a, b)
        edges = limb_normals(u, h, self.radius_m)
        ls = limb_segments(a_t, b_t, self.radius_m)  # (n, 2 edges, 2 ends, 3)
        with np.errstate(invalid="ignore", divide="ignore"):
            ext = np.where(ls[..., 2:3] > 1e-6, ls[..., :2] / ls[..., 2:3], np.nan)
        return edges, ext

    def initialize(self, segments_cam: Any) -> None:
        """(Re)start from the model: axis segments (n, 2, 3) in the camera frame."""
        self._edges, self._extents = self.predict_from_segments(segments_cam)
        self._segments = np.asarray(segments_cam, dtype=float).reshape(-1, 2, 3).copy()
        self._segments_fresh = True
        self._confirmed = None
        self._frames_since_lsd = self.reacquire_every
        self.tracker.reset()

    def follow_model(self, segments_cam: Any) -> None:
        """Take the model at the current pose estimate, axis segments (n, 2, 3) in the camera frame,
        without restarting: it gives the extents, the prediction of every edge not measured in the
        last frame (as the loop's own vision predicts lost edges), and the depths that decide which
        sites a nearer leg hides. The edges measured in the last frame stay their own prediction."""
        seg = np.asarray(segments_cam, dtype=float).reshape(-1, 2, 3)
        if self._edges is None or self._edges.shape[0] != seg.shape[0]:
            self.initialize(seg)
            return
        edges, self._extents = self.predict_from_segments(seg)
        self._segments = seg.copy()
        self._segments_fresh = True
        kept = np.zeros(edges.shape[:2], bool) if self._confirmed is None else self._confirmed
        self._edges = np.where(kept[..., None], self._edges, edges)

    def track(
        self,
        image: Any,
        timestamp_s: float,
        segments_cam: Any = None,
        *,
        occluders_cam: Any = None,
        model_segments_cam: Any = None,
    ) -> Measurement:
        """Measure the legs in ``image``. ``segments_cam`` (n, 2, 3): a model prediction to start from
        (required on the first call); otherwise the last measurement is the prediction.
        ``occluders_cam``: planar convex polygons ((k, 3) vertices each, camera frame, m) that may hide
        legs — e.g. the platform plate at its predicted pose; sites behind them are not used.
        ``model_segments_cam`` (n, 2, 3): the model at the current pose estimate, without restarting
        (:meth:`follow_model`).

        Which sites a nearer leg hides is judged on the depths of the last model given. Without a
        model for this frame they are those of the last initialization, which drift as the robot
        moves: that guess still keeps the search off the sites it predicts hidden, but it no longer
        decides that an edge is out of sight — a lost edge it calls hidden still gets LSD. Edges
        behind ``occluders_cam`` (given for every frame) are out of sight either way."""
        if segments_cam is not None:
            self.initialize(segments_cam)
        elif model_segments_cam is not None:
            self.follow_model(model_segments_cam)
        if self._edges is None or self._extents is None:
            raise CameraError("leg edge tracker: no prediction yet — initialize from the model first")
        n = self._edges.shape[0]
        pred = self._edges.reshape(-1, 3)
        ext = self._extents.reshape(-1, 2, 2)
        # A thin leg's two limbs can be closer than the search range: search less than half the
        # predicted width, so that an edge cannot lock onto the leg's other limb.
        width = self._widths_px(self._edges, self._extents)
        limit = np.repeat(np.clip(0.45 * width, 1.5, self.tracker.params.search_px), 2)
        legs_mask, behind = self._hidden_masks(occluders_cam)
        fresh = self._segments_fresh
        self._segments_fresh = False
        # ``mask``: the sites searched; ``sight``: the sites known visible, deciding what is out of sight.
        mask = legs_mask if behind is None else (~behind if legs_mask is None else legs_mask & ~behind)
        sight = mask if fresh or legs_mask is None else (None if behind is None else ~behind)
        res = self.tracker.track(image, pred, ext, limit_px=limit, site_mask=mask)
        if segments_cam is not None and res.valid.any():
            # From the model the prediction can be px off and tilted; the sub-pixel peak estimate
            # depends slightly on where the samples fall, so one more pass from the fitted lines (a
            # prediction that is now within a fraction of a pixel) removes that tilt.
            again = self.tracker.track(
                image, np.where(res.valid[:, None], res.normals, pred), ext, limit_px=limit, site_mask=mask
            )
            for i in np.flatnonzero(res.valid & again.valid):
                _copy_row(res, again, int(i))
        self._frames_since_lsd += 1
        if self.use_reacquire and not res.valid.all() and self._frames_since_lsd >= self.reacquire_every:
            lost = ~res.valid & np.all(np.isfinite(pred), axis=1)
            if mask is not None:
                # An edge the model predicts hidden (behind a nearer leg, the plate) or off the frame
                # is out of sight: neither LSD nor a second search could make it pass the checks.
                if sight is None:
                    sight = np.ones_like(mask)
                lost &= measurable_edges(sight, self.tracker.params, self.tracker.sites_in_image(pred, ext))
            if lost.any():
                self._frames_since_lsd = 0
                again = self.tracker.reacquire(
                    image,
                    np.where(lost[:, None], pred, np.nan),
                    ext,
                    lost,
                    limit_px=limit,
                    site_mask=mask,
                    sight_mask=sight,
                    site_mask_at=lambda p: self._mask_at(p, pred, occluders_cam),
                )
                for i in np.flatnonzero(lost & again.valid):
                    _copy_row(res, again, int(i))
                for i in np.flatnonzero(lost & ~again.valid):
                    res.reason[i] = f"{res.reason[i]}; {again.reason[i]}"
        self._leg_checks(res, pred.reshape(n, 2, 3), ext.reshape(n, 2, 2, 2))
        self.last_result = res
        edges = res.normals.reshape(n, 2, 3)
        valid = res.valid.reshape(n, 2)
        # The next prediction: measured edges where valid, the previous prediction elsewhere; the
        # extents slide onto the new lines (done inside the tracker by projection).
        self._edges = np.where(valid[..., None], edges, self._edges)
        self._confirmed = valid.copy()
        both = np.asarray(valid.all(axis=1), dtype=bool)
        # The features as the loop's vision makes them (:func:`leg_lines`, lines.lines_from_edges of
        # the legs with both edges; orientation: eq 8 gives u from n¹ × n², the edges carry the
        # model's). Lost features hold zeros (the project's convention: a NaN must never reach a law)
        # and are flagged invalid; a zero normal is not a unit vector, so it cannot pass for a
        # measurement.
        feat_edges, u, h = leg_lines(edges, valid, self.radius_m)
        q = res.quality("edge")
        q["legs_lost"] = float(np.count_nonzero(~both))
        return Measurement(
            timestamp_s=float(timestamp_s),
            edges=feat_edges,
            edge_valid=valid,
            directions=u,
            moments=h,
            quality=q,
        )


def _loss_reasons(
    p: EdgeTrackerParams,
    valid: np.ndarray,
    have: np.ndarray,
    n_sites: np.ndarray,
    fitted: np.ndarray,
    n_in: np.ndarray,
    ratio: np.ndarray,
    extent_ratio: np.ndarray,
    resid: np.ndarray,
    jump: np.ndarray,
) -> list[str]:
    """Why each edge (m,) is lost ("" when valid), from the numbers of :meth:`EdgeTracker._judge`
    (tuning ``p``)."""
    reasons = [""] * len(valid)
    lost = np.flatnonzero(~valid).tolist()
    if not lost:
        return reasons
    # Python numbers (.tolist(), as .item() per value would give): indexing and formatting numpy
    # scalars costs more than the rest of this.
    have_l, sites_l, fitted_l, n_in_l = have.tolist(), n_sites.tolist(), fitted.tolist(), n_in.tolist()
    ratio_l, extent_l, resid_l, jump_l = (
        ratio.tolist(),
        extent_ratio.tolist(),
        resid.tolist(),
        jump.tolist(),
    )
    for i in lost:
        if not have_l[i]:
            why = "no prediction"
        elif sites_l[i] < p.min_inliers:
            why = f"only {sites_l[i]} sites inside the image"
        elif not fitted_l[i] or n_in_l[i] < p.min_inliers:
            why = f"too few inliers ({n_in_l[i]} < {p.min_inliers})"
        elif ratio_l[i] < p.min_inlier_ratio:
            why = f"inlier ratio {ratio_l[i]:.2f} < {p.min_inlier_ratio}"
        elif extent_l[i] < p.min_extent_ratio:
            why = f"inliers span {extent_l[i]:.2f} of the edge < {p.min_extent_ratio}"
        elif resid_l[i] > p.max_residual_px:
            why = f"residual {resid_l[i]:.2f} px > {p.max_residual_px}"
        else:
            why = f"jumped {jump_l[i]:.1f} px > {p.max_jump_px}"
        reasons[i] = why
    return reasons


def _frame_reasons(
    p: EdgeTrackerParams, lay: _FrameLayout, out_f: np.ndarray, out_b: np.ndarray, out_i: np.ndarray
) -> list[str]:
    """The reasons of one :meth:`EdgeTracker.track_leg_frame` (m edges), from its outputs out_f, out_b,
    out_i (layout ``lay``, tuning ``p``): the fit's (:func:`_loss_reasons`), then those of the
    leg-level checks (:func:`_check_reason`)."""
    f, b, i = lay.f, lay.b, lay.i
    resid = out_f[f["resid"]]
    reasons = _loss_reasons(
        p,
        out_b[b["valid_fit"]],
        lay.all_rows,
        out_i[i["n_sites"]],
        out_b[b["fitted"]],
        out_i[i["n_in"]],
        out_f[f["ratio"]],
        out_f[f["extent"]],
        resid,
        out_f[f["jump"]],
    )
    why = out_i[i["why"]]
    if why.any():
        n = lay.n
        seps, pseps = out_f[f["seps"]].reshape(n, 2), out_f[f["pseps"]].reshape(n, 2)
        med = float(out_f[f["med"]][0])
        resid_l = resid.tolist()
        for k in np.flatnonzero(why).tolist():
            reasons[k] = _check_reason(int(why[k]), k, resid_l[k], med, seps, pseps)
    return reasons


def _check_reason(code: int, k: int, residual_px: float, med: float, seps: Any, pseps: Any) -> str:
    """Why the leg-level check ``code`` (:func:`edge_kernels.leg_checks`: 1 residual, 2 limb pair,
    3/4 lonely edge) refused edge ``k`` (limb k % 2 of leg k // 2): its residual, px, the frame's
    median residual, the legs' limb separations and their predictions (n, 2), px."""
    i = k // 2
    if code == 1:
        return f"residual {residual_px:.2f} px, > {_RESIDUAL_FACTOR:g}× the frame's median {med:.2f} px"
    if code == 2:
        return (
            f"limbs of leg {i + 1} inconsistent (separation {seps[i, 0]:.1f}/{seps[i, 1]:.1f} px, "
            f"predicted {pseps[i, 0]:.1f}/{pseps[i, 1]:.1f} px)"
        )
    return "unconfirmed: the leg's other limb is lost" + (
        " and this edge is not a continuation of its last measurement" if code == 3 else ""
    )


def _invalidate(res: EdgeTrackResult, i: int, why: str) -> None:
    res.valid[i] = False
    res.normals[i] = np.nan
    res.residual_px[i] = np.nan
    res.reason[i] = why


def _copy_row(dst: EdgeTrackResult, src: EdgeTrackResult, i: int) -> None:
    reasons = dst.reason  # read before the counts change (a _FrameTrackResult makes them on first read)
    for name in ("normals", "valid", "n_sites", "n_inliers", "inlier_ratio", "residual_px", "jump_px"):
        getattr(dst, name)[i] = getattr(src, name)[i]
    dst.inlier_mask[i] = src.inlier_mask[i]
    dst.candidates_px[i] = src.candidates_px[i]
    reasons[i] = ""


def extrapolate_normals(n_older: Any, n_last: Any) -> np.ndarray:
    """Constant-velocity prediction of image lines, (m, 3) normals each → (m, 3).

    Each line is written (θ, ρ) in normalized coordinates (cosθ·x + sinθ·y = ρ, orientation kept);
    both move on linearly for one more frame. Rows with a NaN fall back to ``n_last``.
    """
    a = np.asarray(n_older, dtype=float).reshape(-1, 3)
    b = np.asarray(n_last, dtype=float).reshape(-1, 3)
    with np.errstate(invalid="ignore", divide="ignore"):
        la = a / np.linalg.norm(a[:, :2], axis=1, keepdims=True)
        lb = b / np.linalg.norm(b[:, :2], axis=1, keepdims=True)
    th_a, th_b = np.arctan2(la[:, 1], la[:, 0]), np.arctan2(lb[:, 1], lb[:, 0])
    dth = (th_b - th_a + np.pi) % (2 * np.pi) - np.pi
    th = th_b + dth
    rho = -lb[:, 2] + (-lb[:, 2] + la[:, 2])
    out = np.stack([np.cos(th), np.sin(th), -rho], axis=1)
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    bad = ~np.all(np.isfinite(out), axis=1) | ~np.all(np.isfinite(a), axis=1)
    out[bad] = b[bad]
    return out


def warm_kernels(camera: CameraModel, n_legs: int) -> None:
    """Compile (or load from numba's on-disk cache) every kernel of this module with the exact argument
    types of the loop's vision (:class:`jointfree.control.runner.RenderedLegVision`): a uint8 image,
    writable float64 arrays and bool masks (the call sites normalize their inputs with :func:`as_f64`
    and :func:`_as_bool`), the tracker's writable copies of the camera's K and K⁻¹.

    Call it before the drives are enabled: a kernel compiled inside the first control cycle costs
    0.1 s with a warm cache and ~14 s with a cold one (a new machine, any edit of this file) — far
    beyond a drive's heartbeat timeout. Runs each public entry point once on ``n_legs`` synthetic
    legs (0.5 m in front of the camera) and a blank ``camera``-sized image; the results are discarded.
    The tracking kernels (sites, sample_u8, search, fit_judge) are only warmed where :meth:`EdgeTracker.track`
    uses them (a camera without distortion).
    """
    n = max(int(n_legs), 1)
    radius_m = np.full(n, 0.005)
    x_m = np.linspace(-0.05, 0.05, n)
    seg_cam = np.zeros((n, 2, 3))
    seg_cam[:, 0, 0] = seg_cam[:, 1, 0] = x_m
    seg_cam[:, 0, 1], seg_cam[:, 1, 1] = -0.05, 0.05
    seg_cam[:, :, 2] = 0.5
    edges, extents = model_limb_edges(seg_cam, radius_m)
    valid = np.ones((n, 2), bool)
    pred = predict_edges(edges, valid, edges)
    plate_cam = np.array([[-0.05, -0.05, 0.4], [0.05, -0.05, 0.4], [0.0, 0.05, 0.4]])
    mask = visible_site_mask(camera, seg_cam, pred, extents, occluders_cam=[plate_cam])
    legs = LegEdgeTracker(camera, radius_m)
    tracker = legs.tracker
    flat_pred, flat_ext = pred.reshape(-1, 3), extents.reshape(-1, 2, 2)
    measurable_edges(mask, tracker.params, tracker.sites_in_image(flat_pred, flat_ext))
    image = np.full((camera.height, camera.width), 128, np.uint8)
    # The loop's vision's one call per frame (RenderedLegVision: EdgeTracker.track_leg_frame), without
    # and with a last measurement (the blank image tracks nothing: compiled all the same).
    for last, last_valid in ((None, None), (pred, valid)):
        tracker.track_leg_frame(image, seg_cam, radius_m, [plate_cam], last, last_valid, legs.lonely_jump_px)
    # The vision's per-frame geometry of a distance-leg robot (its argument types: see leg_frame_geometry).
    joints = np.zeros((n, 3))
    leg_frame_geometry(
        np.eye(4), joints, joints.copy(), np.eye(4), np.eye(4), plate_cam, plate_hull_order(plate_cam)
    )
    tracker.reset()
    res = tracker.track(image, flat_pred, flat_ext, limit_px=3.0, site_mask=mask)
    tracker.reset()  # the blank image taught it nothing
    legs.check(res, pred, extents, valid)
    leg_lines(res.normals.reshape(n, 2, 3), res.valid.reshape(n, 2), radius_m)
