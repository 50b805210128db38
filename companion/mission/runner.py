"""The mission runner: which item of the stored mission is being driven, started, verified and completed.

Owns the progress through a mission in ArduPilot AP_Mission's shape, with the one cursor kept by
its owner: the mission store (``MissionStore.current_seq`` / ``set_current``, which
MISSION_CURRENT reports), or a ``MemoryCursor`` for a vehicle without a store. Nobody else keeps
a copy, so nothing has to be kept in step.

* ``start(first_seq)`` positions the cursor for a mission start (MISSION_START, AUTO);
* ``leg_started(seq)``: the follower drives towards nav item ``seq``: the DO_ items passed on the
  way are completed (reported reached) and the cursor moves there (started);
* ``reached(seq)``: the follower verified nav item ``seq`` (MISSION_ITEM_REACHED);
* ``complete()``: the last leg is done: the remaining DO_ items are completed and the mission is
  finished.

Each change is told through ``emit`` as ``ItemReached`` / ``CurrentChanged`` values, which the
ground-station edge turns into MISSION_ITEM_REACHED and MISSION_CURRENT. Sans-IO, no vehicle state.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from companion.mission.items import Mission, MissionItem
from companion.mission.validate import MissionError

__all__ = ["CurrentChanged", "Cursor", "ItemReached", "MemoryCursor", "MissionRunner"]


@dataclass(frozen=True, slots=True)
class ItemReached:
    seq: int


@dataclass(frozen=True, slots=True)
class CurrentChanged:
    seq: int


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


RunnerEvent = ItemReached | CurrentChanged


class MissionRunner:
    def __init__(self, mission: Mission | None, cursor: Cursor, emit: Callable[[RunnerEvent], None]) -> None:
        self.mission = mission
        self.cursor = cursor
        self.finished = False  # the last item was completed (until a new start, mission or current item)
        self._emit = emit

    @property
    def current_seq(self) -> int:
        return self.cursor.current_seq

    @property
    def count(self) -> int:
        return len(self.mission.items) if self.mission is not None else 0

    def nav_items(self) -> list[MissionItem]:
        return [item for item in self.mission.items if item.is_nav] if self.mission is not None else []

    def remaining(self) -> tuple[MissionItem, ...]:
        """The items from the cursor on (what AUTO drives)."""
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

    def replace(self, mission: Mission | None, driving: bool) -> None:
        """A new stored mission: it starts at item 1, unless it replaces the one being driven,
        which goes on at the same seq while there still is one."""
        self.mission = mission
        count = self.count
        if count and (not driving or self.cursor.current_seq > count):
            self._move(1)  # announced even when the store already put it there (a new mission: MISSION_CURRENT)
        elif not count and self.cursor.current_seq != 0 and isinstance(self.cursor, MemoryCursor):
            self.cursor.set_current(0)  # the store keeps 0 itself when its mission is empty
        self.finished = False

    def start(self, first_seq: int, restart: bool) -> None:
        """MISSION_START: from ``first_seq`` (> 0), or from item 1 when ``restart`` (finished, or not in AUTO)."""
        if first_seq > 0:
            self._move(min(first_seq, self.count), announce=False)
        elif restart:
            self._move(1, announce=False)
        self.finished = False

    def set_current(self, seq: int) -> bool:
        """DO_SET_MISSION_CURRENT / MISSION_SET_CURRENT: False (nothing changes) if there is no such item."""
        if not 1 <= seq <= self.count:
            return False
        self._move(seq)
        self.finished = False
        return True

    def leg_started(self, seq: int, first: bool = False) -> None:
        """The follower drives to nav item ``seq`` now: DO_ items passed on the way are complete."""
        if first:
            self._complete_do_items(self.current_seq, seq)
        elif seq == self.current_seq:
            return
        else:
            self._complete_do_items(self.current_seq + 1, seq)
        self._move(seq)

    def reached(self, seq: int) -> None:
        """The follower verified nav item ``seq``."""
        self._emit(ItemReached(seq))

    def complete(self) -> None:
        """The last leg is done: every item after the cursor is complete, the mission finished."""
        if self.mission is not None and self.mission.items:
            self._complete_do_items(self.current_seq + 1, self.mission.items[-1].seq + 1)
        self.finished = True

    def _complete_do_items(self, from_seq: int, to_seq: int) -> None:
        """DO_ items between two navigation items are done when the next leg starts."""
        if self.mission is None:
            return
        for item in self.mission.items:
            if from_seq <= item.seq < to_seq and not item.is_nav:
                self._emit(ItemReached(item.seq))
