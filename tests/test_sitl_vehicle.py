"""The companion as a MAVLink vehicle in real-time SITL (5x), driven by a real pymavlink ground station.

The simulator and the companion run as separate processes joined by ptys (``rover-companion sitl``);
the ground station speaks to the companion over UDP exactly as QGroundControl would.
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mission.items import MAV_CMD_NAV_WAYPOINT, Mission, MissionItem
from companion.mission.plan_files import save_plan
from companion.nav.geo import LocalFrame, haversine_m
from tests.sitl_gcs import Gcs, free_udp_port, processes_with, sitl_process, waypoint

HOME = (38.40645, -110.79192)
FRAME = LocalFrame(*HOME)
OFFSETS = [(0.0, 14.0), (9.0, 24.0)]  # a short leg north, then one north-east (41 degree corner)
POINTS = [FRAME.to_ll(e, n) for e, n in OFFSETS]


def write_plan(path: Path) -> Path:
    items = tuple(MissionItem(seq=i, command=MAV_CMD_NAV_WAYPOINT, lat_deg=lat, lon_deg=lon)
                  for i, (lat, lon) in enumerate(POINTS, start=1))
    save_plan(Mission(home=MissionItem(seq=0, command=16, frame=0, lat_deg=HOME[0], lon_deg=HOME[1]), items=items,
                      cruise_speed_mps=0.75), path)
    return path


@pytest.fixture(scope="module")
def vehicle(tmp_path_factory: pytest.TempPathFactory):
    tmp = tmp_path_factory.mktemp("sitl")
    plan = write_plan(tmp / "short.plan")
    port = free_udp_port()
    with sitl_process(tmp / "state", port, plan=str(plan)) as proc:
        gcs = Gcs(port)
        try:
            gcs.wait_type("HEARTBEAT", 30)
            gcs.wait_ready()
            yield gcs, tmp / "state", proc
        finally:
            gcs.close()


def test_identity_is_an_ardupilot_rover_in_hold(vehicle) -> None:
    gcs, _, _ = vehicle
    hb = gcs.wait_type("HEARTBEAT", 5, lambda m: m.get_srcComponent() == 1)
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.type == mavlink.MAV_TYPE_GROUND_ROVER
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == 4  # HOLD
    assert hb.system_status == mavlink.MAV_STATE_STANDBY


def test_autopilot_version_has_honest_capabilities(vehicle) -> None:
    gcs, _, _ = vehicle
    assert gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    ver = gcs.wait_type("AUTOPILOT_VERSION", 5)
    for cap in ("MISSION_INT", "MISSION_FENCE", "MISSION_RALLY", "MAVLINK2", "PARAM_FLOAT", "COMMAND_INT"):
        assert ver.capabilities & getattr(mavlink, f"MAV_PROTOCOL_CAPABILITY_{cap}"), cap
    assert not ver.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET


def test_unknown_command_is_refused_at_once(vehicle) -> None:
    gcs, _, _ = vehicle
    assert gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10) == mavlink.MAV_RESULT_UNSUPPORTED
    assert gcs.set_mode(6) == mavlink.MAV_RESULT_UNSUPPORTED  # ArduRover's FOLLOW: not ours


def test_parameters_list_and_set(vehicle) -> None:
    gcs, _, _ = vehicle
    gcs.mav.param_request_read_send(1, 1, b"WP_RADIUS", -1)
    value = gcs.wait_type("PARAM_VALUE", 5, lambda m: m.param_id == "WP_RADIUS")
    assert value.param_value == pytest.approx(2.0)
    gcs.mav.param_set_send(1, 1, b"XTRK_P", 0.5, mavlink.MAV_PARAM_TYPE_REAL32)
    changed = gcs.wait_type("PARAM_VALUE", 5, lambda m: m.param_id == "XTRK_P")
    assert changed.param_value == pytest.approx(0.5)
    gcs.mav.param_set_send(1, 1, b"XTRK_P", 0.45, mavlink.MAV_PARAM_TYPE_REAL32)
    gcs.wait_type("PARAM_VALUE", 5, lambda m: m.param_id == "XTRK_P" and abs(m.param_value - 0.45) < 1e-6)


def test_qgc_connect_sequence_gets_every_parameter_then_mission_fence_rally(vehicle) -> None:
    """QGC: AUTOPILOT_VERSION, PARAM_REQUEST_LIST (it waits for all of them), streams, then downloads."""
    gcs, _, _ = vehicle
    gcs.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_ALL, 2, 1)
    gcs.mav.param_request_list_send(1, 1)
    seen: dict[int, str] = {}
    first = gcs.wait_type("PARAM_VALUE", 10)
    seen[first.param_index] = first.param_id
    total = first.param_count

    def collect(m) -> bool:
        if m.get_type() == "PARAM_VALUE":
            seen[m.param_index] = m.param_id
        return len(seen) == total

    gcs.wait(collect, 30, "every PARAM_VALUE")
    assert sorted(seen) == list(range(total)) and "SYSID_THISMAV" in seen.values() and total > 30
    for mission_type in (mavlink.MAV_MISSION_TYPE_FENCE, mavlink.MAV_MISSION_TYPE_RALLY):
        gcs.mav.mission_request_list_send(1, 1, mission_type)
        count = gcs.wait_type("MISSION_COUNT", 5, lambda m, t=mission_type: m.mission_type == t)
        assert count.count == 0
    assert gcs.command(mavlink.MAV_CMD_GET_HOME_POSITION) in (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED)


def test_preloaded_mission_downloads_with_home_at_seq_0(vehicle) -> None:
    gcs, _, _ = vehicle
    items = gcs.download()
    assert len(items) == 3
    assert items[0].x == pytest.approx(HOME[0] * 1e7, abs=2) and items[0].y == pytest.approx(HOME[1] * 1e7, abs=2)
    for item, (lat, lon) in zip(items[1:], POINTS, strict=True):
        assert item.command == MAV_CMD_NAV_WAYPOINT
        assert item.x == pytest.approx(lat * 1e7, abs=2) and item.y == pytest.approx(lon * 1e7, abs=2)


def test_bad_upload_is_refused_and_the_old_mission_stays(vehicle) -> None:
    gcs, _, _ = vehicle
    bad = [waypoint(0, *HOME), waypoint(1, 95.0, HOME[1])]
    assert gcs.upload(bad) == mavlink.MAV_MISSION_INVALID_PARAM5_X
    assert len(gcs.download()) == 3


def test_qgc_style_mission_runs_to_the_last_waypoint_and_stops(vehicle) -> None:
    """QGC for ArduPilot: GUIDED, arm, MISSION_START; the vehicle switches itself to AUTO."""
    gcs, _, _ = vehicle
    assert gcs.set_mode(15) == 0
    gcs.arm_when_ready()
    hb = gcs.wait_type("HEARTBEAT", 5, lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    assert hb.system_status == mavlink.MAV_STATE_ACTIVE  # QGC shows its emergency stop now
    assert gcs.command(mavlink.MAV_CMD_MISSION_START, 0, 0) == 0
    gcs.wait_type("HEARTBEAT", 5, lambda m: m.custom_mode == 10)
    reached = []
    xtrack = []

    def done(msg) -> bool:
        if msg.get_type() == "MISSION_ITEM_REACHED":
            reached.append(msg.seq)
        if msg.get_type() == "NAV_CONTROLLER_OUTPUT":
            xtrack.append(msg.xtrack_error)
        return msg.get_type() == "HEARTBEAT" and msg.custom_mode == 4 and 2 in reached

    gcs.wait(done, 60, "the mission to finish and the rover to hold")
    assert reached == [1, 2]
    assert xtrack and max(abs(x) for x in xtrack) < 3.0
    pos = gcs.wait_type("GLOBAL_POSITION_INT", 5)
    # Where the rover believes it stopped: on the last waypoint (its GPS may be off by metres).
    assert haversine_m(pos.lat / 1e7, pos.lon / 1e7, *POINTS[-1]) < 1.0
    cur = gcs.wait_type("MISSION_CURRENT", 5)
    assert cur.seq == 2 and cur.mission_state == mavlink.MISSION_STATE_COMPLETE
    assert any("Mission complete" in t for t in gcs.texts)


def test_go_to_location_then_return_to_launch(vehicle) -> None:
    """QGC's "go to location" (MISSION_ITEM_INT current=2) in GUIDED, then RTL back home."""
    gcs, _, _ = vehicle
    target = FRAME.to_ll(4.0, 20.0)
    item = waypoint(0, *target)
    item.current = 2
    gcs.mav.send(item)
    ack = gcs.wait_type("MISSION_ACK", 5)
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED
    gcs.wait_type("HEARTBEAT", 5, lambda m: m.custom_mode == 15)
    gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "go-to point" in m.text, 40, "arrival at the go-to point")
    pos = gcs.wait_type("GLOBAL_POSITION_INT", 5)
    assert haversine_m(pos.lat / 1e7, pos.lon / 1e7, *target) < 1.0
    assert gcs.set_mode(11) == 0  # RTL
    # "Home reached" and not just HOLD: a GPS dropout also holds the rover (the GPS-lost failsafe).
    gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "Home reached" in m.text, 60, "home reached")
    gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == 4, 10, "HOLD at home")
    home = gcs.wait_type("HOME_POSITION", 10)
    pos = gcs.wait_type("GLOBAL_POSITION_INT", 5)
    assert haversine_m(pos.lat / 1e7, pos.lon / 1e7, home.latitude / 1e7, home.longitude / 1e7) < 1.0
    assert gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == 0


def test_emergency_stop_latches_the_base_until_an_arm(vehicle) -> None:
    """QGC's Emergency Stop while driving: what the base did, as every ground station sees it.

    SERVO_OUTPUT_RAW is the companion's own command (a plain disarm zeroes it too), so this checks
    the base's side: the rover stops, the base confirms its latch (BASE_STATUS kill source, said as
    STATUSTEXT), SYS_STATUS shows the motor outputs unhealthy for as long as it holds, and only an
    arm clears it."""
    gcs, _, _ = vehicle
    motors = mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    assert gcs.set_mode(0) == 0  # MANUAL
    gcs.arm_when_ready()
    assert gcs.wait_type("SYS_STATUS", 5).onboard_control_sensors_health & motors
    deadline = time.monotonic() + 10.0
    while gcs.wait_type("VFR_HUD", 5).groundspeed < 0.3:  # driving, so the stop is the base's doing
        assert time.monotonic() < deadline, "the rover did not drive"
        gcs.mav.manual_control_send(1, 0, 0, 600, 0, 0)  # z: throttle forward
    assert gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196) == 0
    gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text == "Base kill latched: emergency stop", 3,
             "the base to confirm its kill latch")
    gcs.wait_type("VFR_HUD", 5, lambda m: m.groundspeed < 0.05)
    for _ in range(3):  # about 3 s of simulated time at 5x: the latch holds, seen by every ground station
        status = gcs.wait_type("SYS_STATUS", 5)
        assert status.onboard_control_sensors_present & motors and status.onboard_control_sensors_enabled & motors
        assert not status.onboard_control_sensors_health & motors
    assert gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0  # the arm clears it
    gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text == "Base kill cleared", 3, "the latch to clear")
    gcs.wait_type("SYS_STATUS", 5, lambda m: m.onboard_control_sensors_health & motors)
    assert gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == 0


def test_mission_and_parameters_persist_across_a_restart(vehicle, tmp_path) -> None:
    gcs, state, _ = vehicle
    gcs.mav.param_set_send(1, 1, b"WP_RADIUS", 2.5, mavlink.MAV_PARAM_TYPE_REAL32)
    gcs.wait_type("PARAM_VALUE", 5, lambda m: m.param_id == "WP_RADIUS" and abs(m.param_value - 2.5) < 1e-6)
    port = free_udp_port()
    # A second companion on the same state directory, without --plan, comes back with both.
    with sitl_process(state, port, seed=2):
        gcs2 = Gcs(port)
        try:
            gcs2.wait_type("HEARTBEAT", 30)
            items = gcs2.download()
            gcs2.mav.param_request_read_send(1, 1, b"WP_RADIUS", -1)
            radius = gcs2.wait_type("PARAM_VALUE", 5, lambda m: m.param_id == "WP_RADIUS").param_value
        finally:
            gcs2.close()
    assert len(items) == 3
    assert math.isclose(items[2].x, POINTS[1][0] * 1e7, abs_tol=2)
    assert radius == pytest.approx(2.5)


def session_log(gcs: Gcs, state: Path) -> Path:
    """The running companion's .tlog, once it holds a few seconds of traffic (it flushes each second)."""
    # The socket may hold seconds of telemetry nobody read (the test before may have run a second
    # companion): while its receive buffer is full, new datagrams are dropped, the ACK among them.
    while gcs.conn.recv_match(blocking=False) is not None:
        pass
    gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    gcs.mav.mission_request_list_send(1, 1, mavlink.MAV_MISSION_TYPE_MISSION)
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        gcs.recv(0.2)
        logs = sorted((state / "logs").glob("*.tlog"))
        if logs and logs[0].stat().st_size > 20_000:
            return logs[0]
    raise AssertionError(f"no telemetry log with traffic in {state / 'logs'}")


def test_every_message_is_in_a_tlog_that_pymavlink_reads(vehicle) -> None:
    gcs, state, _ = vehicle
    logs = [session_log(gcs, state)]
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(logs[0]), dialect="ardupilotmega")
    types = set()
    while (msg := log.recv_match()) is not None:
        types.add(msg.get_type())
    # Out (the vehicle's telemetry) and in (this test's ground station) are both there.
    assert {"HEARTBEAT", "GLOBAL_POSITION_INT", "MISSION_COUNT", "COMMAND_LONG", "MISSION_REQUEST_LIST"} <= types


def test_rover_companion_plot_draws_the_sitl_session_log(vehicle, tmp_path) -> None:
    """The real command on the real log this session wrote: a PNG and a summary with the track in it."""
    gcs, state, _ = vehicle
    log = session_log(gcs, state)
    out = tmp_path / "session.png"
    result = subprocess.run([sys.executable, "-m", "companion.cli", "plot", str(log), "-o", str(out)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "positions" in result.stdout


def test_mission_upload_over_a_lossy_915_mhz_radio(tmp_path) -> None:
    port = free_udp_port()
    with sitl_process(tmp_path / "state", port, speedup=1.0,
                      extra=["--radio", "baud=57600,latency_ms=40,loss=0.05"]):
        gcs = Gcs(port)
        try:
            gcs.wait_type("HEARTBEAT", 30)
            items = [waypoint(0, *HOME)] + [waypoint(i, *FRAME.to_ll(0.0, 5.0 * i)) for i in range(1, 16)]
            assert gcs.upload(items, timeout=60) == mavlink.MAV_MISSION_ACCEPTED
            got = gcs.download(timeout=20)
            status = gcs.wait_type("RADIO_STATUS", 10)
        finally:
            gcs.close()
    assert [g.y for g in got] == [i.y for i in items]
    assert status.get_srcSystem() == 51



def test_sigterm_while_driving_stops_everything_cleanly(tmp_path) -> None:
    """systemctl stop / Ctrl-C: exit status 0, no companion left behind, a whole telemetry log."""
    import signal

    from pymavlink import mavutil

    state = tmp_path / "sigterm-state"
    port = free_udp_port()
    with sitl_process(state, port) as proc:
        gcs = Gcs(port)
        try:
            gcs.wait_type("HEARTBEAT", 30)
            gcs.wait_ready()
            assert gcs.set_mode(0) == 0  # MANUAL
            gcs.arm_when_ready()
            for _ in range(20):
                gcs.mav.manual_control_send(1, 0, 0, 600, 0, 0)
                gcs.recv(0.05)
            gcs.wait_type("SERVO_OUTPUT_RAW", 5, lambda m: m.servo1_raw > 1700)
            assert processes_with(str(state)), "the companion child should be running"
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=15) == 0
        finally:
            gcs.close()
    assert processes_with(str(state)) == []
    log = sorted((state / "logs").glob("*.tlog"))[-1]
    reader = mavutil.mavlink_connection(str(log), dialect="ardupilotmega")
    count = 0
    while reader.recv_match() is not None:
        count += 1
    assert count > 50
