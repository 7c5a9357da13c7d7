"""The clinic's byte stream (forestgen.update.transport): frames carry their CRC-32 over type, length and
payload; a corrupted frame is sent again and a repeated one twice; the DATA frames cover the image once."""

from __future__ import annotations

import struct
import zlib

import pytest

from forestgen.update import transport as t


def _frames(data: bytes) -> list[tuple[int, bytes, bool]]:
    out, k = [], 0
    while k < len(data):
        assert data[k] == t.SYNC
        kind, n = struct.unpack_from("<BH", data, k + 1)
        payload = data[k + 4 : k + 4 + n]
        crc = struct.unpack_from("<I", data, k + 4 + n)[0]
        out.append((kind, payload, crc == zlib.crc32(data[k + 1 : k + 4 + n])))
        k += 8 + n
    return out


def test_stream_frames_the_image_with_resends():
    image = bytes(range(256)) * 5
    frames = _frames(t.stream(image, corrupt=[1], repeat=[2]))
    kinds = [k for k, _, _ in frames]
    assert kinds[0] == t.BEGIN and kinds[-2:] == [t.END, t.CONFIRM]
    assert struct.unpack("<I", frames[0][1])[0] == len(image)
    good = [(struct.unpack_from("<I", p)[0], p[4:]) for k, p, ok in frames if k == t.DATA and ok]
    assert [ok for k, _, ok in frames if k == t.DATA].count(False) == 1  # the corrupted one
    assert b"".join(dict(good)[off] for off in sorted(dict(good))) == image  # resent and deduplicated
    assert len(good) == len(dict(good)) + 1  # the repeat


def test_a_frame_carries_at_most_256_bytes():
    with pytest.raises(ValueError, match="at most 256"):
        t.frame(t.DATA, bytes(257))
