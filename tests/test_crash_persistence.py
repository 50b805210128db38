"""Nothing lost: ``kill -9`` of the companion at any moment leaves the old state or the new, never a mix.

Two levels:

* The save paths themselves (``MissionStore.replace``, ``ParamFile.save`` through ``StateDir``), in a
  forked child killed with SIGKILL at a random moment (seeded) while it saves one generation after
  another: every file left is exactly one generation's text and loads; only temporary files of
  the interrupted write are left beside it, and the next start removes them.
* The real program: ``rover-companion run`` as a process (no GPS or base plugged in: the lines are
  device paths that do not exist, as on a rover whose cables are out), a pymavlink ground station
  on UDP uploading missions, fences and rally points, setting parameters and home; the process is
  killed at random moments (seeded), restarted on the same state directory, and what it serves
  (downloads, PARAM_VALUE, HOME_POSITION) is the last acknowledged state or the one in flight.

Also here: a corrupt state file at start (truncated, garbage, another schema or version) is kept
aside, said by STATUSTEXT to a ground station that connects later, and only that file's state
starts at its defaults; and the vehicle's home, with its DO_SET_HOME lock, comes back after a
restart whatever seq 0 an upload brought.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import struct
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.io.storage import CORRUPT_MARK, StateDir
from companion.mission.items import MAV_CMD_NAV_WAYPOINT, MissionItem
from companion.mission.store import MissionStore, SavedHome, format_store_file
from companion.params import ParamFile, Params
from tests.sitl_gcs import REPO, Gcs, free_udp_port
from tests.test_persistence_faults import HOME as ROVER_STANDS
from tests.test_persistence_faults import rover

HOME_E7 = (384064500, -1107919200)  # MDRS, Utah
SEED = 8
# How many kills: the suite's defaults; a longer run (docs/safety.md, Nothing lost) sets them larger.
SAVE_KILLS = int(os.environ.get("CRASH_TEST_SAVE_KILLS", "100"))
PROCESS_KILLS = int(os.environ.get("CRASH_TEST_PROCESS_KILLS", "10"))
PARAM_CHOICES: dict[str, tuple[float, ...]] = {  # float32-exact values, so PARAM_VALUE echoes them exactly
    "WP_RADIUS": (1.0, 1.5, 2.5, 3.0, 4.25),
    "CRUISE_SPEED": (0.5, 1.0, 1.25, 2.0),
    "XTRK_P": (0.25, 0.5, 0.75, 1.5),
    "WP_PIVOT_ANGLE": (30.0, 45.0, 90.0),
}
PARAM_DEFAULTS = {name: struct.unpack("<f", struct.pack("<f", Params()[name]))[0] for name in PARAM_CHOICES}  # as sent
MISSION, FENCE, RALLY = 0, 1, 2
Wire = tuple[tuple[int, int, int, int], ...]  # (seq, command, lat e7, lon e7) of each item


# ----- generations: the content of upload number ``gen``, computable again from ``gen`` ---------------
def mission_wire(gen: int, home: tuple[int, int], count: int) -> Wire:
    """Home, then ``count`` waypoints on a line whose offset says ``gen`` (metres north, ~1e-5 deg)."""
    items = [(0, MAV_CMD_NAV_WAYPOINT, *home)]
    items += [(seq, MAV_CMD_NAV_WAYPOINT, HOME_E7[0] + 90 * seq + 7 * gen, HOME_E7[1] + 110 * gen)
              for seq in range(1, count + 1)]
    return tuple(items)


def fence_wire(gen: int) -> Wire:
    """A square inclusion polygon whose size says ``gen``."""
    half = 5000 + 100 * gen
    corners = ((-half, -half), (half, -half), (half, half), (-half, half))
    return tuple((seq, 5001, HOME_E7[0] + n, HOME_E7[1] + e) for seq, (n, e) in enumerate(corners))


def rally_wire(gen: int) -> Wire:
    return tuple((seq, 5100, HOME_E7[0] + 300 * seq + 3 * gen, HOME_E7[1] - 200 * gen) for seq in range(1 + gen % 4))


def as_items(wire: Wire) -> tuple[MissionItem, ...]:
    return tuple(MissionItem(seq=seq, command=command, frame=0, param1=4.0 if command == 5001 else 0.0,
                             lat_deg=lat / 1e7, lon_deg=lon / 1e7) for seq, command, lat, lon in wire)


def message(entry: tuple[int, int, int, int], mission_type: int) -> Any:
    seq, command, lat, lon = entry
    return mavlink.MAVLink_mission_item_int_message(1, 1, seq, 0, command, 0, 1, 4.0 if command == 5001 else 0.0,
                                                    0.0, 0.0, 0.0, lat, lon, 0.0, mission_type)


# ----- level 1: the save paths in a child killed at a random moment ------------------------------------
def _save_forever(state: Path, first_gen: int) -> None:
    """The child: save generation after generation of the mission and the parameters, as the runtime does."""
    port = StateDir(state)
    store = MissionStore(state, storage=port)
    params_file = ParamFile(state / "params.json", storage=port)
    gen = first_gen
    while True:
        store.replace(MISSION, as_items(mission_wire(gen, HOME_E7, 40 + gen % 60)))
        params = Params()
        params.set("WP_PIVOT_ANGLE", float(gen % 50))  # never the default (60): both are always in the file
        params.set("WP_RADIUS", 2.25 + (gen % 50) / 4.0)
        params_file.save(params)
        gen += 1


def _generation_on_disk(state: Path) -> tuple[int | None, int | None]:
    """The generation of mission.json and of params.json, checking each is that generation's exact text."""
    mission_gen = params_gen = None
    if (state / "mission.json").exists():
        store = MissionStore(state)
        assert store.load() == (), "mission.json does not load"
        items = store.items(MISSION)
        mission_gen = round((items[1].lon_deg * 1e7 - HOME_E7[1]) / 110)
        assert (state / "mission.json").read_text() == \
            format_store_file(MISSION, as_items(mission_wire(mission_gen, HOME_E7, 40 + mission_gen % 60)))
    if (state / "params.json").exists():
        loaded = ParamFile(state / "params.json").load()
        assert loaded.warnings == (), loaded.warnings
        params_gen = int(loaded.values["WP_PIVOT_ANGLE"])
        assert loaded.values["WP_RADIUS"] == 2.25 + params_gen / 4.0  # one save's values, not a mix
    return mission_gen, params_gen


def test_saves_killed_at_random_moments_leave_whole_files_of_one_generation(tmp_path: Path) -> None:
    rng = random.Random(SEED)
    state = tmp_path / "state"
    kills, interrupted, gen = SAVE_KILLS, 0, 0
    for _ in range(kills):
        pid = os.fork()
        if pid == 0:  # the child saves until it is killed; it never returns into pytest
            try:
                _save_forever(state, gen)
            finally:
                os._exit(1)
        time.sleep(rng.uniform(0.0, 0.03))
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        mission_gen, _ = _generation_on_disk(state)
        gen = (mission_gen or 0) + 1
        leftovers = sorted(state.glob(".*.tmp"))
        interrupted += bool(leftovers)
        assert not list(state.glob(f"*{CORRUPT_MARK}*"))
        assert StateDir(state).check() is None  # the next start: removes what the killed write left
        assert not list(state.glob(".*.tmp")) and not (state / ".write-probe").exists()
    # Most kills land inside a save (the fsyncs take most of the child's time): the window was hit.
    assert interrupted >= 1, "no kill landed between a temporary file's creation and its rename"
    print(f"{kills} kills, {interrupted} inside a save")


# ----- level 2: the real program ------------------------------------------------------------------------
@dataclass
class Model:
    """What the ground station knows: the state the last restart served (``base``: mission, fence,
    rally, params, and the home a DO_SET_HOME gave, None before one), the changes acknowledged since
    (``acked``), and, while a request is in flight, what it changes (a new home changes the home
    and the mission's seq 0, in one file).

    An upload is acknowledged only once it is on the disk; a PARAM_SET or DO_SET_HOME is answered
    when it takes effect and written a few ms later by the state port's writer thread (so that a
    kill never waits behind an fsync; ArduPilot queues its parameter saves the same way), files in
    the order they were handed over. A kill may so find an earlier whole state: every change up to
    the last acknowledged upload, then any prefix of the later acknowledged changes, or all of them
    and the one in flight. Never a mix, never an acknowledged upload lost."""

    base: dict[str, Any] = field(default_factory=lambda: {"mission": (), "fence": (), "rally": (),
                                                          "params": dict(PARAM_DEFAULTS), "set_home": None})
    acked: list[tuple[dict[str, Any], bool]] = field(default_factory=list)  # (change, on disk when acked)
    pending: dict[str, Any] | None = None

    @property
    def confirmed(self) -> dict[str, Any]:
        """The state with every acknowledged change (what the ground station was last told)."""
        return self._with(len(self.acked))

    def ack(self, change: dict[str, Any], durable: bool) -> None:
        self.acked.append((change, durable))
        self.pending = None

    def _with(self, count: int) -> dict[str, Any]:
        state = dict(self.base)
        for change, _ in self.acked[:count]:
            state.update(change)
        return state

    @staticmethod
    def served(state: dict[str, Any]) -> dict[str, Any]:
        """What a companion restarted on ``state`` serves: its home is the one set, else the stored seq 0."""
        mission = state["mission"]
        home = state["set_home"] or (mission[0][2:] if mission else None)
        return {**{k: v for k, v in state.items() if k != "set_home"}, "home": home}

    def candidates(self) -> list[dict[str, Any]]:
        """The states a kill may leave: from the last acknowledged upload's on, each prefix of the
        acknowledged changes, and all of them with the request in flight."""
        durable = max((i + 1 for i, (_, on_disk) in enumerate(self.acked) if on_disk), default=0)
        states = [self._with(n) for n in range(durable, len(self.acked) + 1)]
        return states + ([{**self.confirmed, **self.pending}] if self.pending else [])

    def check(self, seen: dict[str, Any], when: str) -> None:
        """What the restarted companion serves is one whole state of those, never a mix."""
        candidates = [self.served(c) for c in self.candidates()]
        differing = [sorted(k for k in seen if seen[k] != c.get(k)) for c in candidates]
        assert any(not d for d in differing), \
            f"{when}: neither the acknowledged state nor an earlier whole one nor the one in flight; " \
            f"keys differing from each candidate (oldest first): {differing}; served: {seen}"

    def settle(self, seen: dict[str, Any], outcomes: dict[str, int]) -> None:
        """Take the state the restarted companion serves as the new base; count what the request in
        flight became (found done, or not)."""
        acked = self.confirmed
        if self.pending:
            new = {**acked, **self.pending}
            if seen == self.served(new) and self.served(new) != self.served(acked):
                outcomes["new"] += 1
            else:
                outcomes["old"] += 1
        self.base = next(c for c in reversed(self.candidates()) if self.served(c) == seen)
        self.acked.clear()
        self.pending = None


class Companion:
    """``rover-companion run`` on ``state``, its output drained (a full pipe would stop it)."""

    def __init__(self, config: Path) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "companion.cli", "run", "--config", str(config)],
                                     cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.output: deque[str] = deque(maxlen=100)
        self._reader = threading.Thread(target=lambda: self.output.extend(iter(self.proc.stdout.readline, "")),
                                        daemon=True)
        self._reader.start()

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)
        self._reader.join(5)


def drain(gcs: Gcs) -> None:
    """Forget what a killed process sent (it is still in the socket's buffer)."""
    while gcs.conn.recv_match(blocking=False) is not None:
        pass


def download(gcs: Gcs, mission_type: int) -> Wire:
    def ask(send: Callable[[], None], pred: Callable[[Any], bool], what: str) -> Any:
        for _ in range(20):
            send()
            deadline = time.monotonic() + 0.5
            while time.monotonic() < deadline:
                msg = gcs.recv(0.1)
                if msg is not None and msg.get_type() != "BAD_DATA" and pred(msg):
                    return msg
        raise AssertionError(f"no {what}; texts {gcs.texts[-6:]}")

    count = ask(lambda: gcs.mav.mission_request_list_send(1, 1, mission_type),
                lambda m: m.get_type() == "MISSION_COUNT" and m.mission_type == mission_type, "MISSION_COUNT").count
    got = []
    for seq in range(count):
        item = ask(lambda s=seq: gcs.mav.mission_request_int_send(1, 1, s, mission_type),
                   lambda m, s=seq: m.get_type() == "MISSION_ITEM_INT" and m.seq == s
                   and m.mission_type == mission_type, f"item {seq}")
        got.append((item.seq, item.command, item.x, item.y))
    gcs.mav.mission_ack_send(1, 1, mavlink.MAV_MISSION_ACCEPTED, mission_type)
    return tuple(got)


def read_param(gcs: Gcs, name: str) -> float:
    for _ in range(20):
        gcs.mav.param_request_read_send(1, 1, name.encode(), -1)
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            msg = gcs.recv(0.1)
            if msg is not None and msg.get_type() == "PARAM_VALUE" and msg.param_id == name:
                return msg.param_value
    raise AssertionError(f"no PARAM_VALUE {name}")


def home_position(gcs: Gcs) -> tuple[int, int] | None:
    """HOME_POSITION's latitude and longitude (e7), or None when the companion has no home."""
    for _ in range(20):
        gcs.mav.command_long_send(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, mavlink.MAVLINK_MSG_ID_HOME_POSITION,
                                  0, 0, 0, 0, 0, 0)
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            msg = gcs.recv(0.1)
            if msg is None:
                continue
            if msg.get_type() == "HOME_POSITION":
                return msg.latitude, msg.longitude
            if msg.get_type() == "COMMAND_ACK" and msg.command == mavlink.MAV_CMD_REQUEST_MESSAGE \
                    and msg.result != mavlink.MAV_RESULT_ACCEPTED:
                return None
    raise AssertionError("no answer to REQUEST_MESSAGE HOME_POSITION")


def served_state(gcs: Gcs) -> dict[str, Any]:
    """Everything the restarted companion serves, as the model holds it."""
    return {"mission": download(gcs, MISSION), "fence": download(gcs, FENCE), "rally": download(gcs, RALLY),
            "params": {name: read_param(gcs, name) for name in PARAM_CHOICES}, "home": home_position(gcs)}


def upload(gcs: Gcs, wire: Wire, mission_type: int, killed: threading.Event, timeout_s: float = 5.0) -> bool:
    """MISSION_COUNT, an item per request, until MISSION_ACK: True when it says ACCEPTED (False once
    the companion is killed)."""
    gcs.mav.mission_count_send(1, 1, len(wire), mission_type)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = gcs.recv(0.1)
        if msg is None:
            if killed.is_set():
                return False
            continue
        kind = msg.get_type()
        if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and msg.mission_type == mission_type:
            gcs.mav.send(message(wire[msg.seq], mission_type))
        elif kind == "MISSION_ACK" and msg.mission_type == mission_type:
            return msg.type == mavlink.MAV_MISSION_ACCEPTED
    assert killed.is_set(), "the companion stopped answering an upload before it was killed"
    return False


def wait_for(gcs: Gcs, pred: Callable[[Any], bool], killed: threading.Event, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = gcs.recv(0.1)
        if msg is not None and msg.get_type() != "BAD_DATA" and pred(msg):
            return True
        if killed.is_set() and not msg:
            return False
    assert killed.is_set(), "the companion stopped answering before it was killed"
    return False


def operate(gcs: Gcs, model: Model, rng: random.Random, killed: threading.Event, gen: list[int]) -> None:
    """Requests one after another, each waiting for its answer, until the companion is killed: the
    request it was killed in stays ``model.pending``."""
    while not killed.is_set():
        gen[0] += 1
        g = gen[0]
        choice = rng.random()
        mission = model.confirmed["mission"]
        if choice < 0.35:
            # Seq 0 as QGroundControl sends it: the vehicle's home, or a planned one (not the home)
            home = Model.served(model.confirmed)["home"] or HOME_E7
            seq0 = home if rng.random() < 0.5 else (HOME_E7[0] - 20 * g, HOME_E7[1] + 30 * g)
            new = {"mission": mission_wire(g, seq0, rng.randint(5, 80))}
            model.pending = new
            done = upload(gcs, new["mission"], MISSION, killed)
        elif choice < 0.5:
            new = {"fence": fence_wire(g)}
            model.pending = new
            done = upload(gcs, new["fence"], FENCE, killed)
        elif choice < 0.6:
            new = {"rally": rally_wire(g)}
            model.pending = new
            done = upload(gcs, new["rally"], RALLY, killed)
        elif choice < 0.9:
            name = rng.choice(sorted(PARAM_CHOICES))
            value = rng.choice(PARAM_CHOICES[name])
            new = {"params": {**model.confirmed["params"], name: value}}
            model.pending = new
            gcs.mav.param_set_send(1, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32)
            done = wait_for(gcs, lambda m, n=name, v=value: m.get_type() == "PARAM_VALUE" and m.param_id == n
                            and m.param_value == v, killed)
        else:  # DO_SET_HOME: the home, and seq 0 of the stored mission (a mission of home only when there was none)
            lat, lon = HOME_E7[0] + 50 * g, HOME_E7[1] - 40 * g
            new = {"set_home": (lat, lon), "mission": ((0, MAV_CMD_NAV_WAYPOINT, lat, lon), *mission[1:])}
            model.pending = new
            # COMMAND_INT: its x, y are e7 integers (COMMAND_LONG's float32 would round the position)
            gcs.mav.command_int_send(1, 1, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, 0, 0,
                                     lat, lon, 0.0)
            done = wait_for(gcs, lambda m: m.get_type() == "COMMAND_ACK" and m.command == mavlink.MAV_CMD_DO_SET_HOME
                            and m.result == mavlink.MAV_RESULT_ACCEPTED, killed)
        if not done:
            return  # killed with the request in flight
        model.ack(new, durable=choice < 0.6)  # an upload is acknowledged once it is on the disk


@pytest.mark.realtime  # the real program in real time: one at a time, with the SITL tests
def test_kill_9_at_random_moments_leaves_the_old_state_or_the_new(tmp_path: Path) -> None:
    rng = random.Random(SEED)
    state = tmp_path / "state"
    port = free_udp_port()
    config = tmp_path / "rover.toml"
    config.write_text(f'gcs = ["udpout:127.0.0.1:{port}"]\ngps = "{tmp_path}/no-gps:9600"\n'
                      f'base = "{tmp_path}/no-base:115200"\nstate_dir = "{state}"\n')
    gcs = Gcs(port)
    model = Model()
    gen = [0]
    kills = {"at start": 0, "mid-operations": 0}
    outcomes = {"old": 0, "new": 0}  # a request in flight at the kill: found undone, or done
    homes_apart = 0  # restarts that found the home elsewhere than the uploaded seq 0 (and kept it)
    companion: Companion | None = None
    try:
        for cycle in range(PROCESS_KILLS):
            companion = Companion(config)
            killed = threading.Event()
            if cycle % 4 == 3:  # now and then while it starts: loading, the write probe, the first packets
                time.sleep(rng.uniform(0.0, 1.2))
                companion.kill()
                kills["at start"] += 1
                continue
            gcs.wait_type("HEARTBEAT", 30)
            seen = served_state(gcs)
            model.check(seen, f"cycle {cycle}")
            model.settle(seen, outcomes)
            homes_apart += bool(seen["home"] and seen["mission"] and seen["home"] != seen["mission"][0][2:])
            assert not [t for t in gcs.texts if "corrupt" in t or "kept" in t], gcs.texts
            assert not list(state.glob(f"*{CORRUPT_MARK}*")) and not list(state.glob(".*.tmp"))
            timer = threading.Timer(rng.uniform(0.05, 1.5), lambda c=companion, k=killed: (k.set(), c.kill()))
            timer.start()
            operate(gcs, model, rng, killed, gen)
            timer.join()
            kills["mid-operations"] += 1
            drain(gcs)
        companion = Companion(config)
        gcs.wait_type("HEARTBEAT", 30)
        seen = served_state(gcs)
        model.check(seen, "after the last kill")
        model.settle(seen, outcomes)
        assert all(seen.values()), f"a kind was never stored, the test did not try it: {seen}"
        assert sum(outcomes.values()) >= kills["mid-operations"] // 2, "the kills seldom met a request in flight"
    except BaseException:
        if companion is not None:
            print("---- rover-companion run, last lines ----\n" + "".join(companion.output), file=sys.stderr)
        raise
    finally:
        if companion is not None:
            companion.kill()
        gcs.close()
    print(f"kills: {kills}, requests: {gen[0]}, in flight at a kill: {outcomes}, home apart from seq 0: {homes_apart}")


# ----- corrupt files at start -------------------------------------------------------------------------
def _good_state(state: Path) -> None:
    """A state directory with a mission, a fence, rally points and two parameters."""
    store = MissionStore(state)
    assert store.replace(MISSION, as_items(mission_wire(1, HOME_E7, 6))) is None
    assert store.replace(FENCE, as_items(fence_wire(1))) is None
    assert store.replace(RALLY, as_items(rally_wire(1))) is None
    params = Params()
    params.set("WP_RADIUS", 3.0)
    params.set("CRUISE_SPEED", 1.25)
    assert ParamFile(state / "params.json").save(params) is None


def _wrong_version(text: str) -> str:
    return text.replace('"version": 1', '"version": 2')


def _wrong_schema(text: str) -> str:
    """Valid JSON of the right format and version, but not the shape: items renamed, params a list."""
    doc = json.loads(text)
    if "items" in doc:
        doc["waypoints"] = doc.pop("items")
    else:
        doc["params"] = sorted(doc["params"].items())
    return json.dumps(doc)


CORRUPTIONS: dict[str, Callable[[bytes], bytes]] = {
    "truncated": lambda data: data[: len(data) // 2],
    "empty": lambda data: b"",
    "garbage": lambda data: bytes(random.Random(len(data)).randrange(256) for _ in range(len(data))),
    "wrong schema": lambda data: _wrong_schema(data.decode()).encode(),
    "wrong version": lambda data: _wrong_version(data.decode()).encode(),
}
STATE_FILES = ("mission.json", "fence.json", "rally.json", "params.json")


@pytest.mark.parametrize("corruption", sorted(CORRUPTIONS))
@pytest.mark.parametrize("name", STATE_FILES)
def test_a_corrupt_state_file_is_kept_aside_and_only_its_state_starts_at_defaults(tmp_path: Path, name: str,
                                                                                 corruption: str) -> None:
    state = tmp_path / "state"
    _good_state(state)
    good = {n: (state / n).read_bytes() for n in STATE_FILES}
    bad = CORRUPTIONS[corruption](good[name])
    assert bad != good[name]
    (state / name).write_bytes(bad)
    port = StateDir(state, epoch_s=lambda: 1_797_456_180.0)  # 2026-12-16 21:23:00 UTC
    store = MissionStore(state, storage=port)
    problems = store.load()
    loaded = ParamFile(state / "params.json", storage=port).load()
    said = problems + loaded.warnings
    kept = f"{name}{CORRUPT_MARK}20261216T212300Z"
    assert len(said) == 1 and name in said[0] and kept in said[0], said
    assert (state / kept).read_bytes() == bad and not (state / name).exists()
    expected = {"mission.json": (MISSION, mission_wire(1, HOME_E7, 6)), "fence.json": (FENCE, fence_wire(1)),
                "rally.json": (RALLY, rally_wire(1))}
    for file_name, (mission_type, wire) in expected.items():
        assert store.items(mission_type) == (() if file_name == name else as_items(wire))
    assert loaded.values == ({} if name == "params.json" else {"WP_RADIUS": 3.0, "CRUISE_SPEED": 1.25})
    # A second corrupt copy later does not replace the first kept one.
    (state / name).write_bytes(bad + b"again")
    MissionStore(state, storage=port).load()
    ParamFile(state / "params.json", storage=port).load()
    assert (state / kept).read_bytes() == bad and (state / f"{kept}-2").read_bytes() == bad + b"again"


def statustexts(gcs: Gcs, seconds: float) -> list[tuple[int, str]]:
    """(severity, text) of the STATUSTEXTs heard in ``seconds``, chunks (one id) joined."""
    where: dict[int, int] = {}  # a chunked text's id -> its index in ``said``
    said: list[tuple[int, str]] = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        msg = gcs.recv(0.1)
        if msg is None or msg.get_type() != "STATUSTEXT":
            continue
        if msg.id and msg.id in where:
            severity, text = said[where[msg.id]]
            said[where[msg.id]] = (severity, text + msg.text)
            continue
        if msg.id:
            where[msg.id] = len(said)
        said.append((msg.severity, msg.text))
    return said


@pytest.mark.realtime
def test_the_real_program_keeps_corrupt_files_aside_says_so_and_starts_with_the_rest(tmp_path: Path) -> None:
    state = tmp_path / "state"
    _good_state(state)
    truncated = (state / "mission.json").read_bytes()[:100]
    (state / "mission.json").write_bytes(truncated)
    (state / "params.json").write_text(_wrong_version((state / "params.json").read_text()))
    port = free_udp_port()
    config = tmp_path / "rover.toml"
    config.write_text(f'gcs = ["udpout:127.0.0.1:{port}"]\ngps = "{tmp_path}/no-gps:9600"\n'
                      f'base = "{tmp_path}/no-base:115200"\nstate_dir = "{state}"\n')
    gcs = Gcs(port)
    companion = Companion(config)
    try:
        gcs.wait_type("HEARTBEAT", 30)
        said = [text for severity, text in statustexts(gcs, 2.0) if severity <= mavlink.MAV_SEVERITY_WARNING]
        (mission_text,) = {t for t in said if "mission.json" in t}
        (params_text,) = {t for t in said if "params.json" in t}
        assert "not valid JSON" in mission_text and "the mission is empty" in mission_text
        assert "version 2" in params_text and "defaults" in params_text
        (kept_mission,) = state.glob(f"mission.json{CORRUPT_MARK}*")
        (kept_params,) = state.glob(f"params.json{CORRUPT_MARK}*")
        assert kept_mission.read_bytes() == truncated and kept_mission.name in mission_text
        assert kept_params.name in params_text
        # Only those two start at their defaults: the fence and the rally points are in force.
        assert download(gcs, MISSION) == ()
        assert download(gcs, FENCE) == fence_wire(1) and download(gcs, RALLY) == rally_wire(1)
        assert read_param(gcs, "WP_RADIUS") == PARAM_DEFAULTS["WP_RADIUS"]
        # The companion works on: an upload is stored.
        assert upload(gcs, mission_wire(2, HOME_E7, 4), MISSION, threading.Event())
        companion.kill()
        log = "".join(companion.output)
        assert "mission.json" in log and "params.json" in log and "WARNING" in log  # and the log has them
        drain(gcs)
        gcs.texts.clear()
        companion = Companion(config)  # the next start: nothing left to complain about
        gcs.wait_type("HEARTBEAT", 30)
        assert not [t for _, t in statustexts(gcs, 1.0) if ".json" in t]
        assert download(gcs, MISSION) == mission_wire(2, HOME_E7, 4)
    finally:
        companion.kill()
        gcs.close()


# ----- home: the vehicle's, with its lock, not the seq 0 of the last upload ------------------------------
def test_the_vehicles_home_and_its_lock_survive_a_restart_whatever_seq_0_an_upload_brought(tmp_path: Path) -> None:
    store = MissionStore(tmp_path)
    assert store.set_home(38.4071, -110.7925, 1401.5, locked=True) is None
    planned = as_items(mission_wire(3, (HOME_E7[0] + 99_999, HOME_E7[1]), 5))  # a stale planned home at seq 0
    assert store.replace(MISSION, planned) is None
    again = MissionStore(tmp_path)
    assert again.load() == ()
    assert again.saved_home == SavedHome(38.4071, -110.7925, 1401.5, locked=True)
    assert again.items(MISSION) == planned  # downloads show what was uploaded, as before the restart
    assert again.clear(MISSION) is None
    cleared = MissionStore(tmp_path)
    cleared.load()
    assert cleared.saved_home == again.saved_home


def test_when_no_home_was_set_the_stored_seq_0_is_home_after_a_restart(tmp_path: Path) -> None:
    """As before the store kept a home: a plan stored by ``sitl``, an upload before the first fix."""
    items = as_items(mission_wire(1, HOME_E7, 3))
    doc = json.loads(format_store_file(MISSION, items))
    assert doc["home"] is None
    for variant in (doc, {k: v for k, v in doc.items() if k != "home"}):  # null, and a file from before the key
        (tmp_path / "mission.json").write_text(json.dumps(variant))
        store = MissionStore(tmp_path)
        assert store.load() == () and store.saved_home == SavedHome(HOME_E7[0] / 1e7, HOME_E7[1] / 1e7, 0.0)
    unset = ((0, MAV_CMD_NAV_WAYPOINT, 0, 0),)  # QGroundControl's seq 0 when it knows no home
    assert MissionStore(tmp_path).replace(MISSION, as_items(unset)) is None
    store = MissionStore(tmp_path)
    assert store.load() == () and store.saved_home is None


@pytest.mark.parametrize("home", [{"lat_deg": 38.4}, {"lat_deg": 91.0, "lon_deg": 0.0, "alt_m": 0.0, "locked": False},
                                  {"lat_deg": 38.4, "lon_deg": -110.7, "alt_m": 0.0, "locked": 1}, [38.4, -110.7]])
def test_a_malformed_home_makes_the_mission_file_corrupt(tmp_path: Path, home: Any) -> None:
    doc = json.loads(format_store_file(MISSION, as_items(mission_wire(1, HOME_E7, 3))))
    doc["home"] = home
    (tmp_path / "mission.json").write_text(json.dumps(doc))
    store = MissionStore(tmp_path)
    (problem,) = store.load()
    assert "home" in problem and store.items(MISSION) == () and store.saved_home is None
    assert list(tmp_path.glob(f"mission.json{CORRUPT_MARK}*"))


@pytest.mark.parametrize("locked", [True, False])
def test_a_restarted_runtime_keeps_a_ground_stations_home_through_the_next_arming(tmp_path: Path,
                                                                                 locked: bool) -> None:
    """DO_SET_HOME's home (locked) is where the restarted rover returns to, also after it is armed
    elsewhere; a home that only came from arming (not locked) moves to the next arming place, as before."""
    state = tmp_path / "state"
    store = MissionStore(state)
    set_e7 = (HOME_E7[0] + 9_000, HOME_E7[1] + 9_000)  # about 100 m from where the rover stands
    assert store.set_home(set_e7[0] / 1e7, set_e7[1] / 1e7, 0.0, locked=locked) is None
    assert store.replace(MISSION, as_items(mission_wire(2, (HOME_E7[0] - 50_000, HOME_E7[1]), 3))) is None
    with rover(state) as r:
        assert r.runtime.vehicle.home_locked is locked
        assert home_position(r.gcs) == set_e7
        r.gcs.wait_type("GPS_RAW_INT", 15, lambda m: m.fix_type >= 3)
        r.gcs.wait_type("GLOBAL_POSITION_INT", 15, lambda m: m.lat != 0)
        assert r.gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 2989) == mavlink.MAV_RESULT_ACCEPTED
        after = home_position(r.gcs)
    stands_e7 = (round(ROVER_STANDS[0] * 1e7), round(ROVER_STANDS[1] * 1e7))
    if locked:
        assert after == set_e7
    else:
        assert after is not None and abs(after[0] - stands_e7[0]) < 200 and abs(after[1] - stands_e7[1]) < 200
