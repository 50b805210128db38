"""RTL drives to the nearest of home and the uploaded rally points (ArduPilot Rover's rule)."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.nav.geo import LocalFrame, haversine_m
from tests.sitl_gcs import Gcs, free_udp_port, sitl_process, waypoint


@pytest.mark.sitl
def test_rtl_goes_to_a_rally_point_nearer_than_home(tmp_path) -> None:
    port = free_udp_port()
    with sitl_process(tmp_path / "state", port, speedup=5.0):
        gcs = Gcs(port)
        try:
            gcs.wait_type("HEARTBEAT", 30)
            gcs.wait_ready()
            pos = gcs.wait_type("GLOBAL_POSITION_INT", 5)
            here = LocalFrame(pos.lat / 1e7, pos.lon / 1e7)
            far_rally = here.to_ll(-40.0, 0.0)  # farther than home from where RTL starts
            near_rally = here.to_ll(6.0, 24.0)
            rally = [mavlink.MAVLink_mission_item_int_message(
                1, 1, seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_CMD_NAV_RALLY_POINT, 0, 1, 0, 0, 0, 0,
                int(round(lat * 1e7)), int(round(lon * 1e7)), 0, mavlink.MAV_MISSION_TYPE_RALLY)
                for seq, (lat, lon) in enumerate((far_rally, near_rally))]
            assert gcs.upload(rally, mission_type=mavlink.MAV_MISSION_TYPE_RALLY) == mavlink.MAV_MISSION_ACCEPTED
            gcs.arm_when_ready()
            item = waypoint(0, *here.to_ll(0.0, 20.0))
            item.current = 2
            gcs.mav.send(item)
            assert gcs.wait_type("MISSION_ACK", 5).type == mavlink.MAV_MISSION_ACCEPTED
            gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "go-to point" in m.text, 60, "the go-to point")
            assert gcs.set_mode(11) == 0  # RTL
            gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "Reached rally point 2" in m.text, 60,
                     "arrival at rally point 2")
            gcs.wait_type("HEARTBEAT", 5, lambda m: m.custom_mode == 4)  # then HOLD
            end = gcs.wait_type("GLOBAL_POSITION_INT", 5)
        finally:
            gcs.close()
    assert any("RTL to rally point 2, nearer than home" in t for t in gcs.texts)
    assert haversine_m(end.lat / 1e7, end.lon / 1e7, *near_rally) < 1.0
