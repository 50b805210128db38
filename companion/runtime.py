"""The companion's one event loop: clock, links, and the sans-IO core wired together.

Owns all IO of the running companion. Every link is a transport opened from a connection URL
(``companion.io.transports``): one or more ground-station endpoints, the GPS receiver, the
compass and the base. One ``selectors`` loop waits on them; the control cycle runs at
``CONTROL_HZ`` on the monotonic clock (in the SITL: the world's shared simulated clock). Bytes
go through the sans-IO objects: pymavlink parsers and the ``GcsEndpoint`` for ground stations,
``GnssReader`` for the GPS (NMEA and/or UBX), ``HeadingReader`` for the compass, ``BaseLink`` for
the Arduino. Every MAVLink packet in and out on ground-station links is appended to a .tlog
under ``STATE_DIR/logs``.

``rover-companion run --config FILE.toml`` builds a ``RuntimeConfig`` from the file and runs this
loop until SIGINT or SIGTERM.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import selectors
import signal
import threading
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.clock import Clock, MonotonicClock, ScaledClock, SharedClock
from companion.gps_rtcm import RtcmInjector
from companion.io.imu import ImuPort
from companion.io.mpu9255 import AccelCalibration, I2CBus, MagCalibration, parse_imu_url
from companion.io.nmea import GpsFix
from companion.io.ntrip import NtripClient, NtripRefusal, parse_ntrip_url
from companion.io.sensors import HeadingReader
from companion.io.simclock import SharedSimClock
from companion.io.storage import StateDir, WriteFailed
from companion.io.tlog import TLOG_SUBDIR, TlogWriter
from companion.io.transports import Transport, open_transport, parse_url
from companion.io.ublox_config import ConfigEventKind, ConfigOutput, SbasMode, UbloxConfigurator, port_for_device
from companion.io.ubx import GnssReader
from companion.loop_timing import LoopTiming
from companion.mavlink.accel_cal import AccelCalOutput, AccelCalService, accel_calibration_kind
from companion.mavlink.base import BaseLink, BasePortEvent, BaseStatus
from companion.mavlink.compass_mot import CompassMotOutput, CompassMotService, CompassMotStop, is_compassmot
from companion.mavlink.gcs import COMPONENT_ID, GcsEndpoint, Outbound, RawFix
from companion.mavlink.mag_cal import MAG_CAL_COMMANDS, MagCalService, MagCalState, gyro_calibration
from companion.mavlink.signing import DEFAULT_KEY_FILE, SetupOutcome, Signing, kill_request_of, load_key_file
from companion.mavlink.texts import (
    base_port_text,
    corrections_text,
    handler_failed_text,
    ntrip_text,
    setup_signing_text,
    signing_counts_text,
    signing_not_saved_text,
    ublox_text,
    unsaved_home_text,
    unsaved_params_text,
)
from companion.mission.protocol import MissionProtocol, MissionTiming
from companion.mission.store import MissionStore
from companion.nav.compass_mot import MotorCompensation
from companion.nav.declination import AutoDeclination
from companion.outputs import AuxOutputs
from companion.params import (
    ParamFile,
    Params,
    ParamService,
    board_orientation,
    compass_declination_deg,
    estimator_config_from,
    follower_config_from,
)
from companion.rt_sched import GcMode, IdleCollector, RealtimeConfig, SchedOutcome, SchedPolicy, apply_scheduling
from companion.safety import BaseAction, BaseKillSource
from companion.status_light import status_light
from companion.vehicle import BaseState, Vehicle

log = logging.getLogger(__name__)
COMPASSMOT_MAX_SPEED_MPS = 0.3  # faster, or turning faster, and the rover's wheels are on the ground
COMPASSMOT_MAX_TURN_DPS = 5.0

CONTROL_HZ = 20.0
# Mission transfers over a lossy SiK radio with QGroundControl (1.5 s ack timeout, no repeat of
# its last item): ask again after 1.5 round trips (at least 0.1 s, at most 0.25 s: 57600 baud
# and 40 ms give about 0.17 s, eight chances inside QGC's timeout, and no duplicate requests on
# a healthy link), give up after 30 requests without the wanted item (ArduPilot waits 8 s),
# repeat the final ACK three times, and send items three times once a download sees a repeated
# request. docs/benchmarks.md (Link) has the figures.
LINK_MISSION_TIMING = MissionTiming(item_retry_s=0.25, item_retries=30, final_ack_repeats=3, download_copies=3,
                                    adaptive_retry=True)
DEFAULT_GCS_URL = "udpout:127.0.0.1:14550"
# Parsers kept per ground-station link, one per UDP peer, the least recently heard dropped first:
# a flood from forged source addresses would otherwise grow memory by about 3 kB a peer. Twice the
# peers a UDP link sends to (companion.io.transports.UDP_MAX_PEERS); a dropped peer loses at most
# a frame split across datagrams.
GCS_PARSERS_PER_LINK = 16
GREETED_PEERS_PER_LINK = 64  # peers that get the start-up texts when first heard (then no more)
# Runtime.close waits this long for the state files handed to the writer thread (a stalled SD
# card must not keep systemd's stop waiting forever; a write cut short leaves the old file whole).
CLOSE_WRITES_S = 5.0
HANDLER_FAILURE_TEXT_EVERY_S = 10.0  # a packet whose handler raised is said at most this often
RTCM_MESSAGES = frozenset({"GPS_RTCM_DATA", "GPS_INJECT_DATA"})  # corrections for the receiver (companion.gps_rtcm)
RTCM_AGE_EVERY_S = 1.0  # NAMED_VALUE_FLOAT RTCM_AGE (seconds since corrections last went to the receiver)
LOOP_TIMING_FILE = "loop-timing.json"  # in STATE_DIR: the last run's control-loop timing (companion.loop_timing)


def default_state_dir() -> Path:
    """A per-user state folder (XDG_STATE_HOME, else ~/.local/state)."""
    base = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return Path(base) / "rover-companion"


@dataclass
class RuntimeConfig:
    gcs_urls: list[str] = field(default_factory=lambda: [DEFAULT_GCS_URL])
    gps_url: str = "/dev/serial0:9600"  # the Pi's UART, where a NEO-6M module is usually wired
    compass_url: str | None = None
    imu_url: str | None = None  # the MPU-9255 as the heading source: "i2c:/dev/i2c-1:0x68" (companion.io.imu)
    base_url: str = "/dev/ttyACM0:115200"  # the Arduino Mega's USB port (docs/hardware.md)
    state_dir: Path = field(default_factory=default_state_dir)
    param_defaults: dict[str, float] = field(default_factory=dict)
    gcs_link_baud: int = 57600  # the telemetry budget assumes a SiK radio at this rate
    tlog: bool = True
    signing_key: Path | None = None  # MAVLink 2 signing key file (64 hex characters); None: STATE_DIR/signing.key
    secure_gcs: list[str] = field(default_factory=list)  # of gcs_urls: links that pass unsigned and take SETUP_SIGNING
    ntrip_url: str | None = None  # ntrip://USER:PASSWORD@HOST:2101/MOUNT, a caster's corrections (companion.io.ntrip)
    ntrip_gga_s: float = 0.0  # send the caster the rover's GGA every this many seconds (VRS mountpoints); 0 never
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)  # the loop's scheduling class and gc (rt_sched)

    @classmethod
    def from_toml(cls, path: str | os.PathLike[str]) -> RuntimeConfig:
        """Read a config file; unknown keys and wrong types are errors that name the file and key."""
        path = Path(path)
        try:
            doc = tomllib.loads(path.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{path}: not valid TOML: {exc}") from exc
        known = {"gcs", "gps", "compass", "imu", "base", "state_dir", "params", "gcs_link_baud", "tlog", "signing_key",
                 "secure_gcs", "ntrip", "ntrip_gga_s", "realtime"}
        unknown = set(doc) - known
        if unknown:
            raise ValueError(f"{path}: unknown setting(s) {', '.join(sorted(unknown))}; "
                             f"known: {', '.join(sorted(known))}")
        cfg = cls()
        if "gcs" in doc:
            gcs = doc["gcs"]
            if isinstance(gcs, str):
                gcs = [gcs]
            if not isinstance(gcs, list) or not all(isinstance(u, str) for u in gcs) or not gcs:
                raise ValueError(f"{path}: gcs must be a connection URL or a list of them")
            cfg.gcs_urls = gcs
        for key, attr in (("gps", "gps_url"), ("compass", "compass_url"), ("base", "base_url")):
            if key in doc:
                if not isinstance(doc[key], str):
                    raise ValueError(f"{path}: {key} must be a connection URL string")
                setattr(cfg, attr, doc[key])
        for url in [*cfg.gcs_urls, cfg.gps_url, cfg.base_url] + ([cfg.compass_url] if cfg.compass_url else []):
            try:
                parse_url(url)
            except ValueError as exc:
                raise ValueError(f"{path}: {exc}") from exc
        if "imu" in doc:
            if not isinstance(doc["imu"], str):
                raise ValueError(f"{path}: imu must be a string such as \"i2c:/dev/i2c-1:0x68\"")
            try:
                parse_imu_url(doc["imu"])
            except ValueError as exc:
                raise ValueError(f"{path}: {exc}") from exc
            if cfg.compass_url:
                raise ValueError(f"{path}: set compass (an NMEA compass) or imu (an MPU-9255), not both")
            cfg.imu_url = doc["imu"]
        if "state_dir" in doc:
            cfg.state_dir = Path(os.path.expanduser(str(doc["state_dir"])))
        if "params" in doc:
            if not isinstance(doc["params"], dict):
                raise ValueError(f"{path}: [params] must be a table of NAME = value")
            cfg.param_defaults = {str(k): float(v) for k, v in doc["params"].items()}
        if "gcs_link_baud" in doc:
            cfg.gcs_link_baud = int(doc["gcs_link_baud"])
        if "tlog" in doc:
            cfg.tlog = bool(doc["tlog"])
        if "signing_key" in doc:
            if not isinstance(doc["signing_key"], str):
                raise ValueError(f"{path}: signing_key must be the path of a key file")
            cfg.signing_key = Path(os.path.expanduser(doc["signing_key"]))
        if "secure_gcs" in doc:
            secure = doc["secure_gcs"]
            if not isinstance(secure, list) or not all(isinstance(u, str) for u in secure):
                raise ValueError(f"{path}: secure_gcs must be a list of connection URLs")
            stray = [u for u in secure if u not in cfg.gcs_urls]
            if stray:
                raise ValueError(f"{path}: secure_gcs names {', '.join(stray)}, which is not in gcs")
            cfg.secure_gcs = secure
        if "ntrip" in doc:
            if not isinstance(doc["ntrip"], str):
                raise ValueError(f"{path}: ntrip must be a URL, ntrip://USER:PASSWORD@HOST:2101/MOUNTPOINT")
            try:
                parse_ntrip_url(doc["ntrip"])
            except ValueError as exc:
                raise ValueError(f"{path}: {exc}") from exc
            cfg.ntrip_url = doc["ntrip"]
        if "ntrip_gga_s" in doc:
            gga_s = doc["ntrip_gga_s"]
            if isinstance(gga_s, bool) or not isinstance(gga_s, int | float) or not 0 <= gga_s <= 3600:
                raise ValueError(f"{path}: ntrip_gga_s must be seconds between GGA sentences, 0 to 3600 (0: none)")
            if "ntrip" not in doc:
                raise ValueError(f"{path}: ntrip_gga_s needs ntrip (the caster's URL)")
            cfg.ntrip_gga_s = float(gga_s)
        if "realtime" in doc:
            cfg.realtime = RealtimeConfig.from_table(doc["realtime"], f"{path}: [realtime]")
        return cfg


@dataclass
class RuntimeLinks:
    """The byte transports the runtime talks through: ground stations, GPS, compass, base."""

    gcs: list[Transport]
    gps: Transport
    base: Transport
    compass: Transport | None = None
    imu: I2CBus | None = None  # the simulated chip's bus (sitl.mpu9255_sim); None: smbus2 on the config's device


@dataclass
class _GcsLink:
    transport: Transport
    parsers: dict[Any, Any] = field(default_factory=dict)  # per peer (UDP can carry several)
    secure: bool = False  # marked secure in the config (companion.mavlink.signing)
    greeted: set[Any] = field(default_factory=set)  # peers that were sent the start-up texts


class Runtime:
    def __init__(self, config: RuntimeConfig, clock: Clock | None = None, links: RuntimeLinks | None = None,
                 state_dir: StateDir | None = None) -> None:
        """``clock`` is the one clock everything here reads (``companion.clock``: monotonic on the
        rover, the default; the world's shared time in the SITL; set by the lockstep simulator), and
        the transports the runtime opens are given it too. ``links`` replaces the transports the
        config's URLs would open (the lockstep simulator's in-memory lines); everything else is
        built as on the rover. ``state_dir`` is the IO port the mission, fence, rally, parameters
        and home are written through (by default a ``StateDir`` on ``config.state_dir``); a state
        directory that is full, read-only or cannot be created is said at start and never stops
        the program (companion.io.storage)."""
        self.config = config
        # The scheduling class first, so that every thread started from here (the state writer) is in it too:
        # one left at the normal policy could hold the interpreter's lock while it waits for a CPU, and the
        # loop would wait with it (companion.rt_sched).
        self.scheduling = apply_scheduling(config.realtime)
        if self.scheduling.outcome is not SchedOutcome.NOT_ASKED:
            (log.warning if self.scheduling.outcome is SchedOutcome.REFUSED else log.info)(self.scheduling.log_line())
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        # In real time (the rover, ``rover-companion sitl``) state files are written on the port's
        # writer thread, so a kill never waits behind an fsync; under a simulator's clock inline,
        # so a run is the same every time.
        self.state_dir = state_dir if state_dir is not None else StateDir(
            config.state_dir, epoch_s=self.clock.epoch_s, background=math.isfinite(self.clock.speedup))
        state = self.state_dir.path
        state_problem = self.state_dir.check()
        self.param_file = ParamFile(state / "params.json", storage=self.state_dir)
        loaded = self.param_file.load()
        self.params = Params(values=loaded.values, defaults=config.param_defaults)
        self.system_id = int(self.params["SYSID_THISMAV"])
        self.store = MissionStore(state, storage=self.state_dir)
        store_problems = self.store.load()
        home = self.store.saved_home  # the vehicle's home before the restart, not the last upload's seq 0
        home_tuple = (home.lat_deg, home.lon_deg, home.alt_m) if home is not None else None
        self.vehicle = Vehicle(self.params, follower_config_from(self.params), estimator_config_from(self.params),
                               mission=self.store.mission(), home=home_tuple)
        self.vehicle.home_locked = home is not None and home.locked  # a DO_SET_HOME home stays where it was set
        self.protocol = MissionProtocol(self.store, system_id=self.system_id, component_id=COMPONENT_ID,
                                        timing=LINK_MISSION_TIMING)
        self.param_service = ParamService(self.params, sysid=self.system_id, compid=COMPONENT_ID,
                                          save=self.param_file.save)
        now = self.clock.now_s()
        self.gcs = GcsEndpoint(self.vehicle, self.store, self.protocol, self.param_service,
                               system_id=self.system_id, boot_s=now, link_bytes_per_s=config.gcs_link_baud / 10.0)
        self.mav = mavlink.MAVLink(None, srcSystem=self.system_id, srcComponent=COMPONENT_ID)
        self.mav.robust_parsing = True
        self.signing = _open_signing(config, self.state_dir, self.clock.epoch_s(), self.system_id)
        self.mav.signing = self.signing.outgoing  # pymavlink signs every packet packed with self.mav
        self.gcs.set_frame_overhead(self.signing.frame_overhead_bytes)
        if links is None:
            clk = self.clock
            links = RuntimeLinks(
                gcs=[open_transport(url, name=f"gcs{i}", clock=clk) for i, url in enumerate(config.gcs_urls)],
                gps=open_transport(config.gps_url, name="gps", clock=clk),
                compass=open_transport(config.compass_url, name="compass", clock=clk) if config.compass_url else None,
                base=open_transport(config.base_url, name="base", clock=clk))
        secure = set(config.secure_gcs)
        self.gcs_links = [_GcsLink(t, secure=i < len(config.gcs_urls) and config.gcs_urls[i] in secure)
                          for i, t in enumerate(links.gcs)]
        self.gps_transport = links.gps
        self.compass_transport = links.compass
        self.base_transport = links.base
        # In the SITL the world waits until we have read what it wrote (companion.io.simclock).
        self.clock.watch_lines(gps=self.gps_transport, compass=self.compass_transport, base=self.base_transport)
        self.transports = [link.transport for link in self.gcs_links] + [self.gps_transport, self.base_transport]
        if self.compass_transport is not None:
            self.transports.append(self.compass_transport)
        self.gnss = GnssReader()  # NMEA, UBX, or both interleaved
        # A u-blox receiver is configured at start (GPS_AUTO_CONFIG), at the port's own baud rate.
        self._ublox_warnings: list[_Text] = []  # what went wrong configuring it, for a ground station heard later
        gps_port = parse_url(config.gps_url)
        self.ublox = UbloxConfigurator(enabled=self.params["GPS_AUTO_CONFIG"] != 0,
                                       port=port_for_device(os.path.realpath(gps_port.device or "")),
                                       rate_ms=int(self.params["GPS_RATE_MS"]),
                                       sbas=SbasMode(int(self.params["GPS_SBAS_MODE"])),
                                       save=self.params["GPS_SAVE_CFG"] != 0,
                                       port_baud=gps_port.baud,
                                       move_to_baud=int(self.params["GPS_UBX_BAUD"]))
        self.rtcm = RtcmInjector()  # ground stations' RTK corrections, written to the GPS port
        self._next_rtcm_age_s = -math.inf
        # A caster on the internet as another source of corrections (the same framing and de-duplication).
        self.ntrip = NtripClient(parse_ntrip_url(config.ntrip_url), config.ntrip_gga_s) if config.ntrip_url else None
        self._last_fix: GpsFix | None = None  # the receiver's last valid fix (the NTRIP caster's GGA)
        self.ntrip_transport: Transport | None = None
        self._ntrip_connects = -1
        self._ntrip_said: NtripRefusal | None = None
        if self.ntrip is not None:
            self.ntrip_transport = open_transport(self.ntrip.url.transport_url, name="ntrip", clock=self.clock)
            self.transports.append(self.ntrip_transport)
        self.heading = HeadingReader(declination_deg=compass_declination_deg(self.params))
        self.autodec = AutoDeclination()  # COMPASS_AUTODEC: COMPASS_DEC from the position
        self.imu: ImuPort | None = None
        if config.imu_url is not None:  # the start-up's waits are skipped under a simulator's clock
            self.imu = ImuPort(config.imu_url, compass_declination_deg(self.params),
                               MagCalibration.from_params(self.params), bus=links.imu,
                               sleep=None if math.isfinite(self.clock.speedup) else (lambda _s: None),
                               accel_calibration=AccelCalibration.from_params(self.params),
                               motor_compensation=MotorCompensation.from_params(self.params),
                               orientation=board_orientation(self.params))
            self.vehicle.on_imu_status(False, self.imu.fault)
        self._orientation_deferred = False  # an AHRS_ORIENTATION change waits for the disarm (said once)
        self.mag_cal = MagCalService(imu_configured=self.imu is not None)
        self.accel_cal = AccelCalService()  # QGC's accelerometer and level calibrations
        self.compass_mot = CompassMotService()  # Mission Planner's compass/motor calibration (compassmot)
        self.base_link = BaseLink()  # system BASE_SYSTEM_ID whatever SYSID_THISMAV: the firmware accepts no other
        self._base_state: BaseState | None = None  # what the vehicle was told of the base, and from which status
        self._base_state_status: BaseStatus | None = None
        # A base port that is not there (unplugged, not yet enumerated) is retried by its transport;
        # the companion runs meanwhile and says so, and again when the port fails or comes back.
        self._base_port_open = self.base_transport.connected
        self._base_port_absent = not self._base_port_open  # said at start, to every new ground station
        if self._base_port_absent:
            log.warning("base port %s not found (%s): retrying", config.base_url, self.base_transport.last_error)
        self.tlog: TlogWriter | None = None
        startup: list[str] = []
        if self.signing.state_problem is not None:
            startup.append(f"Signing timestamp unreadable ({self.signing.state_problem}): starting from the clock")
        if state_problem is not None:
            startup.append(f"State dir refuses writes ({state_problem.reason.value}): mission, params, home not saved")
        if config.tlog:
            opened = TlogWriter.open_in(state / TLOG_SUBDIR, self.clock.epoch_s())
            if isinstance(opened, WriteFailed):
                startup.append(f"Telemetry log off: {opened.reason.value}")
            else:
                self.tlog = opened
        for text in startup:
            log.warning("%s (%s)", text, state)
        self._compass_params_version = self.params.version
        self._startup_texts = startup + list(loaded.warnings) + list(store_problems)
        self._stop = threading.Event()
        self._next_control_s = now
        self.cycles = 0
        self.handler_failures: dict[str, int] = {}  # ground-station packets whose handler raised, by type
        self._handler_failure_said_s = -math.inf
        self.loop_timing = LoopTiming(1.0 / CONTROL_HZ, self.clock.speedup)  # written to LOOP_TIMING_FILE at close
        self.gc: IdleCollector | None = None

    # ----- lifecycle ------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()

    def install_signal_handlers(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.stop())

    def start(self) -> None:
        """What happens once before the first ``service``: the start-up texts go out, and the control
        cycles' grid starts now (not when the runtime was built: that time is not the loop's)."""
        self._send_all(self._startup_outbound())
        self._next_control_s = self.clock.now_s()

    def _startup_outbound(self) -> list[Outbound]:
        """The start-up problems as STATUSTEXT (WARNING; a missing base port CRITICAL), for every link."""
        texts = [_Text(mavlink.MAV_SEVERITY_WARNING, text) for text in self._startup_texts] + self._ublox_warnings
        if self._base_port_absent:
            texts.append(_Text(*base_port_text(BasePortEvent.ABSENT)))
        return self.gcs.on_param_texts(texts)

    def run(self) -> None:
        sel = selectors.DefaultSelector()
        for t in self.transports:
            sel.register(t.fileno(), selectors.EVENT_READ, t)
        self.gc = IdleCollector()
        if self.config.realtime.gc is GcMode.IDLE:
            self.gc.start()  # its full collection (20 ms) before the first slot, not in it
        self.start()
        try:
            while not self._stop.is_set():
                now = self.clock.now_s()
                timeout = max(0.0, min(self._next_control_s - now, 0.05)) / self.clock.speedup
                ready = {key.data for key, _ in sel.select(timeout)}
                cycles = self.cycles
                self.service(self.clock.now_s(), ready)
                self.gc.after_pass(self.cycles != cycles)  # after a cycle: the next is a period away
        finally:
            self.gc.stop()
            self.close(sel)

    def service(self, now: float, ready: set[Transport] | None = None) -> None:
        """One pass of the loop at ``now``: read what arrived (``ready``, or every link when None),
        run the control cycle when due, send telemetry and the base's commands. ``run`` calls it
        after each wait; the lockstep simulator calls it once per simulated step."""
        timing = self.loop_timing
        timing.pass_begins()
        if self.state_dir.poll():  # writes finished on the writer thread: their results, before the timers
            self._report_unsaved()
        for t in self.transports:
            if ready is None or t in ready or t.needs_polling:
                self._read(t, now)
            t.reopen_if_needed(now)
        if self.base_transport.connected != self._base_port_open:
            self._on_base_port(self.base_transport.connected)
        if self.imu is not None:
            self._poll_imu(now)
        if now >= self._next_control_s:
            timing.cycle_begins(now, self._next_control_s)
            self._control_cycle(now)
            timing.cycle_ends()
            self._next_control_s = max(self._next_control_s + 1.0 / CONTROL_HZ, now - 0.5)
        self._send_all(self.gcs.tick(now))
        self._carry_out_ublox(self.ublox.poll(now))
        self._report_rtcm(now)
        self._report_signing(now)
        self._pump_base(now)
        if self.tlog is not None:
            self.tlog.maybe_flush(self.clock.epoch_s())
            self._report_tlog_failure()
        timing.pass_ends(now)
        self.clock.processed(now)  # in the SITL: the world may go on

    def close(self, sel: selectors.BaseSelector | None = None) -> None:
        """Leave the base neutral, close every link (unregistering it from ``sel``) and the log."""
        # Leave the base neutral and disarmed before the port closes, at once (not at the next
        # slot of the command grid, which may never come); its watchdog would, 500 ms later.
        self.base_link.neutral()
        self.base_transport.write(self.base_link.send_now(self.clock.now_s()))
        self.clock.detach()  # in the SITL: the world no longer waits for us
        self.signing.close()  # the streams' last timestamps, for the next run
        for t in self.transports:
            if sel is not None:
                with contextlib.suppress(KeyError, ValueError):
                    sel.unregister(t.fileno())
            t.close()
        if self.tlog is not None:
            self.tlog.close()
        if not self.state_dir.close(CLOSE_WRITES_S):  # the files handed over are on the disk, or said not to be
            log.error("shutdown: state files still being written after %.0f s", CLOSE_WRITES_S)
        timing = self.loop_timing.stats()
        log.info("control loop: %d cycles, %d missed deadlines, max period %.0f ms, longest pass %.1f ms "
                 "(%.1f ms CPU)", timing.cycles, timing.missed_deadlines, timing.max_period_s * 1000.0,
                 timing.max_pass_busy_s * 1000.0, timing.max_pass_cpu_s * 1000.0)
        report = timing.as_dict()
        if self.config.realtime.policy is not SchedPolicy.OTHER:
            report["scheduling"] = {"asked": self.scheduling.asked.value, "priority": self.scheduling.priority,
                                    "outcome": self.scheduling.outcome.value, "in_effect": self.scheduling.in_effect}
        if self.gc is not None:
            report["gc"] = self.gc.report()
        self.state_dir.write_text(LOOP_TIMING_FILE, json.dumps(report, indent=1) + "\n")

    # ----- IO -------------------------------------------------------------------------------
    def _read(self, t: Transport, now: float) -> None:
        if t is self.gps_transport:
            data = t.read()
            if data:
                self._carry_out_ublox(self.ublox.on_bytes(data, now))  # the baud search's detector
            nmea_dropped = self.gnss.nmea_fixes_dropped
            for fix in self.gnss.feed(data):
                self.ublox.on_fix(now)
                if fix.valid:
                    self._last_fix = fix
                    self._auto_declination(fix)
                self.vehicle.on_gps(fix.lat_deg, fix.lon_deg, fix.speed_mps, fix.course_deg, fix.valid, now,
                                    hdop=fix.hdop, quality=fix.fix_quality, utc_s_of_day=fix.utc_time_s)
                self.gcs.on_gps_fix(RawFix(fix.lat_deg, fix.lon_deg, fix.alt_m, fix.fix_quality, fix.num_sats,
                                           fix.hdop, fix.speed_mps, fix.course_deg, fix.valid, now))
            for frame in self.gnss.take_control_frames():
                self._carry_out_ublox(self.ublox.on_frame(frame, now))
            if self.gnss.nmea_fixes_dropped != nmea_dropped and self.ublox.nmea_off:
                self._carry_out_ublox(self.ublox.restart(now))  # NMEA again: the receiver lost its RAM settings
        elif t is self.compass_transport:
            if self.params.version != self._compass_params_version:  # COMPASS_DEC takes effect at once
                self._compass_params_version = self.params.version
                self.heading.declination_deg = compass_declination_deg(self.params)
            for reading in self.heading.feed(t.read()):
                self.vehicle.on_compass(reading.heading_deg, now)
        elif t is self.ntrip_transport:
            self._read_ntrip(t, now)
        elif t is self.base_transport:
            for item in self.base_link.receive_data(t.read(), now):
                if isinstance(item, BaseStatus):
                    self._on_base_status(item, now)
        else:
            link = next(lk for lk in self.gcs_links if lk.transport is t)
            for peer, data in t.read_chunks():
                parser = link.parsers.pop(peer, None)
                if parser is None:
                    parser = mavlink.MAVLink(None, srcSystem=self.system_id, srcComponent=COMPONENT_ID)
                    parser.robust_parsing = True
                    if peer not in link.greeted and len(link.greeted) < GREETED_PEERS_PER_LINK:
                        # A ground station heard for the first time hears what went wrong at start
                        # (a state directory that refuses writes, a corrupt file): the first sending
                        # went out before it was there. Once per peer, and for a bounded number of
                        # peers: forged source addresses must not turn into a flood of texts.
                        link.greeted.add(peer)
                        self._send_all([Outbound(o.message, id(t)) for o in self._startup_outbound()])
                link.parsers[peer] = parser  # the most recently heard last
                while len(link.parsers) > GCS_PARSERS_PER_LINK:  # forged source addresses cost no memory
                    del link.parsers[next(iter(link.parsers))]
                for msg in parser.parse_buffer(data) or []:
                    if msg.get_type() == "BAD_DATA":  # garbage, a bad CRC: not a packet, not logged
                        continue
                    if self.tlog is not None:
                        self.tlog.write_received(msg.get_msgbuf(), self.clock.epoch_s())
                    if not self._admitted(msg, link):  # signing: unsigned, forged or replayed (counted)
                        continue
                    if _is_mag_cal(msg, self.system_id):  # QGC's onboard compass calibration
                        self._send_all(self._mag_cal_command(msg, id(t), now))
                        continue
                    if self.imu is not None and _is_preflight_calibration(msg, self.system_id):
                        answer = self._gyro_calibration(msg, id(t))
                        if answer is None:
                            answer = self._compass_mot_command(msg, id(t), now)
                        if answer is None:
                            answer = self._accel_calibration(msg, id(t), now)
                        if answer is not None:
                            self._send_all(answer)
                            continue
                    if self.accel_cal.running and self._accel_cal_reply(msg, id(t), now):
                        continue
                    if self.compass_mot.running and msg.get_type() == "COMMAND_ACK":  # Mission Planner's Finish
                        self._carry_out_compass_mot(self.compass_mot.stop(CompassMotStop.GCS_ACK))
                    if msg.get_type() in RTCM_MESSAGES:
                        self._inject_rtcm(msg, id(t), now)
                        continue
                    self._send_all(self._handle(msg, id(t), now))
                    self._carry_out(self.vehicle.take_base_action(), now)  # a kill goes out on receipt

    def _auto_declination(self, fix: GpsFix) -> None:
        """COMPASS_AUTODEC 1: COMPASS_DEC from a good fix by the world magnetic model (companion.nav.declination),
        set in RAM (not saved, as ArduPilot's), broadcast and said."""
        if self.params["COMPASS_AUTODEC"] == 0:
            self.autodec.disable()
            return
        if fix.hdop is not None and fix.hdop * 100.0 > self.params["GPS_HDOP_GOOD"]:
            return  # not yet a fix good enough to arm on
        alt_m = fix.alt_m if fix.alt_m is not None else 0.0  # above sea level: the geoid is tens of metres off
        got = self.autodec.on_fix(fix.lat_deg, fix.lon_deg, alt_m, self.clock.epoch_s())
        if got is None:
            return
        out = self.param_service.set_local("COMPASS_DEC", math.radians(got.declination_deg), save=False)
        text = got.text()
        log.info("%s at %.5f, %.5f%s", text, got.lat_deg, got.lon_deg,
                 " (calendar clock outside the model's years: its nearest year used)" if got.date_clamped else "")
        self._send_all([Outbound(o.message, o.link) for o in out.messages]
                       + self.gcs.on_param_texts([_Text(mavlink.MAV_SEVERITY_INFO, text)]))

    def _inject_rtcm(self, msg: Any, link_id: int, now: float) -> None:
        """GPS_RTCM_DATA / GPS_INJECT_DATA to the receiver's port. The port's write never blocks:
        what its bounded queue cannot take is dropped, whole messages, and counted."""
        data = bytes(msg.data)
        if msg.get_type() == "GPS_RTCM_DATA":
            messages = self.rtcm.on_rtcm_data(link_id, int(msg.flags), int(msg.len), data, now)
        elif msg.target_system in (0, self.system_id):
            messages = self.rtcm.on_inject_data(link_id, int(msg.len), data, now)
        else:
            return
        self._write_gps(messages)

    def _write_gps(self, messages: list[bytes]) -> None:
        port = self.gps_transport
        for message in messages:
            dropped = port.dropped_bytes
            port.write(message)
            self.rtcm.port_dropped_bytes += port.dropped_bytes - dropped

    def _carry_out_ublox(self, out: ConfigOutput) -> None:
        """The receiver configurator's bytes to the GPS port, its events as STATUSTEXT."""
        if out.baud is not None:  # the receiver moved to another baud: the port follows it first
            self.gps_transport.set_baud(out.baud)
        if out.send:
            self.gps_transport.write(out.send)
        if self.vehicle.gps_receiver_missing != self.ublox.receiver_missing:
            self.vehicle.on_gps_receiver(self.ublox.receiver_missing)
        if out.events:
            texts = [_Text(*ublox_text(event)) for event in out.events]
            for event, text in zip(out.events, texts, strict=True):
                warning = text.severity <= mavlink.MAV_SEVERITY_WARNING
                log.log(logging.WARNING if warning else logging.INFO, "%s", text.text)
                if event.kind in (ConfigEventKind.FOUND, ConfigEventKind.DETECTED, ConfigEventKind.RECEIVER_RESET):
                    self._ublox_warnings.clear()  # the texts of this receiver's configuration start again
                if warning:
                    self._ublox_warnings.append(text)
            self._send_all(self.gcs.on_param_texts(texts))

    def _read_ntrip(self, t: Transport, now: float) -> None:
        """The caster's bytes: the request again on every new connection, then the corrections to the
        receiver; a refusal said once (the transport retries every second)."""
        client = self.ntrip
        assert client is not None
        data = t.read()
        connects = getattr(t, "connects", 0)
        if connects != self._ntrip_connects:
            self._ntrip_connects = connects
            client.reset()
            t.write(client.request())
        if t.connected:
            gga = client.gga(self._last_fix, now)  # VRS mountpoints: the rover's position (ntrip_gga_s)
            if gga:
                t.write(gga)
        corrections = client.feed(data)
        if corrections:
            self._ntrip_said = None
            self._write_gps(self.rtcm.on_stream("ntrip", corrections, now))
        if client.refusal is not None and client.refusal is not self._ntrip_said:
            self._ntrip_said = client.refusal
            text = _Text(*ntrip_text(client.refusal))
            log.warning("%s (%s)", text.text, self.config.ntrip_url)
            self._send_all(self.gcs.on_param_texts([text]))

    def _report_rtcm(self, now: float) -> None:
        """Once corrections have come: their age at 1 Hz (NAMED_VALUE_FLOAT RTCM_AGE, which QGC's
        MAVLink Inspector shows and plots), and a STATUSTEXT when they stop and when they resume."""
        rtcm = self.rtcm
        if math.isnan(rtcm.last_injected_s):
            return
        age_s = rtcm.age_s(now)
        event = rtcm.check(now)
        if event is not None:
            text = _Text(*corrections_text(event, age_s))
            log.warning("%s", text.text)
            self._send_all(self.gcs.on_param_texts([text]))
        if now >= self._next_rtcm_age_s:
            self._next_rtcm_age_s = max(self._next_rtcm_age_s + RTCM_AGE_EVERY_S, now)
            boot_ms = int((now - self.gcs.boot_s) * 1000) & 0xFFFFFFFF
            self._send_all([Outbound(mavlink.MAVLink_named_value_float_message(boot_ms, b"RTCM_AGE", age_s))])

    def _poll_imu(self, now: float) -> None:
        """The IMU's new samples through the AHRS: its heading and yaw rate to the vehicle, and its state."""
        assert self.imu is not None
        if self.params.version != self._compass_params_version:  # COMPASS_DEC, _OFS, _DIA, _ODI at once
            self._compass_params_version = self.params.version
            self.heading.declination_deg = compass_declination_deg(self.params)
            self.imu.set_calibration(self.heading.declination_deg, MagCalibration.from_params(self.params),
                                     AccelCalibration.from_params(self.params),
                                     MotorCompensation.from_params(self.params))
        self._apply_orientation()
        out = self.imu.poll(now)
        if self.accel_cal.active:
            result, said = self.accel_cal.on_samples(self.imu.last_samples, now)
            self._carry_out_accel_cal(said.extend(self.accel_cal.tick(now)), result)
        self.vehicle.accel_calibrating = self.accel_cal.running
        self.vehicle.on_imu_status(self.imu.ready, self.imu.fault)
        self.vehicle.compass_calibrating = self.mag_cal.state is not MagCalState.IDLE or self.compass_mot.running
        if self.compass_mot.running:
            if self.imu.last_mag is not None:
                self.compass_mot.on_mag(self.imu.last_mag.field_ut, now)
            self._carry_out_compass_mot(self.compass_mot.tick(now))
        if self.mag_cal.state is not MagCalState.IDLE:
            if self.mag_cal.running and self.imu.last_mag is not None:
                self.mag_cal.on_mag(self.imu.last_mag.field_ut, now)
            self._send_all([Outbound(m) for m in self.mag_cal.tick(now)] + self._mag_cal_params())
        if out is not None and self.imu.ready:
            self.vehicle.on_yaw_rate(out.yaw_rate_dps, now)
            self.vehicle.on_compass(out.heading_deg, now)

    def _apply_orientation(self) -> None:
        """AHRS_ORIENTATION at once, as ArduPilot's AP_AHRS::update_orientation, which never changes it while
        armed; nor here while a calibration runs (its samples would be in two frames): then at its end."""
        assert self.imu is not None
        wanted = board_orientation(self.params)
        if wanted is self.imu.orientation:
            self._orientation_deferred = False
            return
        calibrating = self.accel_cal.running or self.mag_cal.state is not MagCalState.IDLE or self.compass_mot.running
        if self.vehicle.armed or calibrating:
            if not self._orientation_deferred:
                self._orientation_deferred = True
                text = _Text(mavlink.MAV_SEVERITY_WARNING,
                             f"AHRS_ORIENTATION {wanted.label}: after {'disarm' if self.vehicle.armed else 'cal'}")
                self._send_all(self.gcs.on_param_texts([text]))
            return
        self._orientation_deferred = False
        self.imu.set_orientation(wanted)
        log.info("IMU board orientation %s (AHRS_ORIENTATION %d)", wanted.label, int(wanted))

    def _mag_cal_command(self, msg: Any, link_id: int, now: float) -> list[Outbound]:
        """MAV_CMD_DO_START/ACCEPT/CANCEL_MAG_CAL (companion.mavlink.mag_cal): the ack, what to say, and the
        parameters an accept sets."""
        cmd = int(msg.command)
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        result, texts = self.mag_cal.command(cmd, params, now)
        out = [Outbound(mavlink.MAVLink_command_ack_message(cmd, result), link_id)]
        out += self.gcs.on_param_texts([_Text(severity, text) for severity, text in texts])
        return out + self._mag_cal_params()

    def _gyro_calibration(self, msg: Any, link_id: int) -> list[Outbound] | None:
        """MAV_CMD_PREFLIGHT_CALIBRATION's gyro calibration: the IMU measures its offset again; None for the
        other calibrations (the endpoint refuses them)."""
        assert self.imu is not None
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        answer = gyro_calibration(params, self.vehicle.armed, self.imu.ahrs is not None)
        if answer is None:
            return None
        result, texts = answer
        if result == mavlink.MAV_RESULT_ACCEPTED:
            self.imu.calibrate_gyro()
        out = [Outbound(mavlink.MAVLink_command_ack_message(int(msg.command), result), link_id)]
        return out + self.gcs.on_param_texts([_Text(severity, text) for severity, text in texts])

    def _compass_mot_command(self, msg: Any, link_id: int, now: float) -> list[Outbound] | None:
        """MAV_CMD_PREFLIGHT_CALIBRATION param6 = 1, the compass/motor calibration (companion.mavlink.compass_mot),
        and the cancel (all params 0) while it runs; None for the others."""
        assert self.imu is not None
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        if self.compass_mot.running and all(p == 0.0 for p in params):
            self._carry_out_compass_mot(self.compass_mot.stop(CompassMotStop.CANCELLED))
            return [Outbound(mavlink.MAVLink_command_ack_message(int(msg.command), mavlink.MAV_RESULT_ACCEPTED),
                             link_id)]
        if not is_compassmot(params):
            return None
        status = self.base_link.status
        result, _refusal, said = self.compass_mot.command(
            link_id, now, armed=self.vehicle.armed, imu_running=self.imu.ready, moving=self._moving(now),
            other_calibration=self.accel_cal.running or self.mag_cal.state is not MagCalState.IDLE,
            base_ready=self.base_link.connected(now) and status is not None and not status.killed
            and self.vehicle.kill_request is None,
            calibration=MagCalibration.from_params(self.params))
        self._carry_out_compass_mot(said)
        return [Outbound(mavlink.MAVLink_command_ack_message(int(msg.command), result), link_id)]

    def _moving(self, now: float) -> bool:
        """The rover moves or turns (the estimate's speed, the gyro's turn rate): its wheels are on the ground."""
        pose = self.vehicle.pose(now)
        out = self.imu.ahrs.output if self.imu is not None and self.imu.ahrs is not None else None
        return (pose is not None and math.hypot(pose.ve_mps, pose.vn_mps) > COMPASSMOT_MAX_SPEED_MPS) or \
            (out is not None and abs(out.yaw_rate_dps) > COMPASSMOT_MAX_TURN_DPS)

    def _compass_mot_cycle(self, now: float, armed: bool, killing: bool) -> tuple[float, float] | None:
        """While the compass/motor calibration runs: its duty for the base, or it stops (a kill, the base link
        lost or killed, the IMU failed, the rover moving, armed meanwhile) and the vehicle's command stands."""
        status = self.base_link.status
        stop = None
        if killing or self.vehicle.kill_request is not None or (status is not None and status.killed):
            stop = CompassMotStop.KILLED
        elif not self.base_link.connected(now):
            stop = CompassMotStop.BASE_LOST
        elif self.imu is None or self.imu.fault is not None:
            stop = CompassMotStop.IMU_FAILED
        elif self._moving(now) or armed:
            stop = CompassMotStop.MOVED
        if stop is not None:
            self._carry_out_compass_mot(self.compass_mot.stop(stop))
            return None
        return self.compass_mot.duty(now)

    def _carry_out_compass_mot(self, said: CompassMotOutput) -> None:
        """The compass/motor calibration's messages, texts and parameters (set, saved and broadcast)."""
        out = [Outbound(m, link) for link, m in said.messages]
        out += self.gcs.on_param_texts([_Text(severity, text) for severity, text in said.texts])
        out += self._set_calibration_params(said.params, "Compassmot")
        if out:
            self._send_all(out)

    def _accel_calibration(self, msg: Any, link_id: int, now: float) -> list[Outbound] | None:
        """MAV_CMD_PREFLIGHT_CALIBRATION's accelerometer calibrations (companion.mavlink.accel_cal); None for
        the others (the endpoint refuses them)."""
        assert self.imu is not None
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        kind = accel_calibration_kind(params)
        if kind is None:
            return None
        ahrs = self.imu.ahrs
        result, said = self.accel_cal.command(
            kind, link_id, now, armed=self.vehicle.armed, imu_running=ahrs is not None and self.imu.fault is None,
            rate_hz=self.imu.driver.rate_hz if self.imu.driver is not None else 100.0,
            gyro_offset_dps=ahrs.gyro_offset_dps if ahrs is not None else None,
            calibration=AccelCalibration.from_params(self.params))
        if result is None and not said.texts and not said.messages:
            return None  # a cancel with nothing running: the endpoint's answer
        self._carry_out_accel_cal(said, result)
        return []

    def _accel_cal_reply(self, msg: Any, link_id: int, now: float) -> bool:
        """A ground station's answer to 'Place vehicle ...': QGC's COMMAND_ACK (passed on as well), or
        COMMAND_LONG MAV_CMD_ACCELCAL_VEHICLE_POS (acked here). Whether the message was consumed."""
        kind = msg.get_type()
        if kind == "COMMAND_ACK":
            self.accel_cal.on_ack()
            return False
        if kind == "COMMAND_LONG" and int(msg.command) == mavlink.MAV_CMD_ACCELCAL_VEHICLE_POS \
                and msg.target_system in (0, self.system_id):
            result = self.accel_cal.on_vehicle_pos(msg.param1)
            self._send_all([Outbound(mavlink.MAVLink_command_ack_message(mavlink.MAV_CMD_ACCELCAL_VEHICLE_POS,
                                                                         result), link_id)])
            self._carry_out_accel_cal(self.accel_cal.tick(now), None)
            return True
        return False

    def _carry_out_accel_cal(self, said: AccelCalOutput, result: int | None) -> None:
        """The accelerometer calibration's messages, texts and parameters (set, saved and broadcast), and the
        final ack of a level or simple calibration."""
        out = [Outbound(m, link) for link, m in said.messages]
        if result is not None:
            out.append(Outbound(mavlink.MAVLink_command_ack_message(mavlink.MAV_CMD_PREFLIGHT_CALIBRATION, result),
                                self.accel_cal.link))
        out += self.gcs.on_param_texts([_Text(severity, text) for severity, text in said.texts])
        out += self._set_calibration_params(said.params, "Accel calibration")
        if out:
            self._send_all(out)

    def _set_calibration_params(self, params: dict[str, float], what: str) -> list[Outbound]:
        """A calibration's results set, saved and broadcast (PARAM_VALUE); one outside its parameter's range
        is not set, and said (``what``: the calibration's name in the text)."""
        out: list[Outbound] = []
        for name, value in params.items():
            try:
                set_result = self.param_service.set_local(name, value)
            except ValueError as exc:
                out += self.gcs.on_param_texts([_Text(mavlink.MAV_SEVERITY_ERROR, f"{what}: {exc}"[:50])])
                continue
            out += [Outbound(o.message, o.link) for o in set_result.messages]
        return out

    def _mag_cal_params(self) -> list[Outbound]:
        """COMPASS_OFS/DIA/ODI from an accepted (or autosaved) calibration: set, saved and broadcast."""
        return self._set_calibration_params(self.mag_cal.take_params() or {}, "Compass calibration")

    def _report_unsaved(self) -> None:
        """Home and parameter saves the disk refused after they took effect: said once each."""
        texts = [_Text(*unsaved_home_text(failed)) for failed in self.store.take_failures()]
        texts += [_Text(*unsaved_params_text(names, failed)) for names, failed in self.param_file.take_failures()]
        for text in texts:
            log.error("%s", text.text)
        if texts:
            self._send_all(self.gcs.on_param_texts(texts))

    def _handle(self, msg: Any, link_id: int, now: float) -> list[Outbound]:
        """The endpoint's answer to one ground-station packet. A handler that raises is a bug, but no
        packet from a radio may stop the rover's program (the base would stop, and stay stopped until
        someone restarts the companion): the packet is dropped, the traceback logged, the failure
        counted (``handler_failures``, kept at zero by the fuzz tests) and said by STATUSTEXT at
        most every 10 s."""
        try:
            return self.gcs.receive(msg, link_id, now)
        except Exception:
            mtype = msg.get_type()
            self.handler_failures[mtype] = self.handler_failures.get(mtype, 0) + 1
            log.exception("handling %s failed: packet dropped", mtype)
            if now - self._handler_failure_said_s < HANDLER_FAILURE_TEXT_EVERY_S:
                return []
            self._handler_failure_said_s = now
            return self.gcs.on_param_texts([_Text(*handler_failed_text(mtype, sum(self.handler_failures.values())))])

    def _report_tlog_failure(self) -> None:
        """Say once, by STATUSTEXT, that the disk refused the telemetry log (it stops there; the
        loop goes on)."""
        failed = self.tlog.take_failure() if self.tlog is not None else None
        if failed is not None:
            log.error("telemetry log stopped: %s", failed.text)
            self._send_all(self.gcs.on_param_texts([_Text(mavlink.MAV_SEVERITY_ERROR,
                                                          f"Telemetry log stopped: {failed.reason.value}")]))

    def _admitted(self, msg: Any, link: _GcsLink) -> bool:
        """Whether a ground station's packet may go on to the vehicle (companion.mavlink.signing);
        SETUP_SIGNING is handled here and goes no further."""
        mtype = msg.get_type()
        if mtype == "BAD_DATA":  # not a packet: nothing to check, nothing for the vehicle
            return False
        if mtype == "SETUP_SIGNING":
            result = self.signing.setup(msg, link.secure, link.transport.name)
            if result.outcome is not SetupOutcome.NOT_FOR_US:
                log.warning("SETUP_SIGNING on %s: %s", link.transport.name, result.outcome.value)
            if result.outcome in (SetupOutcome.KEY_SET, SetupOutcome.SIGNING_OFF):
                self.gcs.set_frame_overhead(self.signing.frame_overhead_bytes)
                self._send_all(self.gcs.on_param_texts([_Text(*setup_signing_text(result))]))
            return False
        if not self.signing.enabled:
            return True
        return self.signing.admit(msg.get_msgbuf(), msg.get_msgId(), link.secure,
                                  kill=kill_request_of(msg) is not None).admitted

    def _report_signing(self, now: float) -> None:
        """Packets refused by signing, and a signing.json the disk refused: said at most every 10 s."""
        if not self.signing.pending:
            return
        texts = []
        counts = self.signing.report_due(now)
        if counts is not None:
            log.warning("signing: %s", counts)
            texts.append(_Text(*signing_counts_text(counts)))
        failed = self.signing.take_save_failure()
        if failed is not None:
            texts.append(_Text(*signing_not_saved_text(failed)))
        if texts:
            self._send_all(self.gcs.on_param_texts(texts))

    def _send_all(self, outputs: list[Outbound]) -> None:
        if not outputs and not self.signing.enabled:  # most passes: nothing to pack, no timestamp to keep
            return
        self.signing.before_send(self.clock.epoch_s())
        for out in outputs:
            if out.message is None:
                continue
            packet = out.message.pack(self.mav)
            # pack() leaves the sequence number alone (pymavlink's send() counts it): without this
            # every packet went out as seq 0, and a ground station's link-loss figure was nonsense.
            self.mav.seq = (self.mav.seq + 1) % 256
            if self.tlog is not None:
                self.tlog.write_packet(packet, self.clock.epoch_s())
            for link in self.gcs_links:
                key = id(link.transport)
                if out.link == key or (out.link is None and key not in out.skip_links):
                    link.transport.write(packet)

    def _pump_base(self, now: float) -> None:
        data = self.base_link.poll(now)
        if data:
            self.base_transport.write(data)

    def _on_base_port(self, is_open: bool) -> None:
        """The base's serial port failed or came back: say it (the vehicle's failsafe follows from
        the missing BASE_STATUS), and start the reopened port's parser afresh."""
        self._base_port_open = is_open
        self._base_port_absent = False
        if is_open:
            self.base_link.reset_parser()
            log.info("base port %s open", self.config.base_url)
        else:
            log.error("base port %s lost (%s): reopening when it returns", self.config.base_url,
                      self.base_transport.last_error)
        event = BasePortEvent.OPENED if is_open else BasePortEvent.LOST
        self._send_all(self.gcs.on_param_texts([_Text(*base_port_text(event))]))

    def _on_base_status(self, status: BaseStatus, now: float) -> None:
        self.gcs.on_base_status(BaseState(True), status.battery_v,
                                (status.left_current_a, status.right_current_a))

    def _carry_out(self, action: BaseAction, now: float) -> None:
        """Do what the vehicle decided the base must do, and send it at once."""
        if action is BaseAction.NONE:
            return
        if action is BaseAction.KILL:
            self.base_link.neutral()
            self.base_link.request_kill()
        else:
            self.base_link.request_clear_kill()
        self.base_transport.write(self.base_link.send_now(now))

    # ----- the control cycle ----------------------------------------------------------------
    def _control_cycle(self, now: float) -> None:
        self.cycles += 1
        status = self.base_link.status
        connected = self.base_link.connected(now)
        state = self._base_state
        if state is None or status is not self._base_state_status or connected is not state.connected:
            # Built again only when a new BASE_STATUS came or the link's state changed (10 Hz, not 20).
            state = self._base_state = BaseState(
                connected=connected,
                killed=bool(status and status.killed),
                estop_input=bool(status and status.estop_input_active),
                battery_v=status.battery_v if status else math.nan,
                kill_source=status.kill_source_kind if status else BaseKillSource.NONE,
                watchdog_tripped=bool(status and status.watchdog_tripped),
                applied=AuxOutputs.from_mask(status.servo_pwm_us, status.relay_mask)
                if status is not None and status.outputs_reported else None,
                statuses=self.base_link.statuses_received)
            self._base_state_status = status
        self.vehicle.on_base(state, now)
        out = self.vehicle.step(now)
        self.base_link.set_led(status_light(self.vehicle.mode, out.armed, self.vehicle.goal_state))
        self.base_link.set_outputs(out.aux.servo_pwm_us, out.aux.relay_mask)
        duty = (out.command.left, out.command.right)
        mot = self._compass_mot_cycle(now, out.armed, out.base_action is BaseAction.KILL) \
            if self.compass_mot.running else None
        if mot is not None:  # the compass/motor calibration runs the motors, the vehicle disarmed
            duty = mot
        self.base_link.set_motors(int(round(duty[0] * 1000)), int(round(duty[1] * 1000)),
                                  armed=out.armed or mot is not None)
        if self.imu is not None:  # the compass's motor compensation follows the duty commanded
            self.imu.motor_duty = duty
        self._carry_out(out.base_action, now)
        self.gcs.on_motor_outputs(*duty)
        self._send_all(self.gcs.on_vehicle_events(out.events, now))


def _is_preflight_calibration(msg: Any, system_id: int) -> bool:
    return (msg.get_type() == "COMMAND_LONG" and int(msg.command) == mavlink.MAV_CMD_PREFLIGHT_CALIBRATION
            and msg.target_system in (0, system_id))


def _is_mag_cal(msg: Any, system_id: int) -> bool:
    return (msg.get_type() == "COMMAND_LONG" and int(msg.command) in MAG_CAL_COMMANDS
            and msg.target_system in (0, system_id))


def _open_signing(config: RuntimeConfig, state_dir: StateDir, epoch_s: float, system_id: int) -> Signing:
    """The signing state: the config's key file (an unreadable or malformed one is an error: the companion
    does not start unsigned by mistake), else STATE_DIR/signing.key if SETUP_SIGNING wrote one."""
    path = config.signing_key if config.signing_key is not None else state_dir.path / DEFAULT_KEY_FILE
    key = load_key_file(path) if config.signing_key is not None or path.exists() else None
    signing = Signing(key, path, state_dir, epoch_s, system_id=system_id)
    log.info("MAVLink signing %s (key file %s; secure links: %s)", "on" if signing.enabled else "off", path,
             ", ".join(config.secure_gcs) or "none")
    return signing


@dataclass(frozen=True, slots=True)
class _Text:
    severity: int
    text: str


def run_from_config(path: str | os.PathLike[str], time_scale: float = 1.0,
                    sim_clock_path: str | os.PathLike[str] | None = None) -> int:
    """``rover-companion run``; ``sim_clock_path`` (SITL only) runs it on the world's shared clock."""
    config = RuntimeConfig.from_toml(path)
    if sim_clock_path is not None:
        clock: Clock = SharedClock(SharedSimClock(sim_clock_path), speedup=time_scale)
    elif time_scale != 1.0:
        clock = ScaledClock(time_scale)
    else:
        clock = MonotonicClock()
    runtime = Runtime(config, clock=clock)
    runtime.install_signal_handlers()
    log.info("rover-companion running: gcs %s, gps %s, base %s, state %s", config.gcs_urls, config.gps_url,
             config.base_url, config.state_dir)
    runtime.run()
    return 0


__all__ = ["CONTROL_HZ", "DEFAULT_GCS_URL", "Runtime", "RuntimeConfig", "RuntimeLinks", "default_state_dir",
           "run_from_config"]
