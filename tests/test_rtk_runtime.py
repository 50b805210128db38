"""RTK corrections in the companion's runtime (issue 9, item 5): GPS_RTCM_DATA from a pymavlink
ground station reaches the GPS port whole, the corrections' age is reported (NAMED_VALUE_FLOAT
RTCM_AGE) and their loss said, and a GPS port that takes nothing drops and counts them without
ever blocking the loop."""

from __future__ import annotations

import os
import tempfile
from datetime import UTC, datetime

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.clock import ManualClock
from companion.io.transports import open_transport
from companion.runtime import Runtime, RuntimeConfig, RuntimeLinks
from sitl.fuzz_run import MemoryRig
from sitl.memline import MemoryLine
from sitl.rtcm_base import QgcRtcmSender, RtcmBase, RtcmSpec, ecef_of
from sitl.world import make_pty

MDRS = (38.40645, -110.79192)
START = datetime(2024, 6, 1, 12, tzinfo=UTC)
GCS = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)


def test_qgc_corrections_reach_the_gps_port_and_their_age_and_loss_are_reported() -> None:
    rig = MemoryRig(keep_messages=True)
    try:
        base = RtcmBase(1, RtcmSpec(bytes=1500), ecef_m=ecef_of(*MDRS), start_utc=START)  # fragmented MSMs too
        sender = QgcRtcmSender(GCS)
        sent: list[bytes] = []
        written = b""
        for _ in range(150):  # 3 s
            frames = base.poll(rig.t + 0.02)
            sent += frames
            rig.step(b"".join(sender.pack(f) for f in frames))
            written += rig.gps.take()
        whole = [f for f in sent if len(f) % 180]  # QGC sends no terminator after a frame of 180 x n bytes
        assert written == b"".join(whole) and any(len(f) > 180 for f in whole)
        ages = [m.value for m in rig.received if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == "RTCM_AGE"]
        assert len(ages) >= 2 and all(0.0 <= a < 1.1 for a in ages)
        rig.received.clear()
        for _ in range(350):  # 7 s without
            rig.step()
        texts = [m.text for m in rig.received if m.get_type() == "STATUSTEXT"]
        assert texts.count("RTK corrections lost for 5 s: fix will degrade") == 1
        assert max(m.value for m in rig.received if m.get_type() == "NAMED_VALUE_FLOAT") > 6.0
        rig.received.clear()
        rig.step(b"".join(sender.pack(f) for f in base.poll(rig.t + 0.02)))
        rig.step()
        assert "RTK corrections resumed" in [m.text for m in rig.received if m.get_type() == "STATUSTEXT"]
    finally:
        rig.close()


def test_gps_inject_data_for_another_system_is_not_ours() -> None:
    rig = MemoryRig()
    try:
        rig.step(mavlink.MAVLink_gps_inject_data_message(7, 1, 3, b"abc".ljust(110, b"\0")).pack(GCS))
        assert rig.gps.take() == b""
        rig.step(mavlink.MAVLink_gps_inject_data_message(1, 1, 3, b"abc".ljust(110, b"\0")).pack(GCS))
        assert rig.gps.take() == b"abc"
    finally:
        rig.close()


def test_a_gps_port_that_takes_nothing_drops_and_counts_and_the_loop_goes_on() -> None:
    master_fd, slave_path = make_pty()  # nobody reads the receiver's end: its buffer fills
    clock = ManualClock()
    gcs, base_line = MemoryLine("gcs"), MemoryLine("base")
    with tempfile.TemporaryDirectory() as state:
        gps = open_transport(f"{slave_path}:115200", name="gps", clock=clock)
        runtime = Runtime(RuntimeConfig(gcs_urls=[], state_dir=state, tlog=False), clock=clock,
                          links=RuntimeLinks(gcs=[gcs], gps=gps, base=base_line))
        try:
            runtime.start()
            payload = bytes(range(110))
            packet = mavlink.MAVLink_gps_inject_data_message(1, 1, 110, payload).pack(GCS)
            for step in range(1, 201):  # 200 x 20 x 110 bytes = 440 kB, far more than a pty and the queue hold
                clock.set(step * 0.05)
                gcs.feed(packet * 20)
                runtime.service(step * 0.05)
            counters = runtime.rtcm.counters
            assert counters.messages_injected == 4000
            assert runtime.rtcm.port_dropped_bytes > 300_000 and runtime.rtcm.port_dropped_bytes % 110 == 0
            assert gps.pending_bytes <= gps.max_pending_bytes  # bounded
            assert runtime.cycles >= 190  # the control cycle ran on every pass: nothing blocked
            first = os.read(master_fd, 110)
            assert first == payload  # what got through is whole messages
        finally:
            runtime.close()
            os.close(master_fd)
