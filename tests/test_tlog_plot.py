"""``rover-companion plot``: a .tlog read back and drawn for a person.

The logs are built here the way the companion writes them (``TlogWriter``, packets encoded by
pymavlink as the vehicle and a ground station would send them): a mission upload, a rejected
second upload, a guided "go to", HEARTBEATs through HOLD, GUIDED, AUTO and HOLD, and telemetry
along a 40 m square. The same log is also read by pymavlink's ``mavlogdump.py``, as a user would.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import matplotlib.image
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.io.tlog import TlogWriter
from companion.nav.geo import LocalFrame
from companion.tlog_plot import (
    MissionPoint,
    PlotSummary,
    add_plot_arguments,
    cmd_plot,
    main,
    mode_name,
    plot_tlog,
    read_tlog,
)

T0 = 1_717_243_200.0  # 2024-06-01 12:00:00 UTC
HOME = (38.406420, -110.791920)  # MDRS, Utah
FRAME = LocalFrame(*HOME)
MAVLOGDUMP = Path(sys.executable).parent / "mavlogdump.py"
GCS_SRC = (255, 190)
MANUAL, HOLD, AUTO, RTL, GUIDED = 0, 4, 10, 11, 15
SQUARE_EN = [(0.0, 40.0), (40.0, 40.0), (40.0, 0.0), (0.0, 0.0)]  # the corners, driven from home
PEAK_XTRACK_M = -2.5  # the worst cross-track error in the log (exact in float32)


def ll(e: float, n: float) -> tuple[float, float]:
    return FRAME.to_ll(e, n)


def deg_e7(deg: float) -> int:
    return int(round(deg * 1e7))


class LogBuilder:
    """Packets from the vehicle (1/1) and a ground station (255/190), written to a .tlog in time order
    (as the companion's runtime logs them) when the ``with`` block ends."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self._pending: list[tuple[float, int, bytes]] = []

    def put(self, t: float, msg: object, from_gcs: bool = False) -> None:
        packet = msg.pack(self.gcs if from_gcs else self.vehicle)  # type: ignore[attr-defined]
        self._pending.append((t, len(self._pending), packet))

    @property
    def records(self) -> int:
        return len(self._pending)

    @property
    def last_t(self) -> float:
        return max(t for t, _, _ in self._pending)

    def __enter__(self) -> LogBuilder:
        return self

    def __exit__(self, *exc: object) -> None:
        with TlogWriter(self.path) as w:
            for t, _, packet in sorted(self._pending):
                w.write_packet(packet, t)


def mission_items() -> list[tuple[int, int, float, float]]:
    """(seq, command, lat, lon): home at seq 0, a DO_CHANGE_SPEED among the square's corners."""
    items = [(0, mavlink.MAV_CMD_NAV_WAYPOINT, *HOME)]
    corners = [ll(e, n) for e, n in SQUARE_EN]
    items.append((1, mavlink.MAV_CMD_NAV_WAYPOINT, *corners[0]))
    items.append((2, mavlink.MAV_CMD_DO_CHANGE_SPEED, 0.0, 0.0))
    items += [(3 + i, mavlink.MAV_CMD_NAV_WAYPOINT, *c) for i, c in enumerate(corners[1:])]
    return items


def item_msg(seq: int, command: int, lat: float, lon: float, current: int = 0, target: tuple[int, int] = (1, 1),
             ) -> mavlink.MAVLink_mission_item_int_message:
    frame = mavlink.MAV_FRAME_GLOBAL if seq == 0 else mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT
    p2 = 1.5 if command == mavlink.MAV_CMD_DO_CHANGE_SPEED else 0.0
    return mavlink.MAVLink_mission_item_int_message(*target, seq, frame, command, current, 1, 1.0, p2, 0.0, 0.0,
                                                    deg_e7(lat), deg_e7(lon), 0.0, 0)


def upload(b: LogBuilder, t: float, items: list[tuple[int, int, float, float]], result: int) -> float:
    """A ground station's upload as the companion logs it: COUNT, REQUEST_INT/ITEM_INT pairs, ACK."""
    b.put(t, mavlink.MAVLink_mission_count_message(1, 1, len(items), 0), from_gcs=True)
    for seq, command, lat, lon in items:
        t += 0.05
        b.put(t, mavlink.MAVLink_mission_request_int_message(*GCS_SRC, seq, 0))
        t += 0.05
        b.put(t, item_msg(seq, command, lat, lon), from_gcs=True)
    t += 0.05
    b.put(t, mavlink.MAVLink_mission_ack_message(*GCS_SRC, result, 0))
    return t


def heartbeat(mode: int, armed: bool) -> mavlink.MAVLink_heartbeat_message:
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    status = mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                             base, mode, status, 3)


def square_position(s_m: float, xtrack_m: float) -> tuple[float, float]:
    """The point ``s_m`` along the square from home, ``xtrack_m`` to the right of the leg."""
    corners = [(0.0, 0.0), *SQUARE_EN]
    for (e0, n0), (e1, n1) in zip(corners, corners[1:], strict=False):
        leg = math.hypot(e1 - e0, n1 - n0)
        if s_m <= leg:
            ue, un = (e1 - e0) / leg, (n1 - n0) / leg
            return e0 + ue * s_m + un * xtrack_m, n0 + un * s_m - ue * xtrack_m
        s_m -= leg
    return corners[-1]


@dataclass(frozen=True)
class Expected:
    records: int
    duration_s: float
    positions: int
    gps_fixes: int
    xtrack_samples: int
    max_abs_xtrack_m: float
    modes: tuple[str, ...]


def write_square_log(path: Path) -> Expected:
    """A whole session: connect, upload, a rejected upload, go-to, arm, AUTO round the square, HOLD."""
    rng = random.Random(7)
    positions = fixes = xtrack_samples = 0
    with LogBuilder(path) as b:
        schedule: list[tuple[float, int, bool]] = [(0.0, HOLD, False), (20.0, GUIDED, False), (22.0, GUIDED, True),
                                                   (24.0, AUTO, True), (184.0, HOLD, True), (190.0, HOLD, False)]
        end_s = 195.0

        def mode_at(t_s: float) -> tuple[int, bool]:
            current = schedule[0]
            for entry in schedule:
                if entry[0] <= t_s:
                    current = entry
            return current[1], current[2]

        b.put(T0, mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3),
              from_gcs=True)
        t = upload(b, T0 + 2.0, mission_items(), mavlink.MAV_MISSION_ACCEPTED)
        # A second upload the vehicle rejects: the stored mission (and the plot) keeps the square.
        far = ll(5000.0, 5000.0)
        upload(b, t + 1.0, [(0, 16, *HOME), (1, 16, *far)], mavlink.MAV_MISSION_INVALID_PARAM5_X)
        # QGC's "go to location": a MISSION_ITEM_INT with current=2 is not a mission item.
        b.put(T0 + 20.0, item_msg(0, 16, *ll(-300.0, -300.0), current=2), from_gcs=True)

        step = 0.25
        for k in range(int(end_s / step) + 1):
            ts = k * step
            now = T0 + 1.0 + ts  # after the GCS's first heartbeat
            mode, armed = mode_at(ts)
            if k % 4 == 0:
                b.put(now, heartbeat(mode, armed))
            has_fix = ts >= 3.0
            driving = 24.0 <= ts < 184.0
            s = (ts - 24.0) if driving else (160.0 if ts >= 184.0 else 0.0)
            xt = 1.2 * math.sin(s / 7.0) if driving else 0.0
            if driving and abs(ts - 100.0) < 1e-9:
                xt = PEAK_XTRACK_M
            e, n = square_position(s, xt)
            lat, lon = ll(e, n) if has_fix else (0.0, 0.0)
            b.put(now, mavlink.MAVLink_global_position_int_message(int(ts * 1000), deg_e7(lat), deg_e7(lon), 0, 0,
                                                                   0, 0, 0, 0))
            positions += has_fix
            if k % 2 == 0:
                fe, fn = e + rng.gauss(0, 1.0), n + rng.gauss(0, 1.0)
                flat, flon = ll(fe, fn) if has_fix else (0.0, 0.0)
                fix_type = mavlink.GPS_FIX_TYPE_3D_FIX if has_fix else mavlink.GPS_FIX_TYPE_NO_FIX
                b.put(now, mavlink.MAVLink_gps_raw_int_message(int(now * 1e6), fix_type, deg_e7(flat), deg_e7(flon),
                                                               0, 120, 65535, 100, 0, 9 if has_fix else 0))
                fixes += has_fix
                b.put(now, mavlink.MAVLink_nav_controller_output_message(0.0, 0.0, 0, 0, 10, 0.0, 0.0, xt))
                xtrack_samples += 1
            if k % 20 == 0 and ts >= 22.0:
                b.put(now, mavlink.MAVLink_home_position_message(deg_e7(HOME[0]), deg_e7(HOME[1]), 0, 0.0, 0.0,
                                                                 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0))
            if k % 4 == 2:
                b.put(now, mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                                             0, 0, 0, 3), from_gcs=True)
        return Expected(records=b.records, duration_s=b.last_t - T0, positions=positions, gps_fixes=fixes,
                        xtrack_samples=xtrack_samples, max_abs_xtrack_m=abs(PEAK_XTRACK_M),
                        modes=("HOLD", "GUIDED", "AUTO"))


@pytest.fixture(scope="module")
def square_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Expected]:
    path = tmp_path_factory.mktemp("logs") / "2024-06-01_12-00-00.tlog"
    return path, write_square_log(path)


# ----- the plot and its summary ---------------------------------------------------------------
def test_plot_of_a_square_mission(square_log: tuple[Path, Expected], tmp_path: Path):
    path, want = square_log
    out = tmp_path / "plots" / "square.png"
    summary = plot_tlog(path, out)
    assert isinstance(summary, PlotSummary)
    assert summary.png == out and summary.tlog == path
    assert summary.messages == want.records
    assert summary.undecoded == 0
    assert summary.start_unix_s == pytest.approx(T0, abs=1e-6)
    assert summary.duration_s == pytest.approx(want.duration_s, abs=1e-6)
    assert summary.positions == want.positions
    assert summary.gps_fixes == want.gps_fixes
    assert summary.xtrack_samples == want.xtrack_samples
    assert summary.max_abs_xtrack_m == pytest.approx(want.max_abs_xtrack_m, abs=1e-6)
    assert summary.waypoints == 4  # the square's corners; home and DO_CHANGE_SPEED are not waypoints
    assert summary.home == pytest.approx(HOME, abs=1e-7)
    assert summary.modes == want.modes
    assert "4 waypoints" in summary.describe() and "max |cross-track| 2.50 m" in summary.describe()
    # A real picture: a PNG of the figure's size, with plenty of different pixels in it.
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert out.stat().st_size > 30_000
    image = matplotlib.image.imread(out)
    assert image.shape[:2] == (1210, 990)
    assert image[..., :3].std() > 0.05


def test_what_is_read_from_the_log(square_log: tuple[Path, Expected]):
    path, want = square_log
    data = read_tlog(path)
    assert data.vehicle == (1, 1)  # not the ground station, whose heartbeat came first
    assert data.mission_complete
    assert [p.seq for p in data.mission] == [0, 1, 2, 3, 4, 5]
    assert [p.seq for p in data.waypoints] == [1, 3, 4, 5]
    corners = [FRAME.to_en(p.lat_deg, p.lon_deg) for p in data.waypoints]
    for (e, n), (we, wn) in zip(corners, SQUARE_EN, strict=True):
        assert (e, n) == pytest.approx((we, wn), abs=0.02)
    # the modes, as the vehicle's heartbeats said them, and when it was armed
    runs = []
    for t, mode, armed in data.modes:
        if not runs or runs[-1][1:] != (mode, armed):
            runs.append((round(t - T0 - 1.0), mode, armed))
    assert runs == [(0, HOLD, False), (20, GUIDED, False), (22, GUIDED, True), (24, AUTO, True),
                    (184, HOLD, True), (190, HOLD, False)]
    assert data.counts["MISSION_ITEM_INT"] == 6 + 2 + 1
    assert data.counts["HEARTBEAT"] > 0 and data.stopped_early is None
    # no position from before the fix (0, 0) is in the track
    assert all(abs(lat - HOME[0]) < 0.01 for _, lat, _ in data.positions + data.fixes)


def test_a_downloaded_mission_is_found_without_a_final_ack(tmp_path: Path):
    """MAVProxy's download: MISSION_COUNT and the items come from the vehicle; no MISSION_ACK."""
    path = tmp_path / "download.tlog"
    with LogBuilder(path) as b:
        b.put(T0, heartbeat(HOLD, False))
        b.put(T0 + 0.1, mavlink.MAVLink_mission_request_list_message(1, 1, 0), from_gcs=True)
        b.put(T0 + 0.2, mavlink.MAVLink_mission_count_message(*GCS_SRC, 6, 0))
        for i, (seq, command, lat, lon) in enumerate(mission_items()):
            b.put(T0 + 0.3 + 0.1 * i, mavlink.MAVLink_mission_request_int_message(1, 1, seq, 0), from_gcs=True)
            b.put(T0 + 0.35 + 0.1 * i, item_msg(seq, command, lat, lon, target=GCS_SRC))
    data = read_tlog(path)
    assert data.mission_complete and [p.seq for p in data.waypoints] == [1, 3, 4, 5]
    assert data.home == pytest.approx(HOME)  # no HOME_POSITION: seq 0 of the mission
    summary = plot_tlog(path, tmp_path / "download.png")
    assert (summary.waypoints, summary.positions, summary.max_abs_xtrack_m) == (4, 0, None)
    assert summary.messages == b.records
    assert summary.duration_s == pytest.approx(0.85, abs=1e-6)
    assert (tmp_path / "download.png").stat().st_size > 10_000


def test_an_interrupted_transfer_still_shows_what_arrived(tmp_path: Path):
    path = tmp_path / "cut.tlog"
    with LogBuilder(path) as b:
        b.put(T0, heartbeat(HOLD, False))
        b.put(T0 + 0.1, mavlink.MAVLink_mission_count_message(1, 1, 6, 0), from_gcs=True)
        for i, (seq, command, lat, lon) in enumerate(mission_items()[:4]):
            b.put(T0 + 0.2 + 0.1 * i, item_msg(seq, command, lat, lon), from_gcs=True)
    data = read_tlog(path)
    assert not data.mission_complete
    assert [p.seq for p in data.mission] == [0, 1, 2, 3] and [p.seq for p in data.waypoints] == [1, 3]
    assert plot_tlog(path, tmp_path / "cut.png").waypoints == 2


def test_a_clearing_upload_leaves_no_mission(tmp_path: Path):
    path = tmp_path / "clear.tlog"
    with LogBuilder(path) as b:
        b.put(T0, heartbeat(HOLD, False))
        t = upload(b, T0 + 0.1, mission_items(), mavlink.MAV_MISSION_ACCEPTED)
        b.put(t + 1.0, mavlink.MAVLink_mission_clear_all_message(1, 1, 0), from_gcs=True)
        b.put(t + 1.1, mavlink.MAVLink_mission_ack_message(*GCS_SRC, mavlink.MAV_MISSION_ACCEPTED, 0))
    data = read_tlog(path)
    assert data.mission_complete and data.mission == []


def test_a_log_with_heartbeats_only_plots(tmp_path: Path):
    path = tmp_path / "quiet.tlog"
    with LogBuilder(path) as b:
        for i in range(5):
            b.put(T0 + i, heartbeat(42 if i == 4 else MANUAL, False))
    summary = plot_tlog(path, tmp_path / "quiet.png")
    assert (summary.messages, summary.positions, summary.waypoints, summary.home) == (5, 0, 0, None)
    assert summary.max_abs_xtrack_m is None and summary.modes == ("MANUAL", "mode 42")
    assert summary.duration_s == pytest.approx(4.0)
    assert (tmp_path / "quiet.png").exists()


def test_mode_names_are_ardupilot_rovers():
    assert [mode_name(m) for m in (0, 4, 10, 11, 15, 99, None)] == ["MANUAL", "HOLD", "AUTO", "RTL", "GUIDED",
                                                                   "mode 99", "no mode"]
    assert MissionPoint(2, mavlink.MAV_CMD_DO_CHANGE_SPEED, 38.0, -110.0).has_position is False


# ----- damaged and wrong inputs ---------------------------------------------------------------
def test_bad_crc_and_a_bad_tail(square_log: tuple[Path, Expected], tmp_path: Path):
    """A record whose CRC fails is counted and skipped; garbage after good records ends the log there,
    and the plot still shows what came before; a torn last record is simply not there."""
    path, want = square_log
    raw = bytearray(path.read_bytes())
    raw[8 + 10] ^= 0xFF  # a payload byte of the first record's packet (after its 8-byte timestamp)
    damaged = tmp_path / "damaged.tlog"
    damaged.write_bytes(bytes(raw) + b"\x00" * 8 + b"not mavlink")
    summary = plot_tlog(damaged, tmp_path / "damaged.png")
    assert summary.undecoded == 1 and summary.messages == want.records
    data = read_tlog(damaged)
    assert data.stopped_early is not None and "not a MAVLink packet" in data.stopped_early
    torn = tmp_path / "torn.tlog"
    torn.write_bytes(path.read_bytes()[:-3])
    assert read_tlog(torn).records == want.records - 1 and read_tlog(torn).stopped_early is None


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "no such telemetry log"),
        (b"", "empty"),
        (b"hello, this is a text file and no telemetry log\n", "not a telemetry log"),
        (b"\x00\x01", "not a telemetry log"),
    ],
)
def test_missing_empty_and_foreign_files(tmp_path: Path, content: bytes | None, message: str):
    path = tmp_path / "flight.tlog"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(ValueError, match=message) as err:
        plot_tlog(path, tmp_path / "out.png")
    assert "flight.tlog" in str(err.value)
    assert not (tmp_path / "out.png").exists()


def test_a_raw_mavlink_capture_is_not_a_tlog(tmp_path: Path):
    """Packets without the 8-byte timestamps (a raw capture) are refused, not drawn as nonsense."""
    vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    path = tmp_path / "capture.bin"
    path.write_bytes(b"".join(heartbeat(HOLD, False).pack(vehicle) for _ in range(20)))
    with pytest.raises(ValueError, match=r"capture\.bin: not a telemetry log"):
        read_tlog(path)


def test_a_directory_and_overwriting_the_log_are_refused(square_log: tuple[Path, Expected], tmp_path: Path):
    with pytest.raises(ValueError, match="is a directory"):
        plot_tlog(tmp_path, tmp_path / "out.png")
    path, _ = square_log
    size = path.stat().st_size
    with pytest.raises(ValueError, match="overwrite"):
        plot_tlog(path, path)
    assert path.stat().st_size == size


# ----- the command ----------------------------------------------------------------------------
def test_main_writes_the_plot_and_a_summary_line(square_log: tuple[Path, Expected], tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]):
    path, want = square_log
    out = tmp_path / "cli.png"
    assert main([str(path), "-o", str(out)]) == 0
    line = capsys.readouterr().out
    assert f"{want.records} messages" in line and "4 waypoints" in line and str(out) in line
    assert out.stat().st_size > 30_000


def test_default_output_is_beside_the_log(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    path = tmp_path / "logs" / "run.tlog"
    path.parent.mkdir()
    write_square_log(path)
    assert main([str(path)]) == 0
    assert (tmp_path / "logs" / "run.png").exists()


def test_main_reports_errors_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    assert main([str(tmp_path / "nope.tlog"), "-o", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rover-companion plot: error: ") and "nope.tlog" in err and len(err.splitlines()) == 1


def test_add_plot_arguments_as_a_subcommand(square_log: tuple[Path, Expected], tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]):
    """The way companion/cli.py wires it: a 'plot' sub-parser whose func is cmd_plot."""
    parser = argparse.ArgumentParser(prog="rover-companion")
    sub = parser.add_subparsers(dest="command", required=True)
    add_plot_arguments(sub.add_parser("plot"))
    path, _ = square_log
    args = parser.parse_args(["plot", str(path), "-o", str(tmp_path / "sub.png"), "--title", "Test drive"])
    assert args.func is cmd_plot
    assert args.func(args) == 0
    assert (tmp_path / "sub.png").exists()


# ----- the same log read by pymavlink's own tool ----------------------------------------------
def test_mavlogdump_reads_the_same_log(square_log: tuple[Path, Expected]):
    path, want = square_log
    assert MAVLOGDUMP.exists(), "pymavlink installs mavlogdump.py next to the interpreter"
    result = subprocess.run([sys.executable, str(MAVLOGDUMP), "--format", "json", "--show-source", str(path)],
                            capture_output=True, text=True, timeout=300, env={**os.environ, "TZ": "UTC"})
    assert result.returncode == 0, result.stderr
    rows = [json.loads(line) for line in result.stdout.splitlines() if line.startswith("{")]
    assert len(rows) == want.records
    types = [r["meta"]["type"] for r in rows]
    data = read_tlog(path)
    for name, count in data.counts.items():
        assert types.count(name) == count, name
    assert rows[0]["meta"]["timestamp"] == pytest.approx(T0, abs=1e-6)
    assert rows[-1]["meta"]["timestamp"] == pytest.approx(T0 + want.duration_s, abs=1e-6)
    items = [r for r in rows if r["meta"]["type"] == "MISSION_ITEM_INT" and r["meta"]["srcSystem"] == 255]
    assert [r["data"]["seq"] for r in items[:6]] == [0, 1, 2, 3, 4, 5]
    nav = [r["data"]["xtrack_error"] for r in rows if r["meta"]["type"] == "NAV_CONTROLLER_OUTPUT"]
    assert max(abs(x) for x in nav) == pytest.approx(want.max_abs_xtrack_m)


def test_the_targets_driven_to_are_read_once_each_in_order(tmp_path: Path):
    """POSITION_TARGET_GLOBAL_INT (a waypoint, or a detour's corner around a zone) is kept as it changes."""
    path = tmp_path / "targets.tlog"
    corners = [(38.4066, -110.7920), (38.4068, -110.7921), (38.4070, -110.7919)]
    with LogBuilder(path) as b:
        b.put(T0, heartbeat(HOLD, True))
        for i, (lat, lon) in enumerate([corners[0], corners[0], corners[1], corners[2], corners[2]]):
            b.put(T0 + 0.5 * (i + 1), mavlink.MAVLink_position_target_global_int_message(
                0, mavlink.MAV_FRAME_GLOBAL_INT, 0x0DF8, round(lat * 1e7), round(lon * 1e7), 0, 0, 0, 0, 0, 0, 0, 0,
                0))
    data = read_tlog(path)
    assert [(round(lat, 6), round(lon, 6)) for _, lat, lon in data.targets] == corners
    assert plot_tlog(path, tmp_path / "targets.png").messages == 6
