"""The base in the lockstep simulator's loop: ``rover-companion sim --base sim|simavr``.

With ``--base sim`` the Python stand-in, with ``--base simavr`` the compiled firmware in the simavr
harness (stepped in lockstep, so the firmware's ``millis()`` is the simulation's clock) sits
between the companion's real ``BaseLink`` and the physics. These tests check that both models
behave alike, that the base really shapes what the physics gets (ramp, watchdog, kill latch), and
that a bundled course completes with the firmware in the loop as it does without it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import pytest

from companion.cli import bundled_course, main
from companion.mavlink.base import BaseLink
from companion.mavlink.base_dialect import dialect
from companion.mission.plan_files import load_mission
from sitl.base_models import BaseModel, SimavrBase, StandinBase, make_base_model
from sitl.harness import build_firmware, missing_toolchain
from sitl.lockstep import STEP_S, run_sim

SHORTEST_COURSE = "purbachal_square.plan"  # 160 m, about 240 s simulated
STEP_US = round(STEP_S * 1e6)


def needs_simavr() -> None:
    missing = missing_toolchain()
    if missing:
        pytest.skip("AVR toolchain / simavr missing: " + ", ".join(missing))


@pytest.fixture(params=["sim", pytest.param("simavr", marks=pytest.mark.firmware)])
def base_name(request: pytest.FixtureRequest) -> str:
    if request.param == "simavr":
        needs_simavr()
        build_firmware()
    return request.param


@pytest.fixture
def model(base_name: str) -> Iterator[BaseModel]:
    m = make_base_model(base_name)
    yield m
    m.close()


def drive_script(m: BaseModel) -> list[tuple[float, float, float]]:
    """A BaseLink through ``m`` at 50 ms: 0.5 s idle, (800, -400) for 1 s, (-300, 300) for 0.5 s, then silence."""
    link = BaseLink()
    pending = b""
    rows = []
    for k in range(1, 61):
        t_s = k * STEP_S
        data, (left, right) = m.exchange(pending, t_s)
        link.receive_data(data, t_s)
        rows.append((t_s, left, right))
        if k == 10:
            link.set_motors(800, -400)
        elif k == 30:
            link.set_motors(-300, 300)
        pending = link.poll(t_s) if k < 40 else b""  # the companion goes silent at 2.0 s
    status = link.status
    assert status is not None and status.watchdog_trips == 1 and status.watchdog_tripped
    assert status.rx_errors == 0 and status.rejected_cmds == 0
    return rows


@pytest.mark.firmware
def test_stand_in_and_firmware_agree_step_by_step() -> None:
    needs_simavr()
    with SimavrBase(build_firmware()) as firmware:
        fw = drive_script(firmware)
    py = drive_script(StandinBase())
    for (t_s, fl, fr), (_, pl, pr) in zip(fw, py, strict=True):
        # The firmware gets the command a UART frame later (about 2 ms at 115200 baud): 8 per mille.
        assert abs(fl - pl) <= 0.012 and abs(fr - pr) <= 0.012, (t_s, fl, fr, pl, pr)


def test_ramp_and_watchdog_shape_the_duty(model: BaseModel) -> None:
    rows = {round(t_s, 2): (left, right) for t_s, left, right in drive_script(model)}
    assert rows[0.5] == (0.0, 0.0)
    # Sent at 0.5 s: up at 4 per mille per ms, so the step to 0.55 s averages about 0.1.
    assert 0.07 < rows[0.55][0] < 0.11 and -0.11 < rows[0.55][1] < -0.07
    assert rows[0.6][0] < 0.31  # not a jump to 0.8
    assert rows[0.8] == pytest.approx((0.8, -0.4), abs=1e-9)
    # Reversal through zero, ramped: (0.8, -0.4) -> (-0.3, 0.3) takes 275 ms on the left.
    assert rows[1.55][0] > 0.5 and rows[1.9] == pytest.approx((-0.3, 0.3), abs=1e-9)
    # Last command at 1.95 s: neutral (at once, no ramp) 500 ms later (after its last byte, for the firmware:
    # 21 bytes at 115200 baud end at 1.9518 s, and the watchdog acts on a millis() tick, 1.024 ms apart, so
    # at most 2.9 ms of the step to 2.5 s still drive at -0.3: 0.017).
    assert rows[2.4] == pytest.approx((-0.3, 0.3), abs=1e-9)
    assert abs(rows[2.5][0]) <= 0.018 and rows[2.55] == (0.0, 0.0)


def _course_reports(tmp_path: Path, seed: int, bases: tuple[str, ...]) -> dict[str, dict]:
    plan = bundled_course(SHORTEST_COURSE)
    reports = {}
    for base in bases:
        out = tmp_path / f"{base}.json"
        assert main(["sim", "--plan", str(plan), "--seed", str(seed), "--base", base, "--report", str(out)]) == 0
        reports[base] = json.loads(out.read_text())
    return reports


def _check_base_stats(report: dict) -> None:
    stats = report["base_stats"]
    sim_s = report["sim_time_s"]
    assert stats["link_connected"] and not stats["killed"]
    assert stats["watchdog_trips"] == 0 and stats["rejected_cmds"] == 0 and stats["rx_errors"] == 0
    assert stats["bad_frames"] == 0 and stats["bytes_lost"] == 0
    # BaseLink sends when the companion's loop passes: every 50 ms in lockstep (its 20 Hz floor).
    assert stats["commands_sent"] == pytest.approx(20.0 * sim_s, abs=2)
    assert stats["statuses_received"] == pytest.approx(10.0 * sim_s, abs=2)  # the base's 10 Hz
    assert stats["firmware_version"] == "0.1.0"


def test_course_with_the_stand_in_in_the_loop(tmp_path: Path) -> None:
    sim = _course_reports(tmp_path, 3, ("sim",))["sim"]
    assert sim["base"] == "sim" and sim["reached"] and sim["end_reason"] == "completed"
    assert sim["final_stop_error_m"] < 3.0 * max(sim["gps_cep_m"], 1.0)
    _check_base_stats(sim)


@pytest.mark.parametrize(("follower", "gps"), [("paper", "neo6m"), ("oracle", "perfect"), ("companion", "rtk")])
def test_base_in_the_loop_composes_with_follower_and_gps(follower: str, gps: str) -> None:
    mission = load_mission(bundled_course(SHORTEST_COURSE))
    sim = run_sim(mission, seed=3, follower=follower, gps_model=gps, record_track=False, base="sim").report
    assert sim["follower"] == follower and sim["gps"] == gps
    assert sim["params"]["NAV_FOLLOWER"] == (1.0 if follower == "paper" else 0.0)
    assert sim["reached"] and sim["end_reason"] == "completed" and sim["mode_at_end"] == "HOLD"
    assert sim["base_stats"]["watchdog_trips"] == 0


@pytest.mark.firmware
@pytest.mark.slow
def test_course_completes_with_the_firmware_in_the_loop(tmp_path: Path) -> None:
    """The shortest bundled course, end to end, with the ATmega2560 firmware under simavr (about 80 s)."""
    needs_simavr()
    build_firmware()
    reports = _course_reports(tmp_path, 3, ("sim", "simavr"))
    sim, simavr = reports["sim"], reports["simavr"]
    assert simavr["base"] == "simavr" and simavr["reached"] is True
    assert abs(simavr["final_stop_error_m"] - sim["final_stop_error_m"]) < 0.2  # same logic, ms apart
    assert abs(simavr["xtrack_rms_m"] - sim["xtrack_rms_m"]) < 0.2
    assert all(wp["arrival_error_m"] is not None for wp in simavr["waypoints"])
    _check_base_stats(simavr)
    assert 11000 < simavr["base_stats"]["battery_mv"] < 13000  # the firmware's own ADC reading


def test_link_outage_trips_the_base_watchdog_and_the_rover_stops(base_name: str) -> None:
    mission = load_mission(bundled_course(SHORTEST_COURSE))
    result = run_sim(mission, seed=1, base=base_name, max_time_s=14.0, base_outage_s=(8.0, 10.0))
    stats = result.report["base_stats"]
    assert stats["watchdog_trips"] == 1 and stats["bytes_lost"] > 0
    track = result.track
    duty = dict(zip((round(t, 1) for t in track.t_s), track.duty, strict=True))
    assert math.hypot(*duty[7.8]) > 0.3  # driving before
    assert duty[8.4] != (0.0, 0.0)  # the watchdog waits 500 ms ...
    assert duty[8.8] == (0.0, 0.0) and duty[9.8] == (0.0, 0.0)  # ... then neutral until commands return
    assert math.hypot(*duty[11.0]) > 0.3  # and drives again after the outage
    speeds = [math.hypot(b[0] - a[0], b[1] - a[1]) / 0.2
              for a, b in zip(track.true_en, track.true_en[1:], strict=False)]
    at = {round(t, 1): v for t, v in zip(track.t_s[1:], speeds, strict=True)}
    assert at[7.8] > 0.3 and at[9.8] < 0.02  # the motor lag has run out: at rest


def test_kill_latch_stops_the_rover_and_holds(base_name: str) -> None:
    mission = load_mission(bundled_course(SHORTEST_COURSE))
    result = run_sim(mission, seed=1, base=base_name, max_time_s=12.0, base_kill_at_s=6.0)
    report = result.report
    stats = report["base_stats"]
    assert report["reached"] is False
    assert stats["killed"] and stats["kill_source"] == dialect.BASE_KILL_SOURCE_COMMAND
    assert stats["watchdog_trips"] == 0 and stats["kill_requested_at_s"] == pytest.approx(6.0)
    assert report["end_reason"] == "kill"  # the run goes on until the rover stands still
    track = result.track
    first = next(i for i, t in enumerate(track.t_s) if t > 6.3)
    assert track.t_s[-1] > 6.5 and all(d == (0.0, 0.0) for d in track.duty[first:])  # the latch holds


def test_an_unknown_base_is_refused() -> None:
    mission = load_mission(bundled_course(SHORTEST_COURSE))
    with pytest.raises(ValueError, match="unknown base"):
        run_sim(mission, base="arduino", max_time_s=1.0)


def test_cli_refuses_an_unknown_base(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["sim", "--plan", str(bundled_course(SHORTEST_COURSE)), "--base", "uno",
              "--report", str(tmp_path / "r.json")])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_sitl_refuses_a_speedup_the_firmware_cannot_keep(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sitl", "--base", "simavr", "--speedup", "8", "--state-dir", str(tmp_path)]) == 2
    assert "--speedup must be in (0, 5]" in capsys.readouterr().err
