"""The geofence and rally points of a QGroundControl .plan file, as the items a ground station uploads.

QGroundControl keeps them beside the mission: ``geoFence`` holds ``polygons`` (``polygon``: a list
of [lat, lon], ``inclusion``: true or false) and ``circles`` (``circle``: {``center``: [lat, lon],
``radius``: metres}, ``inclusion``), and ``rallyPoints`` holds ``points`` ([lat, lon, alt]). QGC
uploads them as MAV_MISSION_TYPE_FENCE items (NAV_FENCE_POLYGON_VERTEX_INCLUSION/EXCLUSION with
the vertex count in param1, NAV_FENCE_CIRCLE_INCLUSION/EXCLUSION with the radius in param1) and
MAV_MISSION_TYPE_RALLY items (NAV_RALLY_POINT); this module turns the file into those items, so the
simulator uploads what QGC would. The mission store validates them on upload, as from QGC.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.mission.items import MAV_FRAME_GLOBAL_RELATIVE_ALT, MissionItem
from companion.mission.validate import MissionError

FENCE_POLYGON_INCLUSION = 5001
FENCE_POLYGON_EXCLUSION = 5002
FENCE_CIRCLE_INCLUSION = 5003
FENCE_CIRCLE_EXCLUSION = 5004
RALLY_POINT = 5100


@dataclass(frozen=True, slots=True)
class PlanZones:
    fence: tuple[MissionItem, ...] = ()
    rally: tuple[MissionItem, ...] = ()


def _latlon(raw: Any, source: str, where: str) -> tuple[float, float]:
    if not isinstance(raw, list) or len(raw) < 2 or not all(isinstance(v, int | float) for v in raw[:2]):
        raise MissionError(source, f"{where}: expected [latitude, longitude], got {raw!r}")
    lat, lon = float(raw[0]), float(raw[1])
    if not (math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90.0 and abs(lon) <= 180.0):
        raise MissionError(source, f"{where}: {lat}, {lon} is not a position")
    return lat, lon


def parse_plan_zones(text: str, source: str) -> PlanZones:
    """The fence and rally items of a .plan file's text (none when it has neither, or is not a .plan)."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError:
        return PlanZones()  # a WPL 110 file: no zones
    if not isinstance(doc, dict):
        return PlanZones()
    fence: list[MissionItem] = []
    geofence = doc.get("geoFence") or {}
    for i, poly in enumerate(geofence.get("polygons") or [], start=1):
        vertices = poly.get("polygon") if isinstance(poly, dict) else None
        if not isinstance(vertices, list) or len(vertices) < 3:
            raise MissionError(source, f"geoFence polygon {i}: needs at least 3 vertices")
        command = FENCE_POLYGON_INCLUSION if poly.get("inclusion", True) else FENCE_POLYGON_EXCLUSION
        for vertex in vertices:
            lat, lon = _latlon(vertex, source, f"geoFence polygon {i}")
            fence.append(MissionItem(seq=len(fence), command=command, frame=MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                     param1=float(len(vertices)), lat_deg=lat, lon_deg=lon))
    for i, circ in enumerate(geofence.get("circles") or [], start=1):
        body = circ.get("circle") if isinstance(circ, dict) else None
        if not isinstance(body, dict) or not isinstance(body.get("radius"), int | float):
            raise MissionError(source, f"geoFence circle {i}: needs a circle with a center and a radius")
        lat, lon = _latlon(body.get("center"), source, f"geoFence circle {i}")
        command = FENCE_CIRCLE_INCLUSION if circ.get("inclusion", True) else FENCE_CIRCLE_EXCLUSION
        fence.append(MissionItem(seq=len(fence), command=command, frame=MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                 param1=float(body["radius"]), lat_deg=lat, lon_deg=lon))
    rally: list[MissionItem] = []
    for i, point in enumerate((doc.get("rallyPoints") or {}).get("points") or [], start=1):
        lat, lon = _latlon(point, source, f"rally point {i}")
        alt = float(point[2]) if len(point) > 2 and isinstance(point[2], int | float) else 0.0
        rally.append(MissionItem(seq=len(rally), command=RALLY_POINT, frame=MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                 lat_deg=lat, lon_deg=lon, alt_m=alt))
    return PlanZones(tuple(fence), tuple(rally))


def load_plan_zones(path: str | Path) -> PlanZones:
    """The fence and rally items of a mission file (none for a WPL 110 file)."""
    path = Path(path)
    return parse_plan_zones(path.read_text(encoding="utf-8", errors="replace"), str(path))
