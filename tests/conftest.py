"""Fixtures shared by the test modules, and the markers that split the suite into parts.

Markers (registered in pyproject.toml, ``--strict-markers``):

* ``sitl``: starts ``rover-companion sitl`` (the simulated world and the real companion as
  processes, a pymavlink ground station over UDP). Seconds to a minute each.
* ``firmware``: needs the AVR toolchain and simavr (builds the base firmware, runs it in the
  simavr harness).
* ``slow``: a test that takes more than about 20 s on its own (a whole course, a long drive).
* ``realtime``: runs processes in real time; every ``sitl`` and ``firmware`` test gets it here, other
  tests carry it themselves. ``./dev test`` runs them one at a time after the rest (a CPU-bound test
  beside them on a 2-core machine starves their processes).

They are applied here, by module (``SITL_MODULES``, ``FIRMWARE_MODULES``) and by fixture (any
test using the firmware fixtures below is a ``firmware`` test); tests of other modules carry
``@pytest.mark.sitl`` / ``@pytest.mark.firmware`` themselves. ``tests.sitl_gcs.sitl_process``
refuses to start a SITL in a test without the ``sitl`` marker, so ``pytest -m "not sitl"`` can
never start one by mistake.

Helpers that are not fixtures stay in helper modules: ``tests.sitl_gcs`` (the test ground station
and the SITL process), ``sitl.harness`` (the simavr harness client).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from sitl.harness import FirmwarePaths, Harness, build_firmware
from tests import sitl_gcs

SITL_MODULES = frozenset({"test_sitl_vehicle", "test_sitl_mavproxy", "test_sitl_mavsdk", "test_sitl_simavr"})
FIRMWARE_MODULES = frozenset({"test_firmware_build", "test_firmware_sim", "test_sitl_simavr"})
FIRMWARE_FIXTURES = frozenset({"build", "harness_factory", "harness"})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1] if item.module is not None else ""
        if module in SITL_MODULES:
            item.add_marker(pytest.mark.sitl)
        fixtures = set(getattr(item, "fixturenames", ()))
        if module in FIRMWARE_MODULES or fixtures & FIRMWARE_FIXTURES:
            item.add_marker(pytest.mark.firmware)
        if item.get_closest_marker("sitl") is not None or item.get_closest_marker("firmware") is not None:
            item.add_marker(pytest.mark.realtime)
        if item.get_closest_marker("realtime") is not None:
            # Under pytest-xdist (``./dev test`` runs ``--dist loadgroup``) the tests that run processes in
            # real time (SITL, the firmware in simavr) share one worker, one at a time: two of them side by
            # side on a 2-core machine starved each other's processes, and a real-time companion starved
            # of its CPU loses its base link (seen in CI-like runs), which is not what they test.
            item.add_marker(pytest.mark.xdist_group("realtime"))


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    sitl_gcs.SITL_ALLOWED = item.get_closest_marker("sitl") is not None


# ---- the base firmware in simavr ----------------------------------------------------------------


@pytest.fixture(scope="session")
def build() -> FirmwarePaths:
    """The firmware ELF and the simavr harness, built once per process (make skips what is up to date).

    A missing toolchain is a failure, not a skip: ``tools/install-debian-deps.sh`` (run by
    ``./dev test``) is supposed to have installed it; ``-m "not firmware"`` leaves these tests out.
    """
    try:
        return build_firmware()
    except RuntimeError as exc:
        pytest.fail(str(exc))


@pytest.fixture
def harness_factory(build: FirmwarePaths, tmp_path: Path) -> Iterator[Callable[..., Harness]]:
    """Start harnesses (args as for :class:`sitl.harness.Harness`); all are stopped after the test."""
    started: list[Harness] = []

    def start(*args: str, **kw: Any) -> Harness:
        work = tmp_path / f"h{len(started)}"
        work.mkdir()
        h = Harness(build, work, *args, **kw)
        started.append(h)
        return h

    yield start
    for h in started:
        h.close()


@pytest.fixture
def harness(harness_factory: Callable[..., Harness]) -> Harness:
    """One harness running free, synchronised (its first status seen)."""
    h = harness_factory()
    h.sync()
    return h
