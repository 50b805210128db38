"""The simulated world's ground truth as a CSV file, for ``rover-companion sitl --truth FILE.csv``.

This module owns the truth file: one row every ``period_s`` (10 Hz) of simulated time, from the
world itself (physics, the duty the base applies and the status light it shows: the stand-in's state,
or the firmware's pins under simavr), never from the companion, so it shows what the rover did while
the companion was dead, hung or cut off from its base. ``led`` is the light's colour at the row's
time: ``off``, ``red``, ``green`` or ``blue`` (lights on together joined by ``+``); flashing green reads
as ``green`` and ``off`` in turn, half a second each. The file is
line-buffered: each row is whole on disk as soon as it is written, readable while the SITL runs.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import NamedTuple, Protocol

__all__ = ["TRUTH_COLUMNS", "TruthRow", "TruthWriter", "led_colour", "read_truth"]

DEFAULT_PERIOD_S = 0.1


class TruthRow(NamedTuple):
    """One row of a truth file."""

    t_s: float
    lat_deg: float
    lon_deg: float
    speed_mps: float
    heading_deg: float
    left_duty: float
    right_duty: float
    led: str


TRUTH_COLUMNS = TruthRow._fields


class TruthSource(Protocol):
    """What a row is read from (``sitl.world.World``)."""

    @property
    def t_s(self) -> float: ...
    @property
    def speed_mps(self) -> float: ...
    @property
    def heading_deg(self) -> float: ...
    @property
    def outputs(self) -> tuple[float, float]: ...
    @property
    def led(self) -> tuple[bool, bool, bool]: ...
    def position_ll(self) -> tuple[float, float]: ...


class TruthWriter:
    """Writes a row at simulated time 0 and then every ``period_s``; call it after every world step."""

    def __init__(self, path: str | os.PathLike[str], period_s: float = DEFAULT_PERIOD_S) -> None:
        if not period_s > 0.0:
            raise ValueError(f"period_s must be positive: {period_s}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._period_us = round(period_s * 1e6)
        self._next_us = 0
        self._fh = open(self.path, "w", encoding="utf-8", newline="", buffering=1)  # noqa: SIM115 - kept open
        self._csv = csv.writer(self._fh, lineterminator="\n")
        self._csv.writerow(TRUTH_COLUMNS)
        self.rows = 0

    def __call__(self, world: TruthSource) -> None:
        t_us = round(world.t_s * 1e6)
        if t_us < self._next_us or self._fh.closed:
            return
        self._next_us = (t_us // self._period_us + 1) * self._period_us
        lat_deg, lon_deg = world.position_ll()
        left, right = world.outputs
        self._csv.writerow((f"{world.t_s:.3f}", f"{lat_deg:.8f}", f"{lon_deg:.8f}", f"{world.speed_mps:.4f}",
                            f"{world.heading_deg % 360.0:.2f}", f"{left:.4f}", f"{right:.4f}", led_colour(world.led)))
        self.rows += 1

    def close(self) -> None:
        self._fh.close()


def led_colour(lights: tuple[bool, bool, bool]) -> str:
    """The truth file's ``led``: the lights on, (red, green, blue), as colour names, or ``off``."""
    return "+".join(name for name, on in zip(("red", "green", "blue"), lights, strict=True) if on) or "off"


def read_truth(path: str | os.PathLike[str]) -> list[TruthRow]:
    """The whole rows of a truth file (a row still being written is left out)."""
    text = Path(path).read_text(encoding="utf-8")
    lines = text.split("\n")
    if lines and lines[-1] != "":
        lines = lines[:-1]  # not yet ended by its newline
    reader = csv.reader(line for line in lines if line)
    header = next(reader, None)
    if header is None:
        return []
    if tuple(header) != TRUTH_COLUMNS:
        raise ValueError(f"{path}: not a truth file (header {header})")
    return [TruthRow(*(float(v) for v in row[:-1]), row[-1]) for row in reader]
