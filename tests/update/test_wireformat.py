"""The byte layouts are declared once (forestgen.update.wireformat): every generated C block and the docs
listing equal their table, the C reader decodes every header field from the table's offset with the
table's size and sign, the C macros equal the table, and the status codes agree by value, name and count."""

from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest

from forestgen.core.cbuild import WARNING_FLAGS
from forestgen.core.paths import REPO_DIR, monocypher_dir, runtime_dir
from forestgen.update import wireformat as wf
from forestgen.update.abslots import load_lib


LAYOUTS = (wf.BLOB_HEADER, wf.PROVISION, wf.ROTATION, wf.COMMIT_RECORD, wf.KEYSET_RECORD, wf.OTP_FLOOR_ENTRY,
           wf.LATCH_RECORD, wf.CLINIC_COMMAND)


def test_every_generated_block_equals_its_table():
    assert wf.stale_blocks() == []
    assert set(wf.STATUS_MEANINGS) == set(wf.Status)


def test_a_changed_offset_in_a_generated_block_is_found(tmp_path):
    """The check can fail: one offset of the header block edited by hand (or the table changed without
    regenerating) makes that block stale."""
    for path, _ in wf.BLOCKS:
        (tmp_path / path).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(REPO_DIR / path, tmp_path / path)
    seg = tmp_path / "templates/runtime/fg_segment.h"
    text = seg.read_text()
    assert text.count("#define FG_BLOB_OFF_SEQ 16u") == 1
    seg.write_text(text.replace("#define FG_BLOB_OFF_SEQ 16u", "#define FG_BLOB_OFF_SEQ 20u"))
    assert wf.stale_blocks(tmp_path) == ["templates/runtime/fg_segment.h:formats"]
    assert wf.write_blocks(tmp_path) == ["templates/runtime/fg_segment.h"] and wf.stale_blocks(tmp_path) == []


def test_c_header_reader_decodes_each_field_at_the_tables_offset_size_and_sign():
    ffi, lib = load_lib()
    rng = np.random.default_rng(0)
    numeric = [f for f in wf.BLOB_HEADER.fields if f.kind != "bytes" and f.name != "reserved"]
    for _ in range(200):
        raw = rng.integers(0, 256, wf.BLOB_HEADER.size, dtype=np.uint8).tobytes()
        h = ffi.new("fg_blob_header_t *")
        lib.fg_blob_header_read(raw, h)
        want = wf.BLOB_HEADER.unpack(raw)
        for f in numeric:
            assert getattr(h, f.name) == want[f.name], f.name


PROBE = r"""
#include <stdio.h>
#include "fg_latch.h"
#define P(name) printf(#name " %u\n", (unsigned)(name));
int main(void) {
BODY
    return 0;
}
"""


def test_c_macros_equal_the_tables(tmp_path):
    """A probe compiled against the runtime headers prints every offset and size macro of every layout."""
    want = {}
    for layout in LAYOUTS:
        want[f"{layout.prefix}_SIZE"] = layout.size
        for f in layout.fields:
            want[f"{layout.prefix}_OFF_{f.name.upper()}"] = f.offset
    want["FG_STATUS_COUNT"] = len(wf.Status)
    want.update({f"FG_ERR_{s.name}": int(s) for s in list(wf.Status)[1:]})
    src = tmp_path / "probe.c"
    src.write_text(PROBE.replace("BODY", "\n".join(f"    P({name})" for name in want)))
    exe = tmp_path / "probe"
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.skip("gcc not installed")
    subprocess.run([gcc, *WARNING_FLAGS, "-I", str(runtime_dir()), "-I", str(REPO_DIR / "firmware_sim" / "ab"),
                    "-I", str(monocypher_dir()), str(src), "-o", str(exe)], check=True)
    out = dict(line.split() for line in subprocess.run([str(exe)], capture_output=True, text=True,
                                                        check=True).stdout.splitlines())
    assert {k: int(v) for k, v in out.items()} == want


def test_layouts_tile_and_pack_roundtrip():
    for layout in LAYOUTS:
        values = {f.name: (bytes(range(f.size)) if f.kind == "bytes" else 1) for f in layout.fields}
        assert layout.unpack(layout.pack(**values)) == values
    with pytest.raises(AssertionError, match="does not tile"):
        wf.Layout("bad", "FG_X", 8, (wf.Field("a", 0, 4, "u32", ""), wf.Field("b", 2, 4, "u32", "")))
    with pytest.raises(KeyError):
        wf.BLOB_HEADER.pack(nonsense=1)
