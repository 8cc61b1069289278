"""Files that are either the old version or the new one, never half of either.

Every output and the mapper's state go through `atomic_write`: the bytes go to
`<name>.partial` beside the target, are fsynced, renamed over the target, and the folder is
fsynced so the rename itself survives a power cut. A process killed mid-write leaves the old
file and a `.partial`, which `remove_partials` clears at the next start.
"""
from __future__ import annotations

import errno
import os
from pathlib import Path
from typing import BinaryIO, Callable

PARTIAL_SUFFIX = ".partial"
FULL_MARGIN_BYTES = 8 << 20     # less free space than this after a failed write: the disk is full


def atomic_write(path: str | Path, write: Callable[[BinaryIO], None]) -> Path:
    """Call write(handle) on a temporary file, then put it in place of `path` durably."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + PARTIAL_SUFFIX)
    # A partial left behind (or planted as a symlink) is removed, not followed: the new one is
    # created exclusively and never through a link, so no other file is overwritten.
    partial.unlink(missing_ok=True)
    try:
        descriptor = os.open(partial, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        with os.fdopen(descriptor, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(partial, path)
    except BaseException as exc:
        # A writer that is not plain file I/O (torch.save) reports a full disk in its own words
        # ("unexpected pos ..."): say what it is, measured before the partial frees its space.
        full = isinstance(exc, Exception) and not isinstance(exc, OSError) and disk_full(path.parent)
        partial.unlink(missing_ok=True)
        if full:
            raise OSError(errno.ENOSPC, f"no space left on the disk of {path.parent} while writing {path.name} "
                                        f"({exc})") from exc
        raise
    fsync_folder(path.parent)
    return path


def disk_full(folder: str | Path, margin_bytes: int = FULL_MARGIN_BYTES) -> bool:
    """Whether the file system of `folder` has less than margin_bytes left for this user."""
    try:
        info = os.statvfs(folder)
    except OSError:
        return False
    return info.f_bavail * info.f_frsize < margin_bytes


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write(path, lambda handle: handle.write(text.encode()))


def fsync_folder(folder: str | Path) -> None:
    descriptor = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def remove_partials(folder: str | Path) -> list[Path]:
    """Delete what writes killed mid-way left in `folder` (not recursive); returns them."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    removed = [p for p in folder.iterdir() if p.name.endswith(PARTIAL_SUFFIX) and p.is_file()]
    for partial in removed:
        partial.unlink(missing_ok=True)
    return removed


def check_writable(folder: str | Path) -> None:
    """Raise OSError, naming the folder, unless a file can be written and renamed there."""
    folder = Path(folder)
    probe = folder / ".rigsplat-write-check"
    try:
        atomic_write_text(probe, "ok\n")
        probe.unlink()
    except OSError as exc:
        raise OSError(exc.errno, f"{folder} is not writable: {exc.strerror or exc}") from exc
