"""Calibration (see docs/ARCHITECTURE.md)."""
