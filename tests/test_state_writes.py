"""State files written off the loop: a kill never waits behind a state file's fsync.

The port (``companion.io.storage.StateDir`` with ``background=True``) writes on its own thread; the
loop hands the content over and goes on, and picks the result up on a later pass. What is checked:

* the port itself: one file's contents coalesced (the newest wins, an older one never written
  after a newer), files written in the order they were handed over, every waiter told the result
  of the write that holds its content, a failure's errno as a value, ``close`` waiting for what
  is pending (and giving up after its bound on a hung disk);
* the rover's own program (``sitl.kill_rig``: the real Runtime in lockstep with the world and the
  base stand-in) with a writer the test holds on a ``threading.Event``: a kill during an upload's
  blocked write sends BASE_KILL and its ack in the same pass; the upload's final MISSION_ACK comes
  only after the write is released, ACCEPTED with the new mission on the disk, or
  MAV_MISSION_ERROR with the old one in force and on the disk (a refused write, a write not done
  within ``MissionTiming.save_timeout_s``); rapid PARAM_SETs each take effect at once and reach
  the disk as their newest values; ``Runtime.close`` writes what is pending before it returns;
  signing.json's timestamp promise is handed over once at a time and counts once written; the
  kill bench with the writer thread gives the same report on every run.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.cli import bundled_course
from companion.clock import ManualClock
from companion.io.storage import StateDir, WriteFailed, WriteFailure
from companion.mavlink.signing import STATE_FILE as SIGNING_STATE_FILE
from companion.mavlink.signing import Signing, timestamp_of
from companion.mission.items import Mission
from companion.mission.plan_files import atomic_write_text, load_mission
from companion.mission.protocol import UploadState
from companion.mission.store import MissionStore
from companion.runtime import Runtime, RuntimeConfig, RuntimeLinks
from companion.safety import KillRequest
from sitl.kill_rig import KillRig, kill_message
from sitl.memline import MemoryLine

MISSION = mavlink.MAV_MISSION_TYPE_MISSION
WAIT_S = 10.0  # the longest a test waits for the writer thread (a bound, never a speed)


class GatedWriter:
    """``atomic_write_text`` that waits for ``gate`` (set: open) and then writes, or raises ``fail``."""

    def __init__(self) -> None:
        self.gate = threading.Event()
        self.gate.set()
        self.blocked = threading.Event()  # a write is waiting at the gate
        self.fail: OSError | None = None
        self.written: list[tuple[str, str]] = []

    def __call__(self, path: Path, text: str) -> None:
        if not self.gate.is_set():
            self.blocked.set()
        assert self.gate.wait(WAIT_S), "the test never released the write"
        self.blocked.clear()
        if self.fail is not None:
            raise self.fail
        atomic_write_text(path, text)
        self.written.append((path.name, text))

    def hold(self) -> None:
        self.gate.clear()

    def release(self) -> None:
        self.gate.set()


# ----- the port ----------------------------------------------------------------------------------

def test_writes_of_one_file_are_coalesced_and_never_reordered(tmp_path: Path) -> None:
    writer = GatedWriter()
    port = StateDir(tmp_path, writer=writer, background=True)
    writer.hold()
    first = port.submit("params.json", "v1\n")
    assert writer.blocked.wait(WAIT_S)  # v1 is being written (held at the gate)
    later = [port.submit("params.json", f"v{n}\n") for n in (2, 3)]
    mission = port.submit("mission.json", "m1\n")
    newest = port.submit("params.json", "v4\n")
    assert not any(p.done for p in (first, *later, mission, newest))  # nothing delivered before poll
    writer.release()
    assert port.settle(WAIT_S)
    # v2 and v3 were never written: v4 came while they waited; params.json was handed over before
    # mission.json, so it is written first, with its newest content.
    assert writer.written == [("params.json", "v1\n"), ("params.json", "v4\n"), ("mission.json", "m1\n")]
    assert all(p.done and p.failed is None for p in (first, *later, mission, newest))
    assert (tmp_path / "params.json").read_text() == "v4\n"
    assert port.idle


def test_a_waited_for_write_goes_after_what_was_handed_over_before_it(tmp_path: Path) -> None:
    """A clear (``MissionStore.replace``, which waits) after an arming's home save still queued: the
    home's older content must not land after the clear's."""
    writer = GatedWriter()
    port = StateDir(tmp_path, writer=writer, background=True)
    writer.hold()
    port.submit("mission.json", "home 1\n")
    assert writer.blocked.wait(WAIT_S)
    queued = port.submit("mission.json", "home 2\n")
    answers: list[object] = []
    waiter = threading.Thread(target=lambda: answers.append(port.write_text("mission.json", "cleared\n")))
    waiter.start()
    writer.release()
    waiter.join(WAIT_S)
    assert answers == [None]
    assert [text for _, text in writer.written] == ["home 1\n", "cleared\n"]  # home 2 superseded, never after
    assert (tmp_path / "mission.json").read_text() == "cleared\n"
    assert port.settle(WAIT_S) and queued.done and queued.failed is None


def test_a_waited_for_write_on_a_stalled_card_gives_up_after_its_bound(tmp_path: Path) -> None:
    """A clear waits in the loop; a card that never finishes must not stop the loop for good (no
    heartbeat, no kill acknowledged): TIMED_OUT after the bound, and the write lands once the card
    comes back (the file then holds the new content, whole)."""
    writer = GatedWriter()
    port = StateDir(tmp_path, writer=writer, background=True)
    writer.hold()
    port.submit("params.json", "p\n")
    assert writer.blocked.wait(WAIT_S)
    answers: list[WriteFailed | None] = []
    waiter = threading.Thread(target=lambda: answers.append(port.write_text("mission.json", "cleared\n", 0.2)))
    waiter.start()
    waiter.join(WAIT_S)  # without the bound it waits for ever: the join times out and answers stays empty
    assert len(answers) == 1 and answers[0] is not None and answers[0].reason is WriteFailure.TIMED_OUT
    assert not (tmp_path / "mission.json").exists()
    writer.release()
    assert port.settle(WAIT_S)
    assert (tmp_path / "mission.json").read_text() == "cleared\n"


def test_a_failed_background_write_comes_back_as_a_value_on_poll(tmp_path: Path) -> None:
    writer = GatedWriter()
    writer.fail = OSError(errno.ENOSPC, "No space left on device")
    port = StateDir(tmp_path, writer=writer, background=True)
    seen: list[object] = []
    pending = port.submit("mission.json", "m\n", on_done=lambda p: seen.append(p.failed))
    deadline = time.monotonic() + WAIT_S
    while not port._results and time.monotonic() < deadline:  # the thread is done; nothing delivered yet
        time.sleep(0.001)
    assert not pending.done and not seen
    assert port.poll() == 1
    assert pending.done and pending.failed is not None
    assert (pending.failed.reason, pending.failed.errno) == (WriteFailure.NO_SPACE, errno.ENOSPC)
    assert seen == [pending.failed]
    assert not (tmp_path / "mission.json").exists()


def test_a_writer_that_raises_is_a_failed_write_and_the_thread_goes_on(tmp_path: Path) -> None:
    calls: list[str] = []

    def buggy(path: Path, text: str) -> None:
        calls.append(text)
        if text == "bad\n":
            raise RuntimeError("a bug, not an OSError")
        atomic_write_text(path, text)

    port = StateDir(tmp_path, writer=buggy, background=True)
    bad = port.submit("params.json", "bad\n")
    assert port.settle(WAIT_S)
    assert bad.failed is not None and bad.failed.reason is WriteFailure.OTHER
    good = port.submit("params.json", "good\n")
    assert port.settle(WAIT_S) and good.failed is None
    assert (tmp_path / "params.json").read_text() == "good\n"


def test_close_writes_what_is_pending_and_gives_up_after_its_bound(tmp_path: Path) -> None:
    writer = GatedWriter()
    port = StateDir(tmp_path / "a", writer=writer, background=True)
    writer.hold()
    pendings = [port.submit(name, f"{name}\n") for name in ("mission.json", "params.json", "rally.json")]
    threading.Timer(0.2, writer.release).start()
    assert port.close(WAIT_S)
    assert all(p.done and p.failed is None for p in pendings)  # delivered by close
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["mission.json", "params.json", "rally.json"]
    after = port.submit("params.json", "after close\n")  # written inline once closed
    assert after.done and (tmp_path / "a" / "params.json").read_text() == "after close\n"

    hung = GatedWriter()
    port = StateDir(tmp_path / "b", writer=hung, background=True)
    hung.hold()
    stuck = port.submit("mission.json", "m\n")
    t0 = time.monotonic()
    assert not port.close(0.2)  # a hung card: close says so instead of waiting for ever
    assert time.monotonic() - t0 < WAIT_S
    assert not stuck.done
    hung.release()


def test_a_home_set_while_an_upload_is_being_written_goes_to_the_disk_after_it(tmp_path: Path) -> None:
    """Written at once, the home's file (old items, new home) would be coalesced over the upload's
    or land after it: the disk would hold the old items under an ACCEPTED upload."""
    mission = load_mission(bundled_course("purbachal_square.plan"))
    writer = GatedWriter()
    store = MissionStore(tmp_path, storage=StateDir(tmp_path, writer=writer, background=True))
    port = store._storage
    assert isinstance(port, StateDir)
    writer.hold()
    upload = store.begin_replace(MISSION, (mission.home, *mission.items[:3]))
    assert writer.blocked.wait(WAIT_S)
    assert store.set_home(23.7, 90.4, 10.0) is None  # in force now, on the disk later
    assert store.saved_home is not None and store.unsaved == {MISSION}
    writer.release()
    assert port.settle(WAIT_S) and port.settle(WAIT_S)  # the upload's result, then the home's write
    assert upload.done and upload.failed is None
    assert [name for name, _ in writer.written] == ["mission.json", "mission.json"]
    first, second = (json.loads(text) for _, text in writer.written)
    assert len(first["items"]) == len(second["items"]) == 4  # the new items both times, never the old
    assert second["home"]["lat_deg"] == pytest.approx(23.7)
    reloaded = MissionStore(tmp_path)
    reloaded.load()
    assert len(reloaded.items(MISSION)) == 4 and reloaded.saved_home is not None
    assert reloaded.saved_home.lat_deg == pytest.approx(23.7)
    assert store.unsaved == frozenset()


def test_the_signing_promise_is_written_off_the_loop_once_at_a_time(tmp_path: Path) -> None:
    """signing.json's timestamp promise goes to the writer thread; while it is held, 30 s of packets
    hand over no second one (the old promise is still ahead), and the new one counts once written."""
    writer = GatedWriter()
    port = StateDir(tmp_path, writer=writer, background=True)
    writer.hold()
    wall_s = 1_797_000_000.0
    signing = Signing(bytes(range(1, 33)), tmp_path / "signing.key", port, wall_s)  # promises at start
    assert port.handed_over == 1 and writer.blocked.wait(WAIT_S)
    for step in range(1, 101):  # 10 s of packets at 10 Hz, the promise not yet on the disk
        signing.before_send(wall_s + step / 10)
    assert port.handed_over == 1
    writer.release()
    assert port.settle(WAIT_S)
    promised = json.loads((tmp_path / SIGNING_STATE_FILE).read_text())["timestamp"]
    assert promised >= timestamp_of(wall_s) + 29 * 100_000  # 30 s ahead (10 us ticks)
    for step in range(101, 301):  # 20 s more: the promise moved on, through the thread
        signing.before_send(wall_s + step / 10)
        port.settle(WAIT_S)
    assert json.loads((tmp_path / SIGNING_STATE_FILE).read_text())["timestamp"] > promised
    assert signing.take_save_failure() is None


def test_runtime_close_waits_for_a_pending_parameter_save(tmp_path: Path) -> None:
    writer = GatedWriter()
    clock = ManualClock()
    gcs = MemoryLine("gcs")
    runtime = Runtime(RuntimeConfig(gcs_urls=[], state_dir=tmp_path, tlog=False), clock=clock,
                      links=RuntimeLinks(gcs=[gcs], gps=MemoryLine("gps"), base=MemoryLine("base")),
                      state_dir=StateDir(tmp_path, writer=writer, background=True))
    runtime.start()
    writer.hold()
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    gcs.feed(mavlink.MAVLink_param_set_message(1, 1, b"WP_RADIUS", 3.5, mavlink.MAV_PARAM_TYPE_REAL32).pack(mav))
    clock.set(0.05)
    runtime.service(clock.now_s())
    assert runtime.params["WP_RADIUS"] == pytest.approx(3.5)  # in effect before it is on the disk
    assert writer.blocked.wait(WAIT_S)
    threading.Timer(0.2, writer.release).start()
    runtime.close()
    assert json.loads((tmp_path / "params.json").read_text())["params"]["WP_RADIUS"] == pytest.approx(3.5)


# ----- the rover's program -----------------------------------------------------------------------

@pytest.fixture
def writer() -> GatedWriter:
    return GatedWriter()


@pytest.fixture
def rig(writer: GatedWriter) -> Iterator[KillRig]:
    mission = load_mission(bundled_course("purbachal_square.plan"))
    with KillRig(mission, base="sim", seed=3, state_writes="thread", state_writer=writer) as r:
        assert r.wait_started(), r.setup.failure
        assert r.wait_driving(10.0), "the rover never drove"
        r.advance_to(r.t_s + 1.0)
        r.settle_writes = False  # from here the test says when the writer thread may go on
        yield r
        writer.release()


def _shorter(mission: Mission) -> Mission:
    return dataclasses.replace(mission, items=mission.items[:3])


def _on_disk(rig: KillRig) -> tuple[tuple[float, float], ...]:
    store = MissionStore(rig.runtime.state_dir.path)
    store.load()
    return tuple((round(i.lat_deg, 6), round(i.lon_deg, 6)) for i in store.items(MISSION)[1:])


def _in_force(rig: KillRig) -> tuple[tuple[float, float], ...]:
    return tuple((round(i.lat_deg, 6), round(i.lon_deg, 6)) for i in rig.runtime.store.items(MISSION)[1:])


def _points(mission: Mission) -> tuple[tuple[float, float], ...]:
    return tuple((round(i.lat_deg, 6), round(i.lon_deg, 6)) for i in mission.items)


def _said(rig: KillRig) -> str:
    """Every STATUSTEXT so far, chunks joined (a long text goes as chunks of 50 characters)."""
    return "".join(text for _, _, text in rig.sent.texts)


def _upload_held_at_the_disk(rig: KillRig, writer: GatedWriter) -> Mission:
    """Upload a shorter mission with the writer held: the protocol waits in SAVING, no final ACK."""
    new = _shorter(rig.mission)
    writer.hold()
    rig.start_upload(new)
    protocol = rig.runtime.protocol
    assert rig.advance_until(lambda: protocol.upload_state(MISSION) is UploadState.SAVING, rig.t_s + 5.0)
    assert writer.blocked.wait(WAIT_S)
    rig.advance_to(rig.t_s + 0.1)
    assert rig.upload is not None and rig.upload.result is None, "the final ACK did not wait for the disk"
    assert protocol.upload_state(MISSION) is UploadState.SAVING
    return new


def _release_and_wait_for_the_ack(rig: KillRig, writer: GatedWriter) -> float:
    t_release = rig.t_s
    writer.release()
    assert rig.runtime.state_dir.settle(WAIT_S)
    assert rig.advance_until(lambda: rig.upload is not None and rig.upload.result is not None, rig.t_s + 1.0)
    acks = [t for t, mission_type, _ in rig.sent.mission_acks if mission_type == MISSION]
    assert acks[-1] >= t_release
    return acks[-1]


def test_a_kill_during_a_blocked_upload_write_goes_out_at_once(rig: KillRig, writer: GatedWriter) -> None:
    old = _points(rig.mission)
    new = _upload_held_at_the_disk(rig, writer)
    t_k = rig.t_s
    rig.send(kill_message(KillRequest.EMERGENCY_STOP), now=True)  # while the write is held
    assert (t_k, "BASE_KILL") in rig.to_base, "BASE_KILL waited for the write"
    acks = rig.sent.acks_for(kill_message(KillRequest.EMERGENCY_STOP).command, t_k)
    assert [(t, result) for t, _, result in acks] == [(t_k, mavlink.MAV_RESULT_ACCEPTED)]
    rig.advance_to(t_k + 0.3)
    off_us = rig.probe.first_neutral_from(round(t_k * 1e6))
    assert off_us is not None and off_us - t_k * 1e6 <= 1000  # the stand-in's millisecond tick
    assert rig.upload is not None and rig.upload.result is None  # still held: no ACK yet
    assert _in_force(rig) == old
    _release_and_wait_for_the_ack(rig, writer)
    assert rig.upload.result == mavlink.MAV_MISSION_ACCEPTED
    assert _in_force(rig) == _points(new) == _on_disk(rig)
    assert not rig.runtime.vehicle.armed and rig.base_latched


def test_a_refused_write_after_release_answers_mission_error_and_keeps_the_old_mission(
        rig: KillRig, writer: GatedWriter) -> None:
    old = _points(rig.mission)
    _upload_held_at_the_disk(rig, writer)
    writer.fail = OSError(errno.ENOSPC, "No space left on device")
    _release_and_wait_for_the_ack(rig, writer)
    assert rig.upload is not None and rig.upload.result == mavlink.MAV_MISSION_ERROR
    assert _in_force(rig) == old == _on_disk(rig)
    assert "Mission upload failed: could not be saved (disk full); the old one is kept" in _said(rig)
    assert rig.runtime.vehicle.armed  # driving on the old mission


def test_a_write_not_done_in_time_answers_mission_error_and_the_disk_gets_the_old_mission_back(
        rig: KillRig, writer: GatedWriter) -> None:
    old = _points(rig.mission)
    _upload_held_at_the_disk(rig, writer)
    timeout_s = rig.runtime.protocol.timing.save_timeout_s
    assert rig.advance_until(lambda: rig.upload is not None and rig.upload.result is not None, rig.t_s + timeout_s)
    assert rig.upload.result == mavlink.MAV_MISSION_ERROR
    assert "Mission upload failed: could not be saved (write timed out); the old one is kept" in _said(rig)
    assert _in_force(rig) == old
    writer.release()  # the card comes back: the late write lands, then the old mission is written back
    for _ in range(3):
        assert rig.runtime.state_dir.settle(WAIT_S)
        rig.advance_to(rig.t_s + 0.02)
    assert rig.runtime.state_dir.idle
    assert _on_disk(rig) == old == _in_force(rig)
    assert rig.runtime.store.unsaved == frozenset()


def test_rapid_parameter_saves_take_effect_at_once_and_the_newest_reaches_the_disk(
        rig: KillRig, writer: GatedWriter) -> None:
    assert rig.runtime.state_dir.settle(WAIT_S)
    writer.written.clear()
    writer.hold()
    values = (2.5, 3.0, 3.5, 4.0)
    for value in values:
        rig.send(mavlink.MAVLink_param_set_message(1, 1, b"WP_RADIUS", value, mavlink.MAV_PARAM_TYPE_REAL32), now=True)
        assert rig.runtime.params["WP_RADIUS"] == pytest.approx(value)  # in effect in the pass that read it
        assert writer.blocked.wait(WAIT_S)
    writer.release()
    assert rig.runtime.state_dir.settle(WAIT_S)
    saved = [json.loads(text)["params"]["WP_RADIUS"] for name, text in writer.written if name == "params.json"]
    # The first was being written when the others came; of those only the newest was written.
    assert saved == pytest.approx([values[0], values[-1]])
    on_disk = json.loads((rig.runtime.state_dir.path / "params.json").read_text())
    assert on_disk["params"]["WP_RADIUS"] == pytest.approx(values[-1])


def test_the_kill_bench_with_the_writer_thread_is_the_same_every_run() -> None:
    """The rig waits for the writer thread between passes: a result always reaches the next pass,
    whatever the host's disk or scheduler, so two runs give the same report but the wall times."""
    from sitl.kill_bench import run_kill_bench

    wall = {"wall_time_s", "companion_pass_us", "upload_store_pass_ms", "write_pass_ms", "latency_plus_pass_ms"}
    mission = load_mission(bundled_course("purbachal_square.plan"))
    runs = [{k: v for k, v in run_kill_bench(mission, kills=6, lossy_kills=2, base="sim", seed=4).items()
             if k not in wall} for _ in range(2)]
    assert runs[0]["state_writes"] == "thread" and runs[0]["ok"] == 8 and runs[0]["uploads_accepted"] >= 1
    assert runs[0] == runs[1]
