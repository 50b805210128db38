"""The mission runner: which item of the stored mission is being driven, started, verified and completed.

Owns the progress through a mission in ArduPilot AP_Mission's shape, with the one cursor kept by
its owner: the mission store (``MissionStore.current_seq`` / ``set_current``, which
MISSION_CURRENT reports), or a ``MemoryCursor`` for a vehicle without a store. Nobody else keeps
a copy, so nothing has to be kept in step. It also owns the DO_JUMP counters and the queue of
DO_ and CONDITION_ items of the navigation item being driven.

A mission is walked as AP_Mission's ``get_next_cmd`` walks it: a DO_JUMP sends the walk to its
target while it has run fewer times than its repeat count (-1: always), else on to the next item;
the walk never reports a DO_JUMP (ArduPilot does not run it as a command, and sends no
MISSION_ITEM_REACHED for it). What the walk finds is a ``Visit``: one navigation item and the
DO_/CONDITION_ items met on the way to it, which run while the rover drives to it (AP_Mission runs
the "do" commands between two navigation commands while the second is active).

* ``plan(from_seq)``: the visits ahead (a lookahead: no counter changes) up to one that waits
  (a hold time, NAV_LOITER_TIME, NAV_DELAY), ends the mission (NAV_RETURN_TO_LAUNCH,
  NAV_LOITER_UNLIM, no navigation item left) or ``SEGMENT_VISITS``, and never past a DO_SET_REVERSE
  that changes the direction (``Plan.reverse``: backwards or forwards): what one follower drives;
* ``visit_started(visit, now_s)``: the rover drives to (or waits at) that visit now: its jump
  counters are committed, the cursor moves there (MISSION_CURRENT), its DO_ items run in order,
  each reported reached; a CONDITION_ item holds back the ones after it until ``tick`` verifies it
  (CONDITION_DELAY: its time since it started; CONDITION_DISTANCE: within its distance of the
  visit's location). Items still held back when the next visit starts are dropped, as ArduPilot
  drops them;
* ``reached(seq)``: a navigation item is verified (MISSION_ITEM_REACHED);
* ``complete(trailing)``: the mission is done: the DO_ items after the last visit run, every item
  after the cursor is reported reached (MAVSDK counts a mission finished when the last seq was
  reached), and the runner is finished.

Each change is told through ``emit``: ``ItemReached`` / ``CurrentChanged`` (the ground-station edge
makes MISSION_ITEM_REACHED and MISSION_CURRENT), and the DO_ items' effects as typed requests
(``ServoOutput``, ``RelayOutput``, ``HomeRequest``) the vehicle carries out. Sans-IO, no vehicle
state, no clock of its own (times come in).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from companion.mission import items as mi
from companion.mission.items import Mission, MissionItem
from companion.mission.validate import MissionError

__all__ = ["CurrentChanged", "Cursor", "HomeRequest", "ItemReached", "MemoryCursor", "MissionRunner", "Plan",
           "RelayOutput", "ServoOutput", "Visit", "delays_until_time_of_day", "seconds_until_utc", "wait_s"]

S_PER_DAY = 86400.0

SEGMENT_VISITS = 32  # visits one follower is built for; a longer run (a lap repeated forever) is planned again
WALK_STEPS_MAX = 100_000  # items a walk reads before it gives up on finding a navigation item (nested DO laps)
JUMP_FOREVER = -1
SPEED_DEFAULT = -2.0


@dataclass(frozen=True, slots=True)
class ItemReached:
    seq: int


@dataclass(frozen=True, slots=True)
class CurrentChanged:
    seq: int


@dataclass(frozen=True, slots=True)
class ServoOutput:
    """DO_SET_SERVO (``repeat`` None) or DO_REPEAT_SERVO: ``pwm_us`` on ``channel``, and the trim in turn for
    ``repeat`` cycles of ``cycle_s`` (-1 for ever)."""

    seq: int
    channel: int
    pwm_us: int
    repeat: int | None = None  # None: DO_SET_SERVO
    cycle_s: float = 0.0


@dataclass(frozen=True, slots=True)
class RelayOutput:
    """DO_SET_RELAY (``repeat`` None: set ``state``) or DO_REPEAT_RELAY (toggle ``repeat`` cycles of ``cycle_s``,
    -1 for ever)."""

    seq: int
    relay: int
    state: int  # 0 off, 1 on, another whole number toggles (DO_SET_RELAY)
    repeat: int | None = None  # None: DO_SET_RELAY
    cycle_s: float = 0.0


@dataclass(frozen=True, slots=True)
class HomeRequest:
    """DO_SET_HOME: home where the rover is (``use_current``) or at the item's location."""

    seq: int
    use_current: bool
    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True, slots=True)
class Visit:
    """One navigation item the walk reached, the DO_/CONDITION_ items met on the way (in order), and the
    jump counters once the walk got there."""

    nav: MissionItem
    dos: tuple[MissionItem, ...]
    jumps: tuple[tuple[int, int], ...]  # (DO_JUMP seq, times taken), sorted

    @property
    def next_seq(self) -> int:
        """Where the walk to the visit after this one starts."""
        return self.nav.seq + 1


@dataclass(frozen=True, slots=True)
class Plan:
    """The visits ahead: ``ends`` when the last of them ends the mission (or there is none), with the DO_
    items after the last navigation item (``trailing``, run at the end), all driven in one direction."""

    visits: tuple[Visit, ...]
    ends: bool
    trailing: tuple[MissionItem, ...] = ()
    reverse: bool = False  # DO_SET_REVERSE in effect while its visits are driven (a plan never changes it)


def wait_s(item: MissionItem, utc_s_of_day: float | None = None) -> float:
    """How long a navigation item holds the rover at its goal once there: a waypoint's hold time,
    NAV_LOITER_TIME's and NAV_DELAY's time, NAV_LOITER_UNLIM for ever; 0 for one driven through.
    A NAV_DELAY until a time of day waits until then from ``utc_s_of_day`` (now), and not at all
    when the time is not known (as ArduPilot without a clock)."""
    if item.command == mi.MAV_CMD_NAV_LOITER_UNLIM:
        return math.inf
    if delays_until_time_of_day(item):
        if utc_s_of_day is None:
            return 0.0
        return seconds_until_utc(item.param2, item.param3, item.param4, utc_s_of_day)
    if item.command in (mi.MAV_CMD_NAV_WAYPOINT, mi.MAV_CMD_NAV_LOITER_TIME, mi.MAV_CMD_NAV_DELAY):
        return max(0.0, item.param1)
    return 0.0


def delays_until_time_of_day(item: MissionItem) -> bool:
    """NAV_DELAY with param1 -1: wait until the UTC time of day in param2-4 (hour, minute, second)."""
    return item.command == mi.MAV_CMD_NAV_DELAY and item.param1 == -1.0


def seconds_until_utc(hour: float, minute: float, second: float, utc_s_of_day: float) -> float:
    """Seconds from ``utc_s_of_day`` until the next time of day matching hour:minute:second, where -1
    leaves a field out, as ArduPilot's AP_RTC::get_time_utc: the largest field given sets the period
    (hour: a day; minute: the next hour; second: the next minute). A field below the largest given
    that is -1 counts as 0 (ArduPilot adds the -1 in, a second or a minute early). 0 when it is now."""
    fields = (hour, minute, second)
    largest = next((k for k, v in enumerate(fields) if v != -1.0), None)
    if largest is None:
        return 0.0
    period_s = (S_PER_DAY, 3600.0, 60.0)[largest]
    target_s = sum(max(0.0, v) * unit for v, unit in zip(fields[largest:], (3600.0, 60.0, 1.0)[largest:],
                                                               strict=True))
    return (target_s - utc_s_of_day % period_s) % period_s


def waits(item: MissionItem) -> bool:
    return item.command in (mi.MAV_CMD_NAV_LOITER_TIME, mi.MAV_CMD_NAV_LOITER_UNLIM, mi.MAV_CMD_NAV_DELAY) \
        or wait_s(item) > 0.0


def ends_mission(item: MissionItem) -> bool:
    """Nothing after it is driven: RTL stops at home (as the followers drive it), LOITER_UNLIM never ends."""
    return item.command in (mi.MAV_CMD_NAV_RETURN_TO_LAUNCH, mi.MAV_CMD_NAV_LOITER_UNLIM)


def _direction_after(dos: tuple[MissionItem, ...], reverse: bool) -> bool:
    """Backwards (True) or forwards once ``dos`` have run: their last DO_SET_REVERSE, else as before."""
    for item in dos:
        if item.command == mi.MAV_CMD_DO_SET_REVERSE:
            reverse = item.param1 == 1.0
    return reverse


class Cursor(Protocol):
    """Where the one cursor lives (the mission store)."""

    @property
    def current_seq(self) -> int: ...

    def set_current(self, seq: int) -> None: ...


class MemoryCursor:
    """The cursor of a vehicle that has no mission store (benches, unit tests)."""

    def __init__(self, seq: int = 1) -> None:
        self._seq = seq

    @property
    def current_seq(self) -> int:
        return self._seq

    def set_current(self, seq: int) -> None:
        self._seq = seq


RunnerEvent = ItemReached | CurrentChanged | ServoOutput | RelayOutput | HomeRequest


@dataclass(slots=True)
class _DoQueue:
    """The DO_/CONDITION_ items of the visit being driven, not yet run; the condition at the head started at
    ``since_s``."""

    items: list[MissionItem] = field(default_factory=list)
    since_s: float = 0.0


class MissionRunner:
    def __init__(self, mission: Mission | None, cursor: Cursor, emit: Callable[[RunnerEvent], None]) -> None:
        self.mission = mission
        self.cursor = cursor
        self.finished = False  # the last item was completed (until a new start, mission or current item)
        self.speed_mps: float | None = None  # the last DO_CHANGE_SPEED run (None: the mission's or default)
        self.reverse = False  # the last DO_SET_REVERSE run: the rover drives backwards along its legs
        self._emit = emit
        self._jumps: dict[int, int] = {}  # DO_JUMP seq -> times taken since the mission started
        self._queue = _DoQueue()

    @property
    def current_seq(self) -> int:
        return self.cursor.current_seq

    @property
    def count(self) -> int:
        return len(self.mission.items) if self.mission is not None else 0

    @property
    def jump_counts(self) -> dict[int, int]:
        """How often each DO_JUMP was taken since the mission started (a copy)."""
        return dict(self._jumps)

    def nav_items(self) -> list[MissionItem]:
        return [item for item in self.mission.items if item.is_nav] if self.mission is not None else []

    def remaining(self) -> tuple[MissionItem, ...]:
        """The items from the cursor on, in seq order (jumps not followed)."""
        if self.mission is None:
            return ()
        return tuple(item for item in self.mission.items if item.seq >= self.current_seq)

    def _move(self, seq: int, announce: bool = True) -> None:
        if seq != self.cursor.current_seq:
            # A store holding another mission than the one handed to the vehicle refuses: its cursor stays.
            with contextlib.suppress(MissionError):
                self.cursor.set_current(seq)
        if announce:
            self._emit(CurrentChanged(seq))

    def _reset_run(self) -> None:
        self._jumps.clear()
        self._queue = _DoQueue()
        self.speed_mps = None
        self.reverse = False

    def replace(self, mission: Mission | None, driving: bool) -> None:
        """A new stored mission: it starts at item 1, unless it replaces the one being driven,
        which goes on at the same seq while there still is one."""
        self.mission = mission
        count = self.count
        if not driving:
            self._reset_run()
        else:
            self._queue = _DoQueue()
            self._jumps = {seq: n for seq, n in self._jumps.items() if seq <= count}
        if count and (not driving or self.cursor.current_seq > count):
            self._move(1)  # announced even when the store already put it there (a new mission: MISSION_CURRENT)
        elif not count and self.cursor.current_seq != 0 and isinstance(self.cursor, MemoryCursor):
            self.cursor.set_current(0)  # the store keeps 0 itself when its mission is empty
        self.finished = False

    def start(self, first_seq: int, restart: bool) -> None:
        """MISSION_START: from ``first_seq`` (> 0), or from item 1 when ``restart`` (finished, or not in AUTO).
        A start from an item, or a restart, begins a new run: the jump counters start again (AP_Mission's
        init_jump_tracking)."""
        if first_seq > 0:
            self._reset_run()
            self._move(min(first_seq, self.count), announce=False)
        elif restart:
            self._reset_run()
            self._move(1, announce=False)
        self.finished = False

    def set_current(self, seq: int) -> bool:
        """DO_SET_MISSION_CURRENT / MISSION_SET_CURRENT: False (nothing changes) if there is no such item."""
        if not 1 <= seq <= self.count:
            return False
        self._queue = _DoQueue()
        self._move(seq)
        self.finished = False
        return True

    # ----- walking the mission ----------------------------------------------------------------
    def _walk(self, from_seq: int, jumps: dict[int, int]) -> tuple[Visit | None, tuple[MissionItem, ...]]:
        """The next visit from ``from_seq``, following DO_JUMPs (``jumps`` is updated), or None and the DO_
        items left before the end."""
        items = self.mission.items if self.mission is not None else ()
        dos: list[MissionItem] = []
        seq = max(1, from_seq)  # a cursor at 0 (home) starts at the first item
        for _ in range(WALK_STEPS_MAX):
            if not 1 <= seq <= len(items):
                break
            item = items[seq - 1]
            if item.command == mi.MAV_CMD_DO_JUMP:
                target, repeat = int(item.param1), int(item.param2)
                taken = jumps.get(item.seq, 0)
                if repeat == JUMP_FOREVER or taken < repeat:
                    if repeat != JUMP_FOREVER:
                        jumps[item.seq] = taken + 1
                    seq = target
                else:
                    seq += 1
                continue
            if item.is_nav:
                return Visit(item, tuple(dos), tuple(sorted(jumps.items()))), ()
            dos.append(item)
            seq += 1
        return None, tuple(dos)

    def plan(self, from_seq: int | None = None, max_visits: int = SEGMENT_VISITS, through_waits: bool = False) -> Plan:
        """The visits ahead from ``from_seq`` (the cursor by default), without changing any counter; up to the
        first that waits unless ``through_waits`` (the fence check's view of every leg), and up to the last
        before one whose DO_SET_REVERSE changes the direction (the rover stops to change it)."""
        jumps = dict(self._jumps)
        seq = self.current_seq if from_seq is None else from_seq
        visits: list[Visit] = []
        reverse = self.reverse
        while len(visits) < max_visits:
            visit, trailing = self._walk(seq, jumps)
            if visit is None:
                return Plan(tuple(visits), ends=True, trailing=trailing, reverse=reverse)
            direction = _direction_after(visit.dos, reverse)
            if visits and direction != reverse and not through_waits:
                return Plan(tuple(visits), ends=False, reverse=reverse)
            reverse = direction
            visits.append(visit)
            if ends_mission(visit.nav):
                return Plan(tuple(visits), ends=True, reverse=reverse)
            if waits(visit.nav) and not through_waits:
                break
            seq = visit.next_seq
        return Plan(tuple(visits), ends=False, reverse=reverse)

    # ----- driving --------------------------------------------------------------------------
    def visit_started(self, visit: Visit, now_s: float) -> None:
        """The rover drives to (or waits at) ``visit`` now: counters committed, cursor moved (announced),
        its DO_ items run up to the first CONDITION_ item not yet verified."""
        self._jumps = dict(visit.jumps)
        # The direction is the leg's, chosen as it starts (the rover stopped for it): no condition delays it.
        self.reverse = _direction_after(visit.dos, self.reverse)
        self._move(visit.nav.seq)
        self._queue = _DoQueue(list(visit.dos), now_s)
        self.finished = False
        self._run_queue(now_s, None)

    def tick(self, now_s: float, wp_dist_m: float | None) -> None:
        """Once a control cycle in AUTO: verify the CONDITION_ item holding the queue back, if any.

        :param wp_dist_m: the distance to the visit's location (None: not known)."""
        if self._queue.items:
            self._run_queue(now_s, wp_dist_m)

    def _run_queue(self, now_s: float, wp_dist_m: float | None) -> None:
        queue = self._queue
        while queue.items:
            item = queue.items[0]
            if item.command == mi.MAV_CMD_CONDITION_DELAY and now_s - queue.since_s < item.param1:
                return
            if item.command == mi.MAV_CMD_CONDITION_DISTANCE and (wp_dist_m is None or wp_dist_m > item.param1):
                return
            queue.items.pop(0)
            queue.since_s = now_s  # a condition after this one starts now
            self._run(item)

    def _run(self, item: MissionItem, report: bool = True) -> None:
        """Carry out one DO_/CONDITION_ item (verified) and report it reached."""
        command = item.command
        if command == mi.MAV_CMD_DO_CHANGE_SPEED:
            if item.param2 > 0.0:
                self.speed_mps = item.param2
            elif item.param2 == SPEED_DEFAULT:
                self.speed_mps = None
        elif command == mi.MAV_CMD_DO_SET_SERVO:
            self._emit(ServoOutput(item.seq, int(item.param1), int(item.param2)))
        elif command == mi.MAV_CMD_DO_REPEAT_SERVO:
            self._emit(ServoOutput(item.seq, int(item.param1), int(item.param2), int(item.param3), item.param4))
        elif command == mi.MAV_CMD_DO_SET_RELAY:
            self._emit(RelayOutput(item.seq, int(item.param1), int(item.param2)))
        elif command == mi.MAV_CMD_DO_REPEAT_RELAY:
            self._emit(RelayOutput(item.seq, int(item.param1), 2, int(item.param2), item.param3))
        elif command == mi.MAV_CMD_DO_SET_HOME:
            self._emit(HomeRequest(item.seq, item.param1 == 1.0, item.lat_deg, item.lon_deg, item.alt_m))
        if report:
            self._emit(ItemReached(item.seq))

    def reached(self, seq: int) -> None:
        """The follower verified nav item ``seq``."""
        self._emit(ItemReached(seq))

    def complete(self, trailing: tuple[MissionItem, ...] = ()) -> None:
        """The last visit is done: the DO_ items after it run (``trailing``, from ``plan``), every item after
        the cursor is reported reached, and the mission is finished."""
        self._queue = _DoQueue()
        for item in trailing:
            self._run(item, report=False)  # a condition at the end holds nothing back any more
        if self.mission is not None:
            for item in self.mission.items:  # in seq order: the last reported is the last item
                if item.seq > self.current_seq:
                    self._emit(ItemReached(item.seq))
        self.finished = True

    def leg_started(self, seq: int, now_s: float = 0.0, first: bool = False) -> None:
        """The follower drives to nav item ``seq`` now (a caller without a plan): the visit the walk
        finds there is started. ``first``: the walk starts at the cursor, else after it."""
        if not first and seq == self.current_seq:
            return
        jumps = dict(self._jumps)
        start = self.current_seq if first else self.current_seq + 1
        visit, _ = self._walk(start, jumps)
        if visit is not None and visit.nav.seq == seq:
            self.visit_started(visit, now_s)
        else:
            self._move(seq)
