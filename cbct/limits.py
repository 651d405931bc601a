"""Up-front limits: what a kernel can count, what memory and disk a request needs.

Standard library only (any layer may use it; today the application layer does).  Every integer
that reaches a Warp kernel is a 32-bit ``int`` there, so counts are range-checked before a launch
(:func:`max_ray_steps` here; grid and detector sizes in :mod:`cbct.geometry`); requests whose
memory or disk can be estimated before any work are checked against what the machine has
(:func:`check_host_memory`, :func:`check_free_disk`) and refused with one line naming the
budget or the free space and what to change.
"""

from __future__ import annotations

import os

__all__ = [
    "MAX_RAY_STEPS",
    "max_ray_steps",
    "host_memory_available",
    "check_host_memory",
    "free_disk_bytes",
    "check_free_disk",
    "format_bytes",
]

# Steps (or planes) per ray of the ray-marching kernels.  They count in int32 and place the
# samples at float32 fractions (k + 1/2) / n, exact only up to 2**24.  Below that the time is
# the limit (it grows with the steps, and a launch cannot be interrupted): the cap is 1024 steps
# per voxel of the longest side, 256 times the dissertation's density (2048 steps for 512
# voxels), and at least 4096 for small grids.
MAX_RAY_STEPS = 1 << 24
RAY_STEPS_PER_VOXEL = 1024


def max_ray_steps(grid_shape) -> int:
    """The most steps per ray the projectors take for a grid of ``grid_shape`` voxels."""
    return int(min(MAX_RAY_STEPS, max(4096, RAY_STEPS_PER_VOXEL * max(int(n) for n in grid_shape))))


def format_bytes(n: float) -> str:
    """``1536 -> "1.5 KiB"`` (binary units)."""
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} PiB"  # pragma: no cover


def host_memory_available() -> int | None:
    """Bytes of host memory available to a new allocation (``MemAvailable`` of /proc/meminfo,
    else the physical memory), or None when unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


def check_host_memory(what: str, need_bytes: float, remedy: str, *, available: int | None = None) -> None:
    """Refuse (``ValueError``) a request that needs ``need_bytes`` of host memory, more than is
    available.  ``what`` names the request (``"--views: 1000000000 views of 44 x 44 pixels"``),
    ``remedy`` what to change."""
    available = host_memory_available() if available is None else available
    if available is not None and need_bytes > available:
        raise ValueError(f"{what} need at least {format_bytes(need_bytes)} of memory, "
                         f"more than the {format_bytes(available)} available; {remedy}")


def free_disk_bytes(path) -> int | None:
    """Free bytes (for an unprivileged user) on the file system that would hold ``path``."""
    folder = os.path.dirname(os.path.abspath(os.fspath(path)))
    try:
        st = os.statvfs(folder)
    except (OSError, AttributeError):
        return None
    return int(st.f_bavail) * int(st.f_frsize)


def check_free_disk(path, need_bytes: float) -> None:
    """Refuse (``ValueError`` naming ``path``) writing a file of about ``need_bytes`` where the
    disk has less free space.  A file written atomically needs its full size free beside the
    old one (which goes only at the rename), so an existing file at ``path`` does not count
    as free space."""
    free = free_disk_bytes(path)
    if free is not None and need_bytes > free:
        folder = os.path.dirname(os.path.abspath(os.fspath(path)))
        raise ValueError(f"{os.fspath(path)}: the output needs {format_bytes(need_bytes)} but {folder} has only "
                         f"{format_bytes(free)} free; free some space, write elsewhere or make the output smaller")
