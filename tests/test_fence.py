"""Geofence geometry (companion.nav.fence) and its enforcement in the running companion."""

from __future__ import annotations

import dataclasses

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mission.items import MissionItem
from companion.nav.fence import Fence, point_in_polygon_en
from companion.nav.geo import LocalFrame, haversine_m
from tests.sitl_gcs import Gcs, free_udp_port, sitl_process, waypoint

HOME = (38.40645, -110.79192)
FRAME = LocalFrame(*HOME)


def square(cmd: int, half_m: float, frame: LocalFrame = FRAME, centre_en: tuple[float, float] = (0.0, 0.0)):
    e0, n0 = centre_en
    corners = [(e0 - half_m, n0 - half_m), (e0 + half_m, n0 - half_m), (e0 + half_m, n0 + half_m),
               (e0 - half_m, n0 + half_m)]
    return [MissionItem(seq=0, command=cmd, frame=0, param1=4, lat_deg=lat, lon_deg=lon)
            for lat, lon in (frame.to_ll(e, n) for e, n in corners)]


def test_point_in_polygon_even_odd() -> None:
    assert point_in_polygon_en([(-1, -1), (1, -1), (1, 1), (-1, 1)])
    assert not point_in_polygon_en([(1, -1), (3, -1), (3, 1), (1, 1)])  # entirely east
    # A concave "U": the origin sits in the notch, outside.
    assert not point_in_polygon_en([(-2, -1), (2, -1), (2, 2), (1, 2), (1, -0.5), (-1, -0.5), (-1, 2), (-2, 2)])


def test_inclusion_and_exclusion_areas() -> None:
    items = square(5001, 50.0) + square(5002, 5.0, centre_en=(20.0, 0.0)) + [
        MissionItem(seq=0, command=5004, frame=0, param1=4.0, lat_deg=FRAME.to_ll(-20, 0)[0],
                    lon_deg=FRAME.to_ll(-20, 0)[1])]
    fence = Fence.from_items(items)
    assert fence.present and len(fence.inclusion_polygons) == 1 and len(fence.exclusion_polygons) == 1
    assert fence.breach(*FRAME.to_ll(0, 0)) is None
    assert fence.breach(*FRAME.to_ll(0, 60)) == "outside inclusion polygon 1"
    assert fence.breach(*FRAME.to_ll(20, 1)) == "inside exclusion polygon 1"
    assert fence.breach(*FRAME.to_ll(-21, 0)) == "inside exclusion circle 1"
    assert fence.breach(*FRAME.to_ll(-25, 0)) is None


def test_two_polygons_are_told_apart_by_their_vertex_count_and_both_must_hold() -> None:
    fence = Fence.from_items(square(5001, 30.0) + square(5001, 30.0, centre_en=(40.0, 0.0)))
    assert len(fence.inclusion_polygons) == 2
    assert fence.breach(*FRAME.to_ll(20, 0)) is None  # in the overlap
    assert fence.breach(*FRAME.to_ll(-20, 0)) == "outside inclusion polygon 2"


def test_a_fence_across_the_antimeridian() -> None:
    frame = LocalFrame(-16.8, 179.9995)  # Taveuni
    fence = Fence.from_items(square(5001, 100.0, frame=frame))
    assert fence.breach(*frame.to_ll(60.0, 0.0)) is None  # east of 180: longitude -179.9990
    assert frame.to_ll(60.0, 0.0)[1] < 0
    assert fence.breach(*frame.to_ll(150.0, 0.0)) == "outside inclusion polygon 1"


def test_a_return_point_alone_is_no_fence() -> None:
    assert not Fence.from_items([MissionItem(seq=0, command=5000, frame=0, lat_deg=HOME[0], lon_deg=HOME[1])]).present


@pytest.mark.sitl
def test_leaving_an_enforced_fence_in_guided_holds_the_rover(tmp_path) -> None:
    port = free_udp_port()
    with sitl_process(tmp_path / "state", port, speedup=5.0):
        gcs = Gcs(port)
        try:
            gcs.wait_type("HEARTBEAT", 30)
            gcs.wait_ready()
            pos = gcs.wait_type("GLOBAL_POSITION_INT", 5)
            here = LocalFrame(pos.lat / 1e7, pos.lon / 1e7)
            radius_m = 12.0
            circle = mavlink.MAVLink_mission_item_int_message(
                1, 1, 0, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, 0, 1, radius_m, 0, 0, 0,
                pos.lat, pos.lon, 0, mavlink.MAV_MISSION_TYPE_FENCE)
            assert gcs.upload([circle], mission_type=mavlink.MAV_MISSION_TYPE_FENCE) == mavlink.MAV_MISSION_ACCEPTED
            gcs.mav.param_set_send(1, 1, b"FENCE_ENABLE", 1, mavlink.MAV_PARAM_TYPE_INT8)
            gcs.wait_type("PARAM_VALUE", 5, lambda m: m.param_id == "FENCE_ENABLE" and m.param_value == 1)
            status = gcs.wait_type("SYS_STATUS", 5, lambda m: m.onboard_control_sensors_enabled
                                   & mavlink.MAV_SYS_STATUS_GEOFENCE)
            assert status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_GEOFENCE  # inside
            gcs.arm_when_ready()
            target = here.to_ll(0.0, 30.0)
            item = waypoint(0, *target)
            item.current = 2
            gcs.mav.send(item)
            assert gcs.wait_type("MISSION_ACK", 5).type == mavlink.MAV_MISSION_ACCEPTED
            gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "Fence breach: outside inclusion circle 1" in m.text,
                     60, "fence breach")
            gcs.wait_type("HEARTBEAT", 5, lambda m: m.custom_mode == 4)  # HOLD
            gcs.wait_type("VFR_HUD", 10, lambda m: m.groundspeed < 0.05)
            end = gcs.wait_type("GLOBAL_POSITION_INT", 5)
            outside = gcs.wait_type("SYS_STATUS", 5)
        finally:
            gcs.close()
    stopped_m = haversine_m(end.lat / 1e7, end.lon / 1e7, pos.lat / 1e7, pos.lon / 1e7)
    assert radius_m < stopped_m < radius_m + 2.0, stopped_m  # at the boundary, not at the target 30 m out
    assert not outside.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_GEOFENCE
    assert "go-to point" not in " ".join(gcs.texts)




def test_a_stored_fence_and_rally_points_reach_the_vehicle_at_start(tmp_path) -> None:
    """After a restart the companion enforces the fence and uses the rally points it had saved."""
    from companion.mavlink.gcs import GcsEndpoint
    from companion.mission.protocol import MissionProtocol
    from companion.mission.store import MissionStore
    from companion.params import Params, ParamService
    from tests.vehicle_helpers import make_vehicle

    saved = MissionStore(tmp_path)
    saved.load()
    saved.replace(mavlink.MAV_MISSION_TYPE_FENCE,
                  tuple(dataclasses.replace(v, seq=i) for i, v in enumerate(square(5001, 30.0))))
    saved.replace(mavlink.MAV_MISSION_TYPE_RALLY, (MissionItem(seq=0, command=5100, frame=3, lat_deg=HOME[0],
                                                               lon_deg=HOME[1]),))
    store = MissionStore(tmp_path)
    store.load()
    params = Params()
    vehicle = make_vehicle(params)
    GcsEndpoint(vehicle, store, MissionProtocol(store), ParamService(params))
    assert vehicle.fence.present and vehicle.fence.breach(*FRAME.to_ll(0.0, 40.0)) == "outside inclusion polygon 1"
    assert vehicle.rally_points == (HOME,)


def test_arming_is_refused_outside_an_enforced_fence() -> None:
    from companion.mavlink.texts import event_text
    from companion.params import Params
    from companion.vehicle import ACCEPTED, DENIED, PrearmFailed, PrearmProblem
    from tests.vehicle_helpers import feed_sensors, make_vehicle

    vehicle = make_vehicle(Params(values={"FENCE_ENABLE": 1}))
    vehicle.set_fence(Fence.from_items(square(5001, 10.0, centre_en=(0.0, 40.0))))  # 40 m north of the rover
    t = feed_sensors(vehicle, 0.0, 3.0)
    vehicle.step(t)
    assert vehicle.prearm_failures(t) == [PrearmProblem.FENCE_BREACH]
    assert vehicle.arm(t).code == DENIED
    refused = [e for e in vehicle.take_events() if isinstance(e, PrearmFailed)]
    said = [event_text(e) for e in refused]
    assert said == [(mavlink.MAV_SEVERITY_CRITICAL, "PreArm: fence: outside inclusion polygon 1")]
    vehicle.set_fence(Fence.from_items(square(5001, 10.0)))  # around the rover
    vehicle.step(t + 0.05)
    assert vehicle.arm(t + 0.05).code == ACCEPTED
