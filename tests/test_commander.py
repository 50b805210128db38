"""The commander's tables: the docs draw them, illegal transitions are refused, guards give MAV_RESULTs."""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.commander import (
    ACCEPTED,
    ARM_GUARDS,
    ARM_TRANSITIONS,
    DENIED,
    DRIVING_MODES,
    MODE_TRANSITIONS,
    TEMPORARILY_REJECTED,
    ArmConditions,
    ArmGuard,
    ArmState,
    ArmTrigger,
    Conditions,
    FailsafeKind,
    FlightMode,
    Guard,
    ModeReason,
    ModeTrigger,
    arm_change,
    arm_refusal,
    failsafe_mode_change,
    mode_change,
    mode_table_markdown,
    request_trigger,
)

READY = Conditions(has_position=True, has_mission=True, has_home=True, armed=True)
DOCS = Path(__file__).resolve().parents[1] / "docs" / "modes.md"


def test_docs_draw_the_table_the_code_uses() -> None:
    assert mode_table_markdown() in DOCS.read_text()


def test_every_mode_has_a_row_and_every_entry_names_a_mode() -> None:
    assert set(MODE_TRANSITIONS) == set(FlightMode)
    for row in MODE_TRANSITIONS.values():
        assert all(isinstance(target, FlightMode) for target in row.values())


@pytest.mark.parametrize("mode", list(FlightMode))
def test_selecting_the_current_mode_is_accepted_and_changes_nothing(mode: FlightMode) -> None:
    decision = mode_change(mode, request_trigger(mode), READY)
    assert decision.ok and decision.mode is None


def test_illegal_transitions_are_refused_with_a_mav_result() -> None:
    decision = mode_change(FlightMode.HOLD, ModeTrigger.MISSION_COMPLETE, READY)
    assert decision.code == DENIED and decision.mode is None and decision.failed is None
    assert mode_change(FlightMode.MANUAL, ModeTrigger.GPS_LOST, READY).mode is None  # the driver keeps MANUAL


def test_guards_refuse_with_their_result_in_table_order() -> None:
    none = Conditions(has_position=False, has_mission=False, has_home=False, armed=False)
    auto = mode_change(FlightMode.HOLD, ModeTrigger.SELECT_AUTO, none)
    assert (auto.code, auto.failed) == (TEMPORARILY_REJECTED, Guard.POSITION)
    positioned = Conditions(has_position=True, has_mission=False, has_home=False, armed=False)
    assert mode_change(FlightMode.HOLD, ModeTrigger.SELECT_AUTO, positioned).failed is Guard.MISSION
    assert mode_change(FlightMode.HOLD, ModeTrigger.SELECT_RTL, positioned).failed is Guard.HOME
    start = mode_change(FlightMode.HOLD, ModeTrigger.MISSION_START,
                        Conditions(has_position=True, has_mission=True, has_home=True, armed=False))
    assert (start.code, start.failed) == (DENIED, Guard.ARMED)
    ok = mode_change(FlightMode.HOLD, ModeTrigger.SELECT_AUTO, READY)
    assert (ok.code, ok.mode, ok.reason) == (ACCEPTED, FlightMode.AUTO, ModeReason.REQUESTED)


@pytest.mark.parametrize("mode", DRIVING_MODES)
def test_gps_and_base_loss_hold_every_driving_mode(mode: FlightMode) -> None:
    for kind, reason in ((FailsafeKind.GPS_LOST, ModeReason.GPS_LOST),
                         (FailsafeKind.BASE_LINK_LOST, ModeReason.BASE_LINK_LOST)):
        decision = failsafe_mode_change(mode, kind, 2, READY)
        assert (decision.mode, decision.reason) == (FlightMode.HOLD, reason)


def test_gcs_loss_follows_fs_action_and_falls_back_to_hold_without_home() -> None:
    assert failsafe_mode_change(FlightMode.AUTO, FailsafeKind.GCS_LOST, 1, READY).mode == FlightMode.RTL
    assert failsafe_mode_change(FlightMode.MANUAL, FailsafeKind.GCS_LOST, 2, READY).mode == FlightMode.HOLD
    assert failsafe_mode_change(FlightMode.AUTO, FailsafeKind.GCS_LOST, 0, READY).mode is None  # report only
    homeless = Conditions(has_position=True, has_mission=True, has_home=False, armed=True)
    assert failsafe_mode_change(FlightMode.AUTO, FailsafeKind.GCS_LOST, 1, homeless).mode == FlightMode.HOLD
    assert failsafe_mode_change(FlightMode.HOLD, FailsafeKind.GCS_LOST, 1, homeless).mode is None


def test_a_fence_breach_acts_in_auto_and_guided_only() -> None:
    for mode in (FlightMode.AUTO, FlightMode.GUIDED):
        decision = failsafe_mode_change(mode, FailsafeKind.FENCE_BREACH, 1, READY)
        assert (decision.mode, decision.reason) == (FlightMode.RTL, ModeReason.FENCE_BREACH)
    for mode in (FlightMode.MANUAL, FlightMode.HOLD, FlightMode.RTL):
        assert failsafe_mode_change(mode, FailsafeKind.FENCE_BREACH, 2, READY).mode is None


def test_arming_table() -> None:
    assert arm_change(ArmState.DISARMED, ArmTrigger.ARM) is ArmState.ARMED
    assert arm_change(ArmState.ARMED, ArmTrigger.ARM) is None  # already armed: nothing changes
    for trigger in (ArmTrigger.DISARM, ArmTrigger.KILL, ArmTrigger.BASE_KILLED):
        assert arm_change(ArmState.ARMED, trigger) is ArmState.DISARMED
    assert set(ARM_TRANSITIONS) == set(ArmState)


def test_arm_guards_in_order_and_what_skips_them() -> None:
    def cond(**kw: bool) -> ArmConditions:
        base = dict(estop_input=False, prearm_ok=True, checks_skipped=False, mission_clear_of_fence=True)
        return ArmConditions(**{**base, **kw})

    assert ARM_GUARDS == (ArmGuard.ESTOP_RELEASED, ArmGuard.PREARM_CHECKS, ArmGuard.MISSION_CLEAR_OF_FENCE)
    assert arm_refusal(cond()) is None
    # the hardware e-stop first, and nothing skips it (latch rule 4)
    assert arm_refusal(cond(estop_input=True, prearm_ok=False, mission_clear_of_fence=False)) is ArmGuard.ESTOP_RELEASED
    assert arm_refusal(cond(estop_input=True, checks_skipped=True)) is ArmGuard.ESTOP_RELEASED
    # pre-arm checks: a force-arm or ARMING_CHECK=0 skips them ...
    assert arm_refusal(cond(prearm_ok=False)) is ArmGuard.PREARM_CHECKS
    assert arm_refusal(cond(prearm_ok=False, checks_skipped=True)) is None
    # ... but not the mission's legs against the fence (FENCE_ENABLE is that switch)
    assert arm_refusal(cond(prearm_ok=False, mission_clear_of_fence=False)) is ArmGuard.PREARM_CHECKS
    assert arm_refusal(cond(checks_skipped=True, mission_clear_of_fence=False)) is ArmGuard.MISSION_CLEAR_OF_FENCE
