"""The planned curve at a drive-through corner: a circular arc tangent to both legs (a fillet).

Owns the corner's geometry, and nothing about control: where the arc starts and ends, its radius and
signed curvature, and a point's position against it (distance along the arc, signed cross-track, the
tangent's bearing), plus the offset of a point from a whole planned path of legs and arcs. The follower
(``companion.nav.follower``) decides when to follow the arc and at what speed.

Why an arc. The rover's limits in a corner are its turn rate (``CORNER_RATE``) and its wheels (both
sides forward, between ``MOT_THR_MIN`` and ``MOT_THR_MAX``), which bound the curvature at a speed. Of the
curves tangent to both legs that pass a given distance from the waypoint, the arc has the lowest
largest curvature, so it is the one the rover can drive fastest: a clothoid entry (continuous curvature)
needs a tighter middle for the same closest approach. What the arc costs is the curvature step at
its ends; the follower feeds the turn forward ahead of the arc by the motor lag (``STOP_LEAD``) instead.

The arc's radius is the smallest the rover drives at the leg's speed (the follower works it out
from its turn-rate, sideways-acceleration and wheel limits), so the corner is cut no more than the
rover's limits make it, at no cost in speed: the path stays near the lines the user drew and the
detours around zones (``companion.nav.planner``) were planned on. It is never larger than keeps the
closest approach to the waypoint (the arc's middle) within ``APEX_FRACTION`` of the acceptance radius,
or the tangent points within the nearer half of each leg (so two corners' arcs never overlap); where
that bound is the tighter, the arc is driven slower. ``CORNER_CUT`` asks for a closer approach than
the rover's limits give at the leg's speed: the arc is then that tight (down to the smallest), and the
follower slows for it as for any arc. A corner whose arc would need a radius below the
rover's smallest (``min_radius_m``) has no arc: it is driven as a step, as before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.nav.geo import LegGeometry, wrap_180_deg

#: The arc's closest approach to the waypoint, as a fraction of the acceptance radius: the rest is
#: the margin for the rover's tracking error on its own estimate (0.1-0.2 m).
APEX_FRACTION = 0.8
#: Corners gentler than this are straight enough to drive as one line.
MIN_TURN_DEG = 2.0


@dataclass(frozen=True, slots=True)
class ArcPoint:
    """A point's position against an arc."""

    s_m: float  # distance along the arc from its entry (negative before it, above length_m past it)
    cross_m: float  # signed offset, positive to the right of the direction of travel (as a leg's)
    tangent_bearing_deg: float  # the direction of travel on the arc beside the point


@dataclass(frozen=True, slots=True)
class CornerArc:
    """A fillet between two legs meeting at a waypoint (the vertex), in the local frame."""

    vertex_e_m: float
    vertex_n_m: float
    centre_e_m: float
    centre_n_m: float
    radius_m: float
    turn_deg: float  # signed heading change, positive clockwise (a right turn)
    tangent_m: float  # from each tangent point to the vertex, along the legs
    entry_bearing_deg: float  # the incoming leg's course

    @property
    def sign(self) -> float:
        return 1.0 if self.turn_deg > 0.0 else -1.0

    @property
    def length_m(self) -> float:
        return self.radius_m * math.radians(abs(self.turn_deg))

    @property
    def curvature_per_m(self) -> float:
        """Signed: positive turns right (the heading increases)."""
        return self.sign / self.radius_m

    @property
    def apex_m(self) -> float:
        """The arc's closest approach to the waypoint (its middle)."""
        return self.radius_m * (1.0 / math.cos(math.radians(abs(self.turn_deg)) / 2.0) - 1.0)

    def point_at(self, s_m: float) -> tuple[float, float]:
        """The arc's point ``s_m`` along it from the entry (clamped to the arc)."""
        theta = _clamp(s_m, 0.0, self.length_m) / self.radius_m
        start = math.radians(self.entry_bearing_deg - self.sign * 90.0)  # bearing centre -> entry
        bearing = start + self.sign * theta
        return (self.centre_e_m + self.radius_m * math.sin(bearing),
                self.centre_n_m + self.radius_m * math.cos(bearing))

    def tangent_bearing_at(self, s_m: float) -> float:
        return (self.entry_bearing_deg + self.sign * math.degrees(_clamp(s_m, 0.0, self.length_m) / self.radius_m)
                ) % 360.0

    def project(self, e_m: float, n_m: float) -> ArcPoint:
        de, dn = e_m - self.centre_e_m, n_m - self.centre_n_m
        rho = math.hypot(de, dn)
        if rho < 1e-9:  # on the centre: every direction is as near; call it the middle
            return ArcPoint(self.length_m / 2.0, self.sign * self.radius_m,
                            self.tangent_bearing_at(self.length_m / 2.0))
        bearing = math.degrees(math.atan2(de, dn))
        mid_bearing = self.entry_bearing_deg - self.sign * 90.0 + self.turn_deg / 2.0
        # Angle swept from the entry, measured about the arc's middle so it never wraps on the arc.
        theta_deg = abs(self.turn_deg) / 2.0 + self.sign * wrap_180_deg(bearing - mid_bearing)
        s_m = self.radius_m * math.radians(theta_deg)
        return ArcPoint(s_m, self.sign * (self.radius_m - rho), (bearing + self.sign * 90.0) % 360.0)

    def offset_m(self, e_m: float, n_m: float) -> float:
        """Signed distance from the arc as a segment of path: the cross-track beside it, the distance
        to the nearer end beyond it."""
        p = self.project(e_m, n_m)
        if 0.0 <= p.s_m <= self.length_m:
            return p.cross_m
        end_e, end_n = self.point_at(0.0 if p.s_m < 0.0 else self.length_m)
        return math.copysign(math.hypot(e_m - end_e, n_m - end_n), p.cross_m)


def min_radius_m(full_speed_mps: float, min_duty: float, max_turn_rate_dps: float, turn_ff: float,
                 margin_duty: float) -> float:
    """The smallest radius the rover drives at ``max_turn_rate_dps`` with both sides forward: the inner
    side's duty, base - turn, stays ``margin_duty`` above ``min_duty`` (base = v / full speed, turn =
    ``turn_ff`` x v / R)."""
    omega = math.radians(max_turn_rate_dps)
    return full_speed_mps * ((min_duty + margin_duty) / omega + turn_ff)


def plan_arc(leg_in: LegGeometry, leg_out: LegGeometry, apex_max_m: float, min_radius: float,
             radius_at_speed_m: float = math.inf, cut_m: float = 0.0) -> CornerArc | None:
    """The fillet between ``leg_in`` (ending at the vertex) and ``leg_out`` (starting there), or None
    when the corner is too gentle to need one or too sharp for the rover to drive one within
    ``apex_max_m`` of the vertex. ``radius_at_speed_m``: the smallest radius the rover drives at the
    leg's speed (infinite: the largest radius the bounds allow). ``cut_m`` (CORNER_CUT, 0: none): the
    closest approach wanted, a bound the rover meets by slowing, down to its smallest arc."""
    turn = wrap_180_deg(leg_out.bearing_deg - leg_in.bearing_deg)
    if abs(turn) < MIN_TURN_DEG or abs(turn) >= 179.0 or leg_in.length_m <= 0.0 or leg_out.length_m <= 0.0:
        return None
    half = math.radians(abs(turn)) / 2.0
    apex_per_radius = 1.0 / math.cos(half) - 1.0  # an arc's closest approach per metre of radius (apex_m)
    r_apex = apex_max_m / apex_per_radius
    r_fit = 0.5 * min(leg_in.length_m, leg_out.length_m) / math.tan(half)
    wanted = radius_at_speed_m if cut_m <= 0.0 else min(radius_at_speed_m, cut_m / apex_per_radius)
    radius = min(r_apex, r_fit, max(min_radius, wanted))
    if radius < min_radius or radius <= 0.0:
        return None
    tangent = radius * math.tan(half)
    ue = (leg_in.end_e_m - leg_in.start_e_m) / leg_in.length_m
    un = (leg_in.end_n_m - leg_in.start_n_m) / leg_in.length_m
    sign = 1.0 if turn > 0.0 else -1.0
    entry_e, entry_n = leg_in.end_e_m - tangent * ue, leg_in.end_n_m - tangent * un
    # The right normal of (ue, un) is (un, -ue); the centre is on the side the rover turns to.
    centre_e, centre_n = entry_e + sign * radius * un, entry_n - sign * radius * ue
    return CornerArc(leg_in.end_e_m, leg_in.end_n_m, centre_e, centre_n, radius, turn, tangent, leg_in.bearing_deg)


def _segment_offset(along_m: float, cross_m: float, length_m: float) -> float:
    if 0.0 <= along_m <= length_m:
        return cross_m
    beyond_m = -along_m if along_m < 0.0 else along_m - length_m
    return math.copysign(math.hypot(beyond_m, cross_m), cross_m)


def path_offset_m(legs: list[LegGeometry], arcs: list[CornerArc | None], index: int, e_m: float,
                  n_m: float) -> float:
    """Signed offset of a point from the planned path near leg ``index``: the legs ``index - 1`` and
    ``index`` with, where ``arcs[i]`` (the arc after leg i) is planned, the arc in place of the
    corner it cuts. The nearest piece counts."""
    best = math.inf
    for i in (index - 1, index):
        if i < 0 or i >= len(legs):
            continue
        g = legs[i]
        start_cut = arcs[i - 1].tangent_m if i > 0 and arcs[i - 1] is not None else 0.0
        end_cut = arcs[i].tangent_m if i < len(arcs) and arcs[i] is not None else 0.0
        along, cross = g.project(e_m, n_m)
        length = max(0.0, g.length_m - start_cut - end_cut)
        pieces = [_segment_offset(along - start_cut, cross, length)]
        if i < len(arcs) and arcs[i] is not None and i + 1 < len(legs):
            pieces.append(arcs[i].offset_m(e_m, n_m))
        for offset in pieces:
            if abs(offset) < abs(best):
                best = offset
    return best


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x
