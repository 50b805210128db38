"""The kill latch end to end through the real Runtime, in-process: E-stop in, BASE_KILL out, the latch seen by GCSs.

The runtime runs its own loop in a thread on a clock the test holds still or moves on, so "before the
next control cycle" is exact. The ground station is a real pymavlink client on UDP; the base's serial
line is a pty whose far end the test reads and decodes with the base dialect, answering BASE_STATUS as
the firmware does. Also here: SIGTERM (``Runtime.stop``) leaves the base neutral at once, the base link
keeps system 1 whatever SYSID_THISMAV, and COMPASS_DEC takes effect without a restart.
"""

from __future__ import annotations

import os
import select
import socket
import threading
import time
import tty
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.clock import Clock
from companion.mavlink.base_dialect import BASE_COMPONENT_ID, BASE_SYSTEM_ID, COMPANION_COMPONENT_ID, dialect
from companion.runtime import CONTROL_HZ, Runtime, RuntimeConfig

EMERGENCY_STOP = 21196
FORCE_ARM = 2989
MOTOR_OUTPUTS = mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
T0_S = 1000.0


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pty() -> tuple[int, int, str]:
    master, slave = os.openpty()
    tty.setraw(master)
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


def _nmea(body: str) -> bytes:
    checksum = 0
    for ch in body.encode():
        checksum ^= ch
    return f"${body}*{checksum:02X}\r\n".encode()



class _HeldClock(Clock):
    """The rig's own time: it moves only when the test says (control cycles happen only then)."""

    def __init__(self, rig: Any) -> None:
        self.rig = rig

    def now_s(self) -> float:
        return self.rig.t_s

class Rig:
    """A Runtime on ptys (base, GPS, compass) and UDP (one pymavlink GCS), on a clock the test moves."""

    def __init__(self, tmp: Path, params: dict[str, float] | None = None) -> None:
        self.t_s = T0_S
        self.base_fd, self._base_slave, base_path = _pty()
        self.gps_fd, self._gps_slave, gps_path = _pty()
        self.compass_fd, self._compass_slave, compass_path = _pty()
        port = _free_udp_port()
        os.environ["MAVLINK20"] = "1"
        self.gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="ardupilotmega",
                                              source_system=255, source_component=190)
        config = RuntimeConfig(gcs_urls=[f"udpout:127.0.0.1:{port}"], gps_url=f"{gps_path}:9600",
                               compass_url=f"{compass_path}:4800", base_url=f"{base_path}:115200",
                               state_dir=tmp / "state", param_defaults={"ARMING_CHECK": 0, **(params or {})},
                               tlog=False)
        self.runtime = Runtime(config, clock=_HeldClock(self))
        self.sysid = self.runtime.system_id
        self._base_rx = dialect.MAVLink(None, srcSystem=0, srcComponent=0)
        self._base_rx.robust_parsing = True
        self._base_tx = dialect.MAVLink(None, srcSystem=BASE_SYSTEM_ID, srcComponent=BASE_COMPONENT_ID)
        self.base_msgs: list[Any] = []
        self.texts: list[str] = []
        self._thread = threading.Thread(target=self.runtime.run, daemon=True)
        self._thread.start()
        self.wait_gcs(lambda m: m.get_type() == "HEARTBEAT", "the first HEARTBEAT")  # learns the runtime's address

    def close(self) -> None:
        self.runtime.stop()
        self._thread.join(5.0)
        self.gcs.close()
        for fd in (self.base_fd, self._base_slave, self.gps_fd, self._gps_slave, self.compass_fd,
                   self._compass_slave):
            os.close(fd)

    # ---- the base's end of the serial line -------------------------------------------------
    def read_base(self, timeout_s: float = 0.0) -> list[Any]:
        """Decode what the runtime wrote to the base since the last call (waiting up to ``timeout_s``)."""
        got: list[Any] = []
        deadline = time.monotonic() + timeout_s
        while True:
            ready, _, _ = select.select([self.base_fd], [], [], max(0.0, deadline - time.monotonic()))
            if not ready:
                break
            try:
                data = os.read(self.base_fd, 4096)
            except BlockingIOError:
                continue
            got += [m for m in self._base_rx.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]
            if got and timeout_s and any(m.get_type() != "HEARTBEAT" for m in got):
                break
        self.base_msgs += got
        return got

    def wait_base(self, pred: Callable[[Any], bool], what: str, timeout_s: float = 3.0) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for msg in self.read_base(0.1):
                if pred(msg):
                    return msg
        raise AssertionError(f"no {what} on the base line; got {[m.get_type() for m in self.base_msgs[-10:]]}")

    def base_status(self, killed: bool = False, kill_source: int = dialect.BASE_KILL_SOURCE_NONE,
                    left: int = 0, right: int = 0) -> None:
        """One BASE_STATUS as the firmware sends it; returns once the runtime has read it."""
        flags = dialect.BASE_STATUS_FLAGS_KILLED if killed else dialect.BASE_STATUS_FLAGS_ARMED
        msg = dialect.MAVLink_base_status_message(int(self.t_s * 1000) & 0xFFFFFFFF, 0x00010000, flags,
                                                  kill_source, left, right, 12_400, 0, 0, 0, 0, 10, 0, 0, 0, 0)
        before = self.runtime.base_link.health(self.t_s).statuses_received
        os.write(self.base_fd, bytes(msg.pack(self._base_tx)))
        self._until(lambda: self.runtime.base_link.health(self.t_s).statuses_received > before, "BASE_STATUS read")

    # ---- time -------------------------------------------------------------------------------
    def cycle(self, killed: bool = False, kill_source: int = dialect.BASE_KILL_SOURCE_NONE) -> None:
        """A fresh BASE_STATUS, then the clock one control period on; returns after that cycle ran."""
        self.base_status(killed, kill_source)
        before = self.runtime.cycles
        self.t_s += 1.0 / CONTROL_HZ
        self._until(lambda: self.runtime.cycles > before, "a control cycle")

    @staticmethod
    def _until(cond: Callable[[], bool], what: str, timeout_s: float = 3.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what}")
            time.sleep(0.002)

    # ---- the ground station -----------------------------------------------------------------
    def recv_gcs(self, timeout_s: float) -> list[Any]:
        """Every message that arrived (waiting up to ``timeout_s`` for the first)."""
        select.select([self.gcs.port], [], [], timeout_s)
        got = []
        while (msg := self.gcs.recv_match(blocking=False)) is not None:
            if msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)
            got.append(msg)
        return got

    def wait_gcs(self, pred: Callable[[Any], bool], what: str, timeout_s: float = 3.0,
                 each: Callable[[], None] | None = None) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if each is not None:
                each()
            for msg in self.recv_gcs(0.05):
                if msg.get_type() != "BAD_DATA" and pred(msg):
                    return msg
        raise AssertionError(f"timed out waiting for {what}; texts {self.texts[-6:]}")

    def command(self, cmd: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.gcs.mav.command_long_send(self.sysid, 1, cmd, 0, *p)
        ack = self.wait_gcs(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, f"COMMAND_ACK {cmd}")
        return ack.result

    def sys_status(self, killed: bool = False, kill_source: int = dialect.BASE_KILL_SOURCE_NONE) -> Any:
        """The next SYS_STATUS while the base link is fresh (cycles go on with BASE_STATUS each)."""
        self.recv_gcs(0.0)  # what was sent before now
        return self.wait_gcs(lambda m: m.get_type() == "SYS_STATUS", "SYS_STATUS", 10.0,
                             each=lambda: self.cycle(killed, kill_source))


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    r = Rig(tmp_path)
    try:
        yield r
    finally:
        r.close()


def _of(msgs: list[Any], kind: str) -> list[Any]:
    return [m for m in msgs if m.get_type() == kind]


def test_emergency_stop_kills_the_base_on_receipt_and_only_an_arm_clears_it(rig: Rig) -> None:
    rig.cycle()
    healthy = rig.sys_status()
    assert healthy.onboard_control_sensors_health & MOTOR_OUTPUTS  # not vacuous: healthy before the kill
    assert rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, FORCE_ARM) == mavlink.MAV_RESULT_ACCEPTED
    rig.read_base(0.2)

    cycles = rig.runtime.cycles
    assert rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, EMERGENCY_STOP) == mavlink.MAV_RESULT_ACCEPTED
    kill = rig.wait_base(lambda m: m.get_type() == "BASE_KILL", "BASE_KILL")
    assert rig.runtime.cycles == cycles  # the clock stood still: sent on receipt, not by a control cycle
    assert (kill.get_srcSystem(), kill.get_srcComponent()) == (BASE_SYSTEM_ID, COMPANION_COMPONENT_ID)
    assert (kill.target_system, kill.target_component) == (BASE_SYSTEM_ID, BASE_COMPONENT_ID)
    motor = _of(rig.base_msgs, "BASE_MOTOR_COMMAND")[-1]
    assert (motor.left_permille, motor.right_permille, motor.armed) == (0, 0, 0)

    # The base confirms: every ground station hears it, and SYS_STATUS shows the outputs unhealthy.
    rig.wait_gcs(lambda m: m.get_type() == "STATUSTEXT" and m.text.startswith("Base kill latched"),
                 "Base kill latched", each=lambda: rig.cycle(True, dialect.BASE_KILL_SOURCE_COMMAND))
    assert "emergency stop" in rig.texts[-1]
    for _ in range(2):  # and it holds
        latched = rig.sys_status(True, dialect.BASE_KILL_SOURCE_COMMAND)
        assert latched.onboard_control_sensors_present & MOTOR_OUTPUTS
        assert latched.onboard_control_sensors_enabled & MOTOR_OUTPUTS
        assert not latched.onboard_control_sensors_health & MOTOR_OUTPUTS
    rig.read_base(0.1)
    assert not _of(rig.base_msgs[-20:], "BASE_CLEAR_KILL")  # nothing but an arm clears it

    cycles = rig.runtime.cycles
    assert rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    rig.wait_base(lambda m: m.get_type() == "BASE_CLEAR_KILL", "BASE_CLEAR_KILL")
    assert rig.runtime.cycles == cycles
    rig.wait_gcs(lambda m: m.get_type() == "STATUSTEXT" and m.text == "Base kill cleared", "Base kill cleared",
                 each=rig.cycle)
    assert rig.sys_status().onboard_control_sensors_health & MOTOR_OUTPUTS


def test_flight_termination_latches_the_base_too(rig: Rig) -> None:
    rig.cycle()
    assert rig.command(mavlink.MAV_CMD_DO_FLIGHTTERMINATION, 1) == mavlink.MAV_RESULT_ACCEPTED
    rig.wait_base(lambda m: m.get_type() == "BASE_KILL", "BASE_KILL")
    rig.wait_gcs(lambda m: m.get_type() == "STATUSTEXT" and m.text.startswith("Base kill latched"),
                 "Base kill latched", each=lambda: rig.cycle(True, dialect.BASE_KILL_SOURCE_COMMAND))
    assert "flight termination" in rig.texts[-1]


def test_stop_leaves_the_base_neutral_and_disarmed_at_once(rig: Rig) -> None:
    """SIGTERM's handler is ``Runtime.stop``: the last command on the line must be neutral, sent then."""
    rig.cycle()
    assert rig.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0) == 0  # MANUAL
    assert rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    for _ in range(4):
        rig.gcs.mav.manual_control_send(rig.sysid, 0, 0, 600, 0, 0)
        time.sleep(0.02)
        rig.cycle()
    driving = rig.wait_base(lambda m: m.get_type() == "BASE_MOTOR_COMMAND" and m.armed, "an armed command")
    assert driving.left_permille == 600 and driving.right_permille == 600
    rig.read_base(0.1)
    rig.runtime.stop()  # the clock stands still: no command is due on the grid
    rig._thread.join(5.0)
    assert not rig._thread.is_alive()
    last = _of(rig.read_base(0.5), "BASE_MOTOR_COMMAND")
    assert last, "nothing sent to the base at shutdown"
    assert (last[-1].left_permille, last[-1].right_permille, last[-1].armed) == (0, 0, 0)


def test_the_base_link_keeps_system_1_whatever_sysid_thismav(tmp_path: Path) -> None:
    rig = Rig(tmp_path, params={"SYSID_THISMAV": 7})
    try:
        assert rig.sysid == 7
        rig.cycle()
        sent = rig.wait_base(lambda m: m.get_type() == "BASE_MOTOR_COMMAND", "BASE_MOTOR_COMMAND")
        assert sent.get_srcSystem() == BASE_SYSTEM_ID and sent.target_system == BASE_SYSTEM_ID
        assert rig.runtime.base_link.status is not None  # the base's own status (system 1) is taken
        assert rig.sys_status().onboard_control_sensors_health & MOTOR_OUTPUTS
    finally:
        rig.close()


def test_compass_declination_takes_effect_when_set(rig: Rig) -> None:
    def heading_after(sentence: bytes) -> float:
        before = rig.runtime.heading.headings
        os.write(rig.compass_fd, sentence)
        rig._until(lambda: rig.runtime.heading.headings > before, "a heading")
        heading = rig.runtime.vehicle.heading_deg
        assert heading is not None
        return heading

    assert heading_after(_nmea("HCHDM,100.0,M")) == pytest.approx(100.0)
    rig.gcs.mav.param_set_send(rig.sysid, 1, b"COMPASS_DEC", 0.2, mavlink.MAV_PARAM_TYPE_REAL32)
    rig.wait_gcs(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "COMPASS_DEC", "PARAM_VALUE")
    assert heading_after(_nmea("HCHDM,100.0,M")) == pytest.approx(100.0 + 11.459, abs=0.01)
