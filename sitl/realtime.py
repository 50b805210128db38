"""Real-time SITL: the simulated world and the real companion, as separate processes joined by ptys.

``rover-companion sitl`` runs this. The simulator (this process) steps the world (physics, GPS,
compass, base stand-in) at ``speedup`` times real time and serves three ptys: NMEA from the GPS,
``$HCHDT`` from the compass, and the base's serial line. The companion is started as a child
process, ``rover-companion run`` with a generated config that names those ptys, its real runtime
reading them exactly as it reads /dev/ttyACM0 on the rover. Both sides keep one time: the
companion's clock is the world's simulated time, read from a shared clock file, and the world
waits for a companion that falls behind (``companion.io.simclock``). Ground stations reach the
companion at the given URLs (default ``udpout:127.0.0.1:14550``, where QGroundControl
listens), or, with ``--radio``, through a model of a SiK telemetry radio relayed by this process.

The base on its pty is the Python stand-in (``base="sim"``) or, with ``base="simavr"``, the real
firmware in the simavr harness, stepped in lockstep with the world (every 10 ms world step runs
the AVR to the same simulated time), so it keeps time with the world at any speed-up the CPU
allows: simavr runs the idling ATmega2560 at about 7-10x real time, hence at most ``MAX_SIMAVR_SPEEDUP``.

Ctrl-C or SIGTERM stops the companion (it leaves the base neutral), the world and the relay.

Faults, for the process-level failsafes: ``--truth FILE.csv`` writes the world's ground truth at
10 Hz of simulated time (``sitl.truth``); a companion that exits by itself ends the run, or with
``--restart-companion S`` is started again S simulated seconds later while the world runs on; the
base's pty is reached through a stable name (``STATE_DIR/sitl-base.tty``) that SIGUSR1 unplugs and
SIGUSR2 plugs back in (``sitl.world.PtyLine``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Mapping
from pathlib import Path

from companion.io.simclock import SharedSimClock
from companion.io.transports import open_transport
from companion.mission.plan_files import load_mission
from companion.mission.store import MissionStore
from companion.rt_sched import RealtimeConfig, apply_scheduling
from sitl.base_models import BASE_CHOICES, SimavrBase
from sitl.battery import PackModel
from sitl.gps import DEFAULT_START_UTC, GPS_MODELS
from sitl.radio import RadioLink, parse_radio_spec
from sitl.rtcm_base import QgcRtcmSender, RtcmBase, ecef_of, parse_rtcm_spec
from sitl.rtk import RtkEngine
from sitl.truth import TruthWriter
from sitl.ublox_sim import STANDARD_BAUDS, ublox_for
from sitl.world import PtyLine, RealtimeStats, World, make_pty, run_world_realtime

DEFAULT_HOME = (38.40645, -110.79192)  # MDRS, Utah
MAV_MISSION_TYPE_MISSION = 0
MAX_SPEEDUP = 20.0
WORLD_REPORT_FILE = "sitl-world.json"  # in STATE_DIR, at the end of a run: the world's RealtimeStats
MAX_SIMAVR_SPEEDUP = 5.0  # simavr runs the idling AVR at about 7-10x real time on one core


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def preload_plan(plan: str | os.PathLike[str], state_dir: Path) -> tuple[float, float]:
    """Store a plan's mission as the companion's mission; returns its home."""
    mission = load_mission(plan)
    store = MissionStore(state_dir)
    store.load()
    failed = store.replace(MAV_MISSION_TYPE_MISSION, (mission.home, *mission.items), source=str(plan))
    if failed is not None:  # the companion starts without it, and says why the state directory refuses writes
        print(f"rover-companion sitl: the plan could not be stored ({failed.text})", file=sys.stderr, flush=True)
    return mission.home.lat_deg, mission.home.lon_deg


def stored_home(state_dir: Path) -> tuple[float, float] | None:
    store = MissionStore(state_dir)
    store.load()
    home = store.home
    if home is None or (home.lat_deg == 0.0 and home.lon_deg == 0.0):
        return None
    return home.lat_deg, home.lon_deg


def _realtime_toml(realtime: RealtimeConfig) -> str:
    return "\n[realtime]\n" + "".join(f"{k} = {v!r}\n".replace("'", '"') for k, v in realtime.to_table().items())


def _write_world_report(path: Path, stats: RealtimeStats, speedup: float) -> None:
    """The world's figures for a run: the speed-up it kept, and the time it ran late rather than jump."""
    report = {"speedup": speedup, "sim_s": round(stats.sim_s, 3), "wall_s": round(stats.wall_s, 3),
              "effective_speedup": round(stats.sim_s / stats.wall_s, 3) if stats.wall_s > 0 else None,
              "late_s": round(stats.late_s, 3), "late_passes": stats.late_passes,
              "max_lag_ms": round(stats.max_lag_s * 1000.0, 1), "companion_waits": stats.companion_waits,
              "steps": stats.steps}
    with contextlib.suppress(OSError):
        path.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")


def _toml_list(urls: list[str]) -> str:
    return "[" + ", ".join(f'"{u}"' for u in urls) + "]"


def _signing_toml(signing_key: str | os.PathLike[str] | None, secure_gcs: list[str]) -> str:
    """The companion config's signing entries (companion.runtime.RuntimeConfig)."""
    lines = f'signing_key = "{Path(signing_key).resolve()}"\n' if signing_key is not None else ""
    return lines + (f"secure_gcs = {_toml_list(secure_gcs)}\n" if secure_gcs else "")


def _relay(radio: RadioLink, vehicle_side_url: str, gcs_urls: list[str], stop: threading.Event,
           uplink: deque[bytes] | None = None) -> None:
    """Move bytes between the companion's link and the ground stations through the radio model;
    ``uplink``: more bytes for the vehicle, as from a ground station (the simulated base's corrections)."""
    vehicle = open_transport(vehicle_side_url, name="radio-vehicle")
    gcs = [open_transport(u, name=f"radio-gcs{i}") for i, u in enumerate(gcs_urls)]
    t0 = time.monotonic()
    try:
        while not stop.is_set():
            now = time.monotonic() - t0
            data = vehicle.read()
            if data:
                radio.send("to_gcs", data, now)
            for g in gcs:
                up = g.read()
                if up:
                    radio.send("to_vehicle", up, now)
            while uplink:
                radio.send("to_vehicle", uplink.popleft(), now)
            down = radio.receive("to_gcs", now)
            if down:
                for g in gcs:
                    g.write(down)
            up = radio.receive("to_vehicle", now)  # includes the local radio's RADIO_STATUS reports
            if up:
                vehicle.write(up)
            time.sleep(0.002)
    finally:
        vehicle.close()
        for g in gcs:
            g.close()


def _rtcm_source(world: World, base: RtcmBase, uplink: deque[bytes] | None, url: str | None,
                 stop: threading.Event) -> None:
    """The simulated base's corrections on the world's time, sent as QGC sends them (GPS_RTCM_DATA
    from system 255, component 190): into the radio model's uplink, or to the companion at ``url``."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    sender = QgcRtcmSender(mavlink.MAVLink(None, srcSystem=255, srcComponent=190))
    link = open_transport(url, name="rtcm-source") if url is not None else None
    try:
        while not stop.is_set():
            data = b"".join(sender.pack(frame) for frame in base.poll(world.t_s))
            if data and link is not None:
                link.write(data)
            elif data and uplink is not None:
                uplink.append(data)
            if link is not None:
                link.read()  # the companion's telemetry to this peer: taken and dropped
            stop.wait(0.02)
    finally:
        if link is not None:
            link.close()


def terminate(proc: subprocess.Popen, timeout_s: float) -> None:
    """Stop a child cleanly: SIGTERM, then SIGKILL if it is still there after ``timeout_s``."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def run_sitl(
    plan: str | None = None,
    gcs_urls: list[str] | None = None,
    speedup: float = 1.0,
    seed: int = 0,
    state_dir: str | os.PathLike[str] | None = None,
    radio_spec: str | None = None,
    gps_model: str = "neo6m",
    gps_protocol: str = "nmea",
    ready_file: str | None = None,
    base: str = "sim",
    truth_path: str | os.PathLike[str] | None = None,
    restart_companion_s: float | None = None,
    signing_key: str | os.PathLike[str] | None = None,
    secure_gcs: list[str] | None = None,
    battery_ah: float | None = None,
    gps_dropouts_s: tuple[tuple[float, float], ...] = (),
    rtcm_spec: str | None = None,
    heading: str = "nmea-compass",
    gps_start: str = "by-hand",
    sched: str | None = None,
    physics: str = "drawn",
    imu_cal: str = "fit",
    gps_baud: int | None = None,
    params: Mapping[str, float] | None = None,
    imu_mount: str = "none",
) -> int:
    """Run the world and the companion until Ctrl-C or SIGTERM (or the companion exits).

    ``truth_path``: write the world's ground truth there (``sitl.truth``, 10 Hz of simulated time).
    ``restart_companion_s``: when the companion exits by itself (killed, crashed), start it again
    this many simulated seconds later, as systemd's ``Restart=always`` does on the rover; the world
    runs on meanwhile (None: the run ends with it). ``signing_key``: the companion signs its
    telemetry and takes only signed packets on the ``gcs_urls`` links (companion.mavlink.signing);
    ``secure_gcs``: more ground-station URLs, straight to the companion (not through the radio
    model), marked secure: unsigned packets and SETUP_SIGNING are taken there. ``gps_dropouts_s``:
    (start, end) simulated times at which the receiver loses its fix, besides its model's own. SIGUSR1 unplugs
    the base's serial device and SIGUSR2 plugs it back in (``sitl.world.PtyLine``).
    ``rtcm_spec`` (``--rtcm rate_hz=1,bytes=500``, with ``gps_model`` rtk): a simulated base station's
    RTCM3 corrections go to the companion as GPS_RTCM_DATA, through the radio model with ``radio_spec``
    (beside the telemetry), else on a link of their own; the rtk receiver is RTK fixed only while they
    reach it (``sitl.rtk``), with or without them.
    ``battery_ah``: the base measures a pack of this capacity that the motors drain (``sitl.battery``;
    None: a full pack all along).
    ``heading`` ``mpu9255``: instead of the NMEA compass, the simulated MPU-9255 (``sitl.mpu9255_sim``),
    served to the companion's driver over a Unix socket (``sitl.i2c_socket``), calibrated before the start as
    ``imu_cal`` says (``sitl.imu_calibration``: ``fit``, the product's calibrations on the chip's samples;
    ``known``; ``none``, in the axes AHRS_ORIENTATION in ``params`` names), the results given as parameter
    defaults (stored values win); its earth field is IGRF-14's at home (``FieldModel.at``), and the declination is
    the companion's to find (COMPASS_AUTODEC 1), or given as COMPASS_DEC with COMPASS_AUTODEC 0 in ``params``.
    ``imu_mount``: how the chip's board is fitted (``none``, ``yaw90``, ``roll180``, ...).
    ``gps_start`` ``factory``: the receiver is a u-blox at its factory defaults (``sitl.ublox_sim``: 1 Hz NMEA,
    a NEO-6M, the ZED-F9P for rtk) that the companion configures; ``by-hand`` (default): as ``gps_protocol``
    says, hearing no UBX, and the companion gets GPS_AUTO_CONFIG 0 as a parameter default.
    ``sched`` (``fifo:12``, ``rr:10``): the companion's ``[realtime]`` scheduling (``companion.rt_sched``, gc at
    idle time), and the world's thread in the same class, so that neither waits behind other work; refused, each
    says so and runs on. At the end the world's own figures (its effective speed-up, the time it ran late) go
    to ``STATE_DIR/sitl-world.json``.
    ``physics``: ``drawn`` (this seed's rover, ``sitl.rover_draw``) or ``nominal`` (the old fixed rover).
    ``gps_baud`` (``gps_start`` ``factory`` only): the u-blox's UART baud at power-on instead of its factory
    baud; the companion's port opens at the URL's 9600, and the world follows the baud the companion sets on
    its pty (``sitl.world.pty_baud``): at another baud each end reads garbage (``sitl.uart_wire``).
    ``params``: parameter defaults for the companion (its config's ``[params]``; values stored in the state
    directory win), after the ones the options imply.
    """
    if not gcs_urls or not state_dir:
        # Only for the defaults: companion.runtime brings the estimator's filterpy and scipy, seconds of
        # imports that this process (the world) does not need and that would delay the companion's start.
        from companion.runtime import DEFAULT_GCS_URL, default_state_dir
        gcs_urls = gcs_urls or [DEFAULT_GCS_URL]
        state_dir = state_dir or default_state_dir() / "sitl"
    state = Path(state_dir)
    state.mkdir(parents=True, exist_ok=True)
    radio = None
    if radio_spec:
        radio = RadioLink.from_config(parse_radio_spec(radio_spec), seed=seed)
    if base not in BASE_CHOICES:
        raise ValueError(f"unknown base {base!r}: choose one of {', '.join(BASE_CHOICES)}")
    max_speedup = MAX_SIMAVR_SPEEDUP if base == "simavr" else MAX_SPEEDUP
    if not (0.0 < speedup <= max_speedup):
        raise ValueError(f"--speedup must be in (0, {max_speedup:g}] with --base {base}: {speedup}")
    if battery_ah is not None and not battery_ah > 0.0:
        raise ValueError(f"--battery-ah must be a positive capacity in ampere-hours: {battery_ah}")
    realtime = RealtimeConfig.parse(sched) if sched else None
    if restart_companion_s is not None and not restart_companion_s >= 0.0:
        raise ValueError(f"--restart-companion must be a number of seconds, 0 or more: {restart_companion_s}")
    if signing_key is not None:
        from companion.mavlink.signing import load_key_file

        load_key_file(signing_key)  # a bad key file is said here, before anything starts
    if plan:
        home = preload_plan(plan, state)
    else:
        home = stored_home(state) or DEFAULT_HOME
    if realtime is not None:  # before any thread starts: all of this process's threads in the class (the GIL)
        print(f"rover-companion sitl: world {apply_scheduling(realtime).log_line()}", file=sys.stderr, flush=True)
    rng = random.Random(f"sitl-start-{seed}")
    # Started from this thread, which outlives the world's: the harness ends with its thread.
    firmware = SimavrBase() if base == "simavr" else None
    gps_spec = dataclasses.replace(GPS_MODELS[gps_model], scheduled_dropouts_s=tuple(gps_dropouts_s))
    rtcm = parse_rtcm_spec(rtcm_spec) if rtcm_spec else None
    if rtcm is not None and gps_model != "rtk":
        raise ValueError("--rtcm needs --gps rtk (the simulated ZED-F9P): the other receivers take no corrections")
    ublox = ublox_for(gps_model, gps_start)
    if gps_baud is not None:
        if ublox is None:
            raise ValueError("--gps-baud needs --gps-start factory (a receiver set up by hand has no baud modelled)")
        if gps_baud not in STANDARD_BAUDS:
            raise ValueError(f"--gps-baud must be one of {', '.join(map(str, sorted(STANDARD_BAUDS)))}: {gps_baud}")
        ublox = dataclasses.replace(ublox, factory_baud=gps_baud)
    world = World(home[0], home[1], seed=seed, gps_model=gps_spec, gps_protocol=gps_protocol,
                  gps_ublox=ublox, gps_factory_start=ublox is not None,
                  rtk=RtkEngine(seed) if gps_model == "rtk" else None,
                  start_heading_deg=rng.uniform(0.0, 360.0),
                  base=firmware, battery=PackModel(battery_ah) if battery_ah is not None else None,
                  physics=physics)
    gps_fd, gps_path = make_pty()
    compass_fd, compass_path = make_pty()
    imu_server = None
    # A receiver set up by hand (its rate, the protocol chosen) hears no UBX: as its owner would, the companion
    # leaves it alone (GPS_AUTO_CONFIG 0). A u-blox at factory defaults is configured (sitl.ublox_sim answers).
    companion_params: dict[str, float] = {} if ublox is not None else {"GPS_AUTO_CONFIG": 0}
    if heading == "mpu9255":
        from companion.nav.board_orientation import Rotation
        from sitl.i2c_socket import I2CSocketServer
        from sitl.imu_calibration import imu_cal_params
        from sitl.mpu9255_sim import FieldModel, SimMpu9255

        world.imu = SimMpu9255(seed, start_heading_deg=world.heading_deg, field=FieldModel.at(home[0], home[1]),
                               mount=Rotation.from_label(imu_mount))
        imu_server = I2CSocketServer(world.imu, state.resolve() / "sitl-imu.sock", lock=world.imu.lock).start()
        user = dict(params or {})
        calibration, _fit = imu_cal_params(  # before the mission, as a user does
            world.imu, seed, imu_cal, told=Rotation(int(user.get("AHRS_ORIENTATION", 0))),
            autodec=user.get("COMPASS_AUTODEC", 1) != 0)
        companion_params.update(calibration)
    elif heading != "nmea-compass":
        raise ValueError(f"unknown heading source {heading!r}: nmea-compass or mpu9255")
    companion_params.update(params or {})
    # The base under a stable name, so that it can be unplugged and come back as /dev/ttyACM0 does.
    base_line = PtyLine(state.resolve() / "sitl-base.tty")
    truth = TruthWriter(truth_path) if truth_path else None

    companion_gcs = gcs_urls
    relay_thread = None
    stop = threading.Event()
    if radio is not None:
        port = _free_udp_port()
        companion_gcs = [f"udpout:127.0.0.1:{port}"]
        relay_thread = threading.Thread(target=_relay, args=(radio, f"udpin:127.0.0.1:{port}", gcs_urls, stop),
                                        daemon=True)
    companion_gcs = companion_gcs + [u for u in secure_gcs or [] if u not in companion_gcs]
    rtcm_thread = None
    if rtcm is not None:
        station = RtcmBase(seed, rtcm, ecef_m=ecef_of(*home), start_utc=DEFAULT_START_UTC)
        uplink: deque[bytes] | None = None
        rtcm_url = None
        if relay_thread is not None:
            uplink = deque()
            relay_thread = threading.Thread(target=_relay, args=(radio, f"udpin:127.0.0.1:{port}", gcs_urls, stop,
                                                                 uplink), daemon=True)
        else:
            rtcm_port = _free_udp_port()
            companion_gcs = companion_gcs + [f"udpin:127.0.0.1:{rtcm_port}"]
            rtcm_url = f"udpout:127.0.0.1:{rtcm_port}"
        rtcm_thread = threading.Thread(target=_rtcm_source, args=(world, station, uplink, rtcm_url, stop),
                                       daemon=True)
    config = state / "sitl-companion.toml"
    config.write_text(
        "# Written by rover-companion sitl for its companion process.\n"
        f"gcs = {_toml_list(companion_gcs)}\n"
        f'gps = "{gps_path}:9600"\n'
        + (f'compass = "{compass_path}:9600"\n' if imu_server is None else f'imu = "i2c:{imu_server.path}:0x68"\n')
        + f'base = "{base_line.link}:115200"\n'
        f'state_dir = "{state}"\n'
        + _signing_toml(signing_key, secure_gcs or [])
        + (_realtime_toml(realtime) if realtime is not None else "")
        + "\n[params]\n" + "".join(f"{k} = {v!r}\n" for k, v in companion_params.items()),
        encoding="utf-8",
    )
    # One clock for both processes, so neither can leave the other behind (companion.io.simclock).
    shared_clock = SharedSimClock(state / "sitl-clock.bin", create=True)
    cmd = [sys.executable, "-m", "companion.cli", "run", "--config", str(config), "--time-scale", str(speedup),
           "--sim-clock", str(shared_clock.path)]
    companion = subprocess.Popen(cmd)
    if relay_thread is not None:
        relay_thread.start()
    if rtcm_thread is not None:
        rtcm_thread.start()

    def _stop(*_: object) -> None:
        stop.set()

    old = {sig: signal.signal(sig, _stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    old[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, lambda *_: base_line.unplug())
    old[signal.SIGUSR2] = signal.signal(signal.SIGUSR2, lambda *_: base_line.plug())
    base_text = "firmware in simavr" if firmware is not None else "Python stand-in"
    print(f"rover-companion sitl: GPS {gps_path}, compass {compass_path}, base {base_line.link} ({base_text}); "
          f"ground stations {', '.join(gcs_urls)}{' via a radio model' if radio else ''}; speed-up {speedup:g}; "
          f"state in {state}", flush=True)
    if ready_file:
        Path(ready_file).write_text("ready\n", encoding="utf-8")
    world_failed: list[BaseException] = []

    def _run_world() -> None:
        try:
            stats = run_world_realtime(world, gps_fd, compass_fd, base_line, speedup, stop,
                                       shared_clock=shared_clock, on_step=truth)
            _write_world_report(state / WORLD_REPORT_FILE, stats, speedup)
        except BaseException as exc:  # the harness died, say: end the run, and say why
            world_failed.append(exc)
            print(f"rover-companion sitl: the simulator failed: {exc}", file=sys.stderr, flush=True)
        finally:
            stop.set()

    if truth is not None:
        truth(world)  # the row at time 0
    world_thread = threading.Thread(target=_run_world, daemon=True)
    world_thread.start()
    exited_at_s: float | None = None  # simulated time the companion exited, while it is to be restarted
    plugged = base_line.plugged
    try:
        while not stop.is_set():
            if exited_at_s is None and companion.poll() is not None:
                print(f"rover-companion sitl: the companion exited with status {companion.returncode} "
                      f"at {world.t_s:.2f} s simulated", file=sys.stderr, flush=True)
                if restart_companion_s is None:
                    stop.set()
                    break
                shared_clock.detach_companion()  # the world goes on without it, as the rover's base does
                exited_at_s = world.t_s
            if exited_at_s is not None and world.t_s >= exited_at_s + restart_companion_s:
                print(f"rover-companion sitl: restarting the companion at {world.t_s:.2f} s simulated",
                      file=sys.stderr, flush=True)
                companion = subprocess.Popen(cmd)
                exited_at_s = None
            if base_line.plugged != plugged:
                plugged = base_line.plugged
                print(f"rover-companion sitl: base {'plugged back in' if plugged else 'unplugged'} at "
                      f"{world.t_s:.2f} s simulated", file=sys.stderr, flush=True)
            stop.wait(0.05)
    finally:
        stop.set()
        terminate(companion, 5.0)
        world_thread.join(timeout=5.0)
        if relay_thread is not None:
            relay_thread.join(timeout=5.0)
        if rtcm_thread is not None:
            rtcm_thread.join(timeout=5.0)
        if imu_server is not None:
            imu_server.close()
        for fd in (gps_fd, compass_fd):
            with contextlib.suppress(OSError):
                os.close(fd)
        base_line.close()
        if truth is not None:
            truth.close()
        if firmware is not None:
            firmware.close()
        for sig, handler in old.items():
            signal.signal(sig, handler)
    return 0 if companion.returncode in (0, -signal.SIGTERM) and not world_failed else 1
