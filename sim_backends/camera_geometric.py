"""The geometric camera: the features a perfect (or a noisy) vision pipeline would measure, computed
from the TRUE pose and geometry without any pixel.

All features are in the camera frame (OpenCV axes), metres:

* ``cam_T_pattern`` (4, 4): the pattern pose (what ``cv2.solvePnP`` gives), None when the pattern is not
  in view or shows its back;
* ``edges`` (n_legs, 2, 3): the two limb edges of each cylindrical leg as unit interpretation-plane
  normals [n¹, n²] (paper 003 eqs 6–7, via :func:`jointfree.vision.lines.limb_normals`);
* ``edge_valid`` (n_legs, 2): an edge is valid when the camera is outside the cylinder, the leg is in
  front of the camera, at least ``MIN_VISIBLE_PX`` of the edge lie in the image and at least
  ``MIN_VISIBLE_FRACTION`` of its in-image part is not hidden by a leg in front (paper 001 §8);
* ``directions`` (n_legs, 3), ``moments`` (n_legs, 3): the leg axes' Plücker lines (u, h = P × u),
  recomputed from the (noisy) edges (paper 003 eqs 8, 12–13), as a vision pipeline would.

Invalid entries hold zeros (never NaN: a NaN must never reach a law) and are flagged in ``edge_valid``;
a leg's direction and moment are meaningful only where both its edges are valid.

Noise (:class:`GeometricNoise`): pose noise on ``cam_T_pattern`` (a random twist, m and rad, in the
pattern frame); edge noise as in paper 003 §5.1 — each edge line is intersected with the image border,
the two border points get Gaussian pixel noise and are rounded to ``border_round_px`` (1 px: the paper's
"pixel accuracy"), and the edge is rebuilt through them. Border points are in the ideal (undistorted)
image: the vision pipeline is assumed to have undistorted its points.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from jointfree.vision.camera_setup import CameraSetup, PatternSpec
from jointfree.vision.features import Measurement
from jointfree.vision.lines import align_sign, limb_normals

MIN_VISIBLE_PX = 20.0
MIN_VISIBLE_FRACTION = 0.3
# Points sampled along each edge for the self-occlusion test.
_OCCLUSION_SAMPLES = 8


@dataclass(frozen=True)
class GeometricNoise:
    """Measurement noise of the geometric camera.

    Attributes:
        pose_noise_m: σ of each translation component of the pattern-pose error, m.
        pose_noise_rad: σ of each rotation-vector component of the pattern-pose error, rad.
        pixel_noise_px: σ of the Gaussian noise on each edge's two border points, px.
        border_round_px: rounding step of the border points, px (0: none; 1: paper 003 §5.1).
    """

    pose_noise_m: float = 0.0
    pose_noise_rad: float = 0.0
    pixel_noise_px: float = 0.0
    border_round_px: float = 0.0

    def __post_init__(self) -> None:
        for name in ("pose_noise_m", "pose_noise_rad", "pixel_noise_px", "border_round_px"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"GeometricNoise: {name} must be a finite number >= 0, got {v}")

    @property
    def edges_noisy(self) -> bool:
        return self.pixel_noise_px > 0 or self.border_round_px > 0


@dataclass
class TrueFeatures:
    """Exact features of k poses, camera frame (see module docstring). Leading axis k everywhere.

    Attributes:
        cam_T_pattern: (k, 4, 4). pattern_visible: (k,) bool. segments_cam: (k, n, 2, 3) m.
        directions, moments: (k, n, 3). edges: (k, n, 2, 3). edge_valid, visible_fraction: (k, n, 2).
    """

    cam_T_pattern: np.ndarray
    pattern_visible: np.ndarray
    segments_cam: np.ndarray
    directions: np.ndarray
    moments: np.ndarray
    edges: np.ndarray
    edge_valid: np.ndarray
    visible_fraction: np.ndarray


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b over the last axis (3,), broadcasting — np.cross's generality costs ~20 µs a call here."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _limb_normals(u: np.ndarray, h: np.ndarray, radius_m: float) -> np.ndarray:
    """Same as :func:`jointfree.vision.lines.limb_normals` (paper 003 eqs 6–7; the tests check they
    agree), written with the fast cross product for the per-frame path. (…, 3) → (…, 2, 3), NaN inside."""
    d = np.sqrt(np.sum(h * h, -1))
    with np.errstate(invalid="ignore", divide="ignore"):
        hn = h / d[..., None]
        sin_t = radius_m / d
        cos_t = np.sqrt(1.0 - sin_t**2)
    w = _cross(u, hn)
    out = np.stack(
        [-cos_t[..., None] * hn - sin_t[..., None] * w, cos_t[..., None] * hn - sin_t[..., None] * w], -2
    )
    out[~(d > radius_m)] = np.nan
    return out


def _lines_from_edges(edges: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Same as :func:`jointfree.vision.lines.lines_from_edges` (paper 003 eqs 8, 12–13), fast path."""
    n1, n2 = edges[..., 0, :], edges[..., 1, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        c = _cross(n1, n2)
        u = c / np.sqrt(np.sum(c * c, -1, keepdims=True))
        d = n1 - n2
        cos_t = np.clip(np.sqrt(np.sum(d * d, -1)) / 2.0, 0.0, 1.0)
        sin_t = np.sqrt(1.0 - cos_t**2)
        sm = n1 + n2
        D = -(radius_m / sin_t)[..., None] * sm / np.sqrt(np.sum(sm * sm, -1, keepdims=True))
    return u, _cross(D, u)


def _clip_to_image(p0: np.ndarray, p1: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Liang–Barsky clip of 2-D segments (..., 2) to the image rectangle → parameters (t_lo, t_hi) in [0, 1]
    of the inside part (t_hi <= t_lo: nothing inside)."""
    d = p1 - p0
    t_lo = np.zeros(p0.shape[:-1])
    t_hi = np.ones(p0.shape[:-1])
    with np.errstate(divide="ignore", invalid="ignore"):
        for k, hi in ((0, width - 0.5), (1, height - 0.5)):
            dk, pk = d[..., k], p0[..., k]
            par = np.abs(dk) < 1e-12
            ta = (-0.5 - pk) / np.where(par, 1.0, dk)
            tb = (hi - pk) / np.where(par, 1.0, dk)
            inside = (pk >= -0.5) & (pk <= hi)
            t_lo = np.maximum(t_lo, np.where(par, np.where(inside, 0.0, 2.0), np.minimum(ta, tb)))
            t_hi = np.minimum(t_hi, np.where(par, np.where(inside, 1.0, -1.0), np.maximum(ta, tb)))
    return t_lo, t_hi


def _pinhole(K: np.ndarray, P: np.ndarray) -> np.ndarray:
    """(..., 3) camera points → (..., 2) ideal (undistorted) pixels."""
    with np.errstate(divide="ignore", invalid="ignore"):
        x = P[..., 0] / P[..., 2]
        y = P[..., 1] / P[..., 2]
    return np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], axis=-1)


def _hidden_by_cylinders(
    points: np.ndarray,
    axes_p0: np.ndarray,
    axes_u: np.ndarray,
    lengths: np.ndarray,
    radius: float,
    own: np.ndarray,
) -> np.ndarray:
    """(k, m) bool: the segment from the camera centre to each point (k, m, 3) crosses one of the finite
    cylinders (axes (k, n, 3), unit dirs (k, n, 3), lengths (k, n)) before reaching the point. ``own``
    (m,) is the leg each point belongs to (never its own occluder)."""
    # The ray t·r (t in (0, 1)) meets the cylinder |(t·r − P0) × U| = radius (U unit) where
    # A t² − 2 B t + C = 0 with A = |r × U|², B = (r × U)·(P0 × U), C = |P0 × U|² − radius². With
    # U·U = 1 these are dot products only (Lagrange's identity), (k, m, n) matrix products instead of
    # cross products of (k, m, n, 3) arrays: the camera computes this every frame.
    rU = points @ np.swapaxes(axes_u, 1, 2)  # r·U (k, m, n)
    rP = points @ np.swapaxes(axes_p0, 1, 2)  # r·P0
    rr = np.sum(points * points, -1)[..., None]  # |r|² (k, m, 1)
    PU = np.sum(axes_p0 * axes_u, -1)[:, None, :]  # P0·U (k, 1, n)
    PP = np.sum(axes_p0 * axes_p0, -1)[:, None, :]  # |P0|²
    A = rr - rU * rU
    B = rP - rU * PU
    C = PP - PU * PU - radius**2
    disc = B * B - A * C
    ok = (disc > 0) & (A > 1e-18)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (B - np.sqrt(np.where(ok, disc, 0.0))) / np.where(ok, A, 1.0)
    s = t * rU - PU  # (t·r − P0)·U: where along the axis the ray meets the surface
    hit = ok & (t > 1e-6) & (t < 1.0 - 1e-6) & (s >= 0) & (s <= lengths[:, None])
    hit[:, np.arange(points.shape[1]), own] = False
    return np.asarray(np.any(hit, axis=2))


def true_features_batch(
    setup: CameraSetup,
    radius_m: float,
    segments_base: np.ndarray,
    base_T_platform: np.ndarray,
    *,
    occlusion: bool = True,
    plate_outline: np.ndarray | None = None,
) -> TrueFeatures:
    """Exact features of k TRUE poses ``base_T_platform`` (k, 4, 4), legs ``segments_base``
    (k, n, 2, 3) (base frame, m, from the TRUE geometry) of radius ``radius_m``. ``occlusion``: test
    each edge against the legs in front of it (paper 001 §8)."""
    model = setup.model
    k, n = segments_base.shape[:2]
    if setup.mount == "eye_to_hand":
        cam_T_base = np.broadcast_to(setup.cam_T_base(np.eye(4)), (k, 4, 4))
        cam_T_pattern = cam_T_base @ (base_T_platform @ setup.platform_T_pattern)
    else:
        assert setup.platform_T_cam is not None and setup.base_T_pattern is not None
        cam_T_base = _inverse_poses(base_T_platform @ setup.platform_T_cam)
        cam_T_pattern = cam_T_base @ setup.base_T_pattern
    R, t = cam_T_base[:, None, None, :3, :3], cam_T_base[:, None, None, :3, 3]
    seg = np.sum(R * segments_base[..., None, :], -1) + t  # (k, n, 2, 3) camera frame
    p0, p1 = seg[:, :, 0], seg[:, :, 1]
    d = p1 - p0
    L = np.sqrt(np.sum(d * d, -1))
    u = d / L[..., None]
    h = _cross(p0, u)
    edges = _limb_normals(u, h, radius_m)  # (k, n, 2, 3), NaN when the camera is inside a leg
    valid = np.isfinite(edges).all(axis=-1) & (np.minimum(p0[..., 2], p1[..., 2]) > 1e-3)[..., None]
    # Each limb line is the axis shifted by R·n^j (lines.limb_segments): its end points.
    with np.errstate(invalid="ignore"):
        limb = seg[:, :, None, :, :] + radius_m * edges[:, :, :, None, :]  # (k, n, 2 edges, 2 ends, 3)
    px = _pinhole(model.K, limb)
    t_lo, t_hi = _clip_to_image(px[..., 0, :], px[..., 1, :], model.width, model.height)
    dpx = px[..., 1, :] - px[..., 0, :]
    with np.errstate(invalid="ignore"):
        vis_px = np.clip(t_hi - t_lo, 0.0, None) * np.sqrt(np.sum(dpx * dpx, -1))
        valid &= vis_px >= MIN_VISIBLE_PX
    frac = valid.astype(float)
    if occlusion and n > 1 and np.any(valid):
        # Sample the in-image part of each edge and test the rays to the samples against the other legs.
        sp = (np.arange(_OCCLUSION_SAMPLES) + 0.5) / _OCCLUSION_SAMPLES
        ts = np.where(valid[..., None], t_lo[..., None] + (t_hi - t_lo)[..., None] * sp, 0.5)  # (k, n, 2, S)
        z0, z1 = limb[..., 0, 2][..., None], limb[..., 1, 2][..., None]
        with np.errstate(invalid="ignore", divide="ignore"):
            lam = ts * z0 / (ts * z0 + (1.0 - ts) * z1)  # image parameter → 3-D parameter on the line
        a0 = limb[..., 0, None, :]
        pts = np.nan_to_num(a0 + lam[..., None] * (limb[..., 1, None, :] - a0))
        own = np.broadcast_to(np.arange(n)[:, None, None], (n, 2, _OCCLUSION_SAMPLES)).reshape(-1)
        hidden = _hidden_by_cylinders(pts.reshape(k, -1, 3), p0, u, L, radius_m, own)
        if plate_outline is not None:
            hidden |= _hidden_by_plate(pts.reshape(k, -1, 3), cam_T_pattern, plate_outline)
        frac = np.where(valid, 1.0 - hidden.reshape(k, n, 2, -1).mean(axis=-1), 0.0)
        valid &= frac >= MIN_VISIBLE_FRACTION
    return TrueFeatures(
        cam_T_pattern=cam_T_pattern,
        pattern_visible=pattern_visible_batch(setup, cam_T_pattern),
        segments_cam=seg,
        directions=u,
        moments=h,
        edges=np.nan_to_num(edges),
        edge_valid=valid,
        visible_fraction=frac,
    )


def _inverse_poses(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid poses (k, 4, 4)."""
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[:, :3, :3], 1, 2)
    out[:, :3, :3] = Rt
    out[:, :3, 3] = -np.einsum("kij,kj->ki", Rt, T[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


@functools.lru_cache(maxsize=16)
def _object_points(pattern: PatternSpec) -> np.ndarray:
    """The pattern's feature points (k, 3), pattern frame, m — computed once per (frozen) pattern: the
    camera asks every frame. Read-only."""
    pts = pattern.object_points()
    pts.setflags(write=False)
    return pts


def pattern_visible_batch(setup: CameraSetup, cam_T_pattern: np.ndarray) -> np.ndarray:
    """(k,) bool for poses (k, 4, 4): every pattern feature point projects into the image (1 px margin)
    from in front, and the printed face (−z of the pattern frame) faces the camera."""
    k = cam_T_pattern.shape[0]
    if setup.pattern.kind == "none":
        return np.zeros(k, dtype=bool)
    obj = _object_points(setup.pattern)
    P = obj @ np.swapaxes(cam_T_pattern[:, :3, :3], 1, 2) + cam_T_pattern[:, None, :3, 3]  # (k, m, 3)
    front = np.all(P[..., 2] > 1e-3, axis=1)
    facing = np.sum(cam_T_pattern[:, :3, 2] * cam_T_pattern[:, :3, 3], -1) > 0
    inside = setup.model.in_image(setup.model.project(P.reshape(-1, 3)), 1.0).reshape(k, -1).all(axis=1)
    return np.asarray(front & facing & inside)


def true_features(
    setup: CameraSetup,
    radius_m: float,
    segments_base: np.ndarray,
    base_T_platform: np.ndarray,
    plate_outline: np.ndarray | None = None,
) -> TrueFeatures:
    """:func:`true_features_batch` for one pose (arrays keep their leading axis of 1)."""
    return true_features_batch(
        setup, radius_m, segments_base[None], np.asarray(base_T_platform)[None], plate_outline=plate_outline
    )


def _hidden_by_plate(points: np.ndarray, cam_T_pattern: np.ndarray, outline: np.ndarray) -> np.ndarray:
    """(k, m) bool: the ray to each point (k, m, 3) crosses the plate — the convex ``outline`` (p, 2) in
    the pattern plane (pattern-frame x, y, m) at ``cam_T_pattern`` (k, 4, 4) — before the point."""
    R = cam_T_pattern[:, :3, :3]
    O = cam_T_pattern[:, :3, 3]
    N = R[:, :, 2]  # (k, 3)
    num = np.sum(N * O, -1)[:, None]  # N·O
    den = (points @ N[:, :, None])[..., 0]  # N·P (k, m)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = num / den  # the plane along the ray to P at t·P (t = 1 at the point)
    X = t[..., None] * points - O[:, None, :]
    q = X @ R[:, :, :2]  # (k, m, 2): the pattern-plane coordinates x, y
    qx, qy = q[..., 0], q[..., 1]
    a = outline
    b = np.roll(outline, -1, axis=0)
    area = float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    side = np.sign(area) if area != 0 else 1.0
    # Inside the convex outline: on the inner side of every edge (p edges at once, (k, m, p)).
    ax, ay, bx, by = a[:, 0], a[:, 1], b[:, 0], b[:, 1]
    cross = (bx - ax) * (qy[..., None] - ay) - (by - ay) * (qx[..., None] - ax)
    inside = np.all(side * cross >= 0, axis=-1)
    return np.asarray(inside & (t > 1e-6) & (t < 1.0 - 1e-6))


def pattern_visible(setup: CameraSetup, cam_T_pattern: np.ndarray) -> bool:
    """:func:`pattern_visible_batch` for one pose (4, 4)."""
    return bool(pattern_visible_batch(setup, np.asarray(cam_T_pattern)[None])[0])


def noisy_edges(
    setup: CameraSetup, edges: np.ndarray, valid: np.ndarray, noise: GeometricNoise, rng: np.random.Generator
) -> np.ndarray:
    """Paper 003 §5.1 on edges (..., 2, 3): border points + pixel noise + rounding → rebuilt normals,
    orientation kept. Invalid edges (``valid`` (..., 2) False) are returned unchanged."""
    if not noise.edges_noisy:
        return edges
    model = setup.model
    pts = model.normal_to_border_points(edges)  # (..., 2, 2, 2), NaN for a line missing the image
    if noise.pixel_noise_px > 0:
        pts = pts + rng.normal(0.0, noise.pixel_noise_px, pts.shape)
    if noise.border_round_px > 0:
        q = noise.border_round_px
        pts = np.floor(pts / q + 0.5) * q
    rebuilt = align_sign(model.border_points_to_normal(pts), edges)
    ok = valid & np.isfinite(rebuilt).all(axis=-1)
    return np.where(ok[..., None], rebuilt, edges)


def _se3_exp_batch(tw: np.ndarray) -> np.ndarray:
    """exp of twists (k, 6) (v, ω) → (k, 4, 4); the batch form of base.se3_exp."""
    v, w = tw[:, :3], tw[:, 3:]
    th = np.sqrt(np.sum(w * w, -1))[:, None, None]
    W = np.zeros((len(tw), 3, 3))
    W[:, 0, 1], W[:, 0, 2], W[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    W[:, 1, 0], W[:, 2, 0], W[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    W2 = W @ W
    small = th < 1e-9
    ths = np.where(small, 1.0, th)
    A = np.where(small, 1.0, np.sin(ths) / ths)
    B = np.where(small, 0.5, (1 - np.cos(ths)) / ths**2)
    C = np.where(small, 1.0 / 6.0, (ths - np.sin(ths)) / ths**3)
    eye = np.eye(3)[None]
    T = np.zeros((len(tw), 4, 4))
    T[:, :3, :3] = eye + A * W + B * W2
    T[:, :3, 3] = np.einsum("kij,kj->ki", eye + B * W + C * W2, v)
    T[:, 3, 3] = 1.0
    return T


@dataclass
class MeasuredBatch:
    """Noisy features of k frames (what :func:`measure` packs into Measurements), camera frame.

    Attributes:
        cam_T_pattern: (k, 4, 4), meaningful where ``pattern_visible`` (k,).
        edges: (k, n, 2, 3) unit normals, zeros where ``edge_valid`` (k, n, 2) is False.
        directions, moments: (k, n, 3), zeros where ``leg_valid`` (k, n) is False.
    """

    cam_T_pattern: np.ndarray
    pattern_visible: np.ndarray
    edges: np.ndarray
    edge_valid: np.ndarray
    leg_valid: np.ndarray
    directions: np.ndarray
    moments: np.ndarray


def apply_noise(
    feats: TrueFeatures,
    setup: CameraSetup,
    radius_m: float,
    noise: GeometricNoise,
    rng: np.random.Generator,
    occluded: np.ndarray | None = None,
) -> MeasuredBatch:
    """Noise and loss on exact features of k frames; ``occluded`` (k, n) bool marks legs hidden by a fault."""
    valid = feats.edge_valid.copy()
    if occluded is not None:
        valid &= ~occluded[..., None]
    edges = noisy_edges(setup, feats.edges, valid, noise, rng)
    both = np.asarray(valid.all(axis=-1))
    if noise.edges_noisy:
        u, h = _lines_from_edges(edges, radius_m)
        # A line fitted to an image has no orientation: align with the model's (the true) direction.
        flip = np.sign(np.sum(u * feats.directions, axis=-1, keepdims=True))
        flip[flip == 0] = 1.0
        u, h = u * flip, h * flip
        both &= np.isfinite(u).all(axis=-1) & np.isfinite(h).all(axis=-1)
    else:
        u, h = feats.directions, feats.moments
    cam_T_pattern = feats.cam_T_pattern
    if noise.pose_noise_m > 0 or noise.pose_noise_rad > 0:
        k = len(cam_T_pattern)
        tw = np.concatenate(
            [rng.normal(0.0, noise.pose_noise_m, (k, 3)), rng.normal(0.0, noise.pose_noise_rad, (k, 3))],
            axis=1,
        )
        cam_T_pattern = cam_T_pattern @ _se3_exp_batch(tw)
    return MeasuredBatch(
        cam_T_pattern=cam_T_pattern,
        pattern_visible=feats.pattern_visible,
        edges=np.where(valid[..., None], edges, 0.0),
        edge_valid=valid,
        leg_valid=both,
        directions=np.where(both[..., None], u, 0.0),
        moments=np.where(both[..., None], h, 0.0),
    )


def measure_batch(
    setup: CameraSetup,
    radius_m: float,
    segments_base: np.ndarray,
    base_T_platform: np.ndarray,
    noise: GeometricNoise | None = None,
    rng: np.random.Generator | None = None,
    *,
    occlusion: bool = True,
) -> MeasuredBatch:
    """Noisy features of k poses at once (sweeps): segments (k, n, 2, 3) and poses (k, 4, 4), base frame."""
    feats = true_features_batch(setup, radius_m, segments_base, base_T_platform, occlusion=occlusion)
    return apply_noise(feats, setup, radius_m, noise or GeometricNoise(), rng or np.random.default_rng(0))


def to_measurement(
    batch: MeasuredBatch, index: int, timestamp_s: float, feats: TrueFeatures | None = None
) -> Measurement:
    """Frame ``index`` of a batch as a :class:`Measurement` (``cam_T_pattern`` None when not in view)."""
    valid = batch.edge_valid[index]
    quality = {
        "edges_valid": float(valid.sum()),
        "legs_valid": float(batch.leg_valid[index].sum()),
        "pattern_visible": float(batch.pattern_visible[index]),
    }
    if feats is not None:
        vf = feats.visible_fraction[index][valid]
        quality["min_visible_fraction"] = float(vf.min()) if vf.size else 0.0
    return Measurement(
        timestamp_s=float(timestamp_s),
        cam_T_pattern=np.array(batch.cam_T_pattern[index]) if batch.pattern_visible[index] else None,
        edges=np.array(batch.edges[index]),
        edge_valid=np.array(valid),
        directions=np.array(batch.directions[index]),
        moments=np.array(batch.moments[index]),
        quality=quality,
        reprojection_error_px=None,
    )


def measure(
    setup: CameraSetup,
    radius_m: float,
    segments_base: np.ndarray,
    base_T_platform: np.ndarray,
    timestamp_s: float,
    noise: GeometricNoise | None = None,
    rng: np.random.Generator | None = None,
    occluded_legs: tuple[int, ...] = (),
) -> Measurement:
    """One geometric-camera measurement at the TRUE pose ``base_T_platform`` (4, 4) of legs
    ``segments_base`` (n, 2, 3) (base frame, TRUE geometry); ``occluded_legs`` 0-based legs lost."""
    feats = true_features(setup, radius_m, segments_base, base_T_platform)
    occ = None
    if occluded_legs:
        occ = np.zeros((1, segments_base.shape[0]), dtype=bool)
        occ[0, [i for i in occluded_legs if 0 <= i < segments_base.shape[0]]] = True
    batch = apply_noise(
        feats,
        setup,
        radius_m,
        noise or GeometricNoise(),
        rng if rng is not None else np.random.default_rng(0),
        occ,
    )
    return to_measurement(batch, 0, timestamp_s, feats)


def edges_batch(
    setup: CameraSetup, radius_m: float, segments_base: np.ndarray, cam_T_base: np.ndarray
) -> np.ndarray:
    """Exact limb edges for many poses at once: segments (k, n, 2, 3) base frame, ``cam_T_base`` (4, 4)
    or (k, 4, 4) → (k, n, 2, 3) unit normals via :func:`jointfree.vision.lines.limb_normals` (NaN where
    the camera is inside a leg). No visibility test (use :func:`true_features_batch` for that)."""
    T = np.broadcast_to(cam_T_base, (segments_base.shape[0], 4, 4))
    seg = np.einsum("kij,knej->knei", T[:, :3, :3], segments_base) + T[:, None, None, :3, 3]
    d = seg[:, :, 1] - seg[:, :, 0]
    u = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return limb_normals(u, _cross(seg[:, :, 0], u), radius_m)
