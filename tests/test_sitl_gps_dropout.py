"""A mission survives GPS dropouts end to end: ``rover-companion sitl`` (the simulated world and the real
companion as processes, 5x) with the receiver losing its fix for 8 s every 30 s of simulated time
(``--gps-dropout``), driven by a pymavlink ground station as QGroundControl drives ArduPilot."""

from __future__ import annotations

from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mission.items import MAV_CMD_NAV_WAYPOINT, Mission, MissionItem
from companion.mission.plan_files import save_plan
from companion.nav.geo import LocalFrame
from tests.sitl_gcs import Gcs, free_udp_port, sitl_process

HOME = (38.40645, -110.79192)
FRAME = LocalFrame(*HOME)
OFFSETS = [(0.0, 25.0), (20.0, 40.0), (20.0, 60.0)]  # 77 m at 0.75 m/s: about 100 s of driving
DROPOUTS = [f"{start}:{start + 8}" for start in range(30, 600, 30)]  # wherever the mission starts, it meets some


def write_plan(path: Path) -> Path:
    items = tuple(MissionItem(seq=i, command=MAV_CMD_NAV_WAYPOINT, lat_deg=lat, lon_deg=lon)
                  for i, (lat, lon) in enumerate((FRAME.to_ll(e, n) for e, n in OFFSETS), start=1))
    save_plan(Mission(home=MissionItem(seq=0, command=16, frame=0, lat_deg=HOME[0], lon_deg=HOME[1]), items=items,
                      cruise_speed_mps=0.75), path)
    return path


@pytest.mark.sitl
def test_a_mission_rides_through_gps_dropouts_to_the_last_waypoint(tmp_path: Path) -> None:
    port = free_udp_port()
    extra = [arg for d in DROPOUTS for arg in ("--gps-dropout", d)]
    with sitl_process(tmp_path / "state", port, plan=str(write_plan(tmp_path / "m.plan")), extra=extra):
        gcs = Gcs(port)
        try:
            gcs.wait_type("HEARTBEAT", 30)
            gcs.wait_ready()
            assert gcs.set_mode(15) == 0
            gcs.arm_when_ready()
            assert gcs.command(mavlink.MAV_CMD_MISSION_START, 0, 0) == 0
            gcs.wait_type("HEARTBEAT", 5, lambda m: m.custom_mode == 10)
            seen = {"reached": [], "no_fix_in_auto": 0, "gps_unhealthy_in_auto": 0, "modes": []}
            auto = [True]

            def done(msg) -> bool:
                kind = msg.get_type()
                if kind == "MISSION_ITEM_REACHED":
                    seen["reached"].append(msg.seq)
                elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                    auto[0] = msg.custom_mode == 10
                    if not seen["modes"] or seen["modes"][-1] != msg.custom_mode:
                        seen["modes"].append(msg.custom_mode)
                elif kind == "GPS_RAW_INT" and auto[0] and msg.fix_type < mavlink.GPS_FIX_TYPE_2D_FIX:
                    seen["no_fix_in_auto"] += 1
                elif kind == "SYS_STATUS" and auto[0] and not (
                        msg.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_SENSOR_GPS):
                    seen["gps_unhealthy_in_auto"] += 1
                return kind == "STATUSTEXT" and msg.text.startswith("Mission complete")

            gcs.wait(done, 120, "the mission to complete through the dropouts")
        finally:
            gcs.close()
    assert seen["reached"] == [1, 2, 3]
    assert seen["modes"] == [10]  # AUTO all along until the mission completed: no GPS hold
    assert seen["no_fix_in_auto"] > 0 and seen["gps_unhealthy_in_auto"] > 0  # it met a dropout while driving
    assert "GPS lost: driving on estimate up to 12 s" in gcs.texts
    assert any(t.startswith("GPS regained after ") for t in gcs.texts)
    assert not any(t.startswith("GPS lost") and t.endswith("holding") for t in gcs.texts)
