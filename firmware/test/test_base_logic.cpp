/* test_base_logic.cpp - host unit tests of base_logic.cpp (watchdog, kill latch, ramp, validation). */
#include "check.h"

#include "base_logic.h"

using namespace rover_base;

/* Run update() every ms from `from` to `to` inclusive, as the sketch's loop does. */
static void run(BaseLogic &logic, uint32_t from, uint32_t to)
{
    for (uint32_t t = from; t != to + 1; ++t) {
        logic.update(t);
    }
}

TEST(boot_is_neutral_with_watchdog_flag)
{
    BaseLogic logic;
    logic.reset(0);
    run(logic, 0, 2000);
    CHECK_EQ(logic.left_permille(), 0);
    CHECK_EQ(logic.right_permille(), 0);
    CHECK(logic.motor_enable());
    CHECK_EQ(logic.flags(), FLAG_WATCHDOG_TRIPPED);
    CHECK_EQ(logic.watchdog_trips(), 0); /* no command yet is not a trip */
    CHECK_EQ(logic.last_cmd_age_ms(2000), 0xFFFF);
}

TEST(ramp_limits_rate_both_ways)
{
    BaseLogic logic;
    logic.reset(0);
    CHECK_EQ(logic.motor_command(0, 1000, -600, 1, 1), CMD_APPLIED);
    run(logic, 0, 100);
    CHECK_EQ(logic.left_permille(), 100 * RAMP_PERMILLE_PER_MS);
    CHECK_EQ(logic.right_permille(), -100 * RAMP_PERMILLE_PER_MS);
    CHECK_EQ(logic.flags(), FLAG_ARMED);
    for (uint32_t t = 100; t <= 400; t += 50) { /* keep the watchdog fed */
        logic.motor_command(t, 1000, -600, static_cast<uint16_t>(t), 1);
        run(logic, t + 1, t + 50);
    }
    CHECK_EQ(logic.left_permille(), 1000);
    CHECK_EQ(logic.right_permille(), -600);
    /* Reversal goes through zero at the ramp rate. */
    logic.motor_command(450, -1000, 600, 1000, 1);
    run(logic, 451, 550);
    CHECK_EQ(logic.left_permille(), 1000 - 100 * RAMP_PERMILLE_PER_MS);
    logic.motor_command(550, -1000, 600, 1001, 1);
    run(logic, 551, 800);
    CHECK_EQ(logic.left_permille(), 1000 - 350 * RAMP_PERMILLE_PER_MS);
    CHECK(logic.left_permille() < 0);
}

TEST(watchdog_neutral_exactly_at_timeout)
{
    BaseLogic logic;
    logic.reset(0);
    logic.motor_command(1000, 500, 500, 7, 1);
    run(logic, 1000, 1000 + WATCHDOG_TIMEOUT_MS - 1);
    CHECK_EQ(logic.left_permille(), 500);
    CHECK(!logic.watchdog_tripped());
    logic.update(1000 + WATCHDOG_TIMEOUT_MS);
    CHECK_EQ(logic.left_permille(), 0);
    CHECK_EQ(logic.right_permille(), 0);
    CHECK(logic.watchdog_tripped());
    CHECK_EQ(logic.watchdog_trips(), 1);
    CHECK_EQ(logic.flags() & FLAG_ARMED, 0);
    run(logic, 1501, 5000);
    CHECK_EQ(logic.watchdog_trips(), 1); /* one trip per outage */
    CHECK_EQ(logic.last_cmd_age_ms(5000), 4000);
}

TEST(watchdog_across_millis_wrap)
{
    BaseLogic logic;
    const uint32_t t0 = 0xFFFFFF00UL;
    logic.reset(t0);
    logic.motor_command(t0, 300, 300, 1, 1);
    run(logic, t0, t0 + WATCHDOG_TIMEOUT_MS - 1);
    CHECK(!logic.watchdog_tripped());
    CHECK_EQ(logic.left_permille(), 300);
    logic.update(t0 + WATCHDOG_TIMEOUT_MS);
    CHECK(logic.watchdog_tripped());
}

TEST(steady_commands_keep_outputs)
{
    BaseLogic logic;
    logic.reset(0);
    uint16_t seq = 0;
    for (uint32_t t = 0; t < 10000; ++t) {
        if (t % 50 == 0) {
            CHECK_EQ(logic.motor_command(t, 250, 750, ++seq, 1), CMD_APPLIED);
        }
        logic.update(t);
    }
    CHECK_EQ(logic.watchdog_trips(), 0);
    CHECK_EQ(logic.left_permille(), 250);
    CHECK_EQ(logic.right_permille(), 750);
}

TEST(resume_after_watchdog_accepts_any_seq_and_ramps_from_zero)
{
    BaseLogic logic;
    logic.reset(0);
    logic.motor_command(0, 1000, 1000, 5000, 1);
    run(logic, 0, 600);
    CHECK(logic.watchdog_tripped());
    CHECK_EQ(logic.motor_command(2000, 1000, 1000, 3, 1), CMD_APPLIED); /* older seq: restarted companion */
    CHECK(!logic.watchdog_tripped());
    run(logic, 2000, 2010);
    CHECK_EQ(logic.left_permille(), 10 * RAMP_PERMILLE_PER_MS);
}

TEST(kill_latch_holds_until_clear)
{
    BaseLogic logic;
    logic.reset(0);
    logic.motor_command(0, 800, 800, 1, 1);
    run(logic, 0, 300);
    CHECK(logic.left_permille() > 0);
    logic.kill(300, KILL_COMMAND);
    CHECK_EQ(logic.left_permille(), 0); /* at once, no ramp */
    CHECK(!logic.motor_enable());
    CHECK_EQ(logic.kill_source(), KILL_COMMAND);
    uint16_t seq = 1;
    for (uint32_t t = 301; t < 3000; ++t) {
        if (t % 50 == 0) {
            CHECK_EQ(logic.motor_command(t, 900, 900, ++seq, 1), CMD_HELD_KILLED);
        }
        logic.update(t);
        CHECK_EQ(logic.left_permille(), 0);
    }
    CHECK(logic.flags() & FLAG_KILLED);
    CHECK_EQ(logic.flags() & FLAG_WATCHDOG_TRIPPED, 0); /* commands still arrive */
    CHECK(logic.clear_kill(3000));
    CHECK(logic.motor_enable());
    CHECK_EQ(logic.kill_source(), KILL_NONE);
    run(logic, 3000, 3100);
    CHECK_EQ(logic.left_permille(), 0); /* neutral until the next command */
    CHECK_EQ(logic.motor_command(3100, 400, 400, 1, 1), CMD_APPLIED); /* any seq after a clear */
    run(logic, 3100, 3300);
    CHECK_EQ(logic.left_permille(), 400);
}

TEST(estop_input_latches_and_blocks_clear)
{
    BaseLogic logic;
    logic.reset(0);
    logic.motor_command(0, 500, 500, 1, 1);
    run(logic, 0, 200);
    logic.set_estop_input(200, true);
    CHECK_EQ(logic.left_permille(), 0);
    CHECK_EQ(logic.kill_source(), KILL_ESTOP_INPUT);
    CHECK(logic.flags() & FLAG_ESTOP_INPUT_ACTIVE);
    CHECK(!logic.clear_kill(210));
    CHECK(logic.killed());
    logic.set_estop_input(220, false);
    CHECK(logic.killed()); /* released input does not clear the latch */
    CHECK_EQ(logic.flags() & FLAG_ESTOP_INPUT_ACTIVE, 0);
    CHECK(logic.clear_kill(230));
    CHECK(!logic.killed());
}

TEST(first_kill_source_is_kept)
{
    BaseLogic logic;
    logic.reset(0);
    logic.kill(0, KILL_COMMAND);
    logic.set_estop_input(1, true);
    CHECK_EQ(logic.kill_source(), KILL_COMMAND);
}

TEST(validation_rejects_out_of_range_without_feeding_watchdog)
{
    BaseLogic logic;
    logic.reset(0);
    CHECK_EQ(logic.motor_command(0, 1001, 0, 1, 1), CMD_OUT_OF_RANGE);
    CHECK_EQ(logic.motor_command(0, 0, -1001, 2, 1), CMD_OUT_OF_RANGE);
    CHECK_EQ(logic.motor_command(0, 0, 0, 3, 2), CMD_OUT_OF_RANGE);
    CHECK_EQ(logic.rejected_cmds(), 3);
    CHECK(logic.watchdog_tripped());
    CHECK_EQ(logic.motor_command(0, 1000, -1000, 4, 1), CMD_APPLIED);
    for (uint32_t t = 1; t <= 600; ++t) {
        if (t % 50 == 0) {
            logic.motor_command(t, 2000, 0, static_cast<uint16_t>(4 + t), 1); /* invalid: no refresh */
        }
        logic.update(t);
    }
    CHECK(logic.watchdog_tripped());
    CHECK_EQ(logic.watchdog_trips(), 1);
}

TEST(sequence_numbers_newer_with_wraparound)
{
    BaseLogic logic;
    logic.reset(0);
    CHECK_EQ(logic.motor_command(0, 0, 0, 65534, 1), CMD_APPLIED);
    CHECK_EQ(logic.motor_command(1, 0, 0, 65534, 1), CMD_STALE_SEQ); /* duplicate */
    CHECK_EQ(logic.motor_command(2, 0, 0, 65000, 1), CMD_STALE_SEQ); /* older */
    CHECK_EQ(logic.motor_command(3, 0, 0, 65535, 1), CMD_APPLIED);
    CHECK_EQ(logic.motor_command(4, 0, 0, 0, 1), CMD_APPLIED); /* wrapped */
    CHECK_EQ(logic.motor_command(5, 0, 0, 10, 1), CMD_APPLIED); /* gap: lost frames are fine */
    CHECK_EQ(logic.last_seq(), 10);
    CHECK_EQ(logic.rejected_cmds(), 2);
}

TEST(disarm_is_immediate_neutral)
{
    BaseLogic logic;
    logic.reset(0);
    logic.motor_command(0, 1000, 1000, 1, 1);
    run(logic, 0, 400);
    CHECK_EQ(logic.left_permille(), 1000);
    CHECK_EQ(logic.motor_command(400, 1000, 1000, 2, 0), CMD_APPLIED);
    CHECK_EQ(logic.left_permille(), 0);
    run(logic, 400, 450);
    CHECK_EQ(logic.left_permille(), 0);
    CHECK_EQ(logic.flags() & FLAG_ARMED, 0);
    CHECK(!logic.watchdog_tripped()); /* a disarmed command still feeds the watchdog */
}

TEST(addressing)
{
    CHECK(frame_is_for_us(SYSTEM_ID, SYSTEM_ID, COMPONENT_ID));
    CHECK(frame_is_for_us(SYSTEM_ID, SYSTEM_ID, 0));
    CHECK(!frame_is_for_us(2, SYSTEM_ID, COMPONENT_ID));
    CHECK(!frame_is_for_us(255, SYSTEM_ID, COMPONENT_ID));
    CHECK(!frame_is_for_us(SYSTEM_ID, 2, COMPONENT_ID));
    CHECK(!frame_is_for_us(SYSTEM_ID, SYSTEM_ID, 1));
}

TEST(led_patterns)
{
    BaseLogic logic;
    logic.reset(0);
    LedState s = logic.led(0);
    CHECK(!s.red && !s.green && !s.blue);
    logic.set_led_pattern(LED_AUTONOMOUS);
    s = logic.led(0);
    CHECK(s.red && !s.green && !s.blue);
    logic.set_led_pattern(LED_TELEOPERATED);
    s = logic.led(0);
    CHECK(!s.red && !s.green && s.blue);
    logic.set_led_pattern(LED_ARRIVED);
    CHECK(logic.led(0).green);
    CHECK(logic.led(499).green);
    CHECK(!logic.led(500).green);
    CHECK(logic.led(1000).green);
    logic.set_led_pattern(9); /* unknown: ignored */
    CHECK_EQ(logic.led_pattern(), LED_ARRIVED);
}

TEST(clamp)
{
    CHECK_EQ(clamp_permille(5000, 1000), 1000);
    CHECK_EQ(clamp_permille(-5000, 1000), -1000);
    CHECK_EQ(clamp_permille(-3, 1000), -3);
}

/* ---- auxiliary servo and relay outputs (BASE_OUTPUTS) ---- */

static const uint16_t SERVOS_OFF[SERVO_COUNT] = {0, 0, 0};

TEST(outputs_follow_a_valid_request_and_ignore_disarm)
{
    BaseLogic logic;
    logic.reset(0);
    logic.motor_command(0, 0, 0, 1, 0); /* the companion's neutral, disarmed stream feeds the watchdog */
    const uint16_t servos[SERVO_COUNT] = {1100, 0, 1900};
    CHECK_EQ(logic.set_outputs(servos, 0x5), OUTPUTS_APPLIED);
    CHECK_EQ(logic.servo_pwm_us(0), 1100);
    CHECK_EQ(logic.servo_pwm_us(1), 0);
    CHECK_EQ(logic.servo_pwm_us(2), 1900);
    CHECK_EQ(logic.servo_pwm_us(3), 0); /* no such servo */
    CHECK_EQ(logic.relay_mask(), 0x5);
    logic.motor_command(10, 300, 300, 2, 1);
    logic.motor_command(20, 0, 0, 3, 0); /* arming and disarming leave them alone */
    run(logic, 20, 100);
    CHECK_EQ(logic.servo_pwm_us(0), 1100);
    CHECK_EQ(logic.relay_mask(), 0x5);
    CHECK_EQ(logic.rejected_cmds(), 0);
}

TEST(outputs_out_of_range_are_refused_whole)
{
    BaseLogic logic;
    logic.reset(0);
    logic.motor_command(0, 0, 0, 1, 0);
    const uint16_t good[SERVO_COUNT] = {1500, 1500, 1500};
    CHECK_EQ(logic.set_outputs(good, 0x1), OUTPUTS_APPLIED);
    const uint16_t low[SERVO_COUNT] = {1500, 499, 1500};
    CHECK_EQ(logic.set_outputs(low, 0x0), OUTPUTS_OUT_OF_RANGE);
    const uint16_t high[SERVO_COUNT] = {2501, 1500, 1500};
    CHECK_EQ(logic.set_outputs(high, 0x0), OUTPUTS_OUT_OF_RANGE);
    CHECK_EQ(logic.set_outputs(good, 0x10), OUTPUTS_OUT_OF_RANGE); /* relay 4 does not exist */
    CHECK_EQ(logic.servo_pwm_us(1), 1500);                          /* the previous state stands */
    CHECK_EQ(logic.relay_mask(), 0x1);
    CHECK_EQ(logic.rejected_cmds(), 3);
    const uint16_t edges[SERVO_COUNT] = {SERVO_PWM_MIN_US, SERVO_PWM_MAX_US, 0};
    CHECK_EQ(logic.set_outputs(edges, 0xF), OUTPUTS_APPLIED);
}

TEST(kill_turns_outputs_off_and_holds_them_off_until_cleared)
{
    BaseLogic logic;
    logic.reset(0);
    logic.motor_command(0, 0, 0, 1, 0);
    const uint16_t on[SERVO_COUNT] = {1200, 1300, 1400};
    CHECK_EQ(logic.set_outputs(on, 0xF), OUTPUTS_APPLIED);
    logic.kill(5, KILL_COMMAND);
    CHECK_EQ(logic.servo_pwm_us(0), 0);
    CHECK_EQ(logic.servo_pwm_us(2), 0);
    CHECK_EQ(logic.relay_mask(), 0);
    CHECK_EQ(logic.set_outputs(on, 0x1), OUTPUTS_HELD_OFF);
    CHECK_EQ(logic.set_outputs(SERVOS_OFF, 0), OUTPUTS_APPLIED); /* all off is always accepted */
    CHECK_EQ(logic.relay_mask(), 0);
    CHECK(logic.clear_kill(10));
    CHECK_EQ(logic.servo_pwm_us(0), 0); /* a clear does not bring them back */
    logic.motor_command(20, 0, 0, 2, 0);
    CHECK_EQ(logic.set_outputs(on, 0x2), OUTPUTS_APPLIED);
    CHECK_EQ(logic.relay_mask(), 0x2);
}

TEST(estop_input_turns_outputs_off)
{
    BaseLogic logic;
    logic.reset(0);
    logic.motor_command(0, 0, 0, 1, 0);
    const uint16_t on[SERVO_COUNT] = {1500, 0, 0};
    CHECK_EQ(logic.set_outputs(on, 0x8), OUTPUTS_APPLIED);
    logic.set_estop_input(3, true);
    CHECK_EQ(logic.servo_pwm_us(0), 0);
    CHECK_EQ(logic.relay_mask(), 0);
}

TEST(watchdog_trip_turns_outputs_off_and_refuses_until_commands_resume)
{
    BaseLogic logic;
    logic.reset(0);
    const uint16_t on[SERVO_COUNT] = {1500, 1500, 0};
    CHECK_EQ(logic.set_outputs(on, 0x1), OUTPUTS_HELD_OFF); /* boot: no command yet */
    logic.motor_command(0, 0, 0, 1, 0);
    CHECK_EQ(logic.set_outputs(on, 0x1), OUTPUTS_APPLIED);
    run(logic, 0, WATCHDOG_TIMEOUT_MS - 1);
    CHECK_EQ(logic.servo_pwm_us(0), 1500);
    run(logic, WATCHDOG_TIMEOUT_MS, WATCHDOG_TIMEOUT_MS);
    CHECK(logic.watchdog_tripped());
    CHECK_EQ(logic.servo_pwm_us(0), 0);
    CHECK_EQ(logic.servo_pwm_us(1), 0);
    CHECK_EQ(logic.relay_mask(), 0);
    CHECK_EQ(logic.set_outputs(on, 0x1), OUTPUTS_HELD_OFF);
    logic.motor_command(600, 0, 0, 9, 0);
    CHECK_EQ(logic.set_outputs(on, 0x1), OUTPUTS_APPLIED);
}
