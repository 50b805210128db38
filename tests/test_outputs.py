"""The auxiliary servo and relay outputs (issue 10, item 5, the base side): ArduPilot's DO_SET_SERVO,
DO_REPEAT_SERVO, DO_SET_RELAY and DO_REPEAT_RELAY semantics (companion.outputs), the BASE_OUTPUTS frames the
base link sends, SERVO_OUTPUT_RAW, and the commands from a pymavlink ground station through the rover's own
program to the base: the stand-in in lockstep, and the compiled firmware under simavr, whose Timer 5 registers
and relay pins the harness reads.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mavlink import telemetry
from companion.mavlink.base import BaseLink
from companion.mavlink.base_dialect import dialect
from companion.mavlink.texts import refusal_text
from companion.mission.items import MAV_CMD_NAV_WAYPOINT, Mission, MissionItem
from companion.outputs import AuxOutputs, AuxOutputState, OutputKind, OutputProblem, OutputRefusal
from companion.params import Params
from tests.failsafe_rig import Rig

SET_SERVO, REPEAT_SERVO = mavlink.MAV_CMD_DO_SET_SERVO, mavlink.MAV_CMD_DO_REPEAT_SERVO
SET_RELAY, REPEAT_RELAY = mavlink.MAV_CMD_DO_SET_RELAY, mavlink.MAV_CMD_DO_REPEAT_RELAY
ACCEPTED, DENIED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED
HOME = (38.40645, -110.79192)


def _state(**values: float) -> AuxOutputState:
    return AuxOutputState(Params(values=dict(values)))


def _run(state: AuxOutputState, t0: float, t1: float, dt: float = 0.05) -> list[tuple[float, AuxOutputs]]:
    """Update every ``dt`` (the vehicle's 20 Hz cycle) from t0 to t1; the outputs after each update."""
    seen = []
    for k in range(round((t1 - t0) / dt) + 1):
        t = round(t0 + k * dt, 6)
        state.update(t)
        seen.append((t, state.outputs))
    return seen


def _changes(seen: list[tuple[float, AuxOutputs]], pick) -> list[tuple[float, object]]:
    out = []
    for t, o in seen:
        if not out or out[-1][1] != pick(o):
            out.append((t, pick(o)))
    return out


# ----- companion.outputs -------------------------------------------------------------------------------
def test_everything_starts_off_and_set_servo_and_relay_take_effect_at_once() -> None:
    s = _state()
    assert s.outputs.all_off and s.outputs.relay_mask == 0 and s.outputs.servo_pwm_us == (0, 0, 0)
    assert s.set_servo(6, 1234) is None and s.set_relay(3, 1) is None
    assert s.outputs.servo_us(6) == 1234 and s.outputs.servo_pwm_us == (0, 1234, 0)
    assert s.outputs.relay_mask == 0b1000
    assert s.set_relay(3, 0) is None and s.outputs.relay_mask == 0
    assert s.set_relay(1, 2) is None and s.outputs.relays[1]  # any other state toggles (ArduPilot)
    assert s.set_relay(1, 7) is None and not s.outputs.relays[1]


@pytest.mark.parametrize(("call", "refusal"), [
    (lambda s: s.set_servo(4, 1500), OutputRefusal(OutputKind.SERVO, 4, OutputProblem.NO_SUCH_OUTPUT, 4, 5, 7)),
    (lambda s: s.set_servo(8, 1500), OutputRefusal(OutputKind.SERVO, 8, OutputProblem.NO_SUCH_OUTPUT, 8, 5, 7)),
    (lambda s: s.set_servo(5, 1000), OutputRefusal(OutputKind.SERVO, 5, OutputProblem.PWM_OUT_OF_RANGE, 1000, 1100,
                                                   1900)),
    (lambda s: s.set_servo(5, 1901), OutputRefusal(OutputKind.SERVO, 5, OutputProblem.PWM_OUT_OF_RANGE, 1901, 1100,
                                                   1900)),
    (lambda s: s.set_relay(4, 1), OutputRefusal(OutputKind.RELAY, 4, OutputProblem.NO_SUCH_OUTPUT, 4, 0, 3)),
    (lambda s: s.repeat_servo(5, 1800, -2, 1.0, 0.0), OutputRefusal(OutputKind.SERVO, 5, OutputProblem.BAD_COUNT, -2,
                                                                    -1, 10000)),
    (lambda s: s.repeat_relay(0, 3, 0.05, 0.0), OutputRefusal(OutputKind.RELAY, 0, OutputProblem.BAD_PERIOD, 0.05,
                                                              0.1, 120.0)),
])
def test_requests_outside_the_outputs_and_ranges_are_refused_and_change_nothing(call, refusal) -> None:
    s = _state()
    got = call(s)
    assert dataclasses.astuple(got)[:4] == dataclasses.astuple(refusal)[:4]
    assert (got.low, got.high) == (refusal.low, refusal.high)
    assert s.outputs.all_off and not s.repeating
    assert refusal_text(got)  # a sentence for the ground station


def test_a_nan_cycle_time_is_refused() -> None:
    assert _state().repeat_servo(5, 1800, 2, math.nan, 0.0).problem is OutputProblem.BAD_PERIOD


def test_servo_limits_are_the_parameters() -> None:
    s = _state(SERVO7_MIN=900, SERVO7_MAX=2100)
    assert s.set_servo(7, 950) is None and s.set_servo(7, 2100) is None
    assert s.set_servo(5, 950) is not None  # SERVO5 keeps ArduPilot's defaults, 1100..1900


def test_repeat_servo_goes_to_pwm_then_trim_for_count_cycles_and_ends_on_the_trim() -> None:
    s = _state(SERVO5_TRIM=1400)
    assert s.repeat_servo(5, 1800, 3, 1.0, 10.0) is None
    assert s.outputs.servo_us(5) == 1800  # the first half cycle starts at once
    changes = _changes(_run(s, 10.0, 15.0), lambda o: o.servo_us(5))
    assert changes == [(10.0, 1800), (10.5, 1400), (11.0, 1800), (11.5, 1400), (12.0, 1800), (12.5, 1400)]
    assert not s.repeating


def test_repeat_relay_toggles_twice_a_cycle_and_ends_where_it_started() -> None:
    s = _state()
    s.set_relay(2, 1)
    assert s.repeat_relay(2, 2, 0.4, 0.0) is None
    changes = _changes(_run(s, 0.0, 3.0), lambda o: o.relays[2])
    assert changes == [(0.0, False), (0.2, True), (0.4, False), (0.6, True)]
    assert s.outputs.relays[2] and not s.repeating


def test_a_repeat_of_minus_one_goes_on_until_a_set_on_that_output_cancels_it() -> None:
    s = _state()
    assert s.repeat_relay(0, -1, 0.2, 0.0) is None
    toggles = _changes(_run(s, 0.0, 10.0), lambda o: o.relays[0])
    assert len(toggles) == 101 and toggles[-1][0] == 10.0  # every 0.1 s from 0 to 10 s
    assert s.repeating
    s.set_relay(1, 1)  # another relay: the repeat goes on
    assert s.repeating
    s.set_relay(0, 0)
    assert not s.repeating
    assert _changes(_run(s, 10.0, 11.0), lambda o: o.relays[0]) == [(10.0, False)]


def test_one_repeat_at_a_time_and_count_0_stops_it() -> None:
    s = _state()
    s.repeat_relay(0, -1, 1.0, 0.0)
    s.repeat_servo(6, 1700, -1, 1.0, 0.2)  # replaces the relay's repeat (ArduPilot keeps one event)
    _run(s, 0.2, 3.0)
    assert s.outputs.relays[0]  # stopped where it was
    s.repeat_servo(6, 1700, 0, 1.0, 3.0)
    assert not s.repeating


def test_all_off_stops_the_repeat_and_clears_everything() -> None:
    s = _state()
    s.set_servo(5, 1500)
    s.set_relay(0, 1)
    s.repeat_servo(7, 1800, -1, 1.0, 0.0)
    s.all_off()
    assert s.outputs.all_off and not s.repeating


# ----- the base link and telemetry --------------------------------------------------------------------
def _outputs_frames(data: bytes) -> list:
    mav = dialect.MAVLink(None)
    return [m for m in mav.parse_buffer(data) or [] if m.get_type() == "BASE_OUTPUTS"]


def test_the_base_link_sends_base_outputs_on_change_and_once_a_second_once_set() -> None:
    link = BaseLink()
    link.set_outputs((0, 0, 0), 0)
    assert _outputs_frames(link.poll(0.0)) == []  # never set: nothing to say (the base boots all off)
    link.set_outputs((1500, 0, 2000), 0b0101)
    (frame,) = _outputs_frames(link.poll(0.04))
    assert list(frame.servo_pwm_us) == [1500, 0, 2000] and frame.relay_mask == 0b0101
    assert frame.target_system == 1 and frame.target_component == 158
    assert _outputs_frames(link.poll(0.5)) == []
    assert len(_outputs_frames(link.poll(1.05))) == 1  # the refresh
    link.set_outputs((0, 0, 0), 0)
    (off,) = _outputs_frames(link.poll(1.1))
    assert list(off.servo_pwm_us) == [0, 0, 0] and off.relay_mask == 0
    with pytest.raises(ValueError):
        link.set_outputs((400, 0, 0), 0)
    with pytest.raises(ValueError):
        link.set_outputs((0, 0, 0), 16)


def test_servo_output_raw_shows_the_auxiliary_servos_on_5_to_7() -> None:
    snap = telemetry.VehicleSnapshot(motor_duty=(0.5, -0.5), aux_servo_pwm_us=(1700, 0, 1200))
    msg = telemetry.servo_output_raw(snap)
    assert (msg.servo1_raw, msg.servo3_raw) == (1750, 1250)
    assert (msg.servo5_raw, msg.servo6_raw, msg.servo7_raw, msg.servo8_raw) == (1700, 0, 1200, 0)


# ----- end to end: a pymavlink ground station, the rover's program, the base ---------------------------
def _mission() -> Mission:
    home = MissionItem(seq=0, command=MAV_CMD_NAV_WAYPOINT, lat_deg=HOME[0], lon_deg=HOME[1])
    return Mission(home=home, items=(MissionItem(seq=1, command=MAV_CMD_NAV_WAYPOINT, lat_deg=HOME[0] + 2e-4,
                                                 lon_deg=HOME[1]),))


def _pins(rig: Rig) -> tuple[tuple[int, ...], int]:
    """What the base shows on its servo and relay pins now: the firmware's pins (simavr) or the stand-in's."""
    base = rig.world.base
    if hasattr(base, "latest_out"):
        out = base.latest_out
        return out.servo_us, sum(1 << i for i, c in enumerate(out.relay) if c == "1")
    return base.aux_outputs


@pytest.mark.parametrize("base", ["sim", pytest.param("simavr", marks=pytest.mark.firmware)])
def test_commands_from_a_ground_station_reach_the_base_pins_and_a_kill_turns_them_off(base: str) -> None:
    with Rig(_mission(), {"SERVO6_MAX": 2200}, base=base, start=False) as rig:
        rig.run_for(2.0)
        rig.command(SET_SERVO, 5, 1700)
        rig.command(SET_SERVO, 6, 2200)
        rig.command(SET_RELAY, 2, 1)
        t0 = rig.t_s
        rig.run_for(0.3)  # one control cycle and a BASE_OUTPUTS frame
        assert rig.acks_of(SET_SERVO, t0) == [ACCEPTED, ACCEPTED] and rig.acks_of(SET_RELAY, t0) == [ACCEPTED]
        servos, relays = _pins(rig)
        assert tuple(servos) == (1700, 2200, 0) and relays == 0b0100
        # refused: an output the base does not have, a pulse outside SERVOn_MIN..MAX, a NaN; the pins stay
        t1 = rig.t_s
        rig.command(SET_SERVO, 9, 1500)
        rig.command(SET_SERVO, 5, 2500)
        rig.command(SET_RELAY, math.nan, 1)
        rig.run_for(0.3)
        assert rig.acks_of(SET_SERVO, t1) == [DENIED, DENIED] and rig.acks_of(SET_RELAY, t1) == [DENIED]
        assert rig.said("Servo 9 does not exist: use 5-7", t1)
        assert rig.said("Servo 5: 2500 us outside SERVO5_MIN-MAX 1100-1900", t1)
        assert _pins(rig) == ((1700, 2200, 0), 0b0100)
        # DO_REPEAT_RELAY relay 0, 2 cycles of 1 s: on at once, then every half second, ending off
        seen = [(round(rig.t_s, 2), _pins(rig)[1] & 1)]
        rig.command(REPEAT_RELAY, 0, 2, 1.0)
        for _ in range(60):
            rig.step()
            seen.append((round(rig.t_s, 2), _pins(rig)[1] & 1))
        edges = [t for (t, r), (_, prev) in zip(seen[1:], seen, strict=False) if r != prev]
        assert len(edges) == 4 and seen[-1][1] == 0
        assert [round(b - a, 2) for a, b in zip(edges, edges[1:], strict=False)] == [0.5, 0.5, 0.5]
        # QGC's emergency stop: the base turns every output off, and they stay off after a re-arm
        rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
        rig.run_for(0.5)
        assert _pins(rig) == ((0, 0, 0), 0)
        assert rig.vehicle.outputs.outputs.all_off


def test_hostile_output_commands_are_answered_and_never_stop_the_loop() -> None:
    """Every combination of extreme arguments to the four commands: acked (accepted or denied), no handler fails."""
    extremes = (math.nan, math.inf, -math.inf, 3.4e38, -1.0, 0.0, 0.5, 5.0, 1500.0, 65536.0)
    with Rig(_mission(), {}, start=False) as rig:
        rig.run_for(1.0)
        sent = 0
        for command in (SET_SERVO, REPEAT_SERVO, SET_RELAY, REPEAT_RELAY):
            for a in extremes:
                for b in extremes:
                    rig.command(command, a, b, b, a)
                    sent += 1
            rig.run_for(0.1)
        rig.run_for(0.5)
        acks = [a.result for a in rig.acks if a.command in (SET_SERVO, REPEAT_SERVO, SET_RELAY, REPEAT_RELAY)]
        assert len(acks) == sent and set(acks) <= {ACCEPTED, DENIED} and DENIED in acks
        assert sum(rig.runtime.handler_failures.values()) == 0
        assert rig.vehicle.base.connected  # the outputs it accepted reached a base that kept its link
        assert rig.world.base.logic.rejected_cmds == 0  # nothing the companion sent the base was refused
