"""The base firmware tested as itself: the compiled ATmega2560 ELF running in the simavr harness.

The harness client is :class:`sitl.harness.Harness` (the simulator's ``--base simavr`` uses the
same one). Each test starts its own harness (own pty and link name, so tests run in parallel) and talks real
MAVLink 2 to it with pymavlink's module generated from the dialect. Timing assertions use the
harness's simulated timestamps (``out``/``rx``/``estop`` lines) or the firmware's own
``time_boot_ms``, never wall-clock durations; wall-clock timeouts below only guard against hangs.
Harnesses run free (``--fast``) unless a test needs a steady command stream from this process.
"""

from __future__ import annotations

import re
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from companion.mavlink.base_dialect import (
    BASE_COMPONENT_ID,
    BASE_SYSTEM_ID,
    COMPANION_COMPONENT_ID,
    dialect,
)
from sitl.harness import UART_BYTE_TIME_US, FirmwarePaths, Harness

BYTE_TIME_US = UART_BYTE_TIME_US
FLAG_ARMED = dialect.BASE_STATUS_FLAGS_ARMED
FLAG_KILLED = dialect.BASE_STATUS_FLAGS_KILLED
FLAG_WATCHDOG = dialect.BASE_STATUS_FLAGS_WATCHDOG_TRIPPED
FLAG_ESTOP = dialect.BASE_STATUS_FLAGS_ESTOP_INPUT_ACTIVE
FLAG_REPORTED = dialect.BASE_STATUS_FLAGS_OUTPUTS_REPORTED  # every status of this firmware echoes its outputs


# ---------------------------------------------------------------------------------------------


def test_heartbeat_1hz_and_status_10hz_from_the_base(harness: Harness) -> None:
    harness.wait_status(lambda m: m.time_boot_ms >= 3000, "3 s of status")
    with harness._cond:
        msgs = list(harness.msgs)
    beats = [m for m in msgs if m.get_type() == "HEARTBEAT"]
    statuses = [m for m in msgs if m.get_type() == "BASE_STATUS"]
    assert beats, "no HEARTBEAT"
    for hb in beats:
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (BASE_SYSTEM_ID, BASE_COMPONENT_ID)
        assert hb.autopilot == dialect.MAV_AUTOPILOT_INVALID
        assert hb.type == dialect.MAV_TYPE_GENERIC
        assert hb.system_status == dialect.MAV_STATE_STANDBY  # no command yet: watchdog state
    # 10 Hz on the firmware's clock, no frame lost or late.
    gaps = {b.time_boot_ms - a.time_boot_ms for a, b in zip(statuses, statuses[1:], strict=False)}
    assert gaps == {100}, gaps
    # 1 Hz: heartbeats between the first and last status span (time_boot_ms) seconds, +-1.
    first, last = msgs.index(statuses[0]), msgs.index(statuses[-1])
    n_beats = sum(1 for m in msgs[first:last] if m.get_type() == "HEARTBEAT")
    span_s = (statuses[-1].time_boot_ms - statuses[0].time_boot_ms) / 1000
    assert abs(n_beats - span_s) <= 1, (n_beats, span_s)
    s = statuses[-1]
    assert s.firmware_version == 0x00010000
    assert s.flags == FLAG_WATCHDOG | FLAG_REPORTED and s.kill_source == 0
    assert abs(s.battery_mv - 12600) < 60, s.battery_mv
    assert abs(s.left_current_ca) < 20 and abs(s.right_current_ca) < 20
    assert s.reset_cause & dialect.BASE_RESET_CAUSE_WATCHDOG == 0


def test_motor_command_sets_pwm_duty_and_direction(harness: Harness) -> None:
    start = harness.n_outs()
    harness.motor(600, -350)
    o = harness.wait_out(lambda o: (o.left, o.right) == (600, -350), "outputs at the command", start)
    assert (o.lpwm, o.ldir, o.rpwm, o.rdir, o.en) == (600, 1, 350, 0, 1)
    # Ramp limit: no jump; 600 per mille takes 150 ms at 4 per mille per ms.
    first_move = harness.wait_out(lambda o: not o.neutral, "first movement", start)
    assert 140_000 <= o.t_us - first_move.t_us <= 160_000
    with harness._cond:
        ramp = [x for x in harness.outs[start:] if x.t_us <= o.t_us]
    assert all(abs(b.left - a.left) <= 8 for a, b in zip(ramp, ramp[1:], strict=False))
    status = harness.wait_status(lambda m: m.left_permille == 600, "status with applied outputs")
    assert status.right_permille == -350 and status.flags & FLAG_ARMED
    # Full scale forward and reverse map to 100 % duty.
    harness.motor(1000, -1000)
    o = harness.wait_out(lambda o: (o.left, o.right) == (1000, -1000), "full scale", start)
    assert (o.lpwm, o.rpwm) == (1000, 1000)


def test_watchdog_goes_neutral_500ms_after_last_valid_command(harness: Harness) -> None:
    start = harness.n_outs()
    for _ in range(5):
        harness.motor(400, 400)
        time.sleep(0.01)
    moving = harness.wait_out(lambda o: o.left == 400, "outputs at 400", start)
    stop = harness.wait_out(lambda o: o.neutral and o.t_us > moving.t_us, "watchdog neutral", start)
    with harness._cond:
        last_rx_us, last_rx_n = max(r for r in harness.rx if r[0] < stop.t_us)
    # The firmware takes the command when its last byte is in: the end of that rx chunk.
    cmd_done_us = last_rx_us + last_rx_n * BYTE_TIME_US
    delay_ms = (stop.t_us - cmd_done_us) / 1000
    print(f"watchdog: neutral {delay_ms:.1f} ms (simulated) after the last motor command")
    assert 480 <= delay_ms <= 520, delay_ms
    assert stop.en == 1  # a watchdog stop is not a kill
    s = harness.wait_status(lambda m: m.flags & FLAG_WATCHDOG, "watchdog flag")
    assert s.watchdog_trips == 1 and s.left_permille == 0 and not s.flags & FLAG_ARMED
    # Commands resume: outputs follow again (any seq is accepted after a trip).
    harness.motor(200, 200, seq=1)
    harness.wait_out(lambda o: o.left == 200, "resumed outputs", start)


def test_kill_latch_holds_against_motor_commands_until_clear(harness: Harness) -> None:
    start = harness.n_outs()
    harness.motor(500, 500)
    harness.wait_out(lambda o: o.left > 0, "movement", start)
    harness.kill()
    killed = harness.wait_out(lambda o: o.neutral and o.en == 0, "kill: neutral and enable off", start)
    after_kill = harness.n_outs()
    held_seq = 0
    for _ in range(8):
        held_seq = harness.motor(900, 900)
        time.sleep(0.02)
    s = harness.wait_status(lambda m: m.last_seq == held_seq, "status acknowledging the held commands")
    assert s.flags & FLAG_KILLED and s.kill_source == dialect.BASE_KILL_SOURCE_COMMAND
    assert s.left_permille == 0 and s.right_permille == 0
    with harness._cond:
        assert all(o.neutral and o.en == 0 for o in harness.outs[after_kill:]), harness.outs[after_kill:]
    harness.clear_kill()
    harness.wait_status(lambda m: not m.flags & FLAG_KILLED, "kill cleared")
    with harness._cond:
        assert all(o.neutral for o in harness.outs[after_kill:])  # clear alone does not move
    harness.motor(300, 300)
    moved = harness.wait_out(lambda o: o.left == 300 and o.en == 1, "movement after clear", after_kill)
    assert moved.t_us > killed.t_us


def test_hardware_estop_pin_latches_the_kill(harness_factory: Callable[..., Harness]) -> None:
    h = harness_factory("--estop-at", "1500")
    h.sync()
    start = h.n_outs()
    h.motor(700, 700)
    h.wait_out(lambda o: o.left > 0, "movement", start)

    # Keep the command stream going; the scheduled e-stop at 1.5 s must stop the motors at once.
    def estop_seen() -> bool:
        return bool(h.estops)

    while True:
        h.motor(700, 700)
        with h._cond:
            if estop_seen():
                break
        time.sleep(0.02)
    h.wait(estop_seen, "scheduled e-stop")
    estop_us, active = h.estops[0]
    assert active == 1 and estop_us == 1_500_000
    stop = h.wait_out(lambda o: o.neutral and o.en == 0 and o.t_us >= estop_us, "e-stop neutral", start)
    assert stop.t_us - estop_us <= 200, "the e-stop interrupt cuts the outputs within a sampling tick"
    s = h.wait_status(lambda m: m.flags & FLAG_ESTOP, "status with e-stop input")
    assert s.flags & FLAG_KILLED and s.kill_source == dialect.BASE_KILL_SOURCE_ESTOP_INPUT
    # Clear is refused while the input is held.
    h.clear_kill()
    seq = h.motor(400, 400)
    s = h.wait_status(lambda m: m.last_seq == seq, "held command")
    assert s.flags & FLAG_KILLED and s.left_permille == 0
    # Released, the latch still holds until cleared.
    h.command("estop 0")
    h.wait(lambda: len(h.estops) >= 2, "e-stop release")
    seq = h.motor(400, 400)
    s = h.wait_status(lambda m: m.last_seq == seq and not m.flags & FLAG_ESTOP, "released input")
    assert s.flags & FLAG_KILLED
    after = h.n_outs()
    h.clear_kill()
    h.wait_status(lambda m: not m.flags & FLAG_KILLED, "cleared")
    h.motor(250, 250)
    h.wait_out(lambda o: o.left == 250 and o.en == 1, "moving after clear", after)


def test_estop_pulse_latches_via_interrupt(harness: Harness) -> None:
    """A press shorter than a main-loop pass still latches: INT4 catches the edge."""
    harness.command("estop 1")
    harness.command("estop 0")
    harness.wait(lambda: len(harness.estops) >= 2, "e-stop pulse")
    s = harness.wait_status(lambda m: m.flags & FLAG_KILLED, "killed by the pulse")
    assert s.kill_source == dialect.BASE_KILL_SOURCE_ESTOP_INPUT


def test_bad_crc_and_wrong_system_frames_are_ignored(harness: Harness) -> None:
    start = harness.n_outs()
    good = dialect.MAVLink_base_motor_command_message(BASE_SYSTEM_ID, BASE_COMPONENT_ID, 800, 800, 100, 1)
    corrupted = bytearray(good.pack(harness.mav))
    corrupted[11] ^= 0x40  # payload bit flip, CRC left as it was
    harness.write_raw(bytes(corrupted))
    foreign = dialect.MAVLink(None, srcSystem=2, srcComponent=COMPANION_COMPONENT_ID)
    harness.write_raw(
        foreign.base_motor_command_encode(BASE_SYSTEM_ID, BASE_COMPONENT_ID, 800, 800, 101, 1).pack(foreign)
    )
    harness.write_raw(foreign.base_kill_encode(BASE_SYSTEM_ID, BASE_COMPONENT_ID).pack(foreign))
    harness.motor(800, 800, seq=102, target_system=2)
    harness.motor(800, 800, seq=103, target_component=1)
    s = harness.wait_status(lambda m: m.rx_errors >= 1 and m.rejected_cmds >= 4, "refusals counted")
    assert s.rx_errors == 1 and s.rejected_cmds == 4
    assert s.flags == FLAG_WATCHDOG | FLAG_REPORTED and s.last_cmd_age_ms == 0xFFFF  # nothing accepted, not killed
    with harness._cond:
        assert all(o.neutral and o.en == 1 for o in harness.outs[start:])
    harness.motor(120, 120, seq=104)
    harness.wait_out(lambda o: o.left == 120, "the next good frame still works", start)


def test_burst_of_commands_and_garbage_does_not_wedge_the_parser(harness: Harness) -> None:
    start = harness.n_outs()
    rng = __import__("random").Random(4)
    chunks: list[bytes] = []
    for seq in range(1, 301):
        frame = harness.mav.base_motor_command_encode(BASE_SYSTEM_ID, BASE_COMPONENT_ID, 50, 50, seq, 1).pack(
            harness.mav
        )
        chunks.append(frame)
        if seq % 25 == 0:
            chunks.append(bytes(rng.randrange(256) for _ in range(rng.randrange(5, 60))))
            chunks.append(frame[: len(frame) // 2])  # truncated frame
    # A truncated frame swallows the start of whatever follows it (MAVLink parsers do not rewind),
    # so the burst ends as a companion's stream would: the same command repeated with new seqs.
    for seq in (1000, 1001, 1002):
        chunks.append(
            harness.mav.base_motor_command_encode(BASE_SYSTEM_ID, BASE_COMPONENT_ID, -333, 444, seq, 1).pack(
                harness.mav
            )
        )
    burst = b"".join(chunks)
    harness.write_raw(burst)
    s = harness.wait_status(lambda m: m.last_seq == 1002, "the commands after the burst")
    assert s.rx_errors >= 1
    o = harness.wait_out(lambda o: (o.left, o.right) == (-333, 444), "outputs of the final command", start)
    assert (o.ldir, o.rdir) == (0, 1)
    with harness._cond:
        fed = sum(n for t, n in harness.rx)
    assert fed >= len(burst)  # the harness delivered every byte; the firmware kept up
    # Most of the burst's valid frames were accepted (seq strictly increasing), none wedged it.
    s2 = harness.wait_status(lambda m: m.time_boot_ms > s.time_boot_ms + 200, "status after the burst")
    assert s2.rejected_cmds < 30


def test_status_light_patterns(harness: Harness) -> None:
    start = harness.n_outs()
    harness.send(dialect.MAVLink_base_led_message(BASE_SYSTEM_ID, BASE_COMPONENT_ID, 1))
    harness.wait_out(lambda o: o.led == "100", "red: autonomous", start)
    harness.send(dialect.MAVLink_base_led_message(BASE_SYSTEM_ID, BASE_COMPONENT_ID, 2))
    harness.wait_out(lambda o: o.led == "001", "blue: teleoperated", start)
    mark = harness.n_outs()
    harness.send(dialect.MAVLink_base_led_message(BASE_SYSTEM_ID, BASE_COMPONENT_ID, 3))
    on1 = harness.wait_out(lambda o: o.led == "010", "green on", mark)
    off = harness.wait_out(lambda o: o.led == "000" and o.t_us > on1.t_us, "green off", mark)
    on2 = harness.wait_out(lambda o: o.led == "010" and o.t_us > off.t_us, "green on again", mark)
    assert abs((on2.t_us - off.t_us) - 500_000) <= 2_000  # 1 Hz flashing
    s = harness.wait_status(lambda m: m.led_pattern == 3, "status led pattern")
    assert s.led_pattern == dialect.BASE_LED_PATTERN_ARRIVED


def test_battery_and_current_readings(harness: Harness) -> None:
    harness.command("adc 1 2900")  # left sensor +400 mV: +10 A at 40 mV/A
    harness.command("adc 2 2100")  # right sensor -400 mV: -10 A
    harness.command("adc 0 2000")  # battery pin 2.0 V through the 5.7:1 divider: 11.4 V
    s = harness.wait_status(lambda m: m.left_current_ca > 500, "current reading")
    s = harness.wait_status(lambda m: m.time_boot_ms > s.time_boot_ms + 200, "a later status")
    assert abs(s.left_current_ca - 1000) <= 20, s.left_current_ca
    assert abs(s.right_current_ca + 1000) <= 20, s.right_current_ca
    assert abs(s.battery_mv - 11400) <= 40, s.battery_mv


def _symbol_address(elf: Path, name: str) -> int:
    out = subprocess.run(["avr-nm", str(elf)], capture_output=True, text=True, check=True).stdout
    match = re.search(rf"^([0-9a-f]+) \w {re.escape(name)}$", out, re.MULTILINE)
    assert match, f"{name} not in {elf.name}"
    return int(match.group(1), 16)


def test_hardware_watchdog_resets_a_hung_main_loop(harness: Harness, build: FirmwarePaths) -> None:
    """Hang the CPU in avr-libc's `_exit` (cli; rjmp .): the AVR watchdog (250 ms) must reset it."""
    start = harness.n_outs()
    harness.motor(300, 300)
    harness.wait_out(lambda o: o.left > 0, "movement", start)
    harness.command(f"jump {_symbol_address(build.elf, '_exit'):#x}")
    harness.wait(lambda: bool(harness.events["reset"]), "watchdog reset")
    jump_us = int(harness.events["jump"][0]["t_us"])
    reset_us = int(harness.events["reset"][0]["t_us"])
    assert 200_000 <= reset_us - jump_us <= 300_000, reset_us - jump_us
    after = harness.wait_out(lambda o: o.t_us >= reset_us, "pins after the reset", start)
    assert after.neutral and after.en == 0  # pins are inputs after a reset: fit pull-downs
    s = harness.wait_status(lambda m: m.reset_cause & dialect.BASE_RESET_CAUSE_WATCHDOG, "status after reboot")
    assert s.flags == FLAG_WATCHDOG | FLAG_REPORTED and s.kill_source == 0  # boots neutral, not killed, e-stop released
    assert s.time_boot_ms < 1000
    harness.motor(150, 150, seq=1)
    harness.wait_out(lambda o: o.left == 150 and o.t_us > reset_us, "commands work again", start)


def _lockstep_script(h: Harness) -> list[int]:
    """Drive a lockstep harness through a fixed script; returns the stop times."""
    stops = [h.run_until(100_000)]
    h.motor(300, -300)  # queued: enters the UART at the start of the next run, t = 100 ms
    for t_ms in range(150, 1301, 50):
        stops.append(h.run_until(t_ms * 1000))
    return stops


def test_lockstep_steps_on_request_and_is_deterministic(build: FirmwarePaths) -> None:
    runs = []
    for _ in range(2):
        with Harness(build, None, lockstep=True) as h:
            assert h.now_us == 0 and h.latest_out is not None
            stops = _lockstep_script(h)
            assert stops == [100_000] + [t * 1000 for t in range(150, 1301, 50)]  # stops are exact
            runs.append((list(h.outs), list(h.tx), list(h.rx), [m.get_type() for m in h.msgs]))
            statuses = [m for m in h.msgs if m.get_type() == "BASE_STATUS"]
            # The firmware's own clock agrees with the stops: a status every 100 ms of millis().
            assert statuses[-1].time_boot_ms // 100 == 12
            # Injected at 100 ms: the command's bytes enter the UART then, the ramp follows.
            moving = next(o for o in h.outs if o.left != 0)
            assert 100_000 < moving.t_us < 105_000, moving
            at_cmd = next(o for o in h.outs if (o.left, o.right) == (300, -300))
            assert 170_000 < at_cmd.t_us < 180_000, at_cmd  # 300 per mille at 4 per ms: 75 ms
            stop = next(o for o in h.outs if o.t_us > at_cmd.t_us and o.neutral)
            assert 598_000 <= stop.t_us <= 606_000, stop  # watchdog: 500 ms after the last byte
            h.command("run 20.5")  # relative to the last stop, fractional milliseconds
            h.wait(lambda: h.now_us == 1_320_500, "the run command's stop")
    assert runs[0] == runs[1], "lockstep runs with the same input differ"


def _outputs(h: Harness, servos: tuple[int, int, int], relays: int) -> None:
    h.send(dialect.MAVLink_base_outputs_message(BASE_SYSTEM_ID, BASE_COMPONENT_ID, list(servos), relays))


def _run_commanded(h: Harness, until_ms: int) -> Any:
    """Lockstep: a disarmed motor command every 50 ms (the watchdog stays fed) up to ``until_ms``; the last
    BASE_STATUS sent by then."""
    for t_ms in range(h.now_us // 1000 + 50, until_ms + 1, 50):
        h.motor(0, 0, armed=0)
        h.run_until(t_ms * 1000)
    return [m for m in h.msgs if m.get_type() == "BASE_STATUS"][-1]


def _pins(h: Harness) -> tuple[tuple[int, int, int], int]:
    out = h.latest_out
    assert out is not None
    return out.servo_us, sum(1 << i for i, c in enumerate(out.relay) if c == "1")


def test_status_echoes_the_outputs_the_pins_show_and_all_off_after_a_kill(build: FirmwarePaths) -> None:
    """BASE_STATUS's extension fields are what the Timer 5 registers and relay pins show: after a BASE_OUTPUTS,
    after one it refuses (out of range), after a kill (all off) and after one it refuses while killed."""
    with Harness(build, None, lockstep=True) as h:
        h.run_until(100_000)
        h.motor(0, 0, armed=0)  # the watchdog is tripped until a first command: outputs would be refused
        _outputs(h, (1250, 0, 1900), 0b0101)
        s = _run_commanded(h, 400)
        assert _pins(h) == ((1250, 0, 1900), 0b0101)
        assert s.flags & FLAG_REPORTED and not s.flags & FLAG_KILLED
        assert (tuple(s.servo_pwm_us), s.relay_mask) == ((1250, 0, 1900), 0b0101)
        _outputs(h, (2600, 0, 0), 0b0001)  # a pulse the base does not make: refused whole
        s = _run_commanded(h, 700)
        assert (tuple(s.servo_pwm_us), s.relay_mask) == ((1250, 0, 1900), 0b0101) == _pins(h)
        assert s.rejected_cmds == 1
        h.kill()
        s = _run_commanded(h, 1000)
        assert s.flags & FLAG_KILLED and s.flags & FLAG_REPORTED
        assert (tuple(s.servo_pwm_us), s.relay_mask) == ((0, 0, 0), 0) == _pins(h)
        _outputs(h, (1500, 1500, 1500), 0b1111)  # anything on while killed: refused, the echo stays off
        s = _run_commanded(h, 1300)
        assert (tuple(s.servo_pwm_us), s.relay_mask) == ((0, 0, 0), 0) == _pins(h)
        assert s.rejected_cmds == 2
