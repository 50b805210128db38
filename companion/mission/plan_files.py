"""Mission files on disk: QGroundControl .plan (JSON) and QGC WPL 110 text, read and written.

This module owns the two file formats and nothing else: parsing them into a validated
``Mission`` (or a ``MissionError`` naming the file, the item or line, and the problem; never a
half-loaded mission), formatting a ``Mission`` back, and saving atomically (a temporary file in
the same directory, fsync, ``os.replace``), so a crash mid-save leaves the old file whole.

Formats:

* .plan (QGroundControl, mission version 2): ``mission.plannedHomePosition`` [lat, lon, alt] is
  home (seq 0, NAV_WAYPOINT in frame GLOBAL); ``mission.items`` are SimpleItems with ``command``,
  ``frame``, ``params`` [p1..p7] (p5..p7 = lat, lon, alt), ``autoContinue``; they get seq 1..N
  in file order, and "item n" in messages is the n-th entry (1-based), so item n is seq n.
  A null p1..p4 reads as 0 (QGroundControl writes a NaN yaw as null); a null p5..p7 reads as 0
  for commands without a location and is an error for a waypoint or a loiter. A DO_JUMP's target
  (p1) is the ``doJumpId`` of the item it jumps to, as QGroundControl writes it (each item's id is
  its seq when QGC wrote the file; other ids are mapped to seqs). ``mission.cruiseSpeed`` is
  ``Mission.cruise_speed_mps`` (optional). ComplexItems (survey, corridor scan, ...) are refused:
  QGroundControl expands them to waypoints only when it uploads them.
* QGC WPL 110: a "QGC WPL 110" header line, then one row per item, columns separated by tabs (any
  whitespace is accepted): ``seq current frame command p1 p2 p3 p4 lat lon alt autocontinue``.
  Row 0 is home; rows must be numbered 0..N in order. "line n" in messages is the 1-based line
  of the file, header included. The format has no cruise speed: it loads as None. Floats are
  written with ``repr`` (shortest exact form), so saving then loading gives an equal Mission.

The home of a .plan is only a position: saving a Mission whose home has other params, another
frame or command keeps only lat/lon/alt. Both savers validate the mission first, so every file
written here loads again.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

from companion.mission import items as mi
from companion.mission.items import Mission, MissionItem
from companion.mission.validate import (
    MAV_MISSION_INVALID_PARAM5_X,
    MAV_MISSION_INVALID_PARAM6_Y,
    MAV_MISSION_INVALID_PARAM7,
    MAV_MISSION_INVALID_SEQUENCE,
    MAV_MISSION_UNSUPPORTED,
    MissionError,
    validate_item,
    validate_mission,
)

PathLike = str | os.PathLike[str]

WPL_HEADER = "QGC WPL 110"
WPL_COLUMNS = (
    "seq",
    "current",
    "frame",
    "command",
    "param1",
    "param2",
    "param3",
    "param4",
    "latitude",
    "longitude",
    "altitude",
    "autocontinue",
)
PLAN_MISSION_VERSION = 2
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_TYPE_GROUND_ROVER = 10
_PLAN_PARAM_NAMES = ("param1", "param2", "param3", "param4", "latitude", "longitude", "altitude")
_LOCATION_CODES = (MAV_MISSION_INVALID_PARAM5_X, MAV_MISSION_INVALID_PARAM6_Y, MAV_MISSION_INVALID_PARAM7)


# ---------------------------------------------------------------------------------------------
# Reading


def load_mission(path: PathLike) -> Mission:
    """Load a .plan or a WPL 110 file, chosen by its content (not its extension)."""
    text, source = _read_text(path)
    head = text.lstrip()
    if head.startswith("QGC WPL"):
        return parse_wpl(text, source)
    if head.startswith(("{", "[")):
        return parse_plan(text, source)
    raise MissionError(source, "not a mission file: expected a QGroundControl .plan (JSON) or a 'QGC WPL 110' file")


def load_plan(path: PathLike) -> Mission:
    """Load a QGroundControl .plan file."""
    text, source = _read_text(path)
    return parse_plan(text, source)


def load_wpl(path: PathLike) -> Mission:
    """Load a QGC WPL 110 waypoint file (.waypoints / .txt)."""
    text, source = _read_text(path)
    return parse_wpl(text, source)


def _read_text(path: PathLike) -> tuple[str, str]:
    source = os.fspath(path)
    data = Path(path).read_bytes()
    try:
        return data.decode("utf-8-sig"), source
    except UnicodeDecodeError as exc:
        raise MissionError(source, f"not a text file (byte {exc.start} is not UTF-8)") from None


def parse_plan(text: str, source: str) -> Mission:
    """Parse the text of a .plan file; ``source`` names it in errors."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MissionError(
            source, f"not valid JSON ({exc.msg})", where=f"line {exc.lineno} column {exc.colno}"
        ) from None
    if not isinstance(doc, dict):
        raise MissionError(source, f"a .plan file holds a JSON object, not {_json_type(doc)}")
    file_type = doc.get("fileType")
    if file_type != "Plan":
        raise MissionError(source, f'fileType is {file_type!r}, expected "Plan"')
    mission = _require(doc, "mission", dict, source, None, None)
    version = _require(mission, "version", int, source, "mission", None)
    if version != PLAN_MISSION_VERSION:
        raise MissionError(source, f"mission version {version} is not supported (expected {PLAN_MISSION_VERSION})")
    home = _parse_plan_home(mission, source)
    cruise_speed_mps: float | None = None
    if mission.get("cruiseSpeed") is not None:
        cruise_speed_mps = _number(mission["cruiseSpeed"], "cruiseSpeed", source, "mission", None)
    raw_items = _require(mission, "items", list, source, "mission", None)
    parsed = tuple(_parse_plan_item(raw, index, source) for index, raw in enumerate(raw_items, start=1))
    result = Mission(home=home, items=_jumps_by_seq(raw_items, parsed), cruise_speed_mps=cruise_speed_mps)
    validate_mission(result, source)
    return result


def _jumps_by_seq(raw_items: list[Any], items: tuple[MissionItem, ...]) -> tuple[MissionItem, ...]:
    """QGroundControl's DO_JUMP names its target by the target's ``doJumpId``; the mission protocol by its seq.
    They are the same in a file QGC wrote from simple items; a file whose ids differ is mapped to seqs."""
    seq_of = {raw["doJumpId"]: item.seq for raw, item in zip(raw_items, items, strict=True)
              if isinstance(raw.get("doJumpId"), int) and not isinstance(raw.get("doJumpId"), bool)}
    if all(jump_id == seq for jump_id, seq in seq_of.items()):
        return items
    return tuple(dataclasses.replace(item, param1=float(seq_of[item.param1]))
                 if item.command == mi.MAV_CMD_DO_JUMP and item.param1 in seq_of else item for item in items)


def _parse_plan_home(mission: dict[str, Any], source: str) -> MissionItem:
    where = "plannedHomePosition"
    if "plannedHomePosition" not in mission:
        raise MissionError(source, "mission has no plannedHomePosition (home, seq 0)")
    raw = mission["plannedHomePosition"]
    if not isinstance(raw, list) or len(raw) != 3:
        raise MissionError(
            source,
            f"must be a list [latitude, longitude, altitude], not {_json_type(raw)}",
            seq=0,
            where=where,
        )
    lat, lon, alt = (_number(v, n, source, where, 0) for v, n in zip(raw, _PLAN_PARAM_NAMES[4:], strict=True))
    home = MissionItem(
        seq=0, command=mi.MAV_CMD_NAV_WAYPOINT, frame=mi.MAV_FRAME_GLOBAL, lat_deg=lat, lon_deg=lon, alt_m=alt
    )
    validate_item(home, source, where=where)
    return home


def _parse_plan_item(raw: Any, index: int, source: str) -> MissionItem:
    where = f"item {index}"
    seq = index
    if not isinstance(raw, dict):
        raise MissionError(source, f"an item is a JSON object, not {_json_type(raw)}", seq=seq, where=where)
    item_type = raw.get("type")
    if item_type == "ComplexItem":
        kind = raw.get("complexItemType", "unknown")
        raise MissionError(
            source,
            f"complex item {kind!r} is not supported: convert it to waypoints in QGroundControl",
            seq=seq,
            where=where,
            result_code=MAV_MISSION_UNSUPPORTED,
        )
    if item_type != "SimpleItem":
        raise MissionError(
            source,
            f"item type {item_type!r} is not supported (expected SimpleItem)",
            seq=seq,
            where=where,
            result_code=MAV_MISSION_UNSUPPORTED,
        )
    command = _require(raw, "command", int, source, where, seq)
    frame = _require(raw, "frame", int, source, where, seq)
    autocontinue = _require(raw, "autoContinue", bool, source, where, seq)
    params = _require(raw, "params", list, source, where, seq)
    if len(params) != 7:
        raise MissionError(source, f"params must have 7 entries (p1..p7), not {len(params)}", seq=seq, where=where)
    values: list[float] = []
    for n, (value, name) in enumerate(zip(params, _PLAN_PARAM_NAMES, strict=True), start=1):
        if value is None and (n <= 4 or command not in mi.LOCATION_COMMANDS):
            values.append(0.0)
        elif value is None:
            raise MissionError(
                source,
                f"{name} (params[{n - 1}]) is null",
                seq=seq,
                where=where,
                result_code=_LOCATION_CODES[n - 5],
            )
        else:
            values.append(_number(value, f"{name} (params[{n - 1}])", source, where, seq))
    item = MissionItem(
        seq=seq,
        command=command,
        frame=frame,
        param1=values[0],
        param2=values[1],
        param3=values[2],
        param4=values[3],
        lat_deg=values[4],
        lon_deg=values[5],
        alt_m=values[6],
        autocontinue=autocontinue,
    )
    validate_item(item, source, where=where)
    return item


def _json_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int | float):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    return "an object"


def _require(obj: dict[str, Any], key: str, kind: type, source: str, where: str | None, seq: int | None) -> Any:
    """obj[key], which must be of JSON type ``kind`` (bool is not an int here)."""
    if key not in obj:
        raise MissionError(source, f"missing key {key!r}", seq=seq, where=where)
    value = obj[key]
    wrong_bool = isinstance(value, bool) and kind is not bool
    if wrong_bool or not isinstance(value, kind):
        wanted = {dict: "an object", list: "a list", int: "an integer", bool: "true or false"}[kind]
        raise MissionError(source, f"{key!r} must be {wanted}, not {_json_type(value)}", seq=seq, where=where)
    return value


def _number(value: Any, name: str, source: str, where: str | None, seq: int | None) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MissionError(source, f"{name} must be a number, not {_json_type(value)}", seq=seq, where=where)
    try:
        return float(value)
    except OverflowError:
        raise MissionError(source, f"{name} {value} is too large", seq=seq, where=where) from None


def parse_wpl(text: str, source: str) -> Mission:
    """Parse the text of a QGC WPL 110 file; ``source`` names it in errors."""
    lines = text.splitlines()
    header = lines[0].strip() if lines else ""
    if header != WPL_HEADER:
        if header.startswith("QGC WPL"):
            problem = f"{header!r} is not supported (expected {WPL_HEADER!r})"
        else:
            problem = f"first line must be {WPL_HEADER!r}, found {header[:40]!r}"
        raise MissionError(source, problem, where="line 1")
    rows: list[MissionItem] = []
    for lineno, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        item = _parse_wpl_row(line, lineno, len(rows), source)
        validate_item(item, source, where=f"line {lineno}")
        rows.append(item)
    if not rows:
        raise MissionError(source, "no home row (seq 0): the file has a header but no mission")
    mission = Mission(home=rows[0], items=tuple(rows[1:]), cruise_speed_mps=None)
    validate_mission(mission, source)
    return mission


def _parse_wpl_row(line: str, lineno: int, expected_seq: int, source: str) -> MissionItem:
    where = f"line {lineno}"
    fields = line.split()
    if len(fields) != len(WPL_COLUMNS):
        raise MissionError(
            source,
            f"expected {len(WPL_COLUMNS)} columns ({' '.join(WPL_COLUMNS)}), found {len(fields)}",
            where=where,
        )
    seq = _wpl_int(fields[0], "seq", source, where, None)
    if seq != expected_seq:
        raise MissionError(
            source,
            f"seq {seq} found where seq {expected_seq} was expected (rows go 0..N in order, 0 = home)",
            seq=seq,
            where=where,
            result_code=MAV_MISSION_INVALID_SEQUENCE,
        )
    ints = [_wpl_int(fields[i], WPL_COLUMNS[i], source, where, seq) for i in (1, 2, 3, 11)]
    _current, frame, command, autocontinue = ints
    if autocontinue not in (0, 1):
        raise MissionError(source, f"autocontinue must be 0 or 1, not {autocontinue}", seq=seq, where=where)
    p = [_wpl_float(fields[i], WPL_COLUMNS[i], source, where, seq) for i in range(4, 11)]
    return MissionItem(
        seq=seq,
        command=command,
        frame=frame,
        param1=p[0],
        param2=p[1],
        param3=p[2],
        param4=p[3],
        lat_deg=p[4],
        lon_deg=p[5],
        alt_m=p[6],
        autocontinue=bool(autocontinue),
    )


def _wpl_int(text: str, name: str, source: str, where: str, seq: int | None) -> int:
    try:
        return int(text)
    except ValueError:
        raise MissionError(source, f"{name} {text!r} is not an integer", seq=seq, where=where) from None


def _wpl_float(text: str, name: str, source: str, where: str, seq: int | None) -> float:
    try:
        return float(text)
    except ValueError:
        raise MissionError(source, f"{name} {text!r} is not a number", seq=seq, where=where) from None


# ---------------------------------------------------------------------------------------------
# Writing


def format_plan(mission: Mission) -> str:
    """The .plan (JSON) text of a mission, in QGroundControl's layout."""
    doc: dict[str, Any] = {
        "fileType": "Plan",
        "groundStation": "rover-companion",
        "version": 1,
        "mission": {
            "version": PLAN_MISSION_VERSION,
            "firmwareType": MAV_AUTOPILOT_ARDUPILOTMEGA,
            "vehicleType": MAV_TYPE_GROUND_ROVER,
            **({} if mission.cruise_speed_mps is None else {"cruiseSpeed": mission.cruise_speed_mps}),
            "plannedHomePosition": [mission.home.lat_deg, mission.home.lon_deg, mission.home.alt_m],
            "items": [_plan_item(item) for item in mission.items],
        },
        "geoFence": {"version": 2, "polygons": [], "circles": []},
        "rallyPoints": {"version": 2, "points": []},
    }
    return json.dumps(doc, indent=2, allow_nan=False) + "\n"


def _plan_item(item: MissionItem) -> dict[str, Any]:
    params = [item.param1, item.param2, item.param3, item.param4, item.lat_deg, item.lon_deg, item.alt_m]
    return {
        "type": "SimpleItem",
        "command": item.command,
        "frame": item.frame,
        "autoContinue": item.autocontinue,
        "doJumpId": item.seq,
        # JSON has no NaN; QGroundControl writes a NaN param (yaw) as null.
        "params": [None if math.isnan(v) else v for v in params],
    }


def format_wpl(mission: Mission) -> str:
    """The QGC WPL 110 text of a mission: home row 0 (current = 1), then the items."""
    rows = [WPL_HEADER]
    for item in (mission.home, *mission.items):
        current = 1 if item.seq == 0 else 0
        floats = (item.param1, item.param2, item.param3, item.param4, item.lat_deg, item.lon_deg, item.alt_m)
        fields = [str(item.seq), str(current), str(item.frame), str(item.command)]
        fields += [repr(float(v)) for v in floats]
        fields.append(str(int(item.autocontinue)))
        rows.append("\t".join(fields))
    return "\n".join(rows) + "\n"


def save_plan(mission: Mission, path: PathLike) -> None:
    """Validate, then write a .plan file atomically."""
    validate_mission(mission, os.fspath(path))
    atomic_write_text(path, format_plan(mission))


def save_wpl(mission: Mission, path: PathLike) -> None:
    """Validate, then write a QGC WPL 110 file atomically."""
    validate_mission(mission, os.fspath(path))
    atomic_write_text(path, format_wpl(mission))


def atomic_write_text(path: PathLike, text: str, mode: int | None = None) -> None:
    """Replace ``path`` with ``text`` so that readers see the old file or the new one, never a mix.

    Writes a temporary file in the same directory (so ``os.replace`` is a rename on one file
    system), fsyncs it, renames it over ``path`` and fsyncs the directory. On any failure the
    temporary file is removed and ``path`` is untouched. The new file gets ``mode``; without one an
    existing file's permissions are kept (0644 for a new file). The temporary file is 0600 until it
    is complete, so a secret is never readable by others on the way.
    """
    target = Path(path)
    directory = target.parent
    if mode is None:
        try:
            mode = target.stat().st_mode & 0o7777
        except FileNotFoundError:
            mode = 0o644
    fd, tmp_name = tempfile.mkstemp(dir=directory, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as tmp:
            tmp.write(text)
            tmp.flush()
            os.fsync(tmp.fileno())
        os.chmod(tmp_name, mode)
        os.replace(tmp_name, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp_name)
        raise
    fsync_directory(directory)


def fsync_directory(directory: Path) -> None:
    """Make a directory's entries durable, a rename for one (POSIX); where a directory cannot be
    opened or synced, skip."""
    try:
        dir_fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        with contextlib.suppress(OSError):
            os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
