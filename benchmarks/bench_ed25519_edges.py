"""The Ed25519 edge-case table: the verdict of the device (fg_ed25519_verify: Monocypher + the canonical and
small-order checks, built through cffi), of the Python mirror (forestgen.update.signing.verify) and, for
comparison, of OpenSSL's verify alone, on every case of fuzz/seeds.py ed25519_edge_cases (docs/trust.md).

Run:  python benchmarks/bench_ed25519_edges.py
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from forestgen.update.abslots import c_ed25519_verify  # noqa: E402
from forestgen.update.signing import verify  # noqa: E402
from fuzz.seeds import ed25519_edge_cases  # noqa: E402


def openssl(pub: bytes, sig: bytes, msg: bytes) -> bool:
    from cryptography.hazmat.primitives.asymmetric import ed25519

    try:
        ed25519.Ed25519PublicKey.from_public_bytes(pub).verify(sig, msg)
    except Exception:  # noqa: BLE001 - any refusal
        return False
    return True


def main() -> int:
    rows, disagree = [], 0
    for case, pub, sig, msg in ed25519_edge_cases():
        c, py, ossl = c_ed25519_verify(pub, sig, msg), verify(pub, sig, msg), openssl(pub, sig, msg)
        disagree += c != py
        name = lambda ok: "accept" if ok else "refuse"  # noqa: E731
        rows.append(f"| {case} | `{pub.hex()[:8]}…{pub.hex()[-4:]}` | `{sig[:32].hex()[:8]}…` | {name(c)} | {name(py)} | "
                    f"{name(ossl)} |")
    print("| case | A | R | C (device) | Python | OpenSSL alone |")
    print("| --- | --- | --- | --- | --- | --- |")
    print("\n".join(rows))
    print(f"\n{len(rows)} cases, C vs Python disagreements: {disagree}")
    return 1 if disagree else 0


if __name__ == "__main__":
    sys.exit(main())
