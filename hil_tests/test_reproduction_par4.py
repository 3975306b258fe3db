"""Paper 001 §7.3: Par4 leg-edge servoing, a translation along three axes plus a rotation about z."""

from __future__ import annotations

import numpy as np

from jointfree.control import reproductions as rep


def test_par4_leg_edge_servoing_converges() -> None:
    r = rep.par4_leg_edge(duration_s=3.0, rate_hz=20.0)
    assert r.trace.stop_reason is None, r.trace.stop_message
    offset = np.asarray(rep.PAR4_TARGET_OFFSET) - np.asarray(rep.PAR4_START_OFFSET)
    assert np.all(np.abs(offset[:3]) > 0.05) and abs(offset[3]) > 0.3  # three axes and a rotation
    p, o = r.final_errors
    d_t, d_r = rep.pose_distance(r.base_T_start, r.base_T_target)
    assert p < 0.01 * d_t and o < 0.01 * d_r
