"""The one clock the companion reads: monotonic on the rover, scaled or the world's in the simulators.

Everything in the companion that needs the time gets it from one ``Clock`` the runtime is given
(and hands to its transports), never from ``time`` itself; the sans-IO core (vehicle, mission
protocol, base link, GCS endpoint) is fed ``now_s`` values read from it. A clock says:

* ``now_s()``: monotonic seconds, the time of control cycles, timeouts and failsafes;
* ``epoch_s()``: calendar time (Unix seconds), for what people read later (.tlog timestamps);
* ``speedup``: clock seconds per wall second, so the loop knows how long to wait in ``select``
  (infinite for a clock only its owner moves: the lockstep simulator never waits);
* ``processed(now_s)``: the loop has handled everything up to ``now_s`` (the SITL's shared clock
  lets the simulated world go on), and ``detach()`` when the loop ends;
* ``watch_lines(...)``: the serial lines whose bytes the clock's world waits to be read (SITL).

Implementations: ``MonotonicClock`` (the rover), ``ScaledClock`` (a speed-up without a shared
world), ``ManualClock`` (the lockstep simulator sets the time), ``SharedClock`` (the real-time SITL:
the simulated world's time from ``companion.io.simclock.SharedSimClock``).
"""

from __future__ import annotations

import math
import time
from typing import Any

__all__ = ["Clock", "ManualClock", "MonotonicClock", "ScaledClock", "SharedClock"]


class Clock:
    """Monotonic seconds at speed-up 1, calendar time from the system (see the module docstring)."""

    speedup = 1.0

    def now_s(self) -> float:
        return time.monotonic()

    def epoch_s(self) -> float:
        return time.time()

    def processed(self, now_s: float) -> None:
        """The loop has handled everything that arrived up to ``now_s``."""

    def detach(self) -> None:
        """The loop has ended: nothing waits for it any more."""

    def watch_lines(self, **lines: Any) -> None:
        """The serial lines (transports with byte counters) a simulated world should wait for."""


class MonotonicClock(Clock):
    """The rover's clock: ``time.monotonic``."""


class ScaledClock(Clock):
    """``speedup`` times the monotonic clock (SITL at a speed-up without a shared world)."""

    def __init__(self, speedup: float) -> None:
        if not (speedup > 0.0 and math.isfinite(speedup)):
            raise ValueError(f"speedup must be positive and finite: {speedup}")
        self.speedup = float(speedup)

    def now_s(self) -> float:
        return time.monotonic() * self.speedup


class ManualClock(Clock):
    """A clock its owner moves (``set``): the lockstep simulator's. Calendar time is
    ``epoch_start_s`` plus the clock's time, so logs of a run are the same every run."""

    speedup = math.inf

    def __init__(self, t_s: float = 0.0, epoch_start_s: float = 1_700_000_000.0) -> None:
        self.t_s = float(t_s)
        self.epoch_start_s = float(epoch_start_s)

    def set(self, t_s: float) -> None:
        if t_s < self.t_s:
            raise ValueError(f"a monotonic clock cannot go back: {t_s} < {self.t_s}")
        self.t_s = float(t_s)

    def now_s(self) -> float:
        return self.t_s

    def epoch_s(self) -> float:
        return self.epoch_start_s + self.t_s


class SharedClock(Clock):
    """The real-time SITL's simulated time, shared with the world process through a
    ``companion.io.simclock.SharedSimClock``: the companion runs on the world's time and tells the
    world how far it has processed, so neither can leave the other behind."""

    def __init__(self, shared: Any, speedup: float = 1.0) -> None:
        self.shared = shared
        self.speedup = float(speedup)

    def now_s(self) -> float:
        return self.shared.world_time_s()

    def processed(self, now_s: float) -> None:
        self.shared.set_companion_time_s(now_s)

    def detach(self) -> None:
        self.shared.set_companion_time_s(math.nan)

    def watch_lines(self, **lines: Any) -> None:
        self.shared.watch_lines(**lines)
