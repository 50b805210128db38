"""The ``rover-companion`` command line: sim, bench (nav, corners, link, kill, soak, fuzz), demo, run, sitl, plot.

Each command is a thin shell over a library function; errors a user can cause (a bad mission
file, an unknown option) end with a one-line message and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from importlib import metadata, resources
from importlib.util import find_spec
from pathlib import Path

from companion.mission.plan_files import load_mission
from companion.mission.validate import MissionError
from companion.tlog_plot import add_plot_arguments

GPS_CHOICES = ("neo6m", "neo6m-sbas", "rtk", "perfect")
GPS_STARTS = ("by-hand", "factory")  # the simulated receiver set up by hand, or a u-blox at factory defaults
#: sitl.lockstep.FOLLOWERS (not imported here: ``run`` on the Pi needs no simulator)
FOLLOWER_CHOICES = ("companion", "paper", "pure-pursuit", "l1", "oracle")
#: Commands that need the [sim] extra (the simulator, benches and plots); `run` needs only the plain install.
SIM_COMMANDS = frozenset({"sim", "sitl", "bench", "demo", "plot"})
SIM_EXTRA_HINT = "pip install 'rover-companion[sim]'"


def missing_sim_requirements() -> list[str]:
    """Distributions of the [sim] extra that are not installed; empty when it is.

    Read from the installed package's metadata, so the extra's list in pyproject.toml is the one
    source; run from a source tree without metadata, it checks matplotlib alone.
    """
    try:
        requirements = metadata.requires("rover-companion") or []
    except metadata.PackageNotFoundError:
        return [] if find_spec("matplotlib") is not None else ["matplotlib"]
    missing = []
    for requirement in requirements:
        if not re.search(r"""extra\s*==\s*["']sim["']""", requirement):
            continue
        name = re.match(r"[A-Za-z0-9][A-Za-z0-9._-]*", requirement.strip())
        if name is None:
            continue
        try:
            metadata.distribution(name.group(0))
        except metadata.PackageNotFoundError:
            missing.append(name.group(0))
    return missing


def bundled_course(name: str) -> Path:
    """Path of a course shipped in the package (companion/data/courses)."""
    path = Path(str(resources.files("companion.data") / "courses" / name))
    if not path.exists():
        raise FileNotFoundError(f"no bundled course named {name}")
    return path


def bundled_courses() -> list[Path]:
    return sorted(Path(str(resources.files("companion.data") / "courses")).glob("*.plan"))


def write_json_atomic(path: str | Path, data: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=2, allow_nan=True)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _summary_line(report: dict) -> str:
    reached = "reached the last waypoint" if report["reached"] else \
        f"DID NOT reach the last waypoint ({report['end_reason']}, {report['mode_at_end']})"
    return (
        f"{report['follower']:>9}: {reached} in {report['sim_time_s']:.0f} s simulated "
        f"({report['sim_s_per_wall_s']}x real time); stop error {report['final_stop_error_m']:.2f} m "
        f"(own estimate {report['control_stop_error_m']:.2f} m); cross-track RMS {report['xtrack_rms_m']:.2f} m "
        f"true, {report['control_xtrack_rms_m']:.2f} m on its own estimate; GPS CEP {report['gps_cep_m']:.2f} m"
    )


def parse_param_assignment(text: str) -> tuple[str, float]:
    """``NAME=VALUE`` of ``sim --param``, as (NAME, value); the value is checked when the run starts."""
    name, sep, value = text.partition("=")
    if not sep or not name.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=VALUE, e.g. FENCE_ENABLE=1")
    try:
        return name.strip().upper(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: {value!r} is not a number") from None


def parse_dropout(text: str) -> tuple[float, float]:
    """``START:END`` of ``sitl --gps-dropout``, in simulated seconds."""
    start, sep, end = text.partition(":")
    try:
        interval = float(start), float(end)
    except ValueError:
        interval = (-1.0, -1.0)
    if not sep or not 0.0 <= interval[0] < interval[1]:
        raise argparse.ArgumentTypeError(f"{text!r}: expected START:END in seconds, 0 <= START < END, e.g. 60:70")
    return interval


def _rtk_sim_kwargs(args: argparse.Namespace) -> dict:
    """``--rtcm``, ``--radio`` and ``--qgc-streams`` of ``sim`` and ``bench nav`` as ``run_sim`` arguments."""
    from sitl.radio import parse_radio_spec
    from sitl.rtcm_base import parse_rtcm_spec

    return {"rtcm": parse_rtcm_spec(args.rtcm), "radio": parse_radio_spec(args.radio) if args.radio else None,
            "qgc_streams": args.qgc_streams, "physics": args.physics}


PHYSICS_HELP = ("the simulated rover: drawn (default: each seed's own rover, its top speed, motor lag, sides, "
                "wheels, slip, rolling load and receiver latency drawn from docs/simulator.md's ranges) or nominal "
                "(the old fixed rover, exactly as the companion's defaults assume it)")


def _add_physics_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--physics", choices=("drawn", "nominal"), default="drawn", help=PHYSICS_HELP)


def _add_imu_cal_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--imu-cal", choices=("fit", "known", "none"), default="fit",
                   help="with --heading mpu9255, the IMU's calibration before the mission: fit (default: the "
                        "companion's six-position accelerometer and onboard compass calibrations run on the "
                        "simulated chip's samples, as a user runs them from QGC), known (the values that undo the "
                        "chip's errors exactly) or none")


def _add_imu_mount_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--imu-mount", default="none", type=_imu_mount, metavar="none|yaw90|roll180|...",
                   help="with --heading mpu9255, how the simulated chip's board is fitted on the rover: an "
                        "AHRS_ORIENTATION label (yaw90: its arrow to the right, roll180: upside down, pitch180, "
                        "roll180yaw90, ...; default none); tell the companion with --param AHRS_ORIENTATION=N")


def _imu_mount(text: str) -> str:
    from companion.nav.board_orientation import Rotation

    try:
        return Rotation.from_label(text).label.lower()
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _add_rtk_sim_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rtcm", default="on", metavar="off|on|rate_hz=R,bytes=B",
                   help="with --gps rtk: the simulated base's corrections, sent as QGC sends GPS_RTCM_DATA "
                        "(default on: 1 Hz, about 500 B/s); off: none, the receiver degrades to float, then 3D")
    p.add_argument("--radio", metavar="baud=57600,latency_ms=L,loss=P",
                   help="the ground-station link through the SiK radio model (default: direct)")
    p.add_argument("--qgc-streams", action="store_true",
                   help="the ground station asks for QGC's telemetry streams (default: none)")
    _add_physics_arg(p)


def cmd_sim(args: argparse.Namespace) -> int:
    from companion.mission.plan_zones import load_plan_zones
    from sitl.lockstep import run_sim

    mission = load_mission(args.plan)
    zones = load_plan_zones(args.plan)
    try:
        result = run_sim(mission, zones=zones, seed=args.seed, follower=args.follower, gps_model=args.gps,
                         plan_name=Path(args.plan).stem, base=args.base, param_values=dict(args.param or []),
                         **_rtk_sim_kwargs(args),
                         max_time_s=args.max_time, heading=args.heading, gps_start=args.gps_start,
                         imu_cal=args.imu_cal, imu_mount=args.imu_mount)
    except RuntimeError as exc:  # --base simavr: no AVR toolchain, or the firmware build failed
        print(f"rover-companion: error: {exc}", file=sys.stderr)
        return 2
    write_json_atomic(args.report, result.report)
    if args.plot:
        from sitl.plot import plot_run

        plot_run(result, args.plot)
    print(_summary_line(result.report))
    stats = result.report.get("base_stats")
    if stats:
        print(f"{'base':>9}: {args.base}, {stats['commands_sent']} motor commands sent, "
              f"{stats['statuses_received']} statuses received, watchdog trips {stats.get('watchdog_trips')}, "
              f"killed {stats.get('killed')}, rejected commands {stats.get('rejected_cmds')}")
    return 0


def cmd_bench_nav(args: argparse.Namespace) -> int:
    from sitl.bench import format_table, print_progress, run_bench
    from sitl.lockstep import FOLLOWERS

    plans = args.plan or [str(p) for p in bundled_courses()]
    followers = args.follower or FOLLOWERS
    if args.heading:  # heading sources side by side (our follower)
        from sitl.heading_bench import format_heading_table, run_heading_bench

        result = run_heading_bench(plans, args.seeds, headings=args.heading, gps_model=args.gps,
                                   workers=args.workers, progress=None if args.quiet else print_progress,
                                   param_values=dict(args.param or []), physics=args.physics,
                                   imu_cal=args.imu_cal)
        write_json_atomic(args.json, result)
        print(format_heading_table(result))
        return 0
    result = run_bench(plans, args.seeds, gps_model=args.gps, followers=followers, workers=args.workers,
                       progress=None if args.quiet else print_progress, param_values=dict(args.param or []),
                       sim_kwargs=_rtk_sim_kwargs(args))
    write_json_atomic(args.json, result)
    print(format_table(result, followers))
    from sitl.rtk_bench import format_rtk_lines

    rtk_lines = format_rtk_lines(result, list(followers))
    if rtk_lines:
        print(rtk_lines)
    return 0


def cmd_bench_zones(args: argparse.Namespace) -> int:
    from sitl.bench import print_progress
    from sitl.zone_bench import SETUPS, format_table, run_zone_bench, zone_courses

    plans = args.plan or [str(p) for p in zone_courses()]
    result = run_zone_bench(plans, args.seeds, setups=args.setup or list(SETUPS), margin_m=args.margin,
                            workers=args.workers, progress=None if args.quiet else print_progress,
                            physics=args.physics)
    write_json_atomic(args.json, result)
    print(format_table(result))
    return 0


def cmd_bench_corners(args: argparse.Namespace) -> int:
    from sitl.corner_bench import format_corner_table, run_corner_bench

    plans = args.plan or [str(p) for p in bundled_courses()]

    def progress(done: int, total: int) -> None:
        sys.stderr.write(f"\r[{done:>4}/{total}]" + ("\n" if done == total else ""))

    result = run_corner_bench(plans, args.seeds, gps_models=args.gps or ("neo6m", "rtk"),
                              pivot_angles_deg=args.pivot_angle or (60.0, 0.0), workers=args.workers,
                              progress=None if args.quiet else progress, param_values=dict(args.param or []),
                              physics=args.physics)
    write_json_atomic(args.json, result)
    print(format_corner_table(result))
    return 0


def cmd_bench_loiter(args: argparse.Namespace) -> int:
    from sitl.loiter_bench import format_loiter_table, run_loiter_bench

    def progress(done: int, total: int) -> None:
        sys.stderr.write(f"\r[{done:>4}/{total}]" + ("\n" if done == total else ""))

    result = run_loiter_bench(args.seeds, wait_s=args.wait, push_m=args.push, gps_model=args.gps,
                              first_seed=args.first_seed, progress=None if args.quiet else progress)
    write_json_atomic(args.json, result)
    print(format_loiter_table(result))
    return 0


def cmd_bench_link(args: argparse.Namespace) -> int:
    from sitl.link_bench import run_link_bench, summary_line

    try:
        report = run_link_bench(args.items, baud=args.baud, latency_ms=args.latency_ms, loss=args.loss,
                                seed=args.seed)
    except RuntimeError as exc:  # the SITL never answered (it failed to start, say)
        print(f"rover-companion: error: {exc}", file=sys.stderr)
        return 1
    write_json_atomic(args.json, report)
    print(summary_line(report))
    return 0


def cmd_bench_kill(args: argparse.Namespace) -> int:
    from sitl.kill_bench import run_kill_bench, summary_line

    mission = load_mission(args.plan or bundled_course("purbachal_square.plan"))
    progress = None if args.quiet else (lambda line: print(line, file=sys.stderr))
    try:
        report = run_kill_bench(mission, kills=args.kills, lossy_kills=args.lossy_kills, seed=args.seed,
                                base=args.base, progress=progress, state_writes=args.state_writes)
    except RuntimeError as exc:  # no AVR toolchain, a failed firmware build, or a rover that never started
        print(f"rover-companion: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        write_json_atomic(args.json, report)
    print(json.dumps(report, indent=2))
    print(summary_line(report), file=sys.stderr)
    return 0


def cmd_bench_fuzz(args: argparse.Namespace) -> int:
    from sitl.fuzz_run import main as fuzz_main

    return fuzz_main(["--port", args.port, "--frames", str(args.frames), "--seed", str(args.seed)])


def cmd_bench_soak(args: argparse.Namespace) -> int:
    from sitl.soak import run_soak

    plan = args.plan or bundled_course("purbachal_square.plan")
    progress = None if args.quiet else (lambda line: print(line, file=sys.stderr))
    try:
        report = run_soak(plan, which=args.run, sim_s=args.hours * 3600.0, speedup=args.speedup, seed=args.seed,
                          radio_spec=args.radio, sample_s=args.sample_s,
                          warmup_s=args.warmup_s, trace=not args.no_trace, companion_nice=args.companion_nice,
                          sched=args.sched, progress=progress)
    except RuntimeError as exc:  # the SITL did not start, or stopped during the soak
        print(f"rover-companion: error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        write_json_atomic(args.json, report)
    print(json.dumps(report, indent=2))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from sitl.bench import run_bench
    from sitl.lockstep import run_sim
    from sitl.plot import plot_run

    plan = bundled_course("mdrs_urc.plan")
    out = Path(args.output)
    mission = load_mission(plan)
    print(f"Driving the URC-style course at MDRS, Utah ({plan.name}) in the lockstep simulator: the rover's own "
          f"program (upload, arm, AUTO), a simulated u-blox NEO-6M GPS, {args.seeds} seeds per follower.")
    pooled = run_bench([plan], args.seeds, gps_model="neo6m", workers=args.workers)
    write_json_atomic(out / "pooled.json", pooled)
    print(f"\nPooled over seeds 0-{args.seeds - 1} (median; the take-away):")
    print(f"{'':>10}{'reached':>9}{'true stop':>11}{'own-estimate stop':>19}{'true xtrack RMS':>17}"
          f"{'own xtrack RMS':>16}")
    for follower in ("companion", "paper", "oracle"):
        s = pooled[follower]
        print(f"{follower:>10}{s['reached']:>5}/{s['runs']:<3}{s['final_stop_error_m']['median']:>9.2f} m"
              f"{s['control_stop_error_m']['median']:>17.2f} m{s['xtrack_rms_m']['median']:>15.2f} m"
              f"{s['control_xtrack_rms_m']['median']:>14.2f} m")
    for follower in ("companion", "paper", "oracle"):
        ends = ", ".join(f"{n} {reason}" for reason, n in pooled["end_reasons"][follower].items())
        print(f"{follower:>10}: runs ended {ends}")
    print("Stop errors are pooled over the runs that completed. The simulated NEO-6M drops out for 2-10 s about\n"
          "once in ten minutes, as under trees: the rover rides each dropout through on its estimate (the motors'\n"
          "speed along the compass, for up to FS_DR_TIMEOUT, 12 s) and drives on; a longer outage holds it until\n"
          "the GPS is back, and then the mission resumes by itself (FS_GPS_RESUME 1).")
    print("The true stop error of a NEO-6M rover is mostly the receiver's slowly drifting bias when it stops;\n"
          "'own estimate' is how close each stopped to where it believed the waypoint was (what the controller\n"
          "controls), and the oracle (perfect GPS and compass) is what the controller does on the physics alone.\n"
          "One seed alone can say the opposite of the pooled figures: all 5 courses x 25 seeds are in\n"
          "`rover-companion bench nav` and docs/benchmarks.md.")
    print(f"\nSeed {args.seed}, for the plots:")
    for follower in ("companion", "paper", "oracle"):
        result = run_sim(mission, seed=args.seed, follower=follower, gps_model="neo6m", plan_name=plan.stem)
        stem = "report" if follower == "companion" else f"{follower}-report"
        write_json_atomic(out / f"{stem}.json", result.report)
        plot_run(result, out / f"{stem.replace('report', 'track')}.png")
        print(_summary_line(result.report))
    print(f"Reports and plots are in {out}/ (pooled.json; report.json, track.png; paper-report.json, "
          "paper-track.png; oracle-report.json, oracle-track.png)")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    import logging

    from companion.runtime import run_from_config

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return run_from_config(args.config, time_scale=args.time_scale, sim_clock_path=args.sim_clock)


def cmd_sitl(args: argparse.Namespace) -> int:
    from sitl.realtime import run_sitl

    try:
        return run_sitl(plan=args.plan, gcs_urls=args.gcs, speedup=args.speedup, seed=args.seed,
                        state_dir=args.state_dir, radio_spec=args.radio, gps_model=args.gps,
                        gps_protocol=args.gps_protocol, ready_file=args.ready_file, base=args.base,
                        truth_path=args.truth, restart_companion_s=args.restart_companion,
                        signing_key=args.signing_key, secure_gcs=args.secure_gcs,
                        battery_ah=args.battery_ah,
                        gps_dropouts_s=tuple(args.gps_dropout or ()), rtcm_spec=args.rtcm,
                        heading=args.heading, gps_start=args.gps_start, sched=args.sched,
                        physics=args.physics, imu_cal=args.imu_cal, gps_baud=args.gps_baud,
                        params=dict(args.param or []), imu_mount=args.imu_mount)
    except RuntimeError as exc:  # --base simavr: no AVR toolchain, or the firmware build failed
        print(f"rover-companion: error: {exc}", file=sys.stderr)
        return 2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rover-companion", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("sim", help="drive a mission in the lockstep simulator and score it")
    sim.add_argument("--plan", required=True, help="QGroundControl .plan or QGC WPL 110 file")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--follower", choices=FOLLOWER_CHOICES, default="companion",
                     help="ours, the paper's method, PX4's pure pursuit, ArduPilot's L1, or ours with perfect sensors")
    sim.add_argument("--gps", choices=GPS_CHOICES, default="neo6m")
    sim.add_argument("--heading", choices=("nmea-compass", "mpu9255"), default="nmea-compass",
                     help="the heading source: an NMEA compass ($HCHDT), or the MPU-9255 on I2C read by the "
                          "companion's driver and AHRS (calibrated as --imu-cal says)")
    _add_imu_cal_arg(sim)
    _add_imu_mount_arg(sim)
    sim.add_argument("--gps-start", choices=GPS_STARTS, default="by-hand",
                     help="the simulated receiver: set up by hand (5 Hz NMEA; it hears no UBX and the companion gets "
                          "GPS_AUTO_CONFIG 0), or a u-blox at its factory defaults (1 Hz NMEA: a NEO-6M, the ZED-F9P "
                          "for rtk) that the companion configures at start")
    sim.add_argument("--report", required=True, help="where to write the JSON report")
    sim.add_argument("--plot", help="where to write a PNG of the track and cross-track error")
    sim.add_argument("--base", choices=("sim", "simavr"), default="sim",
                     help="sim: the firmware's logic ported to Python (default); simavr: the real firmware in simavr "
                          "(about 7-8x real time)")
    sim.add_argument("--param", action="append", type=parse_param_assignment, metavar="NAME=VALUE",
                     help="set a vehicle parameter, as on the rover (repeatable), e.g. --param FENCE_ENABLE=1")
    _add_rtk_sim_args(sim)
    sim.add_argument("--max-time", type=float, default=None,
                     help="simulated seconds before the run is stopped (default: 300 s + the path at 0.15 m/s)")
    sim.set_defaults(func=cmd_sim)

    bench = sub.add_parser("bench", help="benchmarks")
    bench_sub = bench.add_subparsers(dest="bench", required=True)
    nav = bench_sub.add_parser("nav", help="companion vs paper, PX4 pure pursuit, ArduPilot L1 and oracle on the "
                                           "same seeds")
    nav.add_argument("--plan", action="append", help="plan file (repeatable); default: every bundled course")
    nav.add_argument("--seeds", type=int, default=25)
    _add_rtk_sim_args(nav)
    nav.add_argument("--gps", choices=GPS_CHOICES, default="neo6m")
    nav.add_argument("--follower", action="append", choices=FOLLOWER_CHOICES,
                     help="follower to run (repeatable); default: all five")
    nav.add_argument("--json", required=True, help="where to write the pooled JSON result")
    nav.add_argument("--workers", type=int, default=None, help="parallel runs (default: one per core)")
    nav.add_argument("--quiet", action="store_true", help="no progress line")
    nav.add_argument("--param", action="append", type=parse_param_assignment, metavar="NAME=VALUE",
                     help="set a vehicle parameter for every run (repeatable)")
    nav.add_argument("--heading", action="append", choices=("nmea-compass", "mpu9255"),
                     help="compare heading sources instead of followers (repeatable: --heading nmea-compass "
                          "--heading mpu9255): our follower on the same seeds with each")
    _add_imu_cal_arg(nav)
    nav.set_defaults(func=cmd_bench_nav)
    corners = bench_sub.add_parser("corners", help="corners as a step (CORNER_TYPE 0) vs planned arcs (1), "
                                                   "same seeds, NEO-6M and RTK")
    corners.add_argument("--plan", action="append", help="plan file (repeatable); default: every bundled course")
    corners.add_argument("--seeds", type=int, default=10)
    corners.add_argument("--gps", action="append", choices=GPS_CHOICES,
                         help="receiver model (repeatable); default: neo6m and rtk")
    corners.add_argument("--pivot-angle", action="append", type=float, metavar="DEG",
                         help="WP_PIVOT_ANGLE for the runs (repeatable); default: 60 (the default) and 0 (no pivots)")
    corners.add_argument("--json", required=True, help="where to write the pooled JSON result")
    corners.add_argument("--workers", type=int, default=None, help="parallel runs (default: one per core)")
    corners.add_argument("--quiet", action="store_true", help="no progress line")
    corners.add_argument("--param", action="append", type=parse_param_assignment, metavar="NAME=VALUE",
                         help="set a vehicle parameter for every run (repeatable)")
    _add_physics_arg(corners)
    corners.set_defaults(func=cmd_bench_corners)
    zones = bench_sub.add_parser("zones", help="planning around zones (OA_TYPE 2): RTK and NEO-6M beside the straight "
                                               "legs, on the bundled zone courses")
    zones.add_argument("--plan", action="append", help="a plan with a geoFence (repeatable; default: the bundled "
                                                       "zone courses)")
    zones.add_argument("--seeds", type=int, default=8)
    zones.add_argument("--setup", action="append", choices=("rtk", "neo6m", "straight"),
                       help="which set-ups to run (repeatable; default all three)")
    zones.add_argument("--margin", type=float, default=5.0, help="OA_MARGIN_MAX for every run (default 5 m)")
    zones.add_argument("--workers", type=int, default=None)
    zones.add_argument("--json", default="bench-zones.json")
    zones.add_argument("--quiet", action="store_true")
    _add_physics_arg(zones)
    zones.set_defaults(func=cmd_bench_zones)
    loiter = bench_sub.add_parser("loiter", help="position keeping while waiting at a goal (LOIT_WAITS 1) against "
                                                 "standing still (0) and keeping to the estimate itself "
                                                 "(LOIT_DR_TAU 0), undisturbed and pushed, same seeds")
    loiter.add_argument("--seeds", type=int, default=10)
    loiter.add_argument("--first-seed", type=int, default=0)
    loiter.add_argument("--gps", choices=GPS_CHOICES, default="neo6m")
    loiter.add_argument("--wait", type=float, default=60.0, help="the NAV_LOITER_TIME, s (default 60)")
    loiter.add_argument("--push", type=float, default=4.0, help="how far the rover is pushed, m (default 4)")
    loiter.add_argument("--json", required=True, help="where to write the JSON result")
    loiter.add_argument("--quiet", action="store_true", help="no progress line")
    loiter.set_defaults(func=cmd_bench_loiter)
    link = bench_sub.add_parser("link", help="QGC-style mission upload and download through the SiK radio model")
    link.add_argument("--items", type=int, required=True, help="mission items to transfer (seq 0 is home)")
    link.add_argument("--baud", type=int, default=57600, help="radio serial and air rate, bits per second")
    link.add_argument("--latency-ms", type=float, default=40.0,
                      help="one-way radio latency in ms (default 40: a SiK pair's TDM slots at 57600)")
    link.add_argument("--loss", type=float, default=0.0, help="air frame loss probability per direction (0..1)")
    link.add_argument("--seed", type=int, default=0, help="seed of the radio's losses and the simulator")
    link.add_argument("--json", required=True, help="where to write the JSON report")
    link.set_defaults(func=cmd_bench_link)
    kill = bench_sub.add_parser("kill", help="kill switch latency at the firmware's PWM registers (prints JSON)")
    kill.add_argument("--kills", type=int, default=200, help="kills on the direct link (default 200)")
    kill.add_argument("--lossy-kills", type=int, default=40,
                      help="kills through the radio model, 57600 baud, 40 ms, 30%% loss each way (default 40)")
    kill.add_argument("--seed", type=int, default=1, help="seed of the kill moments, the variants and the radio")
    kill.add_argument("--plan", help="the mission the rover drives between kills (default: purbachal_square)")
    kill.add_argument("--base", choices=("simavr", "sim"), default="simavr",
                      help="simavr: the firmware (the figures); sim: the stand-in, a quick check of the behaviour")
    kill.add_argument("--state-writes", choices=("thread", "inline"), default="thread",
                      help="thread: state files written off the loop, as on the rover (default); inline: in the "
                           "pass that saves them (the behaviour before, for comparison)")
    kill.add_argument("--json", help="also write the report here")
    kill.add_argument("--quiet", action="store_true", help="no progress lines")
    kill.set_defaults(func=cmd_bench_kill)
    soak = bench_sub.add_parser("soak", help="a mission looped for simulated hours, two GCS, a lossy radio: memory "
                                             "and control-loop timing (prints JSON)")
    soak.add_argument("--hours", type=float, default=1.0, help="simulated hours per run (default 1)")
    soak.add_argument("--run", choices=("lockstep", "sitl", "both"), default="both",
                      help="lockstep: memory, fast; sitl: the companion process at --speedup, its scheduling "
                           "(default both)")
    soak.add_argument("--speedup", type=float, default=10.0, help="the SITL run's speed-up (default 10)")
    soak.add_argument("--seed", type=int, default=5)
    soak.add_argument("--plan", help="the mission looped (default: purbachal_square)")
    soak.add_argument("--radio", default="baud=57600,latency_ms=40,loss=0.2",
                      help="the radio model both GCS share in the lockstep run (default 57600 baud, 40 ms, 20%% loss)")
    soak.add_argument("--sample-s", type=float, default=60.0, help="simulated seconds between memory samples")
    soak.add_argument("--warmup-s", type=float, default=300.0, help="simulated seconds left out of the growth figure")
    soak.add_argument("--no-trace", action="store_true", help="lockstep: RSS only, no tracemalloc (4x faster)")
    soak.add_argument("--companion-nice", type=int, metavar="N",
                      help="sitl: run the companion process at nice N (as Nice= in its systemd unit; < 0 needs root)")
    soak.add_argument("--sched", metavar="POLICY:PRIO",
                      help="sitl: the SITL's --sched (the companion and the world in a real-time class, fifo:12)")
    soak.add_argument("--json", help="also write the report here")
    soak.add_argument("--quiet", action="store_true", help="no progress lines")
    soak.set_defaults(func=cmd_bench_soak)
    fuzz = bench_sub.add_parser("fuzz", help="random and mutated frames into the GCS and base ports of the rover's "
                                             "program (prints JSON per port; exit 1 if anything changed)")
    fuzz.add_argument("--port", choices=("gcs", "base", "both"), default="both")
    fuzz.add_argument("--frames", type=int, default=1_000_000, help="frames per port (default 1,000,000)")
    fuzz.add_argument("--seed", type=int, default=1)
    fuzz.set_defaults(func=cmd_bench_fuzz)

    run = sub.add_parser("run", help="run the companion (on the rover's Pi) with a TOML config")
    run.add_argument("--config", required=True, help="config file (see docs/raspberry-pi.md)")
    run.add_argument("--time-scale", type=float, default=1.0, help=argparse.SUPPRESS)  # SITL speed-up
    run.add_argument("--sim-clock", help=argparse.SUPPRESS)  # SITL: the world's shared clock file
    run.set_defaults(func=cmd_run)

    sitl = sub.add_parser("sitl", help="real-time SITL: simulator and companion processes joined by ptys")
    sitl.add_argument("--plan", help="preload this mission (.plan or WPL 110)")
    sitl.add_argument("--gcs", action="append", help="ground-station URL (repeatable); default udpout:127.0.0.1:14550")
    sitl.add_argument("--speedup", type=float, default=1.0, help="simulated seconds per wall second (max 20)")
    sitl.add_argument("--seed", type=int, default=0)
    sitl.add_argument("--state-dir", help="mission, parameters, home and logs (default: a per-user state folder)")
    sitl.add_argument("--radio", help="915 MHz radio model between GCS and companion: baud=57600,latency_ms=L,loss=P")
    sitl.add_argument("--gps", choices=GPS_CHOICES, default="neo6m")
    sitl.add_argument("--heading", choices=("nmea-compass", "mpu9255"), default="nmea-compass",
                      help="the heading source: the NMEA compass on a pty, or the simulated MPU-9255 served to the "
                           "companion's driver over a Unix socket carrying its I2C transactions")
    _add_imu_cal_arg(sitl)
    _add_imu_mount_arg(sitl)
    sitl.add_argument("--rtcm", metavar="rate_hz=R,bytes=B",
                      help="with --gps rtk: a simulated base station's RTCM3 corrections, sent as QGC sends "
                           "GPS_RTCM_DATA, through --radio when given (default off: the receiver degrades to 3D)")
    sitl.add_argument("--gps-dropout", action="append", type=parse_dropout, metavar="START:END",
                      help="the simulated receiver loses its fix from START to END simulated seconds (repeatable), "
                           "besides its own random dropouts")
    sitl.add_argument("--gps-protocol", choices=("nmea", "ubx"), default="nmea",
                      help="what the simulated receiver sends: NMEA GGA+RMC, or UBX as a NEO-6M configured for it")
    sitl.add_argument("--gps-start", choices=GPS_STARTS, default="by-hand",
                      help="the simulated receiver: set up by hand (5 Hz, --gps-protocol; it hears no UBX and the "
                           "companion gets GPS_AUTO_CONFIG 0), or a u-blox at its factory defaults (1 Hz NMEA: a "
                           "NEO-6M, the ZED-F9P for rtk) that the companion configures at start")
    sitl.add_argument("--gps-baud", type=int, metavar="BAUD",
                      help="with --gps-start factory: the u-blox's UART baud at power-on (default its factory baud: "
                           "the NEO-6M 9600, the ZED-F9P 38400); the companion's port opens at 9600 and searches")
    sitl.add_argument("--param", action="append", type=parse_param_assignment, metavar="NAME=VALUE",
                      help="a vehicle parameter's default for the companion (repeatable), as in the rover's config "
                           "[params]: a value stored in --state-dir wins")
    sitl.add_argument("--base", choices=("sim", "simavr"), default="sim",
                      help="the base on its pty: the Python stand-in, or the real firmware in simavr (speed-up <= 5)")
    sitl.add_argument("--battery-ah", type=float, metavar="AH",
                      help="the base measures a 3S LiPo of this capacity that the motors drain and sag (default: "
                           "a full pack all along); try 0.25 to see BATT_LOW_VOLT act within a minute")
    sitl.add_argument("--truth", metavar="FILE.csv",
                      help="write the simulated world's ground truth at 10 Hz of simulated time (t_s, lat_deg, "
                           "lon_deg, speed_mps, heading_deg, left_duty, right_duty), line by line")
    sitl.add_argument("--restart-companion", type=float, metavar="SECONDS",
                      help="when the companion dies, start it again this many simulated seconds later (as "
                           "systemd's Restart=always); the world runs on meanwhile. Default: the run ends")
    sitl.add_argument("--signing-key", metavar="FILE",
                      help="MAVLink 2 signing: a key file of 64 hex characters; the companion signs its telemetry and "
                           "drops unsigned, forged and replayed packets on the --gcs links (docs/safety.md)")
    sitl.add_argument("--secure-gcs", action="append", metavar="URL",
                      help="a ground-station URL marked secure (repeatable): unsigned packets and SETUP_SIGNING are "
                           "taken there; straight to the companion, not through --radio")
    sitl.add_argument("--sched", metavar="POLICY:PRIO",
                      help="real-time scheduling for the companion and the world's thread, as on the rover "
                           "(fifo:12, rr:10; docs/raspberry-pi.md): refused without the privilege, said and ignored")
    sitl.add_argument("--ready-file", help=argparse.SUPPRESS)  # written once the ptys exist (tests)
    _add_physics_arg(sitl)
    sitl.set_defaults(func=cmd_sitl)

    plot = sub.add_parser("plot", help="draw the track and cross-track error of a telemetry log (.tlog)")
    add_plot_arguments(plot)

    demo = sub.add_parser("demo", help="run the bundled MDRS course and write a report and plot")
    demo.add_argument("--seed", type=int, default=1, help="the seed whose runs are plotted (default 1)")
    demo.add_argument("--seeds", type=int, default=6, help="seeds pooled per follower (default 6)")
    demo.add_argument("--workers", type=int, default=None, help="parallel runs (default: one per core)")
    demo.add_argument("--output", default="demo-output")
    demo.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command in SIM_COMMANDS:
        missing = missing_sim_requirements()
        if missing:
            print(f"rover-companion: error: `{args.command}` needs the simulator extra ({', '.join(missing)} "
                  f"not installed): {SIM_EXTRA_HINT}", file=sys.stderr)
            return 2
    try:
        return args.func(args)
    except (MissionError, FileNotFoundError, IsADirectoryError, PermissionError, ValueError) as exc:
        print(f"rover-companion: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
