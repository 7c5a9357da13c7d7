"""MISRA C:2012 with cppcheck's addon over the exported C of a small model (table and hybrid walks,
fg_runtime.h, the update loader headers, the rendered fg_features.c/.h) and over the example firmware's
device sources (start-up, control loop, main, board support, A/B slots): every Required or Mandatory
finding must be fixed or recorded, with its count, in docs/misra.md (and no stale record stays)."""

import collections
import re
import shutil
import subprocess
from pathlib import Path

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
# The example firmware's device code (the bring-up a firmware team copies), per board of
# firmware_sim/boards/ (its defines and folder) plus extra defines; sources relative to firmware_sim/ (the
# board's own C added); host/emulator harnesses (bench, replay, sanitizer mains) are test code and out of scope.
FIRMWARE = (("stm32f407", "", ("fg_startup.c", "fg_fault.c", "fg_integrity.c", "fg_control.c", "fg_firmware_main.c",
                               "ab/fg_ab.c", "fg_flash_stm32f4.c")),
            ("mps2_an386", "", ("fg_startup.c",)),
            # the personalising build (-DFG_FIRMWARE_PERSONALISE): its main and the task's integration
            # the clinic's update path (-DFG_FIRMWARE_CLINIC_UPDATE), on the STM32F4 flash driver
            ("stm32f407", "FG_FIRMWARE_CLINIC_UPDATE", ("fg_firmware_main.c", "fg_firmware_clinic.c", "fg_update.c",
                                                        "fg_board_stm32f4.c")),
            ("mps2_an386", "FG_FIRMWARE_PERSONALISE",
             ("fg_firmware_main.c", "fg_firmware_pers.c")))
_FINDING = re.compile(r"^(?P<file>[^:]+):(?P<line>\d+):misra-c2012-(?P<rule>[0-9.]+)$")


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
    return out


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


def firmware_findings(cppcheck: str, export_dir: Path) -> collections.Counter:
    """("firmware_sim/<file>", rule) -> distinct findings in the example firmware's device sources."""
    fw = firmware_dir()
    seen = set()
    for name, extra, sources in FIRMWARE:
        b = board(name)
        folder = fw / "boards" / name  # under fw: the gate test swaps firmware_dir
        defines = [f"-D{k}={v}" if v else f"-D{k}" for k, v in b.defines.items()] + [f"-D{d}" for d in extra.split()]
        own = [str(fw / p.relative_to(b.folder.parent.parent)) for p in b.sources] if not extra else []
        proc = subprocess.run([cppcheck, "--addon=misra", "--std=c99", "-q", "--template={file}:{line}:{id}",
                               "-I", str(export_dir), "-I", str(fw), "-I", str(fw / "ab"), "-I", str(runtime_dir()),
                               "-I", str(folder), *defines,
                               "-DFG_BODY_MASS_G=70000u", *(str(fw / f) for f in sources), *own],
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        for line in proc.stderr.splitlines():
            m = _FINDING.match(line.strip())
            if m and Path(m["file"]).resolve().is_relative_to(fw.resolve()):
                rel = Path(m["file"]).resolve().relative_to(fw.resolve()).as_posix()
                seen.add((f"firmware_sim/{rel}", int(m["line"]), m["rule"]))
    return collections.Counter((f, r) for f, _, r in seen)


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
    found = misra_findings(cppcheck, exports) + firmware_findings(cppcheck, exports["table"][0])
    gated = collections.Counter({k: n for k, n in found.items() if category(k[1]) != "Advisory"})
    advisory = sum(n for k, n in found.items() if category(k[1]) == "Advisory")
    print(f"\nMISRA C:2012 (cppcheck addon): {sum(gated.values())} Required/Mandatory, {advisory} Advisory")
    for (f, r), n in sorted(gated.items()):
        print(f"  {f} {r} ({category(r)}) x{n}")
    recorded = recorded_deviations()
    unrecorded = {k: n - recorded[k] for k, n in gated.items() if n > recorded[k]}
    stale = {k: n - gated[k] for k, n in recorded.items() if n > gated[k]}
    assert not unrecorded, f"fix these or record them in docs/misra.md (file, rule: count): {unrecorded}"
    assert not stale, f"docs/misra.md records deviations that are gone (fixed?): {stale}; update the table"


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
    found = firmware_findings(cppcheck, exports["table"][0])
    assert found[("firmware_sim/fg_control.c", "11.9")] >= 1
