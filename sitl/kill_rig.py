"""A lockstep rig for the kill switch: the rover's own program, the world, the base, and a ground station's link.

Owns one simulated vehicle as ``sitl.lockstep`` builds it (a real ``companion.runtime.Runtime`` on
in-memory lines and a ``ManualClock``, the SITL ``World``, the base: the firmware in simavr or the
Python stand-in), driven by a scripted operator instead of a fixed script: ``send`` a MAVLink
message, ``advance_to`` a time, read what came back. What the rig watches is the base's side, not
the companion's intent:

* ``probe``: every change of the base's applied outputs between neutral and driving, with its time
  (simavr: the duty the harness reads from the Timer 4 compare registers every 100 us; the
  stand-in: its applied duty every millisecond);
* ``base_latched``: the kill latch the base itself reports (BASE_STATUS flags, parsed from the
  base's own bytes before the companion reads them);
* ``to_base``: every BASE_KILL and BASE_CLEAR_KILL the companion wrote to the base's line;
* ``sent`` and ``received``: what the companion wrote to the ground-station link (acks, texts,
  mission messages) and what reached the operator (the same, unless the link is the radio model).

The ground-station link is direct (bytes reach the companion at the time they are sent; a message
sent with ``now=True`` is handled in a pass of the loop at once, as the runtime's ``select`` wakes
on it) or ``sitl.radio.RadioLink`` (baud, latency and loss each way; the rig steps to every arrival).
The base's serial line is paced by the base model: simavr's UART takes bytes at 115200 baud
(``sitl.harness.UART_BYTE_TIME_US`` a byte), the stand-in takes them at once.

One clock: simulated time in integer microseconds, shared by the world, the base and the companion.
The companion's own processing takes no simulated time; ``kill_pass_cpu_s`` records the CPU time
of the loop pass that handled each delivered kill on the host (one entry per ``delivered``), and
``store_pass_wall_s`` the wall time of every pass that sent the final MISSION_ACK of an upload and
``write_pass_wall_s`` that of every pass that handed a state file to the companion's port (home at
each arming, an upload's list). With ``state_writes="inline"`` those passes write and fsync the
file themselves (a kill arriving meanwhile waits for it); with ``"thread"`` (the rover's way) the
port's writer thread writes it, and the rig waits for that thread between passes
(``StateDir.settle``), so a result reaches the next pass whatever the host's disk: the run stays
the same every time.
"""

from __future__ import annotations

import dataclasses
import random
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.clock import ManualClock
from companion.io.storage import StateDir, Writer
from companion.mavlink.base_dialect import dialect
from companion.mission.items import Mission
from companion.mission.plan_files import atomic_write_text
from companion.mission.protocol import Peer, item_to_message
from companion.nav.follower import FollowerConfig, build_legs
from companion.nav.geo import LocalFrame
from companion.runtime import Runtime, RuntimeConfig, RuntimeLinks
from companion.safety import KillRequest
from sitl.base_models import SimavrBase, StandinBase
from sitl.base_standin import BaseStandin
from sitl.harness import Out
from sitl.lockstep import sim_param_values
from sitl.lockstep_gcs import GCS_COMPONENT_ID, GCS_SYSTEM_ID, LockstepGcs, Phase
from sitl.memline import MemoryLine
from sitl.radio import Direction, RadioConfig, RadioLink
from sitl.world import World

__all__ = ["EMERGENCY_STOP_MAGIC", "KillRig", "OutputProbe", "kill_message", "is_kill"]

EMERGENCY_STOP_MAGIC = 21196
STEP_US = 10_000  # the world's step between events (its default, 10 ms)
MANUAL_PERIOD_S = 0.05  # MANUAL_CONTROL at 20 Hz while the operator holds the sticks
SETTLE_S = 30.0  # the longest wait for the writer thread between passes (a slow disk, not a hung one)
VEHICLE = Peer(1, 1)


def kill_message(request: KillRequest) -> Any:
    """QGC's Emergency Stop (ARM_DISARM p1=0 p2=21196) or DO_FLIGHTTERMINATION p1=1, as COMMAND_LONG."""
    if request is KillRequest.EMERGENCY_STOP:
        return mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                    0, EMERGENCY_STOP_MAGIC, 0, 0, 0, 0, 0)
    return mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_FLIGHTTERMINATION, 0, 1, 0, 0, 0, 0, 0, 0)


def is_kill(msg: Any) -> bool:
    """A COMMAND_LONG that is one of the two kills."""
    if msg.get_type() != "COMMAND_LONG":
        return False
    if msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
        return msg.param1 < 0.5 and int(msg.param2) == EMERGENCY_STOP_MAGIC
    return msg.command == mavlink.MAV_CMD_DO_FLIGHTTERMINATION and msg.param1 >= 0.5


class OutputProbe:
    """When the base's applied outputs went neutral (both sides zero) or left it, in microseconds."""

    def __init__(self) -> None:
        self.neutral = True  # the base powers on neutral
        self.transitions: list[tuple[int, bool]] = []  # (t_us, neutral from then on)
        self.last_duty: tuple[float, float] = (0.0, 0.0)

    def note(self, t_us: int, neutral: bool, duty: tuple[float, float]) -> None:
        self.last_duty = duty
        if neutral != self.neutral:
            self.neutral = neutral
            self.transitions.append((t_us, neutral))

    def first_neutral_from(self, t_us: int) -> int | None:
        """The first time at or after ``t_us`` the outputs were neutral (None: not yet)."""
        neutral = True  # before the first transition
        for when, value in self.transitions:
            if when > t_us:
                break
            neutral = value
        if neutral:
            return t_us
        return next((when for when, value in self.transitions if when > t_us and value), None)

    def drove_between(self, start_us: int, end_us: int) -> bool:
        """Did the outputs leave neutral in (start_us, end_us]?"""
        return any(start_us < when <= end_us and not neutral for when, neutral in self.transitions)


class _ProbedSimavr(SimavrBase):
    """The firmware in simavr, every ``out`` line (the Timer 4 compare registers) also told to a probe."""

    def __init__(self, probe: OutputProbe) -> None:
        self.probe = probe
        super().__init__()

    def _on_out(self, out: Out) -> None:
        super()._on_out(out)
        self.probe.note(out.t_us, out.left == 0 and out.right == 0, out.duty)


class _ProbedStandin(BaseStandin):
    """The stand-in, its applied duty told to a probe at every millisecond tick."""

    def __init__(self, probe: OutputProbe) -> None:
        super().__init__()
        self.probe = probe

    def tick(self, now_s: float) -> bytes:
        data = super().tick(now_s)
        left, right = self.outputs
        self.probe.note(round(now_s * 1e6), left == 0.0 and right == 0.0, (left, right))
        return data


@dataclass(slots=True)
class Downlink:
    """The ground-station messages of one side of the link, with their times."""

    acks: list[tuple[float, int, int]] = field(default_factory=list)  # (t_s, command, result)
    texts: list[tuple[float, int, str]] = field(default_factory=list)  # (t_s, severity, text)
    mission_acks: list[tuple[float, int, int]] = field(default_factory=list)  # (t_s, mission_type, type)
    requests: list[tuple[float, int, int]] = field(default_factory=list)  # (t_s, mission_type, seq)
    armed: bool = False
    custom_mode: int | None = None
    _mav: Any = None

    def __post_init__(self) -> None:
        self._mav = mavlink.MAVLink(None, srcSystem=GCS_SYSTEM_ID, srcComponent=GCS_COMPONENT_ID)
        self._mav.robust_parsing = True

    def feed(self, data: bytes, now_s: float) -> list[Any]:
        msgs = [m for m in self._mav.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]
        for m in msgs:
            kind = m.get_type()
            if kind == "COMMAND_ACK":
                self.acks.append((now_s, m.command, m.result))
            elif kind == "STATUSTEXT":
                self.texts.append((now_s, m.severity, m.text))
            elif kind == "MISSION_ACK":
                self.mission_acks.append((now_s, m.mission_type, m.type))
            elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
                self.requests.append((now_s, m.mission_type, m.seq))
            elif kind == "HEARTBEAT" and m.get_srcComponent() == 1 and m.type == mavlink.MAV_TYPE_GROUND_ROVER:
                self.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                self.custom_mode = m.custom_mode
        return msgs

    def acks_for(self, command: int, since_s: float) -> list[tuple[float, int, int]]:
        return [a for a in self.acks if a[1] == command and a[0] >= since_s]

    def texts_since(self, since_s: float, fragment: str) -> list[str]:
        return [text for t, _, text in self.texts if t >= since_s and fragment in text]


@dataclass(slots=True)
class _Upload:
    mission: Mission
    items: list[Any]
    started_s: float
    result: int | None = None


class KillRig:
    """See the module docstring.

    :param mission: the mission the setup uploads (and a later ``start_upload`` sends again).
    :param base: ``simavr`` (the firmware) or ``sim`` (the stand-in).
    :param radio: the ground-station link through the radio model; None: direct.
    :param gps_model: the simulated receiver (its preset sets the estimator, as ``sim``).
    :param param_values: vehicle parameters over the preset.
    :param state_writes: ``inline`` (each pass writes what it saves) or ``thread`` (the port's writer
        thread, as on the rover; waited for between passes unless ``settle_writes`` is False).
    :param state_writer: the port's atomic writer (tests make one that blocks or fails).
    """

    def __init__(self, mission: Mission, *, base: str = "simavr", seed: int = 0, radio: RadioConfig | None = None,
                 gps_model: str = "rtk", param_values: dict[str, float] | None = None,
                 state_writes: str = "inline", state_writer: Writer | None = None,
                 settle_writes: bool = True) -> None:
        if state_writes not in ("inline", "thread"):
            raise ValueError(f"state_writes is inline or thread, not {state_writes!r}")
        self.mission = mission
        self.probe = OutputProbe()
        home = mission.home
        legs = build_legs(mission, LocalFrame(home.lat_deg, home.lon_deg), FollowerConfig())
        heading = legs[0].geometry.bearing_deg if legs else 0.0
        base_model = _ProbedSimavr(self.probe) if base == "simavr" else StandinBase(_ProbedStandin(self.probe))
        self.base_name = base
        self.world = World(home.lat_deg, home.lon_deg, seed=seed, gps_model=gps_model,
                           start_heading_deg=heading, base=base_model)
        self.lines = {n: MemoryLine(n) for n in ("gps", "compass", "base", "gcs")}
        self.clock = ManualClock()
        self.radio = RadioLink.from_config(radio, seed=seed) if radio is not None else None
        self.setup = LockstepGcs(mission)
        self.sent = Downlink()  # what the companion wrote to the ground-station link
        self.received = Downlink() if self.radio is not None else self.sent  # what reached the operator
        self.delivered: list[tuple[float, Any]] = []  # kills that reached the companion (t_s, message)
        self.kill_pass_cpu_s: list[float] = []  # per delivered kill: the host CPU time of its loop pass
        self.store_pass_wall_s: list[float] = []  # wall time of each loop pass that sent an upload's final ACK
        self.write_pass_wall_s: list[float] = []  # wall time of each loop pass that handed a state file over
        self.settle_writes = settle_writes and state_writes == "thread"
        self.base_latched = False
        self.base_latch_changes: list[tuple[float, bool]] = []
        self.gps_cut = False  # True: the receiver's bytes no longer reach the companion (an unplugged GPS)
        self.manual: tuple[float, float] | None = None  # (throttle, steering) streamed as MANUAL_CONTROL
        self.upload: _Upload | None = None
        self._answered = 0  # mission requests answered so far
        self._next_manual_s = 0.0
        self._t_us = 0
        self._pending: list[bytes] = []
        self._mav = mavlink.MAVLink(None, srcSystem=GCS_SYSTEM_ID, srcComponent=GCS_COMPONENT_ID)
        self._uplink_mav = mavlink.MAVLink(None, srcSystem=0, srcComponent=0)
        self._uplink_mav.robust_parsing = True
        self._base_mav = dialect.MAVLink(None, srcSystem=0, srcComponent=0)
        self._base_mav.robust_parsing = True
        self._to_base_mav = dialect.MAVLink(None, srcSystem=0, srcComponent=0)
        self._to_base_mav.robust_parsing = True
        self.to_base: list[tuple[float, str]] = []  # (t_s, BASE_KILL or BASE_CLEAR_KILL) the companion wrote
        self._state_dir = tempfile.TemporaryDirectory(prefix="rover-kill-")
        values = sim_param_values("companion", gps_model, param_values)
        config = RuntimeConfig(gcs_urls=[], state_dir=self._state_dir.name, param_defaults=values, tlog=False)
        lines = self.lines
        port = StateDir(self._state_dir.name, writer=state_writer or atomic_write_text, epoch_s=self.clock.epoch_s,
                        background=state_writes == "thread")
        self.runtime = Runtime(config, clock=self.clock,
                               links=RuntimeLinks(gcs=[lines["gcs"]], gps=lines["gps"], base=lines["base"],
                                                  compass=lines["compass"]), state_dir=port)
        self.runtime.start()

    # ---- time -----------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        return self._t_us / 1e6

    @property
    def t_us(self) -> int:
        return self._t_us

    def advance_to(self, t_s: float) -> None:
        """Run the world, the base and the companion up to ``t_s`` (in steps of at most 10 ms, and
        to every radio arrival)."""
        self.advance_until(lambda: False, t_s)

    def advance_until(self, done: Callable[[], bool], t_s: float) -> bool:
        """Step until ``done()`` (checked after every step) or ``t_s``; True when ``done`` held."""
        target_us = round(t_s * 1e6)
        while self._t_us < target_us:
            next_us = min(target_us, self._t_us + STEP_US)
            if self.radio is not None:
                for d in Direction:
                    arrival = self.radio.next_arrival_s(d)
                    if arrival is not None:
                        arrival_us = max(self._t_us + 1, int(arrival * 1e6 + 0.999))  # not before it arrived
                        next_us = min(next_us, arrival_us)
            self._step(next_us)
            if done():
                return True
        return done()

    def _step(self, next_us: int) -> None:
        dt_us = next_us - self._t_us
        self._t_us = next_us
        now = self.t_s
        self.clock.set(now)
        world = self.world
        world.step(dt_us / 1e6)
        gps = world.gps_bytes()
        if not self.gps_cut:
            self.lines["gps"].feed(gps)
        self.lines["compass"].feed(world.compass_bytes())
        base_bytes = world.base_bytes()
        self._watch_base(base_bytes, now)
        self.lines["base"].feed(base_bytes)
        up = self.setup.poll(now)
        if up:
            self._pending.append(up)
        if self.manual is not None and now >= self._next_manual_s:
            self._next_manual_s = now + MANUAL_PERIOD_S
            throttle, steering = self.manual
            self._queue(mavlink.MAVLink_manual_control_message(1, 0, int(steering * 1000), int(throttle * 1000),
                                                               0, 0))
        self._flush_uplink(now)
        self._service(now)

    def _flush_uplink(self, now: float) -> None:
        data = b"".join(self._pending)
        self._pending.clear()
        if self.radio is not None:
            if data:
                self.radio.send(Direction.TO_VEHICLE, data, now)
            data = self.radio.receive(Direction.TO_VEHICLE, now)
        if data:
            self._watch_uplink(data, now)
            self.lines["gcs"].feed(data)

    def _service(self, now: float) -> None:
        cpu0 = time.thread_time()  # CPU time, not wall: other processes on the host do not count
        handed_before = self.runtime.state_dir.handed_over
        wall0 = time.perf_counter()
        self.runtime.service(now)
        cpu_s = time.thread_time() - cpu0
        wall_s = time.perf_counter() - wall0
        if self.runtime.state_dir.handed_over > handed_before:
            self.write_pass_wall_s.append(wall_s)
        if self.settle_writes:  # outside the pass: the loop never waited for this
            self.runtime.state_dir.settle(SETTLE_S)
        new_kills = len(self.delivered) - len(self.kill_pass_cpu_s)
        if new_kills > 0:  # this pass handled them
            self.kill_pass_cpu_s += [cpu_s] * new_kills
        acks_before = len(self.sent.mission_acks)
        to_base = self.lines["base"].take()
        if to_base:
            self._watch_to_base(to_base, now)
            self.world.base_receive(to_base)
        down = self.lines["gcs"].take()
        if down:
            self.sent.feed(down, now)
            if len(self.sent.mission_acks) > acks_before:  # this pass answered an upload (inline: wrote it)
                self.store_pass_wall_s.append(wall_s)
        if self.radio is not None:
            if down:
                self.radio.send(Direction.TO_GCS, down, now)
            down = self.radio.receive(Direction.TO_GCS, now)
            if down:
                self.received.feed(down, now)
        if down:
            self.setup.receive(down, now)
            self._answer_upload(now)

    def use_radio(self, config: RadioConfig, seed: int = 0) -> None:
        """From now on the ground-station link is the radio model (what reaches the operator starts afresh)."""
        self.radio = RadioLink.from_config(config, seed=seed)
        self.received = Downlink()

    # ---- the operator's side ----------------------------------------------------------------
    def _queue(self, msg: Any) -> None:
        self._pending.append(bytes(msg.pack(self._mav)))

    def send(self, msg: Any, now: bool = False) -> None:
        """Send ``msg`` to the vehicle at the current time. ``now``: on a direct link, the companion
        handles it in a pass of its loop at once (its arrival is this instant); else it goes with
        the next step (and on the radio, into the uplink now)."""
        if self.radio is not None:
            self.radio.send(Direction.TO_VEHICLE, bytes(msg.pack(self._mav)), self.t_s)
            return
        self._queue(msg)
        if now:
            self._flush_uplink(self.t_s)
            self._service(self.t_s)

    def command(self, command: int, *params: float, now: bool = False) -> None:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self.send(mavlink.MAVLink_command_long_message(1, 1, command, 0, *p), now=now)

    def command_until_acked(self, command: int, *params: float, repeat_s: float = 0.5,
                            timeout_s: float = 10.0) -> int | None:
        """Send a command, again every ``repeat_s`` until its COMMAND_ACK reaches the operator;
        returns the result (None: no ack within ``timeout_s``)."""
        since = self.t_s
        deadline = since + timeout_s
        while self.t_s < deadline:
            self.command(command, *params)
            if self.advance_until(lambda: bool(self.received.acks_for(command, since)),
                                  min(deadline, self.t_s + repeat_s)):
                return self.received.acks_for(command, since)[0][2]
        return None

    def arm(self, timeout_s: float = 20.0) -> bool:
        return self.command_until_acked(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1,
                                        timeout_s=timeout_s) == mavlink.MAV_RESULT_ACCEPTED

    def set_mode(self, custom_mode: int) -> int | None:
        return self.command_until_acked(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                        custom_mode)

    def wait_started(self, timeout_s: float = 120.0) -> bool:
        """Let the scripted setup upload the mission, arm and switch to AUTO (as ``sim`` does)."""
        return self.advance_until(lambda: self.setup.phase in (Phase.STARTED, Phase.FAILED),
                                  self.t_s + timeout_s) and self.setup.phase == Phase.STARTED

    def wait_driving(self, timeout_s: float) -> bool:
        """Step until the base applies a non-neutral duty."""
        return self.advance_until(lambda: not self.probe.neutral, self.t_s + timeout_s)

    def start_upload(self, mission: Mission | None = None) -> None:
        """Begin a mission upload (MISSION_COUNT; every MISSION_REQUEST_INT is answered as it comes)."""
        mission = mission if mission is not None else self.mission
        items = [mission.home, *mission.items]
        self.upload = _Upload(mission, items, self.t_s)
        self._answered = len(self.received.requests)
        self.send(mavlink.MAVLink_mission_count_message(1, 1, len(items), mavlink.MAV_MISSION_TYPE_MISSION))

    def _answer_upload(self, now: float) -> None:
        upload = self.upload
        if upload is None or upload.result is not None:
            return
        for t, mission_type, result in self.received.mission_acks:
            if t >= upload.started_s and mission_type == mavlink.MAV_MISSION_TYPE_MISSION:
                upload.result = result
                return
        requests = self.received.requests
        for t, mission_type, seq in requests[self._answered:]:
            if t >= upload.started_s and mission_type == mavlink.MAV_MISSION_TYPE_MISSION and 0 <= seq < len(
                    upload.items):
                item = dataclasses.replace(upload.items[seq], seq=seq)
                self.send(item_to_message(item, peer=VEHICLE, mission_type=mission_type))
        self._answered = len(requests)

    # ---- what the rig watches -----------------------------------------------------------------
    def _watch_uplink(self, data: bytes, now: float) -> None:
        for m in self._uplink_mav.parse_buffer(data) or []:
            if m.get_type() != "BAD_DATA" and is_kill(m):
                self.delivered.append((now, m))

    def _watch_to_base(self, data: bytes, now: float) -> None:
        for m in self._to_base_mav.parse_buffer(data) or []:
            kind = m.get_type()
            if kind in ("BASE_KILL", "BASE_CLEAR_KILL"):
                self.to_base.append((now, kind))

    def _watch_base(self, data: bytes, now: float) -> None:
        if not data:
            return
        for m in self._base_mav.parse_buffer(data) or []:
            if m.get_type() == "BASE_STATUS":
                latched = bool(m.flags & dialect.BASE_STATUS_FLAGS_KILLED)
                if latched != self.base_latched:
                    self.base_latched = latched
                    self.base_latch_changes.append((now, latched))

    @property
    def motors_off(self) -> bool:
        return self.probe.neutral

    def close(self) -> None:
        try:
            self.runtime.close()
        finally:
            if isinstance(self.world.base, SimavrBase):
                self.world.base.close()
            self._state_dir.cleanup()

    def __enter__(self) -> KillRig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def seeded(seed: int, what: str) -> random.Random:
    """A generator of its own for each use of the seed (the kill moments, the variants)."""
    return random.Random(f"kill-bench/{seed}/{what}")
