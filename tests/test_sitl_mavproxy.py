"""MAVProxy, the real program, as a ground station for ``rover-companion sitl`` (real time, 5x).

MAVProxy runs as a subprocess on its own UDP port and is driven through its stdin, line by line,
as a person at its prompt would; its stdout is read for its replies. The companion also has a
second ground-station link to a pymavlink observer, which sees the vehicle's own truth (heartbeat
mode, MISSION_ITEM_REACHED, position, parameter values) independently of what MAVProxy prints.

MAVProxy's habits that the companion must cope with: it asks for parameters over MAVLink FTP first
(the companion NAKs at once, MAVProxy falls back to PARAM_REQUEST_LIST), it downloads a mission
with up to five MISSION_REQUEST_INT in flight and sends no final MISSION_ACK, and it uploads a
WPL 110 file with row 0 as home (seq 0, the ArduPilot convention).
"""

from __future__ import annotations

import contextlib
import os
import queue
import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymavlink import mavwp
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.nav.geo import LocalFrame, haversine_m
from tests.sitl_gcs import Gcs, free_udp_port, sitl_process

pytest.importorskip("MAVProxy")

MAVPROXY = Path(sys.executable).parent / "mavproxy.py"
HOME = (38.40645, -110.79192)  # where the SITL rover starts
FRAME = LocalFrame(*HOME)
# A short course: 12 m north, a 40 degree turn to the north-east, then back north-west (about 35 m).
POINTS = [FRAME.to_ll(e, n) for e, n in [(0.0, 12.0), (8.0, 22.0), (0.0, 30.0)]]
HOLD, AUTO = 4, 10


def write_wpl(path: Path) -> Path:
    """A WPL 110 file as Mission Planner writes it: row 0 home (absolute), then relative-alt waypoints."""
    rows = ["QGC WPL 110", f"0\t1\t0\t16\t0\t0\t0\t0\t{HOME[0]:.8f}\t{HOME[1]:.8f}\t0.000000\t1"]
    rows += [f"{i}\t0\t3\t16\t0\t0\t0\t0\t{lat:.8f}\t{lon:.8f}\t0.000000\t1" for i, (lat, lon) in enumerate(POINTS, 1)]
    path.write_text("\n".join(rows) + "\n")
    return path


class MavProxy:
    """``mavproxy.py`` on udpin, commands written to its stdin, its stdout lines collected by a thread."""

    def __init__(self, port: int, workdir: Path, observer: Gcs) -> None:
        workdir.mkdir(parents=True, exist_ok=True)
        # HOME in the tmp dir too, so that no ~/.mavinit.scr or ~/.mavproxy of the user's is run.
        env = dict(os.environ, PYTHONUNBUFFERED="1", HOME=str(workdir))
        cmd = [sys.executable, str(MAVPROXY), "--master", f"udpin:127.0.0.1:{port}", "--state-basedir",
               str(workdir), "--default-modules", "wp,param,mode,arm,ftp,fence,rally"]
        self.proc = subprocess.Popen(cmd, cwd=workdir, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, bufsize=1)
        self.observer = observer
        self.lines: list[str] = []
        self.cursor = 0
        self._queue: queue.Queue[str] = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._queue.put(line.rstrip("\n"))

    def _drain(self) -> None:
        while True:
            try:
                self.lines.append(self._queue.get_nowait())
            except queue.Empty:
                return

    def send(self, command: str) -> None:
        """Type ``command`` at the prompt; only output printed after it counts for ``expect``."""
        self._drain()
        self.cursor = len(self.lines)
        assert self.proc.stdin is not None and self.proc.poll() is None, self.tail()
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def expect(self, pattern: str, timeout: float = 10.0) -> re.Match[str]:
        """The first line from the cursor on matching ``pattern``; the cursor moves past it.

        While waiting, the observer's socket is read, so that it never holds stale telemetry.
        """
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout
        while True:
            self._drain()
            for i in range(self.cursor, len(self.lines)):
                if m := regex.search(self.lines[i]):
                    self.cursor = i + 1
                    return m
            if time.monotonic() > deadline:
                raise AssertionError(f"MAVProxy printed no {pattern!r} in {timeout} s:\n{self.tail()}")
            self.observer.recv(0.05)

    def idle(self, seconds: float) -> None:
        """Let ``seconds`` pass, reading the observer meanwhile."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.observer.recv(0.05)

    def printed(self, pattern: str, timeout: float = 30.0) -> re.Match[str]:
        """Like ``expect``, but over everything MAVProxy has printed, and the cursor stays."""
        cursor = self.cursor
        self.cursor = 0
        try:
            return self.expect(pattern, timeout)
        finally:
            self.cursor = cursor

    def since_cursor(self) -> list[str]:
        self._drain()
        return self.lines[self.cursor:]

    def tail(self, n: int = 40) -> str:
        self._drain()
        return "\n".join(self.lines[-n:])

    def close(self) -> int:
        """End of input is MAVProxy's quit: it unloads its modules and exits; killed if it does not."""
        if self.proc.poll() is None:
            assert self.proc.stdin is not None
            with contextlib.suppress(BrokenPipeError):
                self.proc.stdin.close()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(timeout=5)
        return self.proc.returncode


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[MavProxy, Gcs, Path]]:
    tmp = tmp_path_factory.mktemp("mavproxy")
    mp_port, obs_port = free_udp_port(), free_udp_port()
    with sitl_process(tmp / "state", mp_port, extra=["--gcs", f"udpout:127.0.0.1:{obs_port}"]):
        observer = Gcs(obs_port)
        mavproxy = MavProxy(mp_port, tmp / "mavproxy", observer)
        try:
            observer.wait_type("HEARTBEAT", 30, lambda m: m.get_srcComponent() == 1)
            yield mavproxy, observer, tmp
        finally:
            mavproxy.close()
            observer.close()
    assert "Unloading module wp" in mavproxy.tail(), f"MAVProxy did not quit cleanly:\n{mavproxy.tail()}"


def read_param(observer: Gcs, name: str) -> mavlink.MAVLink_param_value_message:
    observer.mav.param_request_read_send(1, 1, name.encode(), -1)
    return observer.wait_type("PARAM_VALUE", 5, lambda m: m.param_id == name)


def wait_param(mavproxy: MavProxy, name: str, value: float, timeout: float = 10.0) -> None:
    """The vehicle's own value (asked by the observer) becomes ``value``."""
    deadline = time.monotonic() + timeout
    while (got := read_param(mavproxy.observer, name).param_value) != pytest.approx(value):
        assert time.monotonic() < deadline, f"{name} is {got}, never {value}:\n{mavproxy.tail()}"
        mavproxy.idle(0.1)


def test_connects_to_an_ardupilot_rover_and_gets_every_parameter(session) -> None:
    mavproxy, observer, _ = session
    mavproxy.printed(r"Detected vehicle 1:1")
    mavproxy.printed(r"Mode HOLD")  # a Rover's mode names: MAVProxy knows the identity
    # The parameters arrive through the parameter protocol (the companion offers no FTP).
    received = int(mavproxy.printed(r"Received (\d+) parameters").group(1))
    assert received == read_param(observer, "WP_RADIUS").param_count > 30
    # Whether MAVProxy tries FTP for the parameters depends on how soon the vehicle answers its start
    # (its param module falls back when its ftp module is not loaded yet); ask it by hand as well.
    # The companion answers with a NAK at once (opcode 129) for the ListDirectory request (3).
    mavproxy.send("ftp list /")
    mavproxy.expect(r"opcode:129 req_opcode:3 ")

    # The fence is not enforced, so never breached: MAVProxy's fence module must not cry "fence breach".
    assert not any("fence breach" in line for line in mavproxy.lines), mavproxy.tail()

    # Empty lists: one MISSION_COUNT 0 each (MAVProxy sends no ACK, and would print every repeat).
    mavproxy.send("fence list")
    mavproxy.expect(r"Requesting 0 fence items")
    mavproxy.send("rally list")
    mavproxy.expect(r"Requesting 0 rally items")
    mavproxy.idle(2.0)  # the companion's count retry would come after 1.5 simulated s, 0.3 s here
    assert not any("Requesting" in line for line in mavproxy.since_cursor()), mavproxy.tail()

    mavproxy.send("param show WP_RADIUS")
    assert float(mavproxy.expect(r"WP_RADIUS\s+(\S+)").group(1)) == pytest.approx(2.0)
    mavproxy.send("param set WP_RADIUS 2.5")
    wait_param(mavproxy, "WP_RADIUS", 2.5)
    mavproxy.send("param fetch WP_RADIUS")  # MAVProxy asks again and prints the vehicle's answer
    assert float(mavproxy.expect(r"WP_RADIUS = (\S+)").group(1)) == pytest.approx(2.5)
    mavproxy.send("param show WP_RADIUS")
    assert float(mavproxy.expect(r"WP_RADIUS\s+(\S+)").group(1)) == pytest.approx(2.5)
    mavproxy.send("param set WP_RADIUS 2")  # back to the default for the drive
    wait_param(mavproxy, "WP_RADIUS", 2.0)


def load_and_wait(mavproxy: MavProxy, wpl: Path) -> None:
    mavproxy.printed(r"Received \d+ parameters")  # connected and settled
    mavproxy.send(f"wp load {wpl}")
    assert mavproxy.expect(r"Loaded (\d+) waypoints from").group(1) == "4"
    mavproxy.expect(r"Sent all 4 waypoints")
    mavproxy.expect(r"Got MISSION_ACK: TYPE_MISSION: ACCEPTED")


def test_wp_load_list_and_save_round_trip_a_wpl_file(session) -> None:
    mavproxy, _, tmp = session
    wpl = write_wpl(tmp / "course.txt")
    load_and_wait(mavproxy, wpl)

    # wp list: MISSION_COUNT, then MAVProxy's five-at-once MISSION_REQUEST_INTs, and no final ACK.
    mavproxy.send("wp list")
    mavproxy.expect(r"Requesting 4 waypoints")
    listed = [mavproxy.expect(r"^(?:\S+> )*(\d+) (\d+) (-?\d+\.\d+) (-?\d+\.\d+) ") for _ in range(4)]
    mavproxy.expect(r"Saved 4 waypoints to")
    expected = [(16, 0, *HOME)] + [(16, 3, lat, lon) for lat, lon in POINTS]
    for m, (cmd, frame, lat, lon) in zip(listed, expected, strict=True):
        assert (int(m.group(1)), int(m.group(2))) == (cmd, frame)
        # MAVProxy truncates to degE7 when it sends, so one unit of 1e-7 degrees either way.
        assert float(m.group(3)) == pytest.approx(lat, abs=1.5e-7)
        assert float(m.group(4)) == pytest.approx(lon, abs=1.5e-7)
    assert not any("re-requesting" in line or "Unexpected" in line for line in mavproxy.since_cursor())

    saved = tmp / "saved.txt"
    mavproxy.send(f"wp save {saved}")
    mavproxy.expect(rf"Saved 4 waypoints to {re.escape(str(saved))}")
    original, downloaded = mavwp.MAVWPLoader(), mavwp.MAVWPLoader()
    original.load(str(wpl))
    downloaded.load(str(saved))
    assert downloaded.count() == original.count() == 4
    for a, b in zip(original.wpoints, downloaded.wpoints, strict=True):
        assert (a.seq, a.frame, a.command, a.autocontinue) == (b.seq, b.frame, b.command, b.autocontinue)
        assert (a.param1, a.param2, a.param3, a.param4, a.z) == (b.param1, b.param2, b.param3, b.param4, b.z)
        # wp save writes six decimals (0.1 m)
        assert b.x == pytest.approx(a.x, abs=1e-6) and b.y == pytest.approx(a.y, abs=1e-6)


def test_arm_throttle_and_mode_auto_drive_the_mission_to_the_end(session) -> None:
    mavproxy, observer, tmp = session
    load_and_wait(mavproxy, write_wpl(tmp / "drive.txt"))
    mavproxy.send("arm throttle")
    mavproxy.expect(r"Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED")
    observer.wait_type("HEARTBEAT", 5, lambda m: m.get_srcComponent() == 1
                       and m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    mavproxy.expect(r"ARMED")
    mavproxy.idle(0.5)  # MAVProxy judges ARMING_CHECK (a parameter it has fetched) on the armed heartbeat
    assert not any("Arming checks disabled" in line for line in mavproxy.since_cursor()), mavproxy.tail()

    mavproxy.send("mode AUTO")
    mavproxy.expect(r"Got COMMAND_ACK: DO_SET_MODE: ACCEPTED")
    mavproxy.expect(r"Mode AUTO")
    reached: list[int] = []

    def finished(msg) -> bool:
        if msg.get_type() == "MISSION_ITEM_REACHED":
            reached.append(msg.seq)
        return (msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1 and msg.custom_mode == HOLD
                and 3 in reached)

    observer.wait(finished, 60, "the last waypoint reached and HOLD")
    assert reached == [1, 2, 3]
    pos = observer.wait_type("GLOBAL_POSITION_INT", 5)
    # Where the rover believes it stopped: on the last waypoint (its GPS may be off by metres).
    assert haversine_m(pos.lat / 1e7, pos.lon / 1e7, *POINTS[-1]) < 1.0
    mavproxy.expect(r"Mission complete", 10)
    mavproxy.expect(r"Mode HOLD", 10)

    mavproxy.send("disarm")
    mavproxy.expect(r"Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED")
    observer.wait_type("HEARTBEAT", 5, lambda m: m.get_srcComponent() == 1
                       and not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    mavproxy.expect(r"DISARMED")


def test_guided_to_a_point_then_rtl_home(session) -> None:
    """MAVProxy's `guided LAT LON ALT` is a COMMAND_INT MAV_CMD_DO_REPOSITION (change mode), not QGC's item."""
    mavproxy, observer, _ = session
    mavproxy.printed(r"Received \d+ parameters")
    mavproxy.send("arm throttle")
    mavproxy.expect(r"Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED")
    target = FRAME.to_ll(5.0, 20.0)
    mavproxy.send(f"guided {target[0]:.7f} {target[1]:.7f} 0")
    mavproxy.expect(r"Got COMMAND_ACK: DO_REPOSITION: ACCEPTED")
    mavproxy.expect(r"Mode GUIDED")
    observer.wait(lambda m: m.get_type() == "STATUSTEXT" and "go-to point" in m.text, 40, "arrival at the point")
    pos = observer.wait_type("GLOBAL_POSITION_INT", 5)
    assert haversine_m(pos.lat / 1e7, pos.lon / 1e7, *target) < 1.0
    mavproxy.expect(r"Reached the go-to point", 5)

    mavproxy.send("rtl")
    mavproxy.expect(r"Got COMMAND_ACK: DO_SET_MODE: ACCEPTED")
    mavproxy.expect(r"Mode RTL")
    observer.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and m.custom_mode == HOLD, 60,
                  "home reached and HOLD")
    home = observer.wait_type("HOME_POSITION", 10)
    pos = observer.wait_type("GLOBAL_POSITION_INT", 5)
    assert haversine_m(pos.lat / 1e7, pos.lon / 1e7, home.latitude / 1e7, home.longitude / 1e7) < 1.0
    mavproxy.expect(r"Home reached", 5)
    mavproxy.expect(r"Mode HOLD", 5)
    mavproxy.send("disarm")
    mavproxy.expect(r"DISARMED")
