/* test_base_proto.cpp - host unit tests of base_proto.cpp with real MAVLink 2 frames. */
#include "check.h"

#include <string.h>

#include "base_logic.h"
#include "base_proto.h"

using namespace rover_base;

static const uint8_t COMPANION_COMPONENT = 191;

struct Frame {
    uint8_t bytes[MAVLINK_MAX_PACKET_LEN];
    uint16_t len;
};

static Frame motor_frame(uint8_t src_sys, uint8_t target_sys, uint8_t target_comp, int16_t left,
                         int16_t right, uint16_t seq, uint8_t armed)
{
    mavlink_message_t msg;
    mavlink_msg_base_motor_command_pack_chan(src_sys, COMPANION_COMPONENT, MAVLINK_COMM_0, &msg, target_sys,
                                             target_comp, left, right, seq, armed);
    Frame f;
    f.len = mavlink_msg_to_send_buffer(f.bytes, &msg);
    return f;
}

static Frame kill_frame(bool clear)
{
    mavlink_message_t msg;
    if (clear) {
        mavlink_msg_base_clear_kill_pack_chan(SYSTEM_ID, COMPANION_COMPONENT, MAVLINK_COMM_0, &msg, SYSTEM_ID,
                                              COMPONENT_ID);
    } else {
        mavlink_msg_base_kill_pack_chan(SYSTEM_ID, COMPANION_COMPONENT, MAVLINK_COMM_0, &msg, SYSTEM_ID,
                                        COMPONENT_ID);
    }
    Frame f;
    f.len = mavlink_msg_to_send_buffer(f.bytes, &msg);
    return f;
}

static void feed(BaseProto &proto, const Frame &f, uint32_t now_ms)
{
    for (uint16_t i = 0; i < f.len; ++i) {
        proto.feed(f.bytes[i], now_ms);
    }
}

TEST(motor_command_frame_drives_logic)
{
    BaseLogic logic;
    BaseProto proto(logic);
    logic.reset(0);
    feed(proto, motor_frame(SYSTEM_ID, SYSTEM_ID, COMPONENT_ID, 200, -200, 1, 1), 0);
    for (uint32_t t = 0; t <= 100; ++t) {
        logic.update(t);
    }
    CHECK_EQ(logic.left_permille(), 200);
    CHECK_EQ(logic.right_permille(), -200);
    CHECK_EQ(proto.frames_ok(), 1);
    CHECK_EQ(proto.rx_errors(), 0);
}

TEST(bad_crc_frame_is_ignored_and_counted)
{
    BaseLogic logic;
    BaseProto proto(logic);
    logic.reset(0);
    Frame f = motor_frame(SYSTEM_ID, SYSTEM_ID, COMPONENT_ID, 500, 500, 1, 1);
    f.bytes[f.len - 1] ^= 0x55;
    feed(proto, f, 0);
    logic.update(10);
    CHECK_EQ(logic.left_permille(), 0);
    CHECK(logic.watchdog_tripped());
    CHECK_EQ(proto.rx_errors(), 1);
    /* The next good frame parses. */
    feed(proto, motor_frame(SYSTEM_ID, SYSTEM_ID, COMPONENT_ID, 4, 4, 2, 1), 10);
    logic.update(20);
    CHECK_EQ(logic.left_permille(), 4);
}

TEST(wrong_system_or_component_is_refused)
{
    BaseLogic logic;
    BaseProto proto(logic);
    logic.reset(0);
    feed(proto, motor_frame(2, SYSTEM_ID, COMPONENT_ID, 500, 500, 1, 1), 0);   /* from another system */
    feed(proto, motor_frame(SYSTEM_ID, 2, COMPONENT_ID, 500, 500, 2, 1), 0);   /* for another system */
    feed(proto, motor_frame(SYSTEM_ID, SYSTEM_ID, 1, 500, 500, 3, 1), 0);      /* for the autopilot */
    logic.update(50);
    CHECK_EQ(logic.left_permille(), 0);
    CHECK_EQ(logic.rejected_cmds(), 3);
    CHECK_EQ(proto.frames_ok(), 3);
    feed(proto, motor_frame(SYSTEM_ID, SYSTEM_ID, 0, 4, 4, 4, 1), 60); /* broadcast component */
    logic.update(70);
    CHECK_EQ(logic.left_permille(), 4);
}

TEST(garbage_and_truncated_frames_do_not_wedge_the_parser)
{
    BaseLogic logic;
    BaseProto proto(logic);
    logic.reset(0);
    Frame good = motor_frame(SYSTEM_ID, SYSTEM_ID, COMPONENT_ID, 8, 8, 1, 1);
    for (int i = 0; i < 300; ++i) {
        proto.feed(static_cast<uint8_t>(i * 37 + 0xFD), 0);
    }
    feed(proto, good, 0); /* may be swallowed by a frame the garbage started */
    Frame truncated = motor_frame(SYSTEM_ID, SYSTEM_ID, COMPONENT_ID, 9, 9, 2, 1);
    for (uint16_t i = 0; i < truncated.len / 2; ++i) {
        proto.feed(truncated.bytes[i], 0);
    }
    for (uint16_t seq = 3; seq < 8; ++seq) {
        feed(proto, motor_frame(SYSTEM_ID, SYSTEM_ID, COMPONENT_ID, 12, 12, seq, 1), 1);
    }
    CHECK_EQ(logic.last_seq(), 7);
    CHECK(proto.rx_errors() > 0);
}

TEST(kill_and_clear_frames)
{
    BaseLogic logic;
    BaseProto proto(logic);
    logic.reset(0);
    feed(proto, kill_frame(false), 0);
    CHECK(logic.killed());
    CHECK_EQ(logic.kill_source(), KILL_COMMAND);
    feed(proto, kill_frame(true), 5);
    CHECK(!logic.killed());
}

/* Parse what the base sends, with our own parser state. */
struct Sink {
    mavlink_message_t msg, out;
    mavlink_status_t status, out_status;
    int heartbeats;
    int statuses;
    uint32_t last_status_ms;
    mavlink_base_status_t last;
    mavlink_heartbeat_t hb;
};

static void sink_bytes(Sink &s, const uint8_t *buf, uint16_t len)
{
    for (uint16_t i = 0; i < len; ++i) {
        if (mavlink_frame_char_buffer(&s.msg, &s.status, buf[i], &s.out, &s.out_status) == MAVLINK_FRAMING_OK) {
            CHECK_EQ(s.out.sysid, SYSTEM_ID);
            CHECK_EQ(s.out.compid, COMPONENT_ID);
            if (s.out.msgid == MAVLINK_MSG_ID_HEARTBEAT) {
                ++s.heartbeats;
                mavlink_msg_heartbeat_decode(&s.out, &s.hb);
            } else if (s.out.msgid == MAVLINK_MSG_ID_BASE_STATUS) {
                mavlink_msg_base_status_decode(&s.out, &s.last);
                if (s.statuses > 0) {
                    CHECK_EQ(s.last.time_boot_ms - s.last_status_ms, STATUS_PERIOD_MS);
                }
                s.last_status_ms = s.last.time_boot_ms;
                ++s.statuses;
            }
        }
    }
}

TEST(transmit_schedule_heartbeat_1hz_status_10hz)
{
    BaseLogic logic;
    BaseProto proto(logic);
    logic.reset(0);
    proto.set_measurements(12340, -150, 275);
    proto.set_reset_cause(8);
    Sink s;
    memset(&s, 0, sizeof(s));
    uint8_t buf[MAVLINK_MAX_PACKET_LEN];
    for (uint32_t t = 0; t < 3000; ++t) {
        uint16_t len;
        while ((len = proto.poll_tx(t, buf)) != 0) {
            sink_bytes(s, buf, len);
        }
    }
    CHECK_EQ(s.heartbeats, 3);
    CHECK_EQ(s.statuses, 30);
    CHECK_EQ(s.last.time_boot_ms, 2900);
    CHECK_EQ(s.last.battery_mv, 12340);
    CHECK_EQ(s.last.left_current_ca, -150);
    CHECK_EQ(s.last.right_current_ca, 275);
    CHECK_EQ(s.last.reset_cause, 8);
    CHECK_EQ(s.last.firmware_version, FIRMWARE_VERSION);
    CHECK_EQ(s.last.flags, FLAG_WATCHDOG_TRIPPED | FLAG_OUTPUTS_REPORTED);
    CHECK_EQ(s.last.relay_mask, 0);
    CHECK_EQ(s.last.servo_pwm_us[0] + s.last.servo_pwm_us[1] + s.last.servo_pwm_us[2], 0);
    CHECK_EQ(s.hb.autopilot, MAV_AUTOPILOT_INVALID);
    CHECK_EQ(s.hb.system_status, MAV_STATE_STANDBY);
}

TEST(transmit_schedule_resynchronises_after_stall)
{
    BaseLogic logic;
    BaseProto proto(logic);
    uint8_t buf[MAVLINK_MAX_PACKET_LEN];
    int frames = 0;
    while (proto.poll_tx(0, buf) != 0) {
        ++frames;
    }
    CHECK_EQ(frames, 2);
    frames = 0;
    while (proto.poll_tx(5000, buf) != 0) { /* a 5 s stall sends one of each, not a burst */
        ++frames;
    }
    CHECK_EQ(frames, 2);
}

static Frame outputs_frame(uint8_t target_comp, uint16_t s1, uint16_t s2, uint16_t s3, uint8_t relays)
{
    mavlink_message_t msg;
    const uint16_t servos[3] = {s1, s2, s3};
    mavlink_msg_base_outputs_pack_chan(SYSTEM_ID, COMPANION_COMPONENT, MAVLINK_COMM_0, &msg, SYSTEM_ID, target_comp,
                                       servos, relays);
    Frame f;
    f.len = mavlink_msg_to_send_buffer(f.bytes, &msg);
    return f;
}

TEST(outputs_frame_sets_servos_and_relays)
{
    BaseLogic logic;
    BaseProto proto(logic);
    logic.reset(0);
    feed(proto, motor_frame(SYSTEM_ID, SYSTEM_ID, COMPONENT_ID, 0, 0, 1, 0), 0);
    feed(proto, outputs_frame(COMPONENT_ID, 1000, 2000, 0, 0x9), 1);
    CHECK_EQ(logic.servo_pwm_us(0), 1000);
    CHECK_EQ(logic.servo_pwm_us(1), 2000);
    CHECK_EQ(logic.servo_pwm_us(2), 0);
    CHECK_EQ(logic.relay_mask(), 0x9);
    feed(proto, outputs_frame(99, 1500, 1500, 1500, 0x0), 2); /* another component's: refused */
    CHECK_EQ(logic.servo_pwm_us(0), 1000);
    CHECK_EQ(logic.rejected_cmds(), 1);
    feed(proto, outputs_frame(0, 1500, 1500, 1500, 0x0), 3); /* component 0: any */
    CHECK_EQ(logic.servo_pwm_us(2), 1500);
    CHECK_EQ(logic.relay_mask(), 0);
    CHECK_EQ(proto.rx_errors(), 0);
}

/* The status after every poll, packed by the base. */
static mavlink_base_status_t next_status(BaseProto &proto, Sink &s, uint32_t &t)
{
    uint8_t buf[MAVLINK_MAX_PACKET_LEN];
    const int before = s.statuses;
    for (; s.statuses == before; ++t) {
        uint16_t len;
        while ((len = proto.poll_tx(t, buf)) != 0) {
            sink_bytes(s, buf, len);
        }
    }
    return s.last;
}

TEST(status_echoes_the_applied_outputs_refusals_and_the_kill)
{
    BaseLogic logic;
    BaseProto proto(logic);
    logic.reset(0);
    Sink s;
    memset(&s, 0, sizeof(s));
    uint32_t t = 0;
    feed(proto, motor_frame(SYSTEM_ID, SYSTEM_ID, COMPONENT_ID, 0, 0, 1, 0), 0);
    feed(proto, outputs_frame(COMPONENT_ID, 1200, 0, 2100, 0x6), 0);
    mavlink_base_status_t st = next_status(proto, s, t);
    CHECK(st.flags & FLAG_OUTPUTS_REPORTED);
    CHECK_EQ(st.servo_pwm_us[0], 1200);
    CHECK_EQ(st.servo_pwm_us[1], 0);
    CHECK_EQ(st.servo_pwm_us[2], 2100);
    CHECK_EQ(st.relay_mask, 0x6);
    feed(proto, outputs_frame(COMPONENT_ID, 3000, 0, 0, 0x1), t); /* out of range: refused, the echo stays */
    st = next_status(proto, s, t);
    CHECK_EQ(st.servo_pwm_us[0], 1200);
    CHECK_EQ(st.relay_mask, 0x6);
    feed(proto, kill_frame(false), t); /* the kill turns everything off, and holds it off */
    feed(proto, outputs_frame(COMPONENT_ID, 1500, 1500, 1500, 0xF), t);
    st = next_status(proto, s, t);
    CHECK(st.flags & FLAG_KILLED);
    CHECK(st.flags & FLAG_OUTPUTS_REPORTED);
    CHECK_EQ(st.servo_pwm_us[0] + st.servo_pwm_us[1] + st.servo_pwm_us[2], 0);
    CHECK_EQ(st.relay_mask, 0);
}
