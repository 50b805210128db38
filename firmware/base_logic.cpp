/*
 * base_logic.cpp - see base_logic.h. No Arduino, no MAVLink, no floating point.
 */
#include "base_logic.h"

namespace rover_base {

bool frame_is_for_us(uint8_t src_system, uint8_t target_system, uint8_t target_component)
{
    if (src_system != SYSTEM_ID || target_system != SYSTEM_ID) {
        return false;
    }
    return target_component == COMPONENT_ID || target_component == 0;
}

int16_t clamp_permille(int32_t value, int16_t limit)
{
    if (value > limit) {
        return limit;
    }
    if (value < -limit) {
        return static_cast<int16_t>(-limit);
    }
    return static_cast<int16_t>(value);
}

BaseLogic::BaseLogic()
{
    reset(0);
}

void BaseLogic::reset(uint32_t now_ms)
{
    left_out_ = right_out_ = 0;
    left_target_ = right_target_ = 0;
    armed_ = false;
    killed_ = false;
    kill_source_ = KILL_NONE;
    estop_active_ = false;
    stale_ = true;
    have_command_ = false;
    accept_any_seq_ = true;
    last_seq_ = 0;
    last_cmd_ms_ = now_ms;
    last_update_ms_ = now_ms;
    watchdog_trips_ = 0;
    rejected_ = 0;
    led_pattern_ = LED_OFF;
    outputs_off();
}

void BaseLogic::outputs_off()
{
    for (uint8_t i = 0; i < SERVO_COUNT; ++i) {
        servo_us_[i] = 0;
    }
    relay_mask_ = 0;
}

OutputsResult BaseLogic::set_outputs(const uint16_t servo_pwm_us[SERVO_COUNT], uint8_t relay_mask)
{
    bool any_on = relay_mask != 0;
    for (uint8_t i = 0; i < SERVO_COUNT; ++i) {
        const uint16_t us = servo_pwm_us[i];
        if (us != 0 && (us < SERVO_PWM_MIN_US || us > SERVO_PWM_MAX_US)) {
            ++rejected_;
            return OUTPUTS_OUT_OF_RANGE;
        }
        any_on = any_on || us != 0;
    }
    if (relay_mask >> RELAY_COUNT) {
        ++rejected_;
        return OUTPUTS_OUT_OF_RANGE;
    }
    if (any_on && (killed_ || stale_)) {
        ++rejected_;
        return OUTPUTS_HELD_OFF;
    }
    for (uint8_t i = 0; i < SERVO_COUNT; ++i) {
        servo_us_[i] = servo_pwm_us[i];
    }
    relay_mask_ = relay_mask;
    return OUTPUTS_APPLIED;
}

void BaseLogic::go_neutral()
{
    left_out_ = right_out_ = 0;
    left_target_ = right_target_ = 0;
    armed_ = false;
}

CommandResult BaseLogic::motor_command(uint32_t now_ms, int16_t left_permille, int16_t right_permille,
                                       uint16_t seq, uint8_t armed)
{
    if (left_permille > OUTPUT_MAX_PERMILLE || left_permille < -OUTPUT_MAX_PERMILLE ||
        right_permille > OUTPUT_MAX_PERMILLE || right_permille < -OUTPUT_MAX_PERMILLE || armed > 1) {
        ++rejected_;
        return CMD_OUT_OF_RANGE;
    }
    if (!accept_any_seq_ && static_cast<int16_t>(static_cast<uint16_t>(seq - last_seq_)) <= 0) {
        ++rejected_;
        return CMD_STALE_SEQ;
    }
    accept_any_seq_ = false;
    have_command_ = true;
    stale_ = false;
    last_seq_ = seq;
    last_cmd_ms_ = now_ms;
    if (killed_) {
        return CMD_HELD_KILLED;
    }
    if (!armed) {
        go_neutral();
        return CMD_APPLIED;
    }
    if (!armed_) {
        /* (Re)arming: start the ramp from now, not from the last update before disarm. */
        last_update_ms_ = now_ms;
    }
    armed_ = true;
    left_target_ = left_permille;
    right_target_ = right_permille;
    return CMD_APPLIED;
}

void BaseLogic::kill(uint32_t now_ms, KillSource source)
{
    (void)now_ms;
    if (!killed_) {
        killed_ = true;
        kill_source_ = source;
    }
    go_neutral();
    outputs_off();
}

bool BaseLogic::clear_kill(uint32_t now_ms)
{
    (void)now_ms;
    if (estop_active_) {
        return false;
    }
    killed_ = false;
    kill_source_ = KILL_NONE;
    go_neutral();
    accept_any_seq_ = true;
    return true;
}

void BaseLogic::set_estop_input(uint32_t now_ms, bool active)
{
    estop_active_ = active;
    if (active) {
        kill(now_ms, KILL_ESTOP_INPUT);
    }
}

void BaseLogic::set_led_pattern(uint8_t pattern)
{
    if (pattern <= LED_ARRIVED) {
        led_pattern_ = pattern;
    }
}

int16_t BaseLogic::step_toward(int16_t current, int16_t target, int32_t max_step)
{
    int32_t diff = static_cast<int32_t>(target) - current;
    if (diff > max_step) {
        diff = max_step;
    } else if (diff < -max_step) {
        diff = -max_step;
    }
    return static_cast<int16_t>(current + diff);
}

void BaseLogic::update(uint32_t now_ms)
{
    if (have_command_ && !stale_ && now_ms - last_cmd_ms_ >= WATCHDOG_TIMEOUT_MS) {
        stale_ = true;
        accept_any_seq_ = true;
        if (watchdog_trips_ != 0xFFFF) {
            ++watchdog_trips_;
        }
        go_neutral();
        outputs_off();
    }
    uint32_t dt_ms = now_ms - last_update_ms_;
    last_update_ms_ = now_ms;
    if (killed_ || stale_ || !armed_) {
        go_neutral();
        return;
    }
    if (dt_ms > 1000) {
        dt_ms = 1000;
    }
    const int32_t max_step = static_cast<int32_t>(dt_ms) * RAMP_PERMILLE_PER_MS;
    left_out_ = step_toward(left_out_, left_target_, max_step);
    right_out_ = step_toward(right_out_, right_target_, max_step);
}

uint16_t BaseLogic::flags() const
{
    uint16_t f = 0;
    if (armed_ && !killed_ && !stale_) {
        f |= FLAG_ARMED;
    }
    if (killed_) {
        f |= FLAG_KILLED;
    }
    if (stale_) {
        f |= FLAG_WATCHDOG_TRIPPED;
    }
    if (estop_active_) {
        f |= FLAG_ESTOP_INPUT_ACTIVE;
    }
    return f;
}

uint16_t BaseLogic::last_cmd_age_ms(uint32_t now_ms) const
{
    if (!have_command_) {
        return 0xFFFF;
    }
    uint32_t age = now_ms - last_cmd_ms_;
    return age > 0xFFFF ? 0xFFFF : static_cast<uint16_t>(age);
}

LedState BaseLogic::led(uint32_t now_ms) const
{
    LedState s = {false, false, false};
    switch (led_pattern_) {
    case LED_AUTONOMOUS:
        s.red = true;
        break;
    case LED_TELEOPERATED:
        s.blue = true;
        break;
    case LED_ARRIVED:
        s.green = ((now_ms / LED_FLASH_HALF_PERIOD_MS) % 2) == 0;
        break;
    default:
        break;
    }
    return s;
}

} /* namespace rover_base */
