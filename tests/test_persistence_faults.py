"""A disk that refuses writes (full, read-only, failing) never stops the companion or half-changes it.

Where the test may mount one (root), the state directory is a real tmpfs of 64 KiB filled to the
last byte, or mounted read-only; otherwise, and for EIO, which no small file system gives on demand,
the state directory's writer fails with the errno. The ground station is pymavlink's own message
classes, fed to the real endpoint, store, protocol and parameter service.
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import select
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.io.storage import StateDir, WriteFailure
from companion.mavlink.gcs import GcsEndpoint
from companion.mission.items import MAV_CMD_NAV_WAYPOINT, Mission, MissionItem
from companion.mission.plan_files import atomic_write_text, save_plan
from companion.mission.protocol import MissionProtocol
from companion.mission.store import MissionStore
from companion.nav.geo import LocalFrame
from companion.params import ParamFile, Params, ParamService, estimator_config_from, follower_config_from
from companion.runtime import Runtime, RuntimeConfig
from companion.vehicle import BaseState, Vehicle
from sitl.gps import _angle_fields, format_gga, format_rmc, time_field
from tests.sitl_gcs import Gcs, free_udp_port, sitl_process, waypoint

HOME = (38.40645, -110.79192)
FRAME = LocalFrame(*HOME)
TMPFS_BYTES = 64 * 1024
FORCE_ARM_MAGIC = 2989


# ----- file systems ---------------------------------------------------------------------------
def _mount_tmpfs(directory: Path, options: str) -> str | None:
    """Mount a small tmpfs on ``directory``; the reason it could not be mounted, or None."""
    try:
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(directory)], capture_output=True,
                              text=True, timeout=10)
    except (OSError, subprocess.SubprocessError) as exc:
        return f"mount could not run: {exc}"
    if done.returncode != 0:
        return f"mounting a tmpfs needs root or CAP_SYS_ADMIN: {done.stderr.strip() or done.returncode}"
    return None


def _umount(directory: Path) -> None:
    subprocess.run(["umount", "-l", str(directory)], capture_output=True, timeout=10, check=False)


def fill(directory: Path) -> None:
    """Write to ``directory`` until its file system is full (ENOSPC)."""
    with open(directory / "filler.bin", "wb", buffering=0) as f:
        with contextlib.suppress(OSError):
            while True:
                f.write(b"\0" * 4096)
        with contextlib.suppress(OSError):
            while True:
                f.write(b"\0")


@pytest.fixture
def full_tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A real 64 KiB file system with no byte free, holding a (writable-looking) state directory."""
    mount_point = tmp_path / "full"
    mount_point.mkdir()
    why = _mount_tmpfs(mount_point, f"size={TMPFS_BYTES}")
    if why is not None:
        pytest.skip(why)
    try:
        state = mount_point / "state"
        state.mkdir()
        yield state
    finally:
        _umount(mount_point)


# ----- the core, wired as the runtime wires it ------------------------------------------------
def from_gcs(msg: Any) -> Any:
    msg._header = mavlink.MAVLink_header(msg.id, srcSystem=255, srcComponent=190)  # noqa: SLF001 - as a GCS sends it
    return msg


def feed_sensors(v: Vehicle, t0: float, seconds: float) -> float:
    t = t0
    for k in range(int(seconds * 20)):
        t = t0 + k * 0.05
        v.on_compass(0.0, t)
        if k % 4 == 0:
            v.on_gps(HOME[0], HOME[1], 0.0, 0.0, True, t)
        v.on_base(BaseState(connected=True), t)
    return t


def endpoint_on(state: Path, **store_kwargs: Any) -> GcsEndpoint:
    params = Params()
    store = MissionStore(state, **store_kwargs)
    store.load()
    vehicle = Vehicle(params, follower_config_from(params), estimator_config_from(params), mission=store.mission())
    service = ParamService(params, save=ParamFile(state / "params.json").save)
    return GcsEndpoint(vehicle, store, MissionProtocol(store), service)


def command(ep: GcsEndpoint, cmd: int, *params: float, now_s: float) -> list[Any]:
    p = list(params) + [0.0] * (7 - len(params))
    return [o.message for o in ep.receive(from_gcs(mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *p)), "gcs",
                                          now_s)]


def texts(messages: list[Any]) -> list[str]:
    """The STATUSTEXTs among ``messages``, chunks (one id, chunk_seq 0, 1, ...) joined."""
    out: list[str] = []
    where: dict[int, int] = {}
    for m in messages:
        if m.get_type() != "STATUSTEXT":
            continue
        if m.id and m.id in where:
            out[where[m.id]] += m.text
            continue
        if m.id:
            where[m.id] = len(out)
        out.append(m.text)
    return out


def acks(messages: list[Any]) -> list[int]:
    return [m.result for m in messages if m.get_type() == "COMMAND_ACK"]


# ----- the reproduction of issue 7 ------------------------------------------------------------
def test_arm_on_a_full_disk_is_accepted_and_says_home_is_not_saved(full_tmpfs: Path) -> None:
    """Issue 7: the HomeChanged event of an accepted ARM wrote home to a full disk and OSError left
    ``GcsEndpoint.receive`` (and then ``Runtime.run``)."""
    ep = endpoint_on(full_tmpfs)
    t = feed_sensors(ep.vehicle, 0.0, 3.0)
    ep.vehicle.take_events()
    fill(full_tmpfs)
    out = command(ep, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, FORCE_ARM_MAGIC, now_s=t)
    assert acks(out) == [mavlink.MAV_RESULT_ACCEPTED]
    assert ep.vehicle.armed and ep.vehicle.home is not None
    assert math.isclose(ep.vehicle.home[0], HOME[0], abs_tol=1e-6)
    assert "Home set but not saved: disk full" in texts(out)
    assert [m for m in out if m.get_type() == "HOME_POSITION"]
    # The loop goes on: telemetry and the next command still work.
    assert any(o.message.get_type() == "HEARTBEAT" for o in ep.tick(t + 1.0))
    assert acks(command(ep, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, now_s=t + 1.1)) == [mavlink.MAV_RESULT_ACCEPTED]
    assert not (full_tmpfs / "mission.json").exists()




@dataclass
class Disk:
    """A state directory and the port the companion writes it through; ``refuse()`` makes every
    write from then on fail as ``reason`` says (a full tmpfs is filled; else the writer fails)."""

    state: Path
    port: StateDir
    reason: WriteFailure
    errno: int | None = None
    refusing: bool = False

    def refuse(self) -> None:
        if self.errno is None:
            fill(self.state)
        self.refusing = True

    def write(self, path: Path, text: str) -> None:
        if self.refusing and self.errno is not None:
            raise OSError(self.errno, os.strerror(self.errno), str(path))
        atomic_write_text(path, text)


ERRNOS = {"enospc": (errno.ENOSPC, WriteFailure.NO_SPACE), "erofs": (errno.EROFS, WriteFailure.READ_ONLY),
          "eio": (errno.EIO, WriteFailure.IO_ERROR)}


@pytest.fixture(params=["tmpfs", *ERRNOS])
def disk(request: pytest.FixtureRequest, tmp_path: Path) -> Disk:
    """A real 64 KiB tmpfs that fills up (root only), or a writer failing with ENOSPC, EROFS or EIO."""
    if request.param == "tmpfs":
        state = request.getfixturevalue("full_tmpfs")
        return Disk(state, StateDir(state), WriteFailure.NO_SPACE)
    code, reason = ERRNOS[request.param]
    state = tmp_path / "state"
    d = Disk(state, StateDir(state), reason, code)
    d.port = StateDir(state, writer=d.write)
    return d


def waypoints(*offsets_m: tuple[float, float]) -> tuple[MissionItem, ...]:
    home = MissionItem(seq=0, command=MAV_CMD_NAV_WAYPOINT, frame=0, lat_deg=HOME[0], lon_deg=HOME[1])
    points = (FRAME.to_ll(e, n) for e, n in offsets_m)
    return (home, *(MissionItem(seq=i, command=MAV_CMD_NAV_WAYPOINT, lat_deg=lat, lon_deg=lon)
                    for i, (lat, lon) in enumerate(points, start=1)))


def fence_square(half_m: float) -> tuple[MissionItem, ...]:
    corners = [FRAME.to_ll(e, n) for e, n in ((-half_m, -half_m), (half_m, -half_m), (half_m, half_m),
                                              (-half_m, half_m))]
    return tuple(MissionItem(seq=i, command=5001, frame=0, param1=4.0, lat_deg=lat, lon_deg=lon)
                 for i, (lat, lon) in enumerate(corners))


def upload(ep: GcsEndpoint, items: tuple[MissionItem, ...], now_s: float, mission_type: int = 0) -> list[Any]:
    """A whole MISSION_COUNT / MISSION_ITEM_INT upload; every message the endpoint answers with."""
    count = mavlink.MAVLink_mission_count_message(1, 1, len(items), mission_type)
    sent = [o.message for o in ep.receive(from_gcs(count), "gcs", now_s)]
    for item in items:
        msg = mavlink.MAVLink_mission_item_int_message(
            1, 1, item.seq, item.frame, item.command, 0, 1, item.param1, item.param2, item.param3, item.param4,
            int(round(item.lat_deg * 1e7)), int(round(item.lon_deg * 1e7)), item.alt_m, mission_type)
        sent += [o.message for o in ep.receive(from_gcs(msg), "gcs", now_s)]
    return sent


def download(ep: GcsEndpoint, now_s: float, mission_type: int = 0) -> list[tuple[int, int, int, int]]:
    """(seq, command, x, y) of every item a download gets."""
    out = ep.receive(from_gcs(mavlink.MAVLink_mission_request_list_message(1, 1, mission_type)), "gcs", now_s)
    (count,) = [o.message.count for o in out if o.message.get_type() == "MISSION_COUNT"]
    got = []
    for seq in range(count):
        request = mavlink.MAVLink_mission_request_int_message(1, 1, seq, mission_type)
        got += [(o.message.seq, o.message.command, o.message.x, o.message.y)
                for o in ep.receive(from_gcs(request), "gcs", now_s) if o.message.get_type() == "MISSION_ITEM_INT"]
    return got


def wire(items: tuple[MissionItem, ...]) -> list[tuple[int, int, int, int]]:
    return [(i.seq, i.command, round(i.lat_deg * 1e7), round(i.lon_deg * 1e7)) for i in items]


def mission_acks(messages: list[Any]) -> list[int]:
    return [m.type for m in messages if m.get_type() == "MISSION_ACK"]


def test_a_mission_the_disk_refuses_is_refused_and_the_old_one_stays_in_force(disk: Disk) -> None:
    old = waypoints((0.0, 20.0), (10.0, 30.0))
    ep = endpoint_on(disk.state, storage=disk.port)
    assert mission_acks(upload(ep, old, 0.0)) == [mavlink.MAV_MISSION_ACCEPTED]
    disk.refuse()
    out = upload(ep, waypoints((0.0, 50.0)), 1.0)
    assert mission_acks(out) == [mavlink.MAV_MISSION_ERROR]
    assert f"Mission upload failed: could not be saved ({disk.reason.value}); the old one is kept" in texts(out)
    assert wire(ep.store.items(0)) == wire(old)
    assert ep.vehicle.mission is not None and len(ep.vehicle.mission.items) == 2  # the vehicle kept it too
    assert download(ep, 2.0) == wire(old)
    # A clear the disk refuses is refused the same way.
    out = [o.message for o in ep.receive(from_gcs(mavlink.MAVLink_mission_clear_all_message(1, 1, 0)), "gcs", 3.0)]
    assert mission_acks(out) == [mavlink.MAV_MISSION_ERROR] and wire(ep.store.items(0)) == wire(old)


def test_a_fence_the_disk_refuses_leaves_the_old_fence_in_force(disk: Disk) -> None:
    ep = endpoint_on(disk.state, storage=disk.port)
    small = fence_square(50.0)
    assert mission_acks(upload(ep, small, 0.0, mission_type=1)) == [mavlink.MAV_MISSION_ACCEPTED]
    fence_before = ep.vehicle.fence
    disk.refuse()
    out = upload(ep, fence_square(500.0), 1.0, mission_type=1)
    assert mission_acks(out) == [mavlink.MAV_MISSION_ERROR]
    assert f"Fence upload failed: could not be saved ({disk.reason.value}); the old one is kept" in texts(out)
    assert wire(ep.store.items(1)) == wire(small) and ep.vehicle.fence is fence_before
    assert download(ep, 2.0, mission_type=1) == wire(small)


def test_a_parameter_the_disk_refuses_takes_effect_and_is_said_unsaved(disk: Disk) -> None:
    ep = endpoint_on(disk.state, storage=disk.port)
    ep.params.save = ParamFile(disk.state / "params.json", storage=disk.port).save
    disk.refuse()
    msg = mavlink.MAVLink_param_set_message(1, 1, b"WP_RADIUS", 2.5, mavlink.MAV_PARAM_TYPE_REAL32)
    out = [o.message for o in ep.receive(from_gcs(msg), "gcs", 0.0)]
    (value,) = [m for m in out if m.get_type() == "PARAM_VALUE"]
    assert value.param_id == "WP_RADIUS" and value.param_value == pytest.approx(2.5)
    assert ep.params.params["WP_RADIUS"] == pytest.approx(2.5)
    assert ep.vehicle.params["WP_RADIUS"] == pytest.approx(2.5)  # in force in the vehicle
    assert f"Param WP_RADIUS set but not saved: {disk.reason.value}" in texts(out)
    assert not (disk.state / "params.json").exists()


def test_arm_with_a_refusing_disk_is_accepted_home_is_in_force_and_downloads_show_it(disk: Disk) -> None:
    ep = endpoint_on(disk.state, storage=disk.port)
    assert mission_acks(upload(ep, waypoints((0.0, 20.0)), 0.0)) == [mavlink.MAV_MISSION_ACCEPTED]
    t = feed_sensors(ep.vehicle, 0.0, 3.0)
    ep.vehicle.take_events()
    disk.refuse()
    out = command(ep, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, FORCE_ARM_MAGIC, now_s=t)
    assert acks(out) == [mavlink.MAV_RESULT_ACCEPTED] and ep.vehicle.armed
    assert f"Home set but not saved: {disk.reason.value}" in texts(out)
    assert ep.store.unsaved == {0}
    first = download(ep, t)[0]
    assert (first[2], first[3]) == (round(ep.vehicle.home[0] * 1e7), round(ep.vehicle.home[1] * 1e7))


# ----- the whole runtime, in this process, with a real pymavlink ground station -----------------
class Rover:
    """A ``Runtime`` on its own thread: NMEA from a pty (a fix at HOME, 5 Hz), the base's serial line
    a pty nobody answers, and a pymavlink ground station on UDP (``gcs``)."""

    def __init__(self, state: Path, port: StateDir | None = None, tlog: bool = True) -> None:
        self._stop = threading.Event()
        self._gps_master, gps_slave = os.openpty()
        self._base_master, base_slave = os.openpty()
        udp = free_udp_port()
        config = RuntimeConfig(gcs_urls=[f"udpout:127.0.0.1:{udp}"], gps_url=f"{os.ttyname(gps_slave)}:9600",
                               base_url=f"{os.ttyname(base_slave)}:115200", state_dir=state, tlog=tlog)
        self._slaves = (gps_slave, base_slave)
        self.runtime = Runtime(config, state_dir=port) if port is not None else Runtime(config)
        self._threads = [threading.Thread(target=self.runtime.run, daemon=True),
                         threading.Thread(target=self._feed, daemon=True)]
        for th in self._threads:
            th.start()
        self.gcs = Gcs(udp)  # heard after the start, as a ground station that connects later

    def _feed(self) -> None:
        lat_lon = tuple(_angle_fields(v, d, 5, pos, neg)[0] for v, d, pos, neg in
                        ((HOME[0], 2, "N", "S"), (HOME[1], 3, "E", "W")))
        cs = 0
        while not self._stop.is_set():
            now = time_field(cs)
            with contextlib.suppress(OSError):
                os.write(self._gps_master, format_gga(now, lat_lon, 1, 9, 0.9, 1400.0)
                         + format_rmc(now, "010125", lat_lon, 0.0, 0.0))
            with contextlib.suppress(OSError):
                os.read(self._base_master, 4096) if select.select([self._base_master], [], [], 0)[0] else None
            cs += 20
            self._stop.wait(0.2)

    @property
    def running(self) -> bool:
        return self._threads[0].is_alive()

    def close(self) -> None:
        self.gcs.close()
        self.runtime.stop()
        self._threads[0].join(10)
        self._stop.set()
        self._threads[1].join(5)
        for fd in (self._gps_master, self._base_master, *self._slaves):
            with contextlib.suppress(OSError):
                os.close(fd)


@contextlib.contextmanager
def rover(state: Path, port: StateDir | None = None, tlog: bool = True) -> Iterator[Rover]:
    r = Rover(state, port, tlog)
    try:
        yield r
    finally:
        r.close()


def wait_text(gcs: Gcs, start: str, timeout_s: float = 10.0) -> str:
    """The first STATUSTEXT (chunks joined) that starts with ``start``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for text in texts_of(gcs.texts):
            if text.startswith(start) and len(text) % 50:  # its last chunk has come
                return text
        gcs.recv(0.2)
    raise AssertionError(f"no status text starting {start!r}; heard {gcs.texts[-10:]}")


def texts_of(raw: list[str]) -> list[str]:
    """Chunks of 50 characters joined (the Gcs keeps them one by one)."""
    out: list[str] = []
    for text in raw:
        if out and len(out[-1]) % 50 == 0 and out[-1]:
            out[-1] += text
        else:
            out.append(text)
    return out


def arm_drive_and_go_on(r: Rover, reason: WriteFailure) -> None:
    """ARM (forced: no compass or base on these lines) is accepted with a refusing disk, home is
    said unsaved, and the loop goes on: heartbeats armed, a PARAM_SET in effect and said unsaved."""
    gcs = r.gcs
    gcs.wait_type("GPS_RAW_INT", 15, lambda m: m.fix_type >= 3)
    gcs.wait_type("GLOBAL_POSITION_INT", 15, lambda m: m.lat != 0)
    assert gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, FORCE_ARM_MAGIC) == mavlink.MAV_RESULT_ACCEPTED
    assert wait_text(gcs, "Home set but not saved") == f"Home set but not saved: {reason.value}"
    gcs.wait_type("HEARTBEAT", 5, lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    gcs.mav.param_set_send(1, 1, b"WP_RADIUS", 2.5, mavlink.MAV_PARAM_TYPE_REAL32)
    gcs.wait_type("PARAM_VALUE", 5, lambda m: m.param_id == "WP_RADIUS" and abs(m.param_value - 2.5) < 1e-6)
    assert wait_text(gcs, "Param WP_RADIUS") == f"Param WP_RADIUS set but not saved: {reason.value}"
    t0 = time.monotonic()
    beats = 0
    while time.monotonic() - t0 < 2.0:
        msg = gcs.recv(0.3)
        beats += msg is not None and msg.get_type() == "HEARTBEAT"
    assert beats >= 1 and r.running and r.runtime.cycles > 20
    assert r.runtime.vehicle.armed


def test_runtime_on_a_full_disk_arms_drives_on_and_says_what_is_not_saved(full_tmpfs: Path) -> None:
    """Issue 7: with writes failing, ARM raised OSError out of GcsEndpoint.receive and Runtime.run ended."""
    fill(full_tmpfs)
    with rover(full_tmpfs) as r:
        assert wait_text(r.gcs, "State dir refuses writes") == \
            "State dir refuses writes (disk full): mission, params, home not saved"
        arm_drive_and_go_on(r, WriteFailure.NO_SPACE)


def test_runtime_with_a_writer_that_fails_arms_and_goes_on(tmp_path: Path) -> None:
    state = tmp_path / "state"
    with rover(state, StateDir(state, writer=lambda path, text: (_ for _ in ()).throw(OSError(errno.EIO, "EIO")))) \
            as r:
        assert wait_text(r.gcs, "State dir refuses writes").startswith("State dir refuses writes (I/O error)")
        arm_drive_and_go_on(r, WriteFailure.IO_ERROR)


def test_runtime_starts_on_a_read_only_state_dir_and_says_so(tmp_path: Path) -> None:
    state = tmp_path / "ro"
    state.mkdir()
    why = _mount_tmpfs(state, f"ro,size={TMPFS_BYTES}")
    if why is not None:
        pytest.skip(why)
    try:
        with rover(state) as r:
            assert wait_text(r.gcs, "State dir refuses writes") == \
                "State dir refuses writes (read-only file system): mission, params, home not saved"
            assert wait_text(r.gcs, "Telemetry log off") == "Telemetry log off: read-only file system"
            assert r.runtime.tlog is None
            arm_drive_and_go_on(r, WriteFailure.READ_ONLY)
    finally:
        _umount(state)


def test_runtime_starts_when_the_state_dir_cannot_be_created(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-directory"
    blocker.write_text("a file where the state directory's parent should be\n")
    with rover(blocker / "state") as r:
        assert wait_text(r.gcs, "State dir refuses writes") == \
            "State dir refuses writes (no such directory): mission, params, home not saved"
        arm_drive_and_go_on(r, WriteFailure.NO_DIRECTORY)


def _remount_read_only(mount_point: Path) -> None:
    done = subprocess.run(["mount", "-o", "remount,ro", str(mount_point)], capture_output=True, text=True, timeout=10)
    assert done.returncode == 0, done.stderr


@pytest.fixture
def small_tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A real 1 MiB file system (root only), to be remounted read-only as an SD card does after errors."""
    mount_point = tmp_path / "sd"
    mount_point.mkdir()
    why = _mount_tmpfs(mount_point, "size=1m")
    if why is not None:
        pytest.skip(why)
    try:
        yield mount_point
    finally:
        _umount(mount_point)


def test_runtime_on_a_card_that_turns_read_only_keeps_the_old_mission_and_drives_on(small_tmpfs: Path) -> None:
    """The kernel remounts a failing SD card read-only under the running companion: uploads are refused
    (the old mission stays in force), parameters and home are in force but said unsaved, and the loop goes on."""
    state = small_tmpfs / "state"
    old = waypoints((0.0, 20.0), (10.0, 30.0))
    with rover(state, tlog=False) as r:  # a tmpfs will not turn read-only under a file open for writing
        assert r.gcs.upload([waypoint(i.seq, i.lat_deg, i.lon_deg, frame=0) for i in old]) == \
            mavlink.MAV_MISSION_ACCEPTED
        _remount_read_only(small_tmpfs)
        new = waypoints((0.0, 60.0))
        assert r.gcs.upload([waypoint(i.seq, i.lat_deg, i.lon_deg, frame=0) for i in new]) == mavlink.MAV_MISSION_ERROR
        assert wait_text(r.gcs, "Mission upload failed") == \
            "Mission upload failed: could not be saved (read-only file system); the old one is kept"
        assert wire(r.runtime.store.items(0)) == wire(old)
        arm_drive_and_go_on(r, WriteFailure.READ_ONLY)
    reloaded = MissionStore(state)
    assert reloaded.load() == () and wire(reloaded.items(0)) == wire(old)  # on the card: the old mission, whole


def test_a_corrupt_file_on_a_read_only_card_is_said_and_its_state_is_empty(small_tmpfs: Path) -> None:
    state = small_tmpfs / "state"
    store = MissionStore(state)
    assert store.replace(1, fence_square(50.0)) is None
    (state / "mission.json").write_text('{"format": "rover-companion-mission-store", "vers')
    _remount_read_only(small_tmpfs)
    with rover(state) as r:
        said = wait_text(r.gcs, str(state / "mission.json"))
        assert "not valid JSON" in said and "could not keep the bad file aside: read-only file system" in said
        assert r.runtime.store.item_count == 0 and wire(r.runtime.store.items(1)) == wire(fence_square(50.0))
        arm_drive_and_go_on(r, WriteFailure.READ_ONLY)
    assert (state / "mission.json").exists()  # where it was: nothing could move it


def test_a_state_file_that_cannot_be_read_is_said_and_kept_aside(tmp_path: Path) -> None:
    """EIO reading one file at start (a failing card): that type starts empty, the others load, the
    file is renamed out of the way of the next save (the home the vehicle sets writes mission.json
    at once), and the loop runs."""
    state = tmp_path / "state"
    store = MissionStore(state)
    assert store.replace(0, waypoints((0.0, 20.0))) is None and store.replace(1, fence_square(50.0)) is None
    original = (state / "mission.json").read_bytes()

    def failing_card(path: Path) -> bytes:
        if path.name == "mission.json":
            raise OSError(errno.EIO, os.strerror(errno.EIO), str(path))
        return path.read_bytes()

    with rover(state, StateDir(state, reader=failing_card)) as r:
        said = wait_text(r.gcs, str(state / "mission.json"))
        assert "cannot be read (I/O error); the mission is empty (the bad file is kept as mission.json.corrupt-" in said
        assert r.runtime.store.item_count == 0 and wire(r.runtime.store.items(1)) == wire(fence_square(50.0))
        r.gcs.wait_type("HEARTBEAT", 5)
        assert r.running
    (kept,) = state.glob("mission.json.corrupt-*")
    assert kept.read_bytes() == original


# ----- the real program: rover-companion sitl on a state directory that fills up ----------------
@pytest.mark.sitl
def test_the_real_program_on_a_disk_that_fills_up_drives_on_and_answers_truthfully(tmp_path: Path) -> None:
    mount_point = tmp_path / "sd"
    mount_point.mkdir()
    why = _mount_tmpfs(mount_point, "size=1m")
    if why is not None:
        pytest.skip(why)
    try:
        state = mount_point / "state"
        plan = tmp_path / "short.plan"
        home = waypoints((0.0, 14.0), (9.0, 24.0))
        save_plan(Mission(home=home[0], items=home[1:], cruise_speed_mps=0.75), plan)
        port = free_udp_port()
        with sitl_process(state, port, plan=str(plan)) as proc:
            gcs = Gcs(port)
            try:
                gcs.wait_type("HEARTBEAT", 30)
                gcs.wait_ready()
                fill(mount_point)  # the SD card is full from here on
                gcs.arm_when_ready()
                assert wait_text(gcs, "Home set but not saved") == "Home set but not saved: disk full"
                assert gcs.upload([waypoint(0, *HOME), waypoint(1, *FRAME.to_ll(0.0, 40.0))]) == \
                    mavlink.MAV_MISSION_ERROR
                assert wait_text(gcs, "Mission upload failed") == \
                    "Mission upload failed: could not be saved (disk full); the old one is kept"
                got = gcs.download()
                assert [(m.x, m.y) for m in got[1:]] == [(round(i.lat_deg * 1e7), round(i.lon_deg * 1e7))
                                                         for i in home[1:]]
                gcs.mav.param_set_send(1, 1, b"WP_RADIUS", 2.5, mavlink.MAV_PARAM_TYPE_REAL32)
                gcs.wait_type("PARAM_VALUE", 5, lambda m: m.param_id == "WP_RADIUS" and abs(m.param_value - 2.5) < 1e-6)
                assert wait_text(gcs, "Param WP_RADIUS") == "Param WP_RADIUS set but not saved: disk full"
                assert wait_text(gcs, "Telemetry log stopped", 15) == "Telemetry log stopped: disk full"
                gcs.wait_type("HEARTBEAT", 5, lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                assert gcs.set_mode(10) == mavlink.MAV_RESULT_ACCEPTED  # AUTO: it drives the old mission
                gcs.wait_type("MISSION_ITEM_REACHED", 60, lambda m: m.seq == 1)
                assert proc.poll() is None
                assert sum(texts_of(gcs.texts).count(t) for t in ("Telemetry log stopped: disk full",)) == 1
            finally:
                gcs.close()
    finally:
        _umount(mount_point)
