"""Mission items in MAVLink terms, and the mission (home plus items) the navigator flies.

A ``MissionItem`` mirrors MISSION_ITEM_INT: seq, frame, command, param1-4, x/y as degrees, z as
metres, autocontinue. ``Mission`` holds the home position (ArduPilot's seq 0) apart from the
items the user planned (seq 1..N), which is how both QGroundControl files and ArduPilot's mission
protocol present them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_LOITER_UNLIM = 17
MAV_CMD_NAV_LOITER_TIME = 19
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_DELAY = 93
MAV_CMD_CONDITION_DELAY = 112
MAV_CMD_CONDITION_DISTANCE = 114
MAV_CMD_DO_JUMP = 177
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_CMD_DO_SET_HOME = 179
MAV_CMD_DO_SET_RELAY = 181
MAV_CMD_DO_REPEAT_RELAY = 182
MAV_CMD_DO_SET_SERVO = 183
MAV_CMD_DO_REPEAT_SERVO = 184
MAV_CMD_DO_SET_REVERSE = 194

MAV_FRAME_GLOBAL = 0
MAV_FRAME_MISSION = 2
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_FRAME_GLOBAL_INT = 5
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT = 6
MAV_FRAME_GLOBAL_TERRAIN_ALT = 10
MAV_FRAME_GLOBAL_TERRAIN_ALT_INT = 11

# Navigation commands: one is active at a time; the DO_ and CONDITION_ items before one run while it is.
NAV_COMMANDS = frozenset({MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_LOITER_UNLIM, MAV_CMD_NAV_LOITER_TIME,
                          MAV_CMD_NAV_RETURN_TO_LAUNCH, MAV_CMD_NAV_DELAY})
# Navigation commands that drive to their own latitude and longitude.
LOCATION_COMMANDS = frozenset({MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_LOITER_UNLIM, MAV_CMD_NAV_LOITER_TIME})
# CONDITION_ items hold back the DO_ items after them until they are verified (AP_Mission).
CONDITION_COMMANDS = frozenset({MAV_CMD_CONDITION_DELAY, MAV_CMD_CONDITION_DISTANCE})
SUPPORTED_COMMANDS = NAV_COMMANDS | CONDITION_COMMANDS | frozenset({
    MAV_CMD_DO_JUMP, MAV_CMD_DO_CHANGE_SPEED, MAV_CMD_DO_SET_HOME, MAV_CMD_DO_SET_RELAY, MAV_CMD_DO_REPEAT_RELAY,
    MAV_CMD_DO_SET_SERVO, MAV_CMD_DO_REPEAT_SERVO, MAV_CMD_DO_SET_REVERSE})


@dataclass(frozen=True, slots=True)
class MissionItem:
    seq: int
    command: int
    frame: int = MAV_FRAME_GLOBAL_RELATIVE_ALT
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    lat_deg: float = 0.0
    lon_deg: float = 0.0
    alt_m: float = 0.0
    autocontinue: bool = True

    @property
    def is_nav(self) -> bool:
        return self.command in NAV_COMMANDS

    @property
    def has_location(self) -> bool:
        """A navigation item that drives to its own latitude and longitude."""
        return self.command in LOCATION_COMMANDS


@dataclass(frozen=True, slots=True)
class Mission:
    """Home (seq 0) and the planned items (seq 1..N, contiguous)."""

    home: MissionItem
    items: tuple[MissionItem, ...] = field(default_factory=tuple)
    cruise_speed_mps: float | None = None
