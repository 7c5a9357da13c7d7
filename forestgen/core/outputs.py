"""The one way forestgen writes files: single files atomically, export folders as one complete set
(and reads its inputs with a size bound: :func:`read_bounded`).

``write_atomic(path, data)`` — every single output (model files, reports, JSON, blobs, plots):

* the bytes go to a new temp file in the same folder (``O_CREAT|O_EXCL``, mode ``0666 & ~umask``, not
  mkstemp's 0600), are ``fsync``'ed, renamed over ``path`` and the folder is ``fsync``'ed: after a crash
  ``path`` holds the old or the new content, never a part;
* ``path`` must be a regular file or absent: a device (``/dev/full``), a folder, a FIFO or a symlink is
  refused with :class:`~forestgen.core.errors.OutputError` (a symlink is never followed or replaced silently);
* every ``OSError`` becomes one ``OutputError`` line.

``check_output(path)`` runs the same checks and creates (and removes) a probe file, so a command can
refuse a bad ``--out`` *before* it trains.

``write_set(out_dir, files, previous)`` — an export folder (docs/architecture.md, "Export sets"):

1. ``flock(LOCK_EX)`` on the parent folder (concurrent exports into it wait for each other; readers of
   an export take ``LOCK_SH`` through :func:`set_lock`); leftovers of a crashed export of this folder
   (``.DIR.forestgen-*``) are removed first;
2. every file of the new set is written and fsync'ed into a sibling stage folder
   ``.DIR.forestgen-stage-*``; the folder's other entries (other models' sets, the user's files) are
   hard-linked in, except the entries of the previous set that the new set no longer has (stale files:
   ``previous(out_dir)`` names them);
3. the stage and ``DIR`` are exchanged in one step (``renameat2(RENAME_EXCHANGE)``; where the file system
   cannot, two renames, and the next run puts the old folder back if it finds ``DIR`` missing); the old
   folder is deleted.

So at every instant ``DIR`` holds the complete old set or the complete new set; a killed export leaves
the old set (and a stage folder the next run removes). A reader sees one set if it holds
``set_lock(DIR)`` (forestgen's readers do) or, lock-free, reads through one folder handle and checks
afterwards that the handle is still ``DIR`` (same inode; else it read an old folder being deleted and reads
again). A C build that mixes ``NAME.h`` and ``NAME.c`` of two exports stops at an ``#error``. ``DIR`` itself must not be the current folder or a
mount point (it is renamed).
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import os
import secrets
import shutil
import stat
from pathlib import Path
from typing import Callable, Iterable, Iterator, Mapping

from .errors import OutputError

Data = bytes | str
_LEFTOVER = ".forestgen-"


def _as_bytes(data: Data) -> bytes:
    return data.encode("utf-8") if isinstance(data, str) else bytes(data)


def _fail(path: Path | str, exc: OSError) -> OutputError:
    return OutputError(f"cannot write {path}: {exc.strerror or exc}")


def _check_target(path: Path) -> None:
    """Refuse to replace anything but a regular file (never follows a symlink)."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    except OSError as exc:
        raise _fail(path, exc) from exc
    if stat.S_ISLNK(st.st_mode):
        raise OutputError(f"{path} is a symlink; refusing to replace it (give the real path)")
    if not stat.S_ISREG(st.st_mode):
        kind = "a folder" if stat.S_ISDIR(st.st_mode) else "not a regular file"
        raise OutputError(f"{path} is {kind}; refusing to replace it")


def _folder(path: Path) -> Path:
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise OutputError(f"cannot write {path}: folder {folder} does not exist")
    return folder


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _create(path: Path, data: bytes, mode: int | None = None) -> None:
    """Write a new file (must not exist) with mode 0666 & ~umask (or exactly ``mode``) and fsync it."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC | os.O_NOFOLLOW,
                 0o666 if mode is None else mode & 0o666)
    try:
        if mode is not None:
            os.fchmod(fd, mode)
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    finally:
        os.close(fd)


def _temp_name(folder: Path, name: str, kind: str) -> Path:
    return folder / f".{name}{_LEFTOVER}{kind}-{secrets.token_hex(4)}"


def write_atomic(path: str | os.PathLike, data: Data, mode: int | None = None) -> Path:
    """Write ``data`` (bytes, or str as UTF-8) to ``path`` atomically (see the module doc); ``mode``
    (e.g. 0o600 for a private key) sets the file's exact mode instead of 0666 & ~umask."""
    path = Path(path)
    _check_target(path)
    folder = _folder(path)
    tmp = _temp_name(folder, path.name, "tmp")
    try:
        _create(tmp, _as_bytes(data), mode)
        os.replace(tmp, path)
        _fsync_dir(folder)
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise _fail(path, exc) from exc
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def check_output(path: str | os.PathLike) -> Path:
    """Fail now (OutputError) if ``write_atomic(path, ...)`` would fail for the path or its folder."""
    path = Path(path)
    _check_target(path)
    probe = _temp_name(_folder(path), path.name, "probe")
    try:
        _create(probe, b"\0")
    except OSError as exc:
        raise _fail(path, exc) from exc
    finally:
        with contextlib.suppress(OSError):
            os.unlink(probe)
    return path


def check_stem(out: str | os.PathLike) -> Path:
    """``out`` as the stem of files ``OUT.<suffix>`` a command writes (a key pair, a provisioning record):
    OutputError when it is empty, ends in a separator, names an existing folder, device or symlink
    (``--out /dev/full`` must not write ``/dev/full.pem``), lies in ``/dev`` or ``/proc``, or its folder is
    missing."""
    text = os.fspath(out)
    base = Path(text)
    if not text or text.endswith(os.sep) or base.name in ("", ".", ".."):
        raise OutputError(f"--out {text!r} is not a file stem (give e.g. keys/clinic)")
    if os.path.lexists(base) and (base.is_symlink() or not base.is_file()):
        raise OutputError(f"--out {base} is an existing folder, device or link, not a file stem")
    if not base.parent.is_dir():
        raise OutputError(f"cannot write {base}.*: folder {base.parent} does not exist")
    if any(base.parent.resolve().is_relative_to(d) for d in ("/dev", "/proc", "/sys")):
        raise OutputError(f"--out {base}: {base.parent} is a system folder, not a place for files")
    return base


def check_output_dir(folder: str | os.PathLike) -> Path:
    """Fail now (OutputError) if ``folder`` cannot be created or written (probe file in it or in its
    nearest existing ancestor, which ``mkdir -p`` would write)."""
    folder = Path(folder)
    if os.path.lexists(folder) and not folder.is_dir():
        raise OutputError(f"{folder} exists and is not a folder; give a folder path")
    probe_in = folder.absolute()
    while not probe_in.exists() and probe_in != probe_in.parent:
        probe_in = probe_in.parent
    if not probe_in.is_dir():
        raise OutputError(f"cannot create folder {folder}: {probe_in} is not a folder")
    check_output(probe_in / ".forestgen-probe")
    return folder


# ---------------------------------------------------------------------- export sets
def _set_dir(out_dir: str | os.PathLike) -> Path:
    if os.path.islink(out_dir):
        raise OutputError(f"--out {out_dir} is a symbolic link; give the folder itself (an export never follows a link)")
    out = Path(os.path.realpath(out_dir))
    if out.exists() and not out.is_dir():
        raise OutputError(f"--out {out_dir} exists and is not a folder; give a folder path")
    if out.exists() and os.path.ismount(out):
        raise OutputError(f"--out {out_dir} is a mount point; export into a folder inside it")
    cwd = Path(os.path.realpath(os.getcwd()))
    if cwd == out or out in cwd.parents:
        raise OutputError(f"--out {out_dir} is or contains the current folder; the export folder is replaced "
                          "as a whole, so give a sub-folder")
    return out


def check_set_dir(out_dir: str | os.PathLike, files: Iterable[str] = ()) -> Path:
    """Fail now (OutputError) if :func:`write_set` could not write ``files`` into ``out_dir``."""
    out = _set_dir(out_dir)
    check_output_dir(out.parent)
    if out.is_dir():
        _check_set_entries(out, files)
    return out


@contextlib.contextmanager
def set_lock(out_dir: str | os.PathLike, exclusive: bool = False) -> Iterator[Path]:
    """Hold the export lock of ``out_dir`` (flock on its parent folder; shared for readers, exclusive for
    :func:`write_set`); yields the real folder path."""
    out = _set_dir(out_dir) if exclusive else Path(os.path.realpath(out_dir))
    try:
        if exclusive:
            out.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(out.parent, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    except OSError as exc:
        if not exclusive:  # nothing to read there: the reader reports the missing files itself
            yield out
            return
        raise OutputError(f"cannot create output folder {out_dir}: {exc.strerror}") from exc
    try:
        fcntl.flock(fd, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        yield out
    finally:
        os.close(fd)  # releases the lock


def _recover(out: Path) -> None:
    """Remove leftovers of crashed exports of ``out`` (a missing ``out`` gets its old folder back)."""
    for entry in sorted(out.parent.glob(f".{out.name}{_LEFTOVER}*")):
        if "-old-" in entry.name and not os.path.lexists(out):
            os.rename(entry, out)
        elif entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()


def _carry(src: Path, dst: Path) -> None:
    """Put ``src`` (a file, symlink or folder tree) at ``dst`` by hard links (copies where links fail)."""
    st = os.lstat(src)
    if stat.S_ISDIR(st.st_mode):
        os.mkdir(dst)
        os.chmod(dst, stat.S_IMODE(st.st_mode))
        for child in os.scandir(src):
            _carry(src / child.name, dst / child.name)
    elif stat.S_ISLNK(st.st_mode):
        os.symlink(os.readlink(src), dst)
    elif stat.S_ISREG(st.st_mode):
        try:
            os.link(src, dst, follow_symlinks=False)
        except OSError:
            shutil.copy2(src, dst, follow_symlinks=False)
    else:
        raise OutputError(f"{src} is not a file, folder or symlink; cannot keep it in the new export folder")


_libc = ctypes.CDLL(None, use_errno=True)
_renameat2 = getattr(_libc, "renameat2", None)
if _renameat2 is not None:
    _renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    _renameat2.restype = ctypes.c_int


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step; False where the system or file system cannot."""
    if _renameat2 is None:
        return False
    if _renameat2(-100, os.fsencode(a), -100, os.fsencode(b), 2) == 0:  # AT_FDCWD, RENAME_EXCHANGE
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _check_set_entries(out: Path, files: Iterable[str]) -> None:
    for rel in files:
        parts = Path(rel).parts
        for k in range(1, len(parts) + 1):
            p = out.joinpath(*parts[:k])
            if k == len(parts):
                _check_target(p)
            elif os.path.islink(p) or (os.path.lexists(p) and not p.is_dir()):
                raise OutputError(f"{p} exists and is not a folder; remove it or choose another --name/--out")


def write_set(out_dir: str | os.PathLike, files: Mapping[str, Data],
              previous: Callable[[Path], Iterable[str]] = lambda out: ()) -> list[Path]:
    """Replace the set of ``files`` (relative path -> content) in ``out_dir`` as one step (module doc).

    ``previous(out)`` (called under the lock) names the top-level entries of the set being replaced; those
    the new set lacks are dropped (stale files). Returns the paths written."""
    for rel in files:
        if Path(rel).is_absolute() or ".." in Path(rel).parts or not Path(rel).parts:
            raise OutputError(f"export file name {rel!r} must be a relative path inside the folder")
    blobs = {rel: _as_bytes(data) for rel, data in files.items()}
    with set_lock(out_dir, exclusive=True) as out:
        stage = _temp_name(out.parent, out.name, "stage")
        try:
            _recover(out)
            _check_set_entries(out, blobs)
            top = {Path(rel).parts[0] for rel in blobs}
            drop = top | set(previous(out))
            os.mkdir(stage)  # 0777 & ~umask, or the mode of the folder it replaces
            if out.exists():
                os.chmod(stage, stat.S_IMODE(os.stat(out).st_mode))
            if out.exists():
                for entry in os.scandir(out):
                    if entry.name not in drop:
                        _carry(out / entry.name, stage / entry.name)
            for rel, data in blobs.items():
                target = stage / rel
                for d in reversed(target.relative_to(stage).parents[:-1]):
                    (stage / d).mkdir(exist_ok=True)
                _create(target, data)
            for d in {(stage / rel).parent for rel in blobs} | {stage}:
                _fsync_dir(d)
            if not out.exists():
                os.rename(stage, out)
            elif _exchange(stage, out):
                shutil.rmtree(stage)
            else:
                old = _temp_name(out.parent, out.name, "old")
                os.rename(out, old)
                os.rename(stage, out)
                shutil.rmtree(old)
            _fsync_dir(out.parent)
        except OSError as exc:
            raise OutputError(f"cannot write the export set in {out_dir}: {exc.strerror or exc}") from exc
        finally:
            if os.path.lexists(stage):  # a failed stage, or the old folder after the exchange
                shutil.rmtree(stage, ignore_errors=True)
    return [out / rel for rel in blobs]



# ---------------------------------------------------------------------- bounded reads
def read_bounded(path: str | os.PathLike, limit: int, what: str = "file",
                 error: type[Exception] = OutputError) -> bytes:
    """The bytes of the regular file ``path`` if it holds at most ``limit`` bytes, else ``error``
    (``inspect /dev/zero`` or a huge file never reads without end)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC | os.O_NONBLOCK)
    except FileNotFoundError:
        raise error(f"cannot read {what} {path}: it does not exist") from None
    except OSError as exc:
        raise error(f"cannot read {what} {path}: {exc.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise error(f"{what} {path} is not a regular file")
        if st.st_size > limit:
            raise error(f"{what} {path} has {st.st_size} bytes, more than the {limit} a {what} may have")
        with os.fdopen(fd, "rb", closefd=False) as fh:
            data = fh.read(limit + 1)
        if len(data) > limit:
            raise error(f"{what} {path} grew past {limit} bytes while being read")
        return data
    except OSError as exc:
        raise error(f"cannot read {what} {path}: {exc.strerror}") from None
    finally:
        os.close(fd)
