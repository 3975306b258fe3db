"""Diagnosis (see docs/ARCHITECTURE.md)."""
