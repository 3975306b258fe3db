"""What vision hands to a control law: one :class:`Measurement` per frame, in the camera frame.

Both the image pipeline (edge tracking, pattern pose) and the simulator's geometric camera produce it.
A feature that was not measured, or was lost, is ``None`` or flagged invalid — never silently wrong.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Measurement:
    """Features measured in one frame, all in the camera frame.

    Attributes:
        timestamp_s: capture time of the frame, s (run clock).
        cam_T_pattern: (4, 4) pose of the observed pattern in the camera frame, or None.
        edges: (n_legs, 2, 3) binormalized limb-edge normals n (unit) of each leg's two edges, or None;
            zeros (never NaN) for lost edges.
        edge_valid: (n_legs, 2) bool, False for a lost edge.
        directions: (n_legs, 3) unit leg directions u, or None; zeros for a leg with a lost edge.
        moments: (n_legs, 3) Plücker moments h = P × u of the leg axes (m), or None; zeros likewise.
        quality: named scalars (inlier ratios, residuals…), for the log.
        reprojection_error_px: RMS reprojection error of a pattern pose, px, or None.
    """

    timestamp_s: float
    cam_T_pattern: np.ndarray | None = None
    edges: np.ndarray | None = None
    edge_valid: np.ndarray | None = None
    directions: np.ndarray | None = None
    moments: np.ndarray | None = None
    quality: dict[str, float] = field(default_factory=dict)
    reprojection_error_px: float | None = None

    def is_finite(self) -> bool:
        """True when every present feature array is finite (NaN/inf must never reach a law)."""
        arrays = [self.cam_T_pattern, self.edges, self.directions, self.moments]
        return all(a is None or bool(np.all(np.isfinite(a))) for a in arrays)

    def legs_valid(self) -> np.ndarray | None:
        """(n_legs,) bool: both edges of the leg measured, or None without edges."""
        if self.edge_valid is None:
            return None
        return np.asarray(np.asarray(self.edge_valid, dtype=bool).all(axis=-1), dtype=bool)
