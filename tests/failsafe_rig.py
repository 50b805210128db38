"""Test scaffolding: the rover's own program in lockstep with the simulated world, and a pymavlink ground station.

``Rig`` builds what ``sitl.lockstep`` builds (a real ``companion.runtime.Runtime`` on in-memory lines and a
``ManualClock``, the SITL ``World`` with the base stand-in or the firmware under simavr) and drives it
50 ms at a time. The scripted ground station (``sitl.lockstep_gcs.LockstepGcs``: heartbeats, fence and
mission upload, arm, AUTO) starts the mission as an operator does; ``command`` sends more COMMAND_LONGs
as pymavlink packs them, and every HEARTBEAT, SYS_STATUS, BATTERY_STATUS, STATUSTEXT and COMMAND_ACK the
vehicle sends is kept.
Nothing waits for the wall clock: a run is as fast as the CPU, and the same every time.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.clock import ManualClock
from companion.mission.items import Mission, MissionItem
from companion.runtime import Runtime, RuntimeConfig, RuntimeLinks
from companion.vehicle import FlightMode
from sitl.base_models import SimavrBase
from sitl.base_standin import BaseStandin
from sitl.battery import PackModel
from sitl.compass import Compass
from sitl.lockstep_gcs import LockstepGcs, Phase
from sitl.memline import MemoryLine
from sitl.world import World

STEP_S = 0.05
GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = 190


@dataclass(frozen=True, slots=True)
class Ack:
    command: int
    result: int
    t_s: float


class Rig:
    """One run; ``step``/``run_until`` advance it, the lists record what the ground station heard."""

    def __init__(self, mission: Mission, params: Mapping[str, float], *, fence: tuple[MissionItem, ...] = (),
                 base: str = "sim", seed: int = 3, gps_model: str = "rtk", start: bool = True,
                 battery: PackModel | None = None) -> None:
        home = mission.home
        self.world = World(home.lat_deg, home.lon_deg, seed=seed, gps_model=gps_model, compass=Compass(seed),
                           base=SimavrBase() if base == "simavr" else BaseStandin(), battery=battery)
        self.lines = {n: MemoryLine(n) for n in ("gps", "compass", "base", "gcs")}
        self.gcs = LockstepGcs(mission, fence=fence)
        self._script_arms = start
        if not start:
            self.gcs._next_arm_s = math.inf  # the script only uploads; the test arms and selects modes itself
        self.clock = ManualClock()
        self._state_dir = tempfile.TemporaryDirectory(prefix="rover-failsafe-")
        config = RuntimeConfig(gcs_urls=[], state_dir=self._state_dir.name, param_defaults=dict(params), tlog=False)
        links = RuntimeLinks(gcs=[self.lines["gcs"]], gps=self.lines["gps"], base=self.lines["base"],
                             compass=self.lines["compass"])
        self.runtime = Runtime(config, clock=self.clock, links=links)
        self.runtime.start()
        self.vehicle = self.runtime.vehicle
        self.t_s = 0.0
        self._mav = mavlink.MAVLink(None, srcSystem=GCS_SYSTEM_ID, srcComponent=GCS_COMPONENT_ID)
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._out: list[bytes] = []
        self.heartbeats: list[tuple[float, Any]] = []
        self.sys_status: list[tuple[float, Any]] = []
        self.battery_status: list[tuple[float, Any]] = []
        self.texts: list[tuple[float, str]] = []
        self.acks: list[Ack] = []
        self.other: list[tuple[float, Any]] = []  # every other message the vehicle sent, with its time
        self.streams_requested = False
        self.gcs_silent = False  # True: nothing the ground station sends reaches the vehicle
        self.compass_silent = False  # True: the compass's lines stop reaching the companion (a pulled cable)

    def close(self) -> None:
        self.runtime.close()
        if isinstance(self.world.base, SimavrBase):
            self.world.base.close()
        self._state_dir.cleanup()

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----- the ground station ---------------------------------------------------------------------
    def command(self, command: int, *params: float) -> None:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self._out.append(mavlink.MAVLink_command_long_message(1, 1, command, 0, *p).pack(self._mav))

    def arm(self, force: bool = False) -> None:
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 2989.0 if force else 0.0)

    def set_mode(self, mode: FlightMode) -> None:
        self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, float(int(mode)))

    def acks_of(self, command: int, since_s: float = 0.0) -> list[int]:
        return [a.result for a in self.acks if a.command == command and a.t_s >= since_s]

    def said(self, fragment: str, since_s: float = 0.0) -> list[float]:
        """When a STATUSTEXT holding ``fragment`` arrived (since ``since_s``)."""
        return [t for t, text in self.texts if fragment in text and t >= since_s]

    def last_sys_status(self) -> Any:
        return self.sys_status[-1][1]

    def last_heartbeat(self) -> Any:
        return self.heartbeats[-1][1]

    # ----- time -----------------------------------------------------------------------------------
    def step(self) -> None:
        self.t_s += STEP_S
        t = round(self.t_s, 6)
        self.clock.set(t)
        world, lines = self.world, self.lines
        world.step(STEP_S)
        lines["gps"].feed(world.gps_bytes())
        compass = world.compass_bytes()
        if not self.compass_silent:
            lines["compass"].feed(compass)
        lines["base"].feed(world.base_bytes())
        up = self.gcs.poll(t)
        if self.gcs.phase == Phase.ARM and not self._script_arms:
            self.gcs.phase = Phase.STARTED  # uploads done: from here the script only says HEARTBEAT
        if not self.streams_requested and t >= 1.0:
            self.streams_requested = True  # the script stopped every stream; SYS_STATUS at 4 Hz again
            self._out.append(mavlink.MAVLink_request_data_stream_message(
                1, 1, mavlink.MAV_DATA_STREAM_EXTENDED_STATUS, 4, 1).pack(self._mav))
        up += b"".join(self._out)
        self._out.clear()
        if not self.gcs_silent:
            lines["gcs"].feed(up)
        self.runtime.service(t)
        world.base_receive(lines["base"].take())
        down = lines["gcs"].take()
        self.gcs.receive(down, t)
        for msg in self._parser.parse_buffer(down) or []:
            kind = msg.get_type()
            if kind == "HEARTBEAT":
                self.heartbeats.append((t, msg))
            elif kind == "SYS_STATUS":
                self.sys_status.append((t, msg))
            elif kind == "BATTERY_STATUS":
                self.battery_status.append((t, msg))
            elif kind == "STATUSTEXT":
                self.texts.append((t, msg.text))
            elif kind == "COMMAND_ACK":
                self.acks.append(Ack(msg.command, msg.result, t))
            else:
                self.other.append((t, msg))

    def run_for(self, seconds: float) -> None:
        end = self.t_s + seconds
        while self.t_s < end - 1e-9:
            self.step()

    def run_until(self, done: Callable[[], bool], timeout_s: float, what: str) -> float:
        end = self.t_s + timeout_s
        while self.t_s < end:
            self.step()
            if done():
                return self.t_s
        raise AssertionError(f"not {what} within {timeout_s} s (t={self.t_s:.2f} s); "
                             f"texts: {[text for _, text in self.texts[-8:]]}")

    def driving(self) -> bool:
        return self.vehicle.armed and self.vehicle.mode == FlightMode.AUTO and self.world.speed_mps > 0.3
