#!/usr/bin/env python3
"""What MAVLink 2 signing costs the companion per packet: the incoming check and the signed pack.

    .venv/bin/python tools/signing_cost.py [--packets 100000]

Times ``companion.mavlink.signing.Signing.admit`` on a COMMAND_LONG with a good signature (each
with a newer timestamp), unsigned, and with a bad signature, and pymavlink's pack of a HEARTBEAT
signed and unsigned, in microseconds per packet (median of 5 runs). docs/safety.md ("Signing")
quotes the figures.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import timeit
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.io.storage import StateDir
from companion.mavlink.signing import Signing, timestamp_of

KEY = bytes(range(1, 33))
WALL_S = 1_797_000_000.0


def _per_packet_us(fn: object, packets: int) -> float:
    return statistics.median(timeit.timeit(fn, number=packets) / packets * 1e6 for _ in range(5))  # type: ignore[arg-type]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--packets", type=int, default=100_000)
    args = parser.parse_args()
    n = args.packets
    with tempfile.TemporaryDirectory() as tmp:
        signing = Signing(KEY, Path(tmp) / "key", StateDir(tmp), WALL_S)
        sender = mavlink.MAVLink(None, 255, 190)
        sender.signing.secret_key, sender.signing.sign_outgoing = KEY, True
        sender.signing.timestamp = timestamp_of(WALL_S)
        arm = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        good = iter([bytes(arm.pack(sender)) for _ in range(5 * n)])
        unsigned = bytes(arm.pack(mavlink.MAVLink(None, 255, 190)))
        forged = bytes(arm.pack(sender))[:-6] + bytes(6)
        msg_id = mavlink.MAVLINK_MSG_ID_COMMAND_LONG
        ours = mavlink.MAVLink(None, 1, 1)
        ours.signing = signing.outgoing
        plain = mavlink.MAVLink(None, 1, 1)
        heartbeat = mavlink.MAVLink_heartbeat_message(10, 3, 0, 0, 0, 3)
        figures = {
            "admit_good_signature_us": _per_packet_us(lambda: signing.admit(next(good), msg_id, False), n),
            "admit_unsigned_us": _per_packet_us(lambda: signing.admit(unsigned, msg_id, False), n),
            "admit_bad_signature_us": _per_packet_us(lambda: signing.admit(forged, msg_id, False), n),
            "pack_heartbeat_signed_us": _per_packet_us(lambda: heartbeat.pack(ours), n),
            "pack_heartbeat_unsigned_us": _per_packet_us(lambda: heartbeat.pack(plain), n),
        }
    print(json.dumps({k: round(v, 2) for k, v in figures.items()}, indent=1))


if __name__ == "__main__":
    main()
