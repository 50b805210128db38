"""The companion's link to the base (the Arduino motor controller): a sans-IO core and a serial driver.

:class:`BaseLink` owns the protocol: it is fed received bytes and the time, and says which bytes to
send. It sends BASE_MOTOR_COMMAND at a fixed rate (25 Hz by default, never below 20 Hz, well inside
the base's 500 ms watchdog) with a sequence number, neutral and disarmed until told otherwise;
repeats BASE_KILL / BASE_CLEAR_KILL until BASE_STATUS confirms them; sends BASE_LED and BASE_OUTPUTS
(the auxiliary servos and relays) on change and once a second; sends its own HEARTBEAT at 1 Hz.
:meth:`BaseLink.send_now` sends the kill and the command at once, off the grid (a kill on receipt of
the E-stop, the neutral command at shutdown).
It decodes BASE_STATUS (with the servo and relay outputs the base applied, when it reports them) and
HEARTBEAT from the base and reports link health (age of the last status, connected). No sockets, threads or sleeps here.

:class:`SerialBaseDriver` is the thin IO part: it moves bytes between a pyserial port and a
:class:`BaseLink`, and reopens the port when the device goes away and comes back (USB unplugged,
Arduino reset, simulator restarted).

The dialect and the link's addresses live in :mod:`companion.mavlink.base_dialect`.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Any

import serial

from companion.clock import Clock, MonotonicClock
from companion.mavlink.base_dialect import (
    BASE_BAUD,
    BASE_COMPONENT_ID,
    BASE_SYSTEM_ID,
    COMPANION_COMPONENT_ID,
    MOTOR_PERMILLE_MAX,
    WATCHDOG_TIMEOUT_S,
    dialect,
)
from companion.mavlink.fastparse import fast_pack, fast_parser
from companion.safety import BaseKillSource

__all__ = [
    "BaseHeartbeat",
    "BaseLink",
    "BasePortEvent",
    "BaseStatus",
    "LedPattern",
    "LinkHealth",
    "MotorCommand",
    "SerialBaseDriver",
]

_FastMAVLink = fast_parser(dialect)  # pymavlink's codec with a fast path for whole frames
MIN_SEND_RATE_HZ = 20.0
DEFAULT_SEND_RATE_HZ = 25.0
DEFAULT_STATUS_TIMEOUT_S = 0.5
HEARTBEAT_PERIOD_S = 1.0
LED_REFRESH_PERIOD_S = 1.0
OUTPUTS_REFRESH_PERIOD_S = 1.0
SERVO_OUTPUT_COUNT = 3  # BASE_OUTPUTS.servo_pwm_us
RELAY_OUTPUT_COUNT = 4  # BASE_OUTPUTS.relay_mask bits
SERVO_PULSE_MIN_US, SERVO_PULSE_MAX_US = 500, 2500  # what the base accepts besides 0 (no pulses)


class BasePortEvent(Enum):
    """What happened to the base's serial port itself (below the link's BASE_STATUS timeout)."""

    ABSENT = "absent"  # not there when the companion started: it is retried, the companion runs
    LOST = "lost"  # the open port failed (USB cable pulled, device gone): reopened when it returns
    OPENED = "opened"  # the device is there (again, or at last) and open


class LedPattern:
    """BASE_LED_PATTERN values (URC status light)."""

    OFF = dialect.BASE_LED_PATTERN_OFF
    AUTONOMOUS = dialect.BASE_LED_PATTERN_AUTONOMOUS  # solid red
    TELEOPERATED = dialect.BASE_LED_PATTERN_TELEOPERATED  # solid blue
    ARRIVED = dialect.BASE_LED_PATTERN_ARRIVED  # flashing green


@dataclass(frozen=True, slots=True)
class MotorCommand:
    """What the base is told to apply: per mille of full PWM per side (negative is reverse)."""

    left_permille: int
    right_permille: int
    armed: bool

    def __post_init__(self) -> None:
        for name in ("left_permille", "right_permille"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool):
                raise TypeError(f"{name} must be an int, got {value!r}")
            if not -MOTOR_PERMILLE_MAX <= value <= MOTOR_PERMILLE_MAX:
                raise ValueError(f"{name}={value} outside -{MOTOR_PERMILLE_MAX}..{MOTOR_PERMILLE_MAX}")


NEUTRAL = MotorCommand(0, 0, armed=False)


@dataclass(frozen=True, slots=True)
class BaseStatus:
    """One BASE_STATUS from the base, with the time (companion clock) it arrived."""

    received_s: float
    time_boot_ms: int
    firmware_version: int
    flags: int
    kill_source: int
    left_permille: int
    right_permille: int
    battery_mv: int
    left_current_ca: int
    right_current_ca: int
    watchdog_trips: int
    last_seq: int
    last_cmd_age_ms: int
    rx_errors: int
    rejected_cmds: int
    led_pattern: int
    reset_cause: int
    # The extension fields: the auxiliary outputs the base applied (zero from a base that predates them).
    servo_pwm_us: tuple[int, ...] = (0,) * 3
    relay_mask: int = 0

    @property
    def outputs_reported(self) -> bool:
        """The base echoes its auxiliary outputs (``servo_pwm_us``, ``relay_mask``); an older base does not."""
        return bool(self.flags & dialect.BASE_STATUS_FLAGS_OUTPUTS_REPORTED)

    @property
    def armed(self) -> bool:
        return bool(self.flags & dialect.BASE_STATUS_FLAGS_ARMED)

    @property
    def killed(self) -> bool:
        return bool(self.flags & dialect.BASE_STATUS_FLAGS_KILLED)

    @property
    def watchdog_tripped(self) -> bool:
        return bool(self.flags & dialect.BASE_STATUS_FLAGS_WATCHDOG_TRIPPED)

    @property
    def kill_source_kind(self) -> BaseKillSource:
        """What set the latch, typed (NONE while not killed)."""
        return BaseKillSource.from_wire(self.kill_source) if self.killed else BaseKillSource.NONE

    @property
    def estop_input_active(self) -> bool:
        return bool(self.flags & dialect.BASE_STATUS_FLAGS_ESTOP_INPUT_ACTIVE)

    @property
    def battery_v(self) -> float:
        return self.battery_mv / 1000.0

    @property
    def left_current_a(self) -> float:
        return self.left_current_ca / 100.0

    @property
    def right_current_a(self) -> float:
        return self.right_current_ca / 100.0

    @property
    def firmware_version_str(self) -> str:
        v = self.firmware_version
        return f"{v >> 24 & 0xFF}.{v >> 16 & 0xFF}.{v >> 8 & 0xFF}"

    @classmethod
    def from_message(cls, msg: Any, received_s: float) -> BaseStatus:
        values = [getattr(msg, name) for name in _STATUS_FIELDS]
        values[_SERVO_INDEX] = tuple(values[_SERVO_INDEX])
        return cls(received_s, *values)


_STATUS_FIELDS = [name for name in BaseStatus.__dataclass_fields__ if name != "received_s"]
_SERVO_INDEX = _STATUS_FIELDS.index("servo_pwm_us")


@dataclass(frozen=True, slots=True)
class BaseHeartbeat:
    """One HEARTBEAT from the base."""

    received_s: float
    system_status: int
    base_mode: int
    custom_mode: int


@dataclass(frozen=True, slots=True)
class LinkHealth:
    """How the base link is doing at ``now_s``."""

    connected: bool
    last_status_age_s: float | None  # None: no status yet
    last_heartbeat_age_s: float | None
    statuses_received: int
    heartbeats_received: int
    bad_frames: int  # bytes/frames our parser could not use (CRC, framing)
    commands_sent: int


class BaseLink:
    """Sans-IO endpoint of the companion <-> base link.

    :param send_rate_hz: motor command rate, at least 20 Hz (the base goes neutral 500 ms after
        the last valid command; 25 Hz leaves room for a dozen lost frames).
    :param status_timeout_s: the link counts as connected while a BASE_STATUS (10 Hz) arrived
        within this long.
    :param system_id: the base link's system id (both ends): BASE_SYSTEM_ID, the only one the
        firmware accepts, whatever the vehicle's SYSID_THISMAV towards ground stations.
    :param component_id: our component id on this link (MAV_COMP_ID_ONBOARD_COMPUTER).
    :param base_component_id: the base's component id (MAV_COMP_ID_PERIPHERAL).
    """

    def __init__(
        self,
        *,
        send_rate_hz: float = DEFAULT_SEND_RATE_HZ,
        status_timeout_s: float = DEFAULT_STATUS_TIMEOUT_S,
        system_id: int = BASE_SYSTEM_ID,
        component_id: int = COMPANION_COMPONENT_ID,
        base_component_id: int = BASE_COMPONENT_ID,
    ) -> None:
        if not send_rate_hz >= MIN_SEND_RATE_HZ:
            raise ValueError(f"send_rate_hz={send_rate_hz} below {MIN_SEND_RATE_HZ} Hz")
        if 1.0 / send_rate_hz >= WATCHDOG_TIMEOUT_S:
            raise ValueError("send period must be well inside the base watchdog")
        if not status_timeout_s > 0:
            raise ValueError("status_timeout_s must be positive")
        self.send_period_s = 1.0 / send_rate_hz
        self.status_timeout_s = status_timeout_s
        self.system_id = system_id
        self.base_component_id = base_component_id
        self._component_id = component_id
        self._mav = self._new_codec()
        self._command = NEUTRAL
        self._seq = 0
        self._next_command_s: float | None = None
        self._next_heartbeat_s: float | None = None
        self._kill_wanted: bool | None = None  # True: kill, False: clear, None: nothing pending
        self._led_pattern: int | None = None
        self._led_dirty = False
        self._next_led_s: float | None = None
        self._outputs: tuple[tuple[int, ...], int] | None = None  # None: never set, the base's boot state (all off)
        self._outputs_dirty = False
        self._next_outputs_s = 0.0
        self._status: BaseStatus | None = None
        self._heartbeat: BaseHeartbeat | None = None
        self._statuses = 0
        self._heartbeats = 0
        self._bad_frames = 0
        self._commands_sent = 0

    # ---- requests ----
    @property
    def command(self) -> MotorCommand:
        return self._command

    def set_motors(self, left_permille: int, right_permille: int, armed: bool = True) -> None:
        """Command the outputs sent from the next cycle on (validated: -1000..1000)."""
        self._command = MotorCommand(left_permille, right_permille, armed)

    def set_command(self, command: MotorCommand) -> None:
        self._command = command

    def neutral(self) -> None:
        """Disarmed, zero outputs (the base goes neutral at once)."""
        self._command = NEUTRAL

    def request_kill(self) -> None:
        """Latch the base's kill: BASE_KILL every cycle until a status shows KILLED."""
        self._kill_wanted = True

    def request_clear_kill(self) -> None:
        """Clear the latch: BASE_CLEAR_KILL every cycle until a status no longer shows KILLED.

        The base refuses while its hardware e-stop input is held; this keeps asking until it is
        released (or :meth:`request_kill` is called)."""
        self._kill_wanted = False

    @property
    def kill_pending(self) -> bool | None:
        """True/False while a kill/clear is not yet confirmed by the base; None when idle."""
        return self._kill_wanted

    def set_led(self, pattern: int) -> None:
        """Status light pattern (:class:`LedPattern`); sent now and then once a second."""
        if pattern not in (LedPattern.OFF, LedPattern.AUTONOMOUS, LedPattern.TELEOPERATED, LedPattern.ARRIVED):
            raise ValueError(f"unknown LED pattern {pattern}")
        if pattern != self._led_pattern:
            self._led_dirty = True
        self._led_pattern = pattern

    def set_outputs(self, servo_pwm_us: tuple[int, ...], relay_mask: int) -> None:
        """The auxiliary servo pulse widths (0: no pulses) and relays (bit i: relay i on): sent on change, after
        the motor command, and then once a second (nothing is sent while they were never set: all off)."""
        if len(servo_pwm_us) != SERVO_OUTPUT_COUNT or any(
                us != 0 and not SERVO_PULSE_MIN_US <= us <= SERVO_PULSE_MAX_US for us in servo_pwm_us):
            raise ValueError(f"servo pulse widths {servo_pwm_us}: {SERVO_OUTPUT_COUNT} of 0 or "
                             f"{SERVO_PULSE_MIN_US}..{SERVO_PULSE_MAX_US} us")
        if not 0 <= relay_mask < 1 << RELAY_OUTPUT_COUNT:
            raise ValueError(f"relay mask {relay_mask} outside 0..{(1 << RELAY_OUTPUT_COUNT) - 1}")
        state = (tuple(servo_pwm_us), relay_mask)
        if self._outputs is None and not relay_mask and not any(servo_pwm_us):
            return
        if state != self._outputs:
            self._outputs_dirty = True
        self._outputs = state

    # ---- input ----
    def receive_data(self, data: bytes, now_s: float) -> list[BaseStatus | BaseHeartbeat]:
        """Parse received bytes; returns the base's new status and heartbeat events in order."""
        events: list[BaseStatus | BaseHeartbeat] = []
        for msg in self._mav.parse_buffer(data) or []:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self._bad_frames += 1
                continue
            if msg.get_srcSystem() != self.system_id or msg.get_srcComponent() != self.base_component_id:
                continue
            if kind == "BASE_STATUS":
                status = BaseStatus.from_message(msg, now_s)
                self._status = status
                self._statuses += 1
                self._settle_kill(status)
                events.append(status)
            elif kind == "HEARTBEAT":
                beat = BaseHeartbeat(now_s, msg.system_status, msg.base_mode, msg.custom_mode)
                self._heartbeat = beat
                self._heartbeats += 1
                events.append(beat)
        return events

    def _new_codec(self) -> Any:
        mav = _FastMAVLink(None, srcSystem=self.system_id, srcComponent=self._component_id)
        mav.robust_parsing = True  # bad frames become BAD_DATA, not exceptions
        return mav

    def reset_parser(self) -> None:
        """Forget a partly received frame (after the port was reopened); keeps the frame seq."""
        seq = self._mav.seq
        self._mav = self._new_codec()
        self._mav.seq = seq

    def _settle_kill(self, status: BaseStatus) -> None:
        if self._kill_wanted is not None and self._kill_wanted == status.killed:
            self._kill_wanted = None

    # ---- output ----
    def poll(self, now_s: float) -> bytes:
        """Bytes to send at ``now_s`` (empty when nothing is due). Call at least every cycle."""
        out = bytearray()
        if self._next_command_s is None:
            self._next_command_s = now_s
            self._next_heartbeat_s = now_s
            self._next_led_s = now_s
        if now_s >= self._next_command_s:
            self._next_command_s = _advance(self._next_command_s, self.send_period_s, now_s)
            out += self._command_frames()
        assert self._next_heartbeat_s is not None and self._next_led_s is not None
        if now_s >= self._next_heartbeat_s:
            self._next_heartbeat_s = _advance(self._next_heartbeat_s, HEARTBEAT_PERIOD_S, now_s)
            out += self._pack(
                dialect.MAVLink_heartbeat_message(
                    dialect.MAV_TYPE_ONBOARD_CONTROLLER,
                    dialect.MAV_AUTOPILOT_INVALID,
                    0,  # base_mode
                    0,  # custom_mode
                    dialect.MAV_STATE_ACTIVE,
                    3,  # mavlink_version
                )
            )
        if self._led_pattern is not None and (self._led_dirty or now_s >= self._next_led_s):
            self._led_dirty = False
            self._next_led_s = now_s + LED_REFRESH_PERIOD_S
            out += self._pack(
                dialect.MAVLink_base_led_message(self.system_id, self.base_component_id, self._led_pattern)
            )
        if self._outputs is not None and (self._outputs_dirty or now_s >= self._next_outputs_s):
            self._outputs_dirty = False
            self._next_outputs_s = now_s + OUTPUTS_REFRESH_PERIOD_S
            servos, relays = self._outputs
            out += self._pack(
                dialect.MAVLink_base_outputs_message(self.system_id, self.base_component_id, list(servos), relays)
            )
        return bytes(out)

    def send_now(self, now_s: float) -> bytes:
        """The kill or clear-kill (if pending) and the motor command, at once, off the rate grid.

        For what must not wait for the next cycle: a kill on receipt of the E-stop, the neutral
        command at shutdown. The next scheduled command follows one period after this one."""
        self._next_command_s = now_s + self.send_period_s
        if self._next_heartbeat_s is None:
            self._next_heartbeat_s = now_s
            self._next_led_s = now_s
        return self._command_frames()

    def _command_frames(self) -> bytes:
        out = bytearray()
        if self._kill_wanted is True:
            out += self._pack(dialect.MAVLink_base_kill_message(self.system_id, self.base_component_id))
        elif self._kill_wanted is False:
            out += self._pack(dialect.MAVLink_base_clear_kill_message(self.system_id, self.base_component_id))
        self._seq = (self._seq + 1) & 0xFFFF
        cmd = self._command
        out += self._pack(
            dialect.MAVLink_base_motor_command_message(
                self.system_id,
                self.base_component_id,
                cmd.left_permille,
                cmd.right_permille,
                self._seq,
                1 if cmd.armed else 0,
            )
        )
        self._commands_sent += 1
        return bytes(out)

    def next_deadline_s(self) -> float | None:
        """When :meth:`poll` next has something to send (None before the first poll)."""
        return self._next_command_s

    def _pack(self, msg: Any) -> bytes:
        return fast_pack(self._mav, msg)

    # ---- state ----
    @property
    def status(self) -> BaseStatus | None:
        """The last BASE_STATUS received, or None."""
        return self._status

    @property
    def heartbeat(self) -> BaseHeartbeat | None:
        return self._heartbeat

    @property
    def statuses_received(self) -> int:
        """BASE_STATUS frames received so far."""
        return self._statuses

    @property
    def last_seq_sent(self) -> int:
        return self._seq

    def connected(self, now_s: float) -> bool:
        """A BASE_STATUS arrived within ``status_timeout_s`` (``health(now_s).connected``, without the rest)."""
        status = self._status
        return status is not None and now_s - status.received_s <= self.status_timeout_s

    def health(self, now_s: float) -> LinkHealth:
        status_age = None if self._status is None else now_s - self._status.received_s
        beat_age = None if self._heartbeat is None else now_s - self._heartbeat.received_s
        return LinkHealth(
            connected=self.connected(now_s),
            last_status_age_s=status_age,
            last_heartbeat_age_s=beat_age,
            statuses_received=self._statuses,
            heartbeats_received=self._heartbeats,
            bad_frames=self._bad_frames,
            commands_sent=self._commands_sent,
        )


def _advance(deadline_s: float, period_s: float, now_s: float) -> float:
    """Next deadline on a fixed grid; after a stall, restart the grid from now (no burst)."""
    deadline_s += period_s
    if deadline_s <= now_s:
        deadline_s = now_s + period_s
    return deadline_s


class SerialBaseDriver:
    """Moves bytes between a serial port and a :class:`BaseLink`; reopens the port when it fails.

    Single-threaded: call :meth:`step` from the runtime's loop (or :meth:`run` in a thread of its
    own, setting commands on ``driver.link`` between steps under the caller's own lock).

    :param link: the protocol endpoint.
    :param port: device path or pyserial URL (``/dev/ttyACM0``, ``spy://...``, a pty path).
    :param baud: serial speed (115200, as the firmware).
    :param reconnect_interval_s: how often to retry opening after a failure.
    :param clock: the companion's clock (``companion.clock``; monotonic by default).
    :param opener: builds the port; defaults to :func:`serial.serial_for_url`.
    """

    def __init__(
        self,
        link: BaseLink,
        port: str,
        *,
        baud: int = BASE_BAUD,
        reconnect_interval_s: float = 0.5,
        clock: Clock | None = None,
        opener: Callable[..., serial.SerialBase] | None = None,
    ) -> None:
        self.link = link
        self.port_name = port
        self.baud = baud
        self.reconnect_interval_s = reconnect_interval_s
        self.clock = (clock if clock is not None else MonotonicClock()).now_s
        self._opener = opener or serial.serial_for_url
        self._port: serial.SerialBase | None = None
        self._next_open_s = 0.0
        self.opens = 0
        self.failures = 0
        self.last_error: str | None = None

    @property
    def is_open(self) -> bool:
        return self._port is not None

    def _open(self, now_s: float) -> None:
        if now_s < self._next_open_s:
            return
        try:
            self._port = self._opener(self.port_name, baudrate=self.baud, timeout=0, write_timeout=0.1)
        except (serial.SerialException, OSError, ValueError) as exc:
            self._fail(now_s, exc)
            return
        self.opens += 1
        self.link.reset_parser()

    def _fail(self, now_s: float, exc: BaseException) -> None:
        self.failures += 1
        self.last_error = f"{type(exc).__name__}: {exc}"
        if self._port is not None:
            with contextlib.suppress(serial.SerialException, OSError):
                self._port.close()
        self._port = None
        self._next_open_s = now_s + self.reconnect_interval_s

    def step(self, max_wait_s: float = 0.01) -> list[BaseStatus | BaseHeartbeat]:
        """One IO cycle: (re)open if needed, read what arrived (waiting at most ``max_wait_s``, and
        never past the next send deadline), feed the link, write what it wants sent."""
        now_s = self.clock()
        if self._port is None:
            self._open(now_s)
            if self._port is None:
                return []
        events: list[BaseStatus | BaseHeartbeat] = []
        port = self._port
        try:
            deadline = self.link.next_deadline_s()
            wait_s = max_wait_s if deadline is None else max(0.0, min(max_wait_s, deadline - now_s))
            port.timeout = wait_s
            data = port.read(max(1, port.in_waiting))
            if data:
                events = self.link.receive_data(data, self.clock())
            out = self.link.poll(self.clock())
            if out:
                port.write(out)
        except (serial.SerialException, OSError) as exc:
            self._fail(self.clock(), exc)
        return events

    def run(self, should_stop: Callable[[], bool], max_wait_s: float = 0.01) -> None:
        """Call :meth:`step` until ``should_stop()``; sleeps only while the port is closed."""
        while not should_stop():
            if self._port is None and self.clock() < self._next_open_s:
                time.sleep(min(max_wait_s, self._next_open_s - self.clock()))
            self.step(max_wait_s)

    def close(self) -> None:
        if self._port is not None:
            try:
                self._port.close()
            finally:
                self._port = None
