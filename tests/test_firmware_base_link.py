"""The companion's base link (companion/mavlink/base.py): sans-IO tests, then against the firmware.

The first half drives :class:`BaseLink` with explicit times and a pymavlink codec playing the base.
The second half runs :class:`SerialBaseDriver` against the real firmware in the simavr harness,
throttled to real time (the driver sends on the wall clock), including a harness restart that the
driver must reconnect to.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from companion.mavlink.base import (
    BaseHeartbeat,
    BaseLink,
    BaseStatus,
    LedPattern,
    MotorCommand,
    SerialBaseDriver,
)
from companion.mavlink.base_dialect import BASE_COMPONENT_ID, BASE_SYSTEM_ID, COMPANION_COMPONENT_ID, dialect
from sitl.harness import HANG_GUARD_S, Harness

FLAG_KILLED = dialect.BASE_STATUS_FLAGS_KILLED


def _base_codec() -> Any:
    mav = dialect.MAVLink(None, srcSystem=BASE_SYSTEM_ID, srcComponent=BASE_COMPONENT_ID)
    mav.robust_parsing = True
    return mav


def _status_bytes(mav: Any, flags: int = 0, time_boot_ms: int = 1000, **kw: int) -> bytes:
    fields = dict(
        time_boot_ms=time_boot_ms,
        firmware_version=0x00010000,
        flags=flags,
        kill_source=0,
        left_permille=0,
        right_permille=0,
        battery_mv=12600,
        left_current_ca=0,
        right_current_ca=0,
        watchdog_trips=0,
        last_seq=0,
        last_cmd_age_ms=0,
        rx_errors=0,
        rejected_cmds=0,
        led_pattern=0,
        reset_cause=1,
    )
    fields.update(kw)
    return bytes(dialect.MAVLink_base_status_message(**fields).pack(mav))


def _sent(link: BaseLink, t0_s: float, t1_s: float, step_s: float = 0.001) -> list[tuple[float, Any]]:
    """Poll ``link`` every ``step_s`` over [t0, t1); decode what it sent, with the poll time."""
    rx = _base_codec()
    out: list[tuple[float, Any]] = []
    n = round((t1_s - t0_s) / step_s)
    for i in range(n):
        now = t0_s + i * step_s
        for msg in rx.parse_buffer(link.poll(now)) or []:
            assert msg.get_type() != "BAD_DATA"
            out.append((now, msg))
    return out


def _of(kind: str, sent: list[tuple[float, Any]]) -> list[tuple[float, Any]]:
    return [(t, m) for t, m in sent if m.get_type() == kind]


# ---- sans-IO ---------------------------------------------------------------------------------


def test_send_rate_is_at_least_20hz() -> None:
    with pytest.raises(ValueError):
        BaseLink(send_rate_hz=19.9)
    BaseLink(send_rate_hz=20.0)


def test_motor_commands_at_a_fixed_rate_neutral_until_told() -> None:
    link = BaseLink(send_rate_hz=25.0)
    sent = _of("BASE_MOTOR_COMMAND", _sent(link, 0.0, 2.0))
    assert len(sent) == 50
    times = [t for t, _ in sent]
    assert all(abs((b - a) - 0.040) < 0.0015 for a, b in zip(times, times[1:], strict=False))
    seqs = [m.seq for _, m in sent]
    assert seqs == list(range(1, 51))
    for _, m in sent:
        assert (m.left_permille, m.right_permille, m.armed) == (0, 0, 0)
        assert (m.target_system, m.target_component) == (BASE_SYSTEM_ID, BASE_COMPONENT_ID)
        assert (m.get_srcSystem(), m.get_srcComponent()) == (BASE_SYSTEM_ID, COMPANION_COMPONENT_ID)
    link.set_motors(300, -1000)
    (_, m), *_ = _of("BASE_MOTOR_COMMAND", _sent(link, 2.0, 2.1))
    assert (m.left_permille, m.right_permille, m.armed, m.seq) == (300, -1000, 1, 51)
    link.neutral()
    assert link.command == MotorCommand(0, 0, armed=False)


def test_a_stall_restarts_the_schedule_without_a_burst() -> None:
    link = BaseLink()
    assert _of("BASE_MOTOR_COMMAND", _sent(link, 0.0, 0.001))
    late = _of("BASE_MOTOR_COMMAND", _sent(link, 5.0, 5.001))
    assert len(late) == 1
    assert link.next_deadline_s() == pytest.approx(5.04)


def test_seq_wraps_at_16_bits() -> None:
    link = BaseLink()
    link._seq = 0xFFFF  # white-box: jump to the wrap
    (_, m), *_ = _of("BASE_MOTOR_COMMAND", _sent(link, 0.0, 0.001))
    assert m.seq == 0


@pytest.mark.parametrize("left, right", [(1001, 0), (0, -1001), (5000, 5000)])
def test_out_of_range_commands_are_refused(left: int, right: int) -> None:
    link = BaseLink()
    with pytest.raises(ValueError):
        link.set_motors(left, right)
    assert link.command.left_permille == 0


def test_non_integer_commands_are_refused() -> None:
    with pytest.raises(TypeError):
        MotorCommand(0.5, 0, armed=True)  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        MotorCommand(True, 0, armed=True)


def test_heartbeat_1hz_from_the_companion() -> None:
    beats = _of("HEARTBEAT", _sent(BaseLink(), 0.0, 3.0))
    assert [round(t, 3) for t, _ in beats] == [0.0, 1.0, 2.0]
    assert beats[0][1].type == dialect.MAV_TYPE_ONBOARD_CONTROLLER


def test_status_parsed_byte_by_byte_and_link_health() -> None:
    link = BaseLink(status_timeout_s=0.5)
    assert not link.health(0.0).connected and link.health(0.0).last_status_age_s is None
    base = _base_codec()
    wire = _status_bytes(base, flags=dialect.BASE_STATUS_FLAGS_ARMED, left_permille=-12, battery_mv=11987)
    wire += bytes(dialect.MAVLink_heartbeat_message(0, 8, 0, 0, 4, 3).pack(base))
    events: list[Any] = []
    for i in range(len(wire)):
        events += link.receive_data(wire[i : i + 1], 10.0)
    assert [type(e) for e in events] == [BaseStatus, BaseHeartbeat]
    status = events[0]
    assert status.armed and not status.killed and status.left_permille == -12
    assert status.battery_v == pytest.approx(11.987)
    assert status.firmware_version_str == "0.1.0"
    assert link.status == status
    h = link.health(10.3)
    assert h.connected and h.last_status_age_s == pytest.approx(0.3) and h.statuses_received == 1
    assert h.heartbeats_received == 1
    assert not link.health(10.51).connected


def test_frames_not_from_the_base_are_ignored() -> None:
    link = BaseLink()
    other = dialect.MAVLink(None, srcSystem=BASE_SYSTEM_ID, srcComponent=1)
    foreign = dialect.MAVLink(None, srcSystem=7, srcComponent=BASE_COMPONENT_ID)
    assert link.receive_data(_status_bytes(other) + _status_bytes(foreign), 1.0) == []
    garbage = bytearray(_status_bytes(_base_codec()))
    garbage[15] ^= 0xFF
    assert link.receive_data(bytes(garbage), 1.0) == []
    assert link.health(1.0).bad_frames >= 1 and link.status is None


def test_kill_repeats_until_the_base_confirms() -> None:
    link = BaseLink()
    base = _base_codec()
    link.request_kill()
    sent = _sent(link, 0.0, 0.2)
    kills = _of("BASE_KILL", sent)
    assert len(kills) == 5 == len(_of("BASE_MOTOR_COMMAND", sent))
    assert kills[0][1].target_component == BASE_COMPONENT_ID
    link.receive_data(_status_bytes(base, flags=0), 0.2)  # not yet
    assert link.kill_pending is True
    link.receive_data(_status_bytes(base, flags=FLAG_KILLED), 0.21)
    assert link.kill_pending is None
    assert not _of("BASE_KILL", _sent(link, 0.2, 0.4))
    link.request_clear_kill()
    assert len(_of("BASE_CLEAR_KILL", _sent(link, 0.4, 0.6))) == 5
    link.receive_data(_status_bytes(base, flags=0), 0.6)
    assert link.kill_pending is None
    assert not _of("BASE_CLEAR_KILL", _sent(link, 0.6, 0.8))


def test_led_sent_on_change_and_refreshed() -> None:
    link = BaseLink()
    assert not _of("BASE_LED", _sent(link, 0.0, 0.5))
    link.set_led(LedPattern.ARRIVED)
    leds = _of("BASE_LED", _sent(link, 0.5, 2.6))
    assert [round(t, 3) for t, _ in leds] == [0.5, 1.5, 2.5]
    assert leds[0][1].pattern == dialect.BASE_LED_PATTERN_ARRIVED
    with pytest.raises(ValueError):
        link.set_led(9)


def test_reset_parser_drops_a_partial_frame_and_keeps_seq() -> None:
    link = BaseLink()
    _sent(link, 0.0, 0.1)
    seq_before = link._mav.seq
    wire = _status_bytes(_base_codec())
    link.receive_data(wire[:10], 0.0)
    link.reset_parser()
    assert link._mav.seq == seq_before
    assert len(link.receive_data(wire, 0.0)) == 1


# ---- against the firmware in simavr --------------------------------------------------------


class DriverThread:
    """A SerialBaseDriver running in a thread of its own, as the runtime would run it."""

    def __init__(self, port: Path) -> None:
        self.driver = SerialBaseDriver(BaseLink(), str(port), reconnect_interval_s=0.1)
        self.link = self.driver.link
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self.driver.run, args=(self._stop.is_set,), daemon=True)
        self._thread.start()

    def wait(self, predicate: Callable[[], bool], what: str) -> None:
        deadline = time.monotonic() + HANG_GUARD_S
        while not predicate():
            if time.monotonic() > deadline:
                pytest.fail(f"timed out waiting for {what}; driver error: {self.driver.last_error}")
            time.sleep(0.01)

    def connected(self) -> bool:
        return self.link.health(time.monotonic()).connected

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.driver.close()


@pytest.fixture
def driver_factory() -> Iterator[Callable[[Path], DriverThread]]:
    started: list[DriverThread] = []

    def start(port: Path) -> DriverThread:
        d = DriverThread(port)
        started.append(d)
        return d

    yield start
    for d in started:
        d.stop()


def test_base_link_drives_the_firmware_in_real_time(
    harness_factory: Callable[..., Harness],
    driver_factory: Callable[[Path], DriverThread],
) -> None:
    h = harness_factory(fast=False, open_port=False)
    d = driver_factory(h.link_path)
    d.wait(d.connected, "link connected")
    d.wait(
        lambda: d.link.status is not None and not d.link.status.watchdog_tripped,
        "the base accepting the (neutral, disarmed) command stream",
    )
    assert d.link.status is not None and not d.link.status.armed

    start = h.n_outs()
    d.link.set_motors(500, -250)
    reached = h.wait_out(lambda o: (o.left, o.right) == (500, -250), "outputs at the command", start)
    held_from = h.n_outs()
    d.wait(
        lambda: d.link.status is not None and d.link.status.time_boot_ms * 1000 > reached.t_us + 1_500_000,
        "1.5 s of simulated time at the command",
    )
    with h._cond:
        assert all((o.left, o.right) == (500, -250) for o in h.outs[held_from:]), "outputs held steadily"
        rx_times = [t for t, _ in h.rx if t > reached.t_us]
    gaps_ms = sorted((b - a) / 1000 for a, b in zip(rx_times, rx_times[1:], strict=False))
    median_gap_ms = gaps_ms[len(gaps_ms) // 2]
    assert 25 <= median_gap_ms <= 50, f"commands every {median_gap_ms} ms (simulated), want 40"
    status = d.link.status
    assert status is not None and status.watchdog_trips == 0 and status.armed
    assert (status.left_permille, status.right_permille) == (500, -250)

    d.link.set_led(LedPattern.AUTONOMOUS)
    h.wait_out(lambda o: o.led == "100", "red light", start)

    d.link.request_kill()
    h.wait_out(lambda o: o.neutral and o.en == 0, "killed outputs", held_from)
    d.wait(lambda: d.link.kill_pending is None, "kill confirmed")
    assert d.link.status is not None and d.link.status.killed
    d.link.request_clear_kill()
    d.wait(lambda: d.link.kill_pending is None, "clear confirmed")
    after_clear = h.n_outs()
    d.link.set_motors(-300, -300)
    h.wait_out(lambda o: (o.left, o.right) == (-300, -300) and o.en == 1, "moving again", after_clear)

    d.stop()  # the companion goes silent: the base stops by itself
    h.wait_out(lambda o: o.neutral and o.en == 1, "watchdog neutral", after_clear)


def test_driver_reconnects_when_the_device_comes_back(
    harness_factory: Callable[..., Harness],
    driver_factory: Callable[[Path], DriverThread],
    tmp_path: Path,
) -> None:
    link_path = tmp_path / "ttyBASE"
    first = harness_factory(fast=False, open_port=False, link_path=link_path)
    d = driver_factory(link_path)
    d.wait(d.connected, "first connection")
    d.link.set_motors(200, 200)
    first.wait_out(lambda o: o.left == 200, "first base moving")
    first.close()  # unplugged
    d.wait(lambda: not d.connected() and not d.driver.is_open, "disconnect noticed")
    assert d.driver.failures >= 1

    second = harness_factory(fast=False, open_port=False, link_path=link_path)  # plugged back in
    d.wait(d.connected, "reconnection")
    assert d.driver.opens == 2
    second.wait_out(lambda o: o.left == 200, "second base follows the same command")
