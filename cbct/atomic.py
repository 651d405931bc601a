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

__all__ = ["atomic_path", "atomic_paths", "atomic_write", "remove_leftover_temporaries", "temporary_path",
           "remove_stale_temporaries", "TEMPORARY_MARK"]

# Every temporary file this package writes is named ``.<target name>.cbct-tmp-<pid>-<random><ext>``
# beside its target: recognisable (``ls -a`` shows whose it is), and a later run writing the same
# target removes those of processes no longer alive (a run killed with SIGKILL cannot clean up).
TEMPORARY_MARK = ".cbct-tmp-"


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


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):  # another user's live process, or cannot tell: keep its file
        return True
    return True


def remove_stale_temporaries(path) -> list[str]:
    """Delete the temporaries (``.<name>.cbct-tmp-<pid>-*``) that killed processes left beside
    ``path``; those of live processes (a concurrent writer) stay.  Returns the removed paths."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    prefix = f".{os.path.basename(path)}{TEMPORARY_MARK}"
    removed = []
    try:
        names = os.listdir(folder)
    except OSError:
        return removed
    for name in names:
        if not name.startswith(prefix):
            continue
        pid_text = name[len(prefix):].split("-", 1)[0]
        if not pid_text.isdigit() or _alive(int(pid_text)):
            continue
        with contextlib.suppress(OSError):
            os.unlink(os.path.join(folder, name))
            removed.append(os.path.join(folder, name))
    return removed


def temporary_path(path, suffix: str | None = None) -> str:
    """Create (empty) and return ``.<name>.cbct-tmp-<pid>-<random><suffix>`` beside ``path``
    (``suffix`` default: the extension of ``path``, which libraries such as Pillow go by),
    after removing the stale temporaries of killed runs beside ``path``."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    base = os.path.basename(path)
    remove_stale_temporaries(path)
    ext = os.path.splitext(base)[1] if suffix is None else suffix
    fd, tmp = tempfile.mkstemp(prefix=f".{base}{TEMPORARY_MARK}{os.getpid()}-", suffix=ext, dir=folder)
    os.close(fd)
    return tmp


def _mode_for(path: str) -> int:
    try:
        return os.stat(path).st_mode & 0o7777
    except FileNotFoundError:
        return 0o666 & ~_umask()


@contextlib.contextmanager
def atomic_paths(*paths) -> Iterator[list[str]]:
    """Context manager yielding temporary paths for several files that are one unit (a raw file
    and its sidecar): all are complete before any is renamed, and a reader never finds one
    file beside a companion that describes other data.

    On success the companions (``paths[1:]``) already at their paths are removed first, then
    the first file and then the companions are renamed into place: a crash in between leaves
    a file without its companion (which a reader reports), never a mismatched pair.  If a
    companion cannot be removed (immutable, a folder), nothing has changed yet.  If the block
    raises, the temporaries go and every path keeps its previous contents.
    """
    targets = [_check_target(p) for p in paths]
    temporaries: list[str] = []
    try:
        for target in targets:
            temporaries.append(temporary_path(target))
        yield list(temporaries)
        modes = [_mode_for(t) for t in targets]
        for tmp, mode in zip(temporaries, modes):
            os.chmod(tmp, mode)
        for companion in targets[1:]:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(companion)
        for tmp, target in zip(temporaries, targets):
            os.replace(tmp, target)
    except BaseException:
        for tmp in temporaries:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_path(path) -> Iterator[str]:
    """Context manager yielding a temporary path next to ``path``; renamed to ``path`` on success.

    Use it for libraries that open files by name (h5py, Pillow).  The temporary file
    (``.<name>.cbct-tmp-<pid>-<random><ext>``, :func:`temporary_path`) has the same extension as
    ``path``; stale ones of killed runs beside ``path`` are removed first.  If the block raises
    (or is interrupted), the temporary file is removed and ``path`` is left exactly as it was.
    The finished file gets the permissions a normally created file would (``0o666 & ~umask``),
    or those of the file it replaces.
    """
    with atomic_paths(path) as (tmp,):
        yield tmp


def remove_leftover_temporaries(folder, ext: str) -> None:
    """Delete the hidden temporaries ending in ``ext`` that killed processes left in ``folder``:
    :func:`atomic_path`'s ``.NAME.cbct-tmp-<pid>-*EXT`` of processes no longer alive, and the
    ``.NAME.*.tmpEXT`` of earlier versions.  Only for folders the caller owns: an earlier
    version's concurrent writer would lose its temporary file."""
    old_suffix = f".tmp{ext}"
    for name in os.listdir(folder):
        if not name.startswith("."):
            continue
        if TEMPORARY_MARK in name and name.endswith(ext):
            pid_text = name.split(TEMPORARY_MARK, 1)[1].split("-", 1)[0]
            if pid_text.isdigit() and not _alive(int(pid_text)):
                with contextlib.suppress(OSError):
                    os.unlink(os.path.join(folder, name))
        elif name.endswith(old_suffix):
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
