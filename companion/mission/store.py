"""The persistent mission, fence and rally points: what the vehicle keeps, validated and on disk.

This module owns ``MissionStore``, the one place the companion keeps the three lists a ground
station can upload (as ArduPilot keeps them in one library, AP_Mission and its fence and rally
siblings), the rules for fence and rally items, and the on-disk format. It knows nothing of
MAVLink messages or transfers: the mission protocol (``protocol.py``) calls ``replace`` when an
upload has completed, and the vehicle reads ``mission()`` and ``current_seq``.

Contents, per MAV_MISSION_TYPE (``MISSION_TYPES``):

* 0 mission: home at seq 0, then the planned items 1..N (``validate.validate_mission``). An
  empty tuple means "no mission and no home"; clearing a mission keeps its home (count 1), as
  ArduPilot does, because home is not part of the plan.
* 1 fence: seq 0..N-1, each FENCE_POLYGON_VERTEX_INCLUSION (5001) / _EXCLUSION (5002) with
  param1 = the polygon's vertex count (>= 3, the same on every vertex, the vertices of one
  polygon consecutive), FENCE_CIRCLE_INCLUSION (5003) / _EXCLUSION (5004) with param1 = radius
  in metres (> 0), or at most one FENCE_RETURN_POINT (5000). Altitude is not used.
* 2 rally: seq 0..N-1, each NAV_RALLY_POINT (5100) with a finite altitude.

Every fence and rally item needs a global frame and a valid latitude/longitude; errors are
``MissionError`` with the MAV_MISSION_RESULT a ground station understands (``result_code``).

Persistence: with a state directory, each type lives in its own JSON file (``FILE_NAMES``),
written through the runtime's IO port (``companion.io.storage.StateDir``: atomic, so a crash
leaves the old file or the new one). The port never raises: a write the disk refuses (full,
read-only, failing) comes back as a ``WriteFailed`` value, and so do ``replace``, ``clear`` and
``set_home``, which return None when the change is on the disk. ``replace`` validates first
(``MissionError``, raised: a bad list is the peer's fault, and the protocol turns it into its
result code) and writes second, and changes memory only after the file is written, so an
invalid list or a refused write changes nothing: the mission protocol then answers
MAV_MISSION_ERROR and the old list stays in force. ``begin_replace`` is ``replace`` for a port
that writes off the loop (the rover's): it returns the write's ``PendingWrite`` and keeps the list
when its result comes; a home set while such a write is in flight is written after it (never the
old items over the new). ``set_home`` is the exception: home is the
vehicle's, not the plan's, and it is in force whether or not the disk takes it, so the store
keeps the new home (downloads show it at seq 0) and returns the failure for the ground station
to be told (a background port's failure comes later, from ``take_failures``); ``unsaved`` lists
the types whose memory differs from their file. ``load`` reads the files at start; a file that
cannot be read (an I/O error) or does not validate (truncated, garbage, another
schema, another version) leaves that type empty, is renamed to ``<name>.corrupt-<UTC time>`` (kept for a person
to look at, not overwritten by the next save; ``StateDir.set_aside``) and its problem is logged
and kept in ``load_errors`` (the runtime says them by STATUSTEXT to every ground station that
connects): never a crash, never a half-loaded list, and the other types load as usual.

File format (version ``STORE_VERSION``): ``{"format": STORE_FORMAT, "version": 1,
"mission_type": t, "items": [{"seq", "command", "frame", "params": [p1..p4], "lat_deg",
"lon_deg", "alt_m", "autocontinue"}, ...]}``; a NaN param is written as null (JSON has no NaN).
Floats are written exactly (shortest repr), so a reload gives equal items. The mission's file
also holds ``"home": {"lat_deg", "lon_deg", "alt_m", "locked"}`` (or null): the vehicle's home
(``SavedHome``), which is not the uploaded seq 0. A ground station may upload a stale or planned
seq 0 (the vehicle keeps its own home then, and says so); a restart must come back with the home
the vehicle had, and with its lock (a DO_SET_HOME home is not moved by the next arming), not with
the seq 0 of the last upload. Home and mission are in one file, written by one atomic write, so a
crash never leaves a home of one state beside the items of another. When no home was set
(``"home": null``, e.g. a plan stored by ``sitl`` before the first fix, or a file from before the
key) the stored seq 0 is the home after a restart, unless it is 0, 0, as before the key.

``current_seq`` (the mission item being flown, 1..N; 0 when there are no items) is kept in
memory only: after a restart the mission begins again at item 1, as ArduPilot does with its
default MIS_RESTART = 0. A new mission keeps the current item when it is still in range,
otherwise it goes back to item 1.
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.io.storage import PendingWrite, StateDir, StateWriter, WriteFailed
from companion.mission import items as mi
from companion.mission.items import Mission, MissionItem
from companion.mission.validate import (
    GLOBAL_FRAMES,
    MAV_MISSION_ERROR,
    MAV_MISSION_INVALID_PARAM1,
    MAV_MISSION_INVALID_PARAM5_X,
    MAV_MISSION_INVALID_PARAM6_Y,
    MAV_MISSION_INVALID_PARAM7,
    MAV_MISSION_INVALID_SEQUENCE,
    MAV_MISSION_UNSUPPORTED,
    MAV_MISSION_UNSUPPORTED_FRAME,
    MissionError,
    command_label,
    validate_item,
    validate_mission,
)

log = logging.getLogger(__name__)

PathLike = str | os.PathLike[str]

MAV_MISSION_TYPE_MISSION = 0
MAV_MISSION_TYPE_FENCE = 1
MAV_MISSION_TYPE_RALLY = 2
MISSION_TYPES = (MAV_MISSION_TYPE_MISSION, MAV_MISSION_TYPE_FENCE, MAV_MISSION_TYPE_RALLY)
MAV_MISSION_NO_SPACE = 4

MISSION_TYPE_NAMES = {
    MAV_MISSION_TYPE_MISSION: "mission",
    MAV_MISSION_TYPE_FENCE: "fence",
    MAV_MISSION_TYPE_RALLY: "rally",
}

MAV_CMD_NAV_FENCE_RETURN_POINT = 5000
MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION = 5001
MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION = 5002
MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION = 5003
MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION = 5004
MAV_CMD_NAV_RALLY_POINT = 5100

FENCE_POLYGON_COMMANDS = frozenset(
    {MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION}
)
FENCE_CIRCLE_COMMANDS = frozenset({MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION})
FENCE_COMMANDS = FENCE_POLYGON_COMMANDS | FENCE_CIRCLE_COMMANDS | {MAV_CMD_NAV_FENCE_RETURN_POINT}
RALLY_COMMANDS = frozenset({MAV_CMD_NAV_RALLY_POINT})

_FENCE_NAMES = {
    MAV_CMD_NAV_FENCE_RETURN_POINT: "FENCE_RETURN_POINT",
    MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION: "FENCE_POLYGON_VERTEX_INCLUSION",
    MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION: "FENCE_POLYGON_VERTEX_EXCLUSION",
    MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION: "FENCE_CIRCLE_INCLUSION",
    MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION: "FENCE_CIRCLE_EXCLUSION",
    MAV_CMD_NAV_RALLY_POINT: "RALLY_POINT",
}

# Capacity, as MISSION_COUNT counts it (the mission's count includes home). 1000 leaves room for
# the 700-waypoint link benchmark plus home; ArduPilot's fence and rally limits are of this order.
DEFAULT_MAX_ITEMS: Mapping[int, int] = {
    MAV_MISSION_TYPE_MISSION: 1000,
    MAV_MISSION_TYPE_FENCE: 256,
    MAV_MISSION_TYPE_RALLY: 100,
}
MIN_POLYGON_VERTICES = 3
# A fence circle wider than this is a typo or garbage, not a rover's work area (the local
# east/north geometry the fence is tested in assumes a few tens of kilometres at most).
MAX_CIRCLE_RADIUS_M = 100_000.0

STORE_FORMAT = "rover-companion-mission-store"
STORE_VERSION = 1
FILE_NAMES = {
    MAV_MISSION_TYPE_MISSION: "mission.json",
    MAV_MISSION_TYPE_FENCE: "fence.json",
    MAV_MISSION_TYPE_RALLY: "rally.json",
}


@dataclass(frozen=True, slots=True)
class SavedHome:
    """The vehicle's home as it is kept across a restart: where, and whether a ground station fixed
    it (DO_SET_HOME: arming no longer moves it)."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0
    locked: bool = False


def mission_type_name(mission_type: int) -> str:
    """'mission', 'fence', 'rally', or 'mission type 7' for an unknown one."""
    return MISSION_TYPE_NAMES.get(mission_type, f"mission type {mission_type}")


def _check_type(mission_type: int) -> None:
    if mission_type not in MISSION_TYPES:
        raise ValueError(f"unknown mission type {mission_type} (known: 0 mission, 1 fence, 2 rally)")


def _label(command: int) -> str:
    name = _FENCE_NAMES.get(command)
    return f"{name} ({command})" if name else command_label(command)


# ---------------------------------------------------------------------------------------------
# Validation of fence and rally items (mission items: validate.py)


def _bad(item: MissionItem, source: str, problem: str, code: int) -> MissionError:
    return MissionError(source, problem, seq=item.seq, result_code=code)


def _validate_position(item: MissionItem, source: str) -> None:
    if item.frame not in GLOBAL_FRAMES:
        frames = ", ".join(str(f) for f in sorted(GLOBAL_FRAMES))
        raise _bad(
            item,
            source,
            f"frame {item.frame} is not supported for {_label(item.command)} (use a global frame: {frames})",
            MAV_MISSION_UNSUPPORTED_FRAME,
        )
    if not math.isfinite(item.lat_deg) or abs(item.lat_deg) > 90.0:
        raise _bad(item, source, f"latitude {item.lat_deg} is outside -90..90", MAV_MISSION_INVALID_PARAM5_X)
    if not math.isfinite(item.lon_deg) or abs(item.lon_deg) > 180.0:
        raise _bad(item, source, f"longitude {item.lon_deg} is outside -180..180", MAV_MISSION_INVALID_PARAM6_Y)


def validate_fence_item(item: MissionItem, source: str) -> None:
    """Raise MissionError unless ``item`` is a fence vertex, circle or return point we accept."""
    if item.command not in FENCE_COMMANDS:
        supported = ", ".join(_label(c) for c in sorted(FENCE_COMMANDS))
        raise _bad(
            item,
            source,
            f"{_label(item.command)} is not a fence item (supported: {supported})",
            MAV_MISSION_UNSUPPORTED,
        )
    _validate_position(item, source)
    if item.command in FENCE_POLYGON_COMMANDS:
        count = item.param1
        if not math.isfinite(count) or count != int(count) or count < MIN_POLYGON_VERTICES:
            raise _bad(
                item,
                source,
                f"vertex count (param1) {count} must be a whole number of at least {MIN_POLYGON_VERTICES}",
                MAV_MISSION_INVALID_PARAM1,
            )
    elif item.command in FENCE_CIRCLE_COMMANDS:
        radius_m = item.param1
        if not math.isfinite(radius_m) or radius_m <= 0.0 or radius_m > MAX_CIRCLE_RADIUS_M:
            raise _bad(item, source, f"radius (param1) {radius_m:g} m must be above 0 and at most "
                       f"{MAX_CIRCLE_RADIUS_M:g} m", MAV_MISSION_INVALID_PARAM1)


def validate_rally_item(item: MissionItem, source: str) -> None:
    """Raise MissionError unless ``item`` is a rally point with a valid position."""
    if item.command not in RALLY_COMMANDS:
        raise _bad(
            item,
            source,
            f"{_label(item.command)} is not a rally item (supported: {_label(MAV_CMD_NAV_RALLY_POINT)})",
            MAV_MISSION_UNSUPPORTED,
        )
    _validate_position(item, source)
    if not math.isfinite(item.alt_m):
        raise _bad(item, source, f"altitude {item.alt_m} is not a finite number", MAV_MISSION_INVALID_PARAM7)


def validate_upload_item(mission_type: int, item: MissionItem, source: str = "upload") -> None:
    """The per-item check of an upload, as each item arrives: the right result code at once.

    Mission seq 0 is home and must be a NAV_WAYPOINT; the other mission items follow
    ``validate.validate_item``; fence and rally items follow the rules of this module.
    """
    _check_type(mission_type)
    if mission_type == MAV_MISSION_TYPE_FENCE:
        validate_fence_item(item, source)
    elif mission_type == MAV_MISSION_TYPE_RALLY:
        validate_rally_item(item, source)
    else:
        if item.seq == 0 and item.command != mi.MAV_CMD_NAV_WAYPOINT:
            raise _bad(
                item,
                source,
                f"seq 0 is home and must be a NAV_WAYPOINT (16), not {_label(item.command)}",
                MAV_MISSION_UNSUPPORTED,
            )
        validate_item(item, source, where="home" if item.seq == 0 else None)


def _validate_sequence(items: tuple[MissionItem, ...], source: str) -> None:
    for index, item in enumerate(items):
        if item.seq != index:
            raise MissionError(
                source,
                f"seq {item.seq} found where seq {index} was expected (items must be numbered 0..N-1 in order)",
                seq=item.seq,
                result_code=MAV_MISSION_INVALID_SEQUENCE,
            )


def validate_fence(items: tuple[MissionItem, ...], source: str) -> None:
    """Raise MissionError unless ``items`` is a whole fence: valid items, complete polygons."""
    _validate_sequence(items, source)
    return_points = 0
    index = 0
    while index < len(items):
        item = items[index]
        validate_fence_item(item, source)
        if item.command == MAV_CMD_NAV_FENCE_RETURN_POINT:
            return_points += 1
            if return_points > 1:
                raise _bad(item, source, "a fence has at most one return point", MAV_MISSION_ERROR)
        if item.command not in FENCE_POLYGON_COMMANDS:
            index += 1
            continue
        count = int(item.param1)
        polygon = items[index : index + count]
        for vertex in polygon:
            validate_fence_item(vertex, source)
            if vertex.command != item.command or vertex.param1 != item.param1:
                raise _bad(
                    vertex,
                    source,
                    f"polygon starting at seq {item.seq} has {count} vertices ({_label(item.command)}), "
                    f"but seq {vertex.seq} is {_label(vertex.command)} with count {vertex.param1:g}",
                    MAV_MISSION_INVALID_PARAM1,
                )
        if len(polygon) < count:
            last = items[-1]
            raise _bad(
                last,
                source,
                f"polygon starting at seq {item.seq} needs {count} vertices but the fence ends after {len(polygon)}",
                MAV_MISSION_INVALID_PARAM1,
            )
        index += count


def validate_rally(items: tuple[MissionItem, ...], source: str) -> None:
    """Raise MissionError unless ``items`` are rally points numbered 0..N-1."""
    _validate_sequence(items, source)
    for item in items:
        validate_rally_item(item, source)


def as_mission(items: tuple[MissionItem, ...]) -> Mission | None:
    """The Mission (home + items) of a type-0 list, or None for an empty list."""
    if not items:
        return None
    return Mission(home=items[0], items=items[1:])


def validate_items(mission_type: int, items: tuple[MissionItem, ...], source: str) -> None:
    """Raise MissionError unless ``items`` is a complete, valid list of ``mission_type``."""
    _check_type(mission_type)
    if mission_type == MAV_MISSION_TYPE_FENCE:
        validate_fence(items, source)
    elif mission_type == MAV_MISSION_TYPE_RALLY:
        validate_rally(items, source)
    else:
        mission = as_mission(items)
        if mission is not None:
            validate_mission(mission, source)


# ---------------------------------------------------------------------------------------------
# File format


def _item_to_json(item: MissionItem) -> dict[str, Any]:
    params = (item.param1, item.param2, item.param3, item.param4)
    return {
        "seq": item.seq,
        "command": item.command,
        "frame": item.frame,
        "params": [None if math.isnan(p) else p for p in params],
        "lat_deg": item.lat_deg,
        "lon_deg": item.lon_deg,
        "alt_m": item.alt_m,
        "autocontinue": item.autocontinue,
    }


def format_store_file(mission_type: int, items: tuple[MissionItem, ...], home: SavedHome | None = None) -> str:
    """The JSON text of one type's file (the mission's holds the vehicle's ``home`` too), one item a
    line. One call of json's C encoder: ``indent`` takes its pure-Python one, 4 times slower (22 ms
    for 1000 items on an idle 2-core VM), in the loop that must answer a kill at once."""
    doc: dict[str, Any] = {"format": STORE_FORMAT, "version": STORE_VERSION, "mission_type": mission_type}
    if mission_type == MAV_MISSION_TYPE_MISSION:
        doc["home"] = None if home is None else {"lat_deg": home.lat_deg, "lon_deg": home.lon_deg,
                                                 "alt_m": home.alt_m, "locked": home.locked}
    doc["items"] = [_item_to_json(item) for item in items]
    # Items hold numbers, booleans and nulls only (no strings, no nested objects): "}, {" is
    # always the boundary between two of them.
    return json.dumps(doc, allow_nan=False).replace("}, {", "},\n {").replace('"items": [{', '"items": [\n {') + "\n"


def parse_saved_home(text: str, source: str) -> SavedHome | None:
    """The vehicle's home of a mission file's text (valid by ``parse_store_file`` first): its
    ``home``; when that is null or missing, seq 0 unless it is 0, 0; else None. MissionError if
    malformed."""
    doc = json.loads(text)
    raw = doc.get("home")
    if raw is None:  # never set (or a file from before the key): the stored seq 0, as it always was
        items = doc["items"]
        if not items or not (items[0]["lat_deg"] or items[0]["lon_deg"]):
            return None
        return SavedHome(float(items[0]["lat_deg"]), float(items[0]["lon_deg"]), float(items[0]["alt_m"]))
    try:
        if not isinstance(raw, dict) or not isinstance(raw.get("locked"), bool):
            raise ValueError("'home' must be an object with 'locked' true or false")
        home = SavedHome(_number(raw, "lat_deg", "home"), _number(raw, "lon_deg", "home"),
                         _number(raw, "alt_m", "home"), raw["locked"])
    except ValueError as exc:
        raise MissionError(source, str(exc)) from None
    if not (math.isfinite(home.lat_deg) and abs(home.lat_deg) <= 90.0 and math.isfinite(home.lon_deg)
            and abs(home.lon_deg) <= 180.0 and math.isfinite(home.alt_m)):
        raise MissionError(source, f"home {home.lat_deg}, {home.lon_deg} is not a position")
    return home


def _number(raw: dict[str, Any], key: str, where: str) -> float:
    value = raw.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{where}: {key!r} must be a number")
    return float(value)


def _integer(raw: dict[str, Any], key: str, where: str) -> int:
    value = raw.get(key)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{where}: {key!r} must be an integer")
    return value


def _item_from_json(raw: Any, index: int) -> MissionItem:
    where = f"items[{index}]"
    if not isinstance(raw, dict):
        raise ValueError(f"{where} must be an object")
    params = raw.get("params")
    if not isinstance(params, list) or len(params) != 4:
        raise ValueError(f"{where}: 'params' must be a list of 4 numbers or nulls")
    values: list[float] = []
    for value in params:
        if value is None:
            values.append(math.nan)
        elif isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{where}: 'params' must hold numbers or nulls")
        else:
            values.append(float(value))
    autocontinue = raw.get("autocontinue")
    if not isinstance(autocontinue, bool):
        raise ValueError(f"{where}: 'autocontinue' must be true or false")
    return MissionItem(
        seq=_integer(raw, "seq", where),
        command=_integer(raw, "command", where),
        frame=_integer(raw, "frame", where),
        param1=values[0],
        param2=values[1],
        param3=values[2],
        param4=values[3],
        lat_deg=_number(raw, "lat_deg", where),
        lon_deg=_number(raw, "lon_deg", where),
        alt_m=_number(raw, "alt_m", where),
        autocontinue=autocontinue,
    )


def parse_store_file(text: str, mission_type: int, source: str) -> tuple[MissionItem, ...]:
    """Items from one type's file text; MissionError (naming ``source``) if it is not a valid file."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MissionError(source, f"not valid JSON ({exc.msg}, line {exc.lineno} column {exc.colno})") from None
    if not isinstance(doc, dict) or doc.get("format") != STORE_FORMAT:
        raise MissionError(source, f"not a mission store file (expected format {STORE_FORMAT!r})")
    if doc.get("version") != STORE_VERSION:
        raise MissionError(source, f"store version {doc.get('version')!r} is not supported (expected {STORE_VERSION})")
    found_type = doc.get("mission_type")
    if found_type != mission_type:
        expected = f"{mission_type} ({mission_type_name(mission_type)})"
        raise MissionError(source, f"holds mission type {found_type!r}, expected {expected}")
    raw_items = doc.get("items")
    if not isinstance(raw_items, list):
        raise MissionError(source, "'items' must be a list")
    try:
        parsed = tuple(_item_from_json(raw, index) for index, raw in enumerate(raw_items))
    except ValueError as exc:
        raise MissionError(source, str(exc)) from None
    validate_items(mission_type, parsed, source)
    return parsed


# ---------------------------------------------------------------------------------------------
# The store


class MissionStore:
    """Mission (home + items), fence and rally, each a validated tuple, saved atomically.

    :param state_dir: directory for the three JSON files; None keeps everything in memory only
        (tests, throw-away simulations). It is created on the first save if it does not exist.
    :param max_items: capacity per mission type, as MISSION_COUNT counts it; defaults to
        ``DEFAULT_MAX_ITEMS``. ``replace`` refuses longer lists (MAV_MISSION_NO_SPACE).
    :param storage: the port the files are written through (the runtime's ``StateDir``, or one
        whose writer fails, in tests); by default a ``StateDir`` on ``state_dir``.
    """

    def __init__(self, state_dir: PathLike | None = None, *, max_items: Mapping[int, int] | None = None,
                 storage: StateWriter | None = None) -> None:
        self._state_dir = None if state_dir is None else Path(state_dir)
        self._storage: StateWriter | None = storage
        if storage is None and self._state_dir is not None:
            self._storage = StateDir(self._state_dir)
        self._unsaved: set[int] = set()
        self._in_flight: dict[int, PendingWrite] = {}  # begin_replace's writes not yet settled
        self._abandoned: set[int] = set()  # their waiter gave up: the list is refused whatever the disk says
        self._resave: set[int] = set()  # home changed during a write in flight: write the type again after it
        self._failures: list[WriteFailed] = []  # home saves refused after the call returned (background port)
        limits = dict(DEFAULT_MAX_ITEMS)
        if max_items is not None:
            for mission_type, limit in max_items.items():
                _check_type(mission_type)
                if limit < 0:
                    raise ValueError(f"max_items for {mission_type_name(mission_type)} must not be negative")
                limits[mission_type] = limit
        self._max_items = limits
        self._items: dict[int, tuple[MissionItem, ...]] = {t: () for t in MISSION_TYPES}
        self._saved_home: SavedHome | None = None
        self._current_seq = 0
        self._load_errors: list[str] = []

    # -- reading --------------------------------------------------------------------------

    @property
    def state_dir(self) -> Path | None:
        return self._state_dir

    @property
    def load_errors(self) -> tuple[str, ...]:
        """Problems met by the last ``load``, one readable sentence each (empty if none)."""
        return tuple(self._load_errors)

    def max_items(self, mission_type: int) -> int:
        _check_type(mission_type)
        return self._max_items[mission_type]

    def items(self, mission_type: int) -> tuple[MissionItem, ...]:
        """All items of a type, as MISSION_COUNT/MISSION_ITEM_INT number them (mission: home first)."""
        _check_type(mission_type)
        return self._items[mission_type]

    def count(self, mission_type: int) -> int:
        return len(self.items(mission_type))

    def mission(self) -> Mission | None:
        """The mission for the navigator (home + items 1..N), or None if there is not even a home."""
        return as_mission(self._items[MAV_MISSION_TYPE_MISSION])

    @property
    def home(self) -> MissionItem | None:
        mission = self._items[MAV_MISSION_TYPE_MISSION]
        return mission[0] if mission else None

    @property
    def saved_home(self) -> SavedHome | None:
        """The vehicle's home as the last ``set_home`` gave it (or as loaded), whatever seq 0 an
        upload brought since: what a restarted vehicle takes as its home. None: never set."""
        return self._saved_home

    @property
    def item_count(self) -> int:
        """The number of planned mission items (home not counted): MISSION_CURRENT's total."""
        return max(0, len(self._items[MAV_MISSION_TYPE_MISSION]) - 1)

    @property
    def current_seq(self) -> int:
        """The mission item being flown or next to fly, 1..N; 0 when there are no items."""
        return self._current_seq

    @property
    def unsaved(self) -> frozenset[int]:
        """The mission types whose list in memory is not the one on the disk (a home that could
        not be saved); empty for a memory-only store."""
        return frozenset(self._unsaved)

    # -- changing -------------------------------------------------------------------------

    def replace(self, mission_type: int, items: Iterable[MissionItem], *, source: str = "upload") -> WriteFailed | None:
        """Validate, save, then keep ``items`` as the whole list of ``mission_type``.

        Raises MissionError (invalid or too many items); returns a ``WriteFailed`` when the file
        could not be written, None when it was. After a raise or a failure nothing has changed,
        in memory or on disk.
        """
        new_items = self._checked(mission_type, items, source)
        failed = self._save(mission_type, new_items)
        if failed is not None:
            return failed
        self._keep(mission_type, new_items)
        return None

    def begin_replace(self, mission_type: int, items: Iterable[MissionItem], *,
                      source: str = "upload") -> PendingWrite:
        """``replace`` without waiting for the disk: validate (MissionError, raised; nothing
        changes), hand the file to the port, and return its ``PendingWrite``. The list is kept when
        the write's result is picked up (``StateDir.poll``) and is None; a failed write, or one
        ``abandon``-ed before its result came, changes nothing (an abandoned write that did reach
        the disk is undone by writing the list in force again). With a synchronous port the
        write is done, and the list kept, before this returns."""
        new_items = self._checked(mission_type, items, source)
        if self._storage is None:
            self._keep(mission_type, new_items)
            return PendingWrite(FILE_NAMES[mission_type], done=True)
        text = format_store_file(mission_type, new_items, self._saved_home)

        def settled(pending: PendingWrite) -> None:
            self._in_flight.pop(mission_type, None)
            abandoned = mission_type in self._abandoned
            self._abandoned.discard(mission_type)
            if pending.failed is None and not abandoned:
                self._keep(mission_type, new_items)
                if mission_type not in self._resave:
                    self._unsaved.discard(mission_type)
            elif pending.failed is None:
                self._resave.add(mission_type)  # the disk holds the refused list: put the kept one back
            if mission_type in self._resave:
                self._resave.discard(mission_type)
                self._save_later(mission_type)

        self._in_flight[mission_type] = pending = PendingWrite(FILE_NAMES[mission_type])
        submitted = self._storage.submit(FILE_NAMES[mission_type], text, lambda _: None)
        if submitted.done:  # a synchronous port: the result is here
            pending.failed, pending.done = submitted.failed, True
            settled(pending)
        else:
            def deliver(done: PendingWrite) -> None:
                pending.failed, pending.done = done.failed, True
                settled(pending)
            submitted.on_done = deliver
        return pending

    def abandon(self, mission_type: int) -> None:
        """The waiter of ``begin_replace`` gives up (its timeout): the list will not be kept."""
        if mission_type in self._in_flight:
            self._abandoned.add(mission_type)

    def take_failures(self) -> list[WriteFailed]:
        """Home saves the disk refused after ``set_home`` had returned (a background port), once each."""
        failures, self._failures = self._failures, []
        return failures

    def _save_later(self, mission_type: int) -> None:
        """Write the list in force of ``mission_type`` (and home) without waiting; unsaved until done."""
        self._unsaved.add(mission_type)
        self._submit(mission_type, self._items[mission_type], self._saved_home)

    def _submit(self, mission_type: int, items: tuple[MissionItem, ...], home: SavedHome | None) -> PendingWrite:
        assert self._storage is not None

        def settled(pending: PendingWrite) -> None:
            if pending.failed is None:
                if mission_type not in self._in_flight and mission_type not in self._resave:
                    self._unsaved.discard(mission_type)
            else:
                self._unsaved.add(mission_type)

        return self._storage.submit(FILE_NAMES[mission_type], format_store_file(mission_type, items, home), settled)

    def _checked(self, mission_type: int, items: Iterable[MissionItem], source: str) -> tuple[MissionItem, ...]:
        _check_type(mission_type)
        new_items = tuple(items)
        limit = self._max_items[mission_type]
        if len(new_items) > limit:
            raise MissionError(
                source,
                f"{len(new_items)} {mission_type_name(mission_type)} items do not fit (at most {limit})",
                result_code=MAV_MISSION_NO_SPACE,
            )
        validate_items(mission_type, new_items, source)
        return new_items

    def _keep(self, mission_type: int, new_items: tuple[MissionItem, ...]) -> None:
        self._items[mission_type] = new_items
        if mission_type == MAV_MISSION_TYPE_MISSION:
            self._current_seq = self._current_after_change()

    def clear(self, mission_type: int) -> WriteFailed | None:
        """Remove all items of a type; a mission keeps its home (count 1). A ``WriteFailed`` if the
        save fails (then nothing changed)."""
        _check_type(mission_type)
        keep = (self.home,) if mission_type == MAV_MISSION_TYPE_MISSION and self.home is not None else ()
        return self.replace(mission_type, keep, source="clear")

    def set_home(self, lat_deg: float, lon_deg: float, alt_m: float, *, locked: bool = False) -> WriteFailed | None:
        """Make seq 0 of the mission this position (a NAV_WAYPOINT in frame GLOBAL), keeping the items.

        The vehicle calls this when its home is set, so that a download shows the real home at
        seq 0, as ArduPilot does. MissionError if the position is invalid (nothing changes). A
        home the disk refuses is kept all the same (the vehicle drives by it) and the failure is
        returned; the file is brought up to date by the next save that succeeds. ``locked``: a
        ground station set it (DO_SET_HOME); kept with it (``saved_home``).
        """
        home = MissionItem(
            seq=0,
            command=mi.MAV_CMD_NAV_WAYPOINT,
            frame=mi.MAV_FRAME_GLOBAL,
            lat_deg=lat_deg,
            lon_deg=lon_deg,
            alt_m=alt_m,
        )
        rest = self._items[MAV_MISSION_TYPE_MISSION][1:]
        new_items = self._checked(MAV_MISSION_TYPE_MISSION, (home, *rest), "home")
        saved = SavedHome(lat_deg, lon_deg, alt_m, locked)
        self._keep(MAV_MISSION_TYPE_MISSION, new_items)
        self._saved_home = saved
        if self._storage is None:
            return None
        if MAV_MISSION_TYPE_MISSION in self._in_flight:
            # An upload's write is in flight: written now, the old items would go over it, or over
            # the disk after it; the home goes to the disk with whatever list that write leaves.
            self._unsaved.add(MAV_MISSION_TYPE_MISSION)
            self._resave.add(MAV_MISSION_TYPE_MISSION)
            return None
        pending = self._submit(MAV_MISSION_TYPE_MISSION, new_items, saved)
        if pending.done:
            return pending.failed
        previous = pending.on_done

        def said(done: PendingWrite) -> None:
            if previous is not None:
                previous(done)
            if done.failed is not None:
                self._failures.append(done.failed)
        pending.on_done = said
        return None

    def set_current(self, seq: int) -> None:
        """Fly item ``seq`` (1..N) next. MissionError (nothing changes) if there is no such item."""
        count = self.item_count
        if count == 0:
            raise MissionError("set current", "there is no mission item to make current", seq=seq)
        if not 1 <= seq <= count:
            raise MissionError(
                "set current",
                f"seq {seq} is not a mission item (items are 1..{count}; 0 is home)",
                seq=seq,
                result_code=MAV_MISSION_INVALID_SEQUENCE,
            )
        self._current_seq = seq

    def _current_after_change(self) -> int:
        count = self.item_count
        if count == 0:
            return 0
        return self._current_seq if 1 <= self._current_seq <= count else 1

    # -- disk -----------------------------------------------------------------------------

    def path(self, mission_type: int) -> Path | None:
        """The file of a type, or None for a memory-only store."""
        _check_type(mission_type)
        return None if self._state_dir is None else self._state_dir / FILE_NAMES[mission_type]

    def _save(self, mission_type: int, items: tuple[MissionItem, ...],
              home: SavedHome | None = None) -> WriteFailed | None:
        """Write one type's file; the mission's with ``home`` (by default the home in force)."""
        if self._storage is None:
            return None
        home = home if home is not None else self._saved_home
        failed = self._storage.write_text(FILE_NAMES[mission_type], format_store_file(mission_type, items, home))
        if failed is None:
            self._unsaved.discard(mission_type)
        return failed

    def load(self) -> tuple[str, ...]:
        """Read the three files (a missing file is an empty list) and return the problems met.

        A file that cannot be read or does not validate leaves its type empty; it is renamed to
        ``<name>.corrupt-<UTC time>`` so the next save does not destroy it, and its problem is
        logged and returned (also in ``load_errors``).
        """
        self._load_errors = []
        self._unsaved.clear()
        self._saved_home = None
        for mission_type in MISSION_TYPES:
            self._items[mission_type] = self._load_one(mission_type)
        self._current_seq = 1 if self.item_count else 0
        return self.load_errors

    def _load_one(self, mission_type: int) -> tuple[MissionItem, ...]:
        path = self.path(mission_type)
        if path is None:
            return self._items[mission_type]
        source = os.fspath(path)
        assert self._storage is not None  # a store with files has a port
        data = self._storage.read_bytes(path.name)
        if data is None:
            return ()
        if isinstance(data, WriteFailed):
            # Unreadable now (a failing card) is kept aside too: the next save must not replace
            # what a later read, or a person, may still get back.
            problem = f"{source}: cannot be read ({data.reason.value})"
        else:
            try:
                text = data.decode("utf-8")
                items = parse_store_file(text, mission_type, source)
                home = parse_saved_home(text, source) if mission_type == MAV_MISSION_TYPE_MISSION else None
            except UnicodeDecodeError as exc:
                problem = f"{source}: not a text file (byte {exc.start} is not UTF-8)"
            except MissionError as exc:
                problem = str(exc)
            else:
                limit = self._max_items[mission_type]
                if len(items) <= limit:
                    if mission_type == MAV_MISSION_TYPE_MISSION:
                        self._saved_home = home
                    return items
                problem = f"{source}: {len(items)} items is more than the {limit} allowed"
        kept = self._set_aside(path)
        self._problem(f"{problem}; the {mission_type_name(mission_type)} is empty{kept}")
        return ()

    def _set_aside(self, path: Path) -> str:
        assert self._storage is not None  # a store with files has a port
        kept = self._storage.set_aside(path.name)
        if isinstance(kept, WriteFailed):
            return f" (could not keep the bad file aside: {kept.reason.value})"
        return f" (the bad file is kept as {kept})"

    def _problem(self, message: str) -> None:
        log.warning("%s", message)
        self._load_errors.append(message)
