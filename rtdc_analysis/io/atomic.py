"""Safe file writes: every writer of the package goes through this module.

One write of a target file ``NAME``:

1. takes an exclusive lock on the target (``.NAME.lock`` in its folder,
   ``flock``): a second writer of the same target — another process or
   another thread — gets :class:`OutputBusyError` at once and the file that
   exists stays as it is;
2. writes a unique temporary file in the target's folder
   (``.NAME.<pid>-<8 hex>.tmp``);
3. fsyncs it, renames it onto the target (:func:`os.replace`, atomic on one
   file system) and fsyncs the folder.

A reader therefore sees the old file or the new one, never a part. A writer
that dies (killed, power loss) leaves at most its temporary file and lock
file; the kernel drops its lock with the process, and the next writer of that
target removes both (:func:`remove_stale_temporaries` cleans a whole folder).

Commands claim their outputs before the work starts (:func:`claim`), so a
second command writing the same output stops at once instead of after hours
of work, and refuse to write over an existing file without ``--overwrite`` or
over their own input (:func:`check_output`).
"""
from __future__ import annotations

import contextlib
import os
import pathlib
import re
import secrets
import socket
import threading
from typing import Iterable, Iterator

from rtdc_analysis.errors import InputError

try:  # POSIX
    import fcntl
except ImportError:  # pragma: no cover - Windows: lock files by exclusive creation
    fcntl = None

__all__ = [
    "OutputBusyError",
    "OutputExistsError",
    "check_output",
    "claim",
    "claim_all",
    "atomic_path",
    "write_text",
    "write_csv",
    "save_figure",
    "remove_stale_temporaries",
]

#: temporaries: ``.NAME.<pid>-<token>.tmp<suffix>`` (and ``.NAME.<pid>.tmp`` of older versions)
_TEMP_RE = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)(-(?P<token>[0-9a-f]{8}))?\.tmp")


class OutputBusyError(InputError):
    """Another process (or thread) is writing the same output file right now."""


class OutputExistsError(InputError, FileExistsError):
    """The output exists and replacing it was not asked for (``--overwrite``)."""


def _lock_path(path: pathlib.Path) -> pathlib.Path:
    return path.with_name(f".{path.name}.lock")


def _temp_path(path: pathlib.Path, keep_suffix: bool) -> pathlib.Path:
    tail = path.suffix if keep_suffix else ""
    return path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp{tail}")


def _key(path: pathlib.Path) -> str:
    return os.path.join(os.path.realpath(path.parent), path.name)


def _same_file(a: pathlib.Path, b: pathlib.Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return _key(a) == _key(b)


def check_output(path, *, overwrite: bool = False, inputs: Iterable = ()) -> pathlib.Path:
    """Refuse an output that is one of ``inputs``, exists without ``overwrite``, or has no folder.

    Raises :class:`~rtdc_analysis.errors.InputError` naming the file and the
    flag (``--overwrite``, ``-o``) that fixes it.
    """
    path = pathlib.Path(path)
    for src in inputs:
        if src is not None and _same_file(path, pathlib.Path(src)):
            raise InputError(f"{path}: is the input of this command; it is never written "
                             "over — choose another output (-o)")
    if path.is_dir():
        raise InputError(f"{path}: is a folder; give a file name as output (-o)")
    if path.exists() and not overwrite:
        raise OutputExistsError(f"{path}: exists (use --overwrite to replace it)")
    if not path.parent.is_dir():
        raise InputError(f"{path}: the output folder {path.parent} does not exist")
    return path


class _Lock:
    """An exclusive lock on one target, by ``flock`` on ``.NAME.lock``."""

    def __init__(self, target: pathlib.Path):
        self.target = target
        self.path = _lock_path(target)
        self.fd = None
        self.count = 0
        self.thread = threading.get_ident()

    def _busy(self, fd) -> OutputBusyError:
        try:
            owner = os.pread(fd, 200, 0).decode(errors="replace").split()
        except OSError:
            owner = []
        who = f"process {owner[0]} on {owner[1]}" if len(owner) >= 2 else "another process"
        return OutputBusyError(f"{self.target}: {who} is writing this file right now; wait "
                               "for it to finish or choose another output (-o)")

    def acquire(self) -> None:
        if fcntl is None:  # pragma: no cover
            return self._acquire_excl()
        for _ in range(100):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                err = self._busy(fd)
                os.close(fd)
                raise err from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:  # not a lock file its previous owner unlinked meanwhile
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{os.getpid()} {socket.gethostname()}\n".encode(), 0)
                self.fd = fd
                return
            os.close(fd)
        raise OutputBusyError(f"{self.target}: cannot take the write lock {self.path}")

    def _acquire_excl(self) -> None:  # pragma: no cover - Windows fallback
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                try:
                    pid = int(self.path.read_text().split()[0])
                    os.kill(pid, 0)
                except (OSError, ValueError, IndexError):
                    self.path.unlink(missing_ok=True)  # its writer is gone
                    continue
                raise OutputBusyError(f"{self.target}: process {pid} is writing this file "
                                      "right now; wait for it or choose another output (-o)")
            os.write(fd, f"{os.getpid()} {socket.gethostname()}\n".encode())
            self.fd = fd
            return
        raise OutputBusyError(f"{self.target}: cannot take the write lock {self.path}")

    def release(self) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            os.unlink(self.path)  # while still holding it: see acquire
        os.close(self.fd)
        self.fd = None


_HELD: dict[str, _Lock] = {}
_HELD_GUARD = threading.Lock()


def _remove_own_stale(target: pathlib.Path) -> None:
    """Temporaries of ``target`` left by dead writers (we hold its lock, so none is live)."""
    try:
        entries = list(os.scandir(target.parent))
    except OSError:
        return
    for entry in entries:
        m = _TEMP_RE.match(entry.name)
        if m and m.group("name") == target.name:
            with contextlib.suppress(OSError):
                os.unlink(entry.path)


@contextlib.contextmanager
def claim(path, *, overwrite: bool = False, inputs: Iterable = ()) -> Iterator[pathlib.Path]:
    """Hold the write lock of ``path`` for the block (re-entrant in one thread).

    Checks the output first (:func:`check_output`). Commands claim their
    outputs before they start working; the writers inside the block take the
    same lock again at no cost.
    """
    path = pathlib.Path(path)
    inputs = list(inputs)
    check_output(path, overwrite=overwrite, inputs=inputs)
    key = _key(path)
    with _HELD_GUARD:
        lock = _HELD.get(key)
        if lock is not None and lock.thread != threading.get_ident():
            raise OutputBusyError(f"{path}: another thread of this process is writing this "
                                  "file right now")
        if lock is None:
            lock = _Lock(path)
            lock.acquire()
            _HELD[key] = lock
        lock.count += 1
    try:
        if lock.count == 1:
            _remove_own_stale(path)
            check_output(path, overwrite=overwrite, inputs=inputs)  # under the lock now
        yield path
    finally:
        with _HELD_GUARD:
            lock.count -= 1
            if lock.count == 0:
                del _HELD[key]
                lock.release()


@contextlib.contextmanager
def claim_all(paths, *, overwrite: bool = False, inputs: Iterable = ()) -> Iterator[list]:
    """:func:`claim` every path of ``paths`` (None entries skipped) for the block."""
    inputs = list(inputs)
    with contextlib.ExitStack() as claims:
        yield [claims.enter_context(claim(p, overwrite=overwrite, inputs=inputs))
               for p in paths if p is not None]


def _fsync_folder(folder: pathlib.Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory handles
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path, *, overwrite: bool = False, inputs: Iterable = (),
                keep_suffix: bool = False) -> Iterator[pathlib.Path]:
    """Yield a unique temporary path next to ``path``; on success it becomes ``path``.

    ``with atomic_path(out, overwrite=True) as tmp: h5py.File(tmp, "w")…``.
    The writer inside the block must close the file before the block ends.
    On an exception the temporary file is removed and ``path`` is untouched.
    ``keep_suffix`` ends the temporary name with ``path``'s suffix, for
    writers that choose the format by it (OpenCV videos, numpy's .npz); by
    default it ends in ``.tmp``, so that ``*.h5``-style globs never see it.
    """
    path = pathlib.Path(path)
    with claim(path, overwrite=overwrite, inputs=inputs):
        tmp = _temp_path(path, keep_suffix)
        try:
            yield tmp
            if not tmp.exists():
                raise RuntimeError(f"{path}: the writer produced no file")
            with open(tmp, "rb+") as fh:  # the data must be on disk before the rename
                os.fsync(fh.fileno())
            os.replace(tmp, path)
            _fsync_folder(path.parent)
        except BaseException:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise


def write_text(path, text: str, *, overwrite: bool = False, encoding: str = "utf-8"):
    """Write a text file atomically; returns the path."""
    with atomic_path(path, overwrite=overwrite) as tmp:
        tmp.write_text(text, encoding=encoding)
    return pathlib.Path(path)


def write_csv(path, table, *, overwrite: bool = False, **kwargs):
    """``table.to_csv`` atomically (``index=False`` unless given); returns the path."""
    kwargs.setdefault("index", False)
    with atomic_path(path, overwrite=overwrite) as tmp:
        table.to_csv(tmp, **kwargs)
    return pathlib.Path(path)


def save_figure(fig, path, *, overwrite: bool = False, **kwargs):
    """``fig.savefig`` atomically (the format from ``path``'s suffix); returns the path."""
    path = pathlib.Path(path)
    kwargs.setdefault("format", path.suffix.lstrip(".").lower() or "png")
    with atomic_path(path, overwrite=overwrite) as tmp:
        fig.savefig(tmp, **kwargs)
    return path


def remove_stale_temporaries(folder) -> list[pathlib.Path]:
    """Remove the temporary files of dead writers in ``folder``; returns what was removed.

    A temporary file is stale when no process holds the lock of its target.
    """
    folder = pathlib.Path(folder)
    removed = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        m = _TEMP_RE.match(entry.name)
        if not m:
            continue
        target = folder / m.group("name")
        try:
            with claim(target, overwrite=True):
                pass  # claiming removes the target's stale temporaries
        except InputError:
            continue  # a live writer, or a target that cannot be written
        if not os.path.exists(entry.path):
            removed.append(pathlib.Path(entry.path))
    return removed
