"""Tests for the persistent mission store: mission, fence and rally, validation and disk.

Covers: replace validates first and changes nothing on error (memory and file), the per-type
rules for fence and rally items with their MAV_MISSION_RESULT codes, persistence across store
objects (exact floats, NaN params), clear keeping home, set_home, current_seq, a corrupt or
foreign file on disk (empty type, readable message, file kept aside, no crash), and atomic saves
that fail part-way.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

import companion.data
from companion.io.storage import WriteFailed, WriteFailure
from companion.mission import items as mi
from companion.mission import plan_files
from companion.mission import store as st
from companion.mission.items import MissionItem
from companion.mission.plan_files import load_mission
from companion.mission.store import (
    MAV_MISSION_NO_SPACE,
    MAV_MISSION_TYPE_FENCE,
    MAV_MISSION_TYPE_MISSION,
    MAV_MISSION_TYPE_RALLY,
    MissionStore,
    validate_upload_item,
)
from companion.mission.validate import (
    MAV_MISSION_ERROR,
    MAV_MISSION_INVALID_PARAM1,
    MAV_MISSION_INVALID_PARAM5_X,
    MAV_MISSION_INVALID_PARAM6_Y,
    MAV_MISSION_INVALID_PARAM7,
    MAV_MISSION_INVALID_SEQUENCE,
    MAV_MISSION_UNSUPPORTED,
    MAV_MISSION_UNSUPPORTED_FRAME,
    MissionError,
)

MDRS = Path(companion.data.__file__).parent / "courses" / "mdrs_urc.plan"


def mdrs_items() -> tuple[MissionItem, ...]:
    mission = load_mission(MDRS)
    return (mission.home, *mission.items)


def vertex(
    seq: int,
    lat_deg: float,
    lon_deg: float,
    count: float = 4,
    command: int = st.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
) -> MissionItem:
    return MissionItem(
        seq=seq, command=command, frame=mi.MAV_FRAME_GLOBAL, param1=count, lat_deg=lat_deg, lon_deg=lon_deg
    )


def fence_items() -> tuple[MissionItem, ...]:
    """An inclusion square round the MDRS course, an exclusion circle and a return point."""
    square = [(38.4060, -110.7925), (38.4060, -110.7895), (38.4080, -110.7895), (38.4080, -110.7925)]
    items = [vertex(i, lat, lon) for i, (lat, lon) in enumerate(square)]
    items.append(
        MissionItem(
            seq=4,
            command=st.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION,
            frame=mi.MAV_FRAME_GLOBAL,
            param1=3.5,
            lat_deg=38.4070,
            lon_deg=-110.7910,
        )
    )
    items.append(
        MissionItem(
            seq=5,
            command=st.MAV_CMD_NAV_FENCE_RETURN_POINT,
            frame=mi.MAV_FRAME_GLOBAL_RELATIVE_ALT,
            lat_deg=38.40645,
            lon_deg=-110.79192,
        )
    )
    return tuple(items)


def rally_items() -> tuple[MissionItem, ...]:
    return tuple(
        MissionItem(
            seq=i,
            command=st.MAV_CMD_NAV_RALLY_POINT,
            frame=mi.MAV_FRAME_GLOBAL_RELATIVE_ALT,
            lat_deg=lat,
            lon_deg=lon,
            alt_m=2.0,
        )
        for i, (lat, lon) in enumerate([(38.40650, -110.79190), (38.40750, -110.79010)])
    )


# --------------------------------------------------------------------------------------------
# Basics


def test_new_store_is_empty() -> None:
    store = MissionStore()
    for mission_type in st.MISSION_TYPES:
        assert store.items(mission_type) == ()
        assert store.count(mission_type) == 0
    assert store.mission() is None
    assert store.home is None
    assert (store.item_count, store.current_seq) == (0, 0)
    assert store.load() == ()  # memory-only: nothing to read


def test_replace_mission_keeps_home_and_items() -> None:
    store = MissionStore()
    items = mdrs_items()
    store.replace(MAV_MISSION_TYPE_MISSION, items)
    assert store.items(MAV_MISSION_TYPE_MISSION) == items
    mission = store.mission()
    assert mission is not None
    assert mission.home == items[0]
    assert mission.items == items[1:]
    assert (store.item_count, store.current_seq) == (5, 1)


def test_unknown_mission_type_is_a_value_error() -> None:
    store = MissionStore()
    with pytest.raises(ValueError, match="unknown mission type 3"):
        store.items(3)
    with pytest.raises(ValueError, match="unknown mission type 255"):
        store.replace(255, ())
    with pytest.raises(ValueError):
        MissionStore(max_items={7: 3})
    with pytest.raises(ValueError):
        MissionStore(max_items={MAV_MISSION_TYPE_RALLY: -1})


@pytest.mark.parametrize("mission_type", st.MISSION_TYPES)
def test_too_many_items_is_no_space(mission_type: int) -> None:
    store = MissionStore(max_items={mission_type: 2})
    source = {0: mdrs_items(), 1: fence_items(), 2: rally_items() + (replace(rally_items()[0], seq=2),)}[mission_type]
    with pytest.raises(MissionError, match="do not fit") as err:
        store.replace(mission_type, source)
    assert err.value.result_code == MAV_MISSION_NO_SPACE
    assert store.items(mission_type) == ()


def test_invalid_replace_changes_nothing_in_memory_or_on_disk(tmp_path: Path) -> None:
    store = MissionStore(tmp_path)
    good = mdrs_items()
    store.replace(MAV_MISSION_TYPE_MISSION, good)
    path = tmp_path / "mission.json"
    before = path.read_bytes()
    bad = list(good)
    bad[3] = replace(bad[3], lat_deg=95.0)
    with pytest.raises(MissionError, match="latitude 95.0 is outside -90..90") as err:
        store.replace(MAV_MISSION_TYPE_MISSION, bad)
    assert err.value.result_code == MAV_MISSION_INVALID_PARAM5_X
    assert err.value.seq == 3
    assert store.items(MAV_MISSION_TYPE_MISSION) == good
    assert path.read_bytes() == before


def test_mission_items_must_be_numbered_from_home() -> None:
    store = MissionStore()
    items = list(mdrs_items())
    items[2] = replace(items[2], seq=7)
    with pytest.raises(MissionError) as err:
        store.replace(MAV_MISSION_TYPE_MISSION, items)
    assert err.value.result_code == MAV_MISSION_INVALID_SEQUENCE


def test_home_only_mission_is_valid() -> None:
    store = MissionStore()
    store.replace(MAV_MISSION_TYPE_MISSION, mdrs_items()[:1])
    assert store.mission() is not None
    assert (store.item_count, store.current_seq) == (0, 0)


# --------------------------------------------------------------------------------------------
# Fence and rally rules


def test_valid_fence_and_rally_are_kept() -> None:
    store = MissionStore()
    store.replace(MAV_MISSION_TYPE_FENCE, fence_items())
    store.replace(MAV_MISSION_TYPE_RALLY, rally_items())
    assert store.items(MAV_MISSION_TYPE_FENCE) == fence_items()
    assert store.items(MAV_MISSION_TYPE_RALLY) == rally_items()
    assert store.items(MAV_MISSION_TYPE_MISSION) == ()  # the types are independent


def _fence_with(index: int, **changes: Any) -> tuple[MissionItem, ...]:
    items = list(fence_items())
    items[index] = replace(items[index], **changes)
    return tuple(items)


BAD_FENCES = [
    pytest.param(
        _fence_with(0, command=16), "NAV_WAYPOINT (16) is not a fence item", MAV_MISSION_UNSUPPORTED, id="waypoint"
    ),
    pytest.param(
        _fence_with(1, frame=mi.MAV_FRAME_MISSION),
        "frame 2 is not supported",
        MAV_MISSION_UNSUPPORTED_FRAME,
        id="frame",
    ),
    pytest.param(_fence_with(2, lat_deg=95.0), "latitude 95.0", MAV_MISSION_INVALID_PARAM5_X, id="lat"),
    pytest.param(_fence_with(2, lat_deg=math.nan), "latitude nan", MAV_MISSION_INVALID_PARAM5_X, id="lat-nan"),
    pytest.param(_fence_with(3, lon_deg=-181.0), "longitude -181.0", MAV_MISSION_INVALID_PARAM6_Y, id="lon"),
    pytest.param(
        _fence_with(4, param1=0.0), "radius (param1) 0 m must be above 0", MAV_MISSION_INVALID_PARAM1, id="radius"
    ),
    pytest.param(_fence_with(4, param1=math.inf), "radius", MAV_MISSION_INVALID_PARAM1, id="radius-inf"),
    pytest.param(_fence_with(4, param1=3.4e38), "radius (param1) 3.4e+38 m must be above 0 and at most 100000 m",
                 MAV_MISSION_INVALID_PARAM1, id="radius-huge"),
    pytest.param(
        tuple(replace(v, param1=2.0) for v in fence_items()[:2]),
        "vertex count (param1) 2.0 must be a whole number of at least 3",
        MAV_MISSION_INVALID_PARAM1,
        id="two-vertices",
    ),
    pytest.param(_fence_with(0, param1=3.5), "whole number", MAV_MISSION_INVALID_PARAM1, id="fractional-count"),
    pytest.param(
        _fence_with(2, param1=5.0),
        "polygon starting at seq 0 has 4 vertices",
        MAV_MISSION_INVALID_PARAM1,
        id="count-mismatch",
    ),
    pytest.param(
        _fence_with(3, command=st.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION),
        "seq 3 is FENCE_POLYGON_VERTEX_EXCLUSION (5002)",
        MAV_MISSION_INVALID_PARAM1,
        id="mixed-polygon",
    ),
    pytest.param(
        fence_items()[:3], "needs 4 vertices but the fence ends after 3", MAV_MISSION_INVALID_PARAM1, id="short"
    ),
    pytest.param(
        fence_items() + (replace(fence_items()[5], seq=6),),
        "at most one return point",
        MAV_MISSION_ERROR,
        id="two-return-points",
    ),
    pytest.param(_fence_with(1, seq=5), "seq 5 found where seq 1 was expected", MAV_MISSION_INVALID_SEQUENCE, id="seq"),
]


@pytest.mark.parametrize(("items", "phrase", "code"), BAD_FENCES)
def test_bad_fence_is_refused(items: tuple[MissionItem, ...], phrase: str, code: int) -> None:
    store = MissionStore()
    with pytest.raises(MissionError) as err:
        store.replace(MAV_MISSION_TYPE_FENCE, items)
    assert phrase in str(err.value)
    assert err.value.result_code == code
    assert store.items(MAV_MISSION_TYPE_FENCE) == ()


def _rally_with(**changes: Any) -> tuple[MissionItem, ...]:
    first, second = rally_items()
    return (replace(first, **changes), second)


@pytest.mark.parametrize(
    ("items", "phrase", "code"),
    [
        pytest.param(_rally_with(command=16), "is not a rally item", MAV_MISSION_UNSUPPORTED, id="waypoint"),
        pytest.param(_rally_with(frame=mi.MAV_FRAME_MISSION), "frame 2", MAV_MISSION_UNSUPPORTED_FRAME, id="frame"),
        pytest.param(_rally_with(lat_deg=-90.5), "latitude -90.5", MAV_MISSION_INVALID_PARAM5_X, id="lat"),
        pytest.param(_rally_with(lon_deg=200.0), "longitude 200.0", MAV_MISSION_INVALID_PARAM6_Y, id="lon"),
        pytest.param(_rally_with(alt_m=math.nan), "altitude nan", MAV_MISSION_INVALID_PARAM7, id="alt"),
        pytest.param(_rally_with(seq=1), "seq 1 found where seq 0", MAV_MISSION_INVALID_SEQUENCE, id="seq"),
    ],
)
def test_bad_rally_is_refused(items: tuple[MissionItem, ...], phrase: str, code: int) -> None:
    with pytest.raises(MissionError) as err:
        MissionStore().replace(MAV_MISSION_TYPE_RALLY, items)
    assert phrase in str(err.value)
    assert err.value.result_code == code


def test_upload_item_rules_per_type() -> None:
    home = mdrs_items()[0]
    validate_upload_item(MAV_MISSION_TYPE_MISSION, home)
    rtl_home = MissionItem(seq=0, command=mi.MAV_CMD_NAV_RETURN_TO_LAUNCH, frame=mi.MAV_FRAME_MISSION)
    with pytest.raises(MissionError, match="seq 0 is home and must be a NAV_WAYPOINT") as err:
        validate_upload_item(MAV_MISSION_TYPE_MISSION, rtl_home)
    assert err.value.result_code == MAV_MISSION_UNSUPPORTED
    validate_upload_item(MAV_MISSION_TYPE_MISSION, replace(rtl_home, seq=4))
    with pytest.raises(MissionError) as err:
        validate_upload_item(MAV_MISSION_TYPE_MISSION, replace(home, seq=2, command=22))
    assert err.value.result_code == MAV_MISSION_UNSUPPORTED
    validate_upload_item(MAV_MISSION_TYPE_FENCE, fence_items()[0])
    with pytest.raises(MissionError):
        validate_upload_item(MAV_MISSION_TYPE_FENCE, home)
    validate_upload_item(MAV_MISSION_TYPE_RALLY, rally_items()[1])
    with pytest.raises(MissionError):
        validate_upload_item(MAV_MISSION_TYPE_RALLY, fence_items()[0])


# --------------------------------------------------------------------------------------------
# Current item, clear, home


def test_set_current_accepts_items_only() -> None:
    store = MissionStore()
    with pytest.raises(MissionError, match="no mission item"):
        store.set_current(1)
    store.replace(MAV_MISSION_TYPE_MISSION, mdrs_items())
    store.set_current(5)
    assert store.current_seq == 5
    for seq in (0, 6, -1):
        with pytest.raises(MissionError, match=r"items are 1\.\.5; 0 is home"):
            store.set_current(seq)
    assert store.current_seq == 5


def test_new_mission_keeps_current_in_range_else_restarts() -> None:
    store = MissionStore()
    items = mdrs_items()
    store.replace(MAV_MISSION_TYPE_MISSION, items)
    store.set_current(3)
    store.replace(MAV_MISSION_TYPE_MISSION, items[:5])  # home + 4 items: 3 still exists
    assert store.current_seq == 3
    store.replace(MAV_MISSION_TYPE_MISSION, items[:3])  # home + 2 items
    assert store.current_seq == 1
    store.replace(MAV_MISSION_TYPE_MISSION, items[:1])
    assert store.current_seq == 0


def test_clear_keeps_home_of_mission_only(tmp_path: Path) -> None:
    store = MissionStore(tmp_path)
    store.replace(MAV_MISSION_TYPE_MISSION, mdrs_items())
    store.replace(MAV_MISSION_TYPE_FENCE, fence_items())
    store.clear(MAV_MISSION_TYPE_MISSION)
    store.clear(MAV_MISSION_TYPE_FENCE)
    store.clear(MAV_MISSION_TYPE_RALLY)
    assert store.items(MAV_MISSION_TYPE_MISSION) == mdrs_items()[:1]
    assert store.items(MAV_MISSION_TYPE_FENCE) == ()
    reloaded = MissionStore(tmp_path)
    assert reloaded.load() == ()
    assert reloaded.items(MAV_MISSION_TYPE_MISSION) == mdrs_items()[:1]
    assert reloaded.items(MAV_MISSION_TYPE_FENCE) == ()
    empty = MissionStore()
    empty.clear(MAV_MISSION_TYPE_MISSION)
    assert empty.items(MAV_MISSION_TYPE_MISSION) == ()


def test_set_home_replaces_seq_0_and_keeps_items() -> None:
    store = MissionStore()
    store.set_home(38.4, -110.8, 1350.0)
    assert store.items(MAV_MISSION_TYPE_MISSION) == (
        MissionItem(seq=0, command=16, frame=mi.MAV_FRAME_GLOBAL, lat_deg=38.4, lon_deg=-110.8, alt_m=1350.0),
    )
    store.replace(MAV_MISSION_TYPE_MISSION, mdrs_items())
    store.set_home(38.5, -110.7, 0.0)
    items = store.items(MAV_MISSION_TYPE_MISSION)
    assert (items[0].lat_deg, items[0].lon_deg) == (38.5, -110.7)
    assert items[1:] == mdrs_items()[1:]
    with pytest.raises(MissionError):
        store.set_home(91.0, 0.0, 0.0)
    assert store.items(MAV_MISSION_TYPE_MISSION) == items


# --------------------------------------------------------------------------------------------
# Disk


def test_reloaded_store_has_the_same_lists(tmp_path: Path) -> None:
    store = MissionStore(tmp_path / "state")  # created on the first save
    mission = list(mdrs_items())
    mission[2] = replace(mission[2], param4=math.nan, param1=0.1 + 0.2, alt_m=-1e-300)
    store.replace(MAV_MISSION_TYPE_MISSION, mission)
    store.replace(MAV_MISSION_TYPE_FENCE, fence_items())
    store.replace(MAV_MISSION_TYPE_RALLY, rally_items())
    assert sorted(p.name for p in (tmp_path / "state").iterdir()) == ["fence.json", "mission.json", "rally.json"]
    again = MissionStore(tmp_path / "state")
    assert again.load() == ()
    got = again.items(MAV_MISSION_TYPE_MISSION)
    assert math.isnan(got[2].param4)
    assert got[:2] == tuple(mission[:2])
    assert got[3:] == tuple(mission[3:])
    assert replace(got[2], param4=0.0) == replace(mission[2], param4=0.0)  # exact floats
    assert again.items(MAV_MISSION_TYPE_FENCE) == fence_items()
    assert again.items(MAV_MISSION_TYPE_RALLY) == rally_items()
    assert again.current_seq == 1  # the mission restarts at item 1 (MIS_RESTART = 0)


def test_missing_files_load_as_empty(tmp_path: Path) -> None:
    store = MissionStore(tmp_path / "nowhere")
    assert store.load() == ()
    assert store.items(MAV_MISSION_TYPE_MISSION) == ()


def _good_file(mission_type: int, items: tuple[MissionItem, ...]) -> str:
    return st.format_store_file(mission_type, items)


CORRUPT_FILES = [
    pytest.param(b"{not json", "not valid JSON", id="json"),
    pytest.param(b"\xff\xfe\x00garbage", "not a text file", id="binary"),
    pytest.param(b"", "not valid JSON", id="empty"),
    pytest.param(b"[]", "not a mission store file", id="list"),
    pytest.param(
        _good_file(0, mdrs_items()).replace('"version": 1', '"version": 9').encode(),
        "store version 9 is not supported",
        id="version",
    ),
    pytest.param(_good_file(1, fence_items()).encode(), "holds mission type 1, expected 0 (mission)", id="type"),
    pytest.param(
        _good_file(0, mdrs_items()).replace("38.40744095", "95.5").encode(),
        "latitude 95.5 is outside -90..90",
        id="invalid-item",
    ),
    pytest.param(
        _good_file(0, mdrs_items()).replace('"autocontinue": true', '"autocontinue": 1', 1).encode(),
        "'autocontinue' must be true or false",
        id="field-type",
    ),
    pytest.param(
        _good_file(0, mdrs_items()).replace('"command": 16', '"command": "16"', 1).encode(),
        "'command' must be an integer",
        id="command-type",
    ),
]


@pytest.mark.parametrize(("content", "phrase"), CORRUPT_FILES)
def test_corrupt_file_gives_a_clear_error_and_an_empty_list(
    tmp_path: Path, content: bytes, phrase: str, caplog: pytest.LogCaptureFixture
) -> None:
    good = MissionStore(tmp_path)
    good.replace(MAV_MISSION_TYPE_RALLY, rally_items())
    (tmp_path / "mission.json").write_bytes(content)
    store = MissionStore(tmp_path)
    errors = store.load()
    assert len(errors) == 1
    message = errors[0]
    assert str(tmp_path / "mission.json") in message
    assert phrase in message
    assert "the mission is empty" in message
    (kept,) = tmp_path.glob("mission.json.corrupt-*")
    assert f"kept as {kept.name}" in message
    assert store.load_errors == errors
    assert message in caplog.text
    assert store.items(MAV_MISSION_TYPE_MISSION) == ()
    assert store.items(MAV_MISSION_TYPE_RALLY) == rally_items()  # the other types still load
    assert kept.read_bytes() == content
    assert not (tmp_path / "mission.json").exists()
    # The store works on: the next save does not touch the kept file.
    store.replace(MAV_MISSION_TYPE_MISSION, mdrs_items())
    assert kept.read_bytes() == content
    assert MissionStore(tmp_path).load() == ()


def test_file_over_capacity_is_refused_at_load(tmp_path: Path) -> None:
    MissionStore(tmp_path).replace(MAV_MISSION_TYPE_MISSION, mdrs_items())
    store = MissionStore(tmp_path, max_items={MAV_MISSION_TYPE_MISSION: 3})
    (error,) = store.load()
    assert "6 items is more than the 3 allowed" in error
    assert store.items(MAV_MISSION_TYPE_MISSION) == ()


def test_store_file_format_is_documented_json(tmp_path: Path) -> None:
    store = MissionStore(tmp_path)
    items = list(mdrs_items())
    items[1] = replace(items[1], param4=math.nan)
    store.replace(MAV_MISSION_TYPE_MISSION, items)
    doc = json.loads((tmp_path / "mission.json").read_text())
    assert (doc["format"], doc["version"], doc["mission_type"]) == ("rover-companion-mission-store", 1, 0)
    assert doc["items"][1]["params"] == [0, 0, 0, None]
    assert doc["items"][1]["lat_deg"] == 38.40699052
    assert set(doc["items"][0]) == {"seq", "command", "frame", "params", "lat_deg", "lon_deg", "alt_m", "autocontinue"}


@pytest.mark.parametrize("failing", ["write", "fsync", "replace"])
def test_failed_save_keeps_old_file_and_old_list(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, failing: str) -> None:
    store = MissionStore(tmp_path)
    old = mdrs_items()
    store.replace(MAV_MISSION_TYPE_MISSION, old)
    path = tmp_path / "mission.json"
    before = path.read_bytes()

    def boom(*args: Any, **kwargs: Any) -> None:
        raise OSError(28, "No space left on device")

    if failing == "replace":
        monkeypatch.setattr(plan_files.os, "replace", boom)
    elif failing == "fsync":
        monkeypatch.setattr(plan_files.os, "fsync", boom)
    else:
        real_fdopen = os.fdopen

        class FailingFile:
            def __init__(self, fd: int, *args: Any, **kwargs: Any) -> None:
                self._file = real_fdopen(fd, *args, **kwargs)

            def __enter__(self) -> FailingFile:
                return self

            def __exit__(self, *exc: object) -> None:
                self._file.close()

            def write(self, text: str) -> int:
                self._file.write(text[: len(text) // 2])
                raise OSError(5, "Input/output error")

        monkeypatch.setattr(plan_files.os, "fdopen", FailingFile)
    new = old[:3]
    failed = store.replace(MAV_MISSION_TYPE_MISSION, new)  # a value, never an exception
    monkeypatch.undo()
    expected = WriteFailure.IO_ERROR if failing == "write" else WriteFailure.NO_SPACE
    assert failed == WriteFailed("mission.json", expected, 5 if failing == "write" else 28)
    assert store.items(MAV_MISSION_TYPE_MISSION) == old
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mission.json"]  # no temporary file left
    reloaded = MissionStore(tmp_path)
    assert reloaded.load() == ()
    assert reloaded.items(MAV_MISSION_TYPE_MISSION) == old
