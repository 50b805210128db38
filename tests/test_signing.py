"""MAVLink 2 signing on ground-station links, with pymavlink's signing as the ground station.

The policy (companion.mavlink.signing) alone: key files, timestamps that never go back across a
restart, a forged far-future timestamp that must not lock the owner out. Then the real Runtime
in-process (its own loop in a thread, ptys for the base and GPS, UDP to pymavlink ground stations):
unsigned or wrongly signed arm, mode change, mission upload, parameter set and mission clear change
nothing; the same signed packets work; a recorded signed packet sent again later is refused; telemetry
is signed and verifies with the key; RADIO_STATUS and the kill pass unsigned; SETUP_SIGNING is taken
only on the secure link; the refusals are counted and said by STATUSTEXT.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import select
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.cli import main
from companion.io.storage import StateDir
from companion.mavlink.signing import (
    NEW_STREAM_WINDOW,
    STATE_FILE,
    Admission,
    Signing,
    SigningKeyError,
    kill_request_of,
    load_key_file,
    timestamp_of,
)
from companion.runtime import Runtime, RuntimeConfig
from sitl.fuzz import FrameFuzzer
from sitl.fuzz_run import fuzz_gcs_settings
from tests.sitl_gcs import free_udp_port

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))
NEW_KEY = hashlib.sha256(b"new key").digest()
EMERGENCY_STOP = 21196
WALL_S = 1_797_000_000.0  # 2026-12


# ----- the policy alone ---------------------------------------------------------------------------
def _encoder(key: bytes | None, timestamp: int, sysid: int = 255, compid: int = 190, link_id: int = 0) -> Any:
    """A pymavlink MAVLink object that signs what it packs (key None: unsigned)."""
    enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        enc.signing.secret_key = key
        enc.signing.sign_outgoing = True
        enc.signing.link_id = link_id
        enc.signing.timestamp = timestamp
    return enc


def _arm(enc: Any, sysid: int = 1) -> bytes:
    msg = mavlink.MAVLink_command_long_message(sysid, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    return bytes(msg.pack(enc))


def _signing(state: Path, key: bytes | None = KEY, wall_s: float = WALL_S) -> Signing:
    return Signing(key, state / "signing.key", StateDir(state), wall_s)


def test_key_file_is_64_hex_characters_and_nothing_else(tmp_path: Path) -> None:
    good = tmp_path / "good.key"
    good.write_text(KEY.hex().upper() + "\n", encoding="ascii")
    assert load_key_file(good) == KEY
    for name, content in (("short", KEY.hex()[:-1]), ("long", KEY.hex() + "0"), ("nothex", "g" + KEY.hex()[1:]),
                          ("empty", ""), ("spaced", KEY.hex()[:32] + " " + KEY.hex()[32:])):
        path = tmp_path / f"{name}.key"
        path.write_text(content, encoding="ascii")
        with pytest.raises(SigningKeyError, match=f"{name}.key: expected 64 hex characters"):
            load_key_file(path)
    binary = tmp_path / "binary.key"
    binary.write_bytes(bytes(range(200, 232)))
    with pytest.raises(SigningKeyError, match="binary.key"):
        load_key_file(binary)
    with pytest.raises(SigningKeyError, match="missing.key: cannot be read"):
        load_key_file(tmp_path / "missing.key")


def test_signing_timestamp_never_goes_back_across_a_restart(tmp_path: Path) -> None:
    """kill -9 at any moment: the next run's first timestamp is above every one sent before, even
    when a ground station's newer timestamp moved ours on, and even with a wall clock that is behind
    (a Pi without a real-time clock)."""
    signing = _signing(tmp_path)
    assert signing.timestamp >= timestamp_of(WALL_S)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.signing = signing.outgoing
    heartbeat = mavlink.MAVLink_heartbeat_message(10, 3, 0, 0, 0, 3)
    sent = []
    for i in range(5):
        signing.before_send(WALL_S + i)
        sent.append(signing.timestamp)
        heartbeat.pack(mav)
    ahead = timestamp_of(WALL_S) + 3600 * 100_000  # a ground station whose clock is an hour ahead
    assert signing.admit(_arm(_encoder(KEY, ahead)), mavlink.MAVLINK_MSG_ID_COMMAND_LONG, secure=False) \
        is Admission.SIGNED
    assert signing.timestamp >= ahead  # ours follows (the C library's rule)
    sent.append(signing.timestamp)
    heartbeat.pack(mav)
    promised = json.loads((tmp_path / STATE_FILE).read_text())["timestamp"]
    assert promised > max(sent)  # written before that timestamp was used

    for wall_s in (WALL_S, 0.0):  # the same clock, and one stuck in 1970
        restarted = _signing(tmp_path, wall_s=wall_s)
        assert restarted.timestamp > max(sent)


def test_a_full_disk_is_said_once_and_retried_every_10_s(tmp_path: Path) -> None:
    attempts = []

    def full(path: Path, text: str) -> None:
        attempts.append(path.name)
        raise OSError(errno.ENOSPC, "No space left on device")

    signing = Signing(KEY, tmp_path / "signing.key", StateDir(tmp_path, writer=full), WALL_S)
    assert attempts == [STATE_FILE] and signing.take_save_failure() is not None
    for step in range(1, 301):  # 30 s of packets at 10 Hz
        signing.before_send(WALL_S + step / 10)
    assert len(attempts) == 3  # at start, then a little after 10 and 20 s
    assert signing.take_save_failure() is None  # said once


def test_streams_survive_a_restart(tmp_path: Path) -> None:
    """A ground station's stream is kept in signing.json: after a restart its next packet is taken
    although its timestamp is minutes behind the rover's (pymavlink counts one per packet from when
    the key was set up; a new stream so far behind would be refused), and a packet recorded before
    the restart is refused."""
    signing = _signing(tmp_path)
    owner = _encoder(KEY, timestamp_of(WALL_S))
    first, second, third = (_arm(owner) for _ in range(3))
    assert signing.admit(first, mavlink.MAVLINK_MSG_ID_COMMAND_LONG, secure=False) is Admission.SIGNED
    assert signing.admit(second, mavlink.MAVLINK_MSG_ID_COMMAND_LONG, secure=False) is Admission.SIGNED
    signing.close()  # SIGTERM; a kill -9 keeps what the last save had (a new stream is saved at once)

    later = _signing(tmp_path, wall_s=WALL_S + 600)  # ten minutes on
    assert later.admit(second, mavlink.MAVLINK_MSG_ID_COMMAND_LONG, secure=False) is Admission.REPLAY
    assert later.admit(third, mavlink.MAVLINK_MSG_ID_COMMAND_LONG, secure=False) is Admission.SIGNED
    unseen = _arm(_encoder(KEY, timestamp_of(WALL_S), sysid=200))  # as old, a stream never seen
    assert later.admit(unseen, mavlink.MAVLINK_MSG_ID_COMMAND_LONG, secure=False) is Admission.REPLAY


def test_a_forged_future_timestamp_does_not_lock_the_owner_out(tmp_path: Path) -> None:
    """A frame with the owner's stream and a far-future timestamp but a wrong signature is refused
    and leaves no trace; pymavlink's own check records the timestamp first and would then refuse
    the owner's next packet (why the runtime checks incoming signatures itself)."""
    signing = _signing(tmp_path)
    now = timestamp_of(WALL_S)
    forged = _arm(_encoder(OTHER_KEY, now + 10**10))
    owner = _arm(_encoder(KEY, now + 5))
    assert signing.admit(forged, mavlink.MAVLINK_MSG_ID_COMMAND_LONG, secure=False) is Admission.BAD_SIGNATURE
    assert signing.admit(owner, mavlink.MAVLINK_MSG_ID_COMMAND_LONG, secure=False) is Admission.SIGNED
    assert signing.admit(owner, mavlink.MAVLINK_MSG_ID_COMMAND_LONG, secure=False) is Admission.REPLAY
    old = _arm(_encoder(KEY, signing.timestamp - NEW_STREAM_WINDOW - 1, sysid=254))  # a new stream, too old
    assert signing.admit(old, mavlink.MAVLINK_MSG_ID_COMMAND_LONG, secure=False) is Admission.REPLAY
    assert (signing.counts.bad_signature, signing.counts.replay) == (1, 2)

    naive = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    naive.signing.secret_key = KEY
    naive.signing.timestamp = now
    naive.robust_parsing = True
    got = (naive.parse_buffer(forged) or []) + (naive.parse_buffer(owner) or [])
    assert [m.get_type() for m in got] == ["BAD_DATA", "BAD_DATA"]  # pymavlink: the owner is locked out


def test_the_gcs_fuzzers_frames_through_the_signing_check_raise_nothing_and_none_passes_as_signed(
        tmp_path: Path) -> None:
    """What the runtime asks of every packet before any handler's guard (``Runtime._admitted``), for the
    ground-station fuzzer's frames with signing on: the fuzz tests run without a key, and three frames
    in these 50,000 (NaN or infinite ARM_DISARM param2) raised out of the kill check."""
    signing = _signing(tmp_path / "state")
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    verdicts: Counter[Admission] = Counter()
    for _, data in FrameFuzzer(**fuzz_gcs_settings(1)).frames(50_000):
        for msg in parser.parse_buffer(data) or []:
            if msg.get_type() != "BAD_DATA":
                verdicts[signing.admit(msg.get_msgbuf(), msg.get_msgId(), False,
                                       kill=kill_request_of(msg) is not None)] += 1
    assert Admission.SIGNED not in verdicts  # no mutation of a frame forges a signature
    assert verdicts[Admission.UNSIGNED] > 10_000 and verdicts[Admission.BAD_SIGNATURE] > 100
    assert verdicts[Admission.KILL] > 0 and verdicts[Admission.RADIO] > 0
    assert signing.counts.unsigned == verdicts[Admission.UNSIGNED]


# ----- the real Runtime ---------------------------------------------------------------------------
def _pty() -> tuple[int, int, str]:
    master, slave = os.openpty()
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


class Gcs:
    """One pymavlink ground station on UDP (it answers the runtime's address once it has heard it)."""

    def __init__(self, port: int, key: bytes | None) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="ardupilotmega",
                                               source_system=255, source_component=190)
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True)
        self.frames: list[bytes] = []  # raw frames of every message received
        self.texts: list[str] = []

    def recv(self, timeout_s: float) -> list[Any]:
        select.select([self.conn.port], [], [], timeout_s)
        got = []
        while (msg := self.conn.recv_match(blocking=False)) is not None:
            if msg.get_type() == "BAD_DATA":
                continue
            self.frames.append(bytes(msg.get_msgbuf()))
            if msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)
            got.append(msg)
        return got

    def wait(self, pred: Callable[[Any], bool], what: str, timeout_s: float = 3.0) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for msg in self.recv(0.05):
                if pred(msg):
                    return msg
        raise AssertionError(f"timed out waiting for {what}; texts {self.texts[-5:]}")

    def quiet(self, pred: Callable[[Any], bool], timeout_s: float = 0.5) -> None:
        """Nothing matching ``pred`` arrives within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for msg in self.recv(0.05):
                assert not pred(msg), f"unexpected {msg}"

    def write(self, frame: bytes) -> None:
        self.conn.write(frame)


class Rig:
    """A Runtime whose first ground-station link is an ordinary one (the radio) and second a secure one."""

    def __init__(self, tmp: Path, key: bytes | None = KEY) -> None:
        self.base_fd, self._base_slave, base_path = _pty()
        self.gps_fd, self._gps_slave, gps_path = _pty()
        self.key_path = tmp / "rover.key"
        if key is not None:
            self.key_path.write_text(key.hex() + "\n", encoding="ascii")
        radio_port, secure_port = free_udp_port(), free_udp_port()
        os.environ["MAVLINK20"] = "1"
        self.owner = Gcs(radio_port, key)  # the owner's ground station on the radio link, with the key
        self.secure = Gcs(secure_port, None)  # a laptop on the secure link, no key
        radio_url, secure_url = f"udpout:127.0.0.1:{radio_port}", f"udpout:127.0.0.1:{secure_port}"
        config = RuntimeConfig(gcs_urls=[radio_url, secure_url], secure_gcs=[secure_url], gps_url=f"{gps_path}:9600",
                               base_url=f"{base_path}:115200", state_dir=tmp / "state",
                               signing_key=self.key_path, param_defaults={"ARMING_CHECK": 0}, tlog=False)
        self.config = config
        self._start()
        # What a stranger's radio sends from the owner's link: raw frames, signed or not.
        self.t0 = timestamp_of(time.time())

    def _start(self) -> None:
        self.runtime = Runtime(self.config)
        self.sysid = self.runtime.system_id
        self._thread = threading.Thread(target=self.runtime.run, daemon=True)
        self._thread.start()
        for gcs in (self.owner, self.secure):
            gcs.wait(lambda m: m.get_type() == "HEARTBEAT", "the first HEARTBEAT")

    def restart(self) -> None:
        """Stop the companion (SIGTERM's way) and start it again on the same state directory."""
        self.runtime.stop()
        self._thread.join(5.0)
        self._start()

    def close(self) -> None:
        self.runtime.stop()
        self._thread.join(5.0)
        for gcs in (self.owner, self.secure):
            gcs.conn.close()
        for fd in (self.base_fd, self._base_slave, self.gps_fd, self._gps_slave):
            os.close(fd)

    @property
    def vehicle(self) -> Any:
        return self.runtime.vehicle

    def command(self, gcs: Gcs, cmd: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        gcs.conn.mav.command_long_send(self.sysid, 1, cmd, 0, *p)
        return gcs.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, f"ACK {cmd}").result


def _until(cond: Callable[[], bool], what: str, timeout_s: float = 3.0) -> None:
    """Wait until the runtime's thread has got that far (a counter moved, say)."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    r = Rig(tmp_path)
    try:
        yield r
    finally:
        r.close()


def _messages(rig: Rig) -> list[Any]:
    """Arm, MANUAL, a two-item mission upload's MISSION_COUNT, XTRK_P = 0.9, and a mission clear."""
    s = rig.sysid
    return [
        mavlink.MAVLink_command_long_message(s, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
        mavlink.MAVLink_set_mode_message(s, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0),
        mavlink.MAVLink_mission_count_message(s, 1, 2, mavlink.MAV_MISSION_TYPE_MISSION),
        mavlink.MAVLink_param_set_message(s, 1, b"XTRK_P", 0.9, mavlink.MAV_PARAM_TYPE_REAL32),
        mavlink.MAVLink_mission_clear_all_message(s, 1, mavlink.MAV_MISSION_TYPE_MISSION),
    ]


def _state(rig: Rig) -> tuple[Any, ...]:
    v = rig.vehicle
    return v.armed, v.mode, rig.runtime.store.item_count, rig.runtime.params["XTRK_P"]


def _answers(msg: Any) -> bool:
    return msg.get_type() in ("COMMAND_ACK", "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK", "PARAM_VALUE")


def test_unsigned_and_wrongly_signed_packets_change_nothing_and_are_counted(rig: Rig) -> None:
    _upload(rig, [(38.40645, -110.79192), (38.40700, -110.79192)])  # signed: something for a clear to remove
    before = _state(rig)
    assert before[2] == 1  # home (seq 0) and one waypoint
    stranger = _encoder(None, 0)
    wrong = _encoder(OTHER_KEY, rig.t0)
    for enc in (stranger, wrong):
        for msg in _messages(rig):
            rig.owner.write(bytes(msg.pack(enc)))
    counts = lambda: rig.runtime.signing.counts  # noqa: E731
    _until(lambda: (counts().unsigned, counts().bad_signature) == (5, 5), "10 packets refused")
    rig.owner.quiet(_answers)  # no ack, no mission request, no parameter: as if nothing came
    assert _state(rig) == before
    report = [t for t in rig.owner.texts if t.startswith("Signing dropped")]
    assert report and "unsigned" in report[0]  # said at once, then at most every 10 s


def test_signed_packets_work_and_a_recorded_one_sent_again_is_refused(rig: Rig) -> None:
    assert rig.command(rig.owner, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert rig.vehicle.armed
    arm_frame = _arm_frame_sent(rig)  # what an eavesdropper on the radio heard
    assert rig.command(rig.owner, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mavlink.MAV_RESULT_ACCEPTED
    assert not rig.vehicle.armed

    # The recorded arm, sent again from another UDP port (a new peer for the runtime): refused.
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as replayer:
        replayer.sendto(arm_frame, next(iter(rig.owner.conn.clients)))
        time.sleep(0.3)
    rig.owner.write(arm_frame)  # and from the owner's own address
    _until(lambda: rig.runtime.signing.counts.replay == 2, "two replays refused")
    rig.owner.quiet(lambda m: m.get_type() == "COMMAND_ACK")
    assert not rig.vehicle.armed

    # Mode, parameter, upload and clear, signed: each takes effect.
    assert rig.command(rig.owner, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0) == 0
    assert rig.vehicle.mode.name == "MANUAL"
    rig.owner.conn.mav.param_set_send(rig.sysid, 1, b"XTRK_P", 0.9, mavlink.MAV_PARAM_TYPE_REAL32)
    rig.owner.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "XTRK_P", "PARAM_VALUE")
    assert rig.runtime.params["XTRK_P"] == pytest.approx(0.9)
    _upload(rig, [(38.40645, -110.79192), (38.40700, -110.79192)])
    assert rig.runtime.store.item_count == 1  # home not counted
    rig.owner.conn.mav.mission_clear_all_send(rig.sysid, 1, mavlink.MAV_MISSION_TYPE_MISSION)
    ack = rig.owner.wait(lambda m: m.get_type() == "MISSION_ACK", "MISSION_ACK of the clear")
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED
    assert rig.runtime.store.item_count == 0


def _arm_frame_sent(rig: Rig) -> bytes:
    """Pack an arm as the owner's GCS would (signed, next timestamp) and send it: the frame a radio hears."""
    msg = mavlink.MAVLink_command_long_message(rig.sysid, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0,
                                               0, 0)
    frame = bytes(msg.pack(rig.owner.conn.mav))
    rig.owner.write(frame)
    rig.owner.wait(lambda m: m.get_type() == "COMMAND_ACK", "ACK of the recorded arm")
    return frame


def _upload(rig: Rig, points: list[tuple[float, float]]) -> None:
    mav = rig.owner.conn.mav
    mav.mission_count_send(rig.sysid, 1, len(points), mavlink.MAV_MISSION_TYPE_MISSION)
    while True:
        msg = rig.owner.wait(lambda m: m.get_type() in ("MISSION_REQUEST_INT", "MISSION_ACK"), "the upload")
        if msg.get_type() == "MISSION_ACK":
            assert msg.type == mavlink.MAV_MISSION_ACCEPTED
            return
        lat, lon = points[msg.seq]
        mav.mission_item_int_send(rig.sysid, 1, msg.seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                  mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0, int(lat * 1e7), int(lon * 1e7), 0,
                                  mavlink.MAV_MISSION_TYPE_MISSION)


def test_after_a_restart_both_sides_still_verify_and_old_packets_stay_refused(rig: Rig) -> None:
    """The owner's pymavlink keeps its stream table across the companion's restart: the companion's
    first packets after it must carry newer timestamps, or the owner would drop them; the owner's own
    stream is remembered by the companion, and the arm recorded before the restart stays refused."""
    assert rig.command(rig.owner, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mavlink.MAV_RESULT_ACCEPTED  # new stream
    arm_frame = _arm_frame_sent(rig)  # later in the stream: kept by the stop, not by the new stream's save
    assert rig.command(rig.owner, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mavlink.MAV_RESULT_ACCEPTED
    rig.owner.recv(0.2)
    before = max(int.from_bytes(f[-12:-6], "little") for f in rig.owner.frames)
    rig.restart()  # waits for the first HEARTBEAT, which the owner's pymavlink verified
    assert int.from_bytes(rig.owner.frames[-1][-12:-6], "little") > before
    rig.owner.write(arm_frame)
    _until(lambda: rig.runtime.signing.counts.replay == 1, "the recorded arm refused")
    assert not rig.vehicle.armed
    assert rig.command(rig.owner, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED


def test_telemetry_is_signed_and_verifies_with_the_key(rig: Rig) -> None:
    rig.owner.frames.clear()
    rig.owner.wait(lambda m: m.get_type() == "SYS_STATUS", "SYS_STATUS")
    assert rig.owner.frames
    for frame in rig.owner.frames:
        assert frame[2] & mavlink.MAVLINK_IFLAG_SIGNED
        assert hashlib.sha256(KEY + frame[:-6]).digest()[:6] == frame[-6:]  # checked here, not by the runtime's code
    stamps = [int.from_bytes(f[-12:-6], "little") for f in rig.owner.frames]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    assert abs(stamps[0] - timestamp_of(time.time())) < 60 * 100_000  # the wall clock, in 10 us units since 2015


def test_the_kill_and_radio_status_pass_unsigned_a_plain_disarm_does_not(rig: Rig) -> None:
    assert rig.command(rig.owner, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    stranger = _encoder(None, 0)
    disarm = mavlink.MAVLink_command_long_message(rig.sysid, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0,
                                                  0, 0, 0)
    rig.owner.write(bytes(disarm.pack(stranger)))
    _until(lambda: rig.runtime.signing.counts.unsigned == 1, "the unsigned disarm refused")
    rig.owner.quiet(lambda m: m.get_type() == "COMMAND_ACK")
    assert rig.vehicle.armed  # a stranger cannot disarm (nor do anything else but stop it, below)

    radio = mavlink.MAVLink(None, srcSystem=51, srcComponent=68)  # a SiK radio's own report
    rig.owner.write(bytes(mavlink.MAVLink_radio_status_message(200, 190, 100, 40, 30, 0, 0).pack(radio)))
    estop = mavlink.MAVLink_command_long_message(rig.sysid, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0,
                                                 EMERGENCY_STOP, 0, 0, 0, 0, 0)
    rig.owner.write(bytes(estop.pack(stranger)))
    ack = rig.owner.wait(lambda m: m.get_type() == "COMMAND_ACK", "ACK of the unsigned emergency stop")
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert not rig.vehicle.armed
    assert rig.runtime.gcs.mission.radio_link  # RADIO_STATUS reached the endpoint
    counts = rig.runtime.signing.counts
    assert (counts.unsigned, counts.unsigned_kills) == (1, 1)


def test_unsigned_commands_with_nan_or_infinite_arguments_are_refused_and_the_loop_goes_on(rig: Rig) -> None:
    """Signing asks whether an unsigned command is a kill before it drops it: NaN or inf in ARM_DISARM's
    param2 made that question raise out of the loop (a stranger's radio stopped the program)."""
    assert rig.command(rig.owner, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    stranger = _encoder(None, 0)
    for p1, p2 in ((0.0, float("nan")), (0.0, float("inf")), (float("nan"), float("-inf")), (1.0, EMERGENCY_STOP)):
        frame = mavlink.MAVLink_command_long_message(rig.sysid, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, p1, p2,
                                                     0, 0, 0, 0, 0)
        rig.owner.write(bytes(frame.pack(stranger)))
    _until(lambda: rig.runtime.signing.counts.unsigned == 4, "four unsigned commands refused")
    # (1, 21196) is an arm as the handler reads it, so it needs the signature like any arm.
    assert rig._thread.is_alive() and rig.vehicle.armed and rig.runtime.signing.counts.unsigned_kills == 0
    # What passes unsigned is what the handler kills for: the magic with any param1 but 1.
    estop = mavlink.MAVLink_command_long_message(rig.sysid, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0.7,
                                                 EMERGENCY_STOP, 0, 0, 0, 0, 0)
    rig.owner.write(bytes(estop.pack(stranger)))
    ack = rig.owner.wait(lambda m: m.get_type() == "COMMAND_ACK", "ACK of the unsigned emergency stop")
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and not rig.vehicle.armed
    assert rig.vehicle.kill_request is not None and rig.runtime.signing.counts.unsigned_kills == 1


def test_setup_signing_only_on_the_secure_link(rig: Rig) -> None:
    setup = mavlink.MAVLink_setup_signing_message(rig.sysid, 1, list(NEW_KEY), timestamp_of(time.time()))
    rig.owner.conn.mav.send(setup)  # signed with the right key, but on the radio link: refused
    _until(lambda: rig.runtime.signing.counts.setup_refused == 1, "SETUP_SIGNING refused")
    rig.owner.quiet(lambda m: m.get_type() == "STATUSTEXT" and m.text.startswith("Signing key"))
    assert load_key_file(rig.key_path) == KEY

    # On the secure link, unsigned commands pass, and SETUP_SIGNING sets the key, in the key file too.
    assert rig.command(rig.secure, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert rig.command(rig.secure, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mavlink.MAV_RESULT_ACCEPTED
    rig.secure.conn.mav.send(setup)
    rig.secure.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text.startswith("Signing key changed"),
                    "Signing key changed")
    assert load_key_file(rig.key_path) == NEW_KEY
    assert rig.key_path.stat().st_mode & 0o077 == 0  # the owner's only

    # The old key is now a wrong one; the new one works.
    rig.owner.conn.mav.command_long_send(rig.sysid, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    _until(lambda: rig.runtime.signing.counts.bad_signature >= 1, "the old key refused")
    rig.owner.quiet(lambda m: m.get_type() == "COMMAND_ACK")
    assert not rig.vehicle.armed
    rig.owner.conn.setup_signing(NEW_KEY, sign_outgoing=True)
    assert rig.command(rig.owner, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED


def test_config_entries_and_a_bad_key_file_stop_run_with_a_clear_error(tmp_path: Path,
                                                                         capsys: pytest.CaptureFixture[str]) -> None:
    key = tmp_path / "rover.key"
    key.write_text("not a key\n", encoding="ascii")
    config = tmp_path / "rover.toml"
    config.write_text(f'gcs = ["udpin:127.0.0.1:{free_udp_port()}", "udpin:127.0.0.1:14999"]\n'
                      f'secure_gcs = ["udpin:127.0.0.1:14999"]\nsigning_key = "{key}"\n'
                      f'state_dir = "{tmp_path / "state"}"\n', encoding="utf-8")
    cfg = RuntimeConfig.from_toml(config)
    assert cfg.signing_key == key and cfg.secure_gcs == ["udpin:127.0.0.1:14999"]
    assert main(["run", "--config", str(config)]) == 2
    assert "rover.key: expected 64 hex characters" in capsys.readouterr().err
    stray = tmp_path / "stray.toml"
    stray.write_text('gcs = ["udpin:127.0.0.1:14998"]\nsecure_gcs = ["udpin:127.0.0.1:14999"]\n', encoding="utf-8")
    with pytest.raises(ValueError, match="not in gcs"):
        RuntimeConfig.from_toml(stray)


@pytest.mark.sitl
def test_sitl_signing_key_and_secure_gcs(tmp_path: Path) -> None:
    """``rover-companion sitl --signing-key FILE --secure-gcs URL``: the companion process signs its
    telemetry, refuses a stranger's arm, takes the owner's, and a laptop on the secure link changes the key."""
    from tests.sitl_gcs import Gcs as SitlGcs
    from tests.sitl_gcs import free_udp_port, sitl_process

    key_path = tmp_path / "rover.key"
    key_path.write_text(KEY.hex() + "\n", encoding="ascii")
    port, secure_port = free_udp_port(), free_udp_port()
    owner, laptop = SitlGcs(port), SitlGcs(secure_port)
    owner.conn.setup_signing(KEY, sign_outgoing=True)
    extra = ["--signing-key", str(key_path), "--secure-gcs", f"udpout:127.0.0.1:{secure_port}"]
    try:
        with sitl_process(tmp_path / "state", port, extra=extra):
            beat = owner.wait_type("HEARTBEAT", 60.0)
            frame = bytes(beat.get_msgbuf())
            assert frame[2] & mavlink.MAVLINK_IFLAG_SIGNED
            assert hashlib.sha256(KEY + frame[:-6]).digest()[:6] == frame[-6:]
            owner.wait_ready()
            stranger = _encoder(None, 0)
            arm = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0,
                                                       0, 0)
            owner.conn.write(bytes(arm.pack(stranger)))
            with pytest.raises(AssertionError, match="timed out"):
                owner.wait_type("COMMAND_ACK", 2.0)
            owner.arm_when_ready()
            assert owner.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mavlink.MAV_RESULT_ACCEPTED

            laptop.wait_type("HEARTBEAT", 10.0)
            laptop.mav.setup_signing_send(1, 1, list(NEW_KEY), timestamp_of(time.time()))
            laptop.wait_type("STATUSTEXT", 10.0, lambda m: m.text.startswith("Signing key changed"))
            assert load_key_file(key_path) == NEW_KEY
    finally:
        owner.close()
        laptop.close()


@pytest.mark.sitl
def test_mavproxy_signing_key_from_a_passphrase(tmp_path: Path) -> None:
    """MAVProxy, the real program, on a signing rover: its commands are dropped until ``signing key
    PASSPHRASE`` (its key is the SHA-256 of the passphrase, docs/ground-stations.md), then it arms."""
    pytest.importorskip("MAVProxy")
    from tests.sitl_gcs import Gcs as SitlGcs
    from tests.sitl_gcs import free_udp_port, sitl_process
    from tests.test_sitl_mavproxy import MavProxy

    passphrase = "rover-passphrase"
    key = hashlib.sha256(passphrase.encode()).digest()
    key_path = tmp_path / "rover.key"
    key_path.write_text(key.hex() + "\n", encoding="ascii")
    port, mavproxy_port = free_udp_port(), free_udp_port()
    observer = SitlGcs(port)
    observer.conn.setup_signing(key, sign_outgoing=True)
    extra = ["--signing-key", str(key_path), "--gcs", f"udpout:127.0.0.1:{mavproxy_port}"]
    try:
        with sitl_process(tmp_path / "state", port, extra=extra):
            observer.wait_ready()
            mavproxy = MavProxy(mavproxy_port, tmp_path / "mavproxy", observer)
            try:
                mavproxy.expect(r"online system 1", 30.0)
                mavproxy.send("module load signing")
                mavproxy.expect(r"Loaded module signing")
                mavproxy.send("arm throttle")
                mavproxy.idle(2.0)
                assert not observer.wait_type("HEARTBEAT", 5.0).base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
                mavproxy.send(f"signing key {passphrase}")
                mavproxy.expect(r"Setup signing key")
                mavproxy.send("arm throttle")
                observer.wait_type("HEARTBEAT", 10.0, lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            finally:
                mavproxy.close()
    finally:
        observer.close()
