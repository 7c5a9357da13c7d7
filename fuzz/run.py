"""Fuzz the C update loader: ``python fuzz/run.py [--iterations N] [--seed S] [--diff M]``.

1. Builds ``fuzz/fg_fuzz.c`` (the production loader, or ``--dev``: -DFG_ALLOW_UNSIGNED_DEV) with
   Monocypher and ``-fsanitize=address,undefined -fno-sanitize-recover=all`` (any out-of-bounds
   read, overflow or UB aborts the run) and runs N seeded mutations of valid seed blobs (default
   10^6), re-signed with the test key and re-checksummed so they reach the semantic checks.
   0 findings = the process exits 0 and prints its summary line.
2. ``--diff M``: M Python-side mutations (re-signed too), each checked by both the Python mirror
   (``forestgen.update.blob.check_blob``) and the C loader; any disagreement on the status is a finding.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from forestgen.core.cbuild import sanitized_program  # noqa: E402
from forestgen.core.paths import monocypher_dir, runtime_dir  # noqa: E402
from forestgen.update.abslots import DEV_DEFINE, c_validate  # noqa: E402
from forestgen.update.blob import AbiRef, LoaderLimits, Status, Totals, check_blob, read_header, reseal  # noqa: E402
from fuzz.seeds import TEST_KEY_SEED, small_trust, test_key, write_seeds  # noqa: E402


def build(dev: bool = False) -> Path:
    """The fuzz target and Monocypher with ASan + UBSan and the project's warning flags (the third-party
    rule for Monocypher: forestgen.core.cbuild), cached by their sources."""
    mono = monocypher_dir()
    return sanitized_program("fg_fuzz_dev" if dev else "fg_fuzz", [REPO / "fuzz" / "fg_fuzz.c", mono / "monocypher.c"],
                             [runtime_dir(), mono], kind="fuzz", what="the fuzz target",
                             defines=[DEV_DEFINE] if dev else [])


def run_c(iterations: int, seed: int, out: Path, dev: bool = False) -> dict[str, object]:
    """Run the sanitized mutation loop; returns the parsed summary (raises on a finding)."""
    exe = build(dev)
    seeds = write_seeds(out / "seeds")
    env = dict(os.environ, ASAN_OPTIONS="detect_leaks=1:abort_on_error=1", UBSAN_OPTIONS="print_stacktrace=1")
    t0 = time.perf_counter()
    proc = subprocess.run([str(exe), str(iterations), str(seed), TEST_KEY_SEED.hex(), *map(str, seeds)], cwd=out,
                          env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise AssertionError(f"fuzz target failed (exit {proc.returncode}):\n{proc.stderr[-4000:]}")
    words = proc.stdout.split()
    codes = [int(c) for c in words[words.index("codes") + 1 :]]
    return {"inputs": int(words[1]), "accepted": int(words[3]), "findings": int(words[5]),
            "codes": {Status(k).name if k < len(Status) else "other": n for k, n in enumerate(codes) if n},
            "seeds": len(seeds), "seconds": round(time.perf_counter() - t0, 1)}


def mutate_py(data: bytes, rng: np.random.Generator) -> bytes:
    """A few random byte/bit/word edits of ``data``, usually resealed."""
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 5))):
        kind = int(rng.integers(4))
        if kind == 0 and b:
            i = int(rng.integers(8 * len(b)))
            b[i // 8] ^= 1 << (i % 8)
        elif kind == 1 and len(b) >= 4:
            i = 4 * int(rng.integers(len(b) // 4))
            b[i : i + 4] = int(rng.choice([0, 1, 2, 0xFFFF, 0x7FFFFFFF, 0xFFFFFFFF, int(rng.integers(2**32))])).to_bytes(4, "little")
        elif kind == 2 and len(b) > 128:
            i = 128 + 4 * int(rng.integers((len(b) - 128) // 4))
            b[i + 2 + int(rng.integers(2))] = int(rng.integers(256))  # r or f field of a node word
        elif b:
            b[int(rng.integers(56 if len(b) >= 56 else len(b)))] = int(rng.integers(256))
    if len(b) >= 12:
        b[8:12] = len(b).to_bytes(4, "little")
    return reseal(bytes(b), test_key()) if rng.random() < 0.9 else bytes(b)


def run_diff(n: int, seed: int, out: Path) -> dict[str, object]:
    """Python mirror vs C loader on ``n`` mutated blobs; raises on the first disagreement."""
    rng = np.random.default_rng(seed)
    blobs = [p.read_bytes() for p in write_seeds(out / "seeds")]
    counts: dict[str, int] = {}
    for _ in range(n):
        data = blobs[int(rng.integers(len(blobs)))]
        h = read_header(data)
        abi = AbiRef(h["abi_id"], h["n_features"])
        limits = LoaderLimits(max_depth=int(rng.integers(3, 14)))
        totals = Totals(0, 0, int(rng.integers(2**31)) if rng.random() < 0.05 else 0)
        trust = small_trust(min_counter=int(rng.integers(12)) if rng.random() < 0.2 else 0,
                            allow_unsigned=bool(rng.random() < 0.3))
        bad = mutate_py(data, rng)
        py, (c, _) = check_blob(bad, abi, limits, totals, trust), c_validate(bad, abi, limits, totals, trust)  # type: ignore[arg-type]
        if py != c:
            (out / "diff_finding.bin").write_bytes(bad)
            raise AssertionError(f"Python says {py.name}, C says {c.name} (input in {out / 'diff_finding.bin'})")
        counts[py.name] = counts.get(py.name, 0) + 1
    return {"inputs": n, "findings": 0, "codes": dict(sorted(counts.items()))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--iterations", type=int, default=1_000_000, help="C mutation inputs (0: skip)")
    ap.add_argument("--diff", type=int, default=0, help="Python-vs-C differential inputs")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--dev", action="store_true", help="fuzz the -DFG_ALLOW_UNSIGNED_DEV build")
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a temp folder)")
    args = ap.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="fg_fuzz_"))
    out.mkdir(parents=True, exist_ok=True)
    if args.iterations:
        print("C (ASan+UBSan):", run_c(args.iterations, args.seed, out, args.dev))
    if args.diff:
        print("Python vs C:", run_diff(args.diff, args.seed, out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
