/*
 * base_proto.h - the base's MAVLink 2 endpoint: bytes in, BaseLogic events; time in, frames out.
 *
 * Owns: framing (the generated MAVLink C parser, one channel), addressing (frames from another
 * system or for another component are refused), dispatch of BASE_MOTOR_COMMAND / BASE_KILL /
 * BASE_CLEAR_KILL / BASE_LED / BASE_OUTPUTS to BaseLogic, and the transmit schedule: HEARTBEAT at 1 Hz and
 * BASE_STATUS at 10 Hz on a fixed grid. No Arduino dependency (no Serial, no millis): the sketch
 * moves bytes, the host unit tests call it directly.
 */
#ifndef ROVER_BASE_PROTO_H
#define ROVER_BASE_PROTO_H

#include <stdint.h>

#include "base_logic.h"
#include "mavlink_config.h"

namespace rover_base {

const uint16_t HEARTBEAT_PERIOD_MS = 1000;
const uint16_t STATUS_PERIOD_MS = 100;

class BaseProto {
public:
    explicit BaseProto(BaseLogic &logic);

    /* Parse one received byte; a completed valid frame is dispatched at once. */
    void feed(uint8_t byte, uint32_t now_ms);

    /* Write the next frame that is due at now_ms into buf (at least MAVLINK_MAX_PACKET_LEN
     * bytes); returns its length, or 0 when nothing is due. Call until it returns 0. */
    uint16_t poll_tx(uint32_t now_ms, uint8_t *buf);

    void set_measurements(uint16_t battery_mv, int16_t left_current_ca, int16_t right_current_ca);
    void set_reset_cause(uint8_t cause) { reset_cause_ = cause; }
    uint16_t rx_errors() const { return rx_errors_; }
    uint16_t frames_ok() const { return frames_ok_; }

private:
    void dispatch(uint32_t now_ms);
    uint16_t pack_heartbeat(uint8_t *buf);
    uint16_t pack_status(uint32_t now_ms, uint8_t *buf);

    BaseLogic &logic_;
    mavlink_message_t rx_msg_;
    mavlink_status_t rx_status_;
    mavlink_message_t frame_; /* completed rx frame, then scratch for packing tx frames */
    mavlink_status_t frame_status_;
    bool schedule_started_;
    uint32_t next_heartbeat_ms_;
    uint32_t next_status_ms_;
    uint16_t battery_mv_;
    int16_t left_current_ca_;
    int16_t right_current_ca_;
    uint8_t reset_cause_;
    uint16_t rx_errors_;
    uint16_t frames_ok_;
};

} /* namespace rover_base */

#endif /* ROVER_BASE_PROTO_H */
