"""``forestgen paths``: the folders a firmware build outside forestgen needs."""

import json
from pathlib import Path

from forestgen.cli import main


def test_paths_lists_existing_folders(capsys):
    assert main(["paths", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert {"templates", "runtime", "firmware", "example", "monocypher", "datasets"} <= set(got)
    for k in ("templates", "runtime", "firmware", "example", "monocypher"):
        assert Path(got[k]).is_dir(), k
    assert (Path(got["runtime"]) / "fg_runtime.h").is_file() and (Path(got["example"]) / "Makefile").is_file()
    assert main(["paths"]) == 0
    text = capsys.readouterr().out
    assert all(f"{k} " in text and got[k] in text for k in ("runtime", "example"))


def test_paths_include_is_one_line_of_flags(capsys):
    assert main(["paths", "--include"]) == 0
    out = capsys.readouterr().out
    flags = out.split()
    assert out.count("\n") == 1 and flags and all(f.startswith("-I") for f in flags)
    heads = {h.name for f in flags for h in Path(f[2:]).glob("*.h")}
    assert {"fg_runtime.h", "fg_segment.h", "fg_control.h", "fg_ab.h", "monocypher.h"} <= heads
