"""Process-level faults in real-time SITL, judged by the world's ground truth (``sitl --truth``).

The companion hung (SIGSTOP) or killed (``kill -9``) mid-mission, and the base's serial device
unplugged and plugged back in: what the simulated rover did is read from the truth file the world
writes (10 Hz of simulated time, the duty the base applied and the rover's speed), never from the
companion, which is dead or silent at the time. The times are the companion's own: the shared
clock file holds the simulated time it last processed, read while it is stopped.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.io.simclock import COMPANION_HANG_S, MAX_WORLD_LEAD_S, SharedSimClock
from companion.mission.items import MAV_CMD_NAV_WAYPOINT, Mission, MissionItem
from companion.mission.plan_files import save_plan
from companion.nav.geo import LocalFrame
from sitl.harness import build_firmware, missing_toolchain
from sitl.truth import TruthRow, read_truth
from tests.sitl_gcs import Gcs, free_udp_port, processes_with, sitl_process

pytestmark = pytest.mark.sitl

SPEEDUP = 5.0
SIMAVR_SPEEDUP = 2.0  # as tests/test_sitl_simavr.py: the AVR simulation runs at about 7-10x on one core
HOME = (38.40645, -110.79192)
AUTO, HOLD = 10, 4
WATCHDOG_S = 0.5  # the base's watchdog
STEP_S = 0.01  # the world's step: the watchdog trips on the first step past it
STOPPED_MPS = 0.05
STOP_WITHIN_S = 2.0  # from neutral duty to rest: the motors' 0.3 s lag, several time constants
MOTORS = mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS


def _write_plan(path: Path) -> Path:
    """One long leg north, so the rover is still driving whatever the test does to it."""
    lat, lon = LocalFrame(*HOME).to_ll(0.0, 150.0)
    save_plan(Mission(home=MissionItem(seq=0, command=16, frame=0, lat_deg=HOME[0], lon_deg=HOME[1]),
                      items=(MissionItem(seq=1, command=MAV_CMD_NAV_WAYPOINT, lat_deg=lat, lon_deg=lon),),
                      cruise_speed_mps=0.75), path)
    return path


class Run:
    """A SITL with a truth file, its ground station and its shared clock."""

    def __init__(self, tmp: Path, sitl, gcs: Gcs) -> None:
        self.state = tmp / "state"
        self.truth_path = tmp / "truth.csv"
        self.sitl = sitl
        self.gcs = gcs
        self.clock = SharedSimClock(self.state / "sitl-clock.bin")

    def truth(self) -> list[TruthRow]:
        return read_truth(self.truth_path)

    def wait_truth(self, pred: Callable[[list[TruthRow]], bool], timeout_s: float, what: str) -> list[TruthRow]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            rows = self.truth()
            if rows and pred(rows):
                return rows
            self.gcs.recv(0.1)  # keeps the ground station's heartbeat going
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; last rows {self.truth()[-3:]}; "
                             f"status texts {self.gcs.texts[-8:]}")

    def wait_truth_time(self, t_s: float, timeout_s: float = 30.0) -> list[TruthRow]:
        return self.wait_truth(lambda rows: rows[-1].t_s >= t_s, timeout_s, f"simulated time {t_s:.1f} s")

    def companion_pid(self) -> int:
        (pid,) = processes_with("companion.cli run", str(self.state))
        return pid

    def drive_auto(self) -> None:
        """Arm, AUTO, and wait until the world says the rover drives."""
        self.gcs.arm_when_ready()
        assert self.gcs.set_mode(AUTO) == mavlink.MAV_RESULT_ACCEPTED
        self.wait_truth(lambda rows: all(r.speed_mps > 0.5 for r in rows[-10:]), 60, "the rover to drive the leg")

    def freeze_companion(self) -> tuple[int, float]:
        """SIGSTOP the companion; (its pid, the simulated time it had processed up to)."""
        pid = self.companion_pid()
        os.kill(pid, signal.SIGSTOP)
        time.sleep(0.05)  # a pass under way ends before the signal stops it
        return pid, self.clock.companion_time_s()


@contextlib.contextmanager
def _sitl_run(tmp_path: Path, speedup: float = SPEEDUP, extra: tuple[str, ...] = ()) -> Iterator[Run]:
    plan = _write_plan(tmp_path / "long.plan")
    port = free_udp_port()
    args = ["--truth", str(tmp_path / "truth.csv"), "--restart-companion", "2", *extra]
    with sitl_process(tmp_path / "state", port, plan=str(plan), speedup=speedup, extra=args) as sitl:
        gcs = Gcs(port)
        try:
            gcs.wait_type("HEARTBEAT", 30)
            gcs.wait_ready()
            r = Run(tmp_path, sitl, gcs)
            yield r
            r.clock.close()
        finally:
            gcs.close()


@pytest.fixture
def run(tmp_path: Path) -> Iterator[Run]:
    with _sitl_run(tmp_path) as r:
        yield r


def _between(rows: list[TruthRow], start_s: float, end_s: float = float("inf")) -> list[TruthRow]:
    return [r for r in rows if start_s <= r.t_s < end_s]


def _assert_stopped_by_watchdog(rows: list[TruthRow], last_s: float, until_s: float) -> None:
    """Driving when the companion went silent at ``last_s``; neutral duty from ``last_s`` + the
    watchdog (+ the world's lead) on, at rest ``STOP_WITHIN_S`` later, and so until ``until_s``."""
    before = _between(rows, last_s - 0.3, last_s)
    assert before and all(r.speed_mps > 0.2 and (r.left_duty or r.right_duty) for r in before), before
    # The world may run MAX_WORLD_LEAD_S ahead of the companion (the shared clock): a command the
    # companion sent at its time t reaches the base at world time t + that lead at the latest.
    neutral_s = last_s + MAX_WORLD_LEAD_S + WATCHDOG_S + 2 * STEP_S
    after = _between(rows, neutral_s, until_s)
    assert after, (last_s, until_s)
    first_neutral = next((r.t_s for r in _between(rows, last_s) if r.left_duty == 0.0 and r.right_duty == 0.0), None)
    assert all(r.left_duty == 0.0 and r.right_duty == 0.0 for r in after), (last_s, first_neutral)
    first_still = next((r.t_s for r in _between(rows, last_s) if r.speed_mps < STOPPED_MPS), math.nan)
    # The figures in docs/safety.md (pytest -s shows them); the rows are 0.1 s apart.
    print(f"base watchdog: neutral duty {first_neutral - last_s:.2f} s, at rest {first_still - last_s:.2f} s "
          f"after the companion's last time {last_s:.2f} s")
    still = _between(rows, neutral_s + STOP_WITHIN_S, until_s)
    assert still and all(r.speed_mps < STOPPED_MPS for r in still), [r for r in still if r.speed_mps >= STOPPED_MPS]


def test_companion_hung_then_killed_the_base_watchdog_stops_the_rover(run: Run) -> None:
    """SIGSTOP mid-mission: the world waits COMPANION_HANG_S of wall time for it, then goes on, and
    the base's watchdog stops the rover 0.5 s (simulated) after the companion's last command;
    SIGCONT and it answers again and the mission goes on (see below). Then
    ``kill -9``: the same stop, and the SITL restarts it (as systemd does on the rover) disarmed,
    the rover standing still."""
    gcs = run.gcs
    run.drive_auto()
    pid, hung_s = run.freeze_companion()
    try:
        time.sleep(COMPANION_HANG_S)
        rows = run.wait_truth_time(hung_s + WATCHDOG_S + STOP_WITHIN_S + 1.0)
    finally:
        os.kill(pid, signal.SIGCONT)
    _assert_stopped_by_watchdog(rows, hung_s, rows[-1].t_s + 1.0)
    # Woken, it finds seconds of its time gone by. What its first cycle sees decides what it does: a
    # GPS or base-link failsafe holds the rover (the operator resumes the mission), or, when the
    # bytes queued on its ptys look fresh, it drives on in AUTO. Either way it answers again.
    hb = gcs.wait_type("HEARTBEAT", 10, lambda m: m.get_srcComponent() == 1)
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    if hb.custom_mode != AUTO:
        gcs.wait_ready()
        assert gcs.set_mode(AUTO) == mavlink.MAV_RESULT_ACCEPTED
    run.wait_truth(lambda rows: all(r.speed_mps > 0.5 for r in rows[-10:]), 60, "the mission to go on")

    pid, killed_s = run.freeze_companion()
    os.kill(pid, signal.SIGKILL)
    rows = run.wait_truth_time(killed_s + WATCHDOG_S + STOP_WITHIN_S + 1.0)
    _assert_stopped_by_watchdog(rows, killed_s, rows[-1].t_s + 1.0)
    deadline = time.monotonic() + 30.0
    while processes_with("companion.cli run", str(run.state)) in ([], [pid]):
        assert time.monotonic() < deadline, "the SITL did not restart the companion"
        gcs.recv(0.2)
    restarted_s = run.clock.world_time_s()
    # The restarted companion's (the killed one's may still be queued at the ground station).
    gcs.wait_type("HEARTBEAT", 30, lambda m: m.get_srcComponent() == 1 and m.custom_mode == HOLD
                  and not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    rows = run.wait_truth_time(restarted_s + 3.0)
    _assert_stopped_by_watchdog(rows, killed_s, rows[-1].t_s + 1.0)  # nothing moves until someone arms


def test_base_unplugged_and_plugged_back_the_companion_reconnects(run: Run) -> None:
    """The base's serial device disappears mid-mission (a pulled USB cable, ``sitl`` on SIGUSR1):
    the base stops by its watchdog, the companion says so, holds and refuses to arm; it comes back
    under the same name (SIGUSR2) and the companion reopens it by itself: "Base link restored",
    it arms and drives again."""
    gcs = run.gcs
    run.drive_auto()
    unplug_s = run.clock.world_time_s()
    run.sitl.send_signal(signal.SIGUSR1)
    gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text.startswith("Base port lost"), 10, "Base port lost")
    gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text.startswith("Base link lost"), 10, "Base link lost")
    gcs.wait_type("HEARTBEAT", 5, lambda m: m.get_srcComponent() == 1 and m.custom_mode == HOLD)
    gcs.wait_type("SYS_STATUS", 5, lambda m: not m.onboard_control_sensors_health & MOTORS)
    assert gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mavlink.MAV_RESULT_ACCEPTED
    assert gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) != mavlink.MAV_RESULT_ACCEPTED
    gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "base link down" in m.text, 5, "the pre-arm refusal")
    rows = run.wait_truth_time(unplug_s + 4.0)
    # The world carries the unplug out at its next pass (within MAX_WAIT_S of wall time: 0.1 s simulated).
    _assert_stopped_by_watchdog(rows, unplug_s + 0.1, rows[-1].t_s + 1.0)

    plug_s = run.clock.world_time_s()
    run.sitl.send_signal(signal.SIGUSR2)
    gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text == "Base port open", 10, "Base port open")
    gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text == "Base link restored", 10, "Base link restored")
    gcs.wait_type("SYS_STATUS", 10, lambda m: m.onboard_control_sensors_health & MOTORS)
    run.drive_auto()
    assert run.truth()[-1].t_s > plug_s


@pytest.mark.firmware  # the compiled firmware in simavr: left out by -m "not firmware" with the rest
def test_companion_killed_over_the_real_firmware_its_watchdog_stops_the_rover(tmp_path: Path) -> None:
    """``kill -9`` with the compiled firmware in simavr as the base: its own 500 ms watchdog stops
    the rover (the duty at the firmware's motor pins, as the simavr harness reports them)."""
    missing = missing_toolchain()
    if missing:
        pytest.skip("AVR toolchain / simavr missing: " + ", ".join(missing))
    build_firmware()  # before the clock starts: the sitl process then finds it up to date
    with _sitl_run(tmp_path, speedup=SIMAVR_SPEEDUP, extra=("--base", "simavr")) as r:
        r.drive_auto()
        pid, killed_s = r.freeze_companion()
        os.kill(pid, signal.SIGKILL)
        rows = r.wait_truth_time(killed_s + WATCHDOG_S + STOP_WITHIN_S + 1.0, timeout_s=60.0)
    _assert_stopped_by_watchdog(rows, killed_s, rows[-1].t_s + 1.0)
