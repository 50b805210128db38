"""Scores of the heading a run steered on: its error against the truth in pivots and while driving, and
how long each pivot took.

Owns the heading figures of ``rover-companion sim --report`` and ``bench nav --heading``: the runner calls
``sample`` every step with the follower's output, the vehicle's heading and the physics' heading.
"""

from __future__ import annotations

import math

from companion.nav.follower import Mode

__all__ = ["HeadingScore"]


def _wrap_180(angle_deg: float) -> float:
    return (angle_deg + 180.0) % 360.0 - 180.0


class HeadingScore:
    def __init__(self) -> None:
        self._pivot_sq: list[float] = []
        self._drive_sq: list[float] = []
        self.pivot_times_s: list[float] = []
        self._pivot_since_s: float | None = None

    def sample(self, t_s: float, mode: Mode | None, heading_deg: float | None, true_heading_deg: float) -> None:
        """``mode``: the follower's (None when nothing drives); ``heading_deg``: what the vehicle believes."""
        pivoting = mode is Mode.PIVOT
        if pivoting and self._pivot_since_s is None:
            self._pivot_since_s = t_s
        elif not pivoting and self._pivot_since_s is not None:
            self.pivot_times_s.append(t_s - self._pivot_since_s)
            self._pivot_since_s = None
        if heading_deg is None or mode is None:
            return
        err = _wrap_180(heading_deg - true_heading_deg) ** 2
        if pivoting:
            self._pivot_sq.append(err)
        elif mode is Mode.DRIVE:
            self._drive_sq.append(err)

    def report(self) -> dict:
        def rms(values: list[float]) -> float:
            return round(math.sqrt(sum(values) / len(values)), 3) if values else math.nan

        return {"pivot_heading_rms_deg": rms(self._pivot_sq), "drive_heading_rms_deg": rms(self._drive_sq),
                "pivot_times_s": [round(v, 2) for v in self.pivot_times_s]}
