"""Client of the simavr harness (``firmware/build-sim/rover-base-sim``): the real firmware as a process.

This module owns starting the harness, reading its line protocol (``firmware/sim/base_sim.c``
documents it) and building the firmware it runs. The firmware tests and the simulator's
``--base simavr`` (:mod:`sitl.base_models`) use this one client.

Two modes:

* **Real time** (default, ``lockstep=False``): the harness runs by itself (throttled to the wall
  clock, or free with ``fast=True``); a thread reads its stdout and another, when
  ``open_port`` is set, its pty as a serial port. ``wait*`` block until a line or message
  satisfies a predicate, with a wall-clock hang guard.
* **Lockstep** (``lockstep=True``): simulated time stands still until :meth:`Harness.run_until`
  asks for more; bytes queued with :meth:`Harness.inject` enter the firmware's UART at the start
  of the next run, the firmware's own bytes come back from :meth:`Harness.take_tx`. No threads:
  stdout is read in the caller's thread up to the harness's ``at`` line, so a run is
  deterministic. simavr runs the ATmega2560 at about 4x real time on one core, and lockstep
  costs nothing on top, so a lockstep run goes at most about 4 simulated seconds per wall second.

The harness asks for SIGTERM when the *thread* that started it exits (``PR_SET_PDEATHSIG``):
create a :class:`Harness` from a thread that lives as long as you use it.
"""

from __future__ import annotations

import collections
import contextlib
import fcntl
import functools
import os
import select
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Protocol

import serial

from companion.mavlink.base_dialect import BASE_COMPONENT_ID, BASE_SYSTEM_ID, COMPANION_COMPONENT_ID, dialect

__all__ = [
    "ELF_PATH",
    "FIRMWARE_DIR",
    "HANG_GUARD_S",
    "HARNESS_PATH",
    "UART_BYTE_TIME_US",
    "FirmwareArtifacts",
    "FirmwarePaths",
    "Harness",
    "HarnessError",
    "Out",
    "build_firmware",
    "missing_toolchain",
    "parse_fields",
]

REPO_DIR = Path(__file__).resolve().parents[1]
FIRMWARE_DIR = REPO_DIR / "firmware"
ELF_PATH = FIRMWARE_DIR / "build" / "rover_base.elf"
HARNESS_PATH = FIRMWARE_DIR / "build-sim" / "rover-base-sim"
LOCK_PATH = FIRMWARE_DIR / "build-lock" / "make.lock"

#: Wall-clock guard against a hung harness (never a timing assertion).
HANG_GUARD_S = 30.0
#: One byte on simavr's UART0 at 115200 baud (U2X, an 11-bit word as simavr counts it).
UART_BYTE_TIME_US = 94
#: Longest ``rx`` command line the harness takes (8 KB of bytes as hex).
MAX_RX_CHUNK = 8192

REQUIRED_TOOLS = ("make", "avr-gcc", "avr-g++", "avr-size", "avr-nm", "g++", "cc")
REQUIRED_FILES = (
    Path("/usr/share/arduino/Arduino.mk"),
    Path("/usr/share/arduino/hardware/arduino/avr/cores/arduino/Arduino.h"),
    Path("/usr/include/simavr/sim_avr.h"),
)


class HarnessError(AssertionError):
    """The harness failed, exited or hung; the message carries its last lines and stderr.

    An ``AssertionError`` so that pytest reports it as a test failure with the message."""


class FirmwareArtifacts(Protocol):
    """What a :class:`Harness` needs: the firmware ELF and the harness program."""

    @property
    def elf(self) -> Path: ...

    @property
    def harness(self) -> Path: ...


@dataclass(frozen=True, slots=True)
class FirmwarePaths:
    """The built firmware ELF and simavr harness."""

    elf: Path
    harness: Path


def missing_toolchain() -> list[str]:
    """Names of the tools and files the firmware build needs that are not installed."""
    missing = [tool for tool in REQUIRED_TOOLS if shutil.which(tool) is None]
    missing += [str(path) for path in REQUIRED_FILES if not path.exists()]
    return missing


@functools.cache
def build_firmware(python: str | None = None) -> FirmwarePaths:
    """``make -C firmware firmware sim`` once per process (make skips what is up to date).

    Serialised with the tests' builds by a lock file in ``firmware/build-lock/``. ``python`` is
    the interpreter with pymavlink that generates the dialect headers (default: this one).

    :raises RuntimeError: no source tree, a missing toolchain (``tools/install-debian-deps.sh``
        installs it), or a failed build (with make's output).
    """
    if not (FIRMWARE_DIR / "Makefile").is_file():
        raise RuntimeError("the firmware sources (firmware/) are not beside this package: use a source checkout")
    missing = missing_toolchain()
    if missing:
        raise RuntimeError(
            "firmware toolchain missing: " + ", ".join(missing) + ". tools/install-debian-deps.sh installs it."
        )
    cmd = ["make", "-C", str(FIRMWARE_DIR), f"PYTHON={python or sys.executable}", "firmware", "sim"]
    LOCK_PATH.parent.mkdir(parents=True, exist_ok=True)
    with open(LOCK_PATH, "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        raise RuntimeError(
            f"`make -C firmware firmware sim` failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
        )
    return FirmwarePaths(ELF_PATH, HARNESS_PATH)


@dataclass(frozen=True, slots=True)
class Out:
    """One ``out`` line: the motor and light pins at simulated time ``t_us``."""

    t_us: int
    left: int
    right: int
    en: int
    led: str
    lpwm: int
    ldir: int
    rpwm: int
    rdir: int
    servo_us: tuple[int, int, int] = (0, 0, 0)  # pulse width of each servo pin (Timer 5); 0: no pulses
    relay: str = "0000"  # relay pins 0..3

    @property
    def neutral(self) -> bool:
        """Both motors at zero duty."""
        return self.left == 0 and self.right == 0

    @property
    def duty(self) -> tuple[float, float]:
        """(left, right) duty in [-1, 1] that reaches the motors: zero while the enable is low."""
        if not self.en:
            return 0.0, 0.0
        return self.left / 1000.0, self.right / 1000.0

    @classmethod
    def from_fields(cls, f: dict[str, str]) -> Out:
        return cls(
            int(f["t_us"]),
            int(f["left"]),
            int(f["right"]),
            int(f["en"]),
            f["led"],
            int(f["lpwm"]),
            int(f["ldir"]),
            int(f["rpwm"]),
            int(f["rdir"]),
            _servo_field(f.get("servo", "0,0,0")),
            f.get("relay", "0000"),
        )


def _servo_field(text: str) -> tuple[int, int, int]:
    a, b, c = (int(v) for v in text.split(","))
    return a, b, c


def parse_fields(line: str) -> dict[str, str]:
    """``key=value`` fields of a harness line (the first word, its kind, is skipped)."""
    return dict(part.split("=", 1) for part in line.split()[1:] if "=" in part)


class _LineReader:
    """Lines from a pipe's file descriptor, with an optional timeout per line."""

    def __init__(self, fd: int) -> None:
        self._fd = fd
        self._buf = bytearray()
        self.eof = False

    def readline(self, timeout_s: float | None) -> str | None:
        """The next line without its newline; None at EOF. Raises TimeoutError after ``timeout_s``."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            nl = self._buf.find(b"\n")
            if nl >= 0:
                line = bytes(self._buf[:nl])
                del self._buf[: nl + 1]
                return line.decode("utf-8", "replace").strip()
            if self.eof:
                return None
            if deadline is not None:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError
                ready, _, _ = select.select([self._fd], [], [], remaining)
                if not ready:
                    continue
            try:
                chunk = os.read(self._fd, 65536)
            except OSError:
                chunk = b""
            if not chunk:
                self.eof = True
                if self._buf:
                    self._buf += b"\n"
            else:
                self._buf += chunk


class Harness:
    """A running ``rover-base-sim``: its stdout parsed, optionally its pty opened as a serial port.

    :param build: the firmware ELF and harness program (:func:`build_firmware`).
    :param work_dir: where the default link name ``base-uart0`` goes (None: no link, unless
        ``link_path`` is given).
    :param args: more harness options (``--estop-at MS``, ``--battery-mv MV``, ...).
    :param fast: real-time mode: run free instead of throttled to the wall clock.
    :param lockstep: step simulated time on request (:meth:`run_until`); see the module docstring.
    :param link_path: symlink to the pty (one name per instance, for parallel runs).
    :param open_port: open the pty as a serial port and parse the firmware's MAVLink into
        :attr:`msgs` (default: in real-time mode; False when another client owns the pty).
    :param keep_history: keep every ``out``/``rx``/``tx`` event and message (tests). Off for long
        simulations: only :attr:`latest_out`, the pending tx bytes and the last lines are kept.
    :param hang_guard_s: wall-clock limit on any single wait.
    :param on_out: called with every ``out`` line as it is read (under the lock; lockstep: in
        the caller's thread), e.g. to integrate the duty over time without keeping history.
    """

    def __init__(
        self,
        build: FirmwareArtifacts,
        work_dir: Path | None,
        *args: str,
        fast: bool = True,
        lockstep: bool = False,
        link_path: Path | None = None,
        open_port: bool | None = None,
        keep_history: bool = True,
        hang_guard_s: float = HANG_GUARD_S,
        on_out: Callable[[Out], None] | None = None,
    ) -> None:
        if link_path is None and work_dir is not None:
            link_path = work_dir / "base-uart0"
        self.link_path = link_path
        self.lockstep = lockstep
        self.keep_history = keep_history
        self.hang_guard_s = hang_guard_s
        self._on_out = on_out
        cmd = [str(build.harness)]
        if link_path is not None:
            cmd += ["--link", str(link_path)]
        cmd += list(args)
        if lockstep:
            cmd.append("--lockstep")
        elif fast:
            cmd.append("--fast")
        cmd.append(str(build.elf))
        self._stderr: IO[bytes] = tempfile.TemporaryFile()  # noqa: SIM115 (lives as long as the harness)
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr)
        assert self.proc.stdout is not None and self.proc.stdin is not None
        self._stdin = self.proc.stdin
        self._reader = _LineReader(self.proc.stdout.fileno())
        self._cond = threading.Condition()
        self.lines: list[str] | collections.deque[str] = [] if keep_history else collections.deque(maxlen=50)
        self.outs: list[Out] = []
        self.latest_out: Out | None = None
        self.rx: list[tuple[int, int]] = []  # (t_us, n bytes)
        self.tx: list[tuple[int, bytes]] = []  # (t_us of the first byte, bytes)
        self._tx_pending = bytearray()
        self.estops: list[tuple[int, int]] = []  # (t_us, active)
        self.msgs: list[Any] = []
        self.events: dict[str, list[dict[str, str]]] = {"jump": [], "reset": [], "exit": [], "error": []}
        self.pty_path: str | None = None
        self.now_us = 0  # lockstep: the time of the last stop
        self._at_count = 0
        self._closing = False
        self.mav = dialect.MAVLink(None, srcSystem=BASE_SYSTEM_ID, srcComponent=COMPANION_COMPONENT_ID)
        self.mav.robust_parsing = True
        self._tx_mav = dialect.MAVLink(None, srcSystem=BASE_SYSTEM_ID, srcComponent=COMPANION_COMPONENT_ID)
        self._tx_mav.robust_parsing = True
        self.seq = 0
        self._stdout_thread: threading.Thread | None = None
        if lockstep:
            self.wait(lambda: self._at_count >= 1, "harness to stop at t=0")
        else:
            self._stdout_thread = threading.Thread(target=self._read_stdout, daemon=True)
            self._stdout_thread.start()
            self.wait(lambda: self.pty_path is not None, "harness to print its pty")
        if link_path is not None:
            assert os.path.realpath(link_path) == self.pty_path
        self.port: serial.Serial | None = None
        self._serial_thread: threading.Thread | None = None
        if open_port is None:
            open_port = not lockstep
        if open_port:  # else another client (the companion's driver) owns the pty
            assert self.pty_path is not None
            self.port = serial.Serial(str(link_path or self.pty_path), 115200, timeout=0.05)
            self._serial_thread = threading.Thread(target=self._read_serial, daemon=True)
            self._serial_thread.start()

    # ---- readers ----
    def _handle_line(self, line: str) -> None:
        """Record one stdout line (called under ``_cond``)."""
        self.lines.append(line)
        kind = line.split(" ", 1)[0]
        if kind == "out":
            out = Out.from_fields(parse_fields(line))
            self.latest_out = out
            if self.keep_history:
                self.outs.append(out)
            if self._on_out is not None:
                self._on_out(out)
        elif kind == "tx":
            f = parse_fields(line)
            data = bytes.fromhex(f["data"])
            self._tx_pending += data
            if self.keep_history:
                self.tx.append((int(f["t_us"]), data))
                if self.port is None:
                    self.msgs.extend(m for m in (self._tx_mav.parse_buffer(data) or []) if m.get_type() != "BAD_DATA")
        elif kind == "at":
            self.now_us = int(parse_fields(line)["t_us"])
            self._at_count += 1
        elif kind == "rx":
            if self.keep_history:
                f = parse_fields(line)
                self.rx.append((int(f["t_us"]), int(f["n"])))
        elif kind == "estop":
            f = parse_fields(line)
            self.estops.append((int(f["t_us"]), int(f["active"])))
        elif kind == "pty":
            self.pty_path = line.split(" ", 1)[1]
        elif kind == "error":
            self.events["error"].append({"text": line})
        elif kind in self.events:
            self.events[kind].append(parse_fields(line))

    def _read_stdout(self) -> None:
        while True:
            line = self._reader.readline(None)
            with self._cond:
                if line is None:
                    self._cond.notify_all()
                    return
                self._handle_line(line)
                self._cond.notify_all()

    def _read_serial(self) -> None:
        assert self.port is not None
        while not self._closing:
            try:
                data = self.port.read(4096)
            except (serial.SerialException, OSError, TypeError):
                return
            if not data:
                continue
            msgs = [m for m in (self.mav.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]
            if msgs:
                with self._cond:
                    self.msgs.extend(msgs)
                    self._cond.notify_all()

    def _fail(self, what: str) -> HarnessError:
        tail = "\n".join(list(self.lines)[-15:])
        stderr = ""
        if self.proc.poll() is not None:
            with contextlib.suppress(OSError):
                self._stderr.seek(0)
                stderr = self._stderr.read().decode("utf-8", "replace")[-4000:]
        return HarnessError(f"timed out waiting for {what}; harness said:\n{tail}\n{stderr}")

    # ---- waiting ----
    def wait(self, predicate: Callable[[], bool], what: str, timeout_s: float | None = None) -> None:
        """Block until ``predicate()`` (called under the lock) holds; raise :class:`HarnessError` after the guard.

        In lockstep mode this reads stdout in the calling thread; it cannot make simulated time
        pass (only :meth:`run_until` does)."""
        deadline = time.monotonic() + (self.hang_guard_s if timeout_s is None else timeout_s)
        with self._cond:
            while not predicate():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise self._fail(what)
                if self.lockstep:
                    try:
                        line = self._reader.readline(remaining)
                    except TimeoutError:
                        raise self._fail(what) from None
                    if line is None:
                        self.proc.wait()
                        raise self._fail(what)
                    self._handle_line(line)
                else:
                    if self.proc.poll() is not None and self._reader.eof:
                        raise self._fail(what)
                    self._cond.wait(min(remaining, 0.2))

    def statuses(self) -> list[Any]:
        """Every BASE_STATUS received so far."""
        with self._cond:
            return [m for m in self.msgs if m.get_type() == "BASE_STATUS"]

    def wait_status(self, predicate: Callable[[Any], bool], what: str) -> Any:
        """The first BASE_STATUS received from now on that satisfies ``predicate``."""
        with self._cond:
            start = len(self.msgs)
        found: list[Any] = []

        def check() -> bool:
            for m in self.msgs[start:]:
                if m.get_type() == "BASE_STATUS" and predicate(m):
                    found.append(m)
                    return True
            return False

        self.wait(check, what)
        return found[0]

    def wait_out(self, predicate: Callable[[Out], bool], what: str, since: int = 0) -> Out:
        """The first ``out`` line at index >= ``since`` that satisfies ``predicate``."""
        found: list[Out] = []

        def check() -> bool:
            for o in self.outs[since:]:
                if predicate(o):
                    found.append(o)
                    return True
            return False

        self.wait(check, what)
        return found[0]

    def sync(self) -> Any:
        """Wait until the firmware runs and talks (its first BASE_STATUS after we opened the port)."""
        return self.wait_status(lambda m: True, "first BASE_STATUS")

    def n_outs(self) -> int:
        """How many ``out`` lines were recorded (an index for ``wait_out(..., since=)``)."""
        with self._cond:
            return len(self.outs)

    # ---- lockstep ----
    def run_until(self, t_us: int) -> int:
        """Lockstep: simulate up to ``t_us`` (absolute, microseconds); returns the stop time.

        Every line about times up to the stop has been read when this returns: ``latest_out``
        is the pins now, :meth:`take_tx` has everything the firmware sent."""
        if not self.lockstep:
            raise RuntimeError("run_until needs lockstep=True")
        count = self._at_count
        self._write(f"until {int(t_us)}\n".encode(), flush=True)
        self.wait(lambda: self._at_count > count, f"lockstep stop at t_us={t_us}")
        return self.now_us

    def inject(self, data: bytes) -> None:
        """Lockstep (or real time): queue bytes for the firmware's UART, entering at the next run's start.

        Written to the harness's stdin without waiting (flushed by the next :meth:`run_until`)."""
        for i in range(0, len(data), MAX_RX_CHUNK):
            self._write(b"rx " + data[i : i + MAX_RX_CHUNK].hex().encode() + b"\n", flush=not self.lockstep)

    def take_tx(self) -> bytes:
        """The firmware's UART bytes reported since the last call (``tx`` lines)."""
        with self._cond:
            data = bytes(self._tx_pending)
            self._tx_pending.clear()
        return data

    # ---- sending ----
    def _write(self, data: bytes, flush: bool) -> None:
        try:
            self._stdin.write(data)
            if flush:
                self._stdin.flush()
        except (BrokenPipeError, ValueError):
            raise self._fail("the harness to take a command (it exited)") from None

    def command(self, line: str) -> None:
        """One stdin command (``estop 1``, ``adc 0 2000``, ``jump 0x...``, ...); in lockstep it
        takes effect at the current stop."""
        self._write(line.encode() + b"\n", flush=True)

    def write_raw(self, data: bytes) -> None:
        """Bytes to the firmware: on the serial port when open, else through the harness's stdin."""
        if self.port is None:
            self.inject(data)
            return
        self.port.write(data)
        self.port.flush()

    def send(self, msg: Any) -> int:
        """Pack ``msg`` (as the companion, system 1 component 191) and send it; returns its length."""
        data = msg.pack(self.mav)
        self.write_raw(data)
        return len(data)

    def motor(self, left: int, right: int, armed: int = 1, seq: int | None = None, **kw: int) -> int:
        """Send BASE_MOTOR_COMMAND (next seq unless given; ``target_system``/``target_component``
        keywords override the address); returns the seq."""
        if seq is None:
            self.seq = (self.seq + 1) & 0xFFFF
            seq = self.seq
        target_system = kw.get("target_system", BASE_SYSTEM_ID)
        target_component = kw.get("target_component", BASE_COMPONENT_ID)
        self.send(dialect.MAVLink_base_motor_command_message(target_system, target_component, left, right, seq, armed))
        return seq

    def kill(self) -> None:
        """Send BASE_KILL."""
        self.send(dialect.MAVLink_base_kill_message(BASE_SYSTEM_ID, BASE_COMPONENT_ID))

    def clear_kill(self) -> None:
        """Send BASE_CLEAR_KILL."""
        self.send(dialect.MAVLink_base_clear_kill_message(BASE_SYSTEM_ID, BASE_COMPONENT_ID))

    # ---- end ----
    def close(self) -> None:
        """Stop the harness (``quit``, then SIGTERM, then SIGKILL) and its reader threads."""
        self._closing = True
        if self.proc.poll() is None:
            with contextlib.suppress(OSError, ValueError):
                self._stdin.write(b"quit\n")
                self._stdin.flush()
            try:
                self.proc.wait(timeout=2 if self.lockstep else 0.2)
            except subprocess.TimeoutExpired:
                self.proc.terminate()
                try:
                    self.proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait()
        with contextlib.suppress(OSError):
            self._stdin.close()
        if self._stdout_thread is not None:
            self._stdout_thread.join(timeout=2)
        if self._serial_thread is not None:
            self._serial_thread.join(timeout=2)
        if self.port is not None:
            self.port.close()
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self._stderr.close()

    def __enter__(self) -> Harness:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
