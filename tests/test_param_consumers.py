"""Every parameter has a consumer: a config field the vehicle builds and the navigation code reads, or a
direct read by the module its declaration names; and each directly read parameter changes what the vehicle
does. A declaration nobody reads (FS_TIMEOUT was one: documented, read nowhere) fails here.

The structural check reads companion/'s source with ``ast``: a config field counts as read when some module
loads the attribute (``config.wp_radius_m``, ``gains.kp``); a direct parameter counts as read when its
consumer module subscripts or ``.get``s its name (``params.get("FS_TIMEOUT", ...)``), itself or through a
function of companion.params that does (``compass_declination_deg``). Docstrings and writes do not count.
SYSID_THISMAV and COMPASS_DEC are also proven by behaviour in tests/test_runtime_safety.py (the ground
station sees the system id set; a declination set by PARAM_SET turns the next heading).
"""

from __future__ import annotations

import ast
import dataclasses
import importlib.util
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from companion.mission.items import MAV_CMD_NAV_WAYPOINT, Mission, MissionItem
from companion.nav.estimator import EstimatorConfig
from companion.nav.fence import Fence
from companion.nav.follower import FollowerConfig
from companion.nav.geo import LocalFrame
from companion.nav.l1 import L1Config
from companion.nav.loiter import LoiterConfig
from companion.nav.pure_pursuit import PurePursuitConfig
from companion.param_decl import REAL32, ParamDef, declared_fields, param
from companion.params import (
    CONFIG_TYPES,
    DIRECT_PARAMS,
    PARAM_DEFS,
    Params,
    estimator_config_from,
    follower_config_from,
)
from companion.vehicle import ACCEPTED, BaseState, FlightMode, Vehicle

PACKAGE = Path(__file__).resolve().parent.parent / "companion"
#: The function that builds each config from parameter values (the vehicle, runtime and GCS call them).
BUILDERS: dict[type, str] = {FollowerConfig: "follower_config_from", EstimatorConfig: "estimator_config_from",
                             PurePursuitConfig: "pure_pursuit_config_from", L1Config: "l1_config_from",
                             LoiterConfig: "loiter_config_from"}
#: Modules that declare or map parameters: a mention there is not a use.
NOT_CONSUMERS = frozenset({"companion.params", "companion.param_decl"})


# ----- the structural check ------------------------------------------------------------------------
@dataclass
class ModuleReads:
    names_read: set[str] = field(default_factory=set)  # "X" of params["X"] / params.get("X", ...)
    attributes_read: set[str] = field(default_factory=set)
    called: set[str] = field(default_factory=set)  # names of functions called
    function_reads: dict[str, set[str]] = field(default_factory=dict)  # top-level def -> names it reads


def _reads_in(tree: ast.AST) -> tuple[set[str], set[str], set[str]]:
    names: set[str] = set()
    attrs: set[str] = set()
    called: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Subscript) and isinstance(node.ctx, ast.Load):
            if isinstance(node.slice, ast.Constant) and isinstance(node.slice.value, str):
                names.add(node.slice.value)
        elif isinstance(node, ast.Call):
            f = node.func
            if isinstance(f, ast.Attribute) and f.attr == "get" and node.args:
                first = node.args[0]
                if isinstance(first, ast.Constant) and isinstance(first.value, str):
                    names.add(first.value)
            called.add(f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else "")
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Load):
            attrs.add(node.attr)
    return names, attrs, called


def scan(sources: Mapping[str, str]) -> dict[str, ModuleReads]:
    """What each module (dotted name -> source) reads."""
    out: dict[str, ModuleReads] = {}
    for module, source in sources.items():
        tree = ast.parse(source)
        names, attrs, called = _reads_in(tree)
        reads = ModuleReads(names, attrs, called)
        for node in tree.body:
            if isinstance(node, ast.FunctionDef):  # a helper reads a name it passes on: _get(params, "X")
                reads.function_reads[node.name] = _reads_in(node)[0] | {
                    a.value for call in ast.walk(node) if isinstance(call, ast.Call) for a in call.args
                    if isinstance(a, ast.Constant) and isinstance(a.value, str)}
        out[module] = reads
    return out


def package_sources() -> dict[str, str]:
    return {"companion." + ".".join(p.relative_to(PACKAGE).with_suffix("").parts).removesuffix(".__init__"):
            p.read_text(encoding="utf-8") for p in sorted(PACKAGE.rglob("*.py"))}


def unconsumed(defs: Iterable[ParamDef], config_types: Iterable[type], builders: Mapping[type, str],
               sources: Mapping[str, str]) -> list[str]:
    """Why each parameter in ``defs`` that nothing consumes is unconsumed ([] when every one is used)."""
    reads = scan(sources)
    users = {m: r for m, r in reads.items() if m not in NOT_CONSUMERS}
    params_module = reads.get("companion.params", ModuleReads())
    fed_by: dict[str, tuple[type, tuple[str, ...]]] = {}
    for t in config_types:
        for path, decl in declared_fields(t):
            for p in decl.params:
                fed_by[p.name] = (t, path)
    problems: list[str] = []
    for d in defs:
        if d.name in fed_by:
            t, path = fed_by[d.name]
            if not any(builders.get(t, "?") in r.called for r in users.values()):
                problems.append(f"{d.name}: feeds {t.__name__}, which nothing builds from parameters")
            elif not any(path[-1] in r.attributes_read for r in users.values()):
                problems.append(f"{d.name}: feeds {t.__name__}.{'.'.join(path)}, which nothing reads")
            continue
        if not d.consumer:
            problems.append(f"{d.name}: no config field declares it and it names no consumer")
            continue
        consumer = reads.get(d.consumer)
        if consumer is None:
            problems.append(f"{d.name}: its consumer {d.consumer} does not exist")
            continue
        via = {fn for fn, names in params_module.function_reads.items() if d.name in names}
        if d.name not in consumer.names_read and not via & consumer.called:
            problems.append(f"{d.name}: its consumer {d.consumer} does not read it")
    return problems


def test_every_parameter_has_a_consumer() -> None:
    assert unconsumed(PARAM_DEFS, CONFIG_TYPES, BUILDERS, package_sources()) == []


def test_every_direct_parameter_names_a_real_module_and_no_config_declares_it() -> None:
    config_names = {p.name for t in CONFIG_TYPES for _, decl in declared_fields(t) for p in decl.params}
    for d in DIRECT_PARAMS:
        assert importlib.util.find_spec(d.consumer) is not None, d.name
        assert d.name not in config_names
    assert all(d.consumer == "" for d in PARAM_DEFS if d.name in config_names)


def test_a_declaration_nobody_reads_fails_the_check() -> None:
    sources = package_sources()
    spare = ParamDef("FS_SPARE", REAL32, 1.0, 0.0, 2.0, "s", "A failsafe nobody implements.", "failsafe",
                     consumer="companion.vehicle")
    orphan = ParamDef("ORPHAN", REAL32, 1.0, 0.0, 2.0, "", "Names no consumer.", "system")
    assert unconsumed((*PARAM_DEFS, spare, orphan), CONFIG_TYPES, BUILDERS, sources) == [
        "FS_SPARE: its consumer companion.vehicle does not read it",
        "ORPHAN: no config field declares it and it names no consumer",
    ]
    # The consumer must be the module that reads it: FS_TIMEOUT is the vehicle's, not the runtime's.
    moved = dataclasses.replace(next(d for d in PARAM_DEFS if d.name == "FS_TIMEOUT"), consumer="companion.runtime")
    assert unconsumed((moved,), CONFIG_TYPES, BUILDERS, sources) == [
        "FS_TIMEOUT: its consumer companion.runtime does not read it"]
    # A docstring that mentions a name is not a read.
    assert unconsumed((spare,), CONFIG_TYPES, BUILDERS, {"companion.vehicle": '"""FS_SPARE: not read."""\n'})


def test_a_config_field_nobody_reads_fails_the_check() -> None:
    @dataclass(frozen=True)
    class Extended(FollowerConfig):
        spare_turn_gain_xyz: float = field(default=1.0, metadata=param(
            "XTRK_SPARE", REAL32, 0.0, 2.0, "", "xtrack", "A gain the follower never reads."))

    (spare,) = (p.definition(1.0) for path, decl in declared_fields(Extended) if path == ("spare_turn_gain_xyz",)
                for p in decl.params)
    sources = package_sources()
    assert unconsumed((spare,), (Extended,), {Extended: "follower_config_from"}, sources) == [
        "XTRK_SPARE: feeds Extended.spare_turn_gain_xyz, which nothing reads"]
    assert unconsumed((spare,), (Extended,), {Extended: "extended_config_from"}, sources) == [
        "XTRK_SPARE: feeds Extended, which nothing builds from parameters"]


# ----- behaviour: each parameter the vehicle reads directly changes what it does ---------------------
HOME = (38.40645, -110.79192)
FRAME = LocalFrame(*HOME)


def _mission() -> Mission:
    a, b = FRAME.to_ll(0, 10), FRAME.to_ll(0, 20)
    return Mission(home=MissionItem(seq=0, command=MAV_CMD_NAV_WAYPOINT, lat_deg=HOME[0], lon_deg=HOME[1]),
                   items=(MissionItem(seq=1, command=MAV_CMD_NAV_WAYPOINT, lat_deg=a[0], lon_deg=a[1]),
                          MissionItem(seq=2, command=MAV_CMD_NAV_WAYPOINT, lat_deg=b[0], lon_deg=b[1])))


def _square(half_m: float, centre_n_m: float) -> Fence:
    corners = [(-half_m, centre_n_m - half_m), (half_m, centre_n_m - half_m), (half_m, centre_n_m + half_m),
               (-half_m, centre_n_m + half_m)]
    return Fence.from_items([MissionItem(seq=0, command=5001, frame=0, param1=4, lat_deg=lat, lon_deg=lon)
                             for lat, lon in (FRAME.to_ll(e, n) for e, n in corners)])


def _vehicle(values: Mapping[str, float]) -> Vehicle:
    p = Params(values=dict(values))
    return Vehicle(p, follower_config_from(p), estimator_config_from(p), mission=_mission())


def _sensors(v: Vehicle, t0: float, seconds: float, gps: bool = True, gcs: bool = False,
             modes: list[FlightMode] | None = None, **fix: float) -> float:
    """Compass, base and (unless ``gps`` is False) fixes at the home point for ``seconds``, stepping the
    vehicle at 20 Hz; each new mode the vehicle enters is appended to ``modes``. ``fix``: the fixes'
    ``hdop`` and ``quality``, as the vehicle's ``on_gps`` takes them."""
    t = t0
    for k in range(int(seconds * 20)):
        t = t0 + k * 0.05
        v.on_compass(0.0, t)
        if gps and k % 4 == 0:
            v.on_gps(HOME[0], HOME[1], 0.0, 0.0, True, t, **fix)
        if gcs:
            v.on_gcs_heartbeat(t)
        v.on_base(BaseState(connected=True), t)
        v.step(t)
        if modes is not None and (not modes or modes[-1] != v.mode):
            modes.append(v.mode)
    return t


def _auto(values: Mapping[str, float]) -> tuple[Vehicle, float]:
    v = _vehicle(values)
    t = _sensors(v, 0.0, 3.0, gcs=True)
    assert v.arm(t).code == ACCEPTED and v.set_mode(int(FlightMode.AUTO), t).code == ACCEPTED
    return v, t


def gps_lost_for_2_5_s(values: Mapping[str, float]) -> tuple[FlightMode, str]:
    """The mode and the GPS state after 2.5 s without a fix while driving AUTO."""
    v, t = _auto(values)
    _sensors(v, t, 2.5, gps=False, gcs=True)
    return v.mode, v.gps_health.state.value


def gps_lost_for_8_s(values: Mapping[str, float]) -> FlightMode:
    v, t = _auto(values)
    _sensors(v, t, 8.0, gps=False, gcs=True)
    return v.mode


def gps_back_after_a_hold(values: Mapping[str, float]) -> FlightMode:
    """Held by the GPS failsafe (no dead reckoning allowed), then 3 s of fixes again."""
    v, t = _auto({"FS_DR_TIMEOUT": 0.0, **values})
    t = _sensors(v, t, 2.0, gps=False, gcs=True)
    assert v.mode == FlightMode.HOLD
    _sensors(v, t, 3.0, gcs=True)
    return v.mode


def gps_fixes_with_hdop(hdop: float) -> Callable[[Mapping[str, float]], FlightMode]:
    def scenario(values: Mapping[str, float]) -> FlightMode:
        v, t = _auto({"FS_DR_TIMEOUT": 0.0, **values})
        _sensors(v, t + 0.05, 3.0, gcs=True, hdop=hdop)  # 3 s of fixes at HOME with this HDOP
        return v.mode
    return scenario


def gps_glitching(values: Mapping[str, float]) -> tuple[FlightMode, bool]:
    """Fixes 60 m away (through no gate) at 5 Hz for 1.2 s: degraded (riding through) after 5 of them."""
    v, t = _auto(values)
    far = FRAME.to_ll(60.0, 0.0)
    for k in range(24):
        t += 0.05
        v.on_compass(0.0, t)
        if k % 4 == 0:
            v.on_gps(far[0], far[1], 0.0, 0.0, True, t)
        v.on_gcs_heartbeat(t)
        v.on_base(BaseState(connected=True), t)
        v.step(t)
    return v.mode, v.gps_ok(t)


def estimate_sigma_after_3_s(values: Mapping[str, float]) -> FlightMode:
    v, t = _auto(values)
    _sensors(v, t, 3.0, gps=False, gcs=True)
    return v.mode


def arm_with_hdop_1_8(values: Mapping[str, float]) -> int:
    v = _vehicle(values)
    t = _sensors(v, 0.0, 3.0, hdop=1.8)
    return v.arm(t).code


def arm_with_an_rtk_float_fix(values: Mapping[str, float]) -> int:
    v = _vehicle(values)
    t = _sensors(v, 0.0, 3.0, hdop=0.8, quality=5)
    return v.arm(t).code


def gcs_silent_for_8_s(values: Mapping[str, float]) -> list[FlightMode]:
    v, t = _auto(values)
    modes: list[FlightMode] = []
    _sensors(v, t, 8.0, modes=modes)
    return modes


def arm_without_sensors(values: Mapping[str, float]) -> int:
    return _vehicle(values).arm(0.0).code


def arm_outside_the_fence(values: Mapping[str, float]) -> int:
    v = _vehicle(values)
    v.set_fence(_square(10.0, 40.0))  # 40 m north of the rover
    t = _sensors(v, 0.0, 3.0)
    return v.arm(t).code


def fence_moved_away_in_auto(values: Mapping[str, float]) -> list[FlightMode]:
    v = _vehicle(values)
    v.set_fence(_square(30.0, 0.0))  # around the rover and the mission (AUTO refuses legs that leave the fence)
    t = _sensors(v, 0.0, 3.0, gcs=True)
    assert v.arm(t).code == ACCEPTED and v.set_mode(int(FlightMode.AUTO), t).code == ACCEPTED
    v.set_fence(_square(10.0, 40.0))  # now the rover is outside it
    modes: list[FlightMode] = []
    _sensors(v, t, 0.5, gcs=True, modes=modes)
    return modes


def auto_across_an_exclusion_circle(values: Mapping[str, float]) -> tuple[int, list[tuple[float, float]]]:
    """AUTO with FENCE_ENABLE and a 2 m exclusion circle across leg 1->2 (at 15 m north): the answer, and
    where the legs end (OA_TYPE 2 adds a detour's corners, OA_MARGIN_MAX moves them)."""
    v = _vehicle({"FENCE_ENABLE": 1, **values})
    v.set_fence(Fence(exclusion_circles=((FRAME.to_ll(0.0, 15.0), 2.0),)))
    t = _sensors(v, 0.0, 3.0, gcs=True)
    assert v.arm(t).code == ACCEPTED
    code = v.set_mode(int(FlightMode.AUTO), t).code
    legs = [] if v.follower is None else [(round(leg.lat_deg, 7), round(leg.lon_deg, 7)) for leg in v.follower.legs]
    return code, legs


def battery_sags_in_auto(values: Mapping[str, float]) -> list[FlightMode]:
    """Armed in AUTO, the base reports 9.8 V for 12 s (below BATT_LOW_VOLT 10.5 and BATT_CRT_VOLT 10.0, unless 0)."""
    v, t = _auto({"BATT_LOW_VOLT": 10.5, "BATT_CRT_VOLT": 10.0, **values})
    modes: list[FlightMode] = []
    for k in range(240):
        t += 0.05
        v.on_compass(0.0, t)
        if k % 4 == 0:
            v.on_gps(HOME[0], HOME[1], 0.0, 0.0, True, t)
        v.on_gcs_heartbeat(t)
        v.on_base(BaseState(connected=True, battery_v=9.8), t)
        v.step(t)
        if not modes or modes[-1] != v.mode:
            modes.append(v.mode)
    return modes


def rtl_with_a_rally_point_30_m_away(values: Mapping[str, float]) -> tuple[float, float]:
    """Where RTL's leg ends for a rover at home with one rally point 30 m north (RTL_TARGET 0: home, 2: the rally)."""
    v, t = _auto(values)
    v.set_rally((FRAME.to_ll(0.0, 30.0),))
    assert v.set_mode(int(FlightMode.RTL), t).code == ACCEPTED
    assert v.follower is not None
    leg = v.follower.legs[-1]
    return round(leg.lat_deg, 7), round(leg.lon_deg, 7)


def follower_driving_auto(values: Mapping[str, float]) -> str:
    v, t = _auto(values)
    _sensors(v, t, 0.5, gcs=True)
    return type(v.follower).__name__


# name -> (scenario, settings beside the default, the other value); the scenario's outcome must differ.
BEHAVIOUR = {
    "FS_TIMEOUT": (gps_lost_for_2_5_s, {}, 5.0),
    "FS_DR_TIMEOUT": (gps_lost_for_8_s, {}, 5.0),
    "FS_GPS_RESUME": (gps_back_after_a_hold, {}, 0),
    "FS_GPS_HDOP": (gps_fixes_with_hdop(6.0), {}, 900),
    "FS_GPS_GLITCH": (gps_glitching, {}, 20),
    "FS_EST_SIGMA": (estimate_sigma_after_3_s, {}, 0.3),
    "GPS_HDOP_GOOD": (arm_with_hdop_1_8, {}, 200),
    "ARMING_RTK": (arm_with_an_rtk_float_fix, {}, 2),
    "FS_GCS_ENABLE": (gcs_silent_for_8_s, {}, 1),
    "FS_GCS_TIMEOUT": (gcs_silent_for_8_s, {"FS_GCS_ENABLE": 1}, 20.0),
    "FS_ACTION": (gcs_silent_for_8_s, {"FS_GCS_ENABLE": 1}, 1),
    "ARMING_CHECK": (arm_without_sensors, {}, 0),
    "FENCE_ENABLE": (arm_outside_the_fence, {}, 1),
    "FENCE_ACTION": (fence_moved_away_in_auto, {"FENCE_ENABLE": 1}, 1),
    "OA_TYPE": (auto_across_an_exclusion_circle, {}, 2),
    "OA_MARGIN_MAX": (auto_across_an_exclusion_circle, {"OA_TYPE": 2}, 1.0),
    "NAV_FOLLOWER": (follower_driving_auto, {}, 1),
    "BATT_FS_LOW_ACT": (battery_sags_in_auto, {"BATT_CRT_VOLT": 0.0}, 2),
    "BATT_FS_CRT_ACT": (battery_sags_in_auto, {}, 2),
    "RTL_TARGET": (rtl_with_a_rally_point_30_m_away, {}, 2),
}


def test_every_parameter_the_vehicle_reads_has_a_behaviour_test() -> None:
    assert {d.name for d in DIRECT_PARAMS if d.consumer in ("companion.vehicle", "companion.gps_health")} \
        == set(BEHAVIOUR)


@pytest.mark.parametrize("name", sorted(BEHAVIOUR))
def test_a_directly_read_parameter_changes_what_the_vehicle_does(name: str) -> None:
    scenario, settings, other = BEHAVIOUR[name]
    default = Params()[name]
    assert other != default
    before = scenario({**settings, name: default})
    after = scenario({**settings, name: other})
    assert before != after, f"{name} {default} -> {other}: {before} both times"


def test_leg_fields_are_the_config_fields_build_legs_reads() -> None:
    """LEG_PARAMS (what a leg bakes in) comes from LEG_CONFIG_FIELDS: keep that list what build_legs reads."""
    from companion.nav import follower

    tree = ast.parse(Path(follower.__file__).read_text(encoding="utf-8"))
    (fn,) = (n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "build_legs")
    read = {n.attr for n in ast.walk(fn) if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name)
            and n.value.id == "config"}
    assert read == set(follower.LEG_CONFIG_FIELDS)
