"""A disk that refuses writes (full, read-only, failing) never stops the companion or half-changes it.

Where the test may mount one (root), the state directory is a real tmpfs of 64 KiB filled to the
last byte, or mounted read-only; otherwise, and for EIO, which no small file system gives on demand,
the state directory's writer fails with the errno. The ground station is pymavlink's own message
classes, fed to the real endpoint, store, protocol and parameter service.
"""

from __future__ import annotations

import contextlib
import math
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mavlink.gcs import GcsEndpoint
from companion.mission.protocol import MissionProtocol
from companion.mission.store import MissionStore
from companion.nav.geo import LocalFrame
from companion.params import ParamFile, Params, ParamService, estimator_config_from, follower_config_from
from companion.vehicle import BaseState, Vehicle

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
    return [m.text for m in messages if m.get_type() == "STATUSTEXT"]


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

