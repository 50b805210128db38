"""When a parameter change takes effect: a restart-needed one (``reboot_required``) says so when set, by
STATUSTEXT from the ground-station edge; every other one is in force as soon as PARAM_SET is answered
(the vehicle holds the new value, its rebuilt configs, and the follower and estimator run on them).

Every message crosses real MAVLink 2 bytes (pymavlink) between a ground station and the GcsEndpoint.
COMPASS_DEC, which the runtime applies to the heading reader, is covered by
tests/test_runtime_safety.py::test_compass_declination_takes_effect_when_set.
"""

from __future__ import annotations

from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mavlink.gcs import GcsEndpoint
from companion.mission.items import MAV_CMD_NAV_WAYPOINT, Mission, MissionItem
from companion.mission.protocol import MissionProtocol
from companion.mission.store import MissionStore
from companion.nav.geo import LocalFrame
from companion.params import (
    ESTIMATOR_PARAMS,
    FOLLOWER_PARAMS,
    PARAM_DEFS,
    ParamDef,
    Params,
    ParamService,
    estimator_config_from,
    follower_config_from,
)
from companion.vehicle import ACCEPTED, BaseState, FlightMode, Vehicle

HOME = (38.40645, -110.79192)
FRAME = LocalFrame(*HOME)
GCS = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
VEHICLE = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)


def _other_value(d: ParamDef) -> float:
    return d.max_value if d.default != d.max_value else d.min_value


def _param_set(d: ParamDef, value: float) -> Any:
    msg = mavlink.MAVLink_param_set_message(1, 1, d.name.encode(), value, d.param_type)
    (decoded,) = mavlink.MAVLink(None).parse_buffer(msg.pack(GCS))
    return decoded


def _down(outbound: list[Any]) -> list[Any]:
    parser = mavlink.MAVLink(None)
    return [m for o in outbound for m in parser.parse_buffer(o.message.pack(VEHICLE)) or []]


def _texts(messages: list[Any]) -> list[str]:
    return [m.text for m in messages if m.get_type() == "STATUSTEXT"]


def _driving_endpoint() -> GcsEndpoint:
    """A GcsEndpoint whose vehicle is armed in AUTO on a two-waypoint mission (follower and estimator running)."""
    a, b = FRAME.to_ll(0, 10), FRAME.to_ll(0, 20)
    mission = Mission(home=MissionItem(seq=0, command=MAV_CMD_NAV_WAYPOINT, lat_deg=HOME[0], lon_deg=HOME[1]),
                      items=(MissionItem(seq=1, command=MAV_CMD_NAV_WAYPOINT, lat_deg=a[0], lon_deg=a[1]),
                             MissionItem(seq=2, command=MAV_CMD_NAV_WAYPOINT, lat_deg=b[0], lon_deg=b[1])))
    params = Params()
    vehicle = Vehicle(params, follower_config_from(params), estimator_config_from(params), mission=mission)
    t = 0.0
    for k in range(60):
        t = k * 0.05
        vehicle.on_compass(0.0, t)
        if k % 4 == 0:
            vehicle.on_gps(HOME[0], HOME[1], 0.0, 0.0, True, t)
        vehicle.on_base(BaseState(connected=True), t)
        vehicle.step(t)
    assert vehicle.arm(t).code == ACCEPTED and vehicle.set_mode(int(FlightMode.AUTO), t).code == ACCEPTED
    vehicle.step(t + 0.05)
    store = MissionStore(None)
    store.load()
    return GcsEndpoint(vehicle, store, MissionProtocol(store), ParamService(params))


def test_sysid_set_by_param_set_says_it_takes_effect_after_a_restart() -> None:
    ep = _driving_endpoint()
    sysid = next(d for d in PARAM_DEFS if d.name == "SYSID_THISMAV")
    out = _down(ep.receive(_param_set(sysid, 7), "gcs", 3.2))
    assert [(m.param_id, m.param_value) for m in out if m.get_type() == "PARAM_VALUE"] == [("SYSID_THISMAV", 7.0)]
    assert _texts(out) == ["SYSID_THISMAV takes effect after a restart"]
    assert ep.params.params["SYSID_THISMAV"] == 7  # stored (and saved) for the next start


@pytest.mark.parametrize("d", PARAM_DEFS, ids=lambda d: d.name)
def test_only_a_restart_needed_parameter_says_so(d: ParamDef) -> None:
    out = ParamService(Params()).handle(_param_set(d, _other_value(d)), 0.0)
    assert out.changes
    restart = [t.text for t in out.texts if "restart" in t.text]
    assert restart == ([f"{d.name} takes effect after a restart"] if d.reboot_required else [])


@pytest.mark.parametrize("d", [d for d in PARAM_DEFS if not d.reboot_required], ids=lambda d: d.name)
def test_every_other_parameter_is_in_force_when_param_set_is_answered(d: ParamDef) -> None:
    ep = _driving_endpoint()
    vehicle = ep.vehicle
    before_follower, before_estimator = vehicle.follower_config, vehicle.estimator_config
    value = _other_value(d)
    out = _down(ep.receive(_param_set(d, value), "gcs", 3.2))
    assert [m.param_value for m in out if m.get_type() == "PARAM_VALUE"] == [pytest.approx(value)]
    assert not any("restart" in t for t in _texts(out))
    assert vehicle.params[d.name] == pytest.approx(value)  # what the vehicle reads on its next decision
    new = ep.params.params
    if d.name in FOLLOWER_PARAMS:
        assert vehicle.follower_config == follower_config_from(new) != before_follower
        assert vehicle.follower.config == vehicle.follower_config  # the running follower has it
        assert vehicle.follower.pid.gains == vehicle.follower_config.xtrack_gains
    if d.name in ESTIMATOR_PARAMS:
        assert vehicle.estimator_config == estimator_config_from(new) != before_estimator
        assert vehicle.estimator is not None and vehicle.estimator.config == vehicle.estimator_config
    if d.name == "NAV_FOLLOWER":
        assert type(vehicle.follower).__name__ == "L1Follower"  # the leg restarted with the other follower (3)
