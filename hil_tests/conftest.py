"""Shared test fixtures: where the real reference data lives, and a guard that keeps every test on loopback."""

from __future__ import annotations

import ipaddress
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

REAL_DATA_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


@pytest.fixture
def real_data_dir() -> Path:
    """../shared/data/real, or skip: a user's clone has no shared/ folder."""
    if not REAL_DATA_DIR.is_dir():
        pytest.skip(f"real reference data not found at {REAL_DATA_DIR}")
    return REAL_DATA_DIR


def _is_loopback(address: Any) -> bool:
    if not isinstance(address, tuple) or not address:
        return True  # AF_UNIX paths and the like
    host = address[0]
    if host in ("", "localhost"):
        return host == "localhost"
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name other than localhost would need resolving: refuse


@pytest.fixture(autouse=True)
def _loopback_only(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Fail any test that binds, connects or sends to an address outside 127.0.0.0/8 (or ::1)."""
    original = {name: getattr(socket.socket, name) for name in ("bind", "connect", "connect_ex", "sendto")}

    def guarded(name: str) -> Any:
        def method(self: socket.socket, *args: Any) -> Any:
            address = args[-1] if name == "sendto" else args[0]
            if self.family in (socket.AF_INET, socket.AF_INET6) and not _is_loopback(address):
                raise AssertionError(f"test tried socket.{name} to {address!r}: only loopback is allowed")
            return original[name](self, *args)

        return method

    for name in original:
        monkeypatch.setattr(socket.socket, name, guarded(name))
    yield
