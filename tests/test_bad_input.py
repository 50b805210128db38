"""Bad input at the ground-station port, answered as MAVLink says: the precise result code, a
sentence a person understands, and nothing changed.

The vehicle is the rover's own program (a ``companion.runtime.Runtime`` on in-memory lines and a
``ManualClock``, ``sitl.fuzz_run.MemoryRig``) with a mission, fence and rally point uploaded
through its port; the ground station is a pymavlink codec writing into that port. Also here: the
reproduction of the crash that started this (random bytes at the port, the .tlog writer's
ValueError ended the program), kept as a test.
"""

from __future__ import annotations

import contextlib
import math
import random
import socket
from collections.abc import Iterator
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.clock import ManualClock
from companion.io.tlog import iter_records
from companion.io.transports import open_transport
from companion.mission.items import MissionItem
from companion.mission.protocol import Peer, item_to_message
from companion.runtime import GCS_PARSERS_PER_LINK, GREETED_PEERS_PER_LINK, Runtime, RuntimeConfig, RuntimeLinks
from sitl.fuzz_run import MemoryRig, VehicleState
from sitl.memline import MemoryLine

VEHICLE = Peer(1, 1)
NAN = math.nan
INF = math.inf


class Client:
    """A pymavlink ground station (system 255) on the rig's ground-station line."""

    def __init__(self, rig: MemoryRig) -> None:
        self.rig = rig
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)

    def exchange(self, *msgs: Any, until: str | None = None, steps: int = 25) -> list[Any]:
        """Send ``msgs`` at once; return what the vehicle sent during ``steps`` passes (20 ms
        each), or up to the first message of type ``until``."""
        self.rig.received.clear()
        data = b"".join(m.pack(self.mav) for m in msgs)
        for _ in range(steps):
            self.rig.step(gcs_in=data)
            data = b""
            if until is not None and any(m.get_type() == until for m in self.rig.received):
                for _ in range(2):  # the STATUSTEXT chunks sent with it
                    self.rig.step()
                break
        return list(self.rig.received)

    def command(self, command: int, *params: float) -> tuple[int, list[str]]:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        got = self.exchange(mavlink.MAVLink_command_long_message(1, 1, command, 0, *p), until="COMMAND_ACK")
        return _ack(got, command), texts(got)


def texts(msgs: list[Any]) -> list[str]:
    """The STATUSTEXTs, with their chunks joined."""
    out: list[str] = []
    for m in msgs:
        if m.get_type() != "STATUSTEXT":
            continue
        if m.chunk_seq > 0 and out:
            out[-1] += m.text
        else:
            out.append(m.text)
    return out


def _ack(msgs: list[Any], command: int) -> int:
    acks = [m.result for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == command]
    assert len(acks) == 1, f"expected one COMMAND_ACK for {command}, got {acks}"
    return acks[0]


def _mission_ack(msgs: list[Any]) -> int:
    acks = [m.type for m in msgs if m.get_type() == "MISSION_ACK"]
    assert acks, "no MISSION_ACK"
    return acks[0]


@pytest.fixture
def rig() -> Iterator[MemoryRig]:
    r = MemoryRig(keep_messages=True)
    r.upload()
    yield r
    r.close()


@pytest.fixture
def gcs(rig: MemoryRig) -> Client:
    return Client(rig)


# ----- the reproduction -----------------------------------------------------------------------

def test_random_and_mutated_frames_do_not_stop_the_companion_and_the_tlog_stays_readable() -> None:
    """The issue's crash: a few thousand random and mutated frames at the ground-station port
    ended the companion ("not a MAVLink packet (first byte 0xdd)"): pymavlink's robust parser hands
    back BAD_DATA, and the runtime wrote each to the .tlog, whose writer raised. Now the loop goes
    on, HEARTBEAT keeps coming, and the log holds only whole packets that pymavlink reads back."""
    rng = random.Random(8)
    rig = MemoryRig(keep_messages=True)
    try:
        good = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mavlink.MAVLink(None, 255, 190))
        for _ in range(3000):
            frame = bytearray(good)
            frame[rng.randrange(len(frame))] ^= 1 << rng.randrange(8)
            rig.step(gcs_in=rng.randbytes(rng.randint(1, 120)) + bytes(frame) + b"\xdd" * rng.randint(0, 3))
        heartbeats = [m for m in rig.received if m.get_type() == "HEARTBEAT"]
        assert len(heartbeats) >= int(rig.t) - 1
        tlog = rig.runtime.tlog
        assert tlog is not None and tlog.failure is None
        tlog.flush()
        records = list(iter_records(tlog.path))
        assert len(records) == tlog.records > len(heartbeats)
        log = mavutil.mavlink_connection(str(tlog.path))
        read = 0
        while log.recv_match() is not None:
            read += 1
        assert read == len(records)
    finally:
        rig.close()


# ----- mission uploads --------------------------------------------------------------------------

def _waypoint(seq: int, **fields: Any) -> MissionItem:
    values = {"command": 16, "frame": 3, "lat_deg": 38.4065, "lon_deg": -110.7915, "alt_m": 0.0, **fields}
    return MissionItem(seq=seq, **values)


def _item_msg(item: MissionItem, legacy: bool = False) -> Any:
    return item_to_message(item, peer=VEHICLE, mission_type=0, legacy=legacy)


BAD_ITEMS = [
    pytest.param(_waypoint(1, lat_deg=91.0), False, mavlink.MAV_MISSION_INVALID_PARAM5_X,
                 "latitude 91.0 is outside -90..90", id="latitude-out-of-range"),
    pytest.param(_waypoint(1, lon_deg=-181.0), False, mavlink.MAV_MISSION_INVALID_PARAM6_Y,
                 "longitude -181.0 is outside -180..180", id="longitude-out-of-range"),
    pytest.param(_waypoint(1, lat_deg=NAN), True, mavlink.MAV_MISSION_INVALID_PARAM5_X,
                 "latitude nan is not a finite number", id="latitude-nan"),
    pytest.param(_waypoint(1, param1=NAN), False, mavlink.MAV_MISSION_INVALID_PARAM1,
                 "hold time (param1) nan is not a finite number", id="hold-nan"),
    pytest.param(_waypoint(1, alt_m=INF), False, mavlink.MAV_MISSION_INVALID_PARAM7,
                 "altitude inf is not a finite number", id="altitude-inf"),
    pytest.param(_waypoint(1, param1=3.4e38), False, mavlink.MAV_MISSION_INVALID_PARAM1,
                 "hold time (param1) 3.4e+38 s is above 65535 s", id="hold-huge"),
    pytest.param(_waypoint(1, param2=1e6), False, mavlink.MAV_MISSION_INVALID_PARAM2,
                 "acceptance radius (param2) 1e+06 m is above 255 m", id="radius-huge"),
    pytest.param(_waypoint(1, alt_m=-3.4e38), True, mavlink.MAV_MISSION_INVALID_PARAM7,
                 "altitude -3.4e+38 m is outside", id="altitude-huge"),
    pytest.param(_waypoint(1, frame=mavlink.MAV_FRAME_LOCAL_NED), False, mavlink.MAV_MISSION_UNSUPPORTED_FRAME,
                 "frame 1 is not supported for a waypoint", id="local-frame"),
    pytest.param(_waypoint(1, command=mavlink.MAV_CMD_NAV_TAKEOFF), False, mavlink.MAV_MISSION_UNSUPPORTED,
                 "command 22 is not supported", id="takeoff"),
    pytest.param(_waypoint(1, command=178, frame=2, param1=0, param2=INF), False, mavlink.MAV_MISSION_INVALID_PARAM2,
                 "speed (param2) inf is not a finite number", id="speed-inf"),
]


@pytest.mark.parametrize(("item", "legacy", "result", "words"), BAD_ITEMS)
def test_a_bad_item_fails_the_upload_with_its_result_and_keeps_the_mission(
        rig: MemoryRig, gcs: Client, item: MissionItem, legacy: bool, result: int, words: str) -> None:
    before = VehicleState.of(rig.runtime)
    got = gcs.exchange(mavlink.MAVLink_mission_count_message(1, 1, 3, 0), until="MISSION_REQUEST_INT")
    assert [m.seq for m in got if m.get_type() == "MISSION_REQUEST_INT"] == [0]
    got = gcs.exchange(_item_msg(_waypoint(0)), until="MISSION_REQUEST_INT")
    assert [m.seq for m in got if m.get_type() == "MISSION_REQUEST_INT"] == [1]
    got = gcs.exchange(_item_msg(item, legacy), until="MISSION_ACK")
    assert _mission_ack(got) == result
    assert any(t.startswith("Mission upload failed: item 1: ") and words in t for t in texts(got)), texts(got)
    assert VehicleState.of(rig.runtime) == before
    assert rig.runtime.vehicle.mission == rig.runtime.store.mission()


def test_a_count_over_the_capacity_is_no_space(rig: MemoryRig, gcs: Client) -> None:
    before = VehicleState.of(rig.runtime)
    limit = rig.runtime.store.max_items(0)
    got = gcs.exchange(mavlink.MAVLink_mission_count_message(1, 1, limit + 1, 0), until="MISSION_ACK")
    assert _mission_ack(got) == mavlink.MAV_MISSION_NO_SPACE
    assert any(f"{limit + 1} items do not fit (at most {limit})" in t for t in texts(got)), texts(got)
    assert not any(m.get_type() == "MISSION_REQUEST_INT" for m in got)
    assert VehicleState.of(rig.runtime) == before


@pytest.mark.parametrize("mission_type", [3, 7, 254])
def test_an_unknown_mission_type_is_unsupported(rig: MemoryRig, gcs: Client, mission_type: int) -> None:
    before = VehicleState.of(rig.runtime)
    for msg in (mavlink.MAVLink_mission_count_message(1, 1, 2, mission_type),
                mavlink.MAVLink_mission_request_list_message(1, 1, mission_type),
                mavlink.MAVLink_mission_clear_all_message(1, 1, mission_type)):
        got = gcs.exchange(msg, until="MISSION_ACK")
        assert _mission_ack(got) == mavlink.MAV_MISSION_UNSUPPORTED
        assert f"Mission type {mission_type}: not supported (0 mission, 1 fence, 2 rally)" in texts(got)
    assert VehicleState.of(rig.runtime) == before


def test_a_request_beyond_the_list_is_an_invalid_sequence(rig: MemoryRig, gcs: Client) -> None:
    got = gcs.exchange(mavlink.MAVLink_mission_request_int_message(1, 1, 99, 0), until="MISSION_ACK")
    assert _mission_ack(got) == mavlink.MAV_MISSION_INVALID_SEQUENCE
    assert any("item 99 requested by 255/190 does not exist (count 6)" in t for t in texts(got)), texts(got)


def test_items_out_of_sequence_are_asked_for_again_then_the_upload_is_cancelled(rig: MemoryRig,
                                                                                  gcs: Client) -> None:
    """An item ahead of the one asked for is not stored: the wanted one is asked for again at once
    (ArduPilot answers MISSION_ACK INVALID_SEQUENCE instead and keeps waiting; an error ACK makes
    QGroundControl abandon the upload, so this vehicle asks again, as it does on a lossy radio). A
    ground station that never sends it gets MAV_MISSION_OPERATION_CANCELLED, and the old mission
    stays."""
    before = VehicleState.of(rig.runtime)
    gcs.exchange(mavlink.MAVLink_mission_count_message(1, 1, 3, 0), until="MISSION_REQUEST_INT")
    gcs.exchange(_item_msg(_waypoint(0)), until="MISSION_REQUEST_INT")
    got = gcs.exchange(_item_msg(_waypoint(2)), until="MISSION_REQUEST_INT", steps=1)
    assert [m.seq for m in got if m.get_type() == "MISSION_REQUEST_INT"] == [1]  # at once, not after a timeout
    got = []
    for _ in range(40):
        got += gcs.exchange(_item_msg(_waypoint(2)), until="MISSION_ACK", steps=15)
        if any(m.get_type() == "MISSION_ACK" for m in got):
            break
    assert _mission_ack(got) == mavlink.MAV_MISSION_OPERATION_CANCELLED
    assert any("no item 1 from 255/190" in t and "the old one is kept" in t for t in texts(got)), texts(got)
    assert VehicleState.of(rig.runtime) == before


def test_set_current_out_of_range_keeps_the_current_item(rig: MemoryRig, gcs: Client) -> None:
    current = rig.runtime.store.current_seq
    got = gcs.exchange(mavlink.MAVLink_mission_set_current_message(1, 1, 99), until="MISSION_CURRENT")
    assert [m.seq for m in got if m.get_type() == "MISSION_CURRENT"][0] == current
    assert any("cannot set current item" in t for t in texts(got)), texts(got)
    result, words = gcs.command(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, 99)
    assert result == mavlink.MAV_RESULT_FAILED  # common.xml: FAILED when the seq is out of range
    assert any("Mission item 99 does not exist" in t for t in words), words
    assert rig.runtime.store.current_seq == current


# ----- parameters ---------------------------------------------------------------------------------

@pytest.mark.parametrize("value", [NAN, INF, -INF])
def test_a_parameter_set_to_nan_or_inf_is_refused(rig: MemoryRig, gcs: Client, value: float) -> None:
    before = VehicleState.of(rig.runtime)
    msg = mavlink.MAVLink_param_set_message(1, 1, b"CRUISE_SPEED", value, mavlink.MAV_PARAM_TYPE_REAL32)
    got = gcs.exchange(msg, until="PARAM_VALUE")
    values = [m.param_value for m in got if m.get_type() == "PARAM_VALUE"]
    assert values == [pytest.approx(before.params["CRUISE_SPEED"])]  # the value in force: the edit did not take
    errors = [m.error for m in got if m.get_type() == "PARAM_ERROR"]
    assert errors == [mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE]
    assert any("CRUISE_SPEED" in t for t in texts(got)), texts(got)
    assert VehicleState.of(rig.runtime) == before


# ----- commands -------------------------------------------------------------------------------

ARM, MODE = mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE
BAD_COMMANDS = [
    pytest.param(ARM, (NAN,), "COMPONENT_ARM_DISARM param1 nan refused: use 0 or 1", id="arm-nan"),
    pytest.param(ARM, (INF, 2989), "COMPONENT_ARM_DISARM param1 inf refused: use 0 or 1", id="arm-inf-forced"),
    pytest.param(ARM, (0.5,), "COMPONENT_ARM_DISARM param1 0.5 refused: use 0 or 1", id="arm-half"),
    pytest.param(MODE, (1, NAN), "DO_SET_MODE param2 nan refused: use a whole number", id="mode-nan"),
    pytest.param(MODE, (1, 10.5), "DO_SET_MODE param2 10.5 refused: use a whole number", id="mode-fraction"),
    pytest.param(MODE, (1, 3.4e38), "DO_SET_MODE param2 3.4e+38 refused: use a whole number", id="mode-huge"),
    pytest.param(MODE, (0, 0), "DO_SET_MODE param1 0 refused: set the custom mode flag (1)", id="mode-no-flag"),
    pytest.param(mavlink.MAV_CMD_MISSION_START, (NAN,), "MISSION_START param1 nan refused", id="start-nan"),
    pytest.param(mavlink.MAV_CMD_REQUEST_MESSAGE, (INF,), "REQUEST_MESSAGE param1 inf refused",
                 id="request-message-inf"),
    pytest.param(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (33, NAN), "SET_MESSAGE_INTERVAL param2 nan refused: "
                 "use a finite number", id="interval-nan"),
    pytest.param(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, (NAN,), "DO_SET_MISSION_CURRENT param1 nan refused",
                 id="set-current-nan"),
    pytest.param(mavlink.MAV_CMD_DO_SET_HOME, (NAN, 0, 0, 0, 38.4, -110.8, 0), "DO_SET_HOME param1 nan refused",
                 id="home-flag-nan"),
    pytest.param(mavlink.MAV_CMD_DO_SET_HOME, (0, 0, 0, 0, 38.4, -110.8, NAN), "DO_SET_HOME param7 nan refused",
                 id="home-altitude-nan"),
    pytest.param(mavlink.MAV_CMD_DO_SET_HOME, (0, 0, 0, 0, NAN, -110.8, 0), "bad position nan", id="home-nan"),
    pytest.param(mavlink.MAV_CMD_DO_CHANGE_SPEED, (1, INF), "Change speed: inf m/s is not possible", id="speed-inf"),
    pytest.param(mavlink.MAV_CMD_DO_REPOSITION, (-1, 0, 0, 0, NAN, -110.8, 0), "Go to: bad position nan",
                 id="reposition-nan"),
]


@pytest.mark.parametrize(("command", "params", "words"), BAD_COMMANDS)
def test_a_command_with_a_bad_argument_is_denied_and_changes_nothing(
        rig: MemoryRig, gcs: Client, command: int, params: tuple[float, ...], words: str) -> None:
    """MAV_RESULT_DENIED: "supported but has invalid parameters" (common.xml)."""
    before = VehicleState.of(rig.runtime)
    home = rig.runtime.vehicle.home
    result, said = gcs.command(command, *params)
    assert result == mavlink.MAV_RESULT_DENIED
    assert any(words in t for t in said), said
    assert VehicleState.of(rig.runtime) == before
    assert rig.runtime.vehicle.home == home


def test_set_mode_message_without_the_custom_mode_flag_is_denied(rig: MemoryRig, gcs: Client) -> None:
    """ArduPilot's _set_mode_common: only custom modes, flagged in base_mode."""
    got = gcs.exchange(mavlink.MAVLink_set_mode_message(1, 0, 0), until="COMMAND_ACK")  # MANUAL, no flag
    assert _ack(got, mavlink.MAVLINK_MSG_ID_SET_MODE) == mavlink.MAV_RESULT_DENIED
    assert any("SET_MODE param1 0 refused: set the custom mode flag (1)" in t for t in texts(got)), texts(got)
    assert rig.runtime.vehicle.mode.name == "HOLD"
    got = gcs.exchange(mavlink.MAVLink_set_mode_message(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0),
                       until="COMMAND_ACK")
    assert _ack(got, mavlink.MAVLINK_MSG_ID_SET_MODE) == mavlink.MAV_RESULT_ACCEPTED
    assert rig.runtime.vehicle.mode.name == "MANUAL"


def test_the_emergency_stop_magic_kills_whatever_param1_says(rig: MemoryRig, gcs: Client) -> None:
    """A kill is never refused for a bad argument: ARM_DISARM with param2 21196 kills even with
    param1 NaN (QGC sends 0); the base's latch is requested."""
    result, _ = gcs.command(ARM, NAN, 21196)
    assert result == mavlink.MAV_RESULT_ACCEPTED
    assert rig.runtime.vehicle.kill_request is not None


def test_manual_control_for_another_system_or_unused_axes_drives_nothing(rig: MemoryRig, gcs: Client) -> None:
    """MANUAL_CONTROL is addressed by ``target``; INT16_MAX marks an axis the sender does not use."""
    vehicle = rig.runtime.vehicle
    gcs.exchange(mavlink.MAVLink_manual_control_message(7, 0, 0, 900, 0, 0), steps=2)
    assert vehicle._manual == (0.0, 0.0)
    gcs.exchange(mavlink.MAVLink_manual_control_message(1, 0, 32767, 32767, 32767, 0), steps=2)
    assert vehicle._manual == (0.0, 0.0)
    gcs.exchange(mavlink.MAVLink_manual_control_message(1, 0, 200, 600, 0, 0), steps=2)
    assert vehicle._manual == (0.6, 0.2)


# ----- many peers --------------------------------------------------------------------------------

def test_a_flood_of_udp_source_addresses_keeps_memory_bounded_and_the_link_answering(tmp_path: Any) -> None:
    """One pymavlink parser is kept per UDP peer (a frame may span datagrams): 300 source ports,
    as a sender forging addresses would use, leave at most GCS_PARSERS_PER_LINK of them, the
    start-up texts go to the first GREETED_PEERS_PER_LINK only, and the port still answers the next
    ground station at once."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    clock = ManualClock()
    udp = open_transport(f"udpin:127.0.0.1:{port}", name="gcs0", clock=clock)
    runtime = Runtime(RuntimeConfig(gcs_urls=[], state_dir=tmp_path, tlog=False), clock=clock,
                      links=RuntimeLinks(gcs=[udp], gps=MemoryLine("gps"), base=MemoryLine("base")))
    senders: list[socket.socket] = []
    try:
        runtime.start()
        hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, 8, 0, 0, 4, 3).pack(
            mavlink.MAVLink(None, srcSystem=255, srcComponent=190))
        for i in range(300):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.sendto(hb, ("127.0.0.1", port))
            senders.append(s)
            if i % 20 == 19:
                clock.set(clock.now_s() + 0.02)
                runtime.service(clock.now_s())
                for old in senders[:-1]:
                    old.close()
                senders = senders[-1:]
        clock.set(clock.now_s() + 0.02)
        runtime.service(clock.now_s())
        assert len(runtime.gcs_links[0].parsers) <= GCS_PARSERS_PER_LINK
        # the start-up texts go to a peer once, and to a bounded number of peers: no flood of replies
        assert len(runtime.gcs_links[0].greeted) == GREETED_PEERS_PER_LINK
        gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        asker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        senders.append(asker)
        asker.settimeout(0.05)
        asker.sendto(mavlink.MAVLink_param_request_read_message(1, 1, b"CRUISE_SPEED", -1).pack(gcs),
                     ("127.0.0.1", port))
        reader = mavlink.MAVLink(None)
        got: list[Any] = []
        for _ in range(50):
            clock.set(clock.now_s() + 0.02)
            runtime.service(clock.now_s())
            with contextlib.suppress(TimeoutError):
                got += reader.parse_buffer(asker.recv(65536)) or []
            if any(m.get_type() == "PARAM_VALUE" for m in got):
                break
        assert [m.param_id for m in got if m.get_type() == "PARAM_VALUE"] == ["CRUISE_SPEED"]
    finally:
        for s in senders:
            s.close()
        runtime.close()
