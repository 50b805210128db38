"""The ground-station port survives 100,000 random and mutated frames (fixed seed).

``sitl.fuzz_run.fuzz_gcs``: the rover's own program (a Runtime on in-memory lines, a ManualClock,
its .tlog on, the base stand-in on the base line) with a mission, fence and rally point uploaded,
then bad frames of every kind (random bytes, bit flips, truncation, length changes, valid CRC
around garbage and around extreme fields for every message the vehicle handles) a few at a time
every 20 ms, while an operator's HEARTBEAT arrives once a second. A handler that raises is caught
by the runtime (no packet may stop the program) and counted: the count must stay zero.
"""

from __future__ import annotations

import logging

import pytest

from sitl.fuzz import KINDS
from sitl.fuzz_run import GCS_MESSAGES, STEP_S, FuzzReport, fuzz_gcs

FRAMES = 100_000
# One worker runs the module (--dist loadgroup): its report is made once, not once per worker.
pytestmark = pytest.mark.xdist_group("fuzz_gcs")


@pytest.fixture(scope="module")
def report() -> FuzzReport:
    logging.getLogger("companion").setLevel(logging.ERROR)  # refused SETUP_SIGNING is logged each time
    try:
        return fuzz_gcs(FRAMES, seed=1)
    finally:
        logging.getLogger("companion").setLevel(logging.NOTSET)


def test_every_kind_and_every_handled_message_was_sent(report: FuzzReport) -> None:
    assert report.frames == FRAMES
    assert set(report.kinds) == set(KINDS) and min(report.kinds.values()) > FRAMES // 20
    assert len(report.ids_handled) == len(GCS_MESSAGES)
    assert min(report.ids_fuzzed.get(i, 0) for i in report.ids_handled) > 500
    assert report.excluded < FRAMES // 100  # the well-formed requests it must obey are a few


def test_mission_mode_arming_and_parameters_are_unchanged(report: FuzzReport) -> None:
    assert report.before.mission[0] and report.before.mission[1] and report.before.mission[2]
    assert report.after == report.before


def test_heartbeats_kept_flowing_and_requests_were_answered(report: FuzzReport) -> None:
    assert report.max_heartbeat_gap_s <= 1.0 + 2 * STEP_S
    assert report.heartbeats_out >= int(report.sim_time_s / (1.0 + STEP_S)) - 1  # 1 Hz on the 20 ms grid
    out = report.messages_out
    # the handlers behind the dispatch saw the frames: refusals and answers went out
    assert out["COMMAND_ACK"] > 1000 and out["MISSION_ACK"] > 1000 and out["PARAM_VALUE"] > 1000
    assert out["STATUSTEXT"] > 1000


def test_the_base_link_and_the_log_were_untouched(report: FuzzReport) -> None:
    assert report.base_connected and report.base_watchdog_trips == 0
    assert report.base_last_seq == report.commands_sent
    assert report.tlog_skipped == 0 and report.tlog_records > FRAMES // 2


def test_no_handler_raised(report: FuzzReport) -> None:
    assert report.handler_failures == 0
