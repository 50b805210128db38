#!/usr/bin/env python3
"""How long one atomic save of the companion's state takes: the time the event loop stands still.

    .venv/bin/python tools/save_cost.py [--dir DIR] [--saves 200]

Saves through ``MissionStore.replace`` (a mission of 10, 100 and 999 waypoints: with home, the capacity) and
``ParamFile.save`` (five values off their defaults), as the runtime does after an upload or a
PARAM_SET: temporary file, fsync, rename, fsync of the directory. Prints milliseconds per save
(median, p99, max) as JSON. ``--dir``: a directory on the file system to measure (the SD card's,
on the rover); by default a temporary directory. docs/safety.md ("Nothing lost") quotes the figures.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from companion.io.storage import StateDir
from companion.mission.items import MAV_CMD_NAV_WAYPOINT, MissionItem
from companion.mission.store import MAV_MISSION_TYPE_MISSION, MissionStore
from companion.params import ParamFile, Params

HOME = (38.40645, -110.79192)


def _mission(waypoints: int, gen: int) -> tuple[MissionItem, ...]:
    home = MissionItem(seq=0, command=MAV_CMD_NAV_WAYPOINT, frame=0, lat_deg=HOME[0], lon_deg=HOME[1])
    return (home, *(MissionItem(seq=i, command=MAV_CMD_NAV_WAYPOINT, frame=0, lat_deg=HOME[0] + 1e-5 * i,
                                lon_deg=HOME[1] + 1e-7 * gen) for i in range(1, waypoints + 1)))


def _stats_ms(times_s: list[float]) -> dict[str, float]:
    ordered = sorted(times_s)
    return {"median": round(statistics.median(ordered) * 1e3, 2),
            "p99": round(ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))] * 1e3, 2),
            "max": round(ordered[-1] * 1e3, 2)}


def measure(directory: Path, saves: int) -> dict[str, dict[str, float]]:
    port = StateDir(directory)
    store = MissionStore(directory, storage=port)
    out: dict[str, dict[str, float]] = {}
    for waypoints in (10, 100, 999):  # 999 + home: the store's capacity
        missions = [_mission(waypoints, gen) for gen in range(saves)]
        times = []
        for mission in missions:
            t0 = time.perf_counter()
            failed = store.replace(MAV_MISSION_TYPE_MISSION, mission)
            times.append(time.perf_counter() - t0)
            assert failed is None, failed
        out[f"mission_{waypoints}_ms"] = _stats_ms(times)
    params_file = ParamFile(directory / "params.json", storage=port)
    times = []
    for gen in range(saves):
        params = Params()
        for name, value in (("WP_RADIUS", 1.0 + gen % 8), ("CRUISE_SPEED", 1.0), ("XTRK_P", 0.5),
                            ("WP_PIVOT_ANGLE", 45.0), ("FS_ACTION", 1.0)):
            params.set(name, value)
        t0 = time.perf_counter()
        failed = params_file.save(params)
        times.append(time.perf_counter() - t0)
        assert failed is None, failed
    out["params_ms"] = _stats_ms(times)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dir", type=Path, help="a directory on the file system to measure (default: a temporary one)")
    parser.add_argument("--saves", type=int, default=200)
    args = parser.parse_args()
    if args.dir is not None:
        args.dir.mkdir(parents=True, exist_ok=True)
        result = measure(args.dir, args.saves)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            result = measure(Path(tmp), args.saves)
    print(json.dumps({"saves": args.saves, **result}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
