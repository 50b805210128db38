"""The parts of the process-level failsafes that need no real-time SITL, on real ptys and files.

The truth file (``sitl.truth``) at 10 Hz of simulated time and readable while written; the shared
clock leaving a hung or dead companion behind (``companion.io.simclock``); a base device that is
unplugged and plugged back under the same name (``sitl.world.PtyLine``); and the real Runtime
starting without its base port, saying so, and opening it when it appears, losing it and opening
it again, all without stopping its loop.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymavlink import mavutil

from companion.clock import ManualClock
from companion.io.simclock import COMPANION_HANG_S, MAX_WORLD_LEAD_S, SharedSimClock
from companion.io.transports import open_transport
from companion.runtime import Runtime, RuntimeConfig
from sitl.truth import TRUTH_COLUMNS, TruthWriter, read_truth
from sitl.world import PtyLine, World
from tests.sitl_gcs import free_udp_port

HOME = (38.40645, -110.79192)


def test_truth_rows_come_at_10_hz_of_simulated_time_and_are_readable_while_written(tmp_path: Path) -> None:
    world = World(*HOME, seed=3)
    path = tmp_path / "truth.csv"
    truth = TruthWriter(path)
    truth(world)
    for _ in range(250):  # 2.5 s in 10 ms steps
        world.step(0.01)
        truth(world)
    assert path.read_text(encoding="utf-8").splitlines()[0] == ",".join(TRUTH_COLUMNS)
    rows = read_truth(path)  # before close: each row is on disk once written
    assert [round(r.t_s, 3) for r in rows] == [round(0.1 * i, 3) for i in range(26)]
    lat_deg, lon_deg = world.position_ll()
    last = rows[-1]
    assert math.isclose(last.lat_deg, lat_deg, abs_tol=1e-8) and math.isclose(last.lon_deg, lon_deg, abs_tol=1e-8)
    assert (last.left_duty, last.right_duty, last.speed_mps) == (0.0, 0.0, 0.0)  # no command: the base is neutral
    truth.close()
    with path.open("a", encoding="utf-8") as fh:
        fh.write("2.6,38.4")  # a row still being written is not read
    assert len(read_truth(path)) == 26


def test_the_world_leaves_a_hung_companion_behind_and_waits_again_once_it_moves(tmp_path: Path) -> None:
    wall = [0.0]
    world = SharedSimClock(tmp_path / "clock.bin", create=True, wall_clock=lambda: wall[0])
    companion = SharedSimClock(tmp_path / "clock.bin")
    try:
        companion.set_companion_time_s(10.0)
        ahead_s = 10.0 + MAX_WORLD_LEAD_S + 0.01
        assert not world.world_may_step(ahead_s), "a companion that is behind is waited for"
        wall[0] = COMPANION_HANG_S - 0.1
        assert not world.world_may_step(ahead_s), "for up to COMPANION_HANG_S of wall time"
        wall[0] = COMPANION_HANG_S + 0.1
        assert world.world_may_step(ahead_s) and world.hangs == 1, "then the world goes on without it"
        wall[0] += 10.0
        assert world.world_may_step(ahead_s + 30.0), "and keeps going while its time stands still"
        companion.set_companion_time_s(ahead_s + 30.0)  # it wakes up on the world's time
        assert not world.world_may_step(ahead_s + 30.0 + MAX_WORLD_LEAD_S + 0.01), "waited for again"
        world.detach_companion()  # the world saw it exit
        assert math.isnan(companion.companion_time_s())
        assert world.world_may_step(1e6)
    finally:
        world.close()
        companion.close()


def test_an_unplugged_device_hangs_up_its_port_and_is_reopened_under_the_same_name(tmp_path: Path) -> None:
    line = PtyLine(tmp_path / "base.tty")
    port = open_transport(f"{line.link}:115200", name="base")
    try:
        assert port.connected
        os.write(line.fd, b"hello")
        assert _read_until(port, b"hello") == b"hello"
        line.unplug()
        assert line.apply() and not line.plugged and not line.link.exists()
        _read_until(port, b"", until_lost=True)
        assert not port.connected and port.losses == 1
        port.reopen_if_needed(100.0)
        assert not port.connected, "no device under the name: nothing to open"
        line.plug()
        assert line.apply() and line.link.exists()
        port.reopen_if_needed(100.5)
        assert not port.connected, "retried at most once a second"
        port.reopen_if_needed(101.1)
        assert port.connected and port.opens == 2
        os.write(line.fd, b"again")
        assert _read_until(port, b"again") == b"again"
    finally:
        port.close()
        line.close()


def _read_until(port, want: bytes, until_lost: bool = False, timeout_s: float = 2.0) -> bytes:
    got = b""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got += port.read()
        if (until_lost and not port.connected) or (want and want in got):
            return got
        time.sleep(0.01)
    raise AssertionError(f"timed out: {got!r}, connected {port.connected}")


class _Companion:
    """The real Runtime on ptys (GPS, base) and UDP (a pymavlink GCS), passes made by the test."""

    def __init__(self, tmp: Path) -> None:
        self.gps = PtyLine(tmp / "gps.tty")
        self.base_path = tmp / "base.tty"
        port = free_udp_port()
        os.environ["MAVLINK20"] = "1"
        self.gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="ardupilotmega",
                                              source_system=255, source_component=190)
        config = RuntimeConfig(gcs_urls=[f"udpout:127.0.0.1:{port}"], gps_url=f"{self.gps.link}:9600",
                               base_url=f"{self.base_path}:115200", state_dir=tmp / "state", tlog=False)
        self.clock = ManualClock(100.0)
        self.runtime = Runtime(config, clock=self.clock)
        self.texts: list[str] = []

    def run_for(self, duration_s: float, dt_s: float = 0.05) -> None:
        for _ in range(round(duration_s / dt_s)):
            self.clock.set(self.clock.now_s() + dt_s)
            self.runtime.service(self.clock.now_s())
        self._collect()

    def _collect(self) -> None:
        deadline = time.monotonic() + 0.2
        while time.monotonic() < deadline:
            msg = self.gcs.recv_match(type="STATUSTEXT", blocking=True, timeout=0.05)
            if msg is not None:
                self.texts.append(msg.text)

    def close(self) -> None:
        self.runtime.close()
        self.gcs.close()
        self.gps.close()


@pytest.fixture
def companion(tmp_path: Path) -> Iterator[_Companion]:
    c = _Companion(tmp_path)
    try:
        yield c
    finally:
        c.close()


def test_the_companion_starts_without_its_base_port_and_opens_it_when_it_appears(companion: _Companion) -> None:
    runtime = companion.runtime
    runtime.start()
    companion.run_for(0.5)
    assert "Base port not found: motors off, retrying" in companion.texts
    assert runtime.cycles >= 9, "the loop runs without its base"
    base = PtyLine(companion.base_path)
    try:
        companion.run_for(1.5)  # the port is retried once a second
        assert companion.texts[-1] == "Base port open"
        assert runtime.base_transport.connected
        base.unplug()
        base.apply()
        companion.run_for(0.5)
        assert companion.texts[-1] == "Base port lost: reopening when it returns"
        cycles = runtime.cycles
        base.plug()
        base.apply()
        companion.run_for(1.5)
        assert companion.texts[-1] == "Base port open"
        assert runtime.cycles - cycles >= 29 and runtime.base_transport.opens == 2
    finally:
        base.close()
