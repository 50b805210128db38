"""A fast path for pymavlink's parser on the base link: whole, valid MAVLink 2 frames decoded in one go.

pymavlink's generated parser looks at every frame byte by byte in Python and computes the X.25
CRC a byte at a time; on the base link (a 20-25 Hz motor command one way, a 10 Hz status the
other, every 50 ms of the rover's life) that was a third of the lockstep simulator's time. This
module keeps pymavlink as the codec and adds a shortcut in front of it: ``fast_parser(dialect)``
returns a subclass of the dialect's ``MAVLink`` whose ``parse_buffer`` decodes a run of complete,
unsigned MAVLink 2 frames of known messages without strings directly (header with
``struct``, the CRC with ``binascii.crc_hqx`` on bit-reversed bytes, which is the same
CRC-16/MCRF4XX, payload with the message's own unpacker), and hands everything else (a partial
frame, bytes between frames, a bad CRC, MAVLink 1, a signed frame, an unknown id) to pymavlink's
own parser, so errors are found and reported exactly as before. ``fast_pack`` is the same for the
other direction: the bytes ``msg.pack(mav)`` gives, without its byte-at-a-time CRC.
``tests/test_fastparse.py`` checks that both give the same messages and the same BAD_DATA for
valid, mutated and random input, and the same frames when packing.
"""

from __future__ import annotations

import binascii
import operator
import struct
from collections.abc import Callable
from types import ModuleType
from typing import Any

__all__ = ["fast_pack", "fast_parser", "x25_crc"]

_crc_hqx = binascii.crc_hqx
_REV = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))
_HEADER = struct.Struct("<BBBBBBBHB")
_MAGIC_V2 = 0xFD
_HEADER_LEN = 10
_CRC_LEN = 2


def _reflect16(value: int) -> int:
    return (_REV[value & 0xFF] << 8) | _REV[value >> 8]


def x25_crc(data: bytes, crc: int = 0xFFFF) -> int:
    """MAVLink's X.25 CRC (CRC-16/MCRF4XX), computed by the C CRC-CCITT of ``binascii`` on the
    bit-reversed bytes: a reflected CRC is the reflection of the plain one of the reflected input."""
    return _reflect16(binascii.crc_hqx(data.translate(_REV), _reflect16(crc)))


_Decoding = tuple[Any, struct.Struct, int, list[int] | None, bytes, list[tuple[int, int]] | None]


def _simple_types(dialect: ModuleType) -> dict[int, _Decoding]:
    """Message classes the fast path may decode: numbers and arrays of numbers, no strings.

    Each with what decoding needs: (class, unpacker, payload size, the wire-to-argument order or
    None when it is the identity, the bit-reversed CRC_EXTRA byte, and for a message with arrays
    each argument's (first value, count) in the unpacked tuple, else None). Arrays become lists,
    as pymavlink's decoder makes them."""
    out = {}
    for msg_id, cls in dialect.mavlink_map.items():
        if "char" in cls.fieldtypes or "s" in cls.unpacker.format:
            continue
        order = [cls.orders[k] for k in range(len(cls.orders))]
        slices = None
        if any(n != 1 for n in cls.lengths):
            slices = [(sum(cls.lengths[:wire]), cls.lengths[wire]) for wire in order]
        out[msg_id] = (cls, cls.unpacker, cls.unpacker.size, None if order == list(range(len(order))) else order,
                       bytes((_REV[cls.crc_extra],)), slices)
    return out


def fast_parser(dialect: ModuleType) -> type:
    """A subclass of ``dialect.MAVLink`` with the fast ``parse_buffer`` (see the module docstring)."""
    simple = _simple_types(dialect)
    header_type = dialect.MAVLink_header

    class FastMAVLink(dialect.MAVLink):  # type: ignore[misc, name-defined]
        def parse_buffer(self, s: bytes) -> list[Any] | None:
            if not s:
                if self.buf_len() == 0:  # nothing new, nothing pending: what pymavlink's parser does then
                    self.have_prefix_error = False
                    if self.buf_index != 0:
                        self.buf = bytearray()
                        self.buf_index = 0
                    return None
                return super().parse_buffer(s)
            if self.buf_len() > 0:  # a frame already begun: pymavlink's parser finishes it
                return super().parse_buffer(s)
            data = s if type(s) is bytes else bytes(s)
            out: list[Any] = []
            i = 0
            n = len(data)
            rev = None  # the bit-reversed bytes for the CRC, made once per call when a frame is complete
            while n - i >= _HEADER_LEN + _CRC_LEN and data[i] == _MAGIC_V2:
                magic, mlen, incompat, compat, seq, src_sys, src_comp, id_low, id_high = _HEADER.unpack_from(data, i)
                end = i + _HEADER_LEN + mlen + _CRC_LEN
                msg_id = id_low | (id_high << 16)
                info = simple.get(msg_id)
                if incompat != 0 or end > n or info is None:
                    break
                cls, unpacker, size, order, rev_extra, slices = info
                crc = data[end - 2] | (data[end - 1] << 8)
                if rev is None:
                    rev = data.translate(_REV)
                if _crc_hqx(rev_extra, _crc_hqx(rev[i + 1:end - 2], 0xFFFF)) != _reflect16(crc):
                    break
                if mlen >= size:
                    t = unpacker.unpack_from(data, i + _HEADER_LEN)
                else:
                    t = unpacker.unpack(data[i + _HEADER_LEN:end - 2] + b"\0" * (size - mlen))
                if slices is not None:
                    m = cls(*[t[k] if count == 1 else list(t[k:k + count]) for k, count in slices])
                else:
                    m = cls(*t) if order is None else cls(*[t[k] for k in order])
                msgbuf = bytearray(data[i:end])
                m._signed = False
                m._msgbuf = msgbuf
                m._payload = msgbuf[6:-2]
                m._crc = crc
                m._header = header_type(msg_id, incompat, compat, mlen, seq, src_sys, src_comp)
                self._count_received(m, seq, src_sys, src_comp)
                out.append(m)
                i = end
            if i < n:
                rest = super().parse_buffer(data[i:])
                if rest:
                    out.extend(rest)
            return out or None

        def _count_received(self, m: Any, seq: int, src_sys: int, src_comp: int) -> None:
            """What pymavlink's ``parse_char`` keeps per decoded frame: counters, the next expected
            length, the prefix-error flag, the callback."""
            self.total_bytes_received += len(m._msgbuf)
            self.total_packets_received += 1
            self.have_prefix_error = False
            self.expected_length = _HEADER_LEN + _CRC_LEN
            if self.callback is not None and self.callback_args is not None and self.callback_kwargs is not None:
                self.callback(m, *self.callback_args, **self.callback_kwargs)

    FastMAVLink.__name__ = f"Fast{dialect.MAVLink.__name__}"
    return FastMAVLink


def fast_pack(mav: Any, msg: Any) -> bytes:
    """``msg.pack(mav)``: the same MAVLink 2 frame (trailing zeros of the payload stripped, seq and
    addresses from ``mav``), for an unsigned link; a signing link goes through pymavlink."""
    cls = type(msg)
    how = _PACKING.get(cls)
    if how is None:
        how = _PACKING[cls] = _packing(cls)
    if mav.signing.sign_outgoing or not how:
        return bytes(msg.pack(mav))
    packer, fields, msg_id, extra = how
    payload = packer.pack(*fields(msg))
    plen = len(payload)
    while plen > 1 and payload[plen - 1] == 0:
        plen -= 1
    header = _HEADER.pack(_MAGIC_V2, plen, 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, msg_id & 0xFFFF,
                          msg_id >> 16)
    body = header[1:] + payload[:plen]
    crc = x25_crc(body + extra)
    return header[:1] + body + bytes((crc & 0xFF, crc >> 8))


_Packing = tuple[struct.Struct, Callable[[Any], tuple[Any, ...]], int, bytes]
_PACKING: dict[type, _Packing | tuple[()]] = {}


def _packing(cls: type) -> _Packing | tuple[()]:
    """What ``fast_pack`` needs of a message class (packer, the fields' values in wire order, arrays
    flattened, id, CRC_EXTRA byte), or () for one it leaves to pymavlink (strings)."""
    if "char" in cls.fieldtypes or "s" in cls.unpacker.format:
        return ()
    names = list(cls.ordered_fieldnames)
    lengths = list(cls.lengths)  # per wire-ordered field
    if any(n != 1 for n in lengths):

        def fields(msg: Any) -> tuple[Any, ...]:  # value[k] for each k: a short array fails as pymavlink's pack
            out: list[Any] = []
            for name, count in zip(names, lengths, strict=True):
                value = getattr(msg, name)
                if count == 1:
                    out.append(value)
                else:
                    out.extend(value[k] for k in range(count))
            return tuple(out)
    elif len(names) > 1:
        fields = operator.attrgetter(*names)
    else:  # attrgetter of one name gives the value, not a tuple (and of none, an error)

        def fields(msg: Any) -> tuple[Any, ...]:
            return tuple(getattr(msg, name) for name in names)
    return cls.unpacker, fields, cls.id, bytes((cls.crc_extra,))
