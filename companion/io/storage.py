"""The state directory as an IO port: every write's failure comes back as a typed value, never raised.

This module owns writing the companion's persistent state (mission, fence, rally, parameters,
home: small JSON files in ``STATE_DIR``) and the vocabulary of a failed write:

* ``WriteFailure``, the reason, derived from the OS error number (``failure_of``): the disk is
  full (ENOSPC, EDQUOT), the file system is read-only (EROFS), the device failed (EIO),
  permission is denied (EACCES, EPERM), the directory is missing or not a directory, or another
  error. Control flow reads this enum, never an error's text.
* ``WriteFailed``, the value a refused write (or read: ``read_bytes``) returns: what was being
  written, the reason, the errno. ``text`` is made from them for STATUSTEXT and the log.
* ``StateDir``, the port the runtime owns and hands to the ``MissionStore``, the ``ParamFile`` and
  the signing module: ``write_text(name, text)`` creates the directory if needed and replaces the file atomically
  (``plan_files.atomic_write_text``: a failure leaves the old file whole and no temporary file),
  returning None when the file is on the disk and a ``WriteFailed`` otherwise. ``check()``, at
  start, creates the directory and writes and removes a small probe file, so a full, read-only or
  uncreatable state directory is said at once instead of at the first save.
* ``StateDir.set_aside(name)``: a state file that does not load is renamed
  ``<name>.corrupt-<UTC time>`` (``corrupt_name``), never overwritten by the next save nor by a
  later corrupt file; ``StateDir.remove_leftovers()``: the temporary files of writes a crash
  (``kill -9``, power cut) interrupted between creating and renaming them are removed at start.

Atomicity: every state file is written whole by one ``atomic_write_text`` (temporary file in the
same directory, fsync, rename over the old file, fsync of the directory), and every change the
companion persists is one file: an upload writes only its type's file, a parameter set writes
``params.json`` (all non-default values), a new home rewrites ``mission.json`` (home is its seq 0).
Nothing is split across two files, so no crash can leave a state half old and half new; the
mission cursor is not persisted (a restart begins the mission at item 1, MIS_RESTART = 0).

Writes off the loop (``StateDir(..., background=True)``, the rover's): ``submit(name, text)``
hands the content to the port's writer thread and returns a ``PendingWrite`` at once; the loop
picks the result up on a later pass (``poll``, which calls the waiter's ``on_done`` on the loop's
thread), so a kill, a control cycle or telemetry never waits behind an fsync (tens of ms on a PC's
disk, hundreds on a Pi's SD card). One thread writes one file at a time, in the order the files
were handed over; a content still waiting when a newer one of the same file comes is dropped and
its waiters get the newer one's result, so an older content is never written after a newer.
``settle`` waits for the thread (the lockstep simulator calls it between passes, so a result
reaches the next pass whatever the host's disk); ``close`` writes what is pending within a bound.
Without ``background`` (the default; tests, tools, simulators) ``submit`` writes before it
returns, and the ``PendingWrite`` is done then.

Why a port and not effects queued in the core: the mission protocol must answer the final
MISSION_ACK of an upload truthfully (ACCEPTED only once the list is on the disk, else
MAV_MISSION_ERROR with the old list still in force); it waits for the ``PendingWrite`` in a state
of its own (``UploadState.SAVING``). A port that reports its failure as a value keeps that answer
exact and keeps the core's code free of ``try``/``except OSError``: the core decides what a
failure means (refuse an upload; keep a parameter and say it is unsaved; keep home in force), the
port only tells it. The writer is injectable (``StateDir(path, writer=...)``) so tests can make any
errno happen, or hold a write; a real full or read-only file system gives the same values.
"""

from __future__ import annotations

import contextlib
import enum
import errno
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from companion.mission.plan_files import atomic_write_text, fsync_directory

__all__ = ["CORRUPT_MARK", "PROBE_NAME", "PendingWrite", "StateDir", "StateWriter", "WriteFailed", "WriteFailure",
           "corrupt_name", "failure_of"]

log = logging.getLogger(__name__)

PROBE_NAME = ".write-probe"
CORRUPT_MARK = ".corrupt-"
# atomic_write_text's temporary files: ".<name>.<random>.tmp" beside the file they replace.
_TEMP_GLOB = ".*.tmp"
_PROBE_TEXT = "rover-companion checks that its state directory takes writes\n" * 8  # about 500 bytes


WRITE_WAIT_S = 5.0  # the longest StateDir.write_text waits for the writer thread (as an upload's save_timeout_s)


class WriteFailure(enum.Enum):
    """Why a write to the state directory failed; the value is the phrase a person reads."""

    NO_SPACE = "disk full"
    READ_ONLY = "read-only file system"
    IO_ERROR = "I/O error"
    NO_PERMISSION = "permission denied"
    NO_DIRECTORY = "no such directory"
    OTHER = "write error"
    TIMED_OUT = "write timed out"  # a background write not done within its bound (a stalled SD card)


_BY_ERRNO = {
    errno.ENOSPC: WriteFailure.NO_SPACE,
    errno.EDQUOT: WriteFailure.NO_SPACE,
    errno.EROFS: WriteFailure.READ_ONLY,
    errno.EIO: WriteFailure.IO_ERROR,
    errno.EACCES: WriteFailure.NO_PERMISSION,
    errno.EPERM: WriteFailure.NO_PERMISSION,
    errno.ENOENT: WriteFailure.NO_DIRECTORY,
    errno.ENOTDIR: WriteFailure.NO_DIRECTORY,
}


def failure_of(exc: OSError) -> WriteFailure:
    """The reason an OSError stands for (by its errno; OTHER when it has none we know)."""
    return _BY_ERRNO.get(exc.errno, WriteFailure.OTHER) if exc.errno is not None else WriteFailure.OTHER


@dataclass(frozen=True, slots=True)
class WriteFailed:
    """A write the disk refused: ``what`` (a file name, e.g. ``mission.json``), why, and the errno."""

    what: str
    reason: WriteFailure
    errno: int | None = None

    @classmethod
    def from_os_error(cls, what: str, exc: OSError) -> WriteFailed:
        return cls(what, failure_of(exc), exc.errno)

    @property
    def text(self) -> str:
        """``mission.json: disk full``."""
        return f"{self.what}: {self.reason.value}"


def corrupt_name(name: str, epoch_s: float) -> str:
    """``mission.json.corrupt-20261216T212300Z``: where a file that did not load is kept (UTC)."""
    return f"{name}{CORRUPT_MARK}{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime(epoch_s))}"


@dataclass(slots=True, eq=False)
class PendingWrite:
    """One file content handed to the port (``StateDir.submit``). ``done`` once the loop has picked
    up its result (``StateDir.poll``, on the loop's thread); ``failed`` is then None (the content,
    or a newer content of the same file, is on the disk) or why not. ``on_done`` is called then,
    on the loop's thread, with this object."""

    name: str
    on_done: Callable[[PendingWrite], None] | None = None
    done: bool = False
    failed: WriteFailed | None = None


class StateWriter(Protocol):
    """What the store and the parameter file need of the state directory."""

    def write_text(self, name: str, text: str) -> WriteFailed | None: ...

    def submit(self, name: str, text: str,
               on_done: Callable[[PendingWrite], None] | None = None) -> PendingWrite: ...

    def read_bytes(self, name: str) -> bytes | None | WriteFailed: ...

    def set_aside(self, name: str) -> str | WriteFailed: ...


Writer = Callable[[Path, str], None]
Reader = Callable[[Path], bytes]


def _read(path: Path) -> bytes:
    return path.read_bytes()


class StateDir:
    """The state directory: atomic writes whose failures are values.

    :param path: the directory (created, with its parents, on ``check`` and on each write).
    :param writer: writes one file atomically or raises OSError; ``atomic_write_text`` by default.
    :param epoch_s: the wall clock (seconds since 1970) that names set-aside files.
    :param reader: reads one file or raises OSError (tests make a failing SD card's EIO with it).
    :param background: ``submit`` hands the content to a writer thread and returns at once (the
        rover's loop); False: ``submit`` writes before it returns and its result is ready then.
    """

    def __init__(self, path: str | os.PathLike[str], writer: Writer = atomic_write_text,
                 epoch_s: Callable[[], float] = time.time, reader: Reader = _read, *,
                 background: bool = False) -> None:
        self.path = Path(path)
        self._writer = writer
        self._epoch_s = epoch_s
        self._reader = reader
        self.background = background
        self.handed_over = 0  # contents submitted so far (benchmarks count the passes that did)
        self._cond = threading.Condition()
        # name -> (newest content, everyone waiting for it); insertion order is the writing order.
        self._queued: dict[str, tuple[str, list[PendingWrite]]] = {}
        self._writing: str | None = None
        self._results: list[tuple[PendingWrite, WriteFailed | None]] = []
        self._thread: threading.Thread | None = None
        self._closed = False

    def read_bytes(self, name: str) -> bytes | None | WriteFailed:
        """The content of ``name``; None when there is no such file; why not when it cannot be read
        (an I/O error, no permission: the file stays where it is)."""
        try:
            return self._reader(self.path / name)
        except FileNotFoundError:
            return None
        except OSError as exc:
            failed = WriteFailed.from_os_error(name, exc)
            log.warning("cannot read %s (%s)", failed.text, exc)
            return failed

    def file(self, name: str) -> Path:
        return self.path / name

    def write_text(self, name: str, text: str, timeout_s: float = WRITE_WAIT_S) -> WriteFailed | None:
        """Replace ``name`` in the directory with ``text`` and wait for it: None when done, else why
        not. With the writer thread running, the write goes through its queue (after what was
        handed over before it, so never an older content of the file after this one) and this
        waits for it, and for what is ahead of it, at most ``timeout_s``: the loop that waits must
        not stop for good on a stalled card. Past it the answer is TIMED_OUT, and the write stays
        queued (the file then holds its old content or this one, whole)."""
        if not self.background or self._closed or threading.current_thread() is self._thread:
            return self._write(name, text)
        pending = self.submit(name, text)
        with self._cond:
            if not self._cond.wait_for(lambda: any(p is pending for p, _ in self._results), timeout_s):
                log.warning("not saved: %s: not written within %.1f s", name, timeout_s)
                return WriteFailed(name, WriteFailure.TIMED_OUT)
            failed = next(f for p, f in self._results if p is pending)
            self._results = [(p, f) for p, f in self._results if p is not pending]  # the others: for poll
        self._finish(pending, failed)
        return failed

    def _write(self, name: str, text: str) -> WriteFailed | None:
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            self._writer(self.path / name, text)
        except OSError as exc:
            failed = WriteFailed.from_os_error(name, exc)
            log.warning("not saved: %s (%s)", failed.text, exc)
            return failed
        return None

    # -- writes off the loop ---------------------------------------------------------------

    def submit(self, name: str, text: str,
               on_done: Callable[[PendingWrite], None] | None = None) -> PendingWrite:
        """Hand ``text`` over as the next content of ``name``; its result comes back by ``poll``.

        Writes of one file are coalesced: a content still waiting when a newer one comes is never
        written, and its waiters get the newer one's result (the file then holds the newer one), so
        an older content is never written after a newer. Files are written one at a time, in the
        order they were first handed over. Not ``background`` (or after ``close``): written now,
        and done (``on_done`` called) before this returns.
        """
        pending = PendingWrite(name, on_done)
        self.handed_over += 1
        with self._cond:
            inline = not self.background or self._closed
            if not inline:
                queued = self._queued.get(name)
                self._queued[name] = (text, [*queued[1], pending] if queued is not None else [pending])
                if self._thread is None:
                    self._thread = threading.Thread(target=self._work, name="state-writer", daemon=True)
                    self._thread.start()
                self._cond.notify_all()
        if inline:
            self._finish(pending, self._write(name, text))
        return pending

    def _work(self) -> None:
        while True:
            with self._cond:
                while not self._queued and not self._closed:
                    self._cond.wait()
                if not self._queued:
                    return
                name = next(iter(self._queued))
                text, waiters = self._queued.pop(name)
                self._writing = name
            try:
                failed = self._write(name, text)
            except Exception:  # a bug in a writer must not stop the thread: every later save would wait for ever
                log.exception("writing %s failed", name)
                failed = WriteFailed(name, WriteFailure.OTHER)
            with self._cond:
                self._writing = None
                self._results += [(w, failed) for w in waiters]
                self._cond.notify_all()

    @staticmethod
    def _finish(pending: PendingWrite, failed: WriteFailed | None) -> None:
        pending.failed, pending.done = failed, True
        if pending.on_done is not None:
            pending.on_done(pending)

    def poll(self) -> int:
        """Deliver the results of the writes finished since the last call (``on_done``, on the
        caller's thread, in the order they finished); how many. Cheap when there are none."""
        if not self._results:
            return 0
        with self._cond:
            results, self._results = self._results, []
        for pending, failed in results:
            self._finish(pending, failed)
        return len(results)

    @property
    def idle(self) -> bool:
        """Nothing waiting, being written or not yet delivered."""
        return not self._queued and self._writing is None and not self._results

    def settle(self, timeout_s: float | None = None) -> bool:
        """Wait (at most ``timeout_s``) until every content handed over is written, then deliver
        the results (``poll``); False if some write was still not done. The lockstep simulator
        calls it between passes, so that a result reaches the next pass whatever the thread's speed."""
        with self._cond:
            written = self._cond.wait_for(lambda: not self._queued and self._writing is None, timeout_s)
        self.poll()
        return written

    def close(self, timeout_s: float) -> bool:
        """Write what is pending (waiting at most ``timeout_s``), deliver the results and stop the
        writer thread; later submits are written inline. False, and the files named in the log, if
        some write was not done in time (its file then holds its old content, or the new, whole)."""
        written = self.settle(timeout_s)
        with self._cond:
            self._closed = True
            left = [*([] if self._writing is None else [self._writing]), *self._queued]
            self._cond.notify_all()
        if not written:
            log.error("state writes not done after %.1f s: %s", timeout_s, ", ".join(left))
        elif self._thread is not None:
            self._thread.join(timeout_s)
        return written

    def set_aside(self, name: str) -> str | WriteFailed:
        """Rename ``name`` to ``corrupt_name`` (with ``-2``, ``-3`` ... if that name is taken): the
        new name, or why the rename failed (then the file is where it was)."""
        kept = corrupt_name(name, self._epoch_s())
        candidate, n = kept, 1
        while (self.path / candidate).exists():
            n += 1
            candidate = f"{kept}-{n}"
        try:
            os.rename(self.path / name, self.path / candidate)
        except OSError as exc:
            failed = WriteFailed.from_os_error(name, exc)
            log.warning("could not set %s aside: %s (%s)", name, failed.reason.value, exc)
            return failed
        return candidate

    def remove_leftovers(self) -> tuple[str, ...]:
        """Remove the temporary files of interrupted writes (their file holds the old text, whole);
        the names removed."""
        removed = []
        with contextlib.suppress(OSError):
            for leftover in sorted(self.path.glob(_TEMP_GLOB)):
                with contextlib.suppress(OSError):
                    leftover.unlink()
                    removed.append(leftover.name)
        if removed:
            log.info("removed %d temporary file(s) of interrupted writes: %s", len(removed), ", ".join(removed))
        return tuple(removed)

    def check(self) -> WriteFailed | None:
        """Create the directory, remove what interrupted writes left, and write (then remove) a probe
        file: None if the directory takes writes now, else why not (``what`` is the directory's name)."""
        created = not self.path.is_dir()
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            return WriteFailed.from_os_error(self.path.name or str(self.path), exc)
        if created:  # the new directory's own entry, durable before any file in it counts as saved
            fsync_directory(self.path.parent)
        self.remove_leftovers()
        failed = self.write_text(PROBE_NAME, _PROBE_TEXT)
        with contextlib.suppress(OSError):
            (self.path / PROBE_NAME).unlink()
        if failed is None:
            return None
        return WriteFailed(self.path.name or str(self.path), failed.reason, failed.errno)
