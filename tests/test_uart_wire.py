"""The simulated serial line at a wrong baud (sitl.uart_wire): what a UART reads of bytes sent at another baud."""

from __future__ import annotations

import random

import pytest
from pyubx2 import GET, UBXMessage

from companion.io.ubx import GnssReader
from sitl.gps import format_gga
from sitl.uart_wire import misread

SEARCH_BAUDS = (9600, 115200, 4800, 19200, 38400, 57600, 230400, 460800)


def _receiver_bytes() -> bytes:
    gga = format_gga("120000.00", ("3824.37800", "11047.50800"), 1, 8, 0.9, 1400.0)
    pvt = UBXMessage("NAV", "NAV-PVT", GET, iTOW=1000, fixType=3, gnssFixOk=1, numSV=8, lat=38.4,
                     lon=-110.8).serialize()
    ack = UBXMessage("ACK", "ACK-ACK", GET, clsID=6, msgID=1).serialize()
    return (gga + pvt + ack) * 4


def test_a_byte_worked_by_hand_at_half_the_receivers_baud() -> None:
    # 0x55 at 4800 read at 9600: each sent bit is two read bits. Line, in read bits: start 00, then the data
    # 1 0 1 0 1 0 1 0 as 11 00 11 00 ..., stop 11. The first frame samples 0 11 00 11 0 (bits 1.5 .. 8.5):
    # LSB first 0x66, its stop (9.5) on a low: a framing error; the next edge at 12 gives 0 11 00 11 1: 0xE6.
    wire = misread(b"\x55", 4800, 9600, random.Random(0))
    assert wire.data == b"\x66\xe6" and wire.framing_errors == 1


def test_bauds_a_few_per_mille_apart_read_every_byte_as_sent() -> None:
    data = _receiver_bytes()
    for seed in range(5):
        assert misread(data, 9600, 9620, random.Random(seed)).data == data  # the sampler itself, 0.2 % apart
        assert misread(data, 115200, 115200, random.Random(seed)).data == data


def test_a_receiver_much_faster_than_the_sender_reads_zeros_with_framing_errors() -> None:
    # At 9600 read at 115200 every sent bit lasts 12 read bits: each low run holds a whole frame low.
    wire = misread(_receiver_bytes(), 9600, 115200, random.Random(1))
    assert wire.data and set(wire.data) == {0} and wire.framing_errors == len(wire.data)


@pytest.mark.parametrize("tx_baud", SEARCH_BAUDS)
def test_at_every_other_baud_nothing_valid_comes_through(tx_baud: int) -> None:
    data = _receiver_bytes()
    for rx_baud in SEARCH_BAUDS:
        if rx_baud == tx_baud:
            continue
        wire = misread(data, tx_baud, rx_baud, random.Random(7))
        reader = GnssReader()
        assert reader.feed(wire.data) == [] and reader.ubx_frames == 0 and reader.nmea.good_sentences == 0, rx_baud
        assert wire.framing_errors > 0 and wire.data != data
        assert misread(data, tx_baud, rx_baud, random.Random(7)) == wire  # the same seed, the same bytes

