"""Bad frames through the real UDP port of a running companion (``rover-companion sitl``, 5x).

The same frames as tests/test_fuzz_gcs.py (``sitl.fuzz.FrameFuzzer`` with the ground-station
settings of ``sitl.fuzz_run``), fewer of them, sent by a pymavlink ground station over UDP, a few
per datagram, while it keeps its HEARTBEAT going. Afterwards the companion process is still there,
still in HOLD and disarmed, its mission and parameters as before (downloaded over the same link),
HEARTBEAT never stopped for long, and it still obeys a normal command.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mission.items import MAV_CMD_NAV_WAYPOINT, Mission, MissionItem
from companion.mission.plan_files import save_plan
from sitl.fuzz import FrameFuzzer
from sitl.fuzz_run import fuzz_gcs_settings
from tests.sitl_gcs import Gcs, free_udp_port, sitl_process

pytestmark = pytest.mark.sitl

HOME = (38.40645, -110.79192)
FRAMES = 20_000
PER_DATAGRAM = 8
HOLD = 4


def _plan(path: Path) -> Path:
    items = tuple(MissionItem(seq=i, command=MAV_CMD_NAV_WAYPOINT, lat_deg=HOME[0] + 1e-4 * i, lon_deg=HOME[1])
                  for i in (1, 2, 3))
    save_plan(Mission(home=MissionItem(seq=0, command=16, frame=0, lat_deg=HOME[0], lon_deg=HOME[1]), items=items),
              path)
    return path


def _params(gcs: Gcs, timeout_s: float = 20.0) -> dict[str, float]:
    gcs.mav.param_request_list_send(1, 1)
    values: dict[str, float] = {}
    count = None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and (count is None or len(values) < count):
        msg = gcs.recv(0.5)
        if msg is not None and msg.get_type() == "PARAM_VALUE":
            values[msg.param_id] = msg.param_value
            count = msg.param_count
    assert count is not None and len(values) == count, f"{len(values)} of {count} parameters"
    return values


def _mission(gcs: Gcs) -> list[tuple[Any, ...]]:
    return [(m.seq, m.command, m.frame, m.x, m.y) for m in gcs.download()]


def test_the_companion_survives_bad_frames_on_its_udp_port(tmp_path: Path) -> None:
    port = free_udp_port()
    with sitl_process(tmp_path / "state", port, plan=str(_plan(tmp_path / "fuzz.plan"))) as proc:
        gcs = Gcs(port)
        try:
            hb = gcs.wait_type("HEARTBEAT", 30, lambda m: m.get_srcComponent() == 1)
            assert hb.custom_mode == HOLD
            gcs.wait_ready()  # a settled position: home is set (seq 0 of the download) before the snapshot
            mission, params = _mission(gcs), _params(gcs)
            assert len(mission) == 4
            fuzzer = FrameFuzzer(**fuzz_gcs_settings(seed=3))
            logging.getLogger("companion").setLevel(logging.ERROR)
            gaps, last_hb = [], time.monotonic()
            pending: list[bytes] = []
            for _, frame in fuzzer.frames(FRAMES):
                pending.append(frame)
                if len(pending) < PER_DATAGRAM:
                    continue
                gcs.conn.write(b"".join(pending))
                pending.clear()
                gcs.heartbeat()
                while (msg := gcs.conn.recv_match(blocking=False)) is not None:
                    if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
                        gaps.append(time.monotonic() - last_hb)
                        last_hb = time.monotonic()
                time.sleep(0.002)
            assert proc.poll() is None, "the companion stopped"
            hb = gcs.wait_type("HEARTBEAT", 3, lambda m: m.get_srcComponent() == 1)
            assert hb.custom_mode == HOLD and not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            assert len(gaps) > 5 and max(gaps) < 1.0  # 1 Hz at 5x: 0.2 s apart in wall time
            assert _mission(gcs) == mission
            assert _params(gcs) == params
            assert gcs.set_mode(HOLD) == mavlink.MAV_RESULT_ACCEPTED
            assert proc.poll() is None
        finally:
            gcs.close()
