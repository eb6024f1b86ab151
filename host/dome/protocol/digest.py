"""The sequence digest that GET_SEQ_DIGEST answers: CRC-16 of a sequence's configuration and frames, laid out as the
controller lays them out (protocol/PROTOCOL.md, section 8), so one round trip checks a whole load."""
from __future__ import annotations

import struct

from .codec import crc16
from .messages import ENUMS


def digest_bytes(*, seq_id: int, trigger: str, pacing: str, focus_lead_ms: int, release_ms: int, interval_ms: int,
                 frames: list[tuple[int, int, int, int]]) -> bytes:
    """The bytes the digest covers: the configuration as SEQ_CONFIG carries it, then every frame as SEQ_FRAME does
    without its index. frames: (lamp, pulse_us, xsync_timeout_ms, confirm_us) per frame, in order."""
    out = struct.pack("<HBBBHHH", seq_id, len(frames), ENUMS["trigger"][trigger], ENUMS["pacing"][pacing],
                      focus_lead_ms, release_ms, interval_ms)
    return out + b"".join(struct.pack("<BHHH", *f) for f in frames)


def sequence_digest(**config) -> int:
    """CRC-16/CCITT-FALSE of digest_bytes(**config): what the controller answers for the same sequence loaded."""
    return crc16(digest_bytes(**config))
