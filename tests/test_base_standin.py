"""Tests of the Python base stand-in (sitl/base_standin.py) against the firmware's behaviour.

The logic tests mirror firmware/test/test_base_logic.cpp case by case, so the stand-in and the
firmware are held to the same rules. The protocol tests use the real generated dialect module:
frames packed as the companion packs them (``BaseLink``, or pymavlink for malformed cases), and
what the stand-in sends decoded by ``BaseLink`` as the companion decodes it.
"""

from __future__ import annotations

from typing import Any

import pytest

from companion.mavlink.base import BaseLink, BaseStatus, LedPattern
from companion.mavlink.base_dialect import BASE_COMPONENT_ID, BASE_SYSTEM_ID, COMPANION_COMPONENT_ID, dialect
from sitl.base_standin import (
    FIRMWARE_VERSION,
    FLAG_ARMED,
    FLAG_ESTOP_INPUT_ACTIVE,
    FLAG_KILLED,
    FLAG_WATCHDOG_TRIPPED,
    KILL_COMMAND,
    KILL_ESTOP_INPUT,
    KILL_NONE,
    RAMP_PERMILLE_PER_MS,
    WATCHDOG_TIMEOUT_MS,
    BaseLogic,
    BaseStandin,
    CommandResult,
)

# ---- BaseLogic: the cases of firmware/test/test_base_logic.cpp ----


def run(logic: BaseLogic, start_ms: int, end_ms: int) -> None:
    """update() every ms from start to end inclusive, as the sketch's loop does."""
    for t in range(start_ms, end_ms + 1):
        logic.update(t)


def test_boot_is_neutral_with_watchdog_flag() -> None:
    logic = BaseLogic(0)
    run(logic, 0, 2000)
    assert (logic.left_permille, logic.right_permille) == (0, 0)
    assert logic.motor_enable
    assert logic.flags == FLAG_WATCHDOG_TRIPPED
    assert logic.watchdog_trips == 0
    assert logic.last_cmd_age_ms(2000) == 0xFFFF


def test_ramp_limits_rate_both_ways() -> None:
    logic = BaseLogic(0)
    assert logic.motor_command(0, 1000, -600, 1, 1) == CommandResult.APPLIED
    run(logic, 0, 100)
    assert logic.left_permille == 100 * RAMP_PERMILLE_PER_MS
    assert logic.right_permille == -100 * RAMP_PERMILLE_PER_MS
    assert logic.flags == FLAG_ARMED
    for t in range(100, 401, 50):
        logic.motor_command(t, 1000, -600, t, 1)
        run(logic, t + 1, t + 50)
    assert (logic.left_permille, logic.right_permille) == (1000, -600)
    logic.motor_command(450, -1000, 600, 1000, 1)
    run(logic, 451, 550)
    assert logic.left_permille == 1000 - 100 * RAMP_PERMILLE_PER_MS
    logic.motor_command(550, -1000, 600, 1001, 1)
    run(logic, 551, 800)
    assert logic.left_permille == 1000 - 350 * RAMP_PERMILLE_PER_MS < 0


def test_coarse_updates_ramp_the_same_as_every_millisecond() -> None:
    fine, coarse = BaseLogic(0), BaseLogic(0)
    for logic in (fine, coarse):
        logic.motor_command(0, 700, -300, 1, 1)
    run(fine, 0, 150)
    for t in range(0, 151, 50):  # the world steps at 20 Hz
        coarse.update(t)
    assert (fine.left_permille, fine.right_permille) == (coarse.left_permille, coarse.right_permille) == (600, -300)


def test_watchdog_neutral_exactly_at_timeout() -> None:
    logic = BaseLogic(0)
    logic.motor_command(1000, 500, 500, 7, 1)
    run(logic, 1000, 1000 + WATCHDOG_TIMEOUT_MS - 1)
    assert logic.left_permille == 500 and not logic.watchdog_tripped
    logic.update(1000 + WATCHDOG_TIMEOUT_MS)
    assert (logic.left_permille, logic.right_permille) == (0, 0)
    assert logic.watchdog_tripped and logic.watchdog_trips == 1
    assert not logic.flags & FLAG_ARMED
    run(logic, 1501, 5000)
    assert logic.watchdog_trips == 1
    assert logic.last_cmd_age_ms(5000) == 4000


def test_steady_commands_keep_outputs() -> None:
    logic = BaseLogic(0)
    seq = 0
    for t in range(10000):
        if t % 50 == 0:
            seq += 1
            assert logic.motor_command(t, 250, 750, seq, 1) == CommandResult.APPLIED
        logic.update(t)
    assert logic.watchdog_trips == 0
    assert (logic.left_permille, logic.right_permille) == (250, 750)


def test_resume_after_watchdog_accepts_any_seq_and_ramps_from_zero() -> None:
    logic = BaseLogic(0)
    logic.motor_command(0, 1000, 1000, 5000, 1)
    run(logic, 0, 600)
    assert logic.watchdog_tripped
    assert logic.motor_command(2000, 1000, 1000, 3, 1) == CommandResult.APPLIED
    assert not logic.watchdog_tripped
    run(logic, 2000, 2010)
    assert logic.left_permille == 10 * RAMP_PERMILLE_PER_MS


def test_kill_latch_holds_until_clear() -> None:
    logic = BaseLogic(0)
    logic.motor_command(0, 800, 800, 1, 1)
    run(logic, 0, 300)
    assert logic.left_permille > 0
    logic.kill(300, KILL_COMMAND)
    assert logic.left_permille == 0 and not logic.motor_enable and logic.kill_source == KILL_COMMAND
    seq = 1
    for t in range(301, 3000):
        if t % 50 == 0:
            seq += 1
            assert logic.motor_command(t, 900, 900, seq, 1) == CommandResult.HELD_KILLED
        logic.update(t)
        assert logic.left_permille == 0
    assert logic.flags & FLAG_KILLED and not logic.flags & FLAG_WATCHDOG_TRIPPED
    assert logic.clear_kill(3000)
    assert logic.motor_enable and logic.kill_source == KILL_NONE
    run(logic, 3000, 3100)
    assert logic.left_permille == 0
    assert logic.motor_command(3100, 400, 400, 1, 1) == CommandResult.APPLIED
    run(logic, 3100, 3300)
    assert logic.left_permille == 400


def test_estop_input_latches_and_blocks_clear() -> None:
    logic = BaseLogic(0)
    logic.motor_command(0, 500, 500, 1, 1)
    run(logic, 0, 200)
    logic.set_estop_input(200, True)
    assert logic.left_permille == 0 and logic.kill_source == KILL_ESTOP_INPUT
    assert logic.flags & FLAG_ESTOP_INPUT_ACTIVE
    assert not logic.clear_kill(210) and logic.killed
    logic.set_estop_input(220, False)
    assert logic.killed and not logic.flags & FLAG_ESTOP_INPUT_ACTIVE
    assert logic.clear_kill(230) and not logic.killed


def test_first_kill_source_is_kept() -> None:
    logic = BaseLogic(0)
    logic.kill(0, KILL_COMMAND)
    logic.set_estop_input(1, True)
    assert logic.kill_source == KILL_COMMAND


def test_validation_rejects_out_of_range_without_feeding_watchdog() -> None:
    logic = BaseLogic(0)
    assert logic.motor_command(0, 1001, 0, 1, 1) == CommandResult.OUT_OF_RANGE
    assert logic.motor_command(0, 0, -1001, 2, 1) == CommandResult.OUT_OF_RANGE
    assert logic.motor_command(0, 0, 0, 3, 2) == CommandResult.OUT_OF_RANGE
    assert logic.rejected_cmds == 3 and logic.watchdog_tripped
    assert logic.motor_command(0, 1000, -1000, 4, 1) == CommandResult.APPLIED
    for t in range(1, 601):
        if t % 50 == 0:
            logic.motor_command(t, 2000, 0, 4 + t, 1)
        logic.update(t)
    assert logic.watchdog_tripped and logic.watchdog_trips == 1


def test_sequence_numbers_newer_with_wraparound() -> None:
    logic = BaseLogic(0)
    assert logic.motor_command(0, 0, 0, 65534, 1) == CommandResult.APPLIED
    assert logic.motor_command(1, 0, 0, 65534, 1) == CommandResult.STALE_SEQ
    assert logic.motor_command(2, 0, 0, 65000, 1) == CommandResult.STALE_SEQ
    assert logic.motor_command(3, 0, 0, 65535, 1) == CommandResult.APPLIED
    assert logic.motor_command(4, 0, 0, 0, 1) == CommandResult.APPLIED
    assert logic.motor_command(5, 0, 0, 10, 1) == CommandResult.APPLIED
    assert logic.last_seq == 10 and logic.rejected_cmds == 2


def test_disarm_is_immediate_neutral() -> None:
    logic = BaseLogic(0)
    logic.motor_command(0, 1000, 1000, 1, 1)
    run(logic, 0, 400)
    assert logic.left_permille == 1000
    assert logic.motor_command(400, 1000, 1000, 2, 0) == CommandResult.APPLIED
    assert logic.left_permille == 0
    run(logic, 400, 450)
    assert logic.left_permille == 0 and not logic.flags & FLAG_ARMED and not logic.watchdog_tripped


def test_led_patterns() -> None:
    logic = BaseLogic(0)
    assert logic.led(0) == (False, False, False)
    logic.set_led_pattern(dialect.BASE_LED_PATTERN_AUTONOMOUS)
    assert logic.led(0) == (True, False, False)
    logic.set_led_pattern(dialect.BASE_LED_PATTERN_TELEOPERATED)
    assert logic.led(0) == (False, False, True)
    logic.set_led_pattern(dialect.BASE_LED_PATTERN_ARRIVED)
    assert [logic.led(t)[1] for t in (0, 499, 500, 1000)] == [True, True, False, True]
    logic.set_led_pattern(9)
    assert logic.led_pattern == dialect.BASE_LED_PATTERN_ARRIVED


# ---- BaseStandin on the wire ----


def companion_codec(src_system: int = BASE_SYSTEM_ID, src_component: int = COMPANION_COMPONENT_ID) -> Any:
    mav = dialect.MAVLink(None, srcSystem=src_system, srcComponent=src_component)
    mav.robust_parsing = True
    return mav


def motor_frame(
    left: int,
    right: int,
    seq: int,
    armed: int = 1,
    *,
    src_system: int = BASE_SYSTEM_ID,
    target_system: int = BASE_SYSTEM_ID,
    target_component: int = BASE_COMPONENT_ID,
) -> bytes:
    msg = dialect.MAVLink_base_motor_command_message(target_system, target_component, left, right, seq, armed)
    return bytes(msg.pack(companion_codec(src_system)))


def decode(data: bytes) -> list[Any]:
    msgs = companion_codec().parse_buffer(data) or []
    assert all(m.get_type() != "BAD_DATA" for m in msgs)
    return msgs


def drive(link: BaseLink, base: BaseStandin, t0_s: float, t1_s: float, step_s: float = 0.01) -> list[BaseStatus]:
    """Companion and base back to back: the link polls and the base ticks every step."""
    statuses: list[BaseStatus] = []
    n = round((t1_s - t0_s) / step_s)
    for i in range(n + 1):
        now = t0_s + i * step_s
        sent = link.poll(now)
        if sent:
            base.receive(sent, now)
        out = base.tick(now)
        statuses += [e for e in link.receive_data(out, now) if isinstance(e, BaseStatus)]
    return statuses


def test_heartbeat_1hz_and_status_10hz_from_the_base_address() -> None:
    base = BaseStandin(battery_mv=12340)
    base.set_measurements(12340, -150, 275)
    msgs = []
    for ms in range(3000):
        msgs += decode(base.tick(ms / 1000.0))
    beats = [m for m in msgs if m.get_type() == "HEARTBEAT"]
    statuses = [m for m in msgs if m.get_type() == "BASE_STATUS"]
    assert len(beats) == 3 and len(statuses) == 30
    assert [s.time_boot_ms for s in statuses] == list(range(0, 3000, 100))
    assert all((m.get_srcSystem(), m.get_srcComponent()) == (1, 158) for m in msgs)
    last = statuses[-1]
    assert (last.battery_mv, last.left_current_ca, last.right_current_ca) == (12340, -150, 275)
    assert last.firmware_version == FIRMWARE_VERSION and last.reset_cause == dialect.BASE_RESET_CAUSE_POWER_ON
    assert last.flags == FLAG_WATCHDOG_TRIPPED | dialect.BASE_STATUS_FLAGS_OUTPUTS_REPORTED
    assert last.last_cmd_age_ms == 0xFFFF
    hb = beats[-1]
    assert hb.type == dialect.MAV_TYPE_GENERIC and hb.autopilot == dialect.MAV_AUTOPILOT_INVALID
    assert hb.system_status == dialect.MAV_STATE_STANDBY and hb.custom_mode == FLAG_WATCHDOG_TRIPPED


def test_schedule_resynchronises_after_a_stall() -> None:
    base = BaseStandin()
    assert len(decode(base.tick(0.0))) == 2
    assert len(decode(base.tick(5.0))) == 2  # one of each, not a burst


def test_companion_link_drives_the_outputs_with_the_ramp() -> None:
    link, base = BaseLink(), BaseStandin()
    link.set_motors(800, -400)
    statuses = drive(link, base, 0.0, 0.1, step_s=0.001)
    # The first command arrived at t=0 and the outputs ramp at 4 per mille per ms.
    assert base.outputs_permille == (400, -400)
    drive(link, base, 0.101, 0.3, step_s=0.001)
    assert base.outputs == (0.8, -0.4)
    assert base.flags == FLAG_ARMED and base.motor_enable
    assert statuses[-1].armed and link.health(0.3).connected
    drive(link, base, 0.31, 1.05)
    hb = link.heartbeat
    assert hb is not None and hb.received_s == pytest.approx(1.0)
    assert hb.system_status == dialect.MAV_STATE_ACTIVE and hb.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED


def test_watchdog_goes_neutral_500_ms_after_the_last_command_and_resumes() -> None:
    link, base = BaseLink(), BaseStandin()
    link.set_motors(500, 500)
    drive(link, base, 0.0, 1.0, step_s=0.001)
    assert base.outputs_permille == (500, 500)
    neutral_age_ms = None
    for ms in range(1001, 2000):  # the companion goes silent
        base.tick(ms / 1000.0)
        if base.outputs_permille == (0, 0):
            neutral_age_ms = base.logic.last_cmd_age_ms(ms)
            break
    assert neutral_age_ms == WATCHDOG_TIMEOUT_MS  # not a millisecond early or late
    assert base.flags == FLAG_WATCHDOG_TRIPPED and base.logic.watchdog_trips == 1
    fresh = BaseLink()  # a restarted companion starts its seq again: accepted after a trip
    fresh.set_motors(300, 300)
    drive(fresh, base, 2.0, 2.2)
    assert base.outputs_permille == (300, 300) and base.logic.watchdog_trips == 1


def test_kill_latch_over_the_link_until_clear_is_confirmed() -> None:
    link, base = BaseLink(), BaseStandin()
    link.set_motors(600, 600)
    drive(link, base, 0.0, 0.5)
    assert base.outputs_permille == (600, 600)
    link.request_kill()
    statuses = drive(link, base, 0.51, 1.0)
    assert link.kill_pending is None  # confirmed by a status showing KILLED
    assert statuses[-1].killed and statuses[-1].kill_source == KILL_COMMAND
    assert base.outputs_permille == (0, 0) and not base.motor_enable
    drive(link, base, 1.01, 2.0)  # motor commands keep coming: held
    assert base.outputs_permille == (0, 0) and base.logic.last_seq == link.last_seq_sent
    hb = [m for m in decode(base.tick(3.0)) if m.get_type() == "HEARTBEAT"][0]
    assert hb.system_status == dialect.MAV_STATE_EMERGENCY
    link.request_clear_kill()
    statuses = drive(link, base, 3.01, 3.5)
    assert link.kill_pending is None and not statuses[-1].killed
    assert base.outputs_permille == (600, 600) and base.motor_enable


def test_estop_input_refuses_clear_until_released() -> None:
    link, base = BaseLink(), BaseStandin()
    link.set_motors(600, 600)
    drive(link, base, 0.0, 0.5)
    base.set_estop_input(True, 0.5)
    assert base.outputs_permille == (0, 0)
    link.request_clear_kill()
    statuses = drive(link, base, 0.51, 1.0)
    assert statuses[-1].killed and statuses[-1].estop_input_active
    assert statuses[-1].kill_source == KILL_ESTOP_INPUT and statuses[-1].rejected_cmds > 0
    assert link.kill_pending is False  # still asking
    base.set_estop_input(False)
    statuses = drive(link, base, 1.01, 1.5)
    assert not statuses[-1].killed and link.kill_pending is None
    assert base.outputs_permille == (600, 600)


def test_bad_crc_unknown_id_and_junk() -> None:
    base = BaseStandin()
    frame = bytearray(motor_frame(500, 500, 1))
    frame[-1] ^= 0xFF
    base.receive(bytes(frame), 0.0)
    base.tick(0.2)
    assert base.outputs_permille == (0, 0) and base.rx_errors == 1
    unknown = bytearray(motor_frame(500, 500, 2))
    unknown[7] = 0x55  # message id 51285: not in the dialect
    base.receive(bytes(unknown), 0.2)
    assert base.rx_errors == 2
    base.receive(b"\x00junk between frames\x01" + motor_frame(500, 500, 3), 0.3)
    base.tick(0.5)
    assert base.outputs_permille == (500, 500) and base.rx_errors == 2 and base.frames_ok == 1


@pytest.mark.parametrize(
    "kwargs",
    [
        {"src_system": 2},
        {"src_system": 255},
        {"target_system": 2},
        {"target_component": 1},
    ],
)
def test_foreign_frames_are_refused(kwargs: dict) -> None:
    base = BaseStandin()
    base.receive(motor_frame(500, 500, 1, **kwargs), 0.0)
    base.tick(0.2)
    assert base.outputs_permille == (0, 0) and base.logic.rejected_cmds == 1
    base.receive(motor_frame(500, 500, 1, target_component=0), 0.2)  # broadcast component is for us
    base.tick(0.3)
    assert base.outputs_permille == (400, 400)


def test_foreign_kill_and_own_status_are_refused() -> None:
    base = BaseStandin()
    kill = dialect.MAVLink_base_kill_message(BASE_SYSTEM_ID, 1)  # for another component
    base.receive(bytes(kill.pack(companion_codec())), 0.0)
    assert not base.logic.killed and base.logic.rejected_cmds == 1
    status = BaseStandin().tick(0.0)  # another base's frames echoed back
    base.receive(status, 0.1)
    assert base.logic.rejected_cmds == 2  # BASE_STATUS refused, HEARTBEAT ignored
    hb = dialect.MAVLink_heartbeat_message(dialect.MAV_TYPE_ONBOARD_CONTROLLER, 8, 0, 0, 4, 3)
    base.receive(bytes(hb.pack(companion_codec(7, 1))), 0.2)
    assert base.logic.rejected_cmds == 2


def test_stale_and_out_of_range_commands_over_the_wire() -> None:
    base = BaseStandin()
    base.receive(motor_frame(200, 200, 10), 0.0)
    base.receive(motor_frame(900, 900, 9), 0.01)  # older seq
    base.receive(motor_frame(1001, 0, 11), 0.02)  # out of range
    base.receive(motor_frame(0, 0, 12, armed=2), 0.03)
    base.tick(0.2)
    assert base.outputs_permille == (200, 200)
    assert base.logic.rejected_cmds == 3 and base.logic.last_seq == 10


def test_led_over_the_wire() -> None:
    link, base = BaseLink(), BaseStandin()
    link.set_led(LedPattern.ARRIVED)
    statuses = drive(link, base, 0.0, 0.3)
    assert statuses[-1].led_pattern == dialect.BASE_LED_PATTERN_ARRIVED
    assert base.led(0.2) == (False, True, False) and base.led(0.7) == (False, False, False)
    bad = dialect.MAVLink_base_led_message(BASE_SYSTEM_ID, BASE_COMPONENT_ID, 7)
    base.receive(bytes(bad.pack(companion_codec())), 0.4)
    assert base.logic.led_pattern == dialect.BASE_LED_PATTERN_ARRIVED and base.logic.rejected_cmds == 1


def test_byte_by_byte_is_the_same_as_whole_frames() -> None:
    whole, split = BaseStandin(), BaseStandin()
    data = b"".join(motor_frame(100 * i, -100 * i, i) for i in range(1, 6))
    whole.receive(data, 0.0)
    for i in range(len(data)):
        split.receive(data[i : i + 1], 0.0)
    for base in (whole, split):
        base.tick(0.2)
    assert whole.outputs_permille == split.outputs_permille == (500, -500)
    assert split.logic.last_seq == 5 and split.frames_ok == 5


def test_boot_time_offsets_time_boot_ms() -> None:
    base = BaseStandin(boot_s=10.0)
    statuses = [m for m in decode(base.tick(12.345)) if m.get_type() == "BASE_STATUS"]
    assert statuses[0].time_boot_ms == 2345
