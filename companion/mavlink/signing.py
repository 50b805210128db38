"""MAVLink 2 signing on ground-station links: the key file, who may pass unsigned, replays, the timestamp.

Owns the signing policy of the companion (docs/safety.md, "Signing"):

* **The key** is 32 bytes in a key file of 64 hex characters (``load_key_file``; anything else is
  a ``SigningKeyError`` naming the file). The all-zero key means signing is off, as in MAVLink's
  SETUP_SIGNING. ``write_key_file`` replaces the file atomically, readable by its owner only.
* **Incoming** (``Signing.admit``): with signing on, a packet on an ordinary link passes only with
  a good signature whose timestamp is newer than the last one of its stream (link id, system id,
  component id), or if it is RADIO_STATUS / RADIO (the telemetry radio's own reports, never
  signed), or an emergency stop / flight termination (``kill_request_of``: a stranger may stop the
  rover, nobody unsigned may move it; docs/safety.md defends the choice). Unsigned packets, bad
  signatures and replays are dropped and counted (``SigningCounts``). A link marked secure in
  the config (USB, a UDP port on the Pi itself) passes everything, as ArduPilot's channel 0.
* **SETUP_SIGNING** (``Signing.setup``) is taken only on a secure link: it sets, changes or (all
  zeros) turns off the key, at once and in the key file.
* **Outgoing**: the runtime's pymavlink ``MAVLink`` object signs every packet it packs with
  ``Signing.outgoing`` (pymavlink's own ``MAVLinkSigning`` state); ``before_send`` moves its
  timestamp (10 us units since 2015-01-01) up to the wall clock.
* **The timestamp never goes back across restarts**: ``signing.json`` in the state directory holds
  a timestamp the companion has not reached yet; it is moved on (written atomically) before the
  companion's timestamp gets within 10 s of it, and a restart starts from it. ArduPilot saves every
  30 s and starts 60 s past the saved value; a reservation keeps the promise also when a ground
  station's newer timestamp moves ours forward.

Why not pymavlink's incoming check (``MAVLink.signing.secret_key`` on each parser): its
``check_signature`` records a stream's timestamp before it compares the signature, so one forged
frame with a far-future timestamp would lock the owner's stream out (the MAVLink C library checks
the signature first); its stream table lives in each parser, and the runtime has one parser per
UDP peer, so a replay from another source port would be a new stream; and it counts a replay as
a bad signature. Signing outgoing packets is pymavlink's, unchanged.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import json
import os
import struct
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.io.storage import StateDir, WriteFailed
from companion.mavlink.commands import kill_request
from companion.mission.plan_files import atomic_write_text
from companion.safety import KillRequest

__all__ = ["DEFAULT_KEY_FILE", "KEY_BYTES", "STATE_FILE", "Admission", "SetupOutcome", "SetupResult", "Signing",
           "SigningCounts", "SigningKeyError", "key_file_text", "kill_request_of", "load_key_file",
           "timestamp_of", "write_key_file"]

KEY_BYTES = 32
SIGNING_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01T00:00:00Z
TICKS_PER_S = 100_000  # the signature's timestamp counts 10 us
NEW_STREAM_WINDOW = 60 * TICKS_PER_S  # a new stream may be at most a minute behind us (the C library's rule)
RESERVE_TICKS = 30 * TICKS_PER_S  # how far ahead signing.json promises
REFRESH_TICKS = 10 * TICKS_PER_S  # move the promise on when we get this close to it
MAX_STREAMS = 64  # streams remembered; only packets with a good signature add one
REPORT_INTERVAL_S = 10.0  # drops are said by STATUSTEXT at most this often
STATE_FILE = "signing.json"
DEFAULT_KEY_FILE = "signing.key"  # in the state directory, when the config names no key file
_IFLAG_SIGNED = 0x01
_SIGNATURE_LEN = 13  # link id (1), timestamp (6), signature (6)
_TIMESTAMP = struct.Struct("<IH")
_MAGIC_V2 = 0xFD
# Sent by the telemetry radio itself, which has no key (ArduPilot's accept list).
ALWAYS_UNSIGNED = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_RADIO})
_DISABLED = bytes(KEY_BYTES)


class SigningKeyError(ValueError):
    """A key file that is not 64 hex characters (32 bytes), or cannot be read."""


def timestamp_of(epoch_s: float) -> int:
    """The signing timestamp of a Unix time: 10 us units since 2015-01-01 (0 before)."""
    return max(0, int((epoch_s - SIGNING_EPOCH_UNIX_S) * TICKS_PER_S))


def load_key_file(path: str | os.PathLike[str]) -> bytes:
    """The 32-byte key in ``path``: 64 hex characters, surrounding white space ignored."""
    path = Path(path)
    try:
        text = path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as exc:
        raise SigningKeyError(f"signing key {path}: cannot be read ({exc})") from exc
    body = text.strip()
    if len(body) != 2 * KEY_BYTES or any(ch not in "0123456789abcdefABCDEF" for ch in body):
        raise SigningKeyError(f"signing key {path}: expected 64 hex characters (a 32-byte key), found "
                              f"{len(body)} characters{'' if body.isalnum() else ' with other symbols'}; make "
                              f"one with: python3 -c \"import secrets; print(secrets.token_hex(32))\" > {path.name}")
    return bytes.fromhex(body)


def key_file_text(key: bytes) -> str:
    return key.hex() + "\n"


def write_key_file(path: str | os.PathLike[str], key: bytes) -> None:
    """Replace the key file atomically (temporary file, fsync, rename, fsync of the directory), mode
    0600; raises OSError, leaving the old file whole."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(target, key_file_text(key), mode=0o600)


def kill_request_of(msg: Any) -> KillRequest | None:
    """The kill a COMMAND_LONG / COMMAND_INT asks for (QGC's Emergency Stop, flight termination), or None:
    the command handlers' own rule (``companion.mavlink.commands.kill_request``), so that what passes
    unsigned is exactly what kills."""
    if msg.get_type() not in ("COMMAND_LONG", "COMMAND_INT"):
        return None
    return kill_request(msg.command, msg.param1, msg.param2)


class Admission(enum.Enum):
    """What ``Signing.admit`` decided about one packet."""

    OPEN = "open"  # signing is off, or the link is secure
    SIGNED = "signed"  # a good signature with a newer timestamp
    RADIO = "radio"  # RADIO_STATUS / RADIO: the radio's own reports, never signed
    KILL = "kill"  # an emergency stop or flight termination without a good signature: taken anyway
    UNSIGNED = "unsigned"  # dropped
    BAD_SIGNATURE = "bad_signature"  # dropped: wrong key, or the packet was altered
    REPLAY = "replay"  # dropped: a timestamp not newer than its stream's last one (or too old for a new stream)

    @property
    def admitted(self) -> bool:
        return self in _ADMITTED


_ADMITTED = frozenset({Admission.OPEN, Admission.SIGNED, Admission.RADIO, Admission.KILL})


@dataclass(frozen=True, slots=True)
class SigningCounts:
    """Packets refused (and the few let through unsigned) since the companion started."""

    unsigned: int = 0
    bad_signature: int = 0
    replay: int = 0
    unsigned_kills: int = 0  # kills taken without a good signature
    setup_refused: int = 0  # SETUP_SIGNING on a link that is not secure

    @property
    def dropped(self) -> int:
        return self.unsigned + self.bad_signature + self.replay + self.setup_refused


class SetupOutcome(enum.Enum):
    KEY_SET = "key_set"  # a new key is in force on every link
    SIGNING_OFF = "signing_off"  # the all-zero key: signing is off
    REFUSED_INSECURE = "refused_insecure"  # not a secure link: nothing changed
    NOT_FOR_US = "not_for_us"  # addressed to another system: ignored


@dataclass(frozen=True, slots=True)
class SetupResult:
    outcome: SetupOutcome
    link_name: str
    not_saved: WriteFailed | None = None  # the key file refused the write: in force until a restart


class Signing:
    """The signing state of the companion's ground-station links (see the module docstring).

    :param key: the key in force (None or all zeros: signing off).
    :param key_path: where SETUP_SIGNING writes a new key.
    :param state_dir: where ``signing.json`` (the timestamp promise) is kept.
    :param epoch_s: the wall clock now (seconds since 1970), for the first timestamp.
    """

    def __init__(self, key: bytes | None, key_path: Path, state_dir: StateDir, epoch_s: float,
                 system_id: int = 1) -> None:
        self.key_path = key_path
        self.system_id = system_id
        self._state = state_dir
        self.outgoing = mavlink.MAVLinkSigning()  # the runtime's MAVLink object signs with this
        self.outgoing.link_id = 0
        self.counts = SigningCounts()
        self._reported = SigningCounts()
        self.pending = False  # something to report: counts changed, or signing.json refused a write
        self._next_report_s = -float("inf")
        self.state_problem: str | None = None  # a signing.json that did not load, for the start-up texts
        self.save_failed: WriteFailed | None = None  # signing.json refused a write: said once
        self._saving = True
        self._promise_in_flight = False  # a signing.json handed to a background port, not yet written
        self._streams: dict[tuple[int, int, int], int]  # (link id, sysid, compid) -> its last timestamp
        self._promised, self._streams = self._load_state()
        self.outgoing.timestamp = max(self._promised, timestamp_of(epoch_s))
        self._set_key(key)

    # ----- state --------------------------------------------------------------------------------
    @property
    def enabled(self) -> bool:
        return self.outgoing.secret_key is not None

    @property
    def frame_overhead_bytes(self) -> int:
        """What signing adds to every frame sent (the telemetry budget counts it)."""
        return _SIGNATURE_LEN if self.enabled else 0

    @property
    def timestamp(self) -> int:
        """The timestamp the next signed packet will carry."""
        return self.outgoing.timestamp

    def _set_key(self, key: bytes | None) -> None:
        on = key is not None and key != _DISABLED
        self.outgoing.secret_key = key if on else None
        self.outgoing.sign_outgoing = on
        if on:
            self._keep_promise()

    def _load_state(self) -> tuple[int, dict[tuple[int, int, int], int]]:
        """signing.json: the promised timestamp and the streams' last timestamps (none: 0 and {})."""
        path = self._state.file(STATE_FILE)
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            value = doc["timestamp"]
            if not isinstance(value, int) or value < 0:
                raise ValueError(f"timestamp {value!r}")
            streams = {}
            for entry in doc.get("streams", [])[:MAX_STREAMS]:
                if isinstance(entry, list) and len(entry) == 4 and all(isinstance(v, int) and v >= 0 for v in entry):
                    streams[(entry[0], entry[1], entry[2])] = entry[3]
            return value, streams
        except FileNotFoundError:
            return 0, {}
        except (OSError, ValueError, KeyError, TypeError) as exc:
            self.state_problem = f"{STATE_FILE}: {exc.__class__.__name__}"
            return 0, {}

    def _keep_promise(self, save_now: bool = False) -> None:
        """Before the timestamp gets near what signing.json promised, promise more (written first);
        ``save_now``: write it anyway (a new stream, the end of the run)."""
        if self.outgoing.timestamp + REFRESH_TICKS <= self._promised and not save_now:
            return
        if self._promise_in_flight and not save_now:  # the port is writing the last one (off the loop)
            return
        promise = max(self._promised, self.outgoing.timestamp + RESERVE_TICKS)
        streams = [[*stream, last] for stream, last in self._streams.items()]
        pending = self._state.submit(STATE_FILE, json.dumps({"timestamp": promise, "streams": streams}) + "\n")
        if pending.done:
            self._promise_saved(promise, pending.failed)
        else:  # a background port: in force once written; the old promise is still REFRESH_TICKS ahead
            self._promise_in_flight = True
            pending.on_done = lambda done: self._promise_saved(promise, done.failed)

    def _promise_saved(self, promise: int, failed: WriteFailed | None) -> None:
        self._promise_in_flight = False
        if failed is None:
            self._promised = max(self._promised, promise)
            self._saving = True
        else:
            if self._saving:  # said once per failure, not at every retry
                self.save_failed = failed
                self.pending = True
            self._saving = False
            self._promised = self.outgoing.timestamp + 2 * REFRESH_TICKS  # try again 10 s on, not every packet

    def before_send(self, epoch_s: float) -> None:
        """Before packing: the timestamp is at least the wall clock, and signing.json is ahead of it."""
        if not self.enabled:
            return
        self.outgoing.timestamp = max(self.outgoing.timestamp, timestamp_of(epoch_s))
        self._keep_promise()

    # ----- incoming -------------------------------------------------------------------------------
    def admit(self, frame: bytes, msg_id: int, secure: bool, kill: bool = False) -> Admission:
        """Whether one packet (its whole frame as received) may reach the vehicle; counts the refused."""
        if not self.enabled or secure:
            return Admission.OPEN
        verdict = self._verify(frame)
        if verdict is Admission.SIGNED:
            return verdict
        if msg_id in ALWAYS_UNSIGNED:
            return Admission.RADIO
        if kill:
            self._count(unsigned_kills=1)
            return Admission.KILL
        if verdict is Admission.UNSIGNED:
            self._count(unsigned=1)
        elif verdict is Admission.BAD_SIGNATURE:
            self._count(bad_signature=1)
        else:
            self._count(replay=1)
        return verdict

    def _count(self, **more: int) -> None:
        self.counts = replace(self.counts, **{k: getattr(self.counts, k) + n for k, n in more.items()})
        self.pending = True

    def _verify(self, frame: bytes) -> Admission:
        """SIGNED, UNSIGNED, BAD_SIGNATURE or REPLAY; a stream's timestamp is recorded only after its
        signature checks out."""
        if len(frame) < 12 + _SIGNATURE_LEN or frame[0] != _MAGIC_V2 or not frame[2] & _IFLAG_SIGNED:
            return Admission.UNSIGNED
        key = self.outgoing.secret_key
        assert key is not None
        expected = hashlib.sha256(key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, bytes(frame[-6:])):
            return Admission.BAD_SIGNATURE
        link_id = frame[-_SIGNATURE_LEN]
        low, high = _TIMESTAMP.unpack_from(frame, len(frame) - 12)
        stamp = low | (high << 32)
        stream = (link_id, frame[5], frame[6])
        last = self._streams.get(stream)
        if last is not None:
            if stamp <= last:
                return Admission.REPLAY
        elif stamp + NEW_STREAM_WINDOW < self.outgoing.timestamp or len(self._streams) >= MAX_STREAMS:
            return Admission.REPLAY
        self._streams[stream] = stamp
        if stamp > self.outgoing.timestamp:  # our next timestamp is at least theirs (as the C library)
            self.outgoing.timestamp = stamp
        self._keep_promise(save_now=last is None)  # a new stream is kept at once: it survives a restart
        return Admission.SIGNED

    def close(self) -> None:
        """At the end of a run: the streams' last timestamps are kept, so none is taken twice after a
        restart."""
        if self.enabled:
            self._keep_promise(save_now=True)

    # ----- SETUP_SIGNING ----------------------------------------------------------------------------
    def setup(self, msg: Any, secure: bool, link_name: str) -> SetupResult:
        """SETUP_SIGNING: on a secure link, the new key (all zeros: off) is in force at once and written
        to the key file; elsewhere it is refused and counted."""
        if msg.target_system not in (0, self.system_id):
            return SetupResult(SetupOutcome.NOT_FOR_US, link_name)
        if not secure:
            self._count(setup_refused=1)
            return SetupResult(SetupOutcome.REFUSED_INSECURE, link_name)
        key = bytes(msg.secret_key)
        off = key == _DISABLED
        self.outgoing.timestamp = max(self.outgoing.timestamp, int(msg.initial_timestamp))
        self._set_key(key)
        not_saved = None
        try:
            write_key_file(self.key_path, key)
        except OSError as exc:
            not_saved = WriteFailed.from_os_error(self.key_path.name, exc)
        return SetupResult(SetupOutcome.SIGNING_OFF if off else SetupOutcome.KEY_SET, link_name, not_saved)

    # ----- reports ----------------------------------------------------------------------------------
    def report_due(self, now_s: float) -> SigningCounts | None:
        """The counts, when packets were refused since the last report and the last is 10 s old."""
        if now_s < self._next_report_s or self.counts == self._reported:
            return None
        self.pending = self.save_failed is not None
        self._reported = self.counts
        self._next_report_s = now_s + REPORT_INTERVAL_S
        return self.counts

    def take_save_failure(self) -> WriteFailed | None:
        failed, self.save_failed = self.save_failed, None
        self.pending = self.counts != self._reported
        return failed
