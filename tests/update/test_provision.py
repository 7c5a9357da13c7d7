"""Provisioning records (docs/trust.md): forestgen provision writes a unit's record (0600, never over
another), fg_provision_read and its Python mirror accept it and refuse every damaged one alike, and a unit
without a valid record names no device: every update is refused."""

from __future__ import annotations

import stat
import zlib

import pytest

from forestgen.cli import main
from forestgen.core.errors import ExportError
from forestgen.update.abslots import c_provision_read
from forestgen.update.provision import Provision, load_record, parse_device_id, read_record
from forestgen.update.wireformat import PROVISION, BlobError, Status


def _py(data: bytes) -> tuple[Status, bytes | None, int, bytes | None]:
    try:
        u = read_record(data)
    except BlobError as exc:
        return exc.status, None, 0, None
    return Status.OK, u.device_id, u.device_class, u.board_key


def _with(record: bytes, name: str, value: bytes, crc: bool = True) -> bytes:
    b = bytearray(record)
    at = PROVISION.offset(name)
    b[at : at + len(value)] = value
    if crc:
        b[-4:] = zlib.crc32(bytes(b[:-4])).to_bytes(4, "little")
    return bytes(b)


def test_c_and_python_read_the_same_records_and_refuse_the_same_damage():
    unit = Provision.new(device_class=7)
    rec = unit.record()
    assert len(rec) == PROVISION.size == 96
    assert c_provision_read(rec) == _py(rec) == (Status.OK, unit.device_id, 7, unit.board_key)
    assert c_provision_read(rec + b"\0" * 32)[0] == Status.OK  # the area may be larger than the record
    damaged = {
        "empty": b"",
        "short": rec[:-1],
        "magic": _with(rec, "magic", b"FGPX"),
        "version": _with(rec, "version", (2).to_bytes(2, "little")),
        "size": _with(rec, "size", (95).to_bytes(2, "little")),
        "CRC": rec[:-1] + bytes([rec[-1] ^ 1]),
        "flags": _with(rec, "flags", (1).to_bytes(4, "little")),
        "reserved": _with(rec, "reserved", b"\x01"),
        "zero device id": _with(rec, "device_id", bytes(16)),
        "a bit of the key, CRC not made again": _with(rec, "board_key", bytes([rec[32] ^ 1]), crc=False),
        "erased (an unprogrammed OTP block)": b"\xff" * 96,
    }
    for name, data in damaged.items():
        c, py = c_provision_read(data), _py(data)
        assert c[0] == py[0] == Status.PROVISION and c[1] is None and c[3] is None, name


def test_provision_writes_a_private_record_once_and_prints_the_id(tmp_path, capsys):
    assert main(["provision", "--out", str(tmp_path / "unit"), "--device-class", "3"]) == 0
    path = tmp_path / "unit.fgpr"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    unit = load_record(path)
    out = capsys.readouterr().out
    assert f"device id {unit.device_id.hex()}, device class 3" in out and unit.device_class == 3
    before = path.read_bytes()
    assert main(["provision", "--out", str(tmp_path / "unit")]) == 2  # never over another unit's record
    assert "refusing to overwrite" in capsys.readouterr().err and path.read_bytes() == before
    assert main(["provision", "--out", str(tmp_path / "u2"), "--device-id", "ab" * 16]) == 0
    assert load_record(tmp_path / "u2.fgpr").device_id == bytes.fromhex("ab" * 16)
    assert load_record(tmp_path / "u2.fgpr").board_key != unit.board_key  # a fresh key each unit
    with pytest.raises(ExportError, match="32 hex digits"):
        parse_device_id("ab" * 15)
    (tmp_path / "bad.fgpr").write_bytes(b"\xff" * 96)
    with pytest.raises(ExportError, match="PROVISION"):
        load_record(tmp_path / "bad.fgpr")
