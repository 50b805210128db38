"""Telemetry log writer: every MAVLink packet in and out on the ground-station links, as a .tlog.

This module owns the .tlog file format and the file's lifetime: naming a new log in a directory,
appending records, flushing, closing. It reads no clock: every record is written with the Unix
time the caller passes (the runtime gives wall-clock time, so logs line up with other records of
the day, whatever the simulator's speed-up).

Format, as QGroundControl and MAVProxy write it and pymavlink reads it (``mavutil.
mavlink_connection(path)``, ``mavlogdump.py``): a sequence of records, each an 8-byte big-endian
unsigned count of microseconds since the Unix epoch followed by one whole MAVLink packet (v1 or
v2, signed or not), exactly the bytes that crossed the link. No header, no index; a log cut
short by a crash is readable up to its last whole record.

Flushing: records are buffered and written to the operating system at least every
``flush_interval_s`` of the times passed to ``write_*`` and ``maybe_flush`` (call that from the
event loop so a quiet link still gets its last records out), and always on ``flush``/``close``.
``close`` also fsyncs, so a clean shutdown leaves the whole log on the disk.

A disk that refuses the log (full, read-only, failing) never raises out of this module's writing
calls: ``open_in`` returns a ``WriteFailed`` instead of a writer, and the first write, flush or
close the disk refuses stops the log there (the file keeps its whole records up to the last
flush that succeeded; a torn last record is what ``iter_records`` already skips). The failure is
kept in ``failure`` and handed out once by ``take_failure``, for the runtime to say by
STATUSTEXT; every later write is a no-op. Logging stops rather than retries, because a retry
after a partial write would leave a torn record in the middle of the file, which no reader can
skip.

Received bytes are not trusted: ``write_received`` writes what a link delivered only when it is
one whole MAVLink packet and counts the rest (``skipped``) without raising, so random or mutated
frames at a ground-station port (which pymavlink's robust parser hands back as BAD_DATA) can
neither stop the program nor put a record in the log that readers would choke on.
"""

from __future__ import annotations

import os
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import TracebackType
from typing import BinaryIO, Protocol

from companion.io.storage import WriteFailed

__all__ = ["TLOG_SUBDIR", "TlogWriter", "iter_records", "packet_length", "tlog_file_name"]

TLOG_SUBDIR = "logs"  # logs live in STATE_DIR/logs/
TLOG_SUFFIX = ".tlog"
MAVLINK1_MAGIC = 0xFE
MAVLINK2_MAGIC = 0xFD
_V1_OVERHEAD = 8  # magic, len, seq, sysid, compid, msgid, crc(2)
_V2_OVERHEAD = 12  # magic, len, incompat, compat, seq, sysid, compid, msgid(3), crc(2)
_V2_SIGNATURE = 13
_V2_SIGNED_FLAG = 0x01
_TIMESTAMP = struct.Struct(">Q")
_BUFFER_BYTES = 1 << 20


class _HasMsgbuf(Protocol):
    def get_msgbuf(self) -> bytes | bytearray: ...


def packet_length(data: bytes | bytearray, offset: int = 0) -> int:
    """Length of the MAVLink packet starting at ``data[offset]`` (from its header), or ValueError
    if no MAVLink magic is there or the header is incomplete."""
    if len(data) - offset < 3:
        raise ValueError("too short for a MAVLink header")
    magic, payload_len = data[offset], data[offset + 1]
    if magic == MAVLINK1_MAGIC:
        return payload_len + _V1_OVERHEAD
    if magic == MAVLINK2_MAGIC:
        signed = data[offset + 2] & _V2_SIGNED_FLAG
        return payload_len + _V2_OVERHEAD + (_V2_SIGNATURE if signed else 0)
    raise ValueError(f"not a MAVLink packet (first byte 0x{magic:02x})")


def tlog_file_name(unix_time_s: float) -> str:
    """``YYYY-MM-DD_HH-MM-SS.tlog`` in UTC (no colons: safe on every file system)."""
    return time.strftime("%Y-%m-%d_%H-%M-%S", time.gmtime(unix_time_s)) + TLOG_SUFFIX


Opener = Callable[[Path], BinaryIO]


def _open_exclusive(path: Path) -> BinaryIO:
    return open(path, "xb", buffering=_BUFFER_BYTES)  # noqa: SIM115 - the writer owns it until close


class TlogWriter:
    """Appends timestamped MAVLink packets to one .tlog file."""

    def __init__(self, path: str | os.PathLike[str], flush_interval_s: float = 1.0,
                 start_unix_s: float | None = None, opener: Opener = _open_exclusive) -> None:
        """Create ``path`` (it must not exist: a log is never overwritten); OSError if it cannot be.
        ``opener`` opens it (tests pass one whose file fails)."""
        if not flush_interval_s >= 0.0:
            raise ValueError(f"flush_interval_s must be >= 0, got {flush_interval_s}")
        self.path = Path(path)
        self.flush_interval_s = flush_interval_s
        self._file: BinaryIO | None = opener(self.path)
        self._last_flush_s = start_unix_s
        self.records = 0
        self.bytes_written = 0
        self.skipped = 0  # received data that was not one whole packet (write_received)
        self.failure: WriteFailed | None = None
        self._failure_reported = False

    @classmethod
    def create(cls, directory: str | os.PathLike[str], unix_time_s: float,
               flush_interval_s: float = 1.0, opener: Opener = _open_exclusive) -> TlogWriter:
        """A new log in ``directory`` (created if missing) named after ``unix_time_s``; a second log
        started in the same second gets ``_2``, ``_3``... appended."""
        folder = Path(directory)
        folder.mkdir(parents=True, exist_ok=True)
        base = tlog_file_name(unix_time_s)[: -len(TLOG_SUFFIX)]
        for n in range(1, 10_000):
            candidate = folder / (base + (f"_{n}" if n > 1 else "") + TLOG_SUFFIX)
            try:
                return cls(candidate, flush_interval_s, start_unix_s=unix_time_s, opener=opener)
            except FileExistsError:
                continue
        raise FileExistsError(f"too many logs named {base}* in {folder}")

    @classmethod
    def open_in(cls, directory: str | os.PathLike[str], unix_time_s: float, flush_interval_s: float = 1.0,
                opener: Opener = _open_exclusive) -> TlogWriter | WriteFailed:
        """``create``, with a directory the disk refuses (read-only, full, missing and not
        creatable) answered by a ``WriteFailed`` instead of an exception."""
        try:
            return cls.create(directory, unix_time_s, flush_interval_s, opener=opener)
        except OSError as exc:
            return WriteFailed.from_os_error(f"{TLOG_SUBDIR}/{tlog_file_name(unix_time_s)}", exc)

    # ----- writing ----------------------------------------------------------------------------
    def write_packet(self, packet: bytes | bytearray, unix_time_s: float) -> None:
        """Append one whole MAVLink packet (ValueError if ``packet`` is not exactly one: for the
        packets the caller made itself; what a link delivered goes through ``write_received``). A
        no-op once the disk has refused the log."""
        if self.failure is not None:
            return
        f = self._open_file()
        if packet_length(packet) != len(packet):
            raise ValueError(f"expected one whole MAVLink packet, got {len(packet)} bytes "
                             f"for a {packet_length(packet)}-byte packet")
        if not unix_time_s >= 0.0:
            raise ValueError(f"timestamp must be a time after 1970, got {unix_time_s}")
        try:
            f.write(_TIMESTAMP.pack(round(unix_time_s * 1e6)) + bytes(packet))
        except OSError as exc:
            self._fail(exc)
            return
        self.records += 1
        self.bytes_written += _TIMESTAMP.size + len(packet)
        self.maybe_flush(unix_time_s)

    def write_received(self, packet: bytes | bytearray, unix_time_s: float) -> bool:
        """Append a packet a link delivered, if it is one whole MAVLink packet; anything else (the
        garbage a robust parser hands back as BAD_DATA, a torn frame) is not written, only counted
        in ``skipped``, and never raises: a hostile radio must not be able to stop the program
        through its log. True when written (or when the disk has already refused the log)."""
        try:
            whole = packet_length(packet) == len(packet)
        except ValueError:
            whole = False
        if not whole:
            self.skipped += 1
            return False
        self.write_packet(packet, unix_time_s)
        return True

    def write_message(self, msg: _HasMsgbuf, unix_time_s: float) -> None:
        """Append a pymavlink message as it was received or packed (its ``get_msgbuf()``)."""
        self.write_packet(bytes(msg.get_msgbuf()), unix_time_s)

    def write_stream(self, data: bytes | bytearray, unix_time_s: float) -> int:
        """Append every whole packet in ``data`` (bytes as one send or one read carried them, all at
        one time); returns how many. A trailing partial packet or garbage raises ValueError."""
        offset = 0
        count = 0
        while offset < len(data):
            n = packet_length(data, offset)
            if offset + n > len(data):
                raise ValueError(f"partial MAVLink packet at byte {offset}")
            self.write_packet(data[offset:offset + n], unix_time_s)
            offset += n
            count += 1
        return count

    def maybe_flush(self, unix_time_s: float) -> None:
        """Flush if ``flush_interval_s`` has passed since the last flush."""
        if self._file is None:
            return
        if self._last_flush_s is None:
            self._last_flush_s = unix_time_s
        if unix_time_s - self._last_flush_s >= self.flush_interval_s:
            self.flush()
            self._last_flush_s = unix_time_s

    def flush(self) -> None:
        if self.failure is not None:
            return
        try:
            self._open_file().flush()
        except OSError as exc:
            self._fail(exc)

    def close(self) -> None:
        if self._file is None:
            return
        f, self._file = self._file, None
        try:
            f.flush()
            os.fsync(f.fileno())
        except OSError as exc:
            self._file = f
            self._fail(exc)
        else:
            f.close()

    def take_failure(self) -> WriteFailed | None:
        """The failure that stopped the log, the first time it is asked for; None after that and
        while the log is well."""
        if self.failure is None or self._failure_reported:
            return None
        self._failure_reported = True
        return self.failure

    def _fail(self, exc: OSError) -> None:
        """Stop the log: keep why, drop the buffered records, close the file without raising."""
        self.failure = WriteFailed.from_os_error(f"{TLOG_SUBDIR}/{self.path.name}", exc)
        f, self._file = self._file, None
        if f is None:
            return
        raw = getattr(f, "raw", None)
        try:
            if raw is not None:
                raw.close()  # the buffer's unwritten records are lost with the disk's refusal
            f.close()
        except (OSError, ValueError):
            pass

    @property
    def closed(self) -> bool:
        return self._file is None

    def _open_file(self) -> BinaryIO:
        if self._file is None:
            raise ValueError(f"telemetry log {self.path.name} is closed")
        return self._file

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def iter_records(path: str | os.PathLike[str]) -> Iterator[tuple[float, bytes]]:
    """(unix_time_s, packet) for every whole record of a .tlog; stops quietly at a truncated tail
    (what a crash leaves), raises ValueError where the file is not a .tlog."""
    data = Path(path).read_bytes()
    offset = 0
    while offset + _TIMESTAMP.size + 3 <= len(data):
        (usec,) = _TIMESTAMP.unpack_from(data, offset)
        start = offset + _TIMESTAMP.size
        n = packet_length(data, start)
        if start + n > len(data):
            return
        yield usec / 1e6, data[start:start + n]
        offset = start + n
