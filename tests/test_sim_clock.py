"""The SITL's shared clock: unit behaviour, and a companion or world frozen mid-drive costs nothing."""

from __future__ import annotations

import math
import os
import signal
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.io.simclock import MAX_WORLD_LEAD_S, SharedSimClock
from companion.nav.geo import LocalFrame, haversine_m
from tests.sitl_gcs import Gcs, free_udp_port, processes_with, sitl_process, waypoint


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


def test_a_file_of_the_wrong_size_is_refused(tmp_path: Path) -> None:
    (tmp_path / "x.bin").write_bytes(b"\0" * 7)
    with pytest.raises(ValueError, match="not a shared simulation clock"):
        SharedSimClock(tmp_path / "x.bin")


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
