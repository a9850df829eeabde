"""Output folders: claimed before any compute, locked for the whole run, replaced in one step.

Why each piece exists:

- :func:`claim_output` runs before the optimiser starts, so an impossible ``--out`` (a file,
  a path under a file, a folder without write permission) costs one line and exit 2, not an
  optimisation and a traceback.  It takes an exclusive ``flock`` on ``.NAME.lock`` beside the
  folder and holds it until the run has written its results: a second process aimed at the
  same folder is refused with the folder and the holder's pid instead of silently racing it.
  The lock file lives beside the folder, not in it, because the folder itself is swapped.
- :func:`write_outputs` never changes a folder file by file.  It builds the complete new
  folder as ``.NAME.jaxseq-new.PID`` beside it (the files of the old one it keeps are hard
  links), then exchanges the two with one ``renameat2(RENAME_EXCHANGE)``: at every instant
  ``NAME`` is either the whole old folder or the whole new one.  Where the exchange is not
  available it renames the old folder to ``.NAME.jaxseq-old.PID`` and the new one in; a
  process killed between the two renames leaves no ``NAME``, and :func:`recover` puts the
  old one back.
- :func:`recover` runs under the lock before every write and at every claim: it removes what
  a killed write left beside the folder (its staging folder, the swapped-out old folder, the
  ``.NAME.xxxxxxxx`` temp folders of earlier jaxseq versions).
- A run owns its folder: files an earlier run (or ``jaxseq export``) left there and the new
  run does not write are removed by the swap and named in a note, so a summary never sits
  beside the robot programs of another tour.  A non-empty folder without any jaxseq result
  marker is refused instead: ``--out ~`` must not empty a home folder.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import os
import pathlib
import re
import shutil

# a folder holding one of these was written by jaxseq (run, init, sweep)
RESULT_MARKERS = ("summary.json", "sweep.json", "checkpoint.pkl")
KEEP_ALL = None  # write_outputs(keep=KEEP_ALL): add files to the folder, keep everything else
_RENAME_EXCHANGE = 2  # linux/fs.h
_AT_FDCWD = -100
_ATOMIC_TMP = re.compile(r"^\..+\.\d+\.tmp$")  # write_file_atomic's temp names
_held: dict[pathlib.Path, int] = {}  # folders this process has locked -> lock file descriptor


class OutputError(RuntimeError):
    """The output folder cannot be used; raised before any compute, nothing written."""


def _lock_path(out_dir: pathlib.Path) -> pathlib.Path:
    return out_dir.parent / f".{out_dir.name}.lock"


def _leftover_re(out_dir: pathlib.Path) -> re.Pattern:
    """Names of what a killed write leaves beside ``out_dir``: this module's staging and
    swapped-out folders, and the ``tempfile.mkdtemp`` folders of earlier versions."""
    name = re.escape(out_dir.name)
    return re.compile(rf"^\.{name}\.(jaxseq-(new|old)\.\d+|[a-z0-9_]{{8}})$")


def _key(out_dir) -> pathlib.Path:
    return pathlib.Path(os.path.abspath(out_dir))


def _check_path(out_dir: pathlib.Path) -> None:
    """One-line :class:`OutputError` when ``out_dir`` cannot become a folder we can write."""
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputError(f"{out_dir}: exists and is a file, not a folder")
    for p in out_dir.parents:
        if p.exists():
            if not p.is_dir():
                raise OutputError(f"{out_dir}: {p} is a file, not a folder")
            break
    try:
        out_dir.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{out_dir}: cannot create {out_dir.parent} ({e.strerror})") from None
    for p in (out_dir.parent, out_dir):
        if p.is_dir() and not os.access(p, os.W_OK | os.X_OK):
            raise OutputError(f"{out_dir}: cannot write into {p} (permission denied)")


def _foreign(out_dir: pathlib.Path) -> list[str]:
    """The entries of a non-empty ``out_dir`` that holds no jaxseq result marker (else [])."""
    if not out_dir.is_dir():
        return []
    names = sorted(os.listdir(out_dir))
    if not names or any(m in names for m in RESULT_MARKERS):
        return []
    return names


@contextlib.contextmanager
def output_lock(out_dir):
    """Hold the exclusive lock of ``out_dir`` (re-entrant within this process).

    A lock held by another process is an :class:`OutputError` naming the folder and that
    process's pid (written into the lock file by its holder)."""
    key = _key(out_dir)
    if key in _held:
        yield
        return
    lock = _lock_path(key)
    try:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        raise OutputError(f"{out_dir}: cannot write into {key.parent} ({e.strerror})") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        pid = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        raise OutputError(f"{out_dir}: in use by another jaxseq process (pid {pid}); "
                          "wait for it to finish or choose another --out") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    _held[key] = fd
    try:
        yield
    finally:
        del _held[key]
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


@contextlib.contextmanager
def claim_output(out_dir, owned: bool = True):
    """Check, lock and tidy ``out_dir`` before a run computes anything; hold it until the
    run has written its results.  ``owned``: the run replaces the folder's contents, so a
    non-empty folder that holds no jaxseq result is refused (see the module docstring)."""
    out_dir = pathlib.Path(out_dir)
    _check_path(out_dir)
    with output_lock(out_dir):
        recover(out_dir)
        if owned and (names := _foreign(out_dir)):
            shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
            raise OutputError(f"{out_dir}: not empty and holds no jaxseq results ({shown}); "
                              "choose a new or empty folder")
        yield out_dir


def recover(out_dir) -> None:
    """Undo a killed write beside ``out_dir`` (call under its lock): put a swapped-out old
    folder back where the new one never arrived, then remove every leftover."""
    out_dir = pathlib.Path(out_dir)
    if not out_dir.parent.is_dir():
        return
    pattern = _leftover_re(out_dir)
    left = sorted(p for p in out_dir.parent.iterdir() if pattern.match(p.name))
    if not out_dir.exists():
        old = [p for p in left if ".jaxseq-old." in p.name]
        if old:
            os.rename(old[0], out_dir)
            left.remove(old[0])
    if out_dir.is_dir():  # a killed write_file_atomic (the sweep's checkpoint) leaves its temp file inside
        left += [p for p in out_dir.iterdir() if _ATOMIC_TMP.match(p.name)]
    for p in left:
        shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()


def _fsync_dir(path: pathlib.Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_file_atomic(path: pathlib.Path, data: bytes) -> None:
    """Replace one file by ``data`` with a rename: readers see the old or the new bytes."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _exchange(a: pathlib.Path, b: pathlib.Path) -> bool:
    """Swap two paths atomically (Linux ``renameat2``); False where that is unsupported."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _link_or_copy(src: pathlib.Path, dst: pathlib.Path) -> None:
    def one(s, d):
        try:
            os.link(s, d)
        except OSError:
            shutil.copy2(s, d)

    if src.is_dir() and not src.is_symlink():
        shutil.copytree(src, dst, symlinks=True, copy_function=one)
    elif src.is_symlink():
        os.symlink(os.readlink(src), dst)
    else:
        one(src, dst)


def write_outputs(out_dir, files: dict, keep=KEEP_ALL) -> list[str]:
    """Make ``out_dir`` hold ``files`` (``{name: bytes | str}``) in one atomic step.

    ``keep``: names of the old folder's entries to carry over (``KEEP_ALL``: all of them,
    as ``jaxseq export`` adds programs to a run folder); the others are removed with the
    swap, and their names are returned (for the caller's note).  Takes the folder's lock
    unless this process holds it."""
    out_dir = pathlib.Path(out_dir)
    _check_path(out_dir)
    with output_lock(out_dir):
        recover(out_dir)
        old = sorted(os.listdir(out_dir)) if out_dir.is_dir() else []
        kept = [n for n in old if n not in files and (keep is KEEP_ALL or n in keep)]
        stage = out_dir.parent / f".{out_dir.name}.jaxseq-new.{os.getpid()}"
        try:
            stage.mkdir()
            for n in kept:
                _link_or_copy(out_dir / n, stage / n)
            for name, data in files.items():
                with open(stage / name, "wb") as f:
                    f.write(data if isinstance(data, bytes) else data.encode())
                    f.flush()
                    os.fsync(f.fileno())
            _fsync_dir(stage)
            if not out_dir.exists():
                os.rename(stage, out_dir)
            elif _exchange(stage, out_dir):
                shutil.rmtree(stage)  # now the old folder
            else:
                gone = out_dir.parent / f".{out_dir.name}.jaxseq-old.{os.getpid()}"
                os.rename(out_dir, gone)
                os.rename(stage, out_dir)
                shutil.rmtree(gone)
            _fsync_dir(out_dir.parent)
        finally:
            if stage.exists():
                shutil.rmtree(stage, ignore_errors=True)
        return [n for n in old if n not in files and n not in kept]


def removed_note(out_dir, removed: list[str]) -> str | None:
    """The one-line note for files of an earlier run removed from ``out_dir`` (None: none)."""
    if not removed:
        return None
    shown = ", ".join(removed[:4]) + (", ..." if len(removed) > 4 else "")
    return f"jaxseq: note: removed {len(removed)} file(s) of an earlier run from {out_dir}: {shown}"
