"""Atomic file writing: a temporary file in the target folder, renamed over the target on success.

Part of the foundation (with :mod:`cbct.geometry` and :mod:`cbct.device`): it imports nothing
from the rest of the package, so :mod:`robots` and :mod:`planning` write their files through it
without loading the CT layer.  :mod:`cbct.io` re-exports these names.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from typing import Iterator

__all__ = ["atomic_path", "atomic_write", "remove_leftover_temporaries"]


def _umask() -> int:
    """The process umask; read from /proc where possible (os.umask briefly changes it for all threads)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _check_target(path) -> str:
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ValueError(f"{path}: output folder {folder} does not exist")
    if os.path.isdir(path):
        raise ValueError(f"{path}: is a folder, expected a file name")
    return path


@contextlib.contextmanager
def atomic_path(path) -> Iterator[str]:
    """Context manager yielding a temporary path next to ``path``; renamed to ``path`` on success.

    Use it for libraries that open files by name (h5py, Pillow).  The temporary file has the
    same extension as ``path``.  If the block raises (or is interrupted), the temporary file is
    removed and ``path`` is left exactly as it was.  The finished file gets the permissions a
    normally created file would (``0o666 & ~umask``), or those of the file it replaces.
    """
    path = _check_target(path)
    folder = os.path.dirname(os.path.abspath(path))
    base = os.path.basename(path)
    ext = os.path.splitext(base)[1]
    fd, tmp = tempfile.mkstemp(prefix=f".{base}.", suffix=f".tmp{ext}", dir=folder)
    os.close(fd)
    try:
        yield tmp
        try:
            mode = os.stat(path).st_mode & 0o7777
        except FileNotFoundError:
            mode = 0o666 & ~_umask()
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def remove_leftover_temporaries(folder, ext: str) -> None:
    """Delete the hidden ``.NAME.*.tmpEXT`` files :func:`atomic_path` leaves in ``folder`` when a
    process is killed mid-write.  Only for folders the caller owns: a concurrent writer's
    temporary file would go too."""
    suffix = f".tmp{ext}"
    for name in os.listdir(folder):
        if name.startswith(".") and name.endswith(suffix):
            with contextlib.suppress(OSError):
                os.unlink(os.path.join(folder, name))


@contextlib.contextmanager
def atomic_write(path, mode: str = "wb"):
    """Context manager yielding an open file whose contents replace ``path`` on success.

    ``mode`` is ``"wb"`` or ``"w"`` (text, UTF-8).  Data are flushed and fsynced before the
    rename; on error nothing at ``path`` changes and the temporary file is removed.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"mode: expected 'wb' or 'w', got {mode!r}")
    with atomic_path(path) as tmp:
        kwargs = {"encoding": "utf-8", "newline": "\n"} if mode == "w" else {}
        with open(tmp, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
