"""The test suite itself refuses any address outside loopback (the project's network rule)."""

from __future__ import annotations

import socket

import pytest


def test_binding_to_a_non_loopback_address_fails_the_test() -> None:
    with (
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s,
        pytest.raises(AssertionError, match="loopback"),
    ):
        s.bind(("0.0.0.0", 0))


def test_sending_to_a_private_address_is_refused_before_any_packet() -> None:
    with (
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s,
        pytest.raises(AssertionError, match="loopback"),
    ):
        s.sendto(b"x", ("192.168.1.1", 9))


def test_loopback_is_allowed() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        assert s.getsockname()[0] == "127.0.0.1"
