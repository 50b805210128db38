"""Plot a telemetry log (.tlog) for a person: where the rover went and how far off its legs it was.

This module owns reading a .tlog back for a person, and the ``rover-companion plot FILE.tlog -o
OUT.png`` command. It reads any standard .tlog (the companion's own, from ``STATE_DIR/logs/``, or
one that QGroundControl or MAVProxy wrote) with ``companion.io.tlog.iter_records`` and pymavlink's
ArduPilot dialect, and draws, in the style of the simulator's plot (``sitl/plot.py``):

* top: the track in a local east-north frame in metres about home (HOME_POSITION; else the
  mission's seq 0; else the first position): GLOBAL_POSITION_INT (the companion's estimate) as a
  line, GPS_RAW_INT fixes as dots, the mission's waypoints and legs when a mission transfer
  (MISSION_ITEM_INT or legacy MISSION_ITEM, mission_type 0, upload or download) is in the log,
  and home;
* bottom: NAV_CONTROLLER_OUTPUT.xtrack_error against time, on a background shaded by the mode
  from the vehicle's HEARTBEAT (ArduPilot Rover custom_mode: MANUAL 0, HOLD 4, AUTO 10, RTL 11,
  GUIDED 15, ...) and a bar over the times it was armed.

Time is the tlog's record timestamps (when the packet crossed the link), in seconds from the
first record. Which mission is drawn: the last transfer that completed (a download whose every
item arrived, or an upload the vehicle answered with MISSION_ACK ACCEPTED), so a rejected upload
does not replace the mission it left in place; if no transfer completed (a log started
mid-transfer), every item seen. Items with current=2 (a guided "go to" point) are not mission
items. Telemetry is taken from the vehicle (the first system whose HEARTBEAT is not a ground
station's), so a ground station's own messages in the log are not mistaken for the rover's.
Positions of 0, 0 (what the companion sends before it has a fix) are left out.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.io.tlog import iter_records
from companion.nav.geo import LocalFrame

__all__ = [
    "MODE_NAMES",
    "MissionPoint",
    "PlotSummary",
    "TlogData",
    "add_plot_arguments",
    "cmd_plot",
    "main",
    "plot_tlog",
    "read_tlog",
]

MODE_NAMES: dict[int, str] = dict(mavutil.mode_mapping_rover)  # ArduPilot Rover custom_mode -> name
MODE_COLOURS = {"MANUAL": "tab:purple", "HOLD": "tab:gray", "AUTO": "tab:green", "RTL": "tab:red",
                "GUIDED": "tab:cyan"}
OTHER_MODE_COLOUR = "tab:olive"
LATEST_PLAUSIBLE_UNIX_S = 4_102_444_800.0  # 2100-01-01: a first "timestamp" beyond this is not a .tlog
_NAV_COMMAND_LAST = mavlink.MAV_CMD_NAV_LAST  # MAV_CMD_NAV_* are below this
_CURRENT_GUIDED = 2
_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
_CUSTOM_MODE = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED

Source = tuple[int, int]  # (system id, component id)


@dataclass(frozen=True, slots=True)
class MissionPoint:
    """One mission item from a transfer in the log (seq 0 is home, ArduPilot's convention)."""

    seq: int
    command: int
    lat_deg: float
    lon_deg: float

    @property
    def has_position(self) -> bool:
        """A navigation command with a position (DO_ items and 0, 0 have none to draw)."""
        return self.command < _NAV_COMMAND_LAST and (self.lat_deg != 0.0 or self.lon_deg != 0.0)


@dataclass(frozen=True)
class TlogData:
    """What a .tlog says about the rover, in record time (Unix seconds)."""

    path: Path
    start_unix_s: float
    end_unix_s: float
    records: int
    undecoded: int  # records pymavlink could not decode (bad CRC, bad length)
    counts: dict[str, int]
    vehicle: Source | None
    positions: list[tuple[float, float, float]]  # (t, lat, lon) from GLOBAL_POSITION_INT
    fixes: list[tuple[float, float, float]]  # (t, lat, lon) from GPS_RAW_INT with a fix
    xtrack: list[tuple[float, float]]  # (t, xtrack_error m) from NAV_CONTROLLER_OUTPUT
    modes: list[tuple[float, int | None, bool]]  # (t, custom_mode or None, armed) per vehicle HEARTBEAT
    mission: list[MissionPoint]  # sorted by seq, home (seq 0) included when it was sent
    mission_complete: bool  # False: no transfer completed, ``mission`` is every item seen
    home: tuple[float, float] | None
    stopped_early: str | None = None  # why reading stopped before the end of the file, if it did
    # (t, lat, lon) from POSITION_TARGET_GLOBAL_INT: where the vehicle drove to (a detour's corners too)
    targets: list[tuple[float, float, float]] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        return self.end_unix_s - self.start_unix_s

    @property
    def waypoints(self) -> list[MissionPoint]:
        """Mission items after home that have a position to drive to."""
        return [p for p in self.mission if p.seq >= 1 and p.has_position]


@dataclass(frozen=True)
class PlotSummary:
    """What ``plot_tlog`` found and drew."""

    tlog: Path
    png: Path
    messages: int  # records in the log
    undecoded: int
    start_unix_s: float
    duration_s: float
    positions: int  # GLOBAL_POSITION_INT with a position
    gps_fixes: int  # GPS_RAW_INT with a fix
    xtrack_samples: int
    max_abs_xtrack_m: float | None  # None: no NAV_CONTROLLER_OUTPUT in the log
    waypoints: int  # mission items after home with a position
    home: tuple[float, float] | None
    modes: tuple[str, ...] = field(default=())  # modes seen, in order of first appearance

    def describe(self) -> str:
        """One line for a person."""
        xt = "no cross-track data" if self.max_abs_xtrack_m is None else \
            f"max |cross-track| {self.max_abs_xtrack_m:.2f} m"
        modes = ", ".join(self.modes) if self.modes else "no vehicle heartbeat"
        return (f"{self.tlog.name}: {self.messages} messages over {self.duration_s:.1f} s; "
                f"{self.positions} positions, {self.gps_fixes} GPS fixes, {self.waypoints} waypoints; "
                f"{xt}; modes {modes}; plot in {self.png}")


# ----- reading ------------------------------------------------------------------------------
def _records(path: Path) -> Iterator[tuple[float, bytes]]:
    """iter_records with errors that name the file; a file that goes bad after good records ends
    there (the reason is kept by ``read_tlog``)."""
    if not path.exists():
        raise ValueError(f"{path}: no such telemetry log")
    if path.is_dir():
        raise ValueError(f"{path}: is a directory, not a telemetry log")
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise ValueError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    if size == 0:
        raise ValueError(f"{path}: the file is empty, not a telemetry log")
    try:
        yield from iter_records(path)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read: {exc.strerror or exc}") from exc


class _MissionTracker:
    """Follows mission transfers (type 0) to find the mission the vehicle was left with."""

    def __init__(self, vehicle: Source | None) -> None:
        self._vehicle = vehicle
        self._pending: dict[Source, tuple[int | None, dict[int, MissionPoint]]] = {}
        self._awaiting_ack: dict[Source, list[MissionPoint]] = {}
        self.seen: dict[int, MissionPoint] = {}
        self.committed: list[MissionPoint] | None = None

    def on_message(self, src: Source, msg: Any) -> None:
        mtype = msg.get_type()
        if getattr(msg, "mission_type", 0) not in (mavlink.MAV_MISSION_TYPE_MISSION,
                                                   mavlink.MAV_MISSION_TYPE_ALL):
            return
        if mtype == "MISSION_COUNT" and msg.mission_type == mavlink.MAV_MISSION_TYPE_MISSION:
            self._pending[src] = (msg.count, {})
            self._check_complete(src)
        elif mtype in ("MISSION_ITEM_INT", "MISSION_ITEM") and \
                msg.mission_type == mavlink.MAV_MISSION_TYPE_MISSION and msg.current != _CURRENT_GUIDED:
            scale = 1e-7 if mtype == "MISSION_ITEM_INT" else 1.0
            point = MissionPoint(msg.seq, msg.command, msg.x * scale, msg.y * scale)
            self.seen[point.seq] = point
            count, items = self._pending.setdefault(src, (None, {}))
            items[point.seq] = point
            self._check_complete(src)
        elif mtype == "MISSION_CLEAR_ALL":
            self._pending.pop(src, None)
            self._awaiting_ack[src] = []
        elif mtype == "MISSION_ACK":
            # The vehicle's answer to an upload is addressed to the ground station that sent it.
            target = (msg.target_system, msg.target_component)
            if target not in self._awaiting_ack or (self._vehicle is not None and src != self._vehicle):
                return
            items = self._awaiting_ack.pop(target)
            if msg.type == mavlink.MAV_MISSION_ACCEPTED:
                self.committed = items

    def _check_complete(self, src: Source) -> None:
        count, items = self._pending[src]
        if count is None or len(items) < count or any(seq not in items for seq in range(count)):
            return
        del self._pending[src]
        mission = [items[seq] for seq in range(count)]
        if self._vehicle is not None and src == self._vehicle:
            self.committed = mission  # a download: what the vehicle holds
        else:
            self._awaiting_ack[src] = mission  # an upload: stored only if the vehicle accepts it

    def mission(self) -> tuple[list[MissionPoint], bool]:
        if self.committed is not None:
            return self.committed, True
        return [self.seen[s] for s in sorted(self.seen)], False


def _vehicle_of(decoded: Sequence[tuple[float, Source, Any]]) -> Source | None:
    """The first system whose HEARTBEAT is not a ground station's (nor an 'invalid' autopilot)."""
    for _, src, msg in decoded:
        if msg.get_type() == "HEARTBEAT" and msg.type != mavlink.MAV_TYPE_GCS and \
                msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
            return src
    return None


def read_tlog(path: str | Path) -> TlogData:
    """Read a .tlog; ValueError naming the file if it is missing, empty or not a .tlog."""
    path = Path(path)
    parser = mavlink.MAVLink(None)
    decoded: list[tuple[float, Source, Any]] = []
    counts: Counter[str] = Counter()
    records = undecoded = 0
    start = end = math.nan
    stopped_early: str | None = None
    it = _records(path)
    while True:
        try:
            t, packet = next(it)
        except StopIteration:
            break
        except ValueError as exc:
            if records == 0:
                raise ValueError(f"{path}: not a telemetry log (.tlog): {exc}") from exc
            stopped_early = f"stopped after record {records}: {exc}"
            break
        if records == 0:
            if not t <= LATEST_PLAUSIBLE_UNIX_S:
                raise ValueError(f"{path}: not a telemetry log (.tlog): its first 8 bytes are not a "
                                 f"timestamp (they would be {t:.0f} s after 1970)")
            start = t
        records += 1
        end = t
        try:
            msg = parser.decode(bytearray(packet))
        except (mavlink.MAVError, IndexError, ValueError):
            undecoded += 1
            continue
        counts[msg.get_type()] += 1
        decoded.append((t, (msg.get_srcSystem(), msg.get_srcComponent()), msg))
    if records == 0:
        raise ValueError(f"{path}: not a telemetry log (.tlog): no whole record (an 8-byte timestamp "
                         f"then a MAVLink packet)")

    vehicle = _vehicle_of(decoded)

    def from_vehicle(src: Source) -> bool:
        return vehicle is None or src[0] == vehicle[0]

    tracker = _MissionTracker(vehicle)
    positions: list[tuple[float, float, float]] = []
    fixes: list[tuple[float, float, float]] = []
    xtrack: list[tuple[float, float]] = []
    targets: list[tuple[float, float, float]] = []
    modes: list[tuple[float, int | None, bool]] = []
    home: tuple[float, float] | None = None
    for t, src, msg in decoded:
        mtype = msg.get_type()
        if mtype.startswith("MISSION_"):
            tracker.on_message(src, msg)
            continue
        if not from_vehicle(src):
            continue
        if mtype == "GLOBAL_POSITION_INT":
            if msg.lat != 0 or msg.lon != 0:
                positions.append((t, msg.lat * 1e-7, msg.lon * 1e-7))
        elif mtype == "GPS_RAW_INT":
            if msg.fix_type >= mavlink.GPS_FIX_TYPE_2D_FIX and (msg.lat != 0 or msg.lon != 0):
                fixes.append((t, msg.lat * 1e-7, msg.lon * 1e-7))
        elif mtype == "NAV_CONTROLLER_OUTPUT":
            if math.isfinite(msg.xtrack_error):
                xtrack.append((t, float(msg.xtrack_error)))
        elif mtype == "POSITION_TARGET_GLOBAL_INT":
            if (msg.lat_int != 0 or msg.lon_int != 0) and (not targets or targets[-1][1:] != (
                    msg.lat_int * 1e-7, msg.lon_int * 1e-7)):
                targets.append((t, msg.lat_int * 1e-7, msg.lon_int * 1e-7))
        elif mtype == "HOME_POSITION":
            if msg.latitude != 0 or msg.longitude != 0:
                home = (msg.latitude * 1e-7, msg.longitude * 1e-7)
        elif mtype == "HEARTBEAT" and vehicle is not None and src == vehicle:
            custom = msg.custom_mode if msg.base_mode & _CUSTOM_MODE else None
            modes.append((t, custom, bool(msg.base_mode & _ARMED)))
    mission, complete = tracker.mission()
    if home is None and mission and mission[0].seq == 0 and mission[0].has_position:
        home = (mission[0].lat_deg, mission[0].lon_deg)
    return TlogData(path=path, start_unix_s=start, end_unix_s=end, records=records, undecoded=undecoded,
                    counts=dict(counts), vehicle=vehicle, positions=positions, fixes=fixes, xtrack=xtrack,
                    modes=modes, mission=mission, mission_complete=complete, home=home,
                    stopped_early=stopped_early, targets=targets)


# ----- drawing ------------------------------------------------------------------------------
def mode_name(custom_mode: int | None) -> str:
    """ArduPilot Rover's name for a custom_mode ("mode 42" if unknown, "no mode" if not given)."""
    if custom_mode is None:
        return "no mode"
    return MODE_NAMES.get(custom_mode, f"mode {custom_mode}")


def _segments(modes: list[tuple[float, int | None, bool]], end_s: float,
              key: int) -> list[tuple[float, float, Any]]:
    """(start, stop, value) runs of field ``key`` (1 mode, 2 armed) of the heartbeat list."""
    runs: list[tuple[float, float, Any]] = []
    for i, entry in enumerate(modes):
        value = entry[key]
        stop = modes[i + 1][0] if i + 1 < len(modes) else end_s
        if runs and runs[-1][2] == value:
            runs[-1] = (runs[-1][0], stop, value)
        else:
            runs.append((entry[0], stop, value))
    return runs


def _origin(data: TlogData) -> tuple[tuple[float, float] | None, str]:
    if data.home is not None:
        return data.home, "home"
    for series, what in ((data.positions, "the first position"), (data.fixes, "the first GPS fix")):
        if series:
            return (series[0][1], series[0][2]), what
    if data.waypoints:
        return (data.waypoints[0].lat_deg, data.waypoints[0].lon_deg), "the first waypoint"
    return None, ""


def _draw_track(ax: Any, data: TlogData) -> None:
    origin, origin_name = _origin(data)
    if origin is None:
        ax.text(0.5, 0.5, "no position, GPS fix or waypoint in this log", ha="center", va="center",
                transform=ax.transAxes)
        ax.set_axis_off()
        return
    frame = LocalFrame(*origin)

    def en(points: Sequence[tuple[float, float]]) -> tuple[list[float], list[float]]:
        pairs = [frame.to_en(lat, lon) for lat, lon in points]
        return [p[0] for p in pairs], [p[1] for p in pairs]

    waypoints = data.waypoints
    if waypoints:
        legs = ([(data.home[0], data.home[1])] if data.home is not None else []) + \
            [(p.lat_deg, p.lon_deg) for p in waypoints]
        le, ln = en(legs)
        ax.plot(le, ln, color="black", lw=1.2, ls="--", label="planned legs" if len(legs) > 1 else None)
        we, wn = en([(p.lat_deg, p.lon_deg) for p in waypoints])
        ax.plot(we, wn, ls="none", marker="o", color="black", ms=5,
                label="waypoints" if data.mission_complete else "waypoints (transfer incomplete)")
        for p, e, n in zip(waypoints, we, wn, strict=True):
            ax.annotate(str(p.seq), (e, n), textcoords="offset points", xytext=(5, 5), fontsize=8)
    if data.targets:  # the detours around zones show here as corners off the planned legs
        te, tn = en([(lat, lon) for _, lat, lon in data.targets])
        ax.plot(te, tn, ls="none", marker="x", color="tab:purple", ms=6,
                label="targets driven to (POSITION_TARGET_GLOBAL_INT)")
    if data.fixes:
        fe, fn = en([(lat, lon) for _, lat, lon in data.fixes])
        ax.scatter(fe, fn, s=4, color="tab:orange", alpha=0.5, label="GPS fixes (GPS_RAW_INT)", linewidths=0)
    if data.positions:
        pe, pn = en([(lat, lon) for _, lat, lon in data.positions])
        ax.plot(pe, pn, color="tab:blue", lw=1.1, label="estimate (GLOBAL_POSITION_INT)")
        ax.plot(pe[:1], pn[:1], ls="none", marker="^", color="tab:blue", ms=7, label="start")
        ax.plot(pe[-1:], pn[-1:], ls="none", marker="s", color="tab:blue", ms=6, label="end")
    if data.home is not None:
        he, hn = frame.to_en(*data.home)
        ax.plot([he], [hn], ls="none", marker="*", color="tab:red", ms=13, label="home")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"east of {origin_name} (m)")
    ax.set_ylabel(f"north of {origin_name} (m)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)


def _draw_xtrack(ax: Any, data: TlogData) -> None:
    t0 = data.start_unix_s
    duration = max(data.duration_s, 1e-3)
    seen: dict[str, str] = {}
    for start, stop, mode in _segments(data.modes, data.end_unix_s, 1):
        name = mode_name(mode)
        colour = MODE_COLOURS.get(name, OTHER_MODE_COLOUR)
        seen.setdefault(name, colour)
        ax.axvspan(start - t0, stop - t0, color=colour, alpha=0.15, lw=0)
        if (stop - start) / duration > 0.06:
            ax.text((start + stop) / 2 - t0, 0.97, name, transform=ax.get_xaxis_transform(), ha="center",
                    va="top", fontsize=7, color="dimgray")
    armed_label: str | None = "armed"
    for start, stop, armed in _segments(data.modes, data.end_unix_s, 2):
        if armed:
            ax.axvspan(start - t0, stop - t0, ymin=0.0, ymax=0.03, color="black", lw=0, label=armed_label)
            armed_label = None
    if data.xtrack:
        ax.plot([t - t0 for t, _ in data.xtrack], [x for _, x in data.xtrack], color="tab:blue", lw=0.9,
                label="cross-track (NAV_CONTROLLER_OUTPUT)")
    else:
        ax.text(0.5, 0.5, "no NAV_CONTROLLER_OUTPUT in this log", ha="center", va="center",
                transform=ax.transAxes)
    ax.axhline(0.0, color="black", lw=0.6)
    ax.set_xlim(0.0, duration)
    ax.set_xlabel("time since the first record (s)")
    ax.set_ylabel("cross-track error (m)")
    ax.grid(alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    from matplotlib.patches import Patch

    handles += [Patch(color=c, alpha=0.3) for c in seen.values()]
    labels += list(seen)
    if handles:  # under the axis, so it never hides the data
        ax.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, -0.2), fontsize=7,
                  ncol=min(5, len(handles)), frameon=False)


def _summary(data: TlogData, png: Path) -> PlotSummary:
    modes: list[str] = []
    for _, mode, _ in data.modes:
        name = mode_name(mode)
        if name not in modes:
            modes.append(name)
    return PlotSummary(
        tlog=data.path, png=png, messages=data.records, undecoded=data.undecoded, start_unix_s=data.start_unix_s,
        duration_s=data.duration_s, positions=len(data.positions), gps_fixes=len(data.fixes),
        xtrack_samples=len(data.xtrack),
        max_abs_xtrack_m=max((abs(x) for _, x in data.xtrack), default=None),
        waypoints=len(data.waypoints), home=data.home, modes=tuple(modes))


def plot_tlog(path: str | Path, out_png: str | Path, title: str | None = None) -> PlotSummary:
    """Draw the track and cross-track error of a .tlog into ``out_png`` (its folder is created).

    ValueError naming the file for a missing, empty or not-a-.tlog input, or an output that would
    overwrite the log.
    """
    path = Path(path)
    out = Path(out_png)
    if out.exists() and path.exists() and out.resolve() == path.resolve():
        raise ValueError(f"{out}: the plot would overwrite the telemetry log it is drawn from")
    data = read_tlog(path)
    summary = _summary(data, out)
    # matplotlib is imported here, not at module load, so `rover-companion run` on a Pi starts fast.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_map, ax_xt) = plt.subplots(2, 1, figsize=(9, 11), gridspec_kw={"height_ratios": [3, 1.3]})
    try:
        _draw_track(ax_map, data)
        start = _utc(data.start_unix_s)
        xt = "no cross-track data" if summary.max_abs_xtrack_m is None else \
            f"max |cross-track| {summary.max_abs_xtrack_m:.2f} m"
        heading = title or (
            f"{path.name}: {start} UTC, {data.duration_s:.0f} s, {data.records} messages\n"
            f"{summary.positions} positions, {summary.gps_fixes} GPS fixes, {summary.waypoints} waypoints, {xt}"
            + (f"\n(log {data.stopped_early})" if data.stopped_early else ""))
        ax_map.set_title(heading, fontsize=9)
        _draw_xtrack(ax_xt, data)
        fig.tight_layout()
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
        try:
            fig.savefig(tmp, dpi=110, format="png")
            os.replace(tmp, out)  # atomic: an old plot stays whole until the new one is complete
        finally:
            tmp.unlink(missing_ok=True)
    finally:
        plt.close(fig)
    return summary


def _utc(unix_s: float) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(unix_s))


# ----- command line -------------------------------------------------------------------------
def add_plot_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rover-companion plot`` (and ``parser.set_defaults(func=cmd_plot)``)."""
    parser.add_argument("tlog", help="telemetry log (.tlog), e.g. one from STATE_DIR/logs/")
    parser.add_argument("-o", "--output", help="PNG to write (default: the log's name with .png)")
    parser.add_argument("--title", help="title over the track (default: file, start time, counts)")
    parser.set_defaults(func=cmd_plot)


def cmd_plot(args: argparse.Namespace) -> int:
    """Run ``rover-companion plot``; prints a one-line summary. Errors raise ValueError."""
    tlog = Path(args.tlog)
    out = Path(args.output) if args.output else tlog.with_suffix(".png")
    summary = plot_tlog(tlog, out, title=getattr(args, "title", None))
    print(summary.describe())
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``rover-companion plot`` on its own: exit status 0, or 2 with a one-line error."""
    parser = argparse.ArgumentParser(prog="rover-companion plot",
                                     description="Plot the track and cross-track error of a telemetry log.")
    add_plot_arguments(parser)
    args = parser.parse_args(list(argv) if argv is not None else None)
    try:
        return cmd_plot(args)
    except (ValueError, OSError) as exc:
        print(f"rover-companion plot: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
