"""Parameters: the table, config mapping, the file, and the MAVLink protocol through real pymavlink
encoding (and a real pymavlink mavutil client over UDP loopback)."""

from __future__ import annotations

import json
import math
import os
import socket
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.io.storage import WriteFailed, WriteFailure
from companion.nav.estimator import EstimatorConfig
from companion.nav.follower import FollowerConfig
from companion.params import (
    ESTIMATOR_PARAMS,
    FOLLOWER_PARAMS,
    LEG_PARAMS,
    PARAM_DEFS,
    PARAM_VALUE_WIRE_BYTES,
    RECEIVER_PRESETS,
    Outgoing,
    ParamError,
    ParamFile,
    ParamOutput,
    Params,
    ParamService,
    compass_declination_deg,
    decode_param_value,
    estimator_config_from,
    follower_config_from,
    markdown_table,
    param_values_from_configs,
)

DOCS = Path(__file__).resolve().parent.parent / "docs" / "parameters.md"
N = len(PARAM_DEFS)


# ----- wire helpers: every message crosses real MAVLink 2 bytes both ways -------------------------
class Wire:
    """A GCS encoder (sysid 255, compid 190) and a vehicle encoder (1, 1), each parsed by the other."""

    def __init__(self) -> None:
        self.gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.to_vehicle = mavlink.MAVLink(None)
        self.to_gcs = mavlink.MAVLink(None)
        self.bytes_to_gcs = 0

    def up(self, msg: mavlink.MAVLink_message) -> mavlink.MAVLink_message:
        (decoded,) = self.to_vehicle.parse_buffer(msg.pack(self.gcs))
        return decoded

    def down(self, outgoing: list[Outgoing] | tuple[Outgoing, ...]) -> list[mavlink.MAVLink_message]:
        out = []
        for o in outgoing:
            data = o.message.pack(self.vehicle)
            self.bytes_to_gcs += len(data)
            out.extend(self.to_gcs.parse_buffer(data) or [])
        return out


def request_list(target_system: int = 1, target_component: int = 1) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_param_request_list_message(target_system, target_component)


def request_read(name: str = "", index: int = -1) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_param_request_read_message(1, 1, name.encode(), index)


def param_set(name: str, value: float, ptype: int = mavlink.MAV_PARAM_TYPE_REAL32,
              target_system: int = 1, target_component: int = 1) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_param_set_message(target_system, target_component, name.encode(), value, ptype)


@pytest.fixture
def wire() -> Wire:
    return Wire()


# ----- the table ------------------------------------------------------------------------------
def test_table_names_are_unique_and_fit_param_id():
    names = [d.name for d in PARAM_DEFS]
    assert len(set(names)) == len(names)
    assert all(len(n) <= 16 for n in names)


def test_ardupilot_names_carry_ardupilot_defaults():
    p = Params()
    assert p["SYSID_THISMAV"] == 1
    assert p["WP_RADIUS"] == 2.0
    assert p["WP_SPEED"] == 0.0
    assert p["CRUISE_SPEED"] == 0.75
    assert p["WP_PIVOT_ANGLE"] == 60
    assert p["FS_TIMEOUT"] == 1.5  # ArduPilot Rover's default
    assert p["FS_GCS_TIMEOUT"] == 5.0
    assert p["FS_ACTION"] == 2  # Hold
    assert p["FS_GCS_ENABLE"] == 0
    assert p["ARMING_CHECK"] == 1
    assert p["MOT_THR_MIN"] == 18  # percent
    assert p["MOT_FULL_SPEED"] == 0.94


def test_defaults_give_the_navigation_cores_defaults():
    assert follower_config_from(Params()) == FollowerConfig()
    assert estimator_config_from(Params()) == EstimatorConfig()
    assert follower_config_from({}) == FollowerConfig()  # missing names read as defaults


def test_every_follower_and_estimator_field_has_a_parameter():
    p = Params()
    for name in FOLLOWER_PARAMS | ESTIMATOR_PARAMS:
        d = next(d for d in PARAM_DEFS if d.name == name)
        # nudge the value inside its range and check the config moves
        new = d.max_value if p[name] != d.max_value else d.min_value
        q = Params(values={name: new})
        if name == "WP_SPEED":
            continue  # checked below
        before = (follower_config_from(p), estimator_config_from(p))
        assert (follower_config_from(q), estimator_config_from(q)) != before, name
    assert LEG_PARAMS <= FOLLOWER_PARAMS


def test_each_config_field_declares_its_parameter_beside_it():
    """The table is built from the configs' field declarations: every estimator field has a parameter, every
    follower field but the start settle threshold; each parameter is declared once."""
    import dataclasses as dc

    from companion.param_decl import declared_fields

    assert {f.name for f in dc.fields(EstimatorConfig)} == {p[0] for p, _ in declared_fields(EstimatorConfig)}
    assert {f.name for f in dc.fields(FollowerConfig)} - {p[0] for p, _ in declared_fields(FollowerConfig)} == {
        "start_pos_sigma_m", "start_wait_max_s"}
    assert [p for p, _ in declared_fields(FollowerConfig) if len(p) == 2][:2] == [("xtrack_gains", "kp"),
                                                                                  ("xtrack_gains", "ki")]
    declared = [p.name for t in (FollowerConfig, EstimatorConfig) for _, d in declared_fields(t) for p in d.params]
    assert len(declared) == len(set(declared)) == len(FOLLOWER_PARAMS | ESTIMATOR_PARAMS)


def test_the_index_order_must_name_every_declaration_once():
    from companion.params import _ordered_defs

    a, b = PARAM_DEFS[:2]
    assert _ordered_defs((a, b), (b.name, a.name)) == (b, a)
    for declared, order in (((a, b), (a.name,)), ((a,), (a.name, b.name)), ((a, a), (a.name,)),
                            ((a, b), (a.name, b.name, a.name))):
        with pytest.raises(RuntimeError):
            _ordered_defs(declared, order)


def test_wp_speed_overrides_cruise_speed_and_zero_pivot_angle_disables_pivots():
    assert follower_config_from(Params(values={"WP_SPEED": 0.5})).cruise_speed_mps == 0.5
    assert follower_config_from(Params(values={"CRUISE_SPEED": 0.6})).cruise_speed_mps == 0.6
    assert follower_config_from(Params(values={"WP_PIVOT_ANGLE": 0})).pivot_angle_deg == 180.0
    cfg = follower_config_from(Params(values={"MOT_THR_MIN": 10, "MOT_THR_MAX": 90}))
    assert (cfg.limits.min_duty, cfg.limits.max_duty) == (0.10, 0.90)


def test_gains_reach_the_pid():
    g = follower_config_from(Params(values={"XTRK_P": 0.5, "XTRK_I": 0.01, "XTRK_D": 2.0, "XTRK_IMAX": 0.2,
                                            "XTRK_OUT_MAX": 0.4, "XTRK_I_BAND": 3.0})).xtrack_gains
    assert (g.kp, g.ki, g.kd, g.integral_limit, g.output_limit, g.integral_band) == (0.5, 0.01, 2.0, 0.2, 0.4, 3.0)


@pytest.mark.parametrize("model", ["neo6m", "rtk", "perfect"])
def test_configs_round_trip_through_parameter_values(model: str):
    est = estimator_config_from(Params(values=RECEIVER_PRESETS[model]))
    fol = FollowerConfig(cruise_speed_mps=0.6, pivot_angle_deg=45.0)
    p = Params(defaults=param_values_from_configs(fol, est))
    assert estimator_config_from(p) == est
    assert follower_config_from(p) == fol
    assert p.non_default() == {}  # they are defaults now: nothing to save


def test_compass_declination_is_radians_like_ardupilot():
    assert compass_declination_deg(Params(values={"COMPASS_DEC": math.radians(10.0)})) == pytest.approx(10.0)


def test_set_validates_and_counts_versions():
    p = Params()
    assert p.set("XTRK_P", 0.5) is not None
    assert p.set("XTRK_P", 0.5) is None  # unchanged
    assert p.version == 1
    for name, value in [("XTRK_P", 99.0), ("XTRK_P", math.nan), ("FS_ACTION", 1.5), ("FS_ACTION", 7), ("NOPE", 1)]:
        with pytest.raises(ParamError):
            p.set(name, value)
    assert p.version == 1 and p["XTRK_P"] == 0.5


def test_float32_values_keep_the_decimal_a_person_typed():
    d = next(d for d in PARAM_DEFS if d.name == "XTRK_P")
    as_float32 = mavlink.MAVLink_param_set_message(1, 1, b"XTRK_P", 0.45, 9)
    wire = Wire()
    received = wire.up(as_float32).param_value
    assert received != 0.45  # 0.44999998807907104 on the wire
    assert decode_param_value(d, received) == 0.45


@pytest.mark.parametrize("bound", [math.pi, -math.pi])
def test_a_range_bound_sent_as_float32_is_accepted(bound: float, wire: Wire):
    """COMPASS_DEC's range is +-pi; pi as a float32 (3.1415927) is above the double pi and was refused."""
    service = ParamService(Params())
    out = service.handle(wire.up(param_set("COMPASS_DEC", bound)), 0.0)
    assert out.changes and service.params["COMPASS_DEC"] == bound and not out.texts


def test_docs_table_is_current():
    assert markdown_table() in DOCS.read_text(encoding="utf-8"), "regenerate docs/parameters.md's table"


# ----- the protocol ---------------------------------------------------------------------------
def download(service: ParamService, wire: Wire, t0: float = 0.0, dt: float = 0.01,
             link: object = None) -> tuple[list[mavlink.MAVLink_message], list[tuple[float, int]], float]:
    """Run ticks until the stream ends; returns messages, (time, count) per tick, end time."""
    got: list[mavlink.MAVLink_message] = []
    per_tick: list[tuple[float, int]] = []
    t = t0
    while service.streaming and t < t0 + 60.0:
        t += dt
        batch = service.tick(t)
        assert all(o.link == link for o in batch)
        per_tick.append((t, len(batch)))
        got.extend(wire.down(batch))
    return got, per_tick, t


def test_request_list_streams_every_index_c_cast_and_paced(wire: Wire):
    service = ParamService(Params(values={"FS_ACTION": 1, "XTRK_P": 0.5}))
    assert service.handle(wire.up(request_list()), 0.0, link="radio") == ParamOutput()
    got, per_tick, end = download(service, wire, link="radio")
    assert [m.param_index for m in got] == list(range(N))
    assert {m.param_count for m in got} == {N}
    by_name = {m.param_id: m for m in got}
    assert by_name["FS_ACTION"].param_value == 1.0  # C-cast: the number, not the int's bytes
    assert by_name["FS_ACTION"].param_type == mavlink.MAV_PARAM_TYPE_INT8
    assert by_name["SYSID_THISMAV"].param_type == mavlink.MAV_PARAM_TYPE_INT16
    assert by_name["XTRK_P"].param_value == pytest.approx(0.5)
    assert by_name["XTRK_P"].param_type == mavlink.MAV_PARAM_TYPE_REAL32
    assert max(n for _, n in per_tick) <= service.max_per_tick
    # paced at the budget: N messages of 37 bytes at 1728 bytes/s, the first one free
    expected_s = (N - 1) * PARAM_VALUE_WIRE_BYTES / service.stream_bytes_per_s
    assert end == pytest.approx(expected_s, abs=0.05)
    assert wire.bytes_to_gcs == N * PARAM_VALUE_WIRE_BYTES
    # never ahead of the budget at any moment
    sent = 0
    for t, n in per_tick:
        sent += n
        assert sent * PARAM_VALUE_WIRE_BYTES <= service.stream_bytes_per_s * t + PARAM_VALUE_WIRE_BYTES + 1e-9


def test_rare_ticks_are_capped_per_call(wire: Wire):
    service = ParamService(Params())
    service.handle(wire.up(request_list()), 0.0)
    assert len(service.tick(10.0)) == service.max_per_tick


def test_link_rate_and_next_tick(wire: Wire):
    service = ParamService(Params())
    service.set_link_rate("udp", 100_000.0)
    service.handle(wire.up(request_list()), 0.0, link="udp")
    _, _, end = download(service, wire, link="udp", dt=0.001)
    assert end <= (N - 1) * PARAM_VALUE_WIRE_BYTES / 100_000.0 + 0.002  # at the link's rate, not the radio's
    assert service.next_tick_s(1.0) is None
    service.handle(wire.up(request_list()), 0.0, link="radio")
    service.tick(0.0)
    nxt = service.next_tick_s(0.0)
    assert nxt == pytest.approx(PARAM_VALUE_WIRE_BYTES / service.stream_bytes_per_s)


def test_request_list_restarts_and_links_are_independent(wire: Wire):
    service = ParamService(Params())
    service.handle(wire.up(request_list()), 0.0, link="a")
    service.tick(0.5)
    service.handle(wire.up(request_list(0, 0)), 0.5, link="a")  # restart, broadcast target
    service.handle(wire.up(request_list()), 0.5, link="b")
    got_a: list[int] = []
    got_b: list[int] = []
    t = 0.5
    while service.streaming:
        t += 0.01
        for o in service.tick(t):
            (got_a if o.link == "a" else got_b).append(o.message.param_index)
    assert got_a == list(range(N)) and got_b == list(range(N))


def test_missing_indices_can_be_read_by_index_as_qgc_does(wire: Wire):
    service = ParamService(Params())
    out = service.handle(wire.up(request_read(index=7)), 0.0, link="radio")
    (msg,) = wire.down(out.messages)
    assert (msg.param_id, msg.param_index, msg.param_count) == (PARAM_DEFS[7].name, 7, N)
    assert out.messages[0].link == "radio"


def test_read_by_name_uses_the_name_only_when_index_is_minus_one(wire: Wire):
    service = ParamService(Params())
    (msg,) = wire.down(service.handle(wire.up(request_read("WP_RADIUS")), 0.0).messages)
    assert (msg.param_id, msg.param_value, msg.param_index) == ("WP_RADIUS", 2.0, PARAM_DEFS.index(
        next(d for d in PARAM_DEFS if d.name == "WP_RADIUS")))
    (msg,) = wire.down(service.handle(wire.up(request_read("WP_RADIUS", 0)), 0.0).messages)
    assert msg.param_id == PARAM_DEFS[0].name


@pytest.mark.parametrize("req", [request_read("NO_SUCH_PARAM"), request_read(index=N)])
def test_unknown_read_gets_param_error(wire: Wire, req: mavlink.MAVLink_message):
    service = ParamService(Params())
    (msg,) = wire.down(service.handle(wire.up(req), 0.0, link="x").messages)
    assert msg.get_type() == "PARAM_ERROR"
    assert msg.error == mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST
    assert (msg.target_system, msg.target_component) == (255, 190)


def test_set_applies_saves_broadcasts_and_reports_the_change(wire: Wire):
    saved: list[dict[str, float]] = []
    service = ParamService(Params(), save=lambda p: saved.append(p.non_default()))
    out = service.handle(wire.up(param_set("XTRK_P", 2.5 + 1.0)), 1.0, link="radio")
    assert [o.link for o in out.messages] == [None]  # every ground station hears the new value
    (msg,) = wire.down(out.messages)
    assert (msg.param_id, msg.param_type) == ("XTRK_P", mavlink.MAV_PARAM_TYPE_REAL32)
    assert msg.param_value == pytest.approx(3.5)
    assert [(c.name, c.old_value, c.new_value) for c in out.changes] == [("XTRK_P", 2.5, 3.5)]
    assert saved == [{"XTRK_P": 3.5}]
    assert follower_config_from(service.params).xtrack_gains.kp == 3.5  # the next cycle's gain


def test_set_of_an_integer_parameter_c_cast_whatever_type_the_client_claims(wire: Wire):
    service = ParamService(Params())
    for ptype in (mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_REAL32):
        out = service.handle(wire.up(param_set("FS_ACTION", 1.0 if ptype == 2 else 0.0, ptype)), 0.0)
        assert out.changes and not out.texts
    assert service.params["FS_ACTION"] == 0


@pytest.mark.parametrize(("name", "value"), [("XTRK_P", 50.0), ("FS_ACTION", 1.5), ("FS_ACTION", 9.0),
                                             ("XTRK_P", math.inf), ("XTRK_P", math.nan), ("WP_RADIUS", -1.0)])
def test_refused_set_keeps_the_value_and_says_why(wire: Wire, name: str, value: float):
    saved: list[object] = []
    service = ParamService(Params(), save=saved.append)
    before = service.params[name]
    out = service.handle(wire.up(param_set(name, value)), 0.0, link="radio")
    msgs = wire.down(out.messages)
    assert [m.get_type() for m in msgs] == ["PARAM_VALUE", "PARAM_ERROR"]
    assert msgs[0].param_value == pytest.approx(before)
    assert msgs[1].error == mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE
    assert all(o.link == "radio" for o in out.messages)
    assert out.changes == () and saved == []
    assert service.params[name] == before and service.params.version == 0
    (text,) = out.texts
    assert name in text.text and "kept" in text.text and text.severity == mavlink.MAV_SEVERITY_WARNING


def test_set_of_unknown_name(wire: Wire):
    service = ParamService(Params())
    out = service.handle(wire.up(param_set("NO_SUCH_PARAM", 1.0)), 0.0)
    (msg,) = wire.down(out.messages)
    assert msg.get_type() == "PARAM_ERROR" and msg.error == mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST
    assert "NO_SUCH_PARAM" in out.texts[0].text


def test_param_error_can_be_turned_off_for_mavlink1_links(wire: Wire):
    service = ParamService(Params(), send_param_error=False)
    assert service.handle(wire.up(request_read("NOPE")), 0.0).messages == ()
    out = service.handle(wire.up(param_set("XTRK_P", 50.0)), 0.0)
    assert [o.message.get_type() for o in out.messages] == ["PARAM_VALUE"]


@pytest.mark.parametrize(("ts", "tc"), [(2, 1), (1, 2), (42, 0)])
def test_messages_for_someone_else_are_ignored(wire: Wire, ts: int, tc: int):
    service = ParamService(Params())
    other = param_set("XTRK_P", 0.5, target_system=ts, target_component=tc)
    assert service.handle(wire.up(other), 0.0) == ParamOutput()
    assert service.handle(wire.up(request_list(ts, tc)), 0.0) == ParamOutput()
    assert not service.streaming and service.params["XTRK_P"] == 2.5


def test_broadcast_target_is_accepted(wire: Wire):
    service = ParamService(Params(), sysid=7)
    assert service.handle(wire.up(param_set("XTRK_P", 0.5, target_system=0, target_component=0)), 0.0).changes
    assert service.handle(wire.up(param_set("XTRK_P", 0.6, target_system=7, target_component=1)), 0.0).changes


def test_other_messages_give_nothing(wire: Wire):
    service = ParamService(Params())
    hb = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)
    assert service.handle(wire.up(hb), 0.0) == ParamOutput()


def test_save_failure_keeps_the_value_and_says_so(wire: Wire):
    def refuse(_: Params) -> WriteFailed:
        return WriteFailed("params.json", WriteFailure.NO_SPACE, 28)

    service = ParamService(Params(), save=refuse)
    out = service.handle(wire.up(param_set("XTRK_P", 0.5)), 0.0)
    assert service.params["XTRK_P"] == 0.5 and out.changes
    assert out.texts[0].text == "Param XTRK_P set but not saved: disk full"
    assert out.texts[0].severity == mavlink.MAV_SEVERITY_ERROR


def test_sysid_change_says_it_needs_a_restart(wire: Wire):
    service = ParamService(Params())
    out = service.handle(wire.up(param_set("SYSID_THISMAV", 3.0, mavlink.MAV_PARAM_TYPE_INT16)), 0.0)
    assert out.changes and "restart" in out.texts[0].text


def test_set_local_broadcasts_like_param_set():
    service = ParamService(Params())
    out = service.set_local("WP_RADIUS", 3.0)
    assert out.changes[0].new_value == 3.0 and out.messages[0].link is None


# ----- the file -------------------------------------------------------------------------------
def test_file_round_trip_is_atomic_and_holds_only_changes(tmp_path: Path):
    f = ParamFile(tmp_path / "state" / "params.json")
    p = Params(values={"XTRK_P": 0.5, "FS_ACTION": 1, "WP_RADIUS": 2.0})
    f.save(p)
    doc = json.loads(f.path.read_text())
    assert doc["params"] == {"FS_ACTION": 1, "XTRK_P": 0.5}
    assert isinstance(doc["params"]["FS_ACTION"], int)
    assert os.listdir(f.path.parent) == ["params.json"]  # no temporary file left
    loaded = f.load()
    assert loaded.warnings == ()
    assert Params(values=loaded.values).non_default() == p.non_default()


def test_missing_file_is_defaults_without_warnings(tmp_path: Path):
    assert ParamFile(tmp_path / "params.json").load().values == {}
    assert ParamFile(tmp_path / "params.json").load().warnings == ()


def test_unknown_and_out_of_range_values_are_skipped_with_warnings(tmp_path: Path):
    path = tmp_path / "params.json"
    path.write_text(json.dumps({"format": "rover-companion-params", "version": 1, "params": {
        "XTRK_P": 0.6, "OLD_PARAM": 3, "XTRK_D": 99.0, "FS_ACTION": "hold", "WP_RADIUS": True}}))
    result = ParamFile(path).load()
    assert result.values == {"XTRK_P": 0.6}
    text = "\n".join(result.warnings)
    assert "OLD_PARAM" in text and "XTRK_D 99 is outside" in text and "FS_ACTION" in text and "WP_RADIUS" in text
    assert len(result.warnings) == 4


@pytest.mark.parametrize("content", ["{not json", '["a list"]', '{"params": 3}', "", '{"format": "x", "params": {}}'])
def test_corrupt_file_gives_defaults_a_clear_warning_and_is_kept_aside(tmp_path: Path, content: str):
    path = tmp_path / "params.json"
    path.write_text(content)
    result = ParamFile(path).load()
    assert result.values == {}
    (warning,) = result.warnings
    assert "params.json" in warning and "defaults" in warning
    (kept,) = tmp_path.glob("params.json.corrupt-*")
    assert kept.read_text() == content and kept.name in warning
    assert not path.exists()


def test_binary_garbage_file(tmp_path: Path):
    path = tmp_path / "params.json"
    path.write_bytes(b"\xff\xfe\x00garbage")
    result = ParamFile(path).load()
    assert result.values == {} and len(result.warnings) == 1


def test_service_with_file_persists_across_restart(tmp_path: Path, wire: Wire):
    f = ParamFile(tmp_path / "params.json")
    service = ParamService(Params(values=f.load().values), save=f.save)
    service.handle(wire.up(param_set("XTRK_D", 1.5)), 0.0)
    restarted = Params(values=f.load().values)
    assert restarted["XTRK_D"] == 1.5
    assert follower_config_from(restarted).xtrack_gains.kd == 1.5


# ----- a real pymavlink client over UDP ----------------------------------------------------------
def test_pymavlink_client_fetches_all_and_sets_over_udp(tmp_path: Path):
    """mavutil as a ground station (what MAVProxy's param module is built on): fetch every parameter,
    set one, read it back; the vehicle side is the service behind a UDP socket."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    port = sock.getsockname()[1]
    f = ParamFile(tmp_path / "params.json")
    service = ParamService(Params(), save=f.save)
    encoder = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = mavlink.MAVLink(None)
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190,
                                     dialect="ardupilotmega")
    peer: list[tuple[str, int]] = []
    t0 = time.monotonic()

    def send(outgoing: list[Outgoing] | tuple[Outgoing, ...]) -> None:
        for o in outgoing:
            sock.sendto(o.message.pack(encoder), peer[0])

    def pump() -> None:
        now = time.monotonic() - t0
        try:
            while True:
                data, addr = sock.recvfrom(65536)
                if not peer:
                    peer.append(addr)
                for msg in parser.parse_buffer(data) or []:
                    send(service.handle(msg, now, link="udp").messages)
        except BlockingIOError:
            pass
        send(service.tick(now))

    def until(cond, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            assert time.monotonic() < deadline, "timed out"
            pump()
            gcs.recv_match(blocking=True, timeout=0.005)

    try:
        gcs.target_system, gcs.target_component = 1, 1
        gcs.param_fetch_all()
        until(lambda: len(gcs.params) == N)
        assert gcs.params["FS_ACTION"] == 2.0 and gcs.params["WP_RADIUS"] == 2.0
        gcs.param_set_send("XTRK_P", 0.5)  # mavutil claims REAL32, as MAVProxy does for unknown types
        until(lambda: abs(gcs.params["XTRK_P"] - 0.5) < 1e-6)
        gcs.param_set_send("FS_ACTION", 1, mavlink.MAV_PARAM_TYPE_INT8)
        until(lambda: gcs.params["FS_ACTION"] == 1.0)
        assert Params(values=f.load().values).non_default() == {"XTRK_P": 0.5, "FS_ACTION": 1.0}
    finally:
        gcs.close()
        sock.close()
