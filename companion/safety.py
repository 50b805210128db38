"""Typed safety decisions: what the base must do, who asked for a kill, and what the base says set its latch.

Owns the vocabulary of the kill latch (docs/safety.md has the rule). The vehicle decides a
:class:`BaseAction` (nothing, kill, clear the kill) when a command is handled; the runtime carries it
out on the base link at once. Sentences for people are made from these values at the ground-station
edge (``companion.mavlink.gcs``), never read back for a decision. No IO here.
"""

from __future__ import annotations

import enum

__all__ = ["BaseAction", "BaseKillSource", "KillRequest"]


class BaseAction(enum.Enum):
    """What the runtime must tell the base, decided by the vehicle."""

    NONE = "none"
    KILL = "kill"  # latch the base's kill (BASE_KILL until BASE_STATUS shows KILLED)
    CLEAR_KILL = "clear_kill"  # release it (BASE_CLEAR_KILL until BASE_STATUS no longer shows KILLED)


class KillRequest(enum.Enum):
    """The ground-station command that latched the base."""

    EMERGENCY_STOP = "emergency_stop"  # MAV_CMD_COMPONENT_ARM_DISARM p1=0 p2=21196 (QGC's Emergency Stop)
    FLIGHT_TERMINATION = "flight_termination"  # MAV_CMD_DO_FLIGHTTERMINATION p1>=0.5


class BaseKillSource(enum.IntEnum):
    """What set the base's latch, as BASE_STATUS.kill_source reports it (the dialect's BASE_KILL_SOURCE)."""

    NONE = 0
    COMMAND = 1  # a BASE_KILL from the companion
    ESTOP_INPUT = 2  # the hardware e-stop input (wireless e-stop relay or RC channel)

    @classmethod
    def from_wire(cls, value: int) -> BaseKillSource:
        """The source for a BASE_STATUS value; an unknown value counts as a command kill (still latched)."""
        try:
            return cls(value)
        except ValueError:
            return cls.COMMAND
