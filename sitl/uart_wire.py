"""What a UART set to one baud reads of bytes sent at another: the simulated receiver's serial line.

This module owns one function, ``misread``: the bytes a receiving UART at ``rx_baud`` delivers when the
other end sends ``data`` at ``tx_baud`` (8N1 both), and how many of them had a framing error. Used by
``sitl.gps.GpsReceiver`` in both directions while the companion's port and the receiver disagree.

The model is the standard asynchronous receiver (the 16550's, and that of the u-blox and the Pi's
PL011, which all sample this way):

* the sender's line idles high (mark); each byte is a start bit (low), eight data bits, least
  significant first, and a stop bit (high), each ``1/tx_baud`` long, the bytes of one burst back to
  back (what a transmitter with a full FIFO sends);
* the receiver looks at the line 16 times per bit of its own baud; a high-to-low change seen there
  is a start bit's edge; it checks the start bit half a bit later (high again: a glitch, ignored),
  then samples each data bit and the stop bit in the middle of its own bit times (1.5 ... 9.5 bits
  after the edge); a low stop bit is a framing error; after it the receiver waits for the next edge
  (after a framing error, the line must go high first);
* what it reads is the sampled data bits, framing error or not: Linux hands a byte with a framing
  error to the reader as it was sampled when input parity checking (INPCK) is off, as pyserial sets
  it for no parity, and a break (a whole frame low) as 0x00, which is the same byte.

Each burst (one call) starts with the line idle and the receiver waiting; the phase of the receiver's
sampling clock (up to 1/16 of its bit) against the sender's first edge is drawn from ``rng``, so a seed
gives the same bytes. Between the standard bauds (ratios 1.5, 2, 3, 4, 12, 24, ...) the samples rarely
fall near a sent bit's edge, so the bytes read hardly depend on that phase: the same garbage for every
seed, mostly. At equal bauds every byte is read as sent. Not modelled: the two clocks' small error (a
few per mille: bytes at equal nominal bauds still read right), noise on the wire.
"""

from __future__ import annotations

import bisect
import random
from dataclasses import dataclass

__all__ = ["Misread", "misread"]

OVERSAMPLE = 16  # samples per bit of the receiver's own baud
BITS_PER_FRAME = 10  # 8N1: start, 8 data, stop


@dataclass(frozen=True, slots=True)
class Misread:
    data: bytes
    """The bytes the receiving UART delivered."""
    framing_errors: int
    """Of those, how many had a low stop bit."""


def _line_bits(data: bytes) -> list[int]:
    bits: list[int] = []
    for byte in data:
        bits.append(0)
        bits.extend((byte >> i) & 1 for i in range(8))
        bits.append(1)
    return bits


def misread(data: bytes, tx_baud: int, rx_baud: int, rng: random.Random) -> Misread:
    """``data`` sent at ``tx_baud`` as a UART at ``rx_baud`` reads it (the module docstring says how)."""
    if not (tx_baud > 0 and rx_baud > 0):
        raise ValueError(f"bauds must be positive: {tx_baud}, {rx_baud}")
    if tx_baud == rx_baud or not data:
        return Misread(bytes(data), 0)
    bits = _line_bits(data)
    n = len(bits)
    lows = [k for k, b in enumerate(bits) if b == 0]
    highs = [k for k, b in enumerate(bits) if b == 1]
    tx_bit_s = 1.0 / tx_baud
    rx_bit_s = 1.0 / rx_baud
    tick_s = rx_bit_s / OVERSAMPLE
    end_s = n * tx_bit_s

    def level(t_s: float) -> int:
        k = int(t_s / tx_bit_s)
        return bits[k] if k < n else 1  # idle after the burst

    def first_tick_at_or_after(t_s: float, origin_s: float) -> float:
        k = -(-(t_s - origin_s) // tick_s)  # ceil
        return origin_s + max(0.0, k) * tick_s

    def next_sample_with(level_wanted: int, from_s: float, origin_s: float) -> float | None:
        """The first sampling tick at or after ``from_s`` that sees the line at ``level_wanted``."""
        runs = lows if level_wanted == 0 else highs
        t_s = from_s
        while True:
            if level(t_s) == level_wanted:
                return t_s
            k = int(t_s / tx_bit_s)
            if k >= n:
                return t_s if level_wanted == 1 else None
            i = bisect.bisect_right(runs, k)
            if i == len(runs):
                if level_wanted == 1:  # high from the end of the burst on
                    return first_tick_at_or_after(end_s, origin_s)
                return None
            t_s = first_tick_at_or_after(runs[i] * tx_bit_s, origin_s)

    origin_s = rng.random() * tick_s  # the phase of the receiver's sampling clock against the first edge
    out = bytearray()
    framing_errors = 0
    t_s = origin_s  # the line was idle (high) before: the first low sample is an edge
    while True:
        edge_s = next_sample_with(0, t_s, origin_s)
        if edge_s is None:
            break
        mid_start_s = edge_s + rx_bit_s / 2.0
        if level(mid_start_s) == 1:  # a glitch shorter than half a bit: not a start bit
            t_s = mid_start_s + tick_s
            continue
        value = 0
        for i in range(8):
            value |= level(edge_s + (1.5 + i) * rx_bit_s) << i
        stop_s = edge_s + 9.5 * rx_bit_s
        out.append(value)
        if level(stop_s) == 0:
            framing_errors += 1
            high_s = next_sample_with(1, stop_s + tick_s, origin_s)
            if high_s is None or high_s >= end_s:
                break
            t_s = high_s + tick_s
        else:
            t_s = stop_s + tick_s
        if t_s >= end_s:
            break
    return Misread(bytes(out), framing_errors)
