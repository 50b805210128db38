/*
 * base_proto.cpp - see base_proto.h.
 */
#include "base_proto.h"

#include <string.h>

namespace rover_base {

BaseProto::BaseProto(BaseLogic &logic)
    : logic_(logic), schedule_started_(false), next_heartbeat_ms_(0), next_status_ms_(0),
      battery_mv_(0), left_current_ca_(0), right_current_ca_(0), reset_cause_(0), rx_errors_(0),
      frames_ok_(0)
{
    memset(&rx_msg_, 0, sizeof(rx_msg_));
    memset(&rx_status_, 0, sizeof(rx_status_));
    memset(&frame_, 0, sizeof(frame_));
    memset(&frame_status_, 0, sizeof(frame_status_));
}

static void count(uint16_t &counter)
{
    if (counter != 0xFFFF) {
        ++counter;
    }
}

void BaseProto::feed(uint8_t byte, uint32_t now_ms)
{
    const uint8_t result = mavlink_frame_char_buffer(&rx_msg_, &rx_status_, byte, &frame_, &frame_status_);
    if (frame_status_.packet_rx_drop_count != 0) {
        /* parse error on this byte (bad length, unknown incompat flag, overrun) */
        count(rx_errors_);
        frame_status_.packet_rx_drop_count = 0;
    }
    if (result == MAVLINK_FRAMING_OK) {
        count(frames_ok_);
        dispatch(now_ms);
    } else if (result == MAVLINK_FRAMING_BAD_CRC || result == MAVLINK_FRAMING_BAD_SIGNATURE) {
        /* Corrupted, or a message id this dialect does not know. */
        count(rx_errors_);
    }
}

void BaseProto::dispatch(uint32_t now_ms)
{
    switch (frame_.msgid) {
    case MAVLINK_MSG_ID_HEARTBEAT:
        return; /* the companion's heartbeat: nothing to do */
    case MAVLINK_MSG_ID_BASE_MOTOR_COMMAND: {
        mavlink_base_motor_command_t cmd;
        mavlink_msg_base_motor_command_decode(&frame_, &cmd);
        if (!frame_is_for_us(frame_.sysid, cmd.target_system, cmd.target_component)) {
            logic_.count_rejected();
            return;
        }
        logic_.motor_command(now_ms, cmd.left_permille, cmd.right_permille, cmd.seq, cmd.armed);
        return;
    }
    case MAVLINK_MSG_ID_BASE_KILL: {
        mavlink_base_kill_t kill;
        mavlink_msg_base_kill_decode(&frame_, &kill);
        if (!frame_is_for_us(frame_.sysid, kill.target_system, kill.target_component)) {
            logic_.count_rejected();
            return;
        }
        logic_.kill(now_ms, KILL_COMMAND);
        return;
    }
    case MAVLINK_MSG_ID_BASE_CLEAR_KILL: {
        mavlink_base_clear_kill_t clear;
        mavlink_msg_base_clear_kill_decode(&frame_, &clear);
        if (!frame_is_for_us(frame_.sysid, clear.target_system, clear.target_component)) {
            logic_.count_rejected();
            return;
        }
        if (!logic_.clear_kill(now_ms)) {
            logic_.count_rejected();
        }
        return;
    }
    case MAVLINK_MSG_ID_BASE_LED: {
        mavlink_base_led_t led;
        mavlink_msg_base_led_decode(&frame_, &led);
        if (!frame_is_for_us(frame_.sysid, led.target_system, led.target_component) ||
            led.pattern > LED_ARRIVED) {
            logic_.count_rejected();
            return;
        }
        logic_.set_led_pattern(led.pattern);
        return;
    }
    case MAVLINK_MSG_ID_BASE_OUTPUTS: {
        mavlink_base_outputs_t outputs;
        mavlink_msg_base_outputs_decode(&frame_, &outputs);
        if (!frame_is_for_us(frame_.sysid, outputs.target_system, outputs.target_component)) {
            logic_.count_rejected();
            return;
        }
        logic_.set_outputs(outputs.servo_pwm_us, outputs.relay_mask); /* counts its own refusals */
        return;
    }
    default:
        /* Known to the dialect (it passed the CRC) but not for the base, e.g. its own status. */
        logic_.count_rejected();
        return;
    }
}

void BaseProto::set_measurements(uint16_t battery_mv, int16_t left_current_ca, int16_t right_current_ca)
{
    battery_mv_ = battery_mv;
    left_current_ca_ = left_current_ca;
    right_current_ca_ = right_current_ca;
}

uint16_t BaseProto::pack_heartbeat(uint8_t *buf)
{
    const uint16_t f = logic_.flags();
    uint8_t base_mode = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
    if (f & FLAG_ARMED) {
        base_mode |= MAV_MODE_FLAG_SAFETY_ARMED;
    }
    uint8_t state = MAV_STATE_ACTIVE;
    if (f & FLAG_KILLED) {
        state = MAV_STATE_EMERGENCY;
    } else if (f & FLAG_WATCHDOG_TRIPPED) {
        state = MAV_STATE_STANDBY;
    }
    mavlink_msg_heartbeat_pack_chan(SYSTEM_ID, COMPONENT_ID, MAVLINK_COMM_0, &frame_, MAV_TYPE_GENERIC,
                                    MAV_AUTOPILOT_INVALID, base_mode, f, state);
    return mavlink_msg_to_send_buffer(buf, &frame_);
}

uint16_t BaseProto::pack_status(uint32_t now_ms, uint8_t *buf)
{
    /* The auxiliary outputs as applied: the sketch writes the pins from this state before every transmit. */
    uint16_t servo_us[SERVO_COUNT];
    for (uint8_t i = 0; i < SERVO_COUNT; ++i) {
        servo_us[i] = logic_.servo_pwm_us(i);
    }
    mavlink_msg_base_status_pack_chan(
        SYSTEM_ID, COMPONENT_ID, MAVLINK_COMM_0, &frame_, now_ms, FIRMWARE_VERSION,
        static_cast<uint16_t>(logic_.flags() | FLAG_OUTPUTS_REPORTED), static_cast<uint8_t>(logic_.kill_source()),
        logic_.left_permille(), logic_.right_permille(), battery_mv_, left_current_ca_, right_current_ca_,
        logic_.watchdog_trips(), logic_.last_seq(), logic_.last_cmd_age_ms(now_ms), rx_errors_,
        logic_.rejected_cmds(), logic_.led_pattern(), reset_cause_, servo_us, logic_.relay_mask());
    return mavlink_msg_to_send_buffer(buf, &frame_);
}

/* True when the fixed-period deadline has come; advances it by one period (or resynchronises
 * after a long stall rather than sending a burst). */
static bool due(uint32_t now_ms, uint32_t &deadline_ms, uint16_t period_ms)
{
    if (static_cast<int32_t>(now_ms - deadline_ms) < 0) {
        return false;
    }
    deadline_ms += period_ms;
    if (static_cast<int32_t>(now_ms - deadline_ms) >= 0) {
        deadline_ms = now_ms + period_ms;
    }
    return true;
}

uint16_t BaseProto::poll_tx(uint32_t now_ms, uint8_t *buf)
{
    if (!schedule_started_) {
        schedule_started_ = true;
        next_heartbeat_ms_ = now_ms;
        next_status_ms_ = now_ms;
    }
    if (due(now_ms, next_heartbeat_ms_, HEARTBEAT_PERIOD_MS)) {
        return pack_heartbeat(buf);
    }
    if (due(now_ms, next_status_ms_, STATUS_PERIOD_MS)) {
        return pack_status(now_ms, buf);
    }
    return 0;
}

} /* namespace rover_base */
