"""The simulated world on one clock: rover physics, GPS receiver, compass and base stand-in.

This module owns the simulated side of SITL as byte streams, so that the companion can run its
real runtime against it: ``World`` advances the physics with the base's applied outputs, feeds the
truth to the GPS and compass models, and queues the bytes each device would put on its serial
line (NMEA from the GPS, ``$HCHDT`` lines from the compass at 20 Hz, MAVLink from the base);
bytes the companion writes to the base go in through ``base_receive``. It reads no clock and does
no IO, so the lockstep runner can step it as fast as the CPU allows.

``run_world_realtime`` is the real-time runner: it steps a world at the wall clock times a
speed-up and pumps its bytes to and from given file descriptors (pty masters from ``make_pty``;
it creates nothing itself). The companion opens the pty slaves as it opens /dev/ttyACM0 on the
rover; ``PtyLine`` is such a device under a stable name that can be unplugged and plugged back. It
reads the base's line before every step and sleeps in ``select`` between steps, so bytes from the
companion are taken as they come. It never advances its clock by more than one step at a time: a
world that falls behind the wall clock x speed-up (kept from running, or waiting for the
companion) runs late from there on (``RealtimeStats.late_s``; the effective speed-up is
``sim_s / wall_s``) rather than catching up in a burst of steps, which the companion would see as
its clock jumping and as deadlines missed that the rover, whose clock never jumps, cannot miss.

Clock note: the base's 500 ms watchdog runs in simulated time. In ``rover-companion sitl`` the
companion runs on the world's time through a shared clock (``companion.io.simclock``), and the
world waits for a companion that has not processed its time or read its bytes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import math
import os
import select
import termios
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Protocol

from companion.io.simclock import LINES, SharedSimClock
from companion.nav.geo import LocalFrame
from sitl.base_models import SteppedBase
from sitl.base_standin import BaseStandin
from sitl.battery import PackModel
from sitl.compass import Compass
from sitl.gps import GPS_MODELS, GpsModelSpec, GpsReceiver, nmea_sentence
from sitl.mpu9255_sim import SimMpu9255
from sitl.physics import RoverParams, RoverPhysics, RoverState
from sitl.rover_draw import RoverDraw, rover_for
from sitl.rtk import RtkEngine
from sitl.ublox_sim import UbloxIdentity

__all__ = [
    "PtyLine",
    "RealtimeStats",
    "World",
    "format_hdt",
    "make_pty",
    "run_world_realtime",
]

DEFAULT_STEP_S = 0.01
MAX_BUFFER_BYTES = 64 * 1024  # per stream, when nobody drains it
BATTERY_MV = 12600
MOTOR_FULL_DUTY_A = 9.0  # crude current model: idle + this x |duty| (ACS758 readings in BASE_STATUS)
MOTOR_IDLE_A = 0.4
COMPANION_POLL_S = 0.001  # how often a world waiting for the companion looks again
MAX_WAIT_S = 0.02  # longest sleep between checks of the stop event


def format_hdt(heading_deg: float, talker: str = "HC") -> bytes:
    """``$HCHDT,x.x,T*hh`` with one decimal, as small compass modules send it."""
    text = f"{heading_deg % 360.0:.1f}"
    if text == "360.0":
        text = "0.0"
    key = (talker, text)
    sentence = _HDT_SENTENCES.get(key)
    if sentence is None:
        sentence = _HDT_SENTENCES[key] = nmea_sentence(f"{talker}HDT,{text},T")
    return sentence


_HDT_SENTENCES: dict[tuple[str, str], bytes] = {}  # at most 3600 headings a talker: 20 lines a second each run


class _Stream:
    """Bytes one device has put on its line and nobody has taken yet (oldest dropped when full)."""

    __slots__ = ("buf", "limit", "dropped_bytes")

    def __init__(self, limit: int) -> None:
        self.buf = bytearray()
        self.limit = limit
        self.dropped_bytes = 0

    def put(self, data: bytes) -> None:
        buf = self.buf
        buf += data
        excess = len(buf) - self.limit
        if excess > 0:
            del buf[:excess]
            self.dropped_bytes += excess

    def take(self) -> bytes:
        if not self.buf:
            return b""
        data = bytes(self.buf)
        self.buf.clear()
        return data


class World:
    """The simulated rover and its devices, advanced by ``step(dt_s)``.

    :param origin_lat_deg: origin of the local east-north frame (the mission's home).
    :param seed: seeds the physics, GPS and compass (each from its own stream).
    :param gps_model: a key of ``sitl.gps.GPS_MODELS`` or a ``GpsModelSpec``.
    :param gps_rate_hz: receiver epoch rate, 1-5 Hz.
    :param gps_protocol: what the receiver sends: "nmea" (GGA + RMC) or "ubx" (the NEO-6M's NAV set).
    :param gps_ublox: the u-blox model the receiver answers UBX configuration as (``sitl.ublox_sim``);
        ``gps_factory_start`` starts it at its factory defaults (1 Hz NMEA) (``sitl.gps.GpsReceiver``).
    :param start_utc: UTC at simulated time 0 (the GPS's clock).
    :param start_e_m: start position east of the origin; ``start_n_m`` north of it.
    :param start_heading_deg: start heading, degrees clockwise from true north.
    :param alt_m: altitude reported by the GPS (the ground is flat).
    :param compass: the compass model (default ``Compass(seed)``: 20 Hz, 2 degrees noise, 3-5
        degrees of residual bias); its readings go out as ``$HCHDT``.
    :param base: the base (default: the Python stand-in booted at time 0; or a
        :class:`sitl.base_models.SimavrBase`, the firmware in simavr stepped with this world).
    :param max_buffer_bytes: bytes kept per stream when nobody drains it.
    :param battery: a pack the motors drain (``sitl.battery.PackModel``); None: a full pack that only
        ``set_battery_mv`` changes.
    :param rtk: the ``rtk`` receiver's RTK engine (``sitl.rtk``): RTK fixed only while corrections
        arrive through ``gps_receive``; None: the receiver model as it is.
    :param physics: the rover: "drawn" (default: this seed's rover, ``sitl.rover_draw``: its physics, the
        receiver's latency and the pack's voltage, which its motors' speed follows) or "nominal" (the old
        fixed rover the companion's defaults describe); or a ``RoverDraw``. ``params`` replaces its physics.
    """

    def __init__(
        self,
        origin_lat_deg: float,
        origin_lon_deg: float,
        *,
        seed: int = 0,
        gps_model: str | GpsModelSpec = "neo6m",
        gps_rate_hz: float = 5.0,
        gps_protocol: str = "nmea",
        gps_ublox: UbloxIdentity | None = None,
        gps_factory_start: bool = False,
        start_utc: datetime | None = None,
        start_e_m: float = 0.0,
        start_n_m: float = 0.0,
        start_heading_deg: float = 0.0,
        alt_m: float = 0.0,
        params: RoverParams | None = None,
        compass: Compass | None = None,
        base: SteppedBase | None = None,
        max_buffer_bytes: int = MAX_BUFFER_BYTES,
        battery: PackModel | None = None,
        rtk: RtkEngine | None = None,
        imu: SimMpu9255 | None = None,
        physics: str | RoverDraw = "drawn",
    ) -> None:
        self.frame = LocalFrame(origin_lat_deg, origin_lon_deg)
        draw = physics if isinstance(physics, RoverDraw) else rover_for(physics, seed)
        self.rover_draw = draw
        self.physics = RoverPhysics(
            params if params is not None else draw.params, seed=seed,
            state=RoverState(e_m=start_e_m, n_m=start_n_m, heading_deg=start_heading_deg % 360.0),
        )
        if isinstance(gps_model, str):
            if gps_model not in GPS_MODELS:
                raise ValueError(f"unknown GPS model {gps_model!r}; known: {sorted(GPS_MODELS)}")
            gps_model = GPS_MODELS[gps_model]
        latency_s = draw.gps_latency_s(gps_model.name, gps_model.latency_s)
        if latency_s != gps_model.latency_s:
            gps_model = dataclasses.replace(gps_model, latency_s=latency_s)
        self.gps = GpsReceiver(
            gps_model,
            seed=seed,
            rate_hz=gps_rate_hz,
            start_utc=start_utc,
            origin_lat_deg=origin_lat_deg,
            origin_lon_deg=origin_lon_deg,
            protocol=gps_protocol,
            rtk=rtk,
            ublox=gps_ublox,
            factory_start=gps_factory_start,
        )
        self.compass = compass if compass is not None else Compass(seed)
        self.imu = imu  # the simulated MPU-9255 on the companion's I2C bus, fed the truth each step
        self.base: SteppedBase = base if base is not None else BaseStandin()
        self.alt_m = alt_m
        # What the base's ADC reads of the pack (the firmware under simavr on its ADC pin, through the
        # divider): a full 3S LiPo, unless a test lowers it (set_battery_mv) or a pack model drains it.
        self.battery_mv = BATTERY_MV if draw.physics == "nominal" else round(draw.battery_v * 1000.0)
        self._speed_at_mv = None if draw.physics == "nominal" else draw.battery_v * 1000.0
        self.battery = battery
        self._t_us = 0  # integer microseconds: steps of 0.01 or 0.05 s add up exactly
        self._push_until_us: int | None = None
        self.t_s = 0.0
        self.steps = 0
        self.last_compass_deg: float | None = None
        self._gps_out = _Stream(max_buffer_bytes)
        self._compass_out = _Stream(max_buffer_bytes)
        self._base_out = _Stream(max_buffer_bytes)

    # ---- time ----
    def step(self, dt_s: float) -> None:
        """Advance simulated time by ``dt_s``: the physics with the base's outputs, then the devices."""
        dt_us = round(dt_s * 1e6)
        if dt_us <= 0:
            raise ValueError(f"dt_s must be positive: {dt_s}")
        base = self.base
        physics = self.physics
        left, right = base.outputs
        physics.set_duty(left, right)
        if self._speed_at_mv is not None:  # the motors' speed goes with the pack's voltage
            physics.supply_scale = self.battery_mv / self._speed_at_mv
        state = physics.step(dt_us / 1e6)
        self._t_us += dt_us
        if self._push_until_us is not None and self._t_us >= self._push_until_us:
            physics.push(0.0, 0.0)
            self._push_until_us = None
        t_s = self.t_s = self._t_us / 1e6
        self.steps += 1
        lat_deg, lon_deg = self.frame.to_ll(state.e_m, state.n_m)
        vel_e_mps, vel_n_mps = state.velocity_en_mps()
        data = self.gps.step(t_s, lat_deg, lon_deg, self.alt_m, vel_e_mps, vel_n_mps)
        if data:
            self._gps_out.put(data)
        heading_deg = self.compass.sample(t_s, state.heading_deg)
        if heading_deg is not None:
            self.last_compass_deg = heading_deg
            self._compass_out.put(format_hdt(heading_deg))
        left, right = base.outputs
        if self.imu is not None:  # the duty the motors ran at this step: their current's field
            self.imu.advance(t_s, state.heading_deg, state.speed_mps, (left, right))
        left_ca, right_ca = _current_ca(left), _current_ca(right)
        if self.battery is not None:
            self.battery_mv = self.battery.step((abs(left_ca) + abs(right_ca)) / 100.0, dt_us / 1e6)
        base.set_measurements(self.battery_mv, left_ca, right_ca)
        data = base.tick(t_s)
        if data:
            self._base_out.put(data)

    # ---- the serial lines ----
    def gps_bytes(self) -> bytes:
        """NMEA the GPS receiver sent since the last call."""
        return self._gps_out.take()

    def compass_bytes(self) -> bytes:
        """``$HCHDT`` lines the compass sent since the last call."""
        return self._compass_out.take()

    def base_bytes(self) -> bytes:
        """MAVLink the base sent (heartbeat, status) since the last call."""
        return self._base_out.take()

    def gps_receive(self, data: bytes) -> None:
        """Bytes the companion wrote to the GPS receiver's port (RTCM3 corrections), arriving now."""
        if data:
            self.gps.receive(data, self.t_s)

    def base_receive(self, data: bytes) -> None:
        """Bytes the companion wrote to the base's serial line, arriving now."""
        if data:
            self.base.receive(data, self.t_s)

    @property
    def dropped_bytes(self) -> int:
        """Bytes lost from the outgoing streams because nobody took them."""
        return self._gps_out.dropped_bytes + self._compass_out.dropped_bytes + self._base_out.dropped_bytes

    # ---- truth ----
    @property
    def state(self) -> RoverState:
        """The physics state (live object: read, do not modify)."""
        return self.physics.state

    def position_en(self) -> tuple[float, float]:
        s = self.physics.state
        return s.e_m, s.n_m

    def position_ll(self) -> tuple[float, float]:
        s = self.physics.state
        return self.frame.to_ll(s.e_m, s.n_m)

    @property
    def heading_deg(self) -> float:
        return self.physics.state.heading_deg

    @property
    def speed_mps(self) -> float:
        return self.physics.state.speed_mps

    @property
    def distance_m(self) -> float:
        return self.physics.distance_m

    @property
    def outputs(self) -> tuple[float, float]:
        """The base's applied (left, right) duty, driving the physics in the next step."""
        return self.base.outputs

    @property
    def led(self) -> tuple[bool, bool, bool]:
        """The base's status light now, (red, green, blue): the stand-in's state or the firmware's pins."""
        return self.base.led(self.t_s)

    def push(self, east_m: float, north_m: float, duration_s: float) -> None:
        """Push the rover (east_m, north_m) over the next ``duration_s`` at a steady speed, as a person shoving it
        would (``RoverPhysics.push``): the receiver sees the motion, its positions and its Doppler velocity."""
        if not duration_s > 0.0:
            raise ValueError(f"a push takes some time: {duration_s}")
        self.physics.push(east_m / duration_s, north_m / duration_s)
        self._push_until_us = self._t_us + round(duration_s * 1e6)

    def set_estop_input(self, active: bool) -> None:
        """Press (True) or release the base's hardware e-stop input."""
        self.base.set_estop_input(active, self.t_s)

    def set_battery_mv(self, battery_mv: int) -> None:
        """The pack's voltage from the next step on (a sagging or failing battery; a pack model, if any, sets
        it again at every step)."""
        self.battery_mv = int(battery_mv)


def _current_ca(duty: float) -> int:
    if duty == 0.0:
        return 0
    return round(math.copysign(MOTOR_IDLE_A + MOTOR_FULL_DUTY_A * abs(duty), duty) * 100.0)


# ---------------------------------------------------------------------------------------------
# real time


_TERMIOS_BAUDS = {getattr(termios, f"B{b}"): b for b in (1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200, 230400,
                                                         460800, 921600) if hasattr(termios, f"B{b}")}


def pty_baud(master_fd: int) -> int | None:
    """The baud the companion set on a pty's slave (pyserial's termios), read at the master: Linux keeps one
    termios for the pair and answers the master's tcgetattr with the slave's. None: not a standard baud, or
    the descriptor is gone."""
    try:
        return _TERMIOS_BAUDS.get(termios.tcgetattr(master_fd)[5])  # ospeed
    except (termios.error, OSError):
        return None


def make_pty(link: str | os.PathLike[str] | None = None) -> tuple[int, str]:
    """A pty pair for one simulated serial line: (master fd, slave path).

    The slave is set to raw mode (no echo, no line editing, no CR/LF translation) and closed, so
    the companion can open it like a serial device; the master is non-blocking. ``link`` makes
    (or replaces) a symlink to the slave, a stable name for the companion's config.
    """
    master_fd, slave_fd = os.openpty()
    try:
        tty.setraw(slave_fd)
        slave_path = os.ttyname(slave_fd)
    finally:
        os.close(slave_fd)
    os.set_blocking(master_fd, False)
    if link is not None:
        path = Path(link)
        if path.is_symlink() or path.exists():
            path.unlink()
        path.symlink_to(slave_path)
    return master_fd, slave_path


class PtyLine:
    """A simulated serial device under a stable name that can be unplugged and plugged back in.

    The companion opens ``link``, a symlink to a pty slave, as it opens /dev/ttyACM0 (or a udev
    by-id name) on the rover. ``unplug`` removes the name and closes the master: the companion's
    open port hangs up (its reads fail, as when a USB cable is pulled) and reopening finds no
    device. ``plug`` makes a new pty under the same name. Both are requests, safe to make from a
    signal handler or another thread; the world's thread carries them out (``apply``).
    """

    def __init__(self, link: str | os.PathLike[str]) -> None:
        self.link = Path(link)
        self.fd: int | None = None
        self.slave_path: str | None = None
        self._want_plugged = True
        self.unplugs = 0
        self.apply()

    @property
    def plugged(self) -> bool:
        return self.fd is not None

    def unplug(self) -> None:
        self._want_plugged = False

    def plug(self) -> None:
        self._want_plugged = True

    def apply(self) -> bool:
        """Carry out a pending unplug or plug; True when the descriptor changed."""
        if self._want_plugged == self.plugged:
            return False
        if self._want_plugged:
            self.fd, self.slave_path = make_pty(self.link)
        else:
            self.close()
            self.unplugs += 1
        return True

    def close(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.link.unlink()
        if self.fd is not None:
            with contextlib.suppress(OSError):
                os.close(self.fd)
            self.fd = None


class StopEvent(Protocol):
    def is_set(self) -> bool: ...


@dataclass(slots=True)
class RealtimeStats:
    """What a real-time run did."""

    steps: int = 0
    sim_s: float = 0.0
    """Simulated time run."""
    wall_s: float = 0.0
    max_lag_s: float = 0.0
    """Most simulated time the world was behind the wall clock x speed-up (CPU too slow)."""
    bytes_out: dict[str, int] = field(default_factory=dict)
    """Bytes written, per stream ('gps', 'compass', 'base')."""
    dropped_bytes: dict[str, int] = field(default_factory=dict)
    """Bytes the pty did not take (nobody reading), per stream."""
    base_bytes_in: int = 0
    companion_waits: int = 0
    """Passes in which the world waited for the companion to catch up (shared clock only): for its
    time, or for it to read what the world wrote."""
    late_s: float = 0.0
    """Simulated time the world ran late: behind the wall clock x speed-up by more than a step, it
    goes on from where it is instead of catching up (``sim_s / wall_s`` is the speed-up it kept)."""
    late_passes: int = 0
    """Passes that found the world more than a step behind and dropped that time."""


def _write(fd: int, data: bytes) -> int:
    """Write what the pty takes now; the rest is lost, as on a UART nobody reads."""
    try:
        return os.write(fd, data)
    except (BlockingIOError, InterruptedError):
        return 0
    except OSError as exc:
        if exc.errno == errno.EIO:  # no slave open
            return 0
        raise


def run_world_realtime(
    world: World,
    gps_fd: int,
    compass_fd: int | None,
    base_fd: int | PtyLine,
    speedup: float = 1.0,
    stop_event: StopEvent | None = None,
    *,
    step_s: float = DEFAULT_STEP_S,
    max_sim_s: float | None = None,
    clock: Callable[[], float] = time.monotonic,
    shared_clock: SharedSimClock | None = None,
    on_step: Callable[[World], None] | None = None,
) -> RealtimeStats:
    """Step ``world`` in real time (x ``speedup``) and pump its bytes through the descriptors.

    ``gps_fd`` gets the GPS's NMEA, ``compass_fd`` the compass's ``$HCHDT`` (None: discarded; the
    same fd as ``gps_fd`` mixes both on one line), ``base_fd`` carries the base's MAVLink both
    ways; a ``PtyLine`` there can be unplugged and plugged back while the world runs (unplugged,
    the base hears nothing and what it sends is lost). Runs until ``stop_event.is_set()`` or
    ``max_sim_s`` of simulated time; returns stats. ``on_step(world)`` is called after every step
    (the truth file).
    The descriptors are set non-blocking and are not closed. With ``shared_clock`` the world
    publishes its time and the bytes written per line after every step (the companion's clock)
    and waits while it is more than ``MAX_WORLD_LEAD_S`` ahead of the time the companion has
    processed up to, or of a byte the companion has not read yet (``companion.io.simclock``).
    """
    if not (speedup > 0.0 and math.isfinite(speedup)):
        raise ValueError(f"speedup must be positive: {speedup}")
    if not step_s > 0.0:
        raise ValueError(f"step_s must be positive: {step_s}")
    if stop_event is None and max_sim_s is None:
        raise ValueError("give stop_event or max_sim_s, or the run never ends")
    now = clock
    base_line = base_fd if isinstance(base_fd, PtyLine) else None
    line_fd: int | None = base_line.fd if base_line is not None else base_fd  # type: ignore[assignment]
    for fd in (gps_fd, compass_fd, line_fd):
        if fd is not None:
            os.set_blocking(fd, False)
    stats = RealtimeStats(
        bytes_out={"gps": 0, "compass": 0, "base": 0}, dropped_bytes={"gps": 0, "compass": 0, "base": 0}
    )
    outputs: list[tuple[str, int | None, Callable[[], bytes]]] = [
        ("gps", gps_fd, world.gps_bytes),
        ("compass", compass_fd, world.compass_bytes),
        ("base", line_fd, world.base_bytes),
    ]
    base_slot = len(outputs) - 1
    # The streams on each of the companion's serial lines (LINES): the compass may share the GPS's.
    lines = [("gps", "compass") if compass_fd == gps_fd else ("gps",), () if compass_fd == gps_fd else ("compass",),
             ("base",)]
    assert len(lines) == len(LINES)
    wall0 = now()
    sim0 = world.t_s
    steps0 = world.steps
    base_open = True  # False after EIO (no slave open): polled once per step instead of selected
    end_sim_s = math.inf if max_sim_s is None else sim0 + max_sim_s

    models_baud = world.gps.ublox is not None  # a u-blox model has a UART baud; the others take any

    def follow_baud() -> None:
        """The companion's port's baud, as the receiver's line sees it (sitl.uart_wire at another baud)."""
        if models_baud:
            world.gps.line_baud = pty_baud(gps_fd)

    def read_gps() -> None:
        """What the companion wrote to the receiver's port (RTCM3 corrections), to the receiver."""
        follow_baud()
        try:
            data = os.read(gps_fd, 4096)
        except OSError:  # nothing there (EAGAIN), or no companion has the port open (EIO)
            return
        if data:
            world.gps_receive(data)

    def read_base() -> bool:
        if line_fd is None:  # unplugged
            return False
        try:
            data = os.read(line_fd, 4096)
        except (BlockingIOError, InterruptedError):
            return True
        except OSError as exc:
            if exc.errno == errno.EIO:
                return False
            raise
        if data:
            stats.base_bytes_in += len(data)
            world.base_receive(data)
        return True

    while not (stop_event is not None and stop_event.is_set()) and world.t_s < end_sim_s - 1e-9:
        target_sim_s = sim0 + (now() - wall0) * speedup - stats.late_s
        stats.max_lag_s = max(stats.max_lag_s, target_sim_s - world.t_s - step_s)
        if target_sim_s > world.t_s + 2.0 * step_s:  # a whole step late: run late, never in a burst
            stats.late_s += target_sim_s - world.t_s - step_s
            stats.late_passes += 1
            target_sim_s = world.t_s + step_s
        target_sim_s = min(target_sim_s, end_sim_s)
        waiting = False
        if base_line is not None and base_line.apply():
            line_fd = base_line.fd
            outputs[base_slot] = ("base", line_fd, world.base_bytes)
            base_open = line_fd is not None
        read_gps()
        step_now = world.t_s + step_s <= target_sim_s + 1e-9  # one step a pass (less than a step late: on the grid)
        if step_now and shared_clock is not None and not shared_clock.world_may_step(world.t_s):
            waiting = True  # the companion is behind (starved of CPU): do not run away from it
            stats.companion_waits += 1
            step_now = False
        if step_now:
            base_open = read_base()
            follow_baud()
            world.step(step_s)
            if on_step is not None:
                on_step(world)
            for name, fd, take in outputs:
                data = take()
                if data and fd is not None:
                    sent = _write(fd, data)
                    stats.bytes_out[name] += sent
                    stats.dropped_bytes[name] += len(data) - sent
            if shared_clock is not None:
                # After the bytes: the companion's clock never shows a time whose bytes were not yet written.
                shared_clock.set_world_time_s(world.t_s, [sum(stats.bytes_out[n] for n in names) for names in lines])
        next_wall_s = wall0 + (world.t_s + step_s - sim0 + stats.late_s) / speedup
        wait_s = min(MAX_WAIT_S, max(0.0, next_wall_s - now()))
        if waiting:
            wait_s = COMPANION_POLL_S
        if base_open:
            readable, _, _ = select.select([line_fd], [], [], wait_s)
            if readable:
                base_open = read_base()
        elif wait_s > 0.0:
            time.sleep(wait_s)
    stats.steps = world.steps - steps0
    stats.sim_s = world.t_s - sim0
    stats.wall_s = now() - wall0
    return stats
