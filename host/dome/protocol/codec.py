"""Frame codec for the host link: [seq][id][payload][CRC-16/CCITT-FALSE LE], COBS-encoded, 0x00-delimited.

See protocol/PROTOCOL.md. The firmware's C implementation (firmware/core/frame.c) must agree byte for byte;
both are checked against protocol/vectors/.
"""
from __future__ import annotations

import binascii
from dataclasses import dataclass, field

from cobs import cobs

from . import messages

HEADER = 2
CRC = 2
MAX_FRAME = HEADER + messages.PROTOCOL["max_payload"] + CRC
MAX_WIRE = MAX_FRAME + MAX_FRAME // 254 + 1 + 1  # COBS overhead and the delimiter


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF; binascii.crc_hqx is exactly that with init 0xFFFF."""
    return binascii.crc_hqx(data, 0xFFFF)


@dataclass
class Frame:
    """A decoded frame with a good CRC. `fields` is None when the id is not in the table or the length is wrong."""

    seq: int
    msg_id: int
    payload: bytes
    name: str | None = None
    fields: dict[str, int] | None = None
    error: str | None = None  # "UNKNOWN_MSG" or "BAD_LENGTH" when fields could not be decoded

    @property
    def is_event(self) -> bool:
        return self.msg_id >= 0x80


@dataclass
class FrameError:
    """A frame the receiver had to drop: BAD_FRAME (COBS, too short or too long) or BAD_CRC."""

    code: str
    wire: bytes = field(repr=False, default=b"")


def encode_raw(seq: int, msg_id: int, payload: bytes) -> bytes:
    if len(payload) > messages.PROTOCOL["max_payload"]:
        raise ValueError(f"payload of {len(payload)} bytes exceeds the maximum")
    body = bytes([seq & 0xFF, msg_id & 0xFF]) + payload
    crc = crc16(body)
    return cobs.encode(body + bytes([crc & 0xFF, crc >> 8])) + b"\x00"


def encode(seq: int, name: str, **values) -> bytes:
    """Wire bytes of message `name` with sequence number seq; fields are range-checked first."""
    spec = messages.spec(name)
    return encode_raw(seq, spec.id, messages.pack(spec, values))


def decode_one(chunk: bytes) -> Frame | FrameError:
    """Decode the bytes between two delimiters (without the 0x00)."""
    try:
        raw = cobs.decode(chunk)
    except cobs.DecodeError:
        return FrameError("BAD_FRAME", chunk)
    if not HEADER + CRC <= len(raw) <= MAX_FRAME:
        return FrameError("BAD_FRAME", chunk)
    if crc16(raw[:-2]) != raw[-2] | (raw[-1] << 8):
        return FrameError("BAD_CRC", chunk)
    frame = Frame(seq=raw[0], msg_id=raw[1], payload=bytes(raw[2:-2]))
    spec = messages.BY_ID.get(frame.msg_id)
    if spec is None:
        frame.error = "UNKNOWN_MSG"
        return frame
    frame.name = spec.name
    try:
        frame.fields = messages.unpack(spec, frame.payload)
    except ValueError:
        frame.error = "BAD_LENGTH"
    return frame


class StreamDecoder:
    """Splits a byte stream at 0x00 delimiters; resynchronises after garbage exactly as the firmware does."""

    def __init__(self):
        self._buf = bytearray()
        self._overflow = False

    def feed(self, data: bytes) -> list[Frame | FrameError]:
        out: list[Frame | FrameError] = []
        for b in data:
            if b != 0:
                if len(self._buf) < MAX_WIRE - 1:
                    self._buf.append(b)
                else:
                    self._overflow = True
                continue
            chunk, overflow = bytes(self._buf), self._overflow
            self._buf.clear()
            self._overflow = False
            if overflow:
                out.append(FrameError("BAD_FRAME", chunk))
            elif chunk:
                out.append(decode_one(chunk))
        return out
