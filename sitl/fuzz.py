"""Bad input for a MAVLink receive path: random bytes, mutated valid frames, and well-framed garbage.

Owns the frames a hostile or broken radio could deliver, made from a seed so that a run can be
repeated. ``FrameFuzzer.frames(n)`` yields ``(kind, bytes)`` pairs of these kinds:

* ``random``: 1-300 random bytes (magic bytes included by chance, so torn headers too);
* ``bitflip``: a valid frame (from ``templates``) with 1-8 distinct bits flipped (the CRC finds
  every change of up to 3 bits; one of 65536 larger ones passes, and is then checked as below);
* ``truncate``: a valid frame cut short (the next frame's bytes land in its place);
* ``length``: a valid frame whose length byte is changed, its CRC left or made valid again (from
  ``crc_templates`` only: a shortened payload reads as zeros, and a request whose tail is cut off
  can still be a well-formed one, e.g. a parameter write);
* ``garbage``: a frame with a valid CRC (the message's own CRC_EXTRA) around a random payload of
  a random length, for every message id in ``msg_ids``, MAVLink 2 and (ids below 256) 1, from a
  random source, signed flag and unknown incompat flags now and then;
* ``extreme``: a frame with a valid CRC whose fields are all extreme values: NaN, +/-inf, +/-3.4e38
  for floats, the ends of the range for integers, random bytes for strings and arrays, addressed
  to ``target`` half the time (so it reaches the handlers behind the addressing check); fields
  named in ``pools`` take one of the values given there three times in four (command ids the
  vehicle handles, mission types, frames, parameter names), so the handlers behind the first
  dispatch see them too.

The fuzzer leaves out what a correct vehicle must obey, since obeying it is no fault:
``excluded`` counts the frames it dropped because, decoded, they were a well-formed request to
change the mission, mode, arming or parameters (``obeyed_request``: for a ground station a clear,
an upload of count 0, a flight termination, a mode, a go-to); the few the seed draws (about 0.7 %,
nearly all extreme frames) are replaced by the next frame.
"""

from __future__ import annotations

import math
import random
import re
import struct
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping, Sequence
from types import ModuleType
from typing import Any

from companion.mavlink.fastparse import x25_crc

__all__ = ["KINDS", "FrameFuzzer", "frame_v1", "frame_v2"]

KINDS = ("random", "bitflip", "truncate", "length", "garbage", "extreme")
FLOAT_EXTREMES = (math.nan, math.inf, -math.inf, 3.4028234663852886e38, -3.4028234663852886e38)
_INT_RANGES = {"b": (-(2**7), 2**7 - 1), "B": (0, 2**8 - 1), "h": (-(2**15), 2**15 - 1), "H": (0, 2**16 - 1),
               "i": (-(2**31), 2**31 - 1), "I": (0, 2**32 - 1), "q": (-(2**63), 2**63 - 1), "Q": (0, 2**64 - 1)}
_FORMAT_ITEM = re.compile(r"(\d*)([a-zA-Z])")
_MAGIC_V1 = 0xFE
_MAGIC_V2 = 0xFD


def frame_v2(msg_id: int, payload: bytes, crc_extra: int, *, seq: int = 0, src: tuple[int, int] = (255, 190),
             incompat: int = 0, compat: int = 0, signature: bytes = b"") -> bytes:
    """One MAVLink 2 frame with a valid CRC around ``payload`` (any length up to 255)."""
    header = bytes((len(payload), incompat, compat, seq & 0xFF, src[0], src[1],
                    msg_id & 0xFF, (msg_id >> 8) & 0xFF, msg_id >> 16))
    crc = x25_crc(header + payload + bytes((crc_extra,)))
    return bytes((_MAGIC_V2,)) + header + payload + struct.pack("<H", crc) + signature


def frame_v1(msg_id: int, payload: bytes, crc_extra: int, *, seq: int = 0, src: tuple[int, int] = (255, 190)) -> bytes:
    """One MAVLink 1 frame with a valid CRC around ``payload`` (ids below 256)."""
    header = bytes((len(payload), seq & 0xFF, src[0], src[1], msg_id))
    crc = x25_crc(header + payload + bytes((crc_extra,)))
    return bytes((_MAGIC_V1,)) + header + payload + struct.pack("<H", crc)


def _fields(cls: Any) -> list[tuple[str, int, str]]:
    """(ordered field name, count, struct code) of a message class, in wire order."""
    items = _FORMAT_ITEM.findall(cls.unpacker.format.lstrip("<"))
    return [(name, int(count or 1), code) for name, (count, code) in zip(cls.ordered_fieldnames, items, strict=True)]


class FrameFuzzer:
    """Seeded bad frames for one receive path (see the module docstring).

    :param dialect: the pymavlink dialect module the receiver decodes with.
    :param msg_ids: the message ids the receiver handles (garbage and extreme frames use them).
    :param templates: valid frames to mutate (bit flips, truncation, length changes).
    :param target: (system, component) of the receiver, the address of half the extreme frames.
    :param src: the source (system, component) of extreme frames; garbage ones come from anywhere.
    :param obeyed_request: a predicate on a decoded message: True for one the receiver must obey;
        such frames are left out and counted in ``excluded``.
    :param crc_templates: the templates whose length changes get a valid CRC (default: all).
    :param pools: field name -> values an extreme frame's field takes three times in four.
    """

    def __init__(self, dialect: ModuleType, msg_ids: Iterable[int], templates: Iterable[bytes], *, seed: int,
                 target: tuple[int, int], src: tuple[int, int] = (255, 190),
                 obeyed_request: Any = None, weights: dict[str, float] | None = None,
                 crc_templates: Iterable[bytes] | None = None,
                 pools: Mapping[str, Sequence[Any]] | None = None) -> None:
        self.rng = random.Random(seed)
        self.classes = {i: dialect.mavlink_map[i] for i in sorted(set(msg_ids))}
        self._items = list(self.classes.items())
        self.templates = [bytes(t) for t in templates]
        self.crc_templates = [bytes(t) for t in crc_templates] if crc_templates is not None else self.templates
        self.pools = dict(pools or {})
        if not self.templates or not self.crc_templates or not self.classes:
            raise ValueError("the fuzzer needs message ids and valid template frames")
        self.target = target
        self.src = src
        self.obeyed_request = obeyed_request
        self._check = dialect.MAVLink(None)  # decodes each candidate for the obeyed-request predicate
        self._check.robust_parsing = True
        w = weights or {"random": 1, "bitflip": 2, "truncate": 1, "length": 1, "garbage": 3, "extreme": 3}
        self._kinds = [k for k in KINDS if w.get(k, 0) > 0]
        self._weights = [w[k] for k in self._kinds]
        self._seq = 0
        self.counts: Counter[str] = Counter()
        self.ids: Counter[int] = Counter()  # message ids of the garbage and extreme frames sent
        self.excluded = 0
        self._last_id = -1

    def frames(self, n: int) -> Iterator[tuple[str, bytes]]:
        """``n`` frames, each ``(kind, bytes)``."""
        made = 0
        while made < n:
            kind = self.rng.choices(self._kinds, self._weights)[0]
            data = getattr(self, f"_{kind}")()
            if self.obeyed_request is not None and kind != "random" and self._obeyed(data):
                self.excluded += 1
                continue
            self.counts[kind] += 1
            if kind in ("garbage", "extreme"):
                self.ids[self._last_id] += 1
            made += 1
            yield kind, data

    def _obeyed(self, data: bytes) -> bool:
        if not self._whole_valid_frame(data):  # the cheap test first: most frames fail it
            return False
        msgs = self._check.parse_buffer(data) or []
        self._check.buf, self._check.buf_index = bytearray(), 0  # each candidate on its own
        return any(m.get_type() != "BAD_DATA" and self.obeyed_request(m) for m in msgs)

    def _whole_valid_frame(self, data: bytes) -> bool:
        """One frame with a valid CRC for a known id (what the receiver decodes, BAD_DATA aside)."""
        if len(data) < (8 if data[:1] == bytes((_MAGIC_V1,)) else 12) or data[0] not in (_MAGIC_V1, _MAGIC_V2):
            return False
        if data[0] == _MAGIC_V1:
            end, msg_id = 6 + data[1], data[5]
        else:
            end, msg_id = 10 + data[1], data[7] | data[8] << 8 | data[9] << 16
        cls = self.classes.get(msg_id)
        if cls is None or len(data) < end + 2:
            return False
        return x25_crc(data[1:end] + bytes((cls.crc_extra,))) == data[end] | data[end + 1] << 8

    # ----- the kinds ------------------------------------------------------------------------
    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFF
        return self._seq

    def _random(self) -> bytes:
        return self.rng.randbytes(self.rng.randint(1, 300))

    def _template(self) -> bytearray:
        return bytearray(self.rng.choice(self.templates))

    def _bitflip(self) -> bytes:
        data = self._template()
        for bit in self.rng.sample(range(8 * len(data)), self.rng.randint(1, 8)):  # distinct: none undone
            data[bit // 8] ^= 1 << (bit % 8)
        return bytes(data)

    def _truncate(self) -> bytes:
        data = self._template()
        return bytes(data[: self.rng.randrange(1, len(data))])

    def _length(self) -> bytes:
        data = bytearray(self.rng.choice(self.crc_templates))
        if data[0] != _MAGIC_V2:
            data[1] = self.rng.randrange(256)
            return bytes(data)
        msg_id = data[7] | data[8] << 8 | data[9] << 16
        payload = bytes(data[10:-2])
        new_len = self.rng.randrange(256)
        payload = (payload + self.rng.randbytes(max(0, new_len - len(payload))))[:new_len]
        if self.rng.random() < 0.5 or msg_id not in self.classes:
            data[1] = new_len
            return bytes(data[:10]) + payload + bytes(data[-2:])  # the old CRC: bad
        cls = self.classes[msg_id]
        return frame_v2(msg_id, payload, cls.crc_extra, seq=data[4], src=(data[5], data[6]))

    def _garbage(self) -> bytes:
        msg_id, cls = self.rng.choice(self._items)
        self._last_id = msg_id
        size = cls.unpacker.size
        payload = self.rng.randbytes(self.rng.choice((self.rng.randint(0, size), size, self.rng.randint(0, 255))))
        src = (self.rng.randrange(256), self.rng.randrange(256))
        if msg_id < 256 and self.rng.random() < 0.2:
            return frame_v1(msg_id, payload[:255], cls.crc_extra, seq=self._next_seq(), src=src)
        roll = self.rng.random()
        incompat = 0x01 if roll < 0.05 else self.rng.randrange(2, 256) if roll < 0.1 else 0
        signature = self.rng.randbytes(13) if incompat & 0x01 else b""
        return frame_v2(msg_id, payload, cls.crc_extra, seq=self._next_seq(), src=src, incompat=incompat,
                        signature=signature)

    def _extreme(self) -> bytes:
        msg_id, cls = self.rng.choice(self._items)
        self._last_id = msg_id
        ours = self.rng.random() < 0.5
        values: list[Any] = []
        for name, count, code in _fields(cls):
            pool = self.pools.get(name)
            if pool and (count == 1 or code == "s") and self.rng.random() < 0.75:
                values.append(self.rng.choice(pool))
                continue
            if code == "s":
                values.append(self.rng.randbytes(count))
                continue
            for _ in range(count):
                if ours and name == "target_system":
                    values.append(self.rng.choice((0, self.target[0])))
                elif ours and name == "target_component":
                    values.append(self.rng.choice((0, self.target[1])))
                elif code in "fd":
                    values.append(self.rng.choice(FLOAT_EXTREMES))
                elif code in "c":
                    values.append(self.rng.randbytes(1))
                else:
                    low, high = _INT_RANGES[code]
                    values.append(self.rng.choice((low, high, self.rng.randint(low, high))))
        payload = cls.unpacker.pack(*values)
        return frame_v2(msg_id, payload, cls.crc_extra, seq=self._next_seq(), src=self.src)
