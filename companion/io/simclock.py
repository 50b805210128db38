"""The SITL's shared clock: the simulated world publishes its time, the companion runs on it.

In ``rover-companion sitl`` the world and the companion are separate processes. If each kept its
own clock (the wall clock times the speed-up), a process the operating system leaves waiting for
0.1 s of wall time would, at a speed-up of 5, miss half a second of the other's time: the base
link's 0.5 s status timeout trips, the base's watchdog stops the motors, and a mission that
would have run on the rover fails in the simulator. So the two share one clock through a small
memory-mapped file: the world writes its simulated time after every step and the companion reads
it as its clock; the companion writes back the time it has processed up to, and the world waits
while it is more than ``MAX_WORLD_LEAD_S`` ahead.

Time alone is not enough. A byte the world writes to a pty is not readable by the companion when
``write`` returns: the kernel moves it to the reader's side later, from a worker thread, which a
busy machine may run milliseconds late, while a world catching up runs 0.5 s of simulated time in
a millisecond or two. The companion's clock then passes base statuses it cannot see yet, and its
0.5 s base-link timeout trips with the link healthy. So the file also carries, per serial line
(``LINES``), the bytes the world has written and the bytes the companion has read, and the world
also waits while a byte it wrote more than ``MAX_WORLD_LEAD_S`` ago has not been read. Neither
process can then starve the other of time or of data, and on an idle machine nothing changes.

Each slot is read and written whole: one aligned 8-byte load or store through a typed view of
the map, never ``struct.pack_into``, which clears its target before it writes the value. A reader
in the other process that came between the two (the writer preempted there, on a busy machine) read
a time of 0.0: the companion's clock jumped back to the start of the run for one pass, every base
status it read in that pass was stamped at 0 s, and at its next control cycle that status was as
old as the run: "Base link lost", with the link healthy (the real-time tests' intermittent failure).

Waiting has a limit, because a companion can also die or hang, and the SITL must then show what
the rover would do (its base's watchdog stops it): a companion whose time has stood still for
``COMPANION_HANG_S`` of wall time is left behind until its time moves again, and one the world saw
exit is detached by the world (``detach_companion``).

Only the SITL uses this (``rover-companion run --sim-clock FILE``); on the rover the companion's
clock is the monotonic clock.
"""

from __future__ import annotations

import math
import mmap
import os
import struct
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol

__all__ = ["COMPANION_HANG_S", "LINES", "LINE_STALL_S", "MAX_WORLD_LEAD_S", "NOT_WATCHED", "SharedSimClock"]

MAX_WORLD_LEAD_S = 0.2  # below the 0.5 s base watchdog and status timeout, above a 50 ms control cycle
LINES = ("gps", "compass", "base")  # the serial lines from the world to the companion, in slot order
LINE_STALL_S = 1.0
"""Wall seconds the world waits for bytes the companion never reads (its port was reopened and lost
them) before it counts them lost and goes on; the kernel delivers within milliseconds otherwise."""
COMPANION_HANG_S = 2.5
"""Wall seconds the world waits for a companion whose time stands still (stopped, hung, killed
without a word) before it goes on without it, as the real world would: the base's watchdog then
stops the rover. Longer than any pause of a live process on a busy machine, and than LINE_STALL_S."""
NOT_WATCHED = -1  # a line's read count while the companion does not read it (the world does not wait for it)
# World time, companion time (s; NaN = not yet / no longer there), bytes written, bytes read, as the
# views see them: native doubles and 64-bit integers (both processes run on one machine).
_FMT = "=dd3q3q"
_SIZE = struct.calcsize(_FMT)
_WORLD = 0  # slot indexes into the double view
_COMPANION = 1
_WRITTEN = 2  # slot indexes into the integer view
_READ = _WRITTEN + len(LINES)
assert 8 * (_READ + len(LINES)) == _SIZE


class ByteCounter(Protocol):
    """What the companion's transports give the clock: the bytes read so far."""

    @property
    def bytes_in(self) -> int: ...


class SharedSimClock:
    """Time and per-line byte counts in a memory-mapped file, one writer per slot.

    The world calls ``set_world_time_s`` (with the bytes it has written per line) and asks
    ``world_may_step``; the companion reads ``world_time_s`` as its clock, names its serial lines'
    transports once (``watch_lines``) and calls ``set_companion_time_s`` after each pass.

    :param path: the file; ``create=True`` makes it (world time 0, companion absent).
    :param wall_clock: the world's wall clock, for ``LINE_STALL_S`` only.
    """

    def __init__(self, path: str | os.PathLike[str], create: bool = False,
                 wall_clock: Callable[[], float] = time.monotonic) -> None:
        self.path = Path(path)
        if create:
            tmp = self.path.with_name(f".{self.path.name}.tmp-{os.getpid()}")
            tmp.write_bytes(struct.pack(_FMT, 0.0, math.nan, *([0] * len(LINES)), *([NOT_WATCHED] * len(LINES))))
            os.replace(tmp, self.path)
        fd = os.open(self.path, os.O_RDWR)
        try:
            if os.fstat(fd).st_size != _SIZE:
                raise ValueError(f"{self.path}: not a shared simulation clock ({_SIZE} bytes expected)")
            self._map = mmap.mmap(fd, _SIZE)
        finally:
            os.close(fd)
        # One 8-byte load or store per access (memoryview copies an item with a fixed-size memcpy;
        # the map is page-aligned), so the other process never sees a slot half written.
        self._f64 = memoryview(self._map).cast("d")
        self._i64 = memoryview(self._map).cast("q")
        self._wall_clock = wall_clock
        self._watched: list[ByteCounter | None] = [None] * len(LINES)
        # World side: (time, bytes written per line) of recent steps, the bytes of each line that
        # will never be read (written before the companion opened its port), since when it waits.
        self._history: deque[tuple[float, tuple[int, ...]]] = deque()
        self._written: tuple[int, ...] = (0,) * len(LINES)
        self._never_read: list[int] | None = None
        self._stalled_since: float | None = None
        self._waiting_since: float | None = None
        self._hung_at_s: float | None = None  # the companion time that stood still COMPANION_HANG_S
        self.hangs = 0
        """Times the world stopped waiting for a companion that stood still (world side)."""
        self.lost_bytes = 0
        """Bytes the world stopped waiting for after ``LINE_STALL_S`` (world side)."""

    # ---- the world's side ----
    def world_time_s(self) -> float:
        return self._f64[_WORLD]

    def set_world_time_s(self, t_s: float, written: Sequence[int] | None = None) -> None:
        """Publish the world's time; ``written``: bytes written so far per line (``LINES`` order),
        all of them already handed to the ptys."""
        if written is not None:
            self._written = tuple(written)
            for i, n in enumerate(self._written):
                self._i64[_WRITTEN + i] = n
            history = self._history
            history.append((t_s, self._written))
            while len(history) > 1 and history[1][0] <= t_s - MAX_WORLD_LEAD_S:
                history.popleft()
        self._f64[_WORLD] = t_s

    def written_bytes(self) -> tuple[int, ...]:
        return tuple(self._i64[_WRITTEN:_WRITTEN + len(LINES)])

    def read_bytes(self) -> tuple[int, ...]:
        """Bytes the companion has read per line (``LINES`` order; ``NOT_WATCHED`` for a line it does not read)."""
        return tuple(self._i64[_READ:_READ + len(LINES)])

    def world_may_step(self, world_t_s: float) -> bool:
        """False while the world is more than MAX_WORLD_LEAD_S ahead of an attached companion, or
        a byte written more than MAX_WORLD_LEAD_S ago has not been read by it; True again once
        the companion's time has stood still for COMPANION_HANG_S of wall time (it is hung or
        dead: the world goes on without it until its time moves)."""
        companion = self.companion_time_s()
        if math.isnan(companion):
            self._never_read = None  # (re)attaching: counted afresh
            self._stalled_since = None
            self._waiting_since = self._hung_at_s = None
            return True
        if self._hung_at_s is not None:
            if companion == self._hung_at_s:
                return True
            self._hung_at_s = None  # it moves again
            self._never_read = None  # what it missed while hung is counted afresh
        if world_t_s - companion > MAX_WORLD_LEAD_S:
            self._stalled_since = None  # waiting for the companion's time, not for bytes
            now = self._wall_clock()
            if self._waiting_since is None:
                self._waiting_since = now
            elif now - self._waiting_since > COMPANION_HANG_S:
                self._hung_at_s = companion
                self._waiting_since = None
                self.hangs += 1
                return True
            return False
        self._waiting_since = None
        return self._lines_read_up_to(world_t_s - MAX_WORLD_LEAD_S)

    def detach_companion(self) -> None:
        """World side: the companion process is gone (the world saw it exit); wait for it no more."""
        self._f64[_COMPANION] = math.nan

    def _lines_read_up_to(self, t_s: float) -> bool:
        read = self.read_bytes()
        unread = [0 if r == NOT_WATCHED else w - r for w, r in zip(self._written, read, strict=True)]
        # Bytes the companion can never read (written before it opened its port, or flushed by the
        # open): the fewest ever unread since it attached. Only an overestimate, for a moment.
        if self._never_read is None:
            self._never_read = unread
        else:
            self._never_read = [min(a, b) for a, b in zip(self._never_read, unread, strict=True)]
        old = self._written_at(t_s)
        late = [i for i, (u, n, w) in enumerate(zip(unread, self._never_read, self._written, strict=True))
                if u - n > w - old[i]]
        if not late:
            self._stalled_since = None
            return True
        now = self._wall_clock()
        if self._stalled_since is None:
            self._stalled_since = now
        elif now - self._stalled_since > LINE_STALL_S:
            for i in late:
                self.lost_bytes += unread[i] - self._never_read[i]
                self._never_read[i] = unread[i]
            self._stalled_since = None
            return True
        return False

    def _written_at(self, t_s: float) -> tuple[int, ...]:
        """Bytes written per line by world time ``t_s`` (the oldest kept step if earlier)."""
        best = self._history[0][1] if self._history else self._written
        for step_t_s, written in self._history:
            if step_t_s > t_s:
                break
            best = written
        return best

    # ---- the companion's side ----
    def companion_time_s(self) -> float:
        """The time the companion has processed up to; NaN while no companion is attached."""
        return self._f64[_COMPANION]

    def watch_lines(self, **transports: ByteCounter | None) -> None:
        """The companion's transports of the world's serial lines, by name (``gps``, ``compass``, ``base``)."""
        for name, transport in transports.items():
            self._watched[LINES.index(name)] = transport

    def set_companion_time_s(self, t_s: float) -> None:
        """Processed up to ``t_s`` (NaN: detached), having read what the watched transports counted."""
        for i, transport in enumerate(self._watched):
            if transport is not None:
                self._i64[_READ + i] = transport.bytes_in
        self._f64[_COMPANION] = t_s

    def close(self) -> None:
        self._f64.release()
        self._i64.release()
        self._map.close()
