"""Helpers shared by the vehicle and endpoint tests (plain functions, not fixtures): a vehicle, its
sensors fed for a while, an endpoint around it, and a mission with a DO item."""

from __future__ import annotations

from companion.mavlink.gcs import GcsEndpoint
from companion.mission.items import MAV_CMD_DO_CHANGE_SPEED, MAV_CMD_NAV_WAYPOINT, Mission, MissionItem
from companion.mission.protocol import MissionProtocol
from companion.mission.store import MissionStore
from companion.nav.geo import LocalFrame
from companion.params import Params, ParamService, estimator_config_from, follower_config_from
from companion.vehicle import BaseState, Vehicle

HOME = (38.40645, -110.79192)
FRAME = LocalFrame(*HOME)


def mission_with_speed_change() -> Mission:
    a = FRAME.to_ll(0, 10)
    b = FRAME.to_ll(0, 20)
    return Mission(
        home=MissionItem(seq=0, command=MAV_CMD_NAV_WAYPOINT, lat_deg=HOME[0], lon_deg=HOME[1]),
        items=(
            MissionItem(seq=1, command=MAV_CMD_NAV_WAYPOINT, lat_deg=a[0], lon_deg=a[1]),
            MissionItem(seq=2, command=MAV_CMD_DO_CHANGE_SPEED, frame=2, param2=0.5),
            MissionItem(seq=3, command=MAV_CMD_NAV_WAYPOINT, lat_deg=b[0], lon_deg=b[1]),
        ),
    )


def make_vehicle(params: Params | None = None, mission: Mission | None = None) -> Vehicle:
    p = params or Params()
    return Vehicle(p, follower_config_from(p), estimator_config_from(p), mission=mission)


def feed_sensors(v: Vehicle, t0: float, seconds: float, e: float = 0.0, n: float = 0.0) -> float:
    """Compass and base every 50 ms, a GPS fix every 200 ms, at (e, n) m from HOME; the last time fed."""
    t = t0
    lat, lon = FRAME.to_ll(e, n)
    for k in range(int(seconds * 20)):
        t = t0 + k * 0.05
        v.on_compass(0.0, t)
        if k % 4 == 0:
            v.on_gps(lat, lon, 0.0, 0.0, True, t)
        v.on_base(BaseState(connected=True), t)
    return t


def build_endpoint(link_bps: float = 5760.0) -> GcsEndpoint:
    params = Params()
    v = make_vehicle(params)
    store = MissionStore(None)
    store.load()
    return GcsEndpoint(v, store, MissionProtocol(store), ParamService(params), link_bytes_per_s=link_bps)
