"""Lockstep runner: the rover's own program and the simulated world on one injected clock.

The companion here is the program the rover runs: a ``companion.runtime.Runtime`` built from the
same parameters (a receiver preset for the estimator, then the user's ``--param`` values), with
its GNSS reader, compass reader, vehicle (modes, arming, failsafes, fence), mission store and
protocol, ground-station endpoint and base link. Only its transports (in-memory lines,
``sitl.memline``) and its clock (the simulated time) differ from the rover's. The world is the
SITL's (``sitl.world.World``: physics, the GPS model's NMEA or UBX bytes, the compass's
``$HCHDT`` lines, and the base: the Python stand-in of the firmware, or the firmware itself in
simavr), and a scripted ground station (``sitl.lockstep_gcs``) starts the mission as an operator
does: upload the fence, rally points and mission, arm when the pre-arm checks pass, AUTO.

Each 50 ms step the world advances (the physics with the duty the base applies), its bytes go to
the companion's lines, the companion's loop runs one pass (``Runtime.service``: a control cycle
every 50 ms), and what it wrote goes to the base and the ground station. Nothing sleeps, so a run
goes as fast as the CPU allows.

The runner scores the run against the truth (``SimResult.report``: the keys of ``rover-companion
sim --report``) and records the track for plots.
"""

from __future__ import annotations

import dataclasses
import math
import random
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

from companion.clock import ManualClock
from companion.commander import ModeReason
from companion.io.transports import parse_url
from companion.mission.items import Mission
from companion.mission.plan_zones import PlanZones
from companion.nav.board_orientation import Rotation
from companion.nav.follower import FollowerConfig, Leg, Mode, build_legs
from companion.nav.followers import FollowerKind
from companion.nav.geo import LocalFrame, haversine_m, leg_offsets_m
from companion.nav.paper import PaperFollower
from companion.params import RECEIVER_PRESETS, Params
from companion.runtime import Runtime, RuntimeConfig, RuntimeLinks
from companion.status_light import GoalState
from companion.vehicle import FlightMode, Vehicle
from sitl.base_models import BASE_CHOICES, SimavrBase
from sitl.base_standin import BaseStandin
from sitl.compass import Compass
from sitl.corner_score import CornerScore, outside_corner_zones
from sitl.gcs_client import QGC_STREAM_RATES_HZ
from sitl.gps import DEFAULT_START_UTC, GPS_MODELS, gps_error_stats
from sitl.heading_score import HeadingScore
from sitl.imu_calibration import IMU_CAL_CHOICES, imu_cal_params
from sitl.lockstep_gcs import LockstepGcs, Phase
from sitl.memline import MemoryLine
from sitl.mpu9255_sim import FieldModel, SimMpu9255
from sitl.physics import RoverParams
from sitl.radio import Direction, RadioConfig, RadioLink
from sitl.rtcm_base import QgcRtcmSender, RtcmBase, RtcmSpec, ecef_of
from sitl.rtk import CarrierSolution, RtkEngine
from sitl.stats import percentile
from sitl.ublox_sim import ublox_for
from sitl.world import World
from sitl.zone_score import ZoneScore

FOLLOWERS = ("companion", "paper", "pure-pursuit", "l1", "oracle")
#: NAV_FOLLOWER for each follower a run can ask for (the oracle is ours with perfect sensors).
FOLLOWER_KINDS = {"companion": FollowerKind.COMPANION, "paper": FollowerKind.PAPER,
                  "pure-pursuit": FollowerKind.PURE_PURSUIT, "l1": FollowerKind.L1, "oracle": FollowerKind.COMPANION}
BASES = BASE_CHOICES
GPS_MODEL_NAMES = ("neo6m", "neo6m-sbas", "rtk", "perfect")
HEADINGS = ("nmea-compass", "mpu9255")  # the heading source: an NMEA compass, or the MPU-9255 on I2C (its AHRS)
IMU_URL = "i2c:/dev/i2c-1:0x68"  # the config's imu; the bus is the simulated chip's
STEP_S = 0.05
DEFAULT_RTCM = RtcmSpec()  # a u-blox base: 1 Hz, about 500 bytes a second
SAMPLE_EVERY = 4  # score and record at 5 Hz
REST_WAIT_S = 10.0  # after the end, how long to wait for the rover to stand still
SETTLE_REPORT_S = 1.0  # and at least this long, so the base and the ground station have reported the end


@dataclass(frozen=True, slots=True)
class Push:
    """Someone pushes the rover (``east_m``, ``north_m``) over ``duration_s``, ``after_s`` after it began waiting at
    mission item ``wait_seq`` (``World.push``: the receiver sees the motion)."""

    wait_seq: int
    after_s: float
    east_m: float
    north_m: float
    duration_s: float = 2.0


@dataclass(slots=True)
class Track:
    """The run at 5 Hz, for plots: truth, estimate, cross-track errors, and every raw fix."""

    t_s: list[float] = field(default_factory=list)
    true_en: list[tuple[float, float]] = field(default_factory=list)
    est_en: list[tuple[float, float] | None] = field(default_factory=list)
    xtrack_true_m: list[float | None] = field(default_factory=list)
    xtrack_control_m: list[float | None] = field(default_factory=list)
    mode: list[str] = field(default_factory=list)
    leg_index: list[int] = field(default_factory=list)
    gps_en: list[tuple[float, float]] = field(default_factory=list)
    legs_en: list[tuple[float, float, float, float]] = field(default_factory=list)
    duty: list[tuple[float, float]] = field(default_factory=list)
    """(left, right) duty the base applied to the physics."""
    led_pattern: list[int | None] = field(default_factory=list)
    """The status light the base reports (BASE_STATUS led_pattern: BASE_LED_PATTERN values)."""
    true_heading_deg: list[float] = field(default_factory=list)
    """The rover's true heading (where its bow points)."""
    zones_en: list[tuple[bool, list[tuple[float, float]]]] = field(default_factory=list)
    """The plan's zones as outlines (inclusion?, points), circles drawn as polygons."""
    route_en: list[tuple[float, float]] = field(default_factory=list)
    """The route the vehicle planned around the zones (OA_TYPE 2), start to end, when it made a detour."""


@dataclass(slots=True)
class SimResult:
    report: dict
    track: Track


def planned_path_m(mission_points: list[tuple[float, float]]) -> float:
    return sum(haversine_m(*a, *b) for a, b in zip(mission_points, mission_points[1:], strict=False))


def _segment_offset(along_m: float, cross_m: float, length_m: float) -> float:
    """Signed distance from a segment: the cross-track distance beside it, the distance to the nearer end beyond it."""
    if 0.0 <= along_m <= length_m:
        return cross_m
    beyond_m = -along_m if along_m < 0.0 else along_m - length_m
    return math.copysign(math.hypot(beyond_m, cross_m), cross_m)


def path_offset_true_m(points_ll: list[tuple[float, float]], leg_index: int, lat: float, lon: float) -> float:
    """Offset of a true position from the planned path: the nearer of the active leg and the one before it
    (right after a drive-through corner the rover is still beside the previous leg). Great-circle geometry,
    independent of the follower's local frame."""
    a, b = points_ll[leg_index], points_ll[leg_index + 1]
    along, cross = leg_offsets_m(*a, *b, lat, lon)
    best = _segment_offset(along, cross, haversine_m(*a, *b))
    if leg_index > 0 and along < abs(best) + 1.0:  # only near the corner can the previous leg be nearer
        a, b = points_ll[leg_index - 1], points_ll[leg_index]
        before = _segment_offset(*leg_offsets_m(*a, *b, lat, lon), haversine_m(*a, *b))
        if abs(before) < abs(best):
            best = before
    return best


def path_offset_en_m(legs: list[Leg], leg_index: int, e_m: float, n_m: float) -> float:
    """The same offset for a position in the follower's local frame (its own estimate)."""
    best = math.inf
    for i in (leg_index - 1, leg_index):
        if i < 0:
            continue
        g = legs[i].geometry
        along, cross = g.project(e_m, n_m)
        offset = _segment_offset(along, cross, g.length_m)
        if abs(offset) < abs(best):
            best = offset
    return best


def _rms(values: list[float]) -> float:
    return math.sqrt(sum(v * v for v in values) / len(values)) if values else math.nan


def sim_param_values(follower: str, gps_model: str, overrides: Mapping[str, float] | None = None) -> dict[str, float]:
    """The vehicle parameters of a run: the receiver's preset (``companion.params.RECEIVER_PRESETS``:
    what a user sets for the GPS fitted; the oracle's perfect receiver has its own), NAV_FOLLOWER
    for the follower asked for, then ``overrides`` (``sim --param``). Bad names or values raise
    ``companion.params.ParamError`` (a ValueError) naming them."""
    if follower not in FOLLOWERS:
        raise ValueError(f"unknown follower {follower!r}: choose one of {', '.join(FOLLOWERS)}")
    if gps_model not in RECEIVER_PRESETS:
        raise ValueError(f"unknown GPS model {gps_model!r}: choose one of {', '.join(GPS_MODEL_NAMES)}")
    values = dict(RECEIVER_PRESETS["perfect" if follower == "oracle" else gps_model])
    values["NAV_FOLLOWER"] = float(FOLLOWER_KINDS[follower])
    values.update(overrides or {})
    Params(defaults=values)  # validates every name and value
    return values


_END_REASONS = {
    ModeReason.MISSION_COMPLETE: "completed",
    ModeReason.FENCE_BREACH: "fence",
    ModeReason.GPS_LOST: "gps_lost",
    ModeReason.BASE_LINK_LOST: "base_link_lost",
    ModeReason.GCS_LOST: "gcs_lost",
    ModeReason.MISSION_CLEARED: "mission_cleared",
    ModeReason.LEGS_CROSS_FENCE: "legs_cross_fence",
}


def _end_reason(vehicle: Vehicle) -> str:
    """Why a started mission stopped: the typed reason of the vehicle's last mode change (the
    commander's ``ModeReason``), or, still in AUTO but disarmed, the kill or the disarm."""
    if vehicle.mode == FlightMode.AUTO:
        return "kill" if vehicle.kill_request is not None else "disarmed"
    return _END_REASONS.get(vehicle.mode_reason, "mode_change")


def _gps_hold_resumes(vehicle: Vehicle) -> bool:
    """Held by the GPS failsafe, armed, with FS_GPS_RESUME 1: the mission goes on when the GPS is back
    (the run is not over; if it never comes back, the time limit ends it)."""
    return (vehicle.armed and vehicle.mode == FlightMode.HOLD and vehicle.mode_reason == ModeReason.GPS_LOST
            and vehicle.params.get("FS_GPS_RESUME", 1.0) != 0.0)


def run_sim(
    mission: Mission,
    *,
    zones: PlanZones | None = None,
    seed: int = 0,
    follower: str = "companion",
    gps_model: str = "neo6m",
    gps_rate_hz: float = 5.0,
    params: RoverParams | None = None,
    param_values: Mapping[str, float] | None = None,
    plan_name: str = "",
    max_time_s: float | None = None,
    record_track: bool = True,
    base: str = "sim",
    base_kill_at_s: float | None = None,
    base_outage_s: tuple[float, float] | None = None,
    gps_dropouts_s: tuple[tuple[float, float], ...] = (),
    rtcm: RtcmSpec | None = DEFAULT_RTCM,
    radio: RadioConfig | None = None,
    qgc_streams: bool = False,
    heading: str = "nmea-compass",
    param_sets: Mapping[str, float] | None = None,
    gps_start: str = "by-hand",
    physics: str = "drawn",
    imu_cal: str = "fit",
    imu_mount: str = "none",
    pushes: tuple[Push, ...] = (),
) -> SimResult:
    """Run one mission on the rover's program until it ends (or a time limit) and score it.

    :param zones: the plan's fence and rally points, uploaded before the mission.
    :param follower: ``companion``, ``paper`` (NAV_FOLLOWER 1), ``pure-pursuit`` (2, PX4's), ``l1`` (3,
        ArduPilot's), or ``oracle`` (ours with a perfect receiver and compass, and the perfect
        receiver's estimator preset).
    :param params: the rover's physics (``sitl.physics.RoverParams``).
    :param param_values: vehicle parameters, as ``sim --param NAME=VALUE`` (over the presets).
    :param base: ``sim`` (the firmware's logic ported to Python) or ``simavr`` (the firmware).
    :param base_kill_at_s: the ground station sends QGC's Emergency Stop at this time.
    :param base_outage_s: (start, end) of an interval in which every byte the companion writes to
        the base is lost (a pulled cable).
    :param gps_dropouts_s: (start, end) sim times at which the receiver loses its fix, besides its
        model's random dropouts (``GpsModelSpec.scheduled_dropouts_s``).
    :param rtcm: with ``gps_model`` "rtk" (a ZED-F9P, RTK fixed only while corrections reach it,
        ``sitl.rtk``): the base station's corrections (``sitl.rtcm_base``), sent by the ground
        station as GPS_RTCM_DATA as QGC does; None: no corrections (the receiver degrades).
    :param radio: the ground-station link through the SiK radio model, both ways; None: direct.
    :param qgc_streams: the ground station asks for QGC's telemetry streams (else for none).
    :param heading: ``nmea-compass`` ($HCHDT at 20 Hz, ``sitl.compass``) or ``mpu9255`` (the register-level
        chip, ``sitl.mpu9255_sim``, read by the companion's driver and AHRS, calibrated before the mission as
        ``imu_cal`` says; ``param_values`` may override the calibration's values).
    :param imu_cal: with ``mpu9255``: ``fit`` (the product's accelerometer and compass calibrations run on the
        chip's samples, their results set as parameters), ``known`` (the values that undo the seed's errors
        exactly) or ``none`` (uncalibrated), in the axes AHRS_ORIENTATION (``param_values``) names
        (``sitl.imu_calibration``). The chip's earth field is IGRF-14's at the course's home
        (``FieldModel.at``); COMPASS_DEC is the companion's to find (COMPASS_AUTODEC 1, the default), or, with
        COMPASS_AUTODEC 0 in ``param_values``, the site's declination, as a user types it in.
    :param imu_mount: with ``mpu9255``: how the chip's board is fitted on the rover (``none``, ``yaw90``,
        ``roll180``, ...: ``companion.nav.board_orientation.Rotation``'s labels); the companion is told by
        AHRS_ORIENTATION, or not.
    :param param_sets: parameters the ground station sets by PARAM_SET before the upload (as a user does
        in QGC; ``param_values`` are the vehicle's stored values at start).
    :param gps_start: ``by-hand`` (the receiver as ``gps_model`` and ``gps_rate_hz`` set it, hearing no UBX,
        with GPS_AUTO_CONFIG 0) or ``factory`` (a u-blox at its factory defaults, 1 Hz NMEA, that the
        companion configures at start: ``sitl.ublox_sim``).
    :param physics: ``drawn`` (this seed's rover, ``sitl.rover_draw``; the report's ``rover_draw``) or
        ``nominal`` (the old fixed rover, which the companion's defaults describe exactly). ``params``
        replaces the physics either way.
    :param pushes: the rover pushed while it waits at a goal (``Push``); the report's ``pushes`` says when each
        began (sim s; None: the rover never waited there).
    """
    if base not in BASES:
        raise ValueError(f"unknown base {base!r}: choose one of {', '.join(BASES)}")
    if heading not in HEADINGS:
        raise ValueError(f"unknown heading source {heading!r}: choose one of {', '.join(HEADINGS)}")
    if imu_cal not in IMU_CAL_CHOICES:
        raise ValueError(f"unknown IMU calibration {imu_cal!r}: choose one of {', '.join(IMU_CAL_CHOICES)}")
    values = sim_param_values(follower, gps_model, param_values)
    ublox = ublox_for("perfect" if follower == "oracle" else gps_model, gps_start)
    if ublox is None:  # set up by hand (5 Hz NMEA), hearing no UBX: its owner sets GPS_AUTO_CONFIG 0
        values = {"GPS_AUTO_CONFIG": 0.0, **values}
    if follower == "oracle":
        gps_model = "perfect"
    zones = zones if zones is not None else PlanZones()
    home = mission.home
    frame = LocalFrame(home.lat_deg, home.lon_deg)
    plan_legs = build_legs(mission, frame, FollowerConfig())
    if not plan_legs:
        raise ValueError("the mission has no waypoint to drive")
    leg_by_seq = {leg.seq: leg for leg in plan_legs}
    rng = random.Random(f"start-{seed}")
    start_heading = (plan_legs[0].geometry.bearing_deg + rng.uniform(-25.0, 25.0)) % 360.0
    compass = Compass(seed, noise_deg=0.0, bias_deg=0.0) if follower == "oracle" else Compass(seed)
    imu = SimMpu9255(seed, perfect=follower == "oracle", start_heading_deg=start_heading,
                     field=FieldModel.at(home.lat_deg, home.lon_deg, home.alt_m),
                     mount=Rotation.from_label(imu_mount)) if heading == "mpu9255" else None
    imu_cal_result = None
    if imu is not None:  # calibrated before the mission as ``imu_cal`` says (sitl.imu_calibration)
        told = Rotation(int(values.get("AHRS_ORIENTATION", 0)))
        cal_values, imu_cal_result = imu_cal_params(imu, seed, imu_cal, told=told,
                                                    autodec=values.get("COMPASS_AUTODEC", 1) != 0)
        values = {**cal_values, **values}
    gps_spec = dataclasses.replace(GPS_MODELS[gps_model], scheduled_dropouts_s=tuple(gps_dropouts_s))
    rtk = RtkEngine(seed) if gps_model == "rtk" else None
    world = World(home.lat_deg, home.lon_deg, seed=seed, gps_model=gps_spec, gps_rate_hz=gps_rate_hz,
                  start_heading_deg=start_heading, params=params, compass=compass, imu=imu,
                  gps_ublox=ublox, gps_factory_start=ublox is not None,
                  base=SimavrBase() if base == "simavr" else BaseStandin(), rtk=rtk, physics=physics)
    gps_line, compass_line, base_line, gcs_line = (MemoryLine(n) for n in ("gps", "compass", "base", "gcs"))
    gcs = LockstepGcs(mission, fence=zones.fence, rally=zones.rally, kill_at_s=base_kill_at_s,
                      stream_rates_hz=QGC_STREAM_RATES_HZ if qgc_streams else None,
                      param_sets=dict(param_sets or {}))
    rtcm_base = RtcmBase(seed, rtcm, ecef_m=ecef_of(home.lat_deg, home.lon_deg),
                         start_utc=DEFAULT_START_UTC) if rtk is not None and rtcm is not None else None
    rtcm_sender = QgcRtcmSender(gcs.mav)
    link = RadioLink.from_config(radio, seed=seed) if radio is not None else None

    waypoints_ll = [(home.lat_deg, home.lon_deg)] + [(leg.lat_deg, leg.lon_deg) for leg in plan_legs]
    path_m = planned_path_m(waypoints_ll)
    zone_score = ZoneScore(zones.fence, (home.lat_deg, home.lon_deg))
    fence_breaches = 0
    true_track_ll: list[tuple[float, float]] = []  # every control cycle while driving (the clearance)
    route = None  # the last route the vehicle drove around zones
    if max_time_s is None:
        max_time_s = 300.0 + path_m / 0.15
    arrivals: dict[int, float] = {}
    waiting_since: dict[int, float] = {}  # mission seq -> when the rover began waiting there (the pushes)
    pushed_at: list[float | None] = [None] * len(pushes)
    xt_true: list[float] = []
    xt_ctrl: list[float] = []
    xt_legs_true: list[float] = []  # the samples outside every corner zone (sitl.corner_score.outside_corner_zones)
    xt_legs_ctrl: list[float] = []
    xt_turn_ctrl: list[float] = []  # the samples turning on the spot on a leg (not in control_xtrack_rms_m)
    spot_turns = 0
    was_turning = False
    est_err: list[float] = []
    corner_score = CornerScore()
    heading_score = HeadingScore()
    track = Track()
    for leg in plan_legs:
        g = leg.geometry
        track.legs_en.append((g.start_e_m, g.start_n_m, g.end_e_m, g.end_n_m))

    clock = ManualClock()
    t = 0.0
    step = 0
    end_reason: str | None = None
    ended_at: float | None = None
    driving = False
    active = None  # the follower that drove the mission (the vehicle drops it when the mission ends)
    state_dir = tempfile.TemporaryDirectory(prefix="rover-sim-")
    runtime = None
    compass_dec_deg: float | None = None
    wall0 = time.perf_counter()
    try:
        config = RuntimeConfig(gcs_urls=[], state_dir=state_dir.name, param_defaults=values, tlog=False,
                               imu_url=IMU_URL if imu is not None else None)
        runtime = Runtime(config, clock=clock,
                          links=RuntimeLinks(gcs=[gcs_line], gps=gps_line, base=base_line,
                                             compass=compass_line if imu is None else None, imu=imu))
        runtime.start()
        vehicle = runtime.vehicle
        lines = (gps_line, compass_line, base_line, gcs_line)
        # The GPS line at the URL's baud until the companion sets another; a u-blox model's UART has its own.
        gps_line.baud = parse_url(config.gps_url).baud
        while t < max_time_s:
            step += 1
            t = step * STEP_S
            clock.set(t)
            world.gps.line_baud = gps_line.baud
            world.step(STEP_S)
            gps_line.feed(world.gps_bytes())
            compass_line.feed(world.compass_bytes())
            base_line.feed(world.base_bytes())
            uplink = gcs.poll(t)
            if rtcm_base is not None:
                uplink += b"".join(rtcm_sender.pack(frame) for frame in rtcm_base.poll(t))
            if link is not None:
                link.send(Direction.TO_VEHICLE, uplink, t)
                uplink = link.receive(Direction.TO_VEHICLE, t)
            gcs_line.feed(uplink)
            base_line.up = base_outage_s is None or not base_outage_s[0] <= t < base_outage_s[1]
            runtime.service(t, {line for line in lines if line.readable})
            world.base_receive(base_line.take())
            world.gps.line_baud = gps_line.baud  # what the companion wrote, it wrote at its port's baud of now
            world.gps_receive(gps_line.take())
            downlink = gcs_line.take()
            if link is not None:
                link.send(Direction.TO_GCS, downlink, t)
                downlink = link.receive(Direction.TO_GCS, t)
            gcs.receive(downlink, t)
            if gcs.phase == Phase.FAILED:
                end_reason = "upload_refused"
                break
            in_auto = vehicle.mode == FlightMode.AUTO and vehicle.armed
            if pushes and in_auto and vehicle.goal_state is GoalState.WAITING:
                since = waiting_since.setdefault(vehicle.current_seq, t)
                for i, push in enumerate(pushes):
                    if pushed_at[i] is None and push.wait_seq == vehicle.current_seq and t - since >= push.after_s:
                        world.push(push.east_m, push.north_m, push.duration_s)
                        pushed_at[i] = t
            if in_auto and vehicle.follower is not None:
                driving = True
                active = vehicle.follower
            nav = vehicle.last_nav if in_auto else None
            state = world.state
            heading_score.sample(t, nav.mode if nav is not None else None, vehicle.heading_deg, state.heading_deg)
            if in_auto and active is not None and zone_score.present:
                true_track_ll.append(world.position_ll())
                believed = _believed_en(vehicle, active, t)
                if believed is not None and vehicle.frame is not None \
                        and zone_score.breached(*vehicle.frame.to_ll(*believed)):
                    fence_breaches += 1
                if vehicle.route is not None and vehicle.route.detoured:
                    route = vehicle.route
            if nav is not None and nav.reached_seq is not None and nav.reached_seq in leg_by_seq:
                leg = leg_by_seq[nav.reached_seq]
                arrivals[leg.seq] = haversine_m(*world.position_ll(), leg.lat_deg, leg.lon_deg)
            if driving and ended_at is None and not in_auto and not _gps_hold_resumes(vehicle):
                end_reason = _end_reason(vehicle)
                ended_at = t
            if ended_at is not None and ((world.physics.at_rest and t - ended_at >= SETTLE_REPORT_S)
                                         or t - ended_at > REST_WAIT_S):
                break
            if step % SAMPLE_EVERY:
                continue
            est = _estimate_world_en(vehicle, world, active, t)
            scored = nav is not None and nav.mode is Mode.DRIVE and not nav.finished and active is not None
            turning = nav is not None and nav.mode is Mode.PIVOT and active is not None
            if turning:
                spot_turns += not was_turning
                ctrl = active.control_position_en()
                if ctrl is not None:
                    xt_turn_ctrl.append(path_offset_en_m(active.legs, nav.leg_index, *ctrl))
            was_turning = turning
            xt = xc = None
            if scored:
                lat, lon = world.position_ll()
                ctrl = active.control_position_en()
                if ctrl is not None and vehicle.route is not None and vehicle.route.detoured:
                    # Around zones: the offset from the route the vehicle planned, not the straight legs.
                    xt = path_offset_en_m(active.legs, nav.leg_index, *vehicle.frame.to_en(lat, lon))
                elif ctrl is not None:
                    xt = path_offset_true_m(waypoints_ll, _plan_leg_index(plan_legs, active, nav.leg_index,
                                                                          vehicle), lat, lon)
                if ctrl is not None:
                    xc = path_offset_en_m(active.legs, nav.leg_index, *ctrl)
                    xt_true.append(xt)
                    xt_ctrl.append(xc)
                    if vehicle.frame is not None:
                        true_en = vehicle.frame.to_en(lat, lon)
                        corner_score.sample(active, nav.leg_index, true_en, ctrl)
                        if outside_corner_zones(active.legs, nav.leg_index, true_en):
                            xt_legs_true.append(xt)
                            xt_legs_ctrl.append(xc)
            if est is not None:
                est_err.append(math.hypot(est[0] - state.e_m, est[1] - state.n_m))
            if record_track:
                track.t_s.append(t)
                track.true_en.append((state.e_m, state.n_m))
                track.est_en.append(est)
                track.xtrack_true_m.append(xt)
                track.xtrack_control_m.append(xc)
                track.mode.append(nav.mode.value if nav is not None else vehicle.mode.name.lower())
                track.leg_index.append(nav.leg_index if nav is not None else -1)
                track.duty.append(world.outputs)
                status = runtime.base_link.status
                track.led_pattern.append(status.led_pattern if status is not None else None)
                track.true_heading_deg.append(state.heading_deg)
        wall_s = time.perf_counter() - wall0
        base_stats = _base_stats(runtime, base_line.dropped_bytes, gcs)
        mode_at_end = vehicle.mode.name
        last = plan_legs[-1]
        rest_e, rest_n = world.position_en()
        final_stop_m = math.hypot(rest_e - last.geometry.end_e_m, rest_n - last.geometry.end_n_m)
        control_stop_m = _control_stop_m(vehicle, active, t)
        glitches = vehicle.estimator.glitches_rejected if vehicle.estimator is not None else 0
        rtk_stats = _rtk_stats(runtime, rtk, rtcm_base, rtcm, link, gcs, t) if rtk is not None else None
        gps_outages, gps_holds = vehicle.gps_health.outages, vehicle.gps_health.losses
    finally:
        if runtime is not None:
            compass_dec_deg = math.degrees(runtime.params["COMPASS_DEC"])
            runtime.close()
        if isinstance(world.base, SimavrBase):
            world.base.close()
        state_dir.cleanup()

    if end_reason is None:
        end_reason = "time_limit" if driving else "not_started"
    reached = end_reason == "completed"
    if reached:
        arrivals[last.seq] = final_stop_m
    gps_rms, gps_cep = gps_error_stats(world.gps.fixes)
    margin_m = float(values.get("OA_MARGIN_MAX", 5.0))
    shortest = zone_score.shortest_route(mission, margin_m) if zone_score.present else None
    shortest_m = shortest.length_m if shortest is not None else path_m
    clearance_m = zone_score.min_clearance_m(true_track_ll)
    if record_track and zone_score.present:
        track.zones_en = _zone_outlines(zone_score, frame)
        if route is not None:
            track.route_en = [frame.to_en(*p) for leg in route.legs for p in leg.path_ll[:-1]] + \
                [frame.to_en(*route.legs[-1].path_ll[-1])]
    if record_track:
        for f in world.gps.fixes:
            if f.valid and f.meas_lat_deg is not None and f.meas_lon_deg is not None:
                track.gps_en.append(frame.to_en(f.meas_lat_deg, f.meas_lon_deg))
    report = {
        "plan": plan_name,
        "follower": follower,
        "gps": gps_model,
        "heading": heading,
        "imu_cal": imu_cal if imu is not None else None,
        "imu_mount": imu.mount.label.lower() if imu is not None else None,
        # The chip's earth field (IGRF-14 at home) and the companion's COMPASS_DEC at the end (COMPASS_AUTODEC's)
        "imu_field": ({"declination_deg": round(imu.field.declination_deg, 3),
                       "inclination_deg": round(imu.field.inclination_deg, 3),
                       "total_ut": round(imu.field.total_ut, 3)} if imu is not None else None),
        "compass_dec_deg": round(compass_dec_deg, 3) if compass_dec_deg is not None else None,
        "imu_cal_fit": ({"mag_fitness_mgauss": imu_cal_result.mag_fitness_mgauss,
                         "mag_completion": round(imu_cal_result.mag_completion or 0.0, 3),
                         "compass_turned_s": imu_cal_result.compass_s,
                         "motor_interference_pct": imu_cal_result.motor_interference_pct}
                        if imu_cal_result is not None else None),
        "seed": seed,
        "physics": physics,
        "rover_draw": world.rover_draw.report(),
        "reached": reached,
        "end_reason": end_reason,
        "mode_at_end": mode_at_end,
        "mission_started_at_s": gcs.started_at_s,
        "sim_time_s": round(t, 3),
        "mission_time_s": (round(ended_at - gcs.started_at_s, 3)
                           if reached and ended_at is not None and gcs.started_at_s is not None else None),
        "wall_time_s": round(wall_s, 4),
        "sim_s_per_wall_s": round(t / wall_s, 1) if wall_s > 0 else None,
        "path_length_m": round(path_m, 3),
        "final_stop_error_m": round(final_stop_m, 4),
        "control_stop_error_m": round(control_stop_m, 4),
        "waypoints": [
            {"seq": leg.seq, "lat": leg.lat_deg, "lon": leg.lon_deg,
             "arrival_error_m": round(arrivals[leg.seq], 4) if leg.seq in arrivals else None}
            for leg in plan_legs
        ],
        "xtrack_rms_m": round(_rms(xt_true), 4),
        **heading_score.report(),
        "xtrack_max_m": round(max((abs(v) for v in xt_true), default=math.nan), 4),
        "control_xtrack_rms_m": round(_rms(xt_ctrl), 4),
        # The same with the samples turning on the spot (ours' pivots, pure pursuit's spot turns, L1's pivots):
        # every sample on a leg, driving or not, the one rule for every follower.
        "control_xtrack_with_turns_rms_m": round(_rms(xt_ctrl + xt_turn_ctrl), 4),
        "spot_turns": spot_turns,
        "spot_turn_s": round(len(xt_turn_ctrl) * SAMPLE_EVERY * STEP_S, 2),
        "legs_xtrack_rms_m": round(_rms(xt_legs_true), 4),
        "control_legs_xtrack_rms_m": round(_rms(xt_legs_ctrl), 4),
        "estimate_rms_m": round(_rms(est_err), 4),
        **corner_score.report(),
        "gps_rms_m": round(gps_rms, 4),
        "gps_cep_m": round(gps_cep, 4),
        "gps_fixes": len(world.gps.fixes),
        "glitches_rejected": glitches,
        "gps_outages": gps_outages,
        "gps_holds": gps_holds,
        "distance_driven_m": round(world.distance_m, 2),
        "fence_breaches": fence_breaches if zone_score.present else None,
        "fence_min_clearance_m": round(clearance_m, 4) if clearance_m is not None else None,
        "shortest_path_m": round(shortest_m, 3),
        "planned_path_ratio": round(world.distance_m / shortest_m, 4) if reached and shortest_m > 0 else None,
        "params": {k: v for k, v in sorted(values.items())},
        "base": base,
        "base_stats": base_stats,
        "gcs_texts": gcs.texts,
        "gcs_items_reached": gcs.items_reached,
        "gcs_mission_current": gcs.currents,
        "follower_class": type(active).__name__ if active is not None else None,
        "gcs_param_values": gcs.param_values,
        "pushes": pushed_at,
    }
    if rtk_stats is not None:
        report["rtk"] = rtk_stats
    if qgc_streams:
        report["telemetry_hz"] = _telemetry_hz(gcs, t)
        report["gcs_gps_fix_types"] = dict(sorted(gcs.gps_fix_types.items()))  # GPS_RAW_INT fix_type -> count
    return SimResult(report, track)


def _rtk_stats(runtime: Runtime, rtk: RtkEngine, base: RtcmBase | None, spec: RtcmSpec | None,
               link: RadioLink | None, gcs: LockstepGcs, t_s: float) -> dict:
    """The corrections' path and the receiver's solutions over the run."""
    ages = sorted(rtk.ages_s)
    n = len(rtk.solutions) or 1
    counters = runtime.rtcm.counters
    return {
        "corrections": None if spec is None else {"rate_hz": spec.rate_hz, "bytes": spec.bytes},
        "base_bytes_per_s": round(base.bytes_sent / t_s, 1) if base is not None and t_s > 0 else 0.0,
        "age_median_s": round(percentile(ages, 50), 3) if ages else None,
        "age_p95_s": round(percentile(ages, 95), 3) if ages else None,
        "fixed_fraction": round(sum(s is CarrierSolution.FIXED for s in rtk.solutions) / n, 4),
        "float_fraction": round(sum(s is CarrierSolution.FLOAT for s in rtk.solutions) / n, 4),
        "standalone_fraction": round(sum(s is CarrierSolution.NONE for s in rtk.solutions) / n, 4),
        "receiver_frames_valid": rtk.frames_valid,
        "receiver_frames_bad": rtk.framer.bad_frames + rtk.frames_rejected,
        "companion_messages_injected": counters.messages_injected,
        "companion_fragments_discarded": counters.fragments_discarded,
        "companion_port_dropped_bytes": runtime.rtcm.port_dropped_bytes,
        "radio_uplink_overflowed_bytes": link.stats(Direction.TO_VEHICLE).bytes_overflowed if link else 0,
        "radio_uplink_lost_bytes": link.stats(Direction.TO_VEHICLE).bytes_lost if link else 0,
    }


def _telemetry_hz(gcs: LockstepGcs, t_s: float) -> dict[str, float]:
    """Messages a second the ground station received, by type, from its first one to the end."""
    span_s = t_s - gcs.first_rx_s if gcs.first_rx_s is not None else 0.0
    if span_s <= 0.0:
        return {}
    return {name: round(count / span_s, 2) for name, count in sorted(gcs.received.items())}


def _plan_leg_index(plan_legs: list[Leg], follower, leg_index: int, vehicle: Vehicle) -> int:  # noqa: ANN001
    """The plan's index of the follower's leg (its legs start at the mission's current item; a detour's
    corner is on the leg to its mission item)."""
    seq = vehicle.mission_seq(follower.legs[leg_index].seq)
    for i, leg in enumerate(plan_legs):
        if leg.seq == seq:
            return i
    return min(leg_index, len(plan_legs) - 1)


def _zone_outlines(score: ZoneScore, frame: LocalFrame) -> list[tuple[bool, list[tuple[float, float]]]]:
    """The plan's zones in the run's frame, for plots: (inclusion, outline), a circle as 72 points."""
    fence = score.fence
    out = [(True, [frame.to_en(*p) for p in z]) for z in fence.inclusion_polygons]
    out += [(False, [frame.to_en(*p) for p in z]) for z in fence.exclusion_polygons]
    for inclusion, circles in ((True, fence.inclusion_circles), (False, fence.exclusion_circles)):
        for centre, radius_m in circles:
            e, n = frame.to_en(*centre)
            out.append((inclusion, [(e + radius_m * math.sin(math.radians(a)), n + radius_m * math.cos(math.radians(a)))
                                    for a in range(0, 360, 5)]))
    return out


def _own_position(follower) -> bool:  # noqa: ANN001 - a companion.nav.follower.Follower
    """True for a follower that steers on a position of its own (the paper's average of raw fixes);
    ours and the peers steer on the estimator's pose."""
    return isinstance(follower, PaperFollower)


def _believed_en(vehicle: Vehicle, follower, now_s: float) -> tuple[float, float] | None:  # noqa: ANN001
    """Where the rover believes it is, in the vehicle's frame: the paper's own average of raw fixes
    when ``follower`` is the paper's, else the estimator's pose."""
    if _own_position(follower):
        return follower.control_position_en()
    pose = vehicle.pose(now_s)
    return (pose.e_m, pose.n_m) if pose is not None else None


def _estimate_world_en(vehicle: Vehicle, world: World, follower, now_s: float) -> tuple[float, float] | None:  # noqa: ANN001
    """Where the rover believes it is, in the world's frame (the paper's average only while it drives)."""
    if vehicle.frame is None:
        return None
    en = _believed_en(vehicle, follower if follower is vehicle.follower else None, now_s)
    return world.frame.to_en(*vehicle.frame.to_ll(*en)) if en is not None else None


def _control_stop_m(vehicle: Vehicle, follower, now_s: float) -> float:  # noqa: ANN001
    """How far from the last waypoint the rover believes it stopped: its estimate at rest (the
    paper's average when it declared the stop)."""
    if follower is None or not follower.legs:
        return math.nan
    g = follower.legs[-1].geometry
    where = _believed_en(vehicle, follower, now_s)
    return math.hypot(where[0] - g.end_e_m, where[1] - g.end_n_m) if where is not None else math.nan


def _base_stats(runtime: Runtime, bytes_lost: int, gcs: LockstepGcs) -> dict:
    """What the base and the link said: the last BASE_STATUS and the companion's link counters."""
    link = runtime.base_link
    health = link.health(runtime.clock.now_s())
    status = link.status
    out: dict = {
        "link_connected": health.connected,
        "commands_sent": health.commands_sent,
        "statuses_received": health.statuses_received,
        "heartbeats_received": health.heartbeats_received,
        "bad_frames": health.bad_frames,
        "bytes_to_base": runtime.base_transport.bytes_out,
        "bytes_from_base": runtime.base_transport.bytes_in,
        "bytes_lost": bytes_lost,
        "kill_requested_at_s": gcs.killed_at_s,
    }
    if status is not None:
        out.update({
            "firmware_version": status.firmware_version_str,
            "watchdog_trips": status.watchdog_trips,
            "killed": status.killed,
            "kill_source": status.kill_source,
            "watchdog_tripped": status.watchdog_tripped,
            "rejected_cmds": status.rejected_cmds,
            "rx_errors": status.rx_errors,
            "last_seq": status.last_seq,
            "last_seq_sent": link.last_seq_sent,
            "battery_mv": status.battery_mv,
            "led_pattern": status.led_pattern,
        })
    return out
