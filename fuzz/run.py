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
import zlib
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from forestgen.core.cbuild import sanitized_program  # noqa: E402
from forestgen.core.paths import monocypher_dir, runtime_dir  # noqa: E402
from forestgen.update.abslots import DEV_DEFINE, c_keyset_apply, c_provision_read, c_validate  # noqa: E402
from forestgen.update.blob import (HEADER_OFFSETS, HEADER_SIZE, SIG_LOCAL, AbiRef, BlobError, LoaderLimits,  # noqa: E402
                                   Status, Totals, check_blob, read_header, reseal, seal_local)
from forestgen.update.keyset import KeySet  # noqa: E402
from forestgen.update.provision import read_record  # noqa: E402
from forestgen.update.wireformat import PROVISION, ROTATION, ROTATION_SIGNED_BYTES  # noqa: E402
from fuzz.seeds import (NEW_KEY_SEED, TEST_DEVICE_ID, TEST_KEY_SEED, new_key, small_trust, test_key,  # noqa: E402
                        test_unit, write_seeds)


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
    proc = subprocess.run([str(exe), str(iterations), str(seed), TEST_KEY_SEED.hex(), NEW_KEY_SEED.hex(),
                           TEST_DEVICE_ID.hex(), test_unit().board_key.hex(), *map(str, seeds)], cwd=out,
                          env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise AssertionError(f"fuzz target failed (exit {proc.returncode}; keys of this run: test {TEST_KEY_SEED.hex()}, "
                             f"new {NEW_KEY_SEED.hex()}, board {test_unit().board_key.hex()}):\n{proc.stderr[-4000:]}")
    words = proc.stdout.split()
    codes = [int(c) for c in words[words.index("codes") + 1 :]]
    return {"inputs": int(words[1]), "accepted": int(words[3]), "findings": int(words[5]),
            "rotations_accepted": int(words[7]), "provisions_accepted": int(words[9]),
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
        elif kind == 2 and len(b) > HEADER_SIZE:
            i = HEADER_SIZE + 4 * int(rng.integers((len(b) - HEADER_SIZE) // 4))
            b[i + 2 + int(rng.integers(2))] = int(rng.integers(256))  # r or f field of a node word
        elif b:
            b[int(rng.integers(56 if len(b) >= 56 else len(b)))] = int(rng.integers(256))
    if len(b) >= 12:
        b[8:12] = len(b).to_bytes(4, "little")
    if rng.random() >= 0.9:
        return bytes(b)
    if len(b) >= HEADER_SIZE + 68 and b[HEADER_OFFSETS["sig_kind"]] == SIG_LOCAL:
        return seal_local(bytes(b), test_unit().board_key)
    return reseal(bytes(b), test_key())


def _keyset(rng: np.random.Generator) -> KeySet | None:
    """The device's trusted keys of one differential input: the root key alone, or a set where the test
    key is active, revoked or absent and the rotation test key active or not."""
    if rng.random() < 0.5:
        return None
    s0, s1 = int(rng.integers(3)), int(rng.integers(2))
    return KeySet(int(rng.integers(4)), (s0, s1, 0, 0),
                  (test_key().public_key if s0 else bytes(32), new_key().public_key if s1 else bytes(32),
                   bytes(32), bytes(32)))


def _verdict(fn) -> str:
    try:
        fn()
    except BlobError as exc:
        return exc.status.name
    return "OK"


def run_diff(n: int, seed: int, out: Path) -> dict[str, object]:
    """Python mirror vs C on ``n`` mutated inputs (blobs; one in eight a rotation record, one in sixteen a
    provisioning record), re-signed / resealed like the C fuzzer's; raises on the first disagreement."""
    rng = np.random.default_rng(seed)
    files = write_seeds(out / "seeds")
    blobs = [p.read_bytes() for p in files if p.suffix == ".fgsb"]
    rots = [p.read_bytes() for p in files if p.suffix == ".fgrr"]
    provs = [p.read_bytes() for p in files if p.suffix == ".fgpr"]
    counts: dict[str, int] = {}
    for _ in range(n):
        trust = small_trust(min_counter=int(rng.integers(12)) if rng.random() < 0.2 else 0,
                            allow_unsigned=bool(rng.random() < 0.3), keyset=_keyset(rng),
                            local_key=test_unit().board_key if rng.random() < 0.5 else None,
                            device_class=int(rng.integers(3)) if rng.random() < 0.25 else 0)
        kind = rng.random()
        if kind < 1 / 8:
            bad = mutate_record(rots[int(rng.integers(len(rots)))], rng, reseal_rotation)
            keys = trust.keys
            py = _verdict(lambda: keys.apply(bad, trust.device_id))
            c = c_keyset_apply(trust, bad)[0].name
        elif kind < 3 / 16:
            bad = mutate_record(provs[int(rng.integers(len(provs)))], rng, reseal_provision)
            py, c = _verdict(lambda: read_record(bad)), c_provision_read(bad)[0].name
        else:
            data = blobs[int(rng.integers(len(blobs)))]
            h = read_header(data)
            abi = AbiRef(h["abi_id"], h["n_features"])
            limits = LoaderLimits(max_depth=int(rng.integers(3, 14)))
            totals = Totals(0, 0, int(rng.integers(2**31)) if rng.random() < 0.05 else 0)
            bad = mutate_py(data, rng)
            py = check_blob(bad, abi, limits, totals, trust).name  # type: ignore[arg-type]
            c = c_validate(bad, abi, limits, totals, trust)[0].name  # type: ignore[arg-type]
        if py != c:
            (out / "diff_finding.bin").write_bytes(bad)
            raise AssertionError(f"Python says {py}, C says {c} (input in {out / 'diff_finding.bin'})")
        counts[py] = counts.get(py, 0) + 1
    return {"inputs": n, "findings": 0, "codes": dict(sorted(counts.items()))}


def mutate_record(data: bytes, rng: np.random.Generator, reseal_fn) -> bytes:
    """A few byte / bit / word edits of a record, usually resealed by ``reseal_fn``; sometimes truncated."""
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 4))):
        kind = int(rng.integers(4))
        if kind == 0:
            i = int(rng.integers(8 * len(b)))
            b[i // 8] ^= 1 << (i % 8)
        elif kind == 1:
            b[int(rng.integers(len(b)))] = int(rng.integers(256))
        elif kind == 2 and len(b) >= 16:
            i = int(rng.integers(len(b) // 4)) * 4
            b[i : i + 4] = int(rng.choice([0, 1, 2, 3, 4, 0xFFFFFFFF, int(rng.integers(2**32))])).to_bytes(4, "little")
        elif len(b) >= 8 and rng.random() < 0.3:
            b = b[: int(rng.integers(len(b)))]
    return reseal_fn(bytes(b)) if rng.random() < 0.85 else bytes(b)


def reseal_rotation(rec: bytes) -> bytes:
    """Both signatures (the test key as signer, the rotation test key as the new key) and the CRC."""
    if len(rec) != ROTATION.size:
        return rec
    b = bytearray(rec)
    signed = bytes(b[:ROTATION_SIGNED_BYTES])
    b[ROTATION.offset("signer_sig") : ROTATION.offset("signer_sig") + 64] = test_key().sign(signed)
    b[ROTATION.offset("new_sig") : ROTATION.offset("new_sig") + 64] = new_key().sign(signed)
    b[-4:] = zlib.crc32(bytes(b[:-4])).to_bytes(4, "little")
    return bytes(b)


def reseal_provision(rec: bytes) -> bytes:
    if len(rec) < PROVISION.size:
        return rec
    b = bytearray(rec)
    at = PROVISION.offset("crc")
    b[at : at + 4] = zlib.crc32(bytes(b[:at])).to_bytes(4, "little")
    return bytes(b)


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
