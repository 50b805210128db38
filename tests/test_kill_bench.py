"""``rover-companion bench kill``: a small run with the firmware in simavr, and the command's JSON.

The figures (p99 against 10 ms) are a benchmark's, in docs/safety.md; here a few kills check the
report's structure and that every kill stopped the firmware's motors, latched it and was acked.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from companion.cli import bundled_course, main
from companion.mission.plan_files import load_mission
from sitl.harness import missing_toolchain
from sitl.kill_bench import run_kill_bench


def _check(report: dict, kills: int, lossy: int) -> None:
    assert report["kills"] == kills and report["lossy_kills"] == lossy
    total = kills + lossy
    assert report["failures"] == []
    assert report["ok"] == report["stopped"] == report["acked"] == report["latched"] == total
    assert report["acks_sent"] == report["copies_delivered"] >= total
    for key in ("latency_ms", "lossy_ms"):
        figures = report[key]
        assert set(figures) >= {"median", "p99", "max"}
        assert 0.0 < figures["median"] <= figures["p99"] <= figures["max"]
    assert report["lossy_ms"]["median"] >= 40.0  # at least the radio's latency
    assert report["seed"] == 1 and report["clock"]


@pytest.mark.firmware
def test_a_small_bench_kill_on_the_firmware_stops_and_acks_every_kill() -> None:
    missing = missing_toolchain()
    if missing:
        pytest.skip("AVR toolchain / simavr missing: " + ", ".join(missing))
    report = run_kill_bench(load_mission(bundled_course("purbachal_square.plan")), kills=6, lossy_kills=3, seed=1)
    _check(report, 6, 3)
    assert report["base"] == "simavr"
    # A kill frame and the firmware's handling, no less: 14 bytes at 115200 baud are 1.3 ms.
    assert report["latency_ms"]["min"] >= 1.0


def test_bench_kill_prints_and_writes_its_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "kill.json"
    assert main(["bench", "kill", "--kills", "6", "--lossy-kills", "2", "--base", "sim", "--quiet",
                 "--json", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert json.loads(out.read_text()) == printed
    _check(printed, 6, 2)
