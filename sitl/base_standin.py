"""The Python stand-in for the Arduino base (``--base sim``): the firmware's dialect and behaviour.

This module owns the simulated base. It is a line-by-line port of the firmware's decisions so
that SITL without simavr behaves as the real board does; when the two differ, the firmware
(``firmware/base_logic.cpp``, ``firmware/base_proto.cpp``) is right and this file is fixed.

* ``BaseLogic`` is ``base_logic.cpp``: command validation (|value| <= 1000, armed 0/1, a seq newer
  than the last accepted one with 16-bit wrap-around; any seq after boot, a watchdog trip or a
  clear-kill), the kill latch (command or e-stop input; held until clear-kill, which is refused
  while the input is asserted; outputs neutral after a clear until the next command), the
  500 ms watchdog (neutral at once, counted), the ramp (4 per mille per ms, neutral at once
  for kill, watchdog and disarm), the status light, the auxiliary servo and relay outputs (BASE_OUTPUTS: off on a
  kill and a watchdog trip, nothing on while killed or tripped). Integer milliseconds, as ``millis()``.
* ``BaseStandin`` is ``base_proto.cpp`` plus the sketch's loop: MAVLink 2 frames in through the
  generated pymavlink dialect (bad CRC and unknown ids counted in ``rx_errors``; frames from
  another system or for another component refused and counted in ``rejected_cmds``), HEARTBEAT
  at 1 Hz and BASE_STATUS at 10 Hz out on a fixed grid, from system 1 component 158, its extension fields
  echoing the servo and relay outputs applied (BASE_STATUS_FLAGS_OUTPUTS_REPORTED set).

Sans-IO: ``receive(data, now_s)`` takes the bytes the companion sent, ``tick(now_s)`` advances the
logic and returns the bytes the base sends, ``outputs`` is the applied (left, right) duty in
[-1, 1] for the physics. Not modelled: the board resetting when the serial port is opened (DTR),
ADC noise, the AVR hardware watchdog.
"""

from __future__ import annotations

from typing import Any

from companion.mavlink.base_dialect import BASE_COMPONENT_ID, BASE_SYSTEM_ID, dialect
from companion.mavlink.fastparse import fast_pack, fast_parser

_FastMAVLink = fast_parser(dialect)  # pymavlink's codec with a fast path for whole frames

__all__ = [
    "FIRMWARE_VERSION",
    "BaseLogic",
    "BaseStandin",
    "CommandResult",
]

# The same numbers as firmware/base_logic.h and base_proto.h.
FIRMWARE_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | 0  # 0.1.0, dev
OUTPUT_MAX_PERMILLE = 1000
WATCHDOG_TIMEOUT_MS = 500
RAMP_PERMILLE_PER_MS = 4  # 0 -> full in 250 ms
LED_FLASH_HALF_PERIOD_MS = 500
HEARTBEAT_PERIOD_MS = 1000
STATUS_PERIOD_MS = 100
MAX_RAMP_DT_MS = 1000

FLAG_ARMED = dialect.BASE_STATUS_FLAGS_ARMED
FLAG_KILLED = dialect.BASE_STATUS_FLAGS_KILLED
FLAG_WATCHDOG_TRIPPED = dialect.BASE_STATUS_FLAGS_WATCHDOG_TRIPPED
FLAG_ESTOP_INPUT_ACTIVE = dialect.BASE_STATUS_FLAGS_ESTOP_INPUT_ACTIVE
FLAG_OUTPUTS_REPORTED = dialect.BASE_STATUS_FLAGS_OUTPUTS_REPORTED  # set in every BASE_STATUS, not in flags
KILL_NONE = dialect.BASE_KILL_SOURCE_NONE
KILL_COMMAND = dialect.BASE_KILL_SOURCE_COMMAND
KILL_ESTOP_INPUT = dialect.BASE_KILL_SOURCE_ESTOP_INPUT
LED_OFF = dialect.BASE_LED_PATTERN_OFF
LED_AUTONOMOUS = dialect.BASE_LED_PATTERN_AUTONOMOUS
LED_TELEOPERATED = dialect.BASE_LED_PATTERN_TELEOPERATED
LED_ARRIVED = dialect.BASE_LED_PATTERN_ARRIVED

_U16 = 0xFFFF
_U32 = 0xFFFFFFFF
SERVO_COUNT = 3  # BASE_OUTPUTS (firmware/base_logic.h)
RELAY_COUNT = 4
SERVO_PWM_MIN_US = 500
SERVO_PWM_MAX_US = 2500


class CommandResult:
    """What ``BaseLogic.motor_command`` did (the firmware's CommandResult)."""

    APPLIED = 0
    HELD_KILLED = 1
    OUT_OF_RANGE = 2
    STALE_SEQ = 3


def _count(value: int) -> int:
    return value + 1 if value != _U16 else value


def _step_toward(current: int, target: int, max_step: int) -> int:
    diff = target - current
    if diff > max_step:
        diff = max_step
    elif diff < -max_step:
        diff = -max_step
    return current + diff


class BaseLogic:
    """The base's safety and output logic (``firmware/base_logic.cpp``), fed with integer ms."""

    def __init__(self, now_ms: int = 0) -> None:
        self.reset(now_ms)

    def reset(self, now_ms: int) -> None:
        """Power-on state: not killed, no command yet (watchdog tripped), outputs neutral."""
        self.left_permille = 0
        self.right_permille = 0
        self._left_target = 0
        self._right_target = 0
        self._armed = False
        self.killed = False
        self.kill_source = KILL_NONE
        self.estop_active = False
        self.watchdog_tripped = True
        self._have_command = False
        self._accept_any_seq = True
        self.last_seq = 0
        self._last_cmd_ms = now_ms
        self._last_update_ms = now_ms
        self.watchdog_trips = 0
        self.rejected_cmds = 0
        self.led_pattern = LED_OFF
        self._outputs_off()

    def _outputs_off(self) -> None:
        self.servo_pwm_us: tuple[int, ...] = (0,) * SERVO_COUNT
        self.relay_mask = 0

    def set_outputs(self, servo_pwm_us: tuple[int, ...], relay_mask: int) -> bool:
        """BASE_OUTPUTS as a whole: False (refused, counted) for a bad pulse width or relay bit, or anything on
        while killed or with the watchdog tripped."""
        bad_pwm = any(us != 0 and not SERVO_PWM_MIN_US <= us <= SERVO_PWM_MAX_US for us in servo_pwm_us)
        any_on = relay_mask != 0 or any(us != 0 for us in servo_pwm_us)
        if bad_pwm or relay_mask >> RELAY_COUNT or (any_on and (self.killed or self.watchdog_tripped)):
            self.rejected_cmds = _count(self.rejected_cmds)
            return False
        self.servo_pwm_us = tuple(servo_pwm_us)
        self.relay_mask = relay_mask
        return True

    def _go_neutral(self) -> None:
        self.left_permille = self.right_permille = 0
        self._left_target = self._right_target = 0
        self._armed = False

    def motor_command(self, now_ms: int, left_permille: int, right_permille: int, seq: int, armed: int) -> int:
        """Validate and apply one BASE_MOTOR_COMMAND; returns a ``CommandResult``."""
        if (
            not -OUTPUT_MAX_PERMILLE <= left_permille <= OUTPUT_MAX_PERMILLE
            or not -OUTPUT_MAX_PERMILLE <= right_permille <= OUTPUT_MAX_PERMILLE
            or armed > 1
        ):
            self.rejected_cmds = _count(self.rejected_cmds)
            return CommandResult.OUT_OF_RANGE
        seq &= _U16
        if not self._accept_any_seq:
            delta = (seq - self.last_seq) & _U16  # int16 of the difference must be > 0
            if delta == 0 or delta >= 0x8000:
                self.rejected_cmds = _count(self.rejected_cmds)
                return CommandResult.STALE_SEQ
        self._accept_any_seq = False
        self._have_command = True
        self.watchdog_tripped = False
        self.last_seq = seq
        self._last_cmd_ms = now_ms
        if self.killed:
            return CommandResult.HELD_KILLED
        if not armed:
            self._go_neutral()
            return CommandResult.APPLIED
        if not self._armed:
            self._last_update_ms = now_ms  # (re)arming: the ramp starts now
        self._armed = True
        self._left_target = left_permille
        self._right_target = right_permille
        return CommandResult.APPLIED

    def kill(self, now_ms: int, source: int) -> None:
        if not self.killed:
            self.killed = True
            self.kill_source = source
        self._go_neutral()
        self._outputs_off()

    def clear_kill(self, now_ms: int) -> bool:
        """Clear the latch; False (still killed) while the e-stop input is asserted."""
        if self.estop_active:
            return False
        self.killed = False
        self.kill_source = KILL_NONE
        self._go_neutral()
        self._accept_any_seq = True
        return True

    def set_estop_input(self, now_ms: int, active: bool) -> None:
        self.estop_active = active
        if active:
            self.kill(now_ms, KILL_ESTOP_INPUT)

    def set_led_pattern(self, pattern: int) -> None:
        if 0 <= pattern <= LED_ARRIVED:
            self.led_pattern = pattern

    def update(self, now_ms: int) -> None:
        """Advance the watchdog and the ramp to ``now_ms``."""
        if self._have_command and not self.watchdog_tripped and now_ms - self._last_cmd_ms >= WATCHDOG_TIMEOUT_MS:
            self.watchdog_tripped = True
            self._accept_any_seq = True
            self.watchdog_trips = _count(self.watchdog_trips)
            self._go_neutral()
            self._outputs_off()
        last_ms = self._last_update_ms
        dt_ms = now_ms - last_ms if now_ms > last_ms else 0  # millis() never runs backwards
        if now_ms > last_ms:
            self._last_update_ms = now_ms
        if self.killed or self.watchdog_tripped or not self._armed:
            self._go_neutral()
            return
        max_step = min(dt_ms, MAX_RAMP_DT_MS) * RAMP_PERMILLE_PER_MS
        self.left_permille = _step_toward(self.left_permille, self._left_target, max_step)
        self.right_permille = _step_toward(self.right_permille, self._right_target, max_step)

    @property
    def motor_enable(self) -> bool:
        return not self.killed

    @property
    def flags(self) -> int:
        f = 0
        if self._armed and not self.killed and not self.watchdog_tripped:
            f |= FLAG_ARMED
        if self.killed:
            f |= FLAG_KILLED
        if self.watchdog_tripped:
            f |= FLAG_WATCHDOG_TRIPPED
        if self.estop_active:
            f |= FLAG_ESTOP_INPUT_ACTIVE
        return f

    def last_cmd_age_ms(self, now_ms: int) -> int:
        if not self._have_command:
            return _U16
        return min(_U16, max(0, now_ms - self._last_cmd_ms))

    def led(self, now_ms: int) -> tuple[bool, bool, bool]:
        """(red, green, blue) lights at ``now_ms``."""
        pattern = self.led_pattern
        if pattern == LED_AUTONOMOUS:
            return True, False, False
        if pattern == LED_TELEOPERATED:
            return False, False, True
        if pattern == LED_ARRIVED:
            return False, (now_ms // LED_FLASH_HALF_PERIOD_MS) % 2 == 0, False
        return False, False, False


class BaseStandin:
    """The simulated base on its serial line: bytes in, bytes out, motor outputs for the physics.

    :param boot_s: the simulation time at which the base powered on (``time_boot_ms`` is 0 there).
    :param battery_mv: battery voltage reported (see ``set_measurements``).
    :param reset_cause: BASE_RESET_CAUSE bits reported (power-on by default).
    """

    def __init__(
        self,
        *,
        boot_s: float = 0.0,
        battery_mv: int = 12600,
        reset_cause: int = dialect.BASE_RESET_CAUSE_POWER_ON,
        system_id: int = BASE_SYSTEM_ID,
        component_id: int = BASE_COMPONENT_ID,
    ) -> None:
        self.boot_s = boot_s
        self.system_id = system_id
        self.component_id = component_id
        self.reset_cause = reset_cause
        self.logic = BaseLogic(0)
        self._mav = _FastMAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._mav.robust_parsing = True
        self._schedule_started = False
        self._next_heartbeat_ms = 0
        self._next_status_ms = 0
        self._estop_input = False
        self.battery_mv = battery_mv
        self.left_current_ca = 0
        self.right_current_ca = 0
        self.rx_errors = 0
        self.frames_ok = 0
        self.now_ms = 0

    # ---- time ----
    def _ms(self, now_s: float) -> int:
        """``millis()`` at ``now_s``: whole milliseconds since boot (uint32 in the firmware)."""
        ms = int((now_s - self.boot_s) * 1000.0 + 1e-6)
        return ms if ms > 0 else 0

    # ---- inputs ----
    def receive(self, data: bytes, now_s: float) -> None:
        """Bytes from the companion, arriving at ``now_s``; complete frames are acted on at once."""
        now_ms = self._ms(now_s)
        self.now_ms = now_ms
        logic = self.logic
        logic.set_estop_input(now_ms, self._estop_input)
        logic.update(now_ms)  # the firmware's loop has run up to now before these bytes
        for msg in self._mav.parse_buffer(data) or []:
            self._dispatch(msg, now_ms)

    def _for_us(self, msg: Any) -> bool:
        return (
            msg.get_srcSystem() == self.system_id
            and msg.target_system == self.system_id
            and msg.target_component in (self.component_id, 0)
        )

    def _dispatch(self, msg: Any, now_ms: int) -> None:
        kind = msg.get_type()
        logic = self.logic
        if kind == "BAD_DATA":
            if msg.reason != "Bad prefix":  # bytes between frames: the C parser skips them silently
                self.rx_errors = _count(self.rx_errors)
            return
        if kind.startswith("UNKNOWN_"):  # an id the dialect lacks: the C parser fails its CRC
            self.rx_errors = _count(self.rx_errors)
            return
        self.frames_ok = _count(self.frames_ok)
        if kind == "HEARTBEAT":
            return
        if kind == "BASE_MOTOR_COMMAND":
            if not self._for_us(msg):
                logic.rejected_cmds = _count(logic.rejected_cmds)
                return
            logic.motor_command(now_ms, msg.left_permille, msg.right_permille, msg.seq, msg.armed)
        elif kind == "BASE_KILL":
            if not self._for_us(msg):
                logic.rejected_cmds = _count(logic.rejected_cmds)
                return
            logic.kill(now_ms, KILL_COMMAND)
        elif kind == "BASE_CLEAR_KILL":
            if not self._for_us(msg) or not logic.clear_kill(now_ms):
                logic.rejected_cmds = _count(logic.rejected_cmds)
        elif kind == "BASE_LED":
            if not self._for_us(msg) or msg.pattern > LED_ARRIVED:
                logic.rejected_cmds = _count(logic.rejected_cmds)
                return
            logic.set_led_pattern(msg.pattern)
        elif kind == "BASE_OUTPUTS":
            if not self._for_us(msg):
                logic.rejected_cmds = _count(logic.rejected_cmds)
                return
            logic.set_outputs(tuple(msg.servo_pwm_us), msg.relay_mask)  # counts its own refusals
        else:  # known to the dialect but not for the base (its own BASE_STATUS, say)
            logic.rejected_cmds = _count(logic.rejected_cmds)

    def set_estop_input(self, active: bool, now_s: float | None = None) -> None:
        """Level of the hardware e-stop input (True: asserted, pin low); latches the kill."""
        self._estop_input = bool(active)
        if active:
            self.logic.set_estop_input(self._ms(now_s) if now_s is not None else self.now_ms, True)

    def set_measurements(self, battery_mv: int, left_current_ca: int, right_current_ca: int) -> None:
        """What the ADC reads: battery voltage and per-motor currents (signed, 0.01 A)."""
        self.battery_mv = max(0, min(_U16, int(battery_mv)))
        self.left_current_ca = max(-32767, min(32767, int(left_current_ca)))
        self.right_current_ca = max(-32767, min(32767, int(right_current_ca)))

    # ---- outputs ----
    def tick(self, now_s: float) -> bytes:
        """Advance to ``now_s`` (watchdog, ramp) and return the frames due (heartbeat, status)."""
        now_ms = self._ms(now_s)
        self.now_ms = now_ms
        logic = self.logic
        logic.set_estop_input(now_ms, self._estop_input)
        logic.update(now_ms)
        if not self._schedule_started:
            self._schedule_started = True
            self._next_heartbeat_ms = now_ms
            self._next_status_ms = now_ms
        out = b""
        if now_ms >= self._next_heartbeat_ms:
            self._next_heartbeat_ms = _next_due(self._next_heartbeat_ms, HEARTBEAT_PERIOD_MS, now_ms)
            out += self._heartbeat()
        if now_ms >= self._next_status_ms:
            self._next_status_ms = _next_due(self._next_status_ms, STATUS_PERIOD_MS, now_ms)
            out += self._status(now_ms)
        return out

    def _heartbeat(self) -> bytes:
        flags = self.logic.flags
        base_mode = dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if flags & FLAG_ARMED:
            base_mode |= dialect.MAV_MODE_FLAG_SAFETY_ARMED
        state = dialect.MAV_STATE_ACTIVE
        if flags & FLAG_KILLED:
            state = dialect.MAV_STATE_EMERGENCY
        elif flags & FLAG_WATCHDOG_TRIPPED:
            state = dialect.MAV_STATE_STANDBY
        msg = dialect.MAVLink_heartbeat_message(
            dialect.MAV_TYPE_GENERIC, dialect.MAV_AUTOPILOT_INVALID, base_mode, flags, state, 3
        )
        return fast_pack(self._mav, msg)

    def _status(self, now_ms: int) -> bytes:
        logic = self.logic
        msg = dialect.MAVLink_base_status_message(
            now_ms & _U32,
            FIRMWARE_VERSION,
            logic.flags | FLAG_OUTPUTS_REPORTED,
            logic.kill_source,
            logic.left_permille,
            logic.right_permille,
            self.battery_mv,
            self.left_current_ca,
            self.right_current_ca,
            logic.watchdog_trips,
            logic.last_seq,
            logic.last_cmd_age_ms(now_ms),
            self.rx_errors,
            logic.rejected_cmds,
            logic.led_pattern,
            self.reset_cause,
            list(logic.servo_pwm_us),  # the extension fields: the auxiliary outputs applied
            logic.relay_mask,
        )
        return fast_pack(self._mav, msg)

    @property
    def outputs(self) -> tuple[float, float]:
        """Applied (left, right) duty in [-1, 1] (after ramp, watchdog, disarm and kill)."""
        logic = self.logic
        return logic.left_permille / 1000.0, logic.right_permille / 1000.0

    @property
    def outputs_permille(self) -> tuple[int, int]:
        return self.logic.left_permille, self.logic.right_permille

    @property
    def motor_enable(self) -> bool:
        return self.logic.motor_enable

    @property
    def flags(self) -> int:
        return self.logic.flags

    def led(self, now_s: float) -> tuple[bool, bool, bool]:
        """(red, green, blue) status lights at ``now_s``."""
        return self.logic.led(self._ms(now_s))

    @property
    def aux_outputs(self) -> tuple[tuple[int, ...], int]:
        """(servo pulse widths in us, 0: no pulses; relay bit mask) the pins show now."""
        return self.logic.servo_pwm_us, self.logic.relay_mask


def _next_due(deadline_ms: int, period_ms: int, now_ms: int) -> int:
    """The next deadline on a fixed grid; after a stall, resynchronise instead of bursting."""
    deadline_ms += period_ms
    if now_ms >= deadline_ms:
        deadline_ms = now_ms + period_ms
    return deadline_ms
