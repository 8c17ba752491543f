"""Crash-safe file writes, file checksums and folder locks, the helpers every layer uses (the
lowest layer: imports nothing of offripp).

A write goes to a temporary file beside the target, is flushed and fsynced, renamed over the
target (atomic on POSIX), and the folder is fsynced so that the rename itself survives a
power cut. A reader therefore sees the old file or the new one, never a torn one; a failed
write removes its temporary file and leaves the old file as it was.

A folder that one long job writes (a training run, a dataset, an evaluation) is held with
:func:`exclusive_folder` for the job's lifetime, so that the same command started twice
(a second terminal, a campaign script run again) fails at once with the other process's pid
instead of two processes interleaving checkpoints or shards. The lock is the kernel's
(``flock``): it goes with the process however that ends, kill -9 included, so a stale lock
file never blocks a resume.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import warnings
from pathlib import Path
from typing import BinaryIO, Callable, Iterator

try:
    import fcntl
except ImportError:  # Windows: no flock; folders are not locked there
    fcntl = None  # type: ignore[assignment]

LOCK_FILE = ".offripp.lock"


class FolderBusyError(RuntimeError):
    """Another process holds the folder (see :func:`exclusive_folder`)."""


def checkpoint_file(path: str | Path) -> Path:
    """The weights file of a run folder (its ``model.pt``) or a checkpoint file as given."""
    path = Path(path)
    return path / "model.pt" if path.is_dir() else path


def atomic_write(path: str | Path, write: Callable[[BinaryIO], None]) -> Path:
    """Create or replace ``path`` atomically with what ``write(handle)`` writes into a binary
    handle; makes the parent folder if needed; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_folder(path.parent)
    return path


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Create or replace ``path`` atomically with ``data`` (see :func:`atomic_write`)."""
    return atomic_write(path, lambda handle: handle.write(data))


def fsync_folder(folder: str | Path) -> None:
    """Make renames and removals in ``folder`` durable (a no-op where folders cannot be
    opened, as on Windows)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def sha256_file(path: str | Path) -> str:
    """The SHA-256 of a file's bytes (hex), read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@contextlib.contextmanager
def exclusive_folder(folder: str | Path, what: str = "writes") -> Iterator[Path]:
    """Hold ``folder`` (made if missing) for this process while the block runs; raise
    :class:`FolderBusyError` at once, naming the holder's pid, when another process holds it.
    ``what`` says what this process does there (e.g. "trains into"), for the message another
    process gets. The lock file is removed on the way out, so a folder nobody holds has none
    (one left by a killed process is taken over)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if fcntl is None:
        yield folder
        return
    path = folder / LOCK_FILE
    while True:
        handle = open(path, "a+")
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            pid, _, doing = handle.read().strip().partition(" ")
            handle.close()
            if pid == str(os.getpid()):
                raise FolderBusyError(f"{folder} is in use by this process already ({doing or 'writes'} it)") from None
            raise FolderBusyError(f"{folder} is in use: another offripp process (pid {pid or 'unknown'}) "
                                  f"{doing or 'writes'} it; wait for it to finish or stop it, or use another "
                                  "folder") from None
        except OSError as err:  # a file system without locks (some NFS or FUSE mounts)
            handle.close()
            warnings.warn(f"{folder}: cannot lock it ({err}); nothing stops a second process from writing "
                          "into it meanwhile", RuntimeWarning, stacklevel=3)
            yield folder
            return
        # The holder that left just before may have removed the file this handle locked: then
        # the lock guards nothing, and the file at the path is the one to lock.
        try:
            if os.stat(path).st_ino == os.fstat(handle.fileno()).st_ino:
                break
        except FileNotFoundError:
            pass
        handle.close()
    try:
        handle.seek(0)
        handle.truncate()
        handle.write(f"{os.getpid()} {what}\n")  # for the message another process gets
        handle.flush()
        yield folder
    finally:
        path.unlink(missing_ok=True)  # while still locked: nobody else holds this file meanwhile
        handle.close()  # ... and closing it releases the lock
