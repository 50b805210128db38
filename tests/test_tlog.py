"""Telemetry log: written by TlogWriter, read back by pymavlink's mavutil and by the mavlogdump.py
script pymavlink installs (run as a subprocess, as a user would)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.io.storage import WriteFailed, WriteFailure
from companion.io.tlog import TLOG_SUBDIR, TlogWriter, iter_records, packet_length, tlog_file_name

T0 = 1_717_243_200.0  # 2024-06-01 12:00:00 UTC
MAVLOGDUMP = Path(sys.executable).parent / "mavlogdump.py"


def vehicle() -> mavlink.MAVLink:
    return mavlink.MAVLink(None, srcSystem=1, srcComponent=1)


def sample_packets() -> list[tuple[float, bytes]]:
    """(time, packet): out-going telemetry (v2), an in-coming GCS command (v2) and a MAVLink 1 packet."""
    v = vehicle()
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    v1 = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    return [
        (T0 + 0.000001, mavlink.MAVLink_heartbeat_message(10, 3, 129, 10, 4, 3).pack(v)),
        (T0 + 0.25, mavlink.MAVLink_global_position_int_message(1000, -335_000_000, 1_510_000_000, 0, 0,
                                                                10, 20, 0, 9000).pack(v)),
        (T0 + 0.5, mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs)),
        (T0 + 1.75, mavlink.MAVLink_statustext_message(6, b"Mission: 3 waypoints").pack(v)),
        (T0 + 2.0, mavlink.MAVLink_heartbeat_message(10, 3, 129, 10, 4, 3).pack(v1, force_mavlink1=True)),
    ]


def write_sample(directory: Path) -> Path:
    with TlogWriter.create(directory / TLOG_SUBDIR, T0) as log:
        for t, packet in sample_packets():
            log.write_packet(packet, t)
        return log.path


def test_name_is_timestamped_and_never_overwrites(tmp_path: Path):
    assert tlog_file_name(T0) == "2024-06-01_12-00-00.tlog"
    a = TlogWriter.create(tmp_path / "logs", T0)
    b = TlogWriter.create(tmp_path / "logs", T0 + 0.5)
    assert (a.path.name, b.path.name) == ("2024-06-01_12-00-00.tlog", "2024-06-01_12-00-00_2.tlog")
    a.close()
    b.close()
    with pytest.raises(FileExistsError):
        TlogWriter(a.path)


def test_records_are_timestamp_then_packet(tmp_path: Path):
    path = write_sample(tmp_path)
    raw = path.read_bytes()
    first_t, first_packet = sample_packets()[0]
    assert raw[:8] == round(first_t * 1e6).to_bytes(8, "big")
    assert raw[8:8 + len(first_packet)] == first_packet
    assert list(iter_records(path)) == [(round(t * 1e6) / 1e6, p) for t, p in sample_packets()]


def test_mavutil_reads_messages_and_timestamps(tmp_path: Path):
    path = write_sample(tmp_path)
    log = mavutil.mavlink_connection(str(path))
    got = []
    while (m := log.recv_match()) is not None:
        got.append(m)
    log.close()
    assert [m.get_type() for m in got] == ["HEARTBEAT", "GLOBAL_POSITION_INT", "COMMAND_LONG", "STATUSTEXT",
                                           "HEARTBEAT"]
    for m, (t, _) in zip(got, sample_packets(), strict=True):
        assert m._timestamp == pytest.approx(t, abs=1e-6)
    assert got[1].lat == -335_000_000 and got[1].lon == 1_510_000_000
    assert (got[2].get_srcSystem(), got[2].command) == (255, 400)
    assert got[3].text == "Mission: 3 waypoints"


def test_mavlogdump_script_reads_it(tmp_path: Path):
    path = write_sample(tmp_path)
    assert MAVLOGDUMP.exists(), "pymavlink installs mavlogdump.py next to the interpreter"
    result = subprocess.run([sys.executable, str(MAVLOGDUMP), "--format", "json", "--show-source", str(path)],
                            capture_output=True, text=True, timeout=120, env={**os.environ, "TZ": "UTC"})
    assert result.returncode == 0, result.stderr
    rows = [json.loads(line) for line in result.stdout.splitlines() if line.startswith("{")]
    assert [r["meta"]["type"] for r in rows] == ["HEARTBEAT", "GLOBAL_POSITION_INT", "COMMAND_LONG",
                                                 "STATUSTEXT", "HEARTBEAT"]
    for row, (t, _) in zip(rows, sample_packets(), strict=True):
        assert row["meta"]["timestamp"] == pytest.approx(t, abs=1e-6)
    assert rows[1]["data"]["hdg"] == 9000
    assert rows[2]["meta"]["srcSystem"] == 255
    assert rows[3]["data"]["text"] == "Mission: 3 waypoints"
    # and the plain text format a person reads
    text = subprocess.run([sys.executable, str(MAVLOGDUMP), "--types", "STATUSTEXT", str(path)], capture_output=True,
                          text=True, timeout=120, env={**os.environ, "TZ": "UTC"})
    assert "2024-06-01 12:00:01.75: STATUSTEXT" in text.stdout


def test_write_message_and_stream(tmp_path: Path):
    v = vehicle()
    parser = mavlink.MAVLink(None)
    hb = mavlink.MAVLink_heartbeat_message(10, 3, 0, 0, 3, 3)
    hb.pack(v)  # outgoing: packed, so it has its bytes
    incoming = parser.parse_buffer(mavlink.MAVLink_system_time_message(1, 2).pack(v))[0]
    two = (mavlink.MAVLink_attitude_message(1, 0, 0, 1, 0, 0, 0).pack(v)
           + mavlink.MAVLink_vfr_hud_message(0, 1, 90, 50, 0, 0).pack(v))
    with TlogWriter(tmp_path / "a.tlog") as log:
        log.write_message(hb, T0)
        log.write_message(incoming, T0 + 1)
        assert log.write_stream(two, T0 + 2) == 2
    types = [mavlink.MAVLink(None).parse_buffer(p)[0].get_type() for _, p in iter_records(tmp_path / "a.tlog")]
    assert types == ["HEARTBEAT", "SYSTEM_TIME", "ATTITUDE", "VFR_HUD"]


def test_flushes_by_time_of_the_records(tmp_path: Path):
    packet = sample_packets()[0][1]
    record = 8 + len(packet)
    log = TlogWriter.create(tmp_path, T0, flush_interval_s=1.0)
    log.write_packet(packet, T0 + 0.1)
    log.write_packet(packet, T0 + 0.5)
    assert os.path.getsize(log.path) == 0  # still buffered
    log.write_packet(packet, T0 + 1.2)
    assert os.path.getsize(log.path) == 3 * record
    log.write_packet(packet, T0 + 1.3)
    log.maybe_flush(T0 + 1.5)
    assert os.path.getsize(log.path) == 3 * record
    log.maybe_flush(T0 + 2.3)  # a quiet link still gets its last record out
    assert os.path.getsize(log.path) == 4 * record
    log.close()
    assert log.records == 4 and log.bytes_written == 4 * record


def test_refuses_what_is_not_one_packet(tmp_path: Path):
    packet = sample_packets()[0][1]
    with TlogWriter(tmp_path / "a.tlog") as log:
        for bad in (b"", b"hello world", packet[:-1], packet + packet[:3]):
            with pytest.raises(ValueError):
                log.write_packet(bad, T0)
        with pytest.raises(ValueError):
            log.write_stream(packet + packet[:5], T0)
        with pytest.raises(ValueError):
            log.write_packet(packet, -1.0)
    with pytest.raises(ValueError, match="closed"):
        log.write_packet(packet, T0)


def test_truncated_log_reads_up_to_its_last_whole_record(tmp_path: Path):
    path = write_sample(tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[:-5])
    assert len(list(iter_records(path))) == len(sample_packets()) - 1
    log = mavutil.mavlink_connection(str(path))
    n = 0
    while log.recv_match() is not None:
        n += 1
    assert n == len(sample_packets()) - 1


def test_packet_length_of_signed_v2():
    v = vehicle()
    v.signing.secret_key = bytes(range(32))
    v.signing.link_id = 0
    v.signing.timestamp = 1
    v.signing.sign_outgoing = True
    packet = mavlink.MAVLink_heartbeat_message(10, 3, 0, 0, 3, 3).pack(v)
    assert packet_length(packet) == len(packet) == 12 + 9 + 13


# ----- a disk that refuses the log ------------------------------------------------------------
class RefusingFile:
    """A log file on a disk that fills after ``room`` bytes: later writes, flushes and fsyncs fail."""

    def __init__(self, path: Path, room: int, code: int = 28) -> None:
        self._file = open(path, "xb")  # noqa: SIM115 - closed by the writer
        self.room = room
        self.code = code
        self.raw = self._file

    def write(self, data: bytes) -> int:
        if len(data) > self.room:
            raise OSError(self.code, os.strerror(self.code))
        self.room -= len(data)
        return self._file.write(data)

    def flush(self) -> None:
        self._file.flush()

    def fileno(self) -> int:
        return self._file.fileno()

    def close(self) -> None:
        self._file.close()


def test_a_log_the_disk_stops_is_said_once_and_writing_goes_on_without_raising(tmp_path: Path):
    packets = sample_packets()
    record = 8 + len(packets[0][1])
    log = TlogWriter.create(tmp_path, T0, opener=lambda path: RefusingFile(path, room=2 * record))
    for _ in range(5):
        log.write_packet(packets[0][1], T0)  # the third one does not fit: no exception
    log.flush()
    log.close()
    failure = log.take_failure()
    assert failure is not None and failure.reason is WriteFailure.NO_SPACE and failure.errno == 28
    assert failure.what == f"{TLOG_SUBDIR}/{log.path.name}"
    assert log.take_failure() is None  # said once
    assert log.records == 2 and log.closed
    assert [p for _, p in iter_records(log.path)] == [packets[0][1]] * 2  # what was written reads back


def test_opening_a_log_where_the_disk_refuses_is_a_value_not_an_exception(tmp_path: Path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory\n")
    opened = TlogWriter.open_in(blocker / TLOG_SUBDIR, T0)
    assert isinstance(opened, WriteFailed) and opened.reason is WriteFailure.NO_DIRECTORY


def test_a_log_on_a_real_full_file_system_stops_at_its_last_whole_record(tmp_path: Path):
    mount_point = tmp_path / "small"
    mount_point.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mount_point)], capture_output=True,
                          text=True, check=False)
    if done.returncode != 0:
        pytest.skip(f"mounting a tmpfs needs root or CAP_SYS_ADMIN: {done.stderr.strip()}")
    try:
        log = TlogWriter.create(mount_point, T0, flush_interval_s=0.0)  # every record goes to the disk at once
        packet = sample_packets()[1][1]
        for k in range(20_000):  # about 1 MB: far beyond 64 KiB
            log.write_packet(packet, T0 + k * 0.01)
        assert log.failure is not None and log.failure.reason is WriteFailure.NO_SPACE
        log.close()
        got = list(iter_records(log.path))
        assert 0 < len(got) <= log.records and all(p == packet for _, p in got)
    finally:
        subprocess.run(["umount", "-l", str(mount_point)], capture_output=True, check=False)


def test_received_data_that_is_not_one_packet_is_skipped_not_raised(tmp_path: Path):
    """What a link delivered is not trusted: garbage (pymavlink's BAD_DATA), a torn frame or two
    frames at once are counted and left out; whole packets go in; nothing raises."""
    packets = [p for _, p in sample_packets()]
    with TlogWriter(tmp_path / "a.tlog") as log:
        for bad in (b"", b"\xdd" * 40, packets[0][:-1], packets[0] + packets[1][:3], bytes(packets[1][:2])):
            assert log.write_received(bad, T0) is False
        for packet in packets:
            assert log.write_received(packet, T0 + 1.0) is True
        assert (log.skipped, log.records) == (5, len(packets))
    assert [p for _, p in iter_records(log.path)] == packets
