"""The SITL's shared clock: unit behaviour, the world waiting for bytes the companion has not read
(real ptys), and a companion or world frozen mid-drive costs nothing."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.io.simclock import LINE_STALL_S, MAX_WORLD_LEAD_S, SharedSimClock
from companion.io.transports import open_transport
from companion.nav.geo import LocalFrame, haversine_m
from sitl.world import World, make_pty, run_world_realtime
from tests.sitl_gcs import Gcs, free_udp_port, processes_with, sitl_process, waypoint

HOME = (38.40645, -110.79192)


@dataclass
class _Counter:
    """A transport's read counter, as the companion's clock sees it."""

    bytes_in: int = 0


def test_two_views_of_one_file(tmp_path: Path) -> None:
    world = SharedSimClock(tmp_path / "clock.bin", create=True)
    companion = SharedSimClock(tmp_path / "clock.bin")
    assert companion.world_time_s() == 0.0 and math.isnan(world.companion_time_s())
    world.set_world_time_s(12.34)
    assert companion.world_time_s() == 12.34
    assert world.world_may_step(100.0), "no companion attached yet: the world runs free"
    companion.set_companion_time_s(12.0)
    assert world.world_may_step(12.0 + MAX_WORLD_LEAD_S)
    assert not world.world_may_step(12.0 + MAX_WORLD_LEAD_S + 0.01)
    companion.set_companion_time_s(math.nan)  # the companion exits
    assert world.world_may_step(1e9)
    world.close()
    companion.close()


_WRITER = """
import sys, time
from companion.io.simclock import SharedSimClock
clock = SharedSimClock(sys.argv[1])
t_s, n, end = 1.0, 0, time.monotonic() + float(sys.argv[2])
while time.monotonic() < end:
    for _ in range(1000):
        t_s += 0.01
        n += 7
        clock.set_world_time_s(t_s, (n, n, n))
"""


def test_a_time_read_while_the_other_process_writes_it_is_never_half_written(tmp_path: Path) -> None:
    """The world writes its time and byte counts as fast as it can; the companion's reads never go
    back. struct.pack_into clears a slot before it writes it: 0.0 read there set the companion's
    clock back to the start for a pass, and the base statuses it read then were as old as the run
    at the next cycle ("Base link lost"); a few of a million reads did, double reads included."""
    path = tmp_path / "clock.bin"
    SharedSimClock(path, create=True).close()
    reader = SharedSimClock(path)
    writer = subprocess.Popen([sys.executable, "-c", _WRITER, str(path), "2.5"], cwd=Path(__file__).parents[1])
    try:
        deadline = time.monotonic() + 10.0
        while reader.world_time_s() == 0.0 and time.monotonic() < deadline:
            time.sleep(0.001)
        prev_s, prev_n, reads, went_back = reader.world_time_s(), 0, 0, []
        assert prev_s >= 1.0, "the writer started"
        end = time.monotonic() + 1.5
        while time.monotonic() < end and len(went_back) < 5:
            for _ in range(1000):
                t_s = reader.world_time_s()
                n = reader.written_bytes()[2]
                reads += 1
                if t_s < prev_s or n < prev_n:
                    went_back.append((prev_s, t_s, prev_n, n))
                prev_s, prev_n = t_s, n
    finally:
        writer.wait(10.0)
        reader.close()
    assert writer.returncode == 0
    assert not went_back, f"{len(went_back)} of {reads} reads went back: {went_back}"


def test_a_file_of_the_wrong_size_is_refused(tmp_path: Path) -> None:
    (tmp_path / "x.bin").write_bytes(b"\0" * 7)
    with pytest.raises(ValueError, match="not a shared simulation clock"):
        SharedSimClock(tmp_path / "x.bin")


def test_bytes_the_companion_has_not_read_hold_the_world(tmp_path: Path) -> None:
    world = SharedSimClock(tmp_path / "clock.bin", create=True)
    companion = SharedSimClock(tmp_path / "clock.bin")
    gps, base = _Counter(), _Counter()
    companion.watch_lines(gps=gps, compass=None, base=base)
    world.set_world_time_s(1.0, (500, 80, 300))  # written before the companion opened its ports: never read
    companion.set_companion_time_s(1.0)
    assert world.world_may_step(1.0), "bytes the companion can never read do not hold the world"
    # 60 bytes on the base line at 1.1 s (and compass bytes, which this companion does not read)
    for t_s, compass_bytes in ((1.1, 160), (1.1 + MAX_WORLD_LEAD_S - 0.01, 240)):
        world.set_world_time_s(t_s, (500, compass_bytes, 360))
        companion.set_companion_time_s(t_s)
        assert world.world_may_step(t_s)
    t_s = 1.1 + MAX_WORLD_LEAD_S + 0.01
    world.set_world_time_s(t_s, (500, 300, 360))
    companion.set_companion_time_s(t_s)
    assert not world.world_may_step(t_s), "a base byte written more than MAX_WORLD_LEAD_S ago is unread"
    base.bytes_in = 60
    companion.set_companion_time_s(t_s)
    assert world.world_may_step(t_s)
    world.close()
    companion.close()


def test_bytes_never_read_hold_the_world_only_for_a_while(tmp_path: Path) -> None:
    wall_s = [0.0]
    world = SharedSimClock(tmp_path / "clock.bin", create=True, wall_clock=lambda: wall_s[0])
    companion = SharedSimClock(tmp_path / "clock.bin")
    base = _Counter()
    companion.watch_lines(base=base)
    world.set_world_time_s(1.0, (0, 0, 0))
    companion.set_companion_time_s(1.0)
    assert world.world_may_step(1.0)
    world.set_world_time_s(1.01, (0, 0, 40))  # lost by the companion (its port reopened, say)
    for t_s in (1.02, 1.1, 1.2):
        world.set_world_time_s(t_s, (0, 0, 40))
        companion.set_companion_time_s(t_s)
    assert not world.world_may_step(1.25)
    wall_s[0] = LINE_STALL_S + 0.01
    assert world.world_may_step(1.25), "the world goes on and counts the bytes lost"
    assert world.lost_bytes == 40
    world.close()
    companion.close()


def test_the_world_on_ptys_waits_for_the_companion_to_read_its_base_line(tmp_path: Path) -> None:
    """The world at 20x on real ptys, a companion that keeps its time current but stops reading the
    base line: the world stops within MAX_WORLD_LEAD_S of the first base byte it has not read (with
    the time alone it ran on, seconds past statuses the companion had not seen), and goes on once
    the companion reads again."""
    sim = World(*HOME, seed=1)
    fds, transports = [], {}
    for name in ("gps", "compass", "base"):
        fd, path = make_pty()
        fds.append(fd)
        transports[name] = open_transport(f"{path}:115200", name=name)
    world_clock = SharedSimClock(tmp_path / "clock.bin", create=True)
    clock = SharedSimClock(tmp_path / "clock.bin")
    clock.watch_lines(**transports)
    stop = threading.Event()
    runner = threading.Thread(target=run_world_realtime, args=(sim, *fds, 20.0, stop),
                              kwargs={"shared_clock": world_clock}, daemon=True)

    def companion_pass(names: tuple[str, ...]) -> None:
        for name in names:
            transports[name].read()
        clock.set_companion_time_s(clock.world_time_s())
        time.sleep(0.001)

    try:
        runner.start()
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            companion_pass(("gps", "compass", "base"))
        transports["base"].read()
        last_base_read_s = clock.world_time_s()  # at or after the last read of the base line
        deadline = time.monotonic() + 0.5  # 10 s of simulated time at 20x
        while time.monotonic() < deadline:
            companion_pass(("gps", "compass"))
        held_s = clock.world_time_s()
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            companion_pass(("gps", "compass", "base"))
        resumed_s = clock.world_time_s()
    finally:
        stop.set()
        runner.join(5.0)
        for t in transports.values():
            t.close()
        for fd in fds:
            os.close(fd)
        world_clock.close()
        clock.close()
    status_period_s = 0.1  # the base's BASE_STATUS
    assert held_s - last_base_read_s <= status_period_s + MAX_WORLD_LEAD_S + 0.02, (last_base_read_s, held_s)
    assert resumed_s - held_s > 0.5, "the world goes on once the companion reads again"


@pytest.mark.sitl
def test_freezing_the_companion_or_the_world_mid_drive_trips_nothing(tmp_path: Path) -> None:
    """SIGSTOP for 1 s of wall time (5 s simulated at 5x) while driving, first the companion, then
    the world: with separate clocks either trips the base's 500 ms watchdog and the companion's
    base-link timeout; on the shared clock the go-to completes with neither."""
    state = tmp_path / "state"
    port = free_udp_port()
    with sitl_process(state, port, speedup=5.0) as sitl:
        gcs = Gcs(port)
        try:
            gcs.wait_type("HEARTBEAT", 30)
            gcs.wait_ready()
            pos = gcs.wait_type("GLOBAL_POSITION_INT", 5)
            target = LocalFrame(pos.lat / 1e7, pos.lon / 1e7).to_ll(0.0, 25.0)
            gcs.arm_when_ready()
            item = waypoint(0, *target)
            item.current = 2
            gcs.mav.send(item)
            assert gcs.wait_type("MISSION_ACK", 5).type == mavlink.MAV_MISSION_ACCEPTED
            gcs.wait_type("VFR_HUD", 20, lambda m: m.groundspeed > 0.3)
            (companion,) = processes_with("companion.cli run", str(state))
            for pid in (companion, sitl.pid):
                os.kill(pid, signal.SIGSTOP)
                time.sleep(1.0)
                os.kill(pid, signal.SIGCONT)
                gcs.recv(0.5)
            gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "go-to point" in m.text, 60, "arrival")
            end = gcs.wait_type("GLOBAL_POSITION_INT", 5)
            texts = list(gcs.texts)
        finally:
            gcs.close()
    assert not [t for t in texts if "Base link lost" in t], texts
    assert haversine_m(end.lat / 1e7, end.lon / 1e7, *target) < 1.0
