"""The ground-station-lost failsafe in real-time SITL: a pymavlink ground station that stops its heartbeats mid-mission.

``rover-companion sitl`` runs the world and the real companion as processes (tests/sitl_gcs.py); the
ground station sets FS_GCS_ENABLE and FS_ACTION by PARAM_SET, starts the preloaded mission, and then
stops sending HEARTBEAT while it goes on listening. The rover does what FS_ACTION says (RTL here), says
so by STATUSTEXT, and its HEARTBEAT shows the mode and MAV_STATE_CRITICAL. When the heartbeats come
back the failsafe clears ("Ground station link regained", MAV_STATE_ACTIVE) and the mode stays RTL, as
ArduPilot Rover does: the operator selects AUTO again to go on with the mission.
tests/test_failsafes.py has the same failsafe (HOLD, and FS_GCS_ENABLE 2) in lockstep.

The battery failsafe runs here too, on a pack the motors drain (``sitl --battery-ah``, sitl.battery):
nobody sets a voltage; the base reports what its ADC reads of the sagging pack.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mission.items import MAV_CMD_NAV_WAYPOINT, Mission, MissionItem
from companion.mission.plan_files import save_plan
from companion.nav.geo import LocalFrame
from tests.sitl_gcs import Gcs, free_udp_port, sitl_process

pytestmark = pytest.mark.sitl

HOME = (38.40645, -110.79192)  # the SITL's default home (MDRS)
FRAME = LocalFrame(*HOME)
SPEEDUP = 4.0
GCS_TIMEOUT_S = 12.0  # simulated; the test GCS says HEARTBEAT every 0.5 s wall (2 s simulated at 4x)
RTL, AUTO, HOLD = 11, 10, 4


class QuietGcs(Gcs):
    """The test ground station, whose heartbeats can be stopped (a radio out of range, a crashed GCS)."""

    silent = False

    def heartbeat(self) -> None:
        if not self.silent:
            super().heartbeat()


def _plan(path: Path) -> Path:
    items = tuple(MissionItem(seq=i, command=MAV_CMD_NAV_WAYPOINT, lat_deg=lat, lon_deg=lon)
                  for i, (lat, lon) in enumerate((FRAME.to_ll(0.0, 40.0), FRAME.to_ll(0.0, 80.0)), start=1))
    save_plan(Mission(home=MissionItem(seq=0, command=16, frame=0, lat_deg=HOME[0], lon_deg=HOME[1]), items=items,
                      cruise_speed_mps=0.75), path)
    return path


def _set_param(gcs: Gcs, name: str, value: float, param_type: int) -> None:
    gcs.mav.param_set_send(1, 1, name.encode(), value, param_type)
    gcs.wait_type("PARAM_VALUE", 5, lambda m: m.param_id == name and m.param_value == value)


def _vehicle_heartbeat(gcs: Gcs, timeout_s: float, what: str, pred=lambda m: True):  # noqa: ANN001, ANN202
    return gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and pred(m), timeout_s, what)


def test_gcs_heartbeats_stop_mid_mission_the_rover_returns_home_and_the_failsafe_clears(tmp_path: Path) -> None:
    port = free_udp_port()
    with sitl_process(tmp_path / "state", port, plan=str(_plan(tmp_path / "north.plan")), speedup=SPEEDUP):
        gcs = QuietGcs(port)
        try:
            gcs.wait_type("HEARTBEAT", 30)
            gcs.wait_ready()
            _set_param(gcs, "FS_GCS_ENABLE", 1, mavlink.MAV_PARAM_TYPE_INT8)
            _set_param(gcs, "FS_ACTION", 1, mavlink.MAV_PARAM_TYPE_INT8)  # RTL
            _set_param(gcs, "FS_GCS_TIMEOUT", GCS_TIMEOUT_S, mavlink.MAV_PARAM_TYPE_REAL32)
            gcs.arm_when_ready()
            assert gcs.set_mode(AUTO) == mavlink.MAV_RESULT_ACCEPTED
            gcs.wait_type("VFR_HUD", 30, lambda m: m.groundspeed > 0.4)  # driving north
            assert _vehicle_heartbeat(gcs, 5, "AUTO").custom_mode == AUTO

            gcs.silent = True
            silent_wall = time.monotonic()
            hb = _vehicle_heartbeat(gcs, 20, "RTL on GCS lost", lambda m: m.custom_mode == RTL)
            waited_sim_s = (time.monotonic() - silent_wall) * SPEEDUP
            assert waited_sim_s > GCS_TIMEOUT_S - 2.0, f"RTL after only {waited_sim_s:.1f} s simulated"
            assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            critical = mavlink.MAV_STATE_CRITICAL
            hb = _vehicle_heartbeat(gcs, 5, "MAV_STATE_CRITICAL", lambda m: m.system_status == critical)
            assert hb.custom_mode == RTL
            gcs.wait(lambda m: "Ground station lost: returning home" in gcs.texts, 5, "the failsafe's STATUSTEXT")

            gcs.silent = False
            gcs.wait(lambda m: "Ground station link regained" in gcs.texts, 10, "the failsafe cleared")
            hb = _vehicle_heartbeat(gcs, 5, "MAV_STATE_ACTIVE", lambda m: m.system_status == mavlink.MAV_STATE_ACTIVE)
            assert hb.custom_mode in (RTL, HOLD), "as ArduPilot: the mode the failsafe chose stays"
            assert gcs.set_mode(AUTO) == mavlink.MAV_RESULT_ACCEPTED  # the operator resumes the mission
            _vehicle_heartbeat(gcs, 5, "AUTO again", lambda m: m.custom_mode == AUTO)
        finally:
            gcs.close()


def test_a_pack_drained_by_the_motors_holds_the_rover_on_battery_low(tmp_path: Path) -> None:
    port = free_udp_port()
    with sitl_process(tmp_path / "state", port, plan=str(_plan(tmp_path / "north.plan")), speedup=SPEEDUP,
                      extra=["--battery-ah", "0.15"]):
        gcs = Gcs(port)
        try:
            gcs.wait_type("HEARTBEAT", 30)
            gcs.wait_ready()
            full = gcs.wait_type("SYS_STATUS", 5)
            battery_bit = mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
            assert full.voltage_battery > 12000 and full.onboard_control_sensors_health & battery_bit
            _set_param(gcs, "BATT_LOW_VOLT", 10.5, mavlink.MAV_PARAM_TYPE_REAL32)
            _set_param(gcs, "BATT_FS_LOW_ACT", 2, mavlink.MAV_PARAM_TYPE_INT8)  # HOLD
            gcs.arm_when_ready()
            assert gcs.set_mode(AUTO) == mavlink.MAV_RESULT_ACCEPTED
            gcs.wait_type("VFR_HUD", 30, lambda m: m.groundspeed > 0.4)
            # The pack drains in simulated time; on a loaded machine the SITL falls behind its speed-up,
            # so the wall-clock waits for what the drain brings are generous (they end when it comes).
            low = gcs.wait_type("SYS_STATUS", 90, lambda m: m.voltage_battery < 10500)
            assert not low.onboard_control_sensors_health & battery_bit
            hb = _vehicle_heartbeat(gcs, 45, "HOLD on battery low", lambda m: m.custom_mode == HOLD)
            assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            _vehicle_heartbeat(gcs, 5, "MAV_STATE_CRITICAL", lambda m: m.system_status == mavlink.MAV_STATE_CRITICAL)
            gcs.wait(lambda m: any(t.startswith("Battery low (") and t.endswith(": holding") for t in gcs.texts), 5,
                     "the failsafe's STATUSTEXT")
            gcs.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_EXTENDED_STATUS, 2, 1)
            status = gcs.wait_type("BATTERY_STATUS", 5)
            assert status.charge_state == mavlink.MAV_BATTERY_CHARGE_STATE_LOW
            gcs.wait_type("VFR_HUD", 10, lambda m: m.groundspeed < 0.05)
        finally:
            gcs.close()
