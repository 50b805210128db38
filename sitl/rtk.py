"""The simulated ZED-F9P's RTK engine: which solution it has, from the RTCM3 corrections that reach its port.

This module owns the carrier-phase state of the simulated ``rtk`` receiver (``sitl.gps``): the
bytes the companion writes to the receiver's port are cut into RTCM3 frames (CRC-24Q checked,
``companion.gps_rtcm.Rtcm3Framer``) and each frame is decoded by pyrtcm; only frames pyrtcm
accepts count. An MSM observation message (1077/1087/1097/1127) is a correction; its age at an
epoch is the receiver's GPS time less the message's own epoch time (the GPS MSM's DF004; the
others by arrival, when no GPS MSM came), as a real receiver computes it.

The solution at each epoch (``CarrierSolution``):

* ``FIXED`` (GGA quality 4, NAV-PVT carrSoln 2) while the corrections are at most
  ``fixed_max_age_s`` old and the ambiguities have been resolved: ``fix_after_s`` of fresh
  corrections from a standalone start (5-10 s, drawn per acquisition: the F9P's "< 10 s"
  convergence), ``refix_after_s`` (1-3 s) after a short loss that kept a float solution;
* ``FLOAT`` (quality 5, carrSoln 1) while they are at most ``float_max_age_s`` old;
* ``NONE``: a standalone 3D fix (quality 1), when they are older, or before any came.

The error of each solution is its own seeded model (``RTK_ERROR_MODELS``); the fixed one is the
``rtk`` model's figures (1.2 cm white, 1.2 cm bias per axis).
"""

from __future__ import annotations

import enum
import math
import random
from dataclasses import dataclass

from companion.gps_rtcm import Rtcm3Framer

__all__ = ["CarrierSolution", "RtkEngine", "RtkTiming", "RtkErrorSpec", "RTK_ERROR_MODELS"]

MSM_TYPES = frozenset({1074, 1075, 1076, 1077, 1084, 1085, 1086, 1087, 1094, 1095, 1096, 1097,
                       1124, 1125, 1126, 1127})
_MS_PER_WEEK = 604_800_000


class CarrierSolution(enum.Enum):
    NONE = 0
    FLOAT = 1
    FIXED = 2

    @property
    def gga_quality(self) -> int:
        return {CarrierSolution.NONE: 1, CarrierSolution.FLOAT: 5, CarrierSolution.FIXED: 4}[self]


@dataclass(frozen=True, slots=True)
class RtkErrorSpec:
    """Horizontal error of one solution, per axis: white noise and a Gauss-Markov bias (sitl.gps)."""

    white_sigma_m: float
    bias_sigma_m: float
    bias_tau_s: float


RTK_ERROR_MODELS: dict[CarrierSolution, RtkErrorSpec] = {
    CarrierSolution.FIXED: RtkErrorSpec(0.012, 0.012, 30.0),  # the rtk model's figures: 2 cm CEP
    CarrierSolution.FLOAT: RtkErrorSpec(0.05, 0.25, 60.0),  # 0.3 m CEP: ambiguities not resolved
    CarrierSolution.NONE: RtkErrorSpec(0.4, 1.2, 120.0),  # 1.5 m CEP: the F9P's standalone datasheet figure
}


@dataclass(frozen=True, slots=True)
class RtkTiming:
    fixed_max_age_s: float = 5.0
    float_max_age_s: float = 20.0
    fix_after_min_s: float = 5.0
    fix_after_max_s: float = 10.0
    refix_after_min_s: float = 1.0
    refix_after_max_s: float = 3.0


class RtkEngine:
    """Feed it the port's bytes (``receive``) and ask it the solution at each epoch (``solution``).

    Counters: ``frames_valid`` (decoded by pyrtcm), ``frames_rejected`` (CRC-valid frames pyrtcm
    refused), ``corrections`` (MSM messages taken), and the framer's ``bad_frames``.
    """

    def __init__(self, seed: int, timing: RtkTiming | None = None) -> None:
        self.timing = timing if timing is not None else RtkTiming()
        self._rng = random.Random(f"gps-rtk-{seed}")
        self.framer = Rtcm3Framer()
        self.frames_valid = 0
        self.frames_rejected = 0
        self.corrections = 0
        self.state = CarrierSolution.NONE
        self._last_gps_tow_ms: int | None = None  # epoch time of the newest GPS MSM
        self._last_arrival_s = -math.inf  # arrival of the newest MSM of any constellation
        self._fresh_since_s: float | None = None  # corrections fresh without a gap since then
        self._fix_needs_s = math.inf
        self.ages_s: list[float] = []  # the age at every epoch with corrections, for the bench
        self.solutions: list[CarrierSolution] = []

    def receive(self, data: bytes, t_s: float) -> None:
        """Bytes written to the receiver's port, arriving at ``t_s``."""
        from pyrtcm import RTCMReader  # the simulator's side only

        for frame in self.framer.feed(data):
            try:
                msg = RTCMReader.parse(frame)
                identity = int(msg.identity)
            except Exception:  # pyrtcm raises its own errors and plain ones on odd payloads
                self.frames_rejected += 1
                continue
            self.frames_valid += 1
            if identity not in MSM_TYPES:
                continue
            self.corrections += 1
            self._last_arrival_s = t_s
            tow = getattr(msg, "DF004", None)
            if tow is not None:
                self._last_gps_tow_ms = int(tow)

    def age_s(self, t_s: float, gps_tow_ms: int) -> float:
        """The corrections' age at an epoch of GPS time-of-week ``gps_tow_ms`` (inf before any)."""
        if self._last_gps_tow_ms is not None and t_s - self._last_arrival_s < 60.0:
            return ((gps_tow_ms - self._last_gps_tow_ms) % _MS_PER_WEEK) / 1000.0
        return t_s - self._last_arrival_s

    def solution(self, t_s: float, gps_tow_ms: int) -> CarrierSolution:
        """Advance the state to the epoch at ``t_s`` and return its solution."""
        timing = self.timing
        age = self.age_s(t_s, gps_tow_ms)
        if math.isfinite(age):
            self.ages_s.append(age)
        if age <= timing.fixed_max_age_s:
            if self._fresh_since_s is None:
                self._fresh_since_s = t_s
                rng = self._rng
                if self.state is CarrierSolution.FLOAT:
                    self._fix_needs_s = rng.uniform(timing.refix_after_min_s, timing.refix_after_max_s)
                elif self.state is CarrierSolution.NONE:
                    self._fix_needs_s = rng.uniform(timing.fix_after_min_s, timing.fix_after_max_s)
                else:
                    self._fix_needs_s = 0.0
            if self.state is CarrierSolution.FIXED or t_s - self._fresh_since_s >= self._fix_needs_s:
                self.state = CarrierSolution.FIXED
            else:
                self.state = CarrierSolution.FLOAT
        else:
            self._fresh_since_s = None
            self.state = CarrierSolution.FLOAT if age <= timing.float_max_age_s else CarrierSolution.NONE
        self.solutions.append(self.state)
        return self.state
