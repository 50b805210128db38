"""The base-link port survives 100,000 random and mutated frames (fixed seed).

``sitl.fuzz_run.fuzz_base``: the same rig as tests/test_fuzz_gcs.py, with the bad frames in the
base's serial line between the base stand-in's own HEARTBEAT and BASE_STATUS frames, for every
message of the base dialect; the extreme ones come from the base's own address (so they pass the
link's source check and reach its decoding of BASE_STATUS).
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from sitl.fuzz import KINDS
from sitl.fuzz_run import STEP_S, FuzzReport, fuzz_base

FRAMES = 100_000
# One worker runs the module (--dist loadgroup): its report is made once, not once per worker.
pytestmark = pytest.mark.xdist_group("fuzz_base")


@pytest.fixture(scope="module")
def report() -> FuzzReport:
    return fuzz_base(FRAMES, seed=1)


def test_every_kind_and_every_base_message_was_sent(report: FuzzReport) -> None:
    assert report.frames == FRAMES
    assert set(report.kinds) == set(KINDS) and min(report.kinds.values()) > FRAMES // 20
    assert min(report.ids_fuzzed.get(i, 0) for i in report.ids_handled) > 1000
    assert report.base_bad_frames > FRAMES // 4  # the link saw them, and counted them


def test_the_echo_of_the_outputs_is_fuzzed_too() -> None:
    """BASE_STATUS's extension fields (the servo and relay outputs the base applied): filled with extreme values
    in the extreme frames, and present, not trimmed, in templates the bit flips, cuts and length changes mutate."""
    from companion.mavlink.base_dialect import dialect
    from sitl.fuzz import _fields
    from sitl.fuzz_run import _base_templates

    names = [name for name, _count, _code in _fields(dialect.MAVLink_base_status_message)]
    assert names[-2:] == ["servo_pwm_us", "relay_mask"]
    mav = dialect.MAVLink(None)
    statuses = [m for t in _base_templates() for m in mav.parse_buffer(t) or [] if m.get_type() == "BASE_STATUS"]
    echoing = [m for m in statuses if m.flags & dialect.BASE_STATUS_FLAGS_OUTPUTS_REPORTED and m.relay_mask]
    assert echoing and all(list(m.servo_pwm_us) == [1500, 0, 2000] and m.relay_mask == 0b0101 for m in echoing)


def test_the_link_stays_up_and_every_command_reaches_the_base(report: FuzzReport) -> None:
    assert report.base_connected and report.base_watchdog_trips == 0
    assert report.base_last_seq == report.commands_sent > 20 * report.sim_time_s


def test_mission_mode_arming_and_parameters_are_unchanged(report: FuzzReport) -> None:
    assert report.after == report.before


def test_heartbeats_kept_flowing(report: FuzzReport) -> None:
    assert report.max_heartbeat_gap_s <= 1.0 + 2 * STEP_S
    assert report.heartbeats_out >= int(report.sim_time_s / (1.0 + STEP_S)) - 1  # 1 Hz on the 20 ms grid


def test_bench_fuzz_prints_a_report_per_port() -> None:
    """``rover-companion bench fuzz``: the longer run of docs/safety.md, as a user runs it."""
    done = subprocess.run([sys.executable, "-m", "companion.cli", "bench", "fuzz", "--frames", "300"],
                          capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    reports = [json.loads(line) for line in done.stdout.splitlines()]
    assert [r["port"] for r in reports] == ["gcs", "base"]
    assert all(r["frames"] == 300 and r["state_unchanged"] and r["base_connected"] for r in reports)
