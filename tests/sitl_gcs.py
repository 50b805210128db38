"""Test scaffolding: start ``rover-companion sitl`` as a process and talk to it as a real pymavlink GCS.

Helpers, not fixtures (those are in tests/conftest.py). ``sitl_process`` runs only in a test
marked ``sitl``: conftest sets ``SITL_ALLOWED`` before each test, so ``pytest -m "not sitl"``
never starts a simulator by mistake.
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.realtime import terminate

REPO = Path(__file__).resolve().parent.parent
OUTPUT_LINES_KEPT = 200
GCS_RECEIVE_BUFFER_BYTES = 4 << 20
"""Asked of the kernel (it grants at most net.core.rmem_max)."""
SITL_ALLOWED = True
"""False while a test without the ``sitl`` marker runs (set by tests/conftest.py)."""


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def sitl_process(state_dir: Path, port: int, plan: str | None = None, speedup: float = 5.0, seed: int = 5,
                 extra: list[str] | None = None) -> Iterator[subprocess.Popen]:
    """``rover-companion sitl`` sending to the ground station at ``udpout:127.0.0.1:port``; stopped on exit.

    Seed 5: its simulated NEO-6M first drops out at 1131 s of simulated time (seed 1's at 956 s), so a
    module's SITL on a slow machine meets no GPS-lost failsafe it did not ask for."""
    if not SITL_ALLOWED:
        raise RuntimeError("this test starts a SITL: mark it @pytest.mark.sitl (see tests/conftest.py)")
    cmd = [sys.executable, "-m", "companion.cli", "sitl", "--gcs", f"udpout:127.0.0.1:{port}", "--speedup",
           str(speedup), "--seed", str(seed), "--state-dir", str(state_dir)]
    if plan:
        cmd += ["--plan", plan]
    cmd += extra or []
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    # Drained all along (a full pipe would stop the simulator and the companion, which share it) and
    # shown when the test fails, with the companion's own output.
    output: deque[str] = deque(maxlen=OUTPUT_LINES_KEPT)
    reader = threading.Thread(target=lambda: output.extend(iter(proc.stdout.readline, "")), daemon=True)
    reader.start()
    try:
        yield proc
    except BaseException:
        terminate(proc, 15.0)
        reader.join(5.0)
        print(f"---- rover-companion sitl (exit status {proc.returncode}), last lines ----\n{''.join(output)}",
              file=sys.stderr)
        raise
    finally:
        terminate(proc, 15.0)


def processes_with(*needles: str) -> list[int]:
    """Pids of the processes whose command line holds every one of ``needles``."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if all(n in cmdline for n in needles):
                pids.append(int(entry.name))
    return pids


class Gcs:
    """A pymavlink ground station (sysid 255, compid 190) on udpin, with a few waits."""

    def __init__(self, port: int) -> None:
        os.environ["MAVLINK20"] = "1"
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="ardupilotmega",
                                               source_system=255, source_component=190)
        # A test that stops reading for a few seconds (while it drives another ground station) must
        # not lose the answer it then waits for: at speed-up 5 the rover sends about 160 datagrams a
        # second, and the default 208 KiB buffer holds about 1.3 s of them (each costs its skb).
        with contextlib.suppress(OSError):
            self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, GCS_RECEIVE_BUFFER_BYTES)
        self.mav: mavlink.MAVLink = self.conn.mav
        self.texts: list[str] = []
        self._last_hb = 0.0

    def close(self) -> None:
        self.conn.close()

    def heartbeat(self) -> None:
        now = time.monotonic()
        if now - self._last_hb > 0.5:
            self.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            self._last_hb = now

    def recv(self, timeout: float = 1.0) -> Any:
        self.heartbeat()
        msg = self.conn.recv_match(blocking=True, timeout=timeout)
        if msg is not None and msg.get_type() == "STATUSTEXT":
            self.texts.append(msg.text)
        return msg

    def wait(self, pred: Callable[[Any], bool], timeout: float, what: str) -> Any:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = self.recv(0.5)
            if msg is not None and msg.get_type() != "BAD_DATA" and pred(msg):
                return msg
        raise AssertionError(f"timed out after {timeout} s waiting for {what}; status texts: {self.texts[-8:]}")

    def wait_type(self, mtype: str, timeout: float = 10.0, pred: Callable[[Any], bool] = lambda m: True) -> Any:
        return self.wait(lambda m: m.get_type() == mtype and pred(m), timeout, mtype)

    def wait_ready(self, timeout: float = 60.0) -> Any:
        """Until SYS_STATUS says the pre-arm checks pass (GPS fix, settled estimate, compass, base link).

        A test that starts right after the first HEARTBEAT (pytest-xdist may run any test first)
        would otherwise meet a vehicle without a position yet.
        """
        return self.wait_type("SYS_STATUS", timeout,
                              lambda m: m.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK)

    def command(self, cmd: int, *params: float, timeout: float = 5.0) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(1, 1, cmd, 0, *p)
        ack = self.wait_type("COMMAND_ACK", timeout, lambda m: m.command == cmd)
        return ack.result

    def set_mode(self, custom_mode: int) -> int:
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode)

    def arm_when_ready(self, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED:
                return
            time.sleep(0.5)
        raise AssertionError(f"could not arm in {timeout} s; status texts: {self.texts[-8:]}")

    def upload(self, items: list[Any], timeout: float = 10.0,
               mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION) -> int:
        """MISSION_COUNT / MISSION_REQUEST_INT / MISSION_ITEM_INT / MISSION_ACK, as QGroundControl does
        (MISSION_COUNT again when no request came within its 1.5 s ack timeout: a lossy radio drops it)."""
        self.mav.mission_count_send(1, 1, len(items), mission_type)
        deadline = time.monotonic() + timeout
        requested = False
        count_sent_s = time.monotonic()
        while time.monotonic() < deadline:
            if not requested and time.monotonic() - count_sent_s > 1.5:  # QGC's ack timeout: the count was lost
                self.mav.mission_count_send(1, 1, len(items), mission_type)
                count_sent_s = time.monotonic()
            msg = self.recv(0.5)
            if msg is None:
                continue
            t = msg.get_type()
            if t in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
                requested = True
                self.mav.send(items[msg.seq])
            elif t == "MISSION_ACK":
                return msg.type
        raise AssertionError("mission upload timed out")

    def _retrying(self, send: Callable[[], None], pred: Callable[[Any], bool], retry_s: float, tries: int,
                  what: str) -> Any:
        """Send, wait ``retry_s`` for an answer, send again: QGroundControl's 0.25 s x 5 item retry."""
        for _ in range(tries):
            send()
            deadline = time.monotonic() + retry_s
            while time.monotonic() < deadline:
                msg = self.recv(0.05)
                if msg is not None and msg.get_type() != "BAD_DATA" and pred(msg):
                    return msg
        raise AssertionError(f"no {what} after {tries} tries; status texts: {self.texts[-8:]}")

    def download(self, timeout: float = 10.0, retry_s: float = 0.5) -> list[Any]:
        tries = max(1, int(timeout / retry_s))
        count = self._retrying(lambda: self.mav.mission_request_list_send(1, 1, mavlink.MAV_MISSION_TYPE_MISSION),
                               lambda m: m.get_type() == "MISSION_COUNT", retry_s, tries, "MISSION_COUNT").count
        items = []
        for seq in range(count):
            items.append(self._retrying(
                lambda s=seq: self.mav.mission_request_int_send(1, 1, s, mavlink.MAV_MISSION_TYPE_MISSION),
                lambda m, s=seq: m.get_type() == "MISSION_ITEM_INT" and m.seq == s, retry_s, tries,
                f"MISSION_ITEM_INT {seq}"))
        self.mav.mission_ack_send(1, 1, mavlink.MAV_MISSION_ACCEPTED, mavlink.MAV_MISSION_TYPE_MISSION)
        return items


def waypoint(seq: int, lat: float, lon: float, command: int = 16, frame: int = 3, **params: float) -> Any:
    return mavlink.MAVLink_mission_item_int_message(
        1, 1, seq, frame, command, 0, 1, params.get("p1", 0.0), params.get("p2", 0.0), 0.0, 0.0,
        int(round(lat * 1e7)), int(round(lon * 1e7)), 0.0, mavlink.MAV_MISSION_TYPE_MISSION)
