"""Which follower drives a mission: the NAV_FOLLOWER parameter's values, and the one factory.

Every follower implements ``companion.nav.follower.Follower``; the vehicle builds the one
NAV_FOLLOWER names when a driving mode starts (AUTO, RTL, GUIDED), so the paper's method runs
through the same modes, arming, failsafes and fence as ours, on the rover and in the simulator.
The peers' own tuning (PX4's and ArduPilot's parameter names) comes from the vehicle's parameters:
at the build, and again on every parameter change (``retune``).
"""

from __future__ import annotations

import enum
from collections.abc import Mapping

from companion.mission.items import Mission
from companion.nav.follower import Follower, FollowerConfig, LegFollower, build_legs
from companion.nav.geo import LocalFrame
from companion.nav.l1 import L1Follower, l1_config_from
from companion.nav.paper import PaperFollower
from companion.nav.pure_pursuit import PurePursuitFollower, pure_pursuit_config_from


class FollowerKind(enum.IntEnum):
    """NAV_FOLLOWER values."""

    COMPANION = 0  # ours: Kalman pose, cross-track PID with speed-scheduled gains, braking stops, pivots
    PAPER = 1  # the paper's published method, kept as the baseline (companion.nav.paper)
    PURE_PURSUIT = 2  # PX4's pure pursuit with its spot turns (companion.nav.pure_pursuit)
    L1 = 3  # ArduPilot's L1 with Rover's pivots (companion.nav.l1)

    @property
    def label(self) -> str:
        return self.name.lower()


def make_follower(kind: FollowerKind, mission: Mission, frame: LocalFrame, config: FollowerConfig,
                  params: Mapping[str, float] | None = None) -> Follower | None:
    """The follower for ``mission`` (home, then the items to drive), or None when it has no leg to drive.
    ``params`` (the vehicle's values; missing names read as defaults) tune the peers."""
    params = params if params is not None else {}
    if kind == FollowerKind.PAPER:
        follower = PaperFollower(mission, frame)
        return follower if follower.legs else None
    if kind in (FollowerKind.PURE_PURSUIT, FollowerKind.L1):
        if not build_legs(mission, frame, config):
            return None
        if kind == FollowerKind.PURE_PURSUIT:
            return PurePursuitFollower(mission, frame, config, pure_pursuit_config_from(params))
        return L1Follower(mission, frame, config, l1_config_from(params))
    legs = build_legs(mission, frame, config)
    return LegFollower(legs, config) if legs else None


def retune(follower: Follower, params: Mapping[str, float]) -> None:
    """New parameter values for a running follower's own tuning (the peers'; ours and the paper's get
    theirs through ``Follower.set_config``)."""
    if isinstance(follower, PurePursuitFollower):
        follower.set_tuning(pure_pursuit_config_from(params))
    elif isinstance(follower, L1Follower):
        follower.set_tuning(l1_config_from(params))
