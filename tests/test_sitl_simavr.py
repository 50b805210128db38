"""``rover-companion sitl --base simavr``: the real firmware on the companion's base pty, a pymavlink GCS.

The world steps the firmware in the simavr harness in lockstep with its own clock; the
companion process talks to it through the same pty and ``SerialBaseDriver`` as to the stand-in
(or to /dev/ttyACM0 on the rover). The GCS sees the base link come up, arms in MANUAL and drives:
the motor outputs it reports go through the firmware's ramp to the physics, and the rover moves; and it
sees the relay the firmware applied (RELAY_STATUS from the BASE_STATUS echo), off after a kill, and is told once
when the firmware refuses one.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.nav.geo import haversine_m
from sitl.harness import build_firmware, missing_toolchain
from tests.sitl_gcs import Gcs, free_udp_port, sitl_process

SPEEDUP = 2.0


def test_sitl_with_the_firmware_drives_in_manual(tmp_path: Path) -> None:
    missing = missing_toolchain()
    if missing:
        pytest.skip("AVR toolchain / simavr missing: " + ", ".join(missing))
    build_firmware()  # before the clock starts: the sitl process then finds it up to date
    port = free_udp_port()
    with sitl_process(tmp_path / "state", port, speedup=SPEEDUP, extra=["--base", "simavr"]) as proc:
        gcs = Gcs(port)
        try:
            gcs.wait_type("HEARTBEAT", 30, lambda m: m.get_srcComponent() == 1)
            gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "Base link up" in m.text, 30, "Base link up")
            battery = gcs.wait_type("SYS_STATUS", 10, lambda m: m.voltage_battery > 0)
            assert 11_500 < battery.voltage_battery < 13_500  # read by the firmware's ADC
            assert gcs.set_mode(0) == 0  # MANUAL
            gcs.arm_when_ready()
            start = gcs.wait_type("GLOBAL_POSITION_INT", 5)
            servo = hud = None
            moved_m = 0.0
            deadline = time.monotonic() + 20.0  # about 3 s on an idle machine; the harness is CPU-bound
            next_send = 0.0
            while time.monotonic() < deadline and not (servo and hud and moved_m > 2.0):
                if time.monotonic() >= next_send:
                    gcs.mav.manual_control_send(1, 0, 0, 700, 0, 0)  # throttle forward
                    next_send = time.monotonic() + 0.05
                msg = gcs.recv(0.05)
                kind = msg.get_type() if msg is not None else None
                if kind == "SERVO_OUTPUT_RAW" and msg.servo1_raw > 1700 and msg.servo3_raw > 1700:
                    servo = msg
                elif kind == "VFR_HUD" and msg.groundspeed > 0.3:
                    hud = msg
                elif kind == "GLOBAL_POSITION_INT":
                    moved_m = haversine_m(start.lat / 1e7, start.lon / 1e7, msg.lat / 1e7, msg.lon / 1e7)
            assert servo is not None, "no SERVO_OUTPUT_RAW with both sides forward"
            assert hud is not None and hud.groundspeed < 1.0  # the rover's top speed is 0.94 m/s
            assert moved_m > 2.0, moved_m
            assert gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == 0
            gcs.wait_type("SERVO_OUTPUT_RAW", 5, lambda m: m.servo1_raw == 1500 and m.servo3_raw == 1500)
            assert proc.poll() is None, "the sitl process exited"
        finally:
            gcs.close()
    assert proc.returncode == 0, proc.stdout.read() if proc.stdout else ""


def test_sitl_the_gcs_sees_the_relay_the_firmware_applied_and_is_told_once(tmp_path: Path) -> None:
    """DO_SET_RELAY: RELAY_STATUS shows the relay on once the firmware has it on (its BASE_STATUS echo). QGC's
    emergency stop: the firmware turns it off, RELAY_STATUS shows it off. DO_SET_RELAY while the kill holds:
    accepted, refused by the firmware, RELAY_STATUS still off, and one STATUSTEXT says so (BASE_OUTPUTS is
    resent every second, refused every time, said once)."""
    missing = missing_toolchain()
    if missing:
        pytest.skip("AVR toolchain / simavr missing: " + ", ".join(missing))
    build_firmware()
    port = free_udp_port()
    with sitl_process(tmp_path / "state", port, speedup=SPEEDUP, extra=["--base", "simavr"]) as proc:
        gcs = Gcs(port)
        try:
            gcs.wait_type("HEARTBEAT", 30, lambda m: m.get_srcComponent() == 1)
            gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "Base link up" in m.text, 30, "Base link up")
            assert gcs.wait_type("RELAY_STATUS", 10).present == 0b1111
            assert gcs.command(mavlink.MAV_CMD_DO_SET_RELAY, 2, 1) == mavlink.MAV_RESULT_ACCEPTED
            gcs.wait_type("RELAY_STATUS", 10, lambda m: m.on == 0b0100)
            assert gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196) == mavlink.MAV_RESULT_ACCEPTED
            gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text == "Base kill latched: emergency stop", 10,
                     "the firmware's kill latch")
            gcs.wait_type("RELAY_STATUS", 10, lambda m: m.on == 0)
            said_before = len(gcs.texts)
            assert gcs.command(mavlink.MAV_CMD_DO_SET_RELAY, 2, 1) == mavlink.MAV_RESULT_ACCEPTED
            gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text == "Base kill latched: relay 2 off", 10,
                     "the refused relay said")
            for _ in range(6):  # six RELAY_STATUS at 2 Hz, 3 s simulated: the refusals go on, the relay stays off
                assert gcs.wait_type("RELAY_STATUS", 5).on == 0
                gcs.wait_type("SERVO_OUTPUT_RAW", 5)
            assert gcs.texts[said_before:].count("Base kill latched: relay 2 off") == 1
            assert proc.poll() is None, "the sitl process exited"
        finally:
            gcs.close()
