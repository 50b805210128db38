/*
 * mavlink_config.h - how the base includes the generated MAVLink C headers.
 *
 * The headers are generated at build time from dialect/rover_base.xml into the build directory
 * (the Makefiles put it on the include path). One channel, payloads capped at 64 bytes (the
 * dialect's largest message is 33), no signing: this keeps the parser to a few hundred bytes of
 * SRAM. The message CRC table of a minimal-based dialect is seven entries, so it stays in SRAM.
 */
#ifndef ROVER_BASE_MAVLINK_CONFIG_H
#define ROVER_BASE_MAVLINK_CONFIG_H

#define MAVLINK_COMM_NUM_BUFFERS 1
#define MAVLINK_MAX_PAYLOAD_LEN 64
#define MAVLINK_NO_SIGN_PACKET
#define MAVLINK_NO_SIGNATURE_CHECK

#include "rover_base/mavlink.h"

#endif /* ROVER_BASE_MAVLINK_CONFIG_H */
