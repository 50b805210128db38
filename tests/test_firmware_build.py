"""Build the base firmware with arduino-mk and the simavr harness; report flash and RAM use.

The other firmware tests share the ``build`` fixture (tests/conftest.py, ``sitl.harness.build_firmware``);
:func:`firmware_build` here also makes the size report. A missing toolchain is a failure, not a
skip: ``tools/install-debian-deps.sh`` (run by ``./dev test``) is supposed to have installed it.
"""

from __future__ import annotations

import fcntl
import functools
import re
import shutil
import subprocess
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FIRMWARE_DIR = REPO / "firmware"
ELF_PATH = FIRMWARE_DIR / "build" / "rover_base.elf"
HARNESS_PATH = FIRMWARE_DIR / "build-sim" / "rover-base-sim"
LOCK_PATH = FIRMWARE_DIR / "build-lock" / "make.lock"

FLASH_BYTES_ATMEGA2560 = 256 * 1024
SRAM_BYTES_ATMEGA2560 = 8 * 1024
REQUIRED_TOOLS = ("make", "avr-gcc", "avr-g++", "avr-size", "avr-nm", "g++", "cc")
REQUIRED_FILES = (
    Path("/usr/share/arduino/Arduino.mk"),
    Path("/usr/share/arduino/hardware/arduino/avr/cores/arduino/Arduino.h"),
    Path("/usr/include/simavr/sim_avr.h"),
)


@dataclass(frozen=True)
class FirmwareBuild:
    """Artifacts of one ``make -C firmware`` run."""

    elf: Path
    harness: Path
    flash_bytes: int
    ram_bytes: int
    size_text: str


def missing_toolchain() -> list[str]:
    """Names of the tools and files the firmware build needs that are not installed."""
    missing = [tool for tool in REQUIRED_TOOLS if shutil.which(tool) is None]
    missing += [str(path) for path in REQUIRED_FILES if not path.exists()]
    return missing


def _make(*targets: str) -> str:
    cmd = ["make", "-C", str(FIRMWARE_DIR), f"PYTHON={sys.executable}", *targets]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        pytest.fail(
            f"`make -C firmware {' '.join(targets)}` failed ({proc.returncode}):\n"
            f"{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
        )
    return proc.stdout


def parse_avr_size(text: str) -> tuple[int, int]:
    """(flash bytes, RAM bytes) from ``avr-size -C`` output."""
    program = re.search(r"Program:\s+(\d+) bytes", text)
    data = re.search(r"Data:\s+(\d+) bytes", text)
    if not program or not data:
        raise ValueError(f"cannot read avr-size output:\n{text}")
    return int(program.group(1)), int(data.group(1))


@functools.cache
def firmware_build() -> FirmwareBuild:
    """Run ``make -C firmware`` (firmware, size report, harness) once per process, under a lock."""
    missing = missing_toolchain()
    if missing:
        pytest.fail(
            "firmware toolchain missing: "
            + ", ".join(missing)
            + ". tools/install-debian-deps.sh installs it (./dev test runs it first)."
        )
    LOCK_PATH.parent.mkdir(parents=True, exist_ok=True)
    with open(LOCK_PATH, "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        _make("firmware", "sim")
        size_text = _make("size-report")
    flash, ram = parse_avr_size(size_text)
    return FirmwareBuild(ELF_PATH, HARNESS_PATH, flash, ram, size_text.strip())


def test_firmware_builds_and_fits() -> None:
    build = firmware_build()
    assert build.elf.is_file() and build.harness.is_file()
    report = (
        f"base firmware (ATmega2560): flash {build.flash_bytes} B "
        f"({100 * build.flash_bytes / FLASH_BYTES_ATMEGA2560:.1f}%), "
        f"RAM {build.ram_bytes} B static ({100 * build.ram_bytes / SRAM_BYTES_ATMEGA2560:.1f}%)"
    )
    print(report)
    print(build.size_text)
    # A warning reaches pytest's summary even from an xdist worker, where prints are swallowed.
    # (A built-in category: xdist re-imports a custom one in the controller, which cannot.)
    warnings.warn(report, UserWarning, stacklevel=1)
    # Budgets with room to spare: the rest of SRAM is stack and the serial rings' headroom.
    assert build.flash_bytes < 32 * 1024
    assert build.ram_bytes < 2 * 1024


def test_rebuild_is_a_no_op() -> None:
    firmware_build()
    out = _make("firmware")
    assert "avr-g++" not in out and "avr-gcc " not in out, out


def test_host_unit_tests_pass() -> None:
    """The firmware logic compiled with the host g++ (and sanitizers) against the same sources."""
    firmware_build()
    out = _make("host-test")
    summary = re.search(r"host unit tests: (\d+) passed, (\d+) failed", out)
    assert summary, out
    assert int(summary.group(1)) >= 20 and summary.group(2) == "0", out
