"""Pipeline benchmarks registered into :mod:`jointfree.bench` (filled as the parts land)."""

from __future__ import annotations
