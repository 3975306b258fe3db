"""Laws (see docs/ARCHITECTURE.md)."""
