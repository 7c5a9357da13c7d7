"""The clinic's byte stream to a device (``firmware_sim/fg_update.h``): an update image in frames.

A frame is ``0xA5 | type | len (u16 LE) | payload | CRC-32 (IEEE) of type, len and payload``; the types are
BEGIN (payload: the image length, u32), DATA (offset u32 + up to 252 bytes), END and CONFIRM. The device
takes DATA only at the offset it expects next, so a sender resumes after a lost, corrupted or overrun frame
by sending again from that offset (:func:`stream` can insert such faults to show it)."""

from __future__ import annotations

import struct
import zlib
from typing import Iterable

SYNC = 0xA5
BEGIN, DATA, END, CONFIRM = 1, 2, 3, 4
MAX_PAYLOAD = 256
CHUNK = MAX_PAYLOAD - 4


def frame(kind: int, payload: bytes = b"") -> bytes:
    """One frame of ``kind`` with ``payload`` (at most 256 bytes)."""
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"a frame carries at most {MAX_PAYLOAD} bytes, got {len(payload)}")
    body = struct.pack("<BH", kind, len(payload)) + payload
    return bytes([SYNC]) + body + struct.pack("<I", zlib.crc32(body))


def data_frames(image: bytes, chunk: int = CHUNK, start: int = 0) -> Iterable[bytes]:
    """The DATA frames of ``image`` from offset ``start``."""
    for off in range(start, len(image), chunk):
        yield frame(DATA, struct.pack("<I", off) + image[off : off + chunk])


def stream(image: bytes, chunk: int = CHUNK, corrupt: Iterable[int] = (), repeat: Iterable[int] = (),
           confirm: bool = True) -> bytes:
    """BEGIN, the DATA frames, END (and CONFIRM): the bytes a sender writes. ``corrupt``: indices of DATA frames
    sent once with a flipped payload byte (the device drops them on their CRC) and then again, the stream
    resuming from there; ``repeat``: indices of DATA frames sent twice (the device ignores the repeat)."""
    bad, again = set(corrupt), set(repeat)
    out = [frame(BEGIN, struct.pack("<I", len(image)))]
    for k, f in enumerate(data_frames(image, chunk)):
        if k in bad:
            broken = bytearray(f)
            broken[8] ^= 0x40  # a payload byte: the CRC no longer matches
            out.append(bytes(broken))
        out.append(f)
        if k in again:
            out.append(f)
    out.append(frame(END))
    if confirm:
        out.append(frame(CONFIRM))
    return b"".join(out)
