"""Tests for mission files (.plan and QGC WPL 110) and mission validation.

Covers: the bundled courses with their real coordinates, files as QGroundControl and Mission
Planner write them, round trips, one case per kind of bad input (message names the file, the
item or line and seq, and the problem; result_code is the MAV_MISSION_RESULT), validation rules
item by item, and atomic saving.
"""

from __future__ import annotations

import copy
import json
import math
import os
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

import companion.data
from companion.mission import items as mi
from companion.mission.items import Mission, MissionItem
from companion.mission.plan_files import (
    format_plan,
    format_wpl,
    load_mission,
    load_plan,
    load_wpl,
    save_plan,
    save_wpl,
)
from companion.mission.validate import (
    MAV_MISSION_ACCEPTED,
    MAV_MISSION_ERROR,
    MAV_MISSION_INVALID_PARAM1,
    MAV_MISSION_INVALID_PARAM2,
    MAV_MISSION_INVALID_PARAM3,
    MAV_MISSION_INVALID_PARAM4,
    MAV_MISSION_INVALID_PARAM5_X,
    MAV_MISSION_INVALID_PARAM6_Y,
    MAV_MISSION_INVALID_PARAM7,
    MAV_MISSION_INVALID_SEQUENCE,
    MAV_MISSION_UNSUPPORTED,
    MAV_MISSION_UNSUPPORTED_FRAME,
    MissionError,
    invalid_param_result,
    mission_result,
    validate_item,
    validate_mission,
)

COURSES = Path(companion.data.__file__).parent / "courses"
MDRS = COURSES / "mdrs_urc.plan"
PURBACHAL = COURSES / "purbachal_square.plan"
DATA = Path(__file__).parent / "data" / "missions"


def wp(seq: int, lat_deg: float, lon_deg: float, **kw: Any) -> MissionItem:
    return MissionItem(seq=seq, command=mi.MAV_CMD_NAV_WAYPOINT, lat_deg=lat_deg, lon_deg=lon_deg, **kw)


HOME = MissionItem(seq=0, command=16, frame=mi.MAV_FRAME_GLOBAL, lat_deg=38.40645, lon_deg=-110.79192)


def mixed_mission(cruise_speed_mps: float | None = 0.8) -> Mission:
    """Every supported command, non-default params, awkward floats."""
    return Mission(
        home=HOME,
        items=(
            MissionItem(
                seq=1,
                command=mi.MAV_CMD_DO_CHANGE_SPEED,
                frame=mi.MAV_FRAME_MISSION,
                param1=1.0,
                param2=0.35,
                param3=-1.0,
            ),
            wp(2, 38.40699052, -110.79192, param1=2.5, param2=1.75, alt_m=1.1),
            wp(3, 0.1 + 0.2, -179.99999999, frame=mi.MAV_FRAME_GLOBAL_INT, autocontinue=False),
            wp(4, -89.123456789012, 179.5, frame=mi.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, param2=1e-3),
            MissionItem(seq=5, command=mi.MAV_CMD_NAV_RETURN_TO_LAUNCH, frame=mi.MAV_FRAME_MISSION),
        ),
        cruise_speed_mps=cruise_speed_mps,
    )


# --------------------------------------------------------------------------------------------
# Real files


def test_mdrs_course_loads_with_its_real_coordinates() -> None:
    mission = load_plan(MDRS)
    assert mission == load_mission(MDRS)
    assert (mission.home.seq, mission.home.command, mission.home.frame) == (0, 16, mi.MAV_FRAME_GLOBAL)
    assert (mission.home.lat_deg, mission.home.lon_deg, mission.home.alt_m) == (38.40645, -110.79192, 0.0)
    assert len(mission.items) == 5
    assert [item.seq for item in mission.items] == [1, 2, 3, 4, 5]
    assert all(item.command == 16 and item.frame == mi.MAV_FRAME_GLOBAL_RELATIVE_ALT for item in mission.items)
    third = mission.items[2]
    assert (third.lat_deg, third.lon_deg) == (38.40681035, -110.79020268)
    assert third.param4 == 0.0  # null yaw in the file reads as 0
    assert mission.cruise_speed_mps == 0.75


def test_purbachal_course_loads_with_its_real_coordinates() -> None:
    mission = load_mission(PURBACHAL)
    assert (mission.home.lat_deg, mission.home.lon_deg) == (23.84105, 90.5211)
    assert len(mission.items) == 4
    assert (mission.items[1].lat_deg, mission.items[1].lon_deg) == (23.84141115, 90.52149263)
    # The square closes on home.
    assert (mission.items[-1].lat_deg, mission.items[-1].lon_deg) == (23.84105, 90.5211)


def test_qgc_plan_with_speed_change_and_rtl() -> None:
    mission = load_mission(DATA / "qgc_speed_rtl.plan")
    assert mission.cruise_speed_mps == 1.2
    assert (mission.home.lat_deg, mission.home.lon_deg, mission.home.alt_m) == (-33.8685, 151.209, 12.5)
    speed, first, second, rtl = mission.items
    assert (speed.command, speed.frame, speed.param1, speed.param2, speed.param3) == (178, 2, 1.0, 0.5, -1.0)
    assert (first.param1, first.param2, first.lat_deg, first.lon_deg) == (5.0, 2.5, -33.8688197, 151.2092955)
    assert second.autocontinue is False
    assert (rtl.seq, rtl.command, rtl.frame) == (4, 20, 2)


def test_mission_planner_waypoints_file() -> None:
    """CRLF line ends, %.6f floats and frame 3 on every row, as Mission Planner writes them."""
    mission = load_mission(DATA / "mission_planner_rover.waypoints")
    assert mission == load_wpl(DATA / "mission_planner_rover.waypoints")
    assert mission.cruise_speed_mps is None
    assert (mission.home.lat_deg, mission.home.lon_deg, mission.home.alt_m) == (38.40645, -110.79192, 1380.0)
    assert [item.command for item in mission.items] == [178, 16, 16, 20]
    assert mission.items[0].frame == mi.MAV_FRAME_GLOBAL_RELATIVE_ALT
    assert mission.items[0].param2 == 1.5
    assert (mission.items[2].lat_deg, mission.items[2].lon_deg, mission.items[2].param1) == (
        38.40744095,
        -110.7910041,
        5.0,
    )


def test_load_mission_dispatches_on_content_not_extension(tmp_path: Path) -> None:
    wpl_named_plan = tmp_path / "actually_wpl.plan"
    wpl_named_plan.write_text(format_wpl(mixed_mission(None)))
    assert load_mission(wpl_named_plan) == mixed_mission(None)
    plan_named_txt = tmp_path / "actually_plan.txt"
    plan_named_txt.write_text(format_plan(mixed_mission()))
    assert load_mission(plan_named_txt) == mixed_mission()


def test_load_mission_refuses_other_content(tmp_path: Path) -> None:
    path = tmp_path / "notes.txt"
    path.write_text("lat,lon\n38.4,-110.7\n")
    with pytest.raises(MissionError, match=r"notes\.txt: not a mission file"):
        load_mission(path)


def test_utf8_bom_is_accepted(tmp_path: Path) -> None:
    path = tmp_path / "bom.waypoints"
    path.write_bytes(b"\xef\xbb\xbf" + format_wpl(mixed_mission(None)).encode())
    assert load_mission(path) == mixed_mission(None)


# --------------------------------------------------------------------------------------------
# Round trips


@pytest.mark.parametrize("mission", [load_plan(MDRS), load_plan(PURBACHAL), mixed_mission(), mixed_mission(None)])
def test_plan_round_trip(tmp_path: Path, mission: Mission) -> None:
    path = tmp_path / "out.plan"
    save_plan(mission, path)
    assert load_plan(path) == mission
    doc = json.loads(path.read_text())
    assert doc["fileType"] == "Plan" and doc["mission"]["version"] == 2
    assert doc["mission"]["firmwareType"] == 3  # QGroundControl requires it


@pytest.mark.parametrize("mission", [load_plan(MDRS), load_plan(PURBACHAL), mixed_mission()])
def test_wpl_round_trip(tmp_path: Path, mission: Mission) -> None:
    path = tmp_path / "out.waypoints"
    save_wpl(mission, path)
    # WPL has no cruise speed; everything else survives exactly.
    assert load_wpl(path) == replace(mission, cruise_speed_mps=None)
    assert path.read_text().splitlines()[0] == "QGC WPL 110"


def test_wpl_rows_are_tab_separated_with_home_current() -> None:
    rows = format_wpl(load_plan(MDRS)).splitlines()
    home = rows[1].split("\t")
    assert len(home) == 12
    assert home[:4] == ["0", "1", "0", "16"]
    assert rows[4].split("\t")[8:10] == ["38.40681035", "-110.79020268"]


def test_nan_yaw_is_written_as_null_in_plan() -> None:
    mission = Mission(home=HOME, items=(wp(1, 38.4, -110.7, param4=math.nan),))
    doc = json.loads(format_plan(mission))
    assert doc["mission"]["items"][0]["params"][3] is None


# --------------------------------------------------------------------------------------------
# Bad .plan files: each mutation of the MDRS course gives one error.

Mutation = Callable[[dict[str, Any]], Any]


def _set_param(index: int, param: int, value: Any) -> Mutation:
    def mutate(doc: dict[str, Any]) -> None:
        doc["mission"]["items"][index - 1]["params"][param] = value

    return mutate


def _set_key(index: int, key: str, value: Any) -> Mutation:
    def mutate(doc: dict[str, Any]) -> None:
        doc["mission"]["items"][index - 1][key] = value

    return mutate


def _del_mission_key(key: str) -> Mutation:
    def mutate(doc: dict[str, Any]) -> None:
        del doc["mission"][key]

    return mutate


def _set_mission_key(key: str, value: Any) -> Mutation:
    def mutate(doc: dict[str, Any]) -> None:
        doc["mission"][key] = value

    return mutate


def _complex_item(doc: dict[str, Any]) -> None:
    doc["mission"]["items"][1] = {"type": "ComplexItem", "complexItemType": "CorridorScan", "version": 3}


BAD_PLANS: list[tuple[str, Mutation, str, str, int]] = [
    # (case id, mutation, location in message, key phrase, result code)
    (
        "latitude",
        _set_param(3, 4, 95.0),
        "item 3 (seq 3)",
        "latitude 95.0 is outside -90..90",
        MAV_MISSION_INVALID_PARAM5_X,
    ),
    (
        "longitude",
        _set_param(2, 5, -200.5),
        "item 2 (seq 2)",
        "longitude -200.5 is outside -180..180",
        MAV_MISSION_INVALID_PARAM6_Y,
    ),
    (
        "lat null",
        _set_param(4, 4, None),
        "item 4 (seq 4)",
        "latitude (params[4]) is null",
        MAV_MISSION_INVALID_PARAM5_X,
    ),
    (
        "lat string",
        _set_param(1, 4, "38.4"),
        "item 1 (seq 1)",
        "latitude (params[4]) must be a number, not a string",
        MAV_MISSION_ERROR,
    ),
    (
        "hold",
        _set_param(2, 0, -3),
        "item 2 (seq 2)",
        "hold time (param1) -3.0 s is negative",
        MAV_MISSION_INVALID_PARAM1,
    ),
    (
        "radius",
        _set_param(5, 1, -1),
        "item 5 (seq 5)",
        "acceptance radius (param2) -1.0 m is negative",
        MAV_MISSION_INVALID_PARAM2,
    ),
    ("command", _set_key(1, "command", 22), "item 1 (seq 1)", "command 22 is not supported", MAV_MISSION_UNSUPPORTED),
    (
        "frame",
        _set_key(2, "frame", 1),
        "item 2 (seq 2)",
        "frame 1 is not supported for a waypoint",
        MAV_MISSION_UNSUPPORTED_FRAME,
    ),
    (
        "command type",
        _set_key(3, "command", "16"),
        "item 3 (seq 3)",
        "'command' must be an integer, not a string",
        MAV_MISSION_ERROR,
    ),
    (
        "bool frame",
        _set_key(3, "frame", True),
        "item 3 (seq 3)",
        "'frame' must be an integer, not a boolean",
        MAV_MISSION_ERROR,
    ),
    (
        "autoContinue",
        _set_key(1, "autoContinue", "yes"),
        "item 1 (seq 1)",
        "'autoContinue' must be true or false",
        MAV_MISSION_ERROR,
    ),
    (
        "params length",
        _set_key(4, "params", [0, 0, 0, 0, 38.4, -110.7]),
        "item 4 (seq 4)",
        "params must have 7 entries",
        MAV_MISSION_ERROR,
    ),
    (
        "missing params",
        lambda d: d["mission"]["items"][2].pop("params"),
        "item 3 (seq 3)",
        "missing key 'params'",
        MAV_MISSION_ERROR,
    ),
    (
        "item type",
        _set_key(2, "type", "FancyItem"),
        "item 2 (seq 2)",
        "item type 'FancyItem' is not supported",
        MAV_MISSION_UNSUPPORTED,
    ),
    (
        "complex",
        _complex_item,
        "item 2 (seq 2)",
        "complex item 'CorridorScan' is not supported",
        MAV_MISSION_UNSUPPORTED,
    ),
    ("no home", _del_mission_key("plannedHomePosition"), "", "no plannedHomePosition", MAV_MISSION_ERROR),
    (
        "home shape",
        _set_mission_key("plannedHomePosition", [38.4, -110.7]),
        "plannedHomePosition (seq 0)",
        "must be a list [latitude, longitude, altitude]",
        MAV_MISSION_ERROR,
    ),
    (
        "home latitude",
        _set_mission_key("plannedHomePosition", [-91, 0, 0]),
        "plannedHomePosition (seq 0)",
        "latitude -91.0 is outside -90..90",
        MAV_MISSION_INVALID_PARAM5_X,
    ),
    (
        "home nan",
        _set_mission_key("plannedHomePosition", [38.4, math.nan, 0]),
        "plannedHomePosition (seq 0)",
        "longitude nan is not a finite number",
        MAV_MISSION_INVALID_PARAM6_Y,
    ),
    (
        "items type",
        _set_mission_key("items", {}),
        "mission",
        "'items' must be a list, not an object",
        MAV_MISSION_ERROR,
    ),
    ("no items", _del_mission_key("items"), "mission", "missing key 'items'", MAV_MISSION_ERROR),
    ("version", _set_mission_key("version", 1), "", "mission version 1 is not supported", MAV_MISSION_ERROR),
    ("cruise", _set_mission_key("cruiseSpeed", -0.5), "", "cruise speed -0.5 m/s must be above 0", MAV_MISSION_ERROR),
    ("no mission", lambda d: d.pop("mission"), "", "missing key 'mission'", MAV_MISSION_ERROR),
    (
        "file type",
        lambda d: d.update(fileType="GeoFence"),
        "",
        "fileType is 'GeoFence', expected \"Plan\"",
        MAV_MISSION_ERROR,
    ),
]


@pytest.mark.parametrize(
    ("mutate", "where", "phrase", "code"), [c[1:] for c in BAD_PLANS], ids=[c[0] for c in BAD_PLANS]
)
def test_bad_plan_is_refused_with_a_clear_message(
    tmp_path: Path, mutate: Mutation, where: str, phrase: str, code: int
) -> None:
    doc = copy.deepcopy(json.loads(MDRS.read_text()))
    mutate(doc)
    path = tmp_path / "mdrs.plan"
    path.write_text(json.dumps(doc))  # NaN is written as the NaN literal, which Python's json reads back
    for load in (load_plan, load_mission):
        with pytest.raises(MissionError) as info:
            load(path)
        message = str(info.value)
        assert message.startswith(f"{path}: "), message
        assert "mdrs.plan" in message
        assert f": {where}" in message
        assert phrase in message, message
        assert info.value.source == str(path)
        assert info.value.result_code == code


@pytest.mark.parametrize(
    ("text", "where", "phrase"),
    [
        ('{"fileType": "Plan", "mission": {', "line 1 column", "not valid JSON"),
        ("[1, 2, 3]", "", "a .plan file holds a JSON object, not a list of 3"),
        ('{"fileType": "Plan", "mission": []}', "", "'mission' must be an object, not a list of 0"),
    ],
    ids=["truncated", "list", "mission list"],
)
def test_malformed_json_is_refused(tmp_path: Path, text: str, where: str, phrase: str) -> None:
    path = tmp_path / "broken.plan"
    path.write_text(text)
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert str(info.value).startswith(f"{path}: {where}")
    assert phrase in str(info.value)


def test_bundled_survey_fixture_is_refused() -> None:
    with pytest.raises(MissionError) as info:
        load_mission(DATA / "survey_complex.plan")
    assert "survey_complex.plan: item 2 (seq 2): complex item 'survey' is not supported" in str(info.value)
    assert info.value.seq == 2
    assert info.value.result_code == MAV_MISSION_UNSUPPORTED


# --------------------------------------------------------------------------------------------
# Bad WPL files

GOOD_ROWS = [
    "0\t1\t0\t16\t0\t0\t0\t0\t38.40645\t-110.79192\t0\t1",
    "1\t0\t3\t16\t0\t0\t0\t0\t38.40699052\t-110.79192\t0\t1",
    "2\t0\t3\t16\t0\t0\t0\t0\t38.40744095\t-110.7910041\t0\t1",
]


def _wpl(*rows: str, header: str = "QGC WPL 110") -> str:
    return "\n".join([header, *rows]) + "\n"


def _row(row_seq: int, **fields: str) -> str:
    """A good row renumbered ``row_seq``, with some columns replaced by raw text."""
    columns = GOOD_ROWS[min(row_seq, 2)].split("\t")
    columns[0] = str(row_seq)
    names = ["seq", "current", "frame", "command", "p1", "p2", "p3", "p4", "lat", "lon", "alt", "auto"]
    for name, value in fields.items():
        columns[names.index(name)] = value
    return "\t".join(columns)


BAD_WPLS: list[tuple[str, str, str, str, int]] = [
    ("no header", "\n".join(GOOD_ROWS), "line 1", "first line must be 'QGC WPL 110'", MAV_MISSION_ERROR),
    (
        "other version",
        _wpl(*GOOD_ROWS, header="QGC WPL 120"),
        "line 1",
        "'QGC WPL 120' is not supported",
        MAV_MISSION_ERROR,
    ),
    ("empty file", "", "line 1", "first line must be 'QGC WPL 110'", MAV_MISSION_ERROR),
    ("header only", _wpl(), "", "no home row (seq 0)", MAV_MISSION_ERROR),
    (
        "columns",
        _wpl(GOOD_ROWS[0], "1\t0\t3\t16\t0\t0\t0\t38.4\t-110.7\t0\t1"),
        "line 3",
        "expected 12 columns",
        MAV_MISSION_ERROR,
    ),
    (
        "latitude text",
        _wpl(GOOD_ROWS[0], _row(1, lat="abc")),
        "line 3 (seq 1)",
        "latitude 'abc' is not a number",
        MAV_MISSION_ERROR,
    ),
    (
        "frame float",
        _wpl(GOOD_ROWS[0], _row(1, frame="3.0")),
        "line 3 (seq 1)",
        "frame '3.0' is not an integer",
        MAV_MISSION_ERROR,
    ),
    ("seq text", _wpl(GOOD_ROWS[0], _row(1, seq="one")), "line 3", "seq 'one' is not an integer", MAV_MISSION_ERROR),
    (
        "seq gap",
        _wpl(GOOD_ROWS[0], GOOD_ROWS[1], _row(3)),
        "line 4 (seq 3)",
        "seq 3 found where seq 2 was expected",
        MAV_MISSION_INVALID_SEQUENCE,
    ),
    (
        "home not first",
        _wpl(GOOD_ROWS[1], GOOD_ROWS[0]),
        "line 2 (seq 1)",
        "seq 1 found where seq 0 was expected",
        MAV_MISSION_INVALID_SEQUENCE,
    ),
    (
        "latitude",
        _wpl(*GOOD_ROWS[:2], _row(2, lat="95.0")),
        "line 4 (seq 2)",
        "latitude 95.0 is outside -90..90",
        MAV_MISSION_INVALID_PARAM5_X,
    ),
    (
        "longitude inf",
        _wpl(*GOOD_ROWS[:2], _row(2, lon="inf")),
        "line 4 (seq 2)",
        "longitude inf is not a finite number",
        MAV_MISSION_INVALID_PARAM6_Y,
    ),
    (
        "home latitude",
        _wpl(_row(0, lat="-90.5"), GOOD_ROWS[1]),
        "line 2 (seq 0)",
        "latitude -90.5 is outside -90..90",
        MAV_MISSION_INVALID_PARAM5_X,
    ),
    (
        "command",
        _wpl(GOOD_ROWS[0], _row(1, command="22")),
        "line 3 (seq 1)",
        "command 22 is not supported",
        MAV_MISSION_UNSUPPORTED,
    ),
    (
        "autocontinue",
        _wpl(GOOD_ROWS[0], _row(1, auto="2")),
        "line 3 (seq 1)",
        "autocontinue must be 0 or 1",
        MAV_MISSION_ERROR,
    ),
    (
        "speed",
        _wpl(GOOD_ROWS[0], _row(1, command="178", frame="2", p2="36")),
        "line 3 (seq 1)",
        "speed (param2) 36.0 m/s is above the 10 m/s limit",
        MAV_MISSION_INVALID_PARAM2,
    ),
]


@pytest.mark.parametrize(("text", "where", "phrase", "code"), [c[1:] for c in BAD_WPLS], ids=[c[0] for c in BAD_WPLS])
def test_bad_wpl_is_refused_with_a_clear_message(tmp_path: Path, text: str, where: str, phrase: str, code: int) -> None:
    path = tmp_path / "course.waypoints"
    path.write_text(text)
    # load_mission dispatches on content, so a file without the header is "not a mission file" there.
    loaders = [load_wpl] + ([load_mission] if text.startswith("QGC WPL") else [])
    for load in loaders:
        with pytest.raises(MissionError) as info:
            load(path)
        message = str(info.value)
        assert message.startswith(f"{path}: {where}"), message
        assert "course.waypoints" in message
        assert phrase in message, message
        assert info.value.result_code == code


def test_wpl_error_keeps_seq_and_problem_attributes(tmp_path: Path) -> None:
    path = tmp_path / "course.waypoints"
    path.write_text(_wpl(*GOOD_ROWS[:2], _row(2, lat="95.0")))
    with pytest.raises(MissionError) as info:
        load_wpl(path)
    assert (info.value.seq, info.value.problem) == (2, "latitude 95.0 is outside -90..90")
    assert info.value.where == "line 4"


def test_non_utf8_file_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "binary.plan"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    with pytest.raises(MissionError, match=r"binary\.plan: not a text file"):
        load_mission(path)


# --------------------------------------------------------------------------------------------
# Validation, item by item, and result codes


def test_message_format_matches_the_documented_example() -> None:
    with pytest.raises(MissionError) as info:
        validate_item(wp(3, 95.0, 0.0), "mdrs.plan", where="item 3")
    assert str(info.value) == "mdrs.plan: item 3 (seq 3): latitude 95.0 is outside -90..90"
    with pytest.raises(MissionError) as info:
        validate_item(wp(3, 95.0, 0.0), "upload")
    assert str(info.value) == "upload: seq 3: latitude 95.0 is outside -90..90"
    assert (info.value.source, info.value.seq) == ("upload", 3)


SPEED = mi.MAV_CMD_DO_CHANGE_SPEED
RTL = mi.MAV_CMD_NAV_RETURN_TO_LAUNCH

BAD_ITEMS: list[tuple[str, MissionItem, str, int]] = [
    ("takeoff", MissionItem(seq=1, command=22), "command 22 is not supported", MAV_MISSION_UNSUPPORTED),
    ("land", MissionItem(seq=1, command=21), "command 21 is not supported", MAV_MISSION_UNSUPPORTED),
    ("local frame", wp(1, 1.0, 1.0, frame=1), "frame 1 is not supported", MAV_MISSION_UNSUPPORTED_FRAME),
    ("mission frame wp", wp(1, 1.0, 1.0, frame=2), "frame 2 is not supported", MAV_MISSION_UNSUPPORTED_FRAME),
    (
        "rtl local frame",
        MissionItem(seq=1, command=RTL, frame=1),
        "frame 1 is not supported",
        MAV_MISSION_UNSUPPORTED_FRAME,
    ),
    ("hold", wp(1, 1.0, 1.0, param1=-0.1), "hold time (param1) -0.1 s is negative", MAV_MISSION_INVALID_PARAM1),
    ("hold nan", wp(1, 1.0, 1.0, param1=math.nan), "hold time (param1) nan", MAV_MISSION_INVALID_PARAM1),
    (
        "radius nan",
        wp(1, 1.0, 1.0, param2=math.nan),
        "acceptance radius (param2) nan is not a finite number",
        MAV_MISSION_INVALID_PARAM2,
    ),
    (
        "radius",
        wp(1, 1.0, 1.0, param2=-2.0),
        "acceptance radius (param2) -2.0 m is negative",
        MAV_MISSION_INVALID_PARAM2,
    ),
    ("pass radius", wp(1, 1.0, 1.0, param3=math.inf), "pass radius (param3) inf", MAV_MISSION_INVALID_PARAM3),
    ("yaw inf", wp(1, 1.0, 1.0, param4=-math.inf), "yaw (param4) -inf is infinite", MAV_MISSION_INVALID_PARAM4),
    ("lat nan", wp(1, math.nan, 1.0), "latitude nan is not a finite number", MAV_MISSION_INVALID_PARAM5_X),
    ("lat", wp(1, 90.0001, 1.0), "latitude 90.0001 is outside -90..90", MAV_MISSION_INVALID_PARAM5_X),
    ("lon", wp(1, 1.0, -180.5), "longitude -180.5 is outside -180..180", MAV_MISSION_INVALID_PARAM6_Y),
    ("lon inf", wp(1, 1.0, math.inf), "longitude inf is not a finite number", MAV_MISSION_INVALID_PARAM6_Y),
    ("alt nan", wp(1, 1.0, 1.0, alt_m=math.nan), "altitude nan is not a finite number", MAV_MISSION_INVALID_PARAM7),
    (
        "speed fast",
        MissionItem(seq=1, command=SPEED, frame=2, param2=10.5),
        "above the 10 m/s limit",
        MAV_MISSION_INVALID_PARAM2,
    ),
    (
        "speed negative",
        MissionItem(seq=1, command=SPEED, frame=2, param2=-0.5),
        "speed (param2) -0.5 m/s is invalid: use -1 (no change), -2 (default speed)",
        MAV_MISSION_INVALID_PARAM2,
    ),
    (
        "speed -3",
        MissionItem(seq=1, command=SPEED, frame=2, param2=-3.0),
        "speed (param2) -3.0 m/s is invalid",
        MAV_MISSION_INVALID_PARAM2,
    ),
    (
        "speed nan",
        MissionItem(seq=1, command=SPEED, frame=2, param2=math.nan),
        "speed (param2) nan",
        MAV_MISSION_INVALID_PARAM2,
    ),
    (
        "speed type nan",
        MissionItem(seq=1, command=SPEED, frame=2, param1=math.nan, param2=1.0),
        "speed type (param1) nan",
        MAV_MISSION_INVALID_PARAM1,
    ),
    (
        "throttle",
        MissionItem(seq=1, command=SPEED, frame=2, param2=1.0, param3=150.0),
        "throttle (param3) 150.0",
        MAV_MISSION_INVALID_PARAM3,
    ),
]


@pytest.mark.parametrize(("item", "phrase", "code"), [c[1:] for c in BAD_ITEMS], ids=[c[0] for c in BAD_ITEMS])
def test_invalid_item_gives_problem_and_result_code(item: MissionItem, phrase: str, code: int) -> None:
    with pytest.raises(MissionError) as info:
        validate_item(item, "upload")
    assert phrase in info.value.problem
    assert str(info.value).startswith("upload: seq 1: ")
    assert info.value.result_code == code
    assert mission_result(info.value) == code


GOOD_ITEMS: list[tuple[str, MissionItem]] = [
    ("speed no change", MissionItem(seq=1, command=SPEED, frame=2, param2=-1.0)),
    ("speed default", MissionItem(seq=1, command=SPEED, frame=2, param2=-2.0)),
    ("speed zero", MissionItem(seq=1, command=SPEED, frame=2, param2=0.0)),
    ("speed max", MissionItem(seq=1, command=SPEED, frame=2, param1=1.0, param2=10.0, param3=-1.0)),
    ("speed frame 3", MissionItem(seq=1, command=SPEED, frame=3, param2=1.0)),
    ("rtl", MissionItem(seq=1, command=RTL, frame=2)),
    ("rtl frame 0", MissionItem(seq=1, command=RTL, frame=0)),
    ("nan yaw", wp(1, 38.4, -110.7, param4=math.nan)),
    ("poles and antimeridian", wp(1, -90.0, 180.0)),
    ("negative pass radius", wp(1, 0.0, -180.0, param3=-5.0, frame=11)),
]


@pytest.mark.parametrize("item", [c[1] for c in GOOD_ITEMS], ids=[c[0] for c in GOOD_ITEMS])
def test_valid_items_pass(item: MissionItem) -> None:
    validate_item(item, "upload")


def test_mission_sequence_must_be_contiguous() -> None:
    gap = Mission(home=HOME, items=(wp(1, 1.0, 1.0), wp(3, 1.0, 1.0)))
    with pytest.raises(MissionError) as info:
        validate_mission(gap, "upload")
    assert str(info.value) == (
        "upload: item 2 (seq 3): seq 3 found where seq 2 was expected (items must be numbered 1..N in order)"
    )
    assert info.value.result_code == MAV_MISSION_INVALID_SEQUENCE
    with pytest.raises(MissionError, match="home must have seq 0") as info:
        validate_mission(Mission(home=replace(HOME, seq=1)), "upload")
    assert info.value.result_code == MAV_MISSION_INVALID_SEQUENCE
    with pytest.raises(MissionError, match="home must be a NAV_WAYPOINT") as info:
        validate_mission(Mission(home=replace(HOME, command=RTL)), "upload")
    assert info.value.result_code == MAV_MISSION_UNSUPPORTED
    validate_mission(mixed_mission(), "upload")
    validate_mission(Mission(home=HOME), "upload")  # home alone is a valid (empty) mission


def test_result_code_helpers() -> None:
    assert [invalid_param_result(n) for n in range(1, 8)] == [6, 7, 8, 9, 10, 11, 12]
    with pytest.raises(ValueError):
        invalid_param_result(8)
    assert mission_result(None) == MAV_MISSION_ACCEPTED
    assert mission_result(RuntimeError("disk full")) == MAV_MISSION_ERROR
    assert mission_result(MissionError("upload", "x", result_code=MAV_MISSION_INVALID_SEQUENCE)) == 13
    assert MissionError("upload", "x").result_code == MAV_MISSION_ERROR
    assert isinstance(MissionError("upload", "x"), ValueError)


# --------------------------------------------------------------------------------------------
# Atomic saving


@pytest.mark.parametrize("save", [save_plan, save_wpl], ids=["plan", "wpl"])
@pytest.mark.parametrize("failing", ["replace", "fsync", "write"])
def test_failed_save_leaves_old_file_and_no_temp(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, save: Callable[[Mission, Path], None], failing: str
) -> None:
    path = tmp_path / "course.plan"
    save_plan(load_plan(MDRS), path)
    before = path.read_bytes()

    def boom(*args: Any, **kwargs: Any) -> None:
        raise OSError(28, "No space left on device")

    if failing == "write":
        real_fdopen = os.fdopen

        class HalfWritten:
            """The temp file takes half the text, then the disk fills up."""

            def __init__(self, fd: int, *args: Any, **kwargs: Any) -> None:
                self.file = real_fdopen(fd, *args, **kwargs)

            def __enter__(self) -> HalfWritten:
                return self

            def __exit__(self, *exc: object) -> None:
                self.file.close()

            def write(self, text: str) -> int:
                self.file.write(text[: len(text) // 2])
                self.file.flush()
                raise OSError(28, "No space left on device")

        monkeypatch.setattr(os, "fdopen", HalfWritten)
    else:
        monkeypatch.setattr(os, failing, boom)
    with pytest.raises(OSError, match="No space left"):
        save(mixed_mission(), path)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["course.plan"]
    assert load_plan(path) == load_plan(MDRS)


def test_save_replaces_and_keeps_permissions(tmp_path: Path) -> None:
    path = tmp_path / "course.waypoints"
    path.write_text("old")
    path.chmod(0o600)
    save_wpl(mixed_mission(), path)
    assert load_wpl(path) == mixed_mission(None)
    assert path.stat().st_mode & 0o777 == 0o600
    assert sorted(p.name for p in tmp_path.iterdir()) == ["course.waypoints"]
    fresh = tmp_path / "fresh.plan"
    save_plan(mixed_mission(), fresh)
    assert fresh.stat().st_mode & 0o777 == 0o644


def test_invalid_mission_is_not_saved(tmp_path: Path) -> None:
    path = tmp_path / "course.plan"
    path.write_text("old")
    bad = Mission(home=HOME, items=(wp(1, 95.0, 0.0),))
    with pytest.raises(MissionError, match=r"course\.plan: seq 1: latitude 95\.0"):
        save_plan(bad, path)
    with pytest.raises(MissionError):
        save_wpl(bad, path)
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["course.plan"]
