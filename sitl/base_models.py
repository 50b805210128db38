"""The simulated base (the Arduino) on the simulated clock: the Python stand-in or the real firmware.

This module owns the choice of base for the simulators (``--base sim`` / ``--base simavr``) and
one interface to both, :class:`BaseModel`:

* ``receive(data, now_s)``: bytes the companion wrote on the base's serial line, arriving now;
* ``tick(now_s)``: run the base up to ``now_s``; returns the bytes it sent meanwhile;
* ``outputs``: the applied (left, right) duty in [-1, 1] now (zero while the motor enable is low);
* ``exchange(data, now_s)``: the three in one step, returning the bytes sent and the duty
  *averaged over the step* (the ramp inside a 50 ms step matters to the physics);
* ``set_measurements``, ``set_estop_input``, ``close``.

:class:`StandinBase` is :class:`sitl.base_standin.BaseStandin`, the firmware's logic ported to
Python, ticked every millisecond as the firmware's ``millis()`` loop runs. :class:`SimavrBase` is
the compiled ATmega2560 firmware in the simavr harness in lockstep mode
(:class:`sitl.harness.Harness`): simulated time advances only when asked, so the firmware's clock
is exactly the simulation's and nothing waits for the wall clock; the motor pins it reports
(``out`` lines, duty and DIR, enable) drive the physics. simavr runs the AVR (idling in SLEEP
between interrupts) at about 7-10x real time, which bounds a simulation with ``--base simavr`` to
that speed.

Both start at simulated time 0 (the base powers on with the simulation) and run nothing by
themselves between calls.
"""

from __future__ import annotations

from typing import Protocol

from sitl.base_standin import BaseStandin
from sitl.harness import FirmwareArtifacts, Harness, Out, build_firmware

__all__ = [
    "BASE_CHOICES",
    "BaseModel",
    "SimavrBase",
    "StandinBase",
    "SteppedBase",
    "make_base_model",
]

#: The models of the base: the Python stand-in and the firmware under simavr.
BASE_CHOICES = ("sim", "simavr")
DEFAULT_BATTERY_MV = 12600
# pins.h: battery = pin mV x 57 / 10; current = (pin mV - 2500) / 40 mV per A.
BATTERY_DIVIDER_NUM, BATTERY_DIVIDER_DEN = 57, 10
CURRENT_ZERO_MV = 2500
CURRENT_MV_PER_A = 40
ADC_CHANNEL_BATTERY, ADC_CHANNEL_LEFT_CURRENT, ADC_CHANNEL_RIGHT_CURRENT = 0, 1, 2
ADC_UPDATE_MIN_MV = 10  # a smaller change of a pin voltage is not worth a harness command


class SteppedBase(Protocol):
    """What :class:`sitl.world.World` steps: a :class:`BaseStandin`, or any :class:`BaseModel`."""

    def receive(self, data: bytes, now_s: float) -> None: ...
    def tick(self, now_s: float) -> bytes: ...
    @property
    def outputs(self) -> tuple[float, float]: ...
    def set_measurements(self, battery_mv: int, left_current_ca: int, right_current_ca: int) -> None: ...
    def set_estop_input(self, active: bool, now_s: float | None = None) -> None: ...
    def led(self, now_s: float) -> tuple[bool, bool, bool]: ...


class BaseModel(SteppedBase, Protocol):
    """A base on the simulated clock (see the module docstring)."""

    name: str

    def exchange(self, data: bytes, now_s: float) -> tuple[bytes, tuple[float, float]]: ...
    def close(self) -> None: ...


def _us(now_s: float) -> int:
    return int(round(now_s * 1e6))


class StandinBase:
    """The Python stand-in (:class:`BaseStandin`) behind the :class:`BaseModel` interface.

    ``tick`` and ``exchange`` step it every ``tick_ms`` milliseconds of simulated time, as the
    firmware's loop follows ``millis()``: the ramp, the watchdog and the status grid then move as
    on the board, and the duty is averaged over the step from those ticks.
    """

    name = "sim"

    def __init__(self, standin: BaseStandin | None = None, *, tick_ms: int = 1) -> None:
        if tick_ms < 1:
            raise ValueError(f"tick_ms must be at least 1: {tick_ms}")
        self.standin = standin if standin is not None else BaseStandin()
        self.tick_ms = tick_ms
        self._now_ms = 0

    @property
    def outputs(self) -> tuple[float, float]:
        return self.standin.outputs

    @property
    def now_s(self) -> float:
        return self._now_ms / 1000.0

    def receive(self, data: bytes, now_s: float) -> None:
        if data:
            self.standin.receive(data, now_s)

    def tick(self, now_s: float) -> bytes:
        return self._run(now_s)[0]

    def exchange(self, data: bytes, now_s: float) -> tuple[bytes, tuple[float, float]]:
        """``data`` arrives at the previous stop; run to ``now_s``; (bytes sent, mean duty)."""
        self.receive(data, self._now_ms / 1000.0)
        return self._run(now_s)

    def _run(self, now_s: float) -> tuple[bytes, tuple[float, float]]:
        end_ms = int(round(now_s * 1000.0))
        start_ms = self._now_ms
        base = self.standin
        out = bytearray()
        left, right = base.outputs
        if end_ms <= start_ms:
            return bytes(base.tick(start_ms / 1000.0)), (left, right)
        sum_left = sum_right = 0.0
        t_ms = start_ms
        while t_ms < end_ms:
            step_ms = min(self.tick_ms, end_ms - t_ms)
            sum_left += left * step_ms  # held since the last tick, as the pins are
            sum_right += right * step_ms
            t_ms += step_ms
            out += base.tick(t_ms / 1000.0)
            left, right = base.outputs
        self._now_ms = end_ms
        span_ms = end_ms - start_ms
        return bytes(out), (sum_left / span_ms, sum_right / span_ms)

    def set_measurements(self, battery_mv: int, left_current_ca: int, right_current_ca: int) -> None:
        self.standin.set_measurements(battery_mv, left_current_ca, right_current_ca)

    def set_estop_input(self, active: bool, now_s: float | None = None) -> None:
        self.standin.set_estop_input(active, now_s)

    def led(self, now_s: float) -> tuple[bool, bool, bool]:
        return self.standin.led(now_s)

    def close(self) -> None:
        """Nothing to stop."""


class SimavrBase:
    """The real firmware in the simavr harness, stepped in lockstep with the simulation.

    Create it from a thread that lives as long as it is used (the harness is stopped when the
    thread that started it exits).

    :param build: the firmware ELF and harness (default: :func:`build_firmware`, which runs make).
    :param battery_mv: the battery voltage the firmware's ADC reads at start.
    :param args: more harness options (``--estop-at MS``, ...).
    """

    name = "simavr"

    def __init__(
        self,
        build: FirmwareArtifacts | None = None,
        *,
        battery_mv: int = DEFAULT_BATTERY_MV,
        args: tuple[str, ...] = (),
    ) -> None:
        self._duty = (0.0, 0.0)
        self._since_us = 0
        self._sum_left = 0.0  # duty x microseconds since the last stop
        self._sum_right = 0.0
        self._adc_mv: dict[int, int] = {}
        self.outs_seen = 0
        self.bytes_in = 0
        self.bytes_out = 0
        if build is None:
            build = build_firmware()
        self.harness = Harness(
            build,
            None,
            "--battery-mv",
            str(int(battery_mv)),
            "--no-rx-lines",
            *args,
            lockstep=True,
            keep_history=False,
            on_out=self._on_out,
        )
        self._adc_mv[ADC_CHANNEL_BATTERY] = battery_mv * BATTERY_DIVIDER_DEN // BATTERY_DIVIDER_NUM

    def _on_out(self, out: Out) -> None:
        dt_us = out.t_us - self._since_us
        if dt_us > 0:
            self._sum_left += self._duty[0] * dt_us
            self._sum_right += self._duty[1] * dt_us
            self._since_us = out.t_us
        self._duty = out.duty
        self.outs_seen += 1

    @property
    def now_s(self) -> float:
        return self.harness.now_us / 1e6

    @property
    def outputs(self) -> tuple[float, float]:
        return self._duty

    @property
    def latest_out(self) -> Out | None:
        """The last ``out`` line: every motor and light pin."""
        return self.harness.latest_out

    def receive(self, data: bytes, now_s: float) -> None:
        """Queue bytes for the firmware's UART: they enter at the start of the next run (now)."""
        if data:
            self.bytes_in += len(data)
            self.harness.inject(data)

    def tick(self, now_s: float) -> bytes:
        return self._run(now_s)[0]

    def exchange(self, data: bytes, now_s: float) -> tuple[bytes, tuple[float, float]]:
        self.receive(data, self.now_s)
        return self._run(now_s)

    def _run(self, now_s: float) -> tuple[bytes, tuple[float, float]]:
        h = self.harness
        start_us = h.now_us
        end_us = h.run_until(max(_us(now_s), start_us))
        span_us = end_us - start_us
        if span_us > 0:
            tail_us = end_us - self._since_us
            self._sum_left += self._duty[0] * tail_us
            self._sum_right += self._duty[1] * tail_us
            mean = (self._sum_left / span_us, self._sum_right / span_us)
        else:
            mean = self._duty
        self._since_us = end_us
        self._sum_left = self._sum_right = 0.0
        data = h.take_tx()
        self.bytes_out += len(data)
        return data, mean

    def set_measurements(self, battery_mv: int, left_current_ca: int, right_current_ca: int) -> None:
        """What the ADC pins read (sent to the harness only when a pin voltage changes)."""
        pins_mv = {
            ADC_CHANNEL_BATTERY: int(battery_mv) * BATTERY_DIVIDER_DEN // BATTERY_DIVIDER_NUM,
            ADC_CHANNEL_LEFT_CURRENT: CURRENT_ZERO_MV + round(left_current_ca * CURRENT_MV_PER_A / 100),
            ADC_CHANNEL_RIGHT_CURRENT: CURRENT_ZERO_MV + round(right_current_ca * CURRENT_MV_PER_A / 100),
        }
        for channel, mv in pins_mv.items():
            mv = max(0, min(5000, mv))
            old = self._adc_mv.get(channel)
            if old is None or abs(mv - old) >= ADC_UPDATE_MIN_MV:
                self._adc_mv[channel] = mv
                self.harness.command(f"adc {channel} {mv}")

    def set_estop_input(self, active: bool, now_s: float | None = None) -> None:
        """Assert (True) or release the e-stop input pin, at the current stop."""
        self.harness.command(f"estop {1 if active else 0}")

    def led(self, now_s: float) -> tuple[bool, bool, bool]:
        out = self.harness.latest_out
        if out is None:
            return False, False, False
        r, g, b = (c == "1" for c in out.led[:3])
        return r, g, b

    def close(self) -> None:
        self.harness.close()

    def __enter__(self) -> SimavrBase:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_base_model(name: str, *, battery_mv: int = DEFAULT_BATTERY_MV) -> BaseModel:
    """The base model called ``name`` (one of :data:`BASE_CHOICES`), powered on at time 0.

    :raises ValueError: an unknown name.
    :raises RuntimeError: ``simavr`` without the toolchain or with a failed firmware build.
    """
    if name == "sim":
        return StandinBase(BaseStandin(battery_mv=battery_mv))
    if name == "simavr":
        return SimavrBase(battery_mv=battery_mv)
    raise ValueError(f"unknown base {name!r}: choose one of {', '.join(BASE_CHOICES)}")
