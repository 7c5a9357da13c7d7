"""Seeded random fixed-point forests and valid blobs: fuzz seeds and test models.

The trees are random pre-order node-word trees (docs/architecture.md) built directly, so the
loader can be exercised on any shape (lone leaves, full trees, 16 features, negative values)
without training a model; ``forestgen.fixed.fixedpoint.FixedPointForest`` is the Python reference.
"""

from __future__ import annotations

import secrets
from functools import lru_cache
from pathlib import Path

import numpy as np

from forestgen.fixed.fixedpoint import FixedPointForest, FixedSegment
from forestgen.fixed.nodeword import encode_nodes
from forestgen.update.blob import BaseAbi, Trust, base_identity, link, split_image, write_segment_blob
from forestgen.update.keyset import rotation_record
from forestgen.update.provision import Provision
from forestgen.update.signing import SMALL_ORDER_Y, SigningKey

# The keys of the suite and the fuzzer, drawn once per run (fuzz/fg_fuzz.c gets the seeds on its command
# line and signs with the same keys; run.py prints them with a finding).
TEST_KEY_SEED = secrets.token_bytes(32)
OTHER_KEY_SEED = secrets.token_bytes(32)
NEW_KEY_SEED = secrets.token_bytes(32)  # the key the fuzzer's rotation records add
TEST_DEVICE_ID = bytes.fromhex("f0e1d2c3b4a5968778695a4b3c2d1e0f")  # the unit of the suite and the fuzzer
OTHER_DEVICE_ID = bytes.fromhex("0102030405060708090a0b0c0d0e0f10")


@lru_cache(maxsize=1)
def test_unit() -> Provision:
    """The test unit: TEST_DEVICE_ID and a board key drawn once per run (never a fixed key)."""
    return Provision(TEST_DEVICE_ID, secrets.token_bytes(32))


def other_unit() -> Provision:
    """Another unit (another patient's device), a fresh board key."""
    return Provision(OTHER_DEVICE_ID, secrets.token_bytes(32))


def test_key() -> SigningKey:
    """The test signing key of the suite and the fuzzer (drawn for this run)."""
    return SigningKey.from_seed(TEST_KEY_SEED)


def other_key() -> SigningKey:
    """A second key of this run: blobs signed with it must be refused by a device trusting test_key()."""
    return SigningKey.from_seed(OTHER_KEY_SEED)


def new_key() -> SigningKey:
    """The key the fuzzer's rotation records add."""
    return SigningKey.from_seed(NEW_KEY_SEED)


def trust_for(base_segments, abi: BaseAbi, **kw) -> Trust:
    """What the test unit with these base segments and the test key trusts."""
    kw.setdefault("device_id", TEST_DEVICE_ID)
    return Trust(test_key().public_key, base_identity(base_segments, abi), **kw)


def random_tree(rng: np.random.Generator, depth: int, n_features: int, leaf_abs: int,
                p_split: float = 0.8) -> list[tuple[int, int, int]]:
    """(r, f, v) of one random pre-order tree of depth <= ``depth`` (root always split if depth>0)."""
    out: list[tuple[int, int, int]] = []

    def grow(d: int) -> None:
        if d < depth and (d == 0 or rng.random() < p_split):
            i = len(out)
            out.append((0, int(rng.integers(n_features)), int(rng.integers(-1000, 1001))))
            grow(d + 1)
            out[i] = (len(out) - i, out[i][1], out[i][2])
            grow(d + 1)
        else:
            out.append((0, 0, int(rng.integers(-leaf_abs, leaf_abs + 1))))

    grow(0)
    return out


def random_segment(rng: np.random.Generator, n_trees: int, depth: int, n_features: int, weight: int = 1,
                   leaf_abs: int = 3000, label: str = "", p_split: float = 0.8) -> FixedSegment:
    """A segment of ``n_trees`` random trees (``p_split`` = 1: complete trees)."""
    trees = [random_tree(rng, depth, n_features, leaf_abs, p_split) for _ in range(n_trees)]
    sizes = np.array([len(t) for t in trees])
    rfv = np.array([n for t in trees for n in t], dtype=np.int64)
    nodes = encode_nodes(rfv[:, 0], rfv[:, 1], rfv[:, 2])
    roots = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.uint32)
    return FixedSegment(nodes.astype(np.uint32), roots, n_trees, weight, label)


def random_forest(seed: int, n_features: int = 3, n_updates: int = 2, base_trees: int = 4, base_depth: int = 3,
                  update_trees: int = 3, update_depth: int = 4, weights: tuple[int, ...] = ()) -> FixedPointForest:
    """Base segment + ``n_updates`` update segments, as a FixedPointForest (Q formats fixed)."""
    rng = np.random.default_rng(seed)
    segs = [random_segment(rng, base_trees, base_depth, n_features, 1, label="base")]
    for k in range(n_updates):
        w = weights[k] if k < len(weights) else 1
        segs.append(random_segment(rng, update_trees, update_depth, n_features, w, label=f"update{k + 1}"))
    return FixedPointForest.from_words(segs, [8] * n_features, 10)


SMALL_BASE_ID = bytes(range(32))  # base identity of the small blobs (no base model behind them)


def small_blob(seed: int = 0, signed: bool = True, n_tests: int = 2, counter: int = 1) -> tuple[bytes, BaseAbi]:
    """A small valid blob (2 trees of depth 2, 3 features; signed with test_key() unless
    ``signed=False``) and its base ABI: for exhaustive tests. Base identity SMALL_BASE_ID."""
    rng = np.random.default_rng(seed)
    abi = BaseAbi(3, (8, 8, 8), 10, ("a", "b", "c"))
    seg = random_segment(rng, 2, 2, 3, weight=2, leaf_abs=500)
    x = rng.integers(-1000, 1001, size=(n_tests, 3))
    y = rng.integers(-500, 501, size=n_tests)
    return write_segment_blob(seg, abi, 1, security_counter=counter, base_id=SMALL_BASE_ID,
                              key=test_key() if signed else None, tests_x=x, tests_y=y,
                              device_id=TEST_DEVICE_ID), abi


def small_trust(**kw) -> Trust:
    """What a device trusts for small_blob(): the test key, SMALL_BASE_ID, the test unit."""
    kw.setdefault("device_id", TEST_DEVICE_ID)
    return Trust(test_key().public_key, SMALL_BASE_ID, **kw)


def layout_forest(seed: int = 3) -> FixedPointForest:
    """Base + two updates, each with complete trees (depth 3, odd: pre-roots) and sparse ones, so that
    ``layout="heap"`` gives mixed heap/pair segments; 3 features."""
    rng = np.random.default_rng(seed)
    segs = [random_segment(rng, 3, 3, 3, 1, label="base")]
    for k, w in enumerate((1, 2)):
        full = _with_early_leaf(random_segment(rng, 3 + k, 3, 3, w, p_split=1.0), rng)
        sparse = random_segment(rng, 2, 4, 3, w, p_split=0.6)
        nodes = np.concatenate([sparse.nodes[: sparse.roots[1]], full.nodes, sparse.nodes[sparse.roots[1]:]])
        sizes = [int(sparse.roots[1])] + np.diff(np.r_[full.roots, full.nodes.size]).tolist() + \
                [int(sparse.nodes.size - sparse.roots[1])]
        roots = np.r_[0, np.cumsum(sizes)[:-1]].astype(np.uint32)
        segs.append(FixedSegment(nodes, roots, roots.size, w, f"update{k + 1}"))
    return FixedPointForest.from_words(segs, [8] * 3, 10, layout="heap")


def _with_early_leaf(seg: FixedSegment, rng: np.random.Generator) -> FixedSegment:
    """``seg`` with its last (complete, depth-3) tree's rightmost depth-2 node made a leaf: 13 nodes, still
    complete enough for the heap layout, with a pad below that leaf."""
    last = int(seg.roots[-1])
    words = seg.nodes[last:]
    cut = words.size - 3  # the last depth-2 subtree: internal node + its two leaves (pre-order tail)
    leaf = encode_nodes([0], [0], [int(rng.integers(-3000, 3001))])
    nodes = np.concatenate([seg.nodes[:last], words[:cut], leaf]).astype(np.uint32)
    r = (nodes.astype(np.int64) >> 20)
    fixed = [((int(x) & 0xFFFFF) | ((int(ri) if last + i + int(ri) < nodes.size else 0) << 20))
             for i, (x, ri) in enumerate(zip(nodes[last:], r[last:]))]
    nodes[last:] = np.array(fixed, dtype=np.uint32)
    return FixedSegment(nodes, seg.roots, seg.n_trees, seg.weight, seg.label)


def layout_blobs(signed: bool = True) -> dict[str, bytes]:
    """Blobs of layout_forest()'s updates in the heap layout (mixed) and the pair layout (base
    identity SMALL_BASE_ID, test key)."""
    fp = layout_forest()
    abi = BaseAbi.from_forest(fp)
    out = {}
    for name, forest in (("heap", fp), ("pair", fp.with_layout("pair"))):
        prev = bytes(32)
        for i in (1, 2):
            x = np.random.default_rng(i).integers(-2000, 2001, size=(3, 3))
            y = type(fp).from_words(fp.segments[: i + 1], fp.input_frac_bits, fp.leaf_frac_bits).predict_q(x)
            out[f"{name}{i}"] = write_segment_blob(fp.segments[i], abi, i, security_counter=9, base_id=SMALL_BASE_ID,
                                                   key=test_key() if signed else None, tests_x=x, tests_y=y,
                                                   tables=forest.tables[i], device_id=TEST_DEVICE_ID, n_blobs=2,
                                                   prev_sig=prev)
            prev = link(out[f"{name}{i}"])
    return out


def write_seeds(out_dir: Path) -> list[Path]:
    """Valid blobs of several shapes (signed with test_key() or unsigned, 1..16 features) for the
    fuzzer; their base identity is SMALL_BASE_ID (the fuzzer's device trusts it)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, (signed, nf) in enumerate([(True, 3), (False, 3), (True, 16), (True, 1)]):
        fp = random_forest(100 + k, n_features=nf, n_updates=2, update_depth=4 + k % 2, weights=(1, 3))
        prev = bytes(32)
        for i, seg in enumerate(fp.segments[1:], start=1):
            abi = BaseAbi.from_forest(fp)
            x = np.random.default_rng(k).integers(-2000, 2001, size=(2 + k, nf))
            blob = write_segment_blob(seg, abi, i, security_counter=5 + k, base_id=SMALL_BASE_ID,
                                      key=test_key() if signed else None, tests_x=x,
                                      tests_y=type(fp).from_words(fp.segments[: i + 1], fp.input_frac_bits,
                                                                  fp.leaf_frac_bits).predict_q(x),
                                      device_id=TEST_DEVICE_ID, n_blobs=2, prev_sig=prev)
            prev = link(blob)
            paths.append(out_dir / f"seed{k}_{i}.fgsb")
            paths[-1].write_bytes(blob)
    for name, blob in layout_blobs().items():  # the pair and heap layouts (docs/blob-format.md, "Layouts")
        paths.append(out_dir / f"seed_{name}.fgsb")
        paths[-1].write_bytes(blob)
    blob, _ = small_blob(7, signed=False, n_tests=0)
    (out_dir / "seed_small.fgsb").write_bytes(blob)
    paths.append(out_dir / "seed_small.fgsb")
    assert all(split_image(p.read_bytes()) for p in paths)
    local = write_segment_blob(random_segment(np.random.default_rng(9), 2, 3, 3), BaseAbi(3, (8, 8, 8), 10), 1,
                               security_counter=6, base_id=SMALL_BASE_ID, local_key=test_unit().board_key,
                               tests_x=np.zeros((1, 3)), tests_y=[0], device_id=TEST_DEVICE_ID, band=1)
    (out_dir / "seed_local.fgsb").write_bytes(local)  # device-sealed (sig_kind 2)
    paths.append(out_dir / "seed_local.fgsb")
    for name, revoke in (("rot_add", ()), ("rot_revoke_signer", (test_key().key_id,))):
        paths.append(out_dir / f"{name}.fgrr")
        paths[-1].write_bytes(rotation_record(test_key(), new_key(), TEST_DEVICE_ID, 5, revoke))
    paths.append(out_dir / "unit.fgpr")
    paths[-1].write_bytes(test_unit().record())
    return paths


def small_order_encodings() -> list[tuple[str, bytes]]:
    """Every 32-byte encoding of the 8 points of small order (the torsion subgroup): the canonical one of
    each point, the sign bit set on the two with x = 0, and y + p wherever it stays below 2^255."""
    p = 2**255 - 19
    out = []
    for y in SMALL_ORDER_Y:
        for sign in (0, 1):
            if sign and y in (1, p - 1) or not sign or y not in (1, p - 1):
                out.append((f"y={_short(y)}{' x<0' if sign else ''}", (y | sign << 255).to_bytes(32, "little")))
        if y + p < 2**255:
            for sign in (0, 1):
                out.append((f"y={_short(y)}+p{' x<0' if sign else ''}", ((y + p) | sign << 255).to_bytes(32, "little")))
    return out


def _short(y: int) -> str:
    p = 2**255 - 19
    return {0: "0", 1: "1", p - 1: "p-1"}.get(y, f"{y:#x}"[:8] + "…")


def ed25519_edge_cases() -> list[tuple[str, bytes, bytes, bytes]]:
    """(case, public key, signature, message) of the strict rules' edge cases: small-order A and R in every
    encoding (with S = 0, the forgery a bare cofactored check accepts), non-canonical A, R and S, and the
    mixed-order R and A that only the key holder can make (cofactored and cofactorless checks differ)."""
    import hashlib

    from forestgen.update.signing import GROUP_ORDER as L
    from forestgen.update.signing import base_point_mul, point_add

    key = test_key()
    msg = b"forestgen edge case"
    good = key.sign(msg)
    identity = (1).to_bytes(32, "little")
    cases = [("valid signature", key.public_key, good, msg)]
    for name, enc in small_order_encodings():
        cases.append((f"small-order A {name}, R = identity, S = 0", enc, identity + bytes(32), msg))
        cases.append((f"small-order R {name}, S = 0", key.public_key, enc + bytes(32), msg))
    p = 2**255 - 19
    for y in (2, 3, 4):  # y + p: non-canonical encodings of y = 2, 3, 4 (the curve may have no point there)
        enc = (y + p).to_bytes(32, "little")
        cases.append((f"non-canonical A y={y}+p", enc, good, msg))
        cases.append((f"non-canonical R y={y}+p", key.public_key, enc + good[32:], msg))
    a_nc = (int.from_bytes(key.public_key, "little") ^ (1 << 255)).to_bytes(32, "little")
    cases.append(("A with its sign bit flipped (another point)", a_nc, good, msg))
    s = int.from_bytes(good[32:], "little")
    cases.append(("S + L (malleated)", key.public_key, good[:32] + (s + L).to_bytes(32, "little"), msg))
    cases.append(("S = L", key.public_key, good[:32] + L.to_bytes(32, "little"), msg))
    cases.append(("S = 2^256 - 1", key.public_key, good[:32] + bytes([255]) * 32, msg))
    # the key holder's signatures with a small-order component: a point of order 8 added to R or to A
    order8 = SMALL_ORDER_Y[3].to_bytes(32, "little")
    a = int.from_bytes(hashlib.sha256(b"edge a").digest(), "little") % L
    r = int.from_bytes(hashlib.sha256(b"edge r").digest(), "little") % L
    A, R = base_point_mul(a), point_add(base_point_mul(r), order8)
    h = int.from_bytes(hashlib.sha512(R + A + msg).digest(), "little") % L
    cases.append(("mixed-order R = [r]B + T8 (key holder)", A, R + ((r + h * a) % L).to_bytes(32, "little"), msg))
    A8, R0 = point_add(A, order8), base_point_mul(r)
    for k in range(64):  # a message whose h is not a multiple of 8: the torsion part of [h]A8 stays
        m = msg + bytes([k])
        h = int.from_bytes(hashlib.sha512(R0 + A8 + m).digest(), "little") % L
        if h % 8:
            break
    cases.append(("mixed-order A = [a]B + T8 (key holder)", A8, R0 + ((r + h * a) % L).to_bytes(32, "little"), m))
    return cases
