"""The one output writer: atomic single files and export folders written as one complete set."""

import json
import os
import random
import signal
import stat
import subprocess
import time

import pytest

from forestgen.codegen.export import export, export_files, export_forest, previous_set
from forestgen.core import outputs
from forestgen.core.cbuild import WARNING_FLAGS
from forestgen.core.errors import ForestgenError, OutputError
from forestgen.fixed.fixedpoint import quantize

from helpers import gait_like, hybrid, sk_trees


@pytest.fixture(scope="module")
def forests():
    """Two small quantized forests: A with 3 update segments, B with 1 (different hashes)."""
    X, y = gait_like(200)
    _, base = sk_trees(X, y, n=3, depth=4)
    ups = [sk_trees(X[30 * k:30 * k + 60], y[30 * k:30 * k + 60], n=2, depth=4, seed=k + 1)[1] for k in range(3)]
    fa = quantize(hybrid([(base, 1, "base")] + [(u, 1, f"u{k}") for k, u in enumerate(ups)], X), X_train=X)
    fb = quantize(hybrid([(base, 1, "base"), (ups[0], 2, "u0")], X), X_train=X)
    assert fa.model_hash != fb.model_hash
    return fa, fb


UNIT = bytes.fromhex("f0e1d2c3b4a5968778695a4b3c2d1e0f")  # the unit the test releases are for


def _set(fp, name="m"):
    from forestgen.update.blob import blob_files

    return export_files(fp, name, extra_files={f"{name}_blobs/{k}": v
                                               for k, v in blob_files(fp, security_counter=1, device_id=UNIT).items()})


def _tree(folder):
    """relative path -> bytes of every file under ``folder`` (folders as keys ending in '/')."""
    out = {}
    for root, dirs, files in os.walk(folder):
        for f in files:
            p = os.path.join(root, f)
            out[os.path.relpath(p, folder)] = open(p, "rb").read()
    return out


def _as_bytes(files):
    return {k: v.encode() if isinstance(v, str) else v for k, v in files.items()}


# ---------------------------------------------------------------------- write_atomic
def test_write_atomic_mode_follows_umask_and_fsyncs(tmp_path, monkeypatch):
    synced = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real(fd)))
    old = os.umask(0o027)
    try:
        p = outputs.write_atomic(tmp_path / "a.json", "x")
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(p).st_mode) == 0o640 and p.read_text() == "x"
    assert len(synced) == 2  # the file and its folder
    assert [q.name for q in tmp_path.iterdir()] == ["a.json"]
    old = os.umask(0)
    try:
        key = outputs.write_atomic(tmp_path / "k.pem", b"secret", mode=0o600)  # exact, whatever the umask
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(key).st_mode) == 0o600
    key.unlink()


def test_write_atomic_refuses_non_regular_targets_and_keeps_them(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    real = tmp_path / "real.txt"
    real.write_text("keep")
    link = tmp_path / "link.txt"
    link.symlink_to(real)
    (tmp_path / "dir").mkdir()
    for target, why in [(fifo, "not a regular file"), (link, "symlink"), (tmp_path / "dir", "a folder"),
                        (tmp_path / "missing" / "x", "does not exist")]:
        with pytest.raises(OutputError, match=why):
            outputs.write_atomic(target, b"new")
        with pytest.raises(OutputError, match=why):
            outputs.check_output(target)
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode) and link.is_symlink() and real.read_text() == "keep"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir", "fifo", "link.txt", "real.txt"]


def test_write_atomic_failure_keeps_the_old_file(tmp_path, monkeypatch):
    p = tmp_path / "r.md"
    p.write_text("old")

    def boom(*a):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OutputError, match="No space left on device"):
        outputs.write_atomic(p, "new")
    assert p.read_text() == "old" and [q.name for q in tmp_path.iterdir()] == ["r.md"]


def test_dev_full_is_refused_in_one_line():
    proc = subprocess.run(["python3", "-c", "import sys; from forestgen.core.outputs import write_atomic\n"
                           "from forestgen.core.errors import OutputError\ntry: write_atomic('/dev/full', 'x')\n"
                           "except OutputError as e: print(e); sys.exit(2)"], capture_output=True, text=True)
    assert proc.returncode == 2 and "not a regular file" in proc.stdout
    assert stat.S_ISCHR(os.lstat("/dev/full").st_mode)


# ---------------------------------------------------------------------- export sets
def test_reexport_removes_stale_files_and_keeps_other_entries(forests, tmp_path):
    fa, fb = forests
    out = tmp_path / "out"
    export_forest(fa, out, "m", extra_files=_set(fa))  # 3 blobs
    export_forest(fb, out, "other")  # a second model in the same folder
    (out / "notes.txt").write_text("mine")
    (out / "sub").mkdir()
    (out / "sub" / "x").write_text("x")
    assert sorted(os.listdir(out / "m_blobs")) == ["segment_0001.fgsb", "segment_0002.fgsb", "segment_0003.fgsb"]
    export_forest(fb, out, "m", extra_files={k: v for k, v in _set(fb).items() if "_blobs/" in k})
    assert sorted(os.listdir(out / "m_blobs")) == ["segment_0001.fgsb"]  # stale 0002/0003 gone
    assert (out / "notes.txt").read_text() == "mine" and (out / "sub" / "x").read_text() == "x"
    assert json.loads((out / "other.json").read_text())["model_hash"] == fb.model_hash
    assert json.loads((out / "m.json").read_text())["files"] == sorted(_set(fb))
    export_forest(fb, out, "m")  # without blobs: NAME_blobs/ is stale as a whole
    assert not (out / "m_blobs").exists() and (out / "other.c").exists()
    assert not [p for p in tmp_path.iterdir() if p.name != "out"]  # no stage/old folders left


def test_failed_set_write_leaves_the_old_set(forests, tmp_path, monkeypatch):
    fa, fb = forests
    out = tmp_path / "out"
    export_forest(fa, out, "m", extra_files=_set(fa))
    before = _tree(out)
    real, calls = outputs._create, []

    def create(path, data):
        calls.append(path)
        if len(calls) == 4:
            raise OSError(28, "No space left on device")
        real(path, data)
    monkeypatch.setattr(outputs, "_create", create)
    with pytest.raises(OutputError, match="No space left"):
        export_forest(fb, out, "m", extra_files=_set(fb))
    assert _tree(out) == before and os.listdir(tmp_path) == ["out"]


def test_blob_failure_and_blobs_path_that_is_a_file_change_nothing(forests, tmp_path):
    fa, fb = forests
    out = tmp_path / "out"
    export(fa, out, name="m", blobs=True, device_id=UNIT)
    before = _tree(out)
    with pytest.raises(ForestgenError, match="no update segments"):
        export(_base_only(fb), out, name="m", blobs=True, device_id=UNIT)
    assert _tree(out) == before
    f = tmp_path / "o2"
    f.mkdir()
    (f / "m_blobs").write_text("a file")
    with pytest.raises(OutputError, match="m_blobs exists and is not a folder"):
        export(fa, f, name="m", blobs=True, device_id=UNIT)
    assert os.listdir(f) == ["m_blobs"] and (f / "m_blobs").read_text() == "a file"


def _base_only(fp):
    from forestgen.fixed.fixedpoint import FixedPointForest

    return FixedPointForest.from_words(fp.segments[:1], fp.input_frac_bits, fp.leaf_frac_bits)


def test_crash_leftovers_are_removed_and_a_missing_folder_is_restored(forests, tmp_path):
    fa, fb = forests
    out = tmp_path / "out"
    export_forest(fa, out, "m")
    (tmp_path / ".out.forestgen-stage-dead").mkdir()
    (tmp_path / ".out.forestgen-stage-dead" / "m.h").write_text("half")
    os.rename(out, tmp_path / ".out.forestgen-old-dead")  # killed between the two fallback renames
    with outputs.set_lock(out, exclusive=True) as real:
        outputs._recover(real)
    assert json.loads((out / "m.json").read_text())["model_hash"] == fa.model_hash
    assert os.listdir(tmp_path) == ["out"]


def test_refuses_the_current_folder_and_symlinked_set_files(forests, tmp_path, monkeypatch):
    fa, _ = forests
    monkeypatch.chdir(tmp_path)
    with pytest.raises(OutputError, match="current folder"):
        export_forest(fa, ".", "m")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "m.h").symlink_to(tmp_path / "elsewhere.h")
    with pytest.raises(OutputError, match="symlink"):
        export_forest(fa, tmp_path / "out", "m")


def test_c_source_refuses_the_header_of_another_export(forests, tmp_path):
    fa, fb = forests
    a, b = export_forest(fa, tmp_path / "a", "m"), export_forest(fb, tmp_path / "b", "m")
    a.header.write_bytes(b.header.read_bytes())  # NAME.h of B beside NAME.c of A
    proc = subprocess.run(["gcc", *WARNING_FLAGS, "-c", "-I", str(tmp_path / "a"), str(a.source), "-o",
                           str(tmp_path / "m.o")], capture_output=True, text=True)
    assert proc.returncode != 0 and "m.h is not the header exported with this m.c" in proc.stderr
    proc = subprocess.run(["gcc", *WARNING_FLAGS, "-c", "-I", str(tmp_path / "b"), str(b.source), "-o",
                           str(tmp_path / "m.o")], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


# ---------------------------------------------------------------------- concurrency + SIGKILL
def _snapshot(out):
    """The set seen through one folder handle, as a lock-free reader does (outputs' doc): None when the
    handle is no longer ``out`` after reading (an old folder being deleted: read again)."""
    try:
        fd = os.open(out, os.O_RDONLY | os.O_DIRECTORY)
    except FileNotFoundError:
        return None
    try:
        names = os.listdir(fd)
        files = {}
        for n in names:
            st = os.stat(n, dir_fd=fd)
            if stat.S_ISDIR(st.st_mode):
                sub = os.open(n, os.O_RDONLY | os.O_DIRECTORY, dir_fd=fd)
                try:
                    for m in os.listdir(sub):
                        g = os.open(m, os.O_RDONLY, dir_fd=sub)
                        files[f"{n}/{m}"] = _read_fd(g)
                finally:
                    os.close(sub)
            else:
                files[n] = _read_fd(os.open(n, os.O_RDONLY, dir_fd=fd))
        return files if os.fstat(fd).st_ino == os.stat(out).st_ino else None
    except FileNotFoundError:
        return None
    finally:
        os.close(fd)


def _read_fd(fd):
    with os.fdopen(fd, "rb") as fh:
        return fh.read()


def test_parallel_exports_and_sigkills_leave_the_old_or_the_new_complete_set(forests, tmp_path):
    fa, fb = forests
    sets = [_as_bytes(_set(fa)), _as_bytes(_set(fb))]
    user = {"user.txt": b"not forestgen's"}
    out = tmp_path / "out"
    outputs.write_set(out, sets[0], previous_set("m"))
    (out / "user.txt").write_bytes(user["user.txt"])
    valid = [{**s, **user} for s in sets]
    rng = random.Random(0)
    killed = completed = snapshots = rounds = 0
    # at least 20 rounds, and on until 5 exports were killed mid-way and 20 completed: how many a round
    # kills depends on the machine's load, so the count of rounds does, not the verdict
    while rounds < 20 or killed < 5 or completed < 20:
        assert rounds < 500, f"{rounds} rounds: only {killed} exports killed mid-way, {completed} completed"
        rounds += 1
        kids = []
        for k in range(4):
            pid = os.fork()
            if pid == 0:  # child: one export of A or B, then exit without cleanup
                try:
                    outputs.write_set(out, sets[k % 2], previous_set("m"))
                finally:
                    os._exit(0)
            kids.append(pid)
        deadline = time.monotonic() + rng.uniform(0.0, 0.03)
        victims = set(rng.sample(kids, 2))
        while True:
            snap = _snapshot(out)  # a lock-free reader at some instant
            if snap is not None:
                snapshots += 1
                assert snap in valid, "a reader saw a mix of two sets"
            if time.monotonic() >= deadline:
                break
        for pid in victims:
            os.kill(pid, signal.SIGKILL)
        for pid in kids:
            _, status = os.waitpid(pid, 0)
            killed += os.WIFSIGNALED(status)
            completed += os.WIFEXITED(status)
        assert _tree(out) in valid  # after the round: one complete set, the user's file kept
    print(f"{rounds} rounds x 4 exporters: {killed} SIGKILLed mid-export, {completed} completed, {snapshots} lock-free "
          "snapshots, 0 mixes")
    assert snapshots > 0
    outputs.write_set(out, sets[1], previous_set("m"))  # the next export cleans up after killed ones
    assert _tree(out) == valid[1] and os.listdir(tmp_path) == ["out"]
