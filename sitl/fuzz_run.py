"""Fuzz runs against the rover's own program: bad frames into a real Runtime's ground-station or base port.

Owns the harness: a ``companion.runtime.Runtime`` on in-memory lines (``sitl.memline``) and a
``ManualClock``, with its telemetry log on, the Python stand-in of the base firmware on the base
line (so the base link is up), and a mission, fence and rally point uploaded through the ground
station port by the lockstep simulator's scripted ground station before the fuzzing starts. Then
``sitl.fuzz.FrameFuzzer`` frames go, a few at a time every 20 ms of simulated time, into the
ground-station line (``fuzz_gcs``) or into the base line between the stand-in's own frames
(``fuzz_base``), while a valid ground-station HEARTBEAT arrives once a second as from an operator
who is still there.

``FuzzReport`` says what was sent and what the program did: the frames by kind, how many the
fuzzer left out (well-formed requests a vehicle must obey), the mission, mode, arming and
parameters before and after, the longest gap between the HEARTBEATs the vehicle sent, the base
link's state and its motor commands. An exception out of the program ends the run and propagates.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.clock import ManualClock
from companion.mavlink.base_dialect import BASE_COMPONENT_ID, BASE_SYSTEM_ID, COMPANION_COMPONENT_ID, dialect
from companion.mavlink.commands import COMMAND_HANDLERS
from companion.mavlink.gcs import COMPONENT_ID
from companion.mission.items import Mission, MissionItem
from companion.mission.protocol import HANDLED_MESSAGES, Peer, item_to_message
from companion.mission.store import MISSION_TYPES
from companion.params import PARAM_DEFS
from companion.runtime import Runtime, RuntimeConfig, RuntimeLinks
from companion.vehicle import FlightMode
from sitl.base_standin import BaseStandin
from sitl.fuzz import FrameFuzzer
from sitl.lockstep_gcs import GCS_COMPONENT_ID, GCS_SYSTEM_ID, LockstepGcs, Phase
from sitl.memline import MemoryLine

__all__ = ["GCS_MESSAGES", "FuzzReport", "MemoryRig", "fuzz_base", "fuzz_gcs", "fuzz_gcs_settings",
           "gcs_obeyed_request"]

STEP_S = 0.02
HOME = (38.406, -110.792)  # MDRS, Utah
# Every message the ground-station endpoint acts on (companion.mavlink.gcs.GcsEndpoint.receive),
# and the parameter protocol's.
GCS_MESSAGES = ("HEARTBEAT", "RADIO_STATUS", "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "REQUEST_DATA_STREAM",
                "MANUAL_CONTROL", "FILE_TRANSFER_PROTOCOL", "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "PARAM_SET",
                "PARAM_EXT_REQUEST_READ", "PARAM_EXT_REQUEST_LIST", "PARAM_EXT_SET", "SETUP_SIGNING",
                *sorted(HANDLED_MESSAGES))
_OBEYED_COMMANDS = frozenset({mavlink.MAV_CMD_DO_FLIGHTTERMINATION})


def _for_vehicle(msg: Any) -> bool:
    return getattr(msg, "target_system", 0) in (0, 1) and getattr(msg, "target_component", 0) in (0, COMPONENT_ID)


def _position_ok(msg: Any, x: float, y: float) -> bool:
    """A latitude and longitude a go-to may name (degE7 in the INT messages)."""
    scale = 1e7 if msg.get_type() in ("COMMAND_INT", "MISSION_ITEM_INT") else 1.0
    lat, lon = x / scale, y / scale
    return math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90.0 and abs(lon) <= 180.0


def gcs_obeyed_request(msg: Any) -> bool:
    """A well-formed request to the vehicle that it must obey, whatever the fuzzer meant: a clear
    of a known mission type, an upload of count 0 (a clear), a flight termination with param1 of
    0.5 or more (the kill is never refused), a SET_MODE to one of its modes, a go-to point (DO_REPOSITION or a
    guided mission item) on the Earth."""
    if not _for_vehicle(msg):
        return False
    kind = msg.get_type()
    if kind == "MISSION_CLEAR_ALL":
        return msg.mission_type in (*MISSION_TYPES, mavlink.MAV_MISSION_TYPE_ALL)
    if kind == "MISSION_COUNT":
        return msg.count == 0 and msg.mission_type in MISSION_TYPES
    if kind in ("COMMAND_LONG", "COMMAND_INT"):
        if msg.command == mavlink.MAV_CMD_DO_REPOSITION:
            return _position_ok(msg, *((msg.x, msg.y) if kind == "COMMAND_INT" else (msg.param5, msg.param6)))
        return msg.command in _OBEYED_COMMANDS and msg.param1 >= 0.5
    if kind in ("MISSION_ITEM", "MISSION_ITEM_INT") and msg.current == 2 and msg.mission_type == 0:
        return _position_ok(msg, msg.x, msg.y)  # a go-to point: GUIDED, once the rover has a position
    if kind == "SET_MODE":  # the message's fields are integers: extreme ones can be a real mode
        return bool(msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) and \
            msg.custom_mode in {int(m) for m in FlightMode}
    return False


@dataclass
class VehicleState:
    """What bad input must not change."""

    mission: dict[int, tuple[MissionItem, ...]]
    mode: str
    armed: bool
    params: dict[str, float]

    @classmethod
    def of(cls, runtime: Runtime) -> VehicleState:
        return cls({t: runtime.store.items(t) for t in MISSION_TYPES}, runtime.vehicle.mode.name,
                   runtime.vehicle.armed, dict(runtime.params))


@dataclass
class FuzzReport:
    port: str
    seed: int
    frames: int
    bytes_sent: int
    kinds: dict[str, int]
    excluded: int
    sim_time_s: float
    wall_time_s: float
    before: VehicleState
    after: VehicleState
    heartbeats_out: int
    max_heartbeat_gap_s: float
    messages_out: dict[str, int] = field(default_factory=dict)
    ids_fuzzed: dict[int, int] = field(default_factory=dict)  # message id -> garbage and extreme frames
    ids_handled: tuple[int, ...] = ()  # the ids the port handles (all of them were fuzzed)
    base_connected: bool = False
    base_bad_frames: int = 0
    base_last_seq: int = 0  # the last motor command the base took
    commands_sent: int = 0  # the seq of the last one the companion sent
    base_watchdog_trips: int = 0
    tlog_records: int = 0
    tlog_skipped: int = 0
    handler_failures: int = 0  # packets whose handler raised (caught by the runtime: a bug each)

    @property
    def unchanged(self) -> bool:
        return self.before == self.after

    def summary(self) -> dict[str, Any]:
        """The figures, for ``python -m sitl.fuzz_run`` (JSON)."""
        return {
            "port": self.port, "seed": self.seed, "frames": self.frames, "bytes": self.bytes_sent,
            "kinds": self.kinds, "excluded": self.excluded, "message_ids": len(self.ids_handled),
            "min_frames_per_id": min((self.ids_fuzzed.get(i, 0) for i in self.ids_handled), default=0),
            "sim_time_s": round(self.sim_time_s, 1),
            "wall_time_s": round(self.wall_time_s, 1),
            "frames_per_s": round(self.frames / self.wall_time_s) if self.wall_time_s > 0 else None,
            "state_unchanged": self.unchanged, "heartbeats_out": self.heartbeats_out,
            "max_heartbeat_gap_s": round(self.max_heartbeat_gap_s, 3), "base_connected": self.base_connected,
            "base_bad_frames": self.base_bad_frames, "base_last_seq": self.base_last_seq,
            "commands_sent": self.commands_sent, "handler_failures": self.handler_failures,
            "base_watchdog_trips": self.base_watchdog_trips,
            "tlog_records": self.tlog_records, "tlog_skipped": self.tlog_skipped,
        }


def _mission() -> tuple[Mission, tuple[MissionItem, ...], tuple[MissionItem, ...]]:
    lat, lon = HOME
    home = MissionItem(seq=0, command=16, frame=0, lat_deg=lat, lon_deg=lon, alt_m=0.0)
    items = tuple(MissionItem(seq=i, command=16, frame=3, lat_deg=lat + 1e-4 * i, lon_deg=lon + 1e-4 * (i % 2),
                              alt_m=0.0) for i in range(1, 6))
    d = 0.002
    fence = tuple(MissionItem(seq=i, command=5001, frame=0, param1=4.0, lat_deg=lat + a, lon_deg=lon + b, alt_m=0.0)
                  for i, (a, b) in enumerate(((-d, -d), (-d, d), (d, d), (d, -d))))
    rally = (MissionItem(seq=0, command=5100, frame=0, lat_deg=lat + 1e-4, lon_deg=lon - 1e-4, alt_m=0.0),)
    return Mission(home=home, items=items), fence, rally


class MemoryRig:
    """The Runtime on memory lines with the base stand-in; ``step`` advances 20 ms. With
    ``keep_messages`` every message the vehicle sent is kept in ``received`` (tests read it)."""

    def __init__(self, keep_messages: bool = False) -> None:
        self.keep_messages = keep_messages
        self.received: list[Any] = []
        self._dir = tempfile.TemporaryDirectory(prefix="rover-fuzz-")
        self.clock = ManualClock()
        self.gps, self.base, self.gcs = MemoryLine("gps"), MemoryLine("base"), MemoryLine("gcs")
        config = RuntimeConfig(gcs_urls=[], state_dir=self._dir.name, tlog=True)
        self.runtime = Runtime(config, clock=self.clock,
                               links=RuntimeLinks(gcs=[self.gcs], gps=self.gps, base=self.base))
        self.standin = BaseStandin()
        self.t = 0.0
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.counts: dict[str, int] = {}
        self.last_heartbeat_s: float | None = None
        self.max_gap_s = 0.0
        self._hb = mavlink.MAVLink(None, srcSystem=GCS_SYSTEM_ID, srcComponent=GCS_COMPONENT_ID)
        self._next_gcs_hb_s = 0.0
        self.runtime.start()

    def step(self, gcs_in: bytes = b"", base_in: bytes = b"") -> bytes:
        """20 ms: the base's frames (and ``base_in`` after them), ``gcs_in``, one pass of the loop;
        returns what the vehicle sent to the ground station."""
        self.t += STEP_S
        t = self.t
        self.clock.set(t)
        self.base.feed(self.standin.tick(t) + base_in)
        if t >= self._next_gcs_hb_s:
            self._next_gcs_hb_s = t + 1.0
            gcs_in = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                       mavlink.MAV_STATE_ACTIVE, 3).pack(self._hb) + gcs_in
        self.gcs.feed(gcs_in)
        self.runtime.service(t)
        self.standin.receive(self.base.take(), t)
        out = self.gcs.take()
        for msg in self.parser.parse_buffer(out) or []:
            kind = msg.get_type()
            self.counts[kind] = self.counts.get(kind, 0) + 1
            if self.keep_messages:
                self.received.append(msg)
            if kind == "HEARTBEAT":
                if self.last_heartbeat_s is not None:
                    self.max_gap_s = max(self.max_gap_s, t - self.last_heartbeat_s)
                self.last_heartbeat_s = t
        return out

    def upload(self) -> None:
        """The mission, fence and rally point, through the ground-station port, as QGC would."""
        mission, fence, rally = _mission()
        gcs = LockstepGcs(mission, fence=fence, rally=rally)
        while gcs.phase is Phase.UPLOAD and self.t < 30.0:
            gcs.receive(self.step(gcs.poll(self.t + STEP_S)), self.t)
        if gcs.phase is not Phase.ARM:
            raise RuntimeError(f"the fuzz harness could not upload its mission: {gcs.failure or gcs.phase}")
        for _ in range(50):  # a quiet second: the last ACKs and texts go out
            self.step()
        self.counts.clear()
        self.received.clear()
        self.last_heartbeat_s, self.max_gap_s = None, 0.0

    def close(self) -> None:
        self.runtime.close()
        self._dir.cleanup()


def _gcs_pools() -> dict[str, tuple[Any, ...]]:
    """Values the extreme frames' fields take most of the time, so that they pass the first dispatch."""
    return {
        "command": (*COMMAND_HANDLERS, 16, 20, 178, 0, 65535),
        "mission_type": (0, 1, 2, 255, 3, 254),
        "frame": (0, 2, 3, 5, 6, 10, 11, 1, 4, 7),
        "current": (0, 1, 2, 3),
        "seq": (0, 1, 2, 3, 5, 6, 99, 65535),
        "count": (1, 2, 3, 6, 99, 1000, 65535),
        "param_id": tuple(d.name.encode() for d in PARAM_DEFS) + (b"", b"NO_SUCH_PARAM"),
        "param_index": (-1, 0, 1, 5, 32767),
        "target": (0, 1),
        "req_stream_id": (0, 1, 2, 3, 6, 10, 11, 12, 255),
    }


def _gcs_templates() -> tuple[list[bytes], list[bytes]]:
    """Valid frames to mutate: (requests that change nothing, requests that change the vehicle).
    Only the first get length changes with a valid CRC: a frame lengthened by random bytes is read
    as the same frame (pymavlink drops a payload's excess), and a shortened one reads as zeros, so a
    mode change or a parameter write would still be one, which a vehicle must obey."""
    mav = mavlink.MAVLink(None, srcSystem=GCS_SYSTEM_ID, srcComponent=GCS_COMPONENT_ID)
    peer = Peer(1, COMPONENT_ID)
    mission, _, _ = _mission()
    harmless = [
        mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3),
        mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0),
        mavlink.MAVLink_request_data_stream_message(1, 1, 0, 4, 1),
        mavlink.MAVLink_param_request_list_message(1, 1),
        mavlink.MAVLink_param_request_read_message(1, 1, b"CRUISE_SPEED", -1),
        mavlink.MAVLink_mission_request_list_message(1, 1, 0),
        mavlink.MAVLink_mission_count_message(1, 1, 3, 0),  # an upload begun, never finished
        mavlink.MAVLink_mission_request_int_message(1, 1, 1, 0),
        mavlink.MAVLink_mission_ack_message(1, 1, 0, 0),
        item_to_message(mission.items[0], peer=peer, mission_type=0),
        item_to_message(mission.items[0], peer=peer, mission_type=0, legacy=True),
    ]
    changing = [
        mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
        mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 10, 0, 0, 0, 0, 0),
        mavlink.MAVLink_command_int_message(1, 1, 0, mavlink.MAV_CMD_DO_REPOSITION, 0, 0, -1, 0, 0, 0,
                                            384060000, -1107920000, 0),
        mavlink.MAVLink_set_mode_message(1, 1, 4),
        mavlink.MAVLink_manual_control_message(1, 0, 0, 500, 0, 0),
        mavlink.MAVLink_param_set_message(1, 1, b"CRUISE_SPEED", 1.5, mavlink.MAV_PARAM_TYPE_REAL32),
        mavlink.MAVLink_mission_set_current_message(1, 1, 2),
    ]
    return [bytes(m.pack(mav)) for m in harmless], [bytes(m.pack(mav)) for m in changing]


def fuzz_gcs_settings(seed: int) -> dict[str, Any]:
    """The ``FrameFuzzer`` arguments for a ground-station port (also for a real one, over UDP)."""
    harmless, changing = _gcs_templates()
    templates, crc_templates = harmless + changing, harmless
    return {"dialect": mavlink, "msg_ids": [getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in GCS_MESSAGES],
            "templates": templates, "seed": seed, "target": (1, COMPONENT_ID), "obeyed_request": gcs_obeyed_request,
            "crc_templates": crc_templates, "pools": _gcs_pools()}


def fuzz_gcs(frames: int, seed: int = 1) -> FuzzReport:
    """``frames`` bad frames into the ground-station port of a running companion (see the module)."""
    return _run("gcs", FrameFuzzer(**fuzz_gcs_settings(seed)), frames, seed)


def _base_templates() -> list[bytes]:
    """The stand-in's own frames: at boot, then with a servo and relays on, so that BASE_STATUS's extension fields
    (the echo of the outputs applied) are in the frames mutated too, not only trimmed zeros."""
    standin = BaseStandin()
    out = b"".join(standin.tick(t / 10) for t in range(1, 30))
    companion = dialect.MAVLink(None, srcSystem=BASE_SYSTEM_ID, srcComponent=COMPANION_COMPONENT_ID)
    standin.receive(dialect.MAVLink_base_motor_command_message(BASE_SYSTEM_ID, BASE_COMPONENT_ID, 0, 0, 1, 0).pack(
        companion) + dialect.MAVLink_base_outputs_message(BASE_SYSTEM_ID, BASE_COMPONENT_ID, [1500, 0, 2000],
                                                          0b0101).pack(companion), 3.0)
    out += b"".join(standin.tick(3.0 + t / 10) for t in range(1, 4))
    mav = dialect.MAVLink(None)
    mav.robust_parsing = True
    return [bytes(m.get_msgbuf()) for m in mav.parse_buffer(out) or []]


def fuzz_base(frames: int, seed: int = 1) -> FuzzReport:
    """``frames`` bad frames into the base port, between the base stand-in's own frames."""
    ids = list(dialect.mavlink_map)
    fuzzer = FrameFuzzer(dialect, ids, _base_templates(), seed=seed, target=(BASE_SYSTEM_ID, COMPANION_COMPONENT_ID),
                         src=(BASE_SYSTEM_ID, BASE_COMPONENT_ID))
    return _run("base", fuzzer, frames, seed)


def _run(port: str, fuzzer: FrameFuzzer, frames: int, seed: int) -> FuzzReport:
    h = MemoryRig()
    try:
        h.upload()
        before = VehicleState.of(h.runtime)
        trips0 = h.standin.logic.watchdog_trips
        wall0 = time.perf_counter()
        t0 = h.t
        sent = 0
        pending: list[bytes] = []
        for _, data in fuzzer.frames(frames):
            pending.append(data)
            if len(pending) < fuzzer.rng.randint(1, 8):
                continue
            chunk = b"".join(pending)
            pending.clear()
            sent += len(chunk)
            h.step(gcs_in=chunk) if port == "gcs" else h.step(base_in=chunk)
        chunk = b"".join(pending)
        sent += len(chunk)
        h.step(gcs_in=chunk) if port == "gcs" else h.step(base_in=chunk)
        for _ in range(100):  # two quiet seconds: what the bad frames left half-done times out
            h.step()
        wall_s = time.perf_counter() - wall0
        rt = h.runtime
        health = rt.base_link.health(h.t)
        tlog = rt.tlog
        return FuzzReport(
            port=port, seed=seed, frames=frames, bytes_sent=sent, kinds=dict(fuzzer.counts), excluded=fuzzer.excluded,
            sim_time_s=h.t - t0, wall_time_s=wall_s, before=before, after=VehicleState.of(rt),
            heartbeats_out=h.counts.get("HEARTBEAT", 0), max_heartbeat_gap_s=h.max_gap_s, messages_out=dict(h.counts),
            ids_fuzzed=dict(fuzzer.ids), ids_handled=tuple(fuzzer.classes),
            base_connected=health.connected, base_bad_frames=health.bad_frames,
            base_last_seq=h.standin.logic.last_seq, commands_sent=rt.base_link.last_seq_sent,
            base_watchdog_trips=h.standin.logic.watchdog_trips - trips0,
            tlog_records=tlog.records if tlog is not None else 0, tlog_skipped=tlog.skipped if tlog is not None else 0,
            handler_failures=sum(rt.handler_failures.values()),
        )
    finally:
        h.close()


def main(argv: list[str] | None = None) -> int:
    """``rover-companion bench fuzz`` (or ``python -m sitl.fuzz_run``): a longer run, its figures as JSON
    (docs/safety.md, Bad input)."""
    import argparse
    import json
    import logging

    parser = argparse.ArgumentParser(prog="python -m sitl.fuzz_run", description=main.__doc__)
    parser.add_argument("--port", choices=("gcs", "base", "both"), default="both")
    parser.add_argument("--frames", type=int, default=1_000_000, help="per port (default 1,000,000)")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)  # the companion logs each refused SETUP_SIGNING
    ok = True
    for port in ("gcs", "base") if args.port == "both" else (args.port,):
        report = (fuzz_gcs if port == "gcs" else fuzz_base)(args.frames, args.seed)
        print(json.dumps(report.summary()), flush=True)
        ok = ok and report.unchanged and report.base_connected and report.max_heartbeat_gap_s <= 1.0 + 2 * STEP_S
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
