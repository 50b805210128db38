"""One clock: the implementations, and the transports reading the clock they are given."""

from __future__ import annotations

import math
import socket
import time

import pytest

from companion.clock import ManualClock, MonotonicClock, ScaledClock
from companion.io.transports import open_transport


def test_manual_clock_moves_only_forward_and_stamps_logs_from_its_start() -> None:
    clock = ManualClock(epoch_start_s=1000.0)
    clock.set(2.5)
    assert clock.now_s() == 2.5 and clock.epoch_s() == 1002.5 and clock.speedup == math.inf
    with pytest.raises(ValueError, match="cannot go back"):
        clock.set(1.0)


def test_scaled_and_monotonic_clocks() -> None:
    scaled = ScaledClock(4.0)
    a, b = MonotonicClock().now_s(), scaled.now_s()
    assert b == pytest.approx(4.0 * a, abs=0.05) and scaled.speedup == 4.0
    assert abs(MonotonicClock().epoch_s() - time.time()) < 1.0
    with pytest.raises(ValueError):
        ScaledClock(0.0)


def test_a_udp_link_forgets_peers_on_the_clock_it_is_given() -> None:
    """udpout also answers other senders for 10 s: 10 s of the given clock, not of the wall."""
    clock = ManualClock()
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.settimeout(1.0)
    link = open_transport(f"udpout:127.0.0.1:{sink.getsockname()[1]}", clock=clock)
    try:
        peer.sendto(b"hello", ("127.0.0.1", link.local_address[1]))
        deadline = time.monotonic() + 2.0
        while not link.read() and time.monotonic() < deadline:
            time.sleep(0.01)
        link.write(b"one")
        assert peer.recv(64) == b"one"
        clock.set(11.0)  # no wall time passes
        link.write(b"two")
        peer.settimeout(0.3)
        with pytest.raises(TimeoutError):
            peer.recv(64)
    finally:
        link.close()
        sink.close()
        peer.close()
