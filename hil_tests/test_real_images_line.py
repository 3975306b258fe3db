"""On ViSP's real line sequence (33 frames, 365×256, one strong edge, hand-held motion of up to ~12 px
per frame, no ground truth): the moving-edge tracker, started from a full-frame LSD detection (no
click), follows the line while it is in view (with the LSD fallback where a hand-held jerk exceeds
the search range) and never jumps: in every frame the tracked line lies
within 1 px of an independent full-frame LSD detection of that edge, so the tracked motion between
frames equals the edge's own motion within 2 px; when the line leaves the image it is reported lost."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from jointfree.vision.camera_model import CameraModel
from jointfree.vision.edge_tracker import EdgeTracker, EdgeTrackerParams

DATA = Path(__file__).resolve().parents[1].parent / "shared/data/real/visp/line"
pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason=f"real data not present: {DATA}")


def _mid_offset(cam: CameraModel, n: np.ndarray, ref: np.ndarray) -> float:
    """Signed px distance from line ``ref`` of the middle of line ``n``'s chord in the image."""
    mid = cam.normal_to_border_points(n).mean(axis=0)
    lr = cam.normal_to_pixel_line(ref)
    return float(mid @ lr[:2] + lr[2])


def test_line_followed_without_jump_while_in_view() -> None:
    files = sorted(DATA.glob("*.pgm"))
    assert len(files) == 33
    frames = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    cam = CameraModel.default(365, 256, 60.0)  # no intrinsics given: a line in pixels needs none
    tracker = EdgeTracker(cam, EdgeTrackerParams(search_px=14, max_jump_px=14.0))
    segs = tracker.detect_segments(frames[0])
    longest = segs[np.argmax(np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1))]
    pred = cam.normal_through_pixels(longest[0], longest[1])[0]
    tracked, independent, reacquired = [], [], []
    for k, img in enumerate(frames):
        res = tracker.track(img, pred)
        if not res.valid[0] and res.n_sites[0] >= 12:
            # Moved beyond the ±14 px search (the hand-held motion reaches ~20 px): the LSD fallback.
            res = tracker.reacquire(img, pred[None])
            reacquired.append(k)
        if not res.valid[0]:
            # Lost only where the line has left the image (its chord is nearly out of view).
            assert res.n_sites[0] < 12, (
                f"frame {k}: lost with {res.n_sites[0]} sites in view: {res.reason[0]}"
            )
            break
        assert res.residual_px[0] < 0.5, (k, res.residual_px)
        n = res.normals[0]
        # Independent measurement: the LSD segments lying along the tracked line.
        segs = tracker.detect_segments(img)
        lp = cam.normal_to_pixel_line(n)
        d = np.abs(segs @ lp[:2] + lp[2]).max(axis=1)
        length = np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1)
        on = np.flatnonzero((d < 1.0) & (length > 40))
        assert on.size, f"frame {k}: no LSD segment within 1 px of the tracked line"
        best = on[np.argmax(length[on])]
        tracked.append(n)
        independent.append(cam.normal_through_pixels(segs[best, 0], segs[best, 1])[0])
        pred = n
    assert len(tracked) >= 28, f"followed only {len(tracked)} frames"
    assert len(reacquired) <= 6, f"re-acquired in frames {reacquired}"  # measured: 22, 28, 29, 30
    steps = [abs(_mid_offset(cam, tracked[k], tracked[k - 1])) for k in range(1, len(tracked))]
    assert max(steps) > 5.0  # the edge really moves
    # Frame-to-frame motion of the tracked line vs the independently detected one: no jump > 2 px.
    diff = [
        abs(
            _mid_offset(cam, tracked[k], tracked[k - 1])
            - _mid_offset(cam, independent[k], independent[k - 1])
        )
        for k in range(1, len(tracked))
    ]
    assert max(diff) < 2.0, f"largest jump against the independent detection {max(diff):.2f} px"
