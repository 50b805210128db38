/*
 * base_logic.h - the base's safety and output logic, free of Arduino and MAVLink.
 *
 * Owns: command validation (range, armed flag, sequence numbers), the kill latch (from a command
 * or the hardware e-stop input), the 500 ms command watchdog, the output ramp limit and the
 * status-light pattern. Fed with (event, now_ms); the sketch reads the outputs and drives pins.
 * The same source is compiled for the AVR and, with the host g++, for the unit tests in test/.
 *
 * Rules (docs/hardware.md explains why):
 *  - Neutral (0) at once, without ramp, when killed, when the watchdog trips and when a command
 *    is disarmed. Otherwise outputs move toward the command at most RAMP_PERMILLE_PER_MS per ms.
 *  - The kill latch holds against any motor command until clear_kill(); clear_kill() is refused
 *    while the e-stop input is active. After a clear, outputs stay neutral until the next command.
 *  - The auxiliary servo and relay outputs go off (no pulses, relays open) on a kill and on a watchdog trip, not
 *    on a disarm, and stay off until the next BASE_OUTPUTS; nothing may be turned on while killed or tripped.
 *  - A command refreshes the watchdog only if it is valid: |value| <= 1000, armed in {0, 1} and a
 *    seq newer than the last accepted one (16-bit wrap-around); any seq is accepted at boot, after
 *    a watchdog trip and after a clear-kill, so a restarted companion resynchronises.
 */
#ifndef ROVER_BASE_LOGIC_H
#define ROVER_BASE_LOGIC_H

#include <stdint.h>

namespace rover_base {

/* Addresses on the base link (same numbers as companion/mavlink/base_dialect.py). */
const uint8_t SYSTEM_ID = 1;      /* the vehicle's system id, used by both ends */
const uint8_t COMPONENT_ID = 158; /* MAV_COMP_ID_PERIPHERAL: the base */

/* Firmware version reported in BASE_STATUS: major << 24 | minor << 16 | patch << 8 | type. */
const uint32_t FIRMWARE_VERSION = (0UL << 24) | (1UL << 16) | (0UL << 8) | 0UL;

const int16_t OUTPUT_MAX_PERMILLE = 1000;
const uint16_t WATCHDOG_TIMEOUT_MS = 500;
const int16_t RAMP_PERMILLE_PER_MS = 4; /* 0 -> full in 250 ms */
const uint16_t LED_FLASH_HALF_PERIOD_MS = 500;

/* Auxiliary outputs (BASE_OUTPUTS): servo pulse widths (0 = no pulses) and relays. */
const uint8_t SERVO_COUNT = 3;
const uint8_t RELAY_COUNT = 4;
const uint16_t SERVO_PWM_MIN_US = 500;
const uint16_t SERVO_PWM_MAX_US = 2500;

/* Bits of BASE_STATUS.flags (BASE_STATUS_FLAGS in the dialect). */
const uint16_t FLAG_ARMED = 1;
const uint16_t FLAG_KILLED = 2;
const uint16_t FLAG_WATCHDOG_TRIPPED = 4;
const uint16_t FLAG_ESTOP_INPUT_ACTIVE = 8;
/* Set in every BASE_STATUS this firmware sends: its servo_pwm_us and relay_mask extension fields echo the
 * auxiliary outputs applied (a base built before them leaves it clear). Not part of flags(). */
const uint16_t FLAG_OUTPUTS_REPORTED = 16;

/* BASE_KILL_SOURCE. */
enum KillSource { KILL_NONE = 0, KILL_COMMAND = 1, KILL_ESTOP_INPUT = 2 };

/* BASE_LED_PATTERN. */
enum LedPattern { LED_OFF = 0, LED_AUTONOMOUS = 1, LED_TELEOPERATED = 2, LED_ARRIVED = 3 };

enum CommandResult {
    CMD_APPLIED = 0,      /* valid; outputs follow it */
    CMD_HELD_KILLED = 1,  /* valid and tracked, but the kill latch holds outputs neutral */
    CMD_OUT_OF_RANGE = 2, /* refused: |value| > 1000 or armed not 0/1 */
    CMD_STALE_SEQ = 3     /* refused: seq not newer than the last accepted one */
};

enum OutputsResult {
    OUTPUTS_APPLIED = 0,
    OUTPUTS_OUT_OF_RANGE = 1, /* refused: a pulse width neither 0 nor 500..2500 us, or a relay bit above 3 */
    OUTPUTS_HELD_OFF = 2      /* refused: something on while killed or with the watchdog tripped */
};

struct LedState {
    bool red;
    bool green;
    bool blue;
};

/* True when a frame from src_system addressed to (target_system, target_component) is for us. */
bool frame_is_for_us(uint8_t src_system, uint8_t target_system, uint8_t target_component);

/* Clamp to -limit..limit. */
int16_t clamp_permille(int32_t value, int16_t limit);

class BaseLogic {
public:
    BaseLogic();

    /* Power-on state: killed false, no command yet (watchdog tripped), outputs neutral. */
    void reset(uint32_t now_ms);

    CommandResult motor_command(uint32_t now_ms, int16_t left_permille, int16_t right_permille,
                                uint16_t seq, uint8_t armed);
    void kill(uint32_t now_ms, KillSource source);
    /* Returns false (and stays killed) while the e-stop input is active. */
    bool clear_kill(uint32_t now_ms);
    /* Level of the hardware e-stop input; active latches the kill. Call every loop. */
    void set_estop_input(uint32_t now_ms, bool active);
    void set_led_pattern(uint8_t pattern);
    /* The auxiliary outputs as a whole (BASE_OUTPUTS). All off is always accepted; anything on is refused
     * while killed or while the watchdog has tripped. A kill and a watchdog trip turn them all off. */
    OutputsResult set_outputs(const uint16_t servo_pwm_us[SERVO_COUNT], uint8_t relay_mask);
    /* Advance the watchdog and the ramp to now_ms. Call every loop. */
    void update(uint32_t now_ms);

    int16_t left_permille() const { return left_out_; }
    int16_t right_permille() const { return right_out_; }
    bool motor_enable() const { return !killed_; }
    bool killed() const { return killed_; }
    KillSource kill_source() const { return kill_source_; }
    bool watchdog_tripped() const { return stale_; }
    uint16_t flags() const;
    uint16_t watchdog_trips() const { return watchdog_trips_; }
    uint16_t last_seq() const { return last_seq_; }
    uint16_t last_cmd_age_ms(uint32_t now_ms) const;
    uint16_t rejected_cmds() const { return rejected_; }
    void count_rejected() { ++rejected_; }
    uint8_t led_pattern() const { return led_pattern_; }
    LedState led(uint32_t now_ms) const;
    uint16_t servo_pwm_us(uint8_t index) const { return index < SERVO_COUNT ? servo_us_[index] : 0; }
    uint8_t relay_mask() const { return relay_mask_; }

private:
    void go_neutral();
    void outputs_off();
    static int16_t step_toward(int16_t current, int16_t target, int32_t max_step);

    int16_t left_out_, right_out_;       /* applied now */
    int16_t left_target_, right_target_; /* commanded */
    bool armed_;
    bool killed_;
    KillSource kill_source_;
    bool estop_active_;
    bool stale_;          /* no valid command within the watchdog timeout (or none yet) */
    bool have_command_;   /* a valid command since boot */
    bool accept_any_seq_; /* resynchronise on the next command */
    uint16_t last_seq_;
    uint32_t last_cmd_ms_;
    uint32_t last_update_ms_;
    uint16_t watchdog_trips_;
    uint16_t rejected_;
    uint8_t led_pattern_;
    uint16_t servo_us_[SERVO_COUNT];
    uint8_t relay_mask_;
};

} /* namespace rover_base */

#endif /* ROVER_BASE_LOGIC_H */
