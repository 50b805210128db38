"""Which follower drives a mission: the NAV_FOLLOWER parameter's values, and the one factory.

Every follower implements ``companion.nav.follower.Follower``; the vehicle builds the one
NAV_FOLLOWER names when a driving mode starts (AUTO, RTL, GUIDED), so the paper's method runs
through the same modes, arming, failsafes and fence as ours, on the rover and in the simulator.
"""

from __future__ import annotations

import enum

from companion.mission.items import Mission
from companion.nav.follower import Follower, FollowerConfig, LegFollower, build_legs
from companion.nav.geo import LocalFrame
from companion.nav.paper import PaperFollower


class FollowerKind(enum.IntEnum):
    """NAV_FOLLOWER values."""

    COMPANION = 0  # ours: Kalman pose, cross-track PID with speed-scheduled gains, braking stops, pivots
    PAPER = 1  # the paper's published method, kept as the baseline (companion.nav.paper)

    @property
    def label(self) -> str:
        return self.name.lower()


def make_follower(kind: FollowerKind, mission: Mission, frame: LocalFrame, config: FollowerConfig) -> Follower | None:
    """The follower for ``mission`` (home, then the items to drive), or None when it has no leg to drive."""
    if kind == FollowerKind.PAPER:
        follower = PaperFollower(mission, frame)
        return follower if follower.legs else None
    legs = build_legs(mission, frame, config)
    return LegFollower(legs, config) if legs else None
