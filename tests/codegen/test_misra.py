"""MISRA C:2012 with cppcheck's addon over the exported C of a small model (table and hybrid walks,
fg_runtime.h, the update loader headers, the rendered fg_features.c/.h) and over everything the example
firmware links into a device image (start-up, control loop, main, board support and hooks, the
personalising build's task, fitter, A/B slots, flash driver, latch, memory functions, its generated data):
every Required or Mandatory finding must be fixed or recorded, with its count, in docs/misra.md (and no
stale record stays), and the counts docs/misra.md states are the tool's."""

import collections
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from forestgen.cli import main
from forestgen.core.paths import REPO_DIR, firmware_dir, runtime_dir
from forestgen.target.boards import board

from helpers import tool_or_skip

NAME = "ank"
RECORD = REPO_DIR / "docs" / "misra.md"
# MISRA C:2012 (with Amendments 1-2) guideline categories of the rules cppcheck checks; every
# other rule is Required. Advisory findings are counted, not gated.
ADVISORY = {"1.2", "2.3", "2.4", "2.5", "2.6", "2.7", "4.2", "5.9", "8.7", "8.9", "8.11", "8.13", "10.5", "11.4",
            "11.5", "12.1", "12.3", "12.4", "13.3", "13.4", "15.1", "15.4", "15.5", "17.5", "17.8", "18.4", "18.5",
            "19.2", "20.1", "20.5", "20.10", "21.12"}
MANDATORY = {"9.1", "12.5", "13.6", "17.3", "17.4", "17.6", "19.1", "21.13", "21.17", "21.18", "21.19", "21.20",
             "22.2", "22.4", "22.5", "22.6"}
VENDORED = re.compile(r"^monocypher")  # third-party sources shipped beside the loader: out of scope
EXAMPLE = REPO_DIR / "examples" / "m4_firmware"
LOOP = ("fg_startup.c", "fg_fault.c", "fg_integrity.c", "fg_control.c", "fg_firmware_main.c")
REPLAY = ("fg_board_replay.c", "fg_semihost.c")
# Everything linked into a device image of examples/m4_firmware, per board of firmware_sim/boards/ (its
# defines, folder and board C) plus extra defines; sources relative to firmware_sim/, or the example's
# folder (the default hooks), or "pers/" (the personalising build's generated data in the export folder).
# The STM32 board with its default hooks and with PROTECT=1, the clinic's update path on the STM32F4 flash
# driver, mps2_an386 with the replay hooks and an update model (the qemu images), and the personalising
# build (PERSONALISE=1: the task, fg_fit.h, the A/B slots, the flash driver, the latch, the memory
# functions and the generated data); both background builds link the check-in. Monocypher is vendored.
FIRMWARE = (("stm32f407", "", (*LOOP, "board_hooks_stm32f4.c")),
            ("stm32f407", "FG_STM32F4_PROTECT", ("fg_startup.c", "fg_stm32f4_protect.c")),
            ("stm32f407", "FG_FIRMWARE_CLINIC_UPDATE", (*LOOP, "fg_firmware_clinic.c", "fg_checkin.c", "fg_update.c", "fg_hold.c",
                                                        "ab/fg_ab.c", "fg_flash_stm32f4.c", "fg_mem.c",
                                                        "board_hooks_stm32f4.c")),
            ("mps2_an386", f"FG_REPLAY_UPDATE FG_UPDATE_HEADER=\"{NAME}.h\" FG_UPDATE_PREDICT={NAME}_predict",
             (*LOOP, *REPLAY, "fg_control_model.c")),
            ("mps2_an386", "FG_FIRMWARE_PERSONALISE",
             (*LOOP, "fg_firmware_pers.c", "fg_checkin.c", "fg_personalise.c", "ab/fg_ab.c", "ab/fg_flash_sim.c",
              "ab/fg_latch.c", "fg_mem.c", *REPLAY, "pers/fg_pq_data.c")))
_FINDING = re.compile(r"^(?P<file>[^:]+):(?P<line>\d+):misra-c2012-(?P<rule>[0-9.]+)$")
_COUNTS = re.compile(r"\*\*Tool counts\*\*: (?P<gated>\d+) Required/Mandatory, (?P<advisory>\d+) Advisory")


def category(rule: str) -> str:
    return "Advisory" if rule in ADVISORY else "Mandatory" if rule in MANDATORY else "Required"


def _cppcheck_or_skip() -> str:
    return tool_or_skip("cppcheck", "MISRA check not run")


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    d = tmp_path_factory.mktemp("misra")
    base, me = d / "base.npz", d / "me.npz"
    assert main(["train", "--subjects", "2014001", "2014004", "--n-estimators", "4", "--max-depth", "4",
                 "--update-n-estimators", "3", "--update-max-depth", "4", "--quiet", "--out", str(base)]) == 0
    assert main(["adapt", str(base), "--subject", "2014007", "--cycles", "C4/r", "--policy", "always",
                 "--out", str(me)]) == 0
    out = {}
    for walk, template in (("table", "model.c.j2"), ("hybrid", "model_unrolled.c.j2")):
        e = d / walk
        assert main(["export", str(me), "--out", str(e), "--name", NAME, "--walk", walk]) == 0
        assert main(["firmware", str(e), "--subject", "2014007", "--write-features", str(e)]) == 0
        headers = sorted(p.name for p in e.glob("*.h") if not VENDORED.match(p.name))
        (e / "all_headers.c").write_text("".join(f'#include "{h}"\n' for h in headers))
        out[walk] = (e, template)
    _personalising_data(out["table"][0])
    return out


def _personalising_data(export_dir: Path) -> None:
    """What the personalising build adds beside the export, as examples/m4_firmware compiles it: the fitter's
    headers (one copy of every runtime header: fg_fit.h includes fg_runtime.h from its own folder) and the
    generated data (fg_pq_data.c, fg_normative.h) of the export's base."""
    from forestgen.codegen.export import load_export
    from forestgen.data.features import FeatureConfig, build_dataset
    from forestgen.data.gait import load_cycles
    from forestgen.device import personalise as P
    from forestgen.firmware.personalise_qemu import write_data
    from forestgen.update.blob import BaseAbi
    from forestgen.update.provision import Provision

    for f in ("fg_fit.h", "fg_fit_job.h"):
        shutil.copy2(runtime_dir() / f, export_dir / f)
    fp = load_export(export_dir, NAME)
    ds = build_dataset(load_cycles(), FeatureConfig("thigh4", causal=True))
    table = P.normative_table(load_cycles(), fp.leaf_frac_bits)[0]
    (export_dir / "pers").mkdir()
    write_data(export_dir / "pers" / "fg_pq_data.c", P.default_config(fp, ds.X), fp.segments[0], BaseAbi.from_forest(fp),
               Provision(bytes(range(1, 17)), bytes(32)), table, np.zeros((1, fp.n_features), np.int16), 1)


def misra_findings(cppcheck: str, exports) -> collections.Counter:
    """(template or header, rule) -> number of distinct findings over both walks."""
    seen = set()
    for e, template in exports.values():
        names = {f"{NAME}.c": template, f"{NAME}.h": "model.h.j2", "fg_features.c": "fg_features.c.j2",
                 "fg_features.h": "fg_features.h.j2"}
        proc = subprocess.run([cppcheck, "--addon=misra", "--std=c99", "-q", "--template={file}:{line}:{id}",
                               "-I", ".", f"{NAME}.c", "fg_features.c", "all_headers.c"],
                              cwd=e, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        for line in proc.stderr.splitlines():
            m = _FINDING.match(line.strip())
            if m and not VENDORED.match(Path(m["file"]).name):
                seen.add((names.get(Path(m["file"]).name, Path(m["file"]).name), int(m["line"]), m["rule"]))
    return collections.Counter((f, r) for f, _, r in seen)


def _source(f: str, export_dir: Path, fw: Path) -> Path:
    if f.startswith("pers/"):
        return export_dir / f
    return EXAMPLE / f if (EXAMPLE / f).is_file() else fw / f


def _label(path: Path, export_dir: Path, fw: Path) -> str | None:
    """The record's name of a finding's file: firmware_sim/..., examples/m4_firmware/..., or the generated
    data (fg_pq_data.c); None for the export's own files (gated by misra_findings) and vendored code."""
    p = path.resolve()
    for root, prefix in ((fw, "firmware_sim"), (EXAMPLE, "examples/m4_firmware")):
        if p.is_relative_to(root.resolve()):
            return f"{prefix}/{p.relative_to(root.resolve()).as_posix()}"
    if p.is_relative_to((export_dir / "pers").resolve()):
        return f"generated {p.name}"
    if p.parent == export_dir.resolve() and p.name in ("fg_fit.h", "fg_fit_job.h"):
        return f"templates/runtime/{p.name}"
    return None


def firmware_findings(cppcheck: str, export_dir: Path) -> tuple[collections.Counter, int]:
    """("firmware_sim/<file>" etc., rule) -> distinct Required/Mandatory findings in every source a device
    image of the example links, and the number of distinct Advisory ones."""
    fw = firmware_dir()
    seen = set()
    for name, extra, sources in FIRMWARE:
        b = board(name)
        folder = fw / "boards" / name  # under fw: the gate test swaps firmware_dir
        defines = [f"-D{k}={v}" if v else f"-D{k}" for k, v in b.defines.items()] + [f"-D{d}" for d in extra.split()]
        own = [str(fw / p.relative_to(b.folder.parent.parent)) for p in b.sources]
        proc = subprocess.run([cppcheck, "--addon=misra", "--std=c99", "-q", "--template={file}:{line}:{id}",
                               "-I", str(export_dir), "-I", str(export_dir / "pers"), "-I", str(fw), "-I", str(fw / "ab"),
                               "-I", str(runtime_dir()), "-I", str(folder), *defines,
                               "-DFG_BODY_MASS_G=70000u", *(str(_source(f, export_dir, fw)) for f in sources), *own],
                              capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr
        for line in proc.stderr.splitlines():
            m = _FINDING.match(line.strip())
            label = _label(Path(m["file"]), export_dir, fw) if m else None
            if m and label is not None:
                seen.add((label, int(m["line"]), m["rule"]))
    gated = collections.Counter((f, r) for f, _, r in seen if category(r) != "Advisory")
    return gated, sum(1 for _, _, r in seen if category(r) == "Advisory")


def recorded_deviations() -> collections.Counter:
    """The deviation table of docs/misra.md: | file | rule | category | count | reason |."""
    rows = collections.Counter()
    for line in RECORD.read_text(encoding="utf-8").splitlines():
        cells = [c.strip().strip("`") for c in line.strip().strip("|").split("|")]
        if len(cells) == 5 and re.fullmatch(r"\d+\.\d+", cells[1]) and cells[3].isdigit():
            assert cells[2] == category(cells[1]), f"docs/misra.md: rule {cells[1]} is {category(cells[1])}"
            assert cells[4], f"docs/misra.md: deviation {cells[0]} {cells[1]} has no reason"
            rows[(cells[0], cells[1])] += int(cells[3])
    return rows


def test_every_required_finding_is_fixed_or_recorded(exports):
    cppcheck = _cppcheck_or_skip()
    found = misra_findings(cppcheck, exports)
    device, device_advisory = firmware_findings(cppcheck, exports["table"][0])
    gated = collections.Counter({k: n for k, n in found.items() if category(k[1]) != "Advisory"}) + device
    advisory = sum(n for k, n in found.items() if category(k[1]) == "Advisory") + device_advisory
    print(f"\nMISRA C:2012 (cppcheck addon): {sum(gated.values())} Required/Mandatory, {advisory} Advisory")
    for (f, r), n in sorted(gated.items()):
        print(f"  {f} {r} ({category(r)}) x{n}")
    recorded = recorded_deviations()
    unrecorded = {k: n - recorded[k] for k, n in gated.items() if n > recorded[k]}
    stale = {k: n - gated[k] for k, n in recorded.items() if n > gated[k]}
    assert not unrecorded, f"fix these or record them in docs/misra.md (file, rule: count): {unrecorded}"
    assert not stale, f"docs/misra.md records deviations that are gone (fixed?): {stale}; update the table"
    counts = _COUNTS.search(RECORD.read_text(encoding="utf-8"))
    assert counts, "docs/misra.md must state '**Tool counts**: N Required/Mandatory, M Advisory'"
    assert (int(counts["gated"]), int(counts["advisory"])) == (sum(gated.values()), advisory), \
        f"docs/misra.md states {counts[0]!r}; the tool finds {sum(gated.values())} Required/Mandatory, {advisory} Advisory"


def test_the_gate_catches_a_new_violation(exports, tmp_path):
    """A Required violation added to the exported C is found (11.9: 0 used as the null pointer)."""
    cppcheck = _cppcheck_or_skip()
    e, template = exports["table"]
    bad = tmp_path / "bad"
    shutil.copytree(e, bad)
    src = bad / f"{NAME}.c"
    src.write_text(src.read_text() + "\nint ank_is_null(const int16_t *p);\n"
                   "int ank_is_null(const int16_t *p)\n{\n    return (p == 0) ? 1 : 0;\n}\n")
    found = misra_findings(cppcheck, {"table": (bad, template)})
    assert found[(template, "11.9")] >= 1


def test_the_gate_covers_the_example_firmware(exports, tmp_path, monkeypatch):
    """A Required violation added to the device firmware (fg_control.c) is found too."""
    cppcheck = _cppcheck_or_skip()
    fw = tmp_path / "firmware_sim"
    shutil.copytree(firmware_dir(), fw)
    src = fw / "fg_control.c"
    src.write_text(src.read_text() + "\nint32_t fg_control_is_null(const int16_t *p);\n"
                   "int32_t fg_control_is_null(const int16_t *p)\n{\n    return (p == 0) ? 1 : 0;\n}\n")
    monkeypatch.setattr(__import__(__name__), "firmware_dir", lambda: fw)
    found, _ = firmware_findings(cppcheck, exports["table"][0])
    assert found[("firmware_sim/fg_control.c", "11.9")] >= 1


def test_the_gate_covers_the_personalising_build(exports, tmp_path, monkeypatch):
    """A Required violation in a file only the personalising image links (fg_flash_sim.c, fg_mem.c,
    fg_latch.c, the generated data) is found too."""
    cppcheck = _cppcheck_or_skip()
    fw = tmp_path / "firmware_sim"
    shutil.copytree(firmware_dir(), fw)
    for f in ("ab/fg_flash_sim.c", "fg_mem.c", "ab/fg_latch.c"):
        src = fw / f
        src.write_text(src.read_text() + "\nint32_t fg_probe_is_null(const int16_t *p);\n"
                       "int32_t fg_probe_is_null(const int16_t *p)\n{\n    return (p == 0) ? 1 : 0;\n}\n")
    monkeypatch.setattr(__import__(__name__), "firmware_dir", lambda: fw)
    found, _ = firmware_findings(cppcheck, exports["table"][0])
    for f in ("ab/fg_flash_sim.c", "fg_mem.c", "ab/fg_latch.c"):
        assert found[(f"firmware_sim/{f}", "11.9")] >= 1, f
