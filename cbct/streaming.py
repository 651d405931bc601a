"""Out-of-core FDK and forward projection under a memory budget: the path :func:`cbct.fdk` and
:func:`cbct.forward_project` take when given ``memory=`` (bytes or ``"8GB"``) or ``out=``.

Volumes of 1024^3 - 2048^3 voxels and stacks of thousands of views do not fit a GPU (and the
projections may not fit the host).  That path reads its input block by block (raw files without memory-mapping the whole file, HDF5
datasets, TIFF pages, arrays), stream z-slabs of the volume and chunks of views through the
device, and write the output block by block (:func:`cbct.io.volume_writer` /
:func:`cbct.io.projections_writer`, atomically), so that the memory they allocate stays within
``memory_bytes`` -- on the device and on the host, each (one pool on the CPU).

Exactness: the streaming paths run the same kernels on the same numbers as the in-memory
:func:`cbct.fdk` and :func:`cbct.forward_project`, so their results are bit-identical on the
CPU (and on CUDA up to the GPU filter's pairing of rows, i.e. float rounding):

* FDK filters each view independently (the filter of a view does not depend on its
  neighbours), keeps the filtered views (on the device, in host memory, or in an anonymous
  spill file), then backprojects them into z-slabs whose first plane is a multiple of the
  kernel's voxel column; the kernels continue each voxel's running sum across view chunks, so
  a voxel is the same sequential sum however the views are chunked.
* Forward projection keeps the whole volume on the device when it fits (the in-memory
  computation, chunked over views).  Otherwise it sweeps z-slabs up for the rays going up
  (``d_z >= 0``) and down for the others, each launch resuming a ray's sum where the previous
  slab left it, in the ray's order of travel (see :func:`kernels.projectors.siddon_forward`).

Memory accounting: every buffer these functions allocate is booked in a ledger against the
budget (peaks are reported on the :class:`StreamResult`); the host-side filtering temporaries are booked with
an upper-bound model of numpy/scipy's allocations.  Buffers the caller passes in (input
arrays, ``out`` arrays) are the caller's and are not counted.

Failures are one-line errors: a budget too small for one slab or one view (with the minimum),
non-finite projections (:class:`NonFiniteProjectionsError`, or ``nan_policy="zero"``), an
allocation that fails on the device (:class:`DeviceMemoryError`, suggesting a smaller budget),
voxels behind the source (:func:`cbct.fdk` checks), truncated files (:mod:`cbct.io` readers).
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import tempfile
from dataclasses import asdict, dataclass, field
from typing import Callable, Optional

import numpy as np

from .device import cpu_parallel_map, cpu_workers, init_warp, resolve_device, split_range, to_host
from .geometry import Geometry, VolumeGrid

__all__ = [
    "parse_memory",
    "format_bytes",
    "fdk_streaming",
    "forward_project_streaming",
    "plan_fdk",
    "plan_forward",
    "check_fdk",
    "FdkPlan",
    "ForwardPlan",
    "NonFiniteProjectionsError",
    "DeviceMemoryError",
    "memory_errors",
    "NAN_POLICIES",
    "MEMORY_HINT",
    "StreamResult",
    "streamed_input",
]

Progress = Optional[Callable[[int, int], None]]

NAN_POLICIES = ("error", "zero")

# Allowance for small arrays (per-view geometry, matrices, weights, kernel arguments): a fixed
# part and a part per view.
_FIXED_BYTES = 256 << 10
_PER_VIEW_FIXED_BYTES = 1024


# -- errors ---------------------------------------------------------------------------------------
class NonFiniteProjectionsError(ValueError):
    """Projections hold NaN or Inf; ``source`` names the file (or array), ``view`` the first bad view."""

    def __init__(self, source: str, view: int, hint: str = "nan_policy='zero' replaces them with 0"):
        self.source, self.view = source, int(view)
        super().__init__(f"{source}: view {self.view} contains NaN or Inf values ({hint})")


class DeviceMemoryError(RuntimeError):
    """An allocation failed (GPU or host); the message suggests a smaller memory budget.

    ``detail`` is what failed (``"cuda:0: out of memory allocating 2.0 GiB"``), ``hint`` what to
    do; a caller with its own wording (the CLI names its option) re-raises with another hint
    through :func:`memory_errors`."""

    def __init__(self, detail: str, hint: str):
        self.detail, self.hint = detail, hint
        super().__init__(f"{detail}; {hint}")


_ALLOC_FAILURE = re.compile(r"Failed to allocate (\d+) bytes(?: on device '([^']*)')?")

#: what the library's messages suggest (the CLI passes its own, naming --memory)
MEMORY_HINT = "give a smaller memory budget (memory=) so the work streams in smaller pieces"


@contextlib.contextmanager
def memory_errors(device: str | None, hint: str = MEMORY_HINT):
    """Turn Warp's allocation failures and numpy's ``MemoryError`` into one-line
    :class:`DeviceMemoryError` messages that say how much was asked for, where, and ``hint``
    (an inner :class:`DeviceMemoryError` gets this ``hint`` instead of its own)."""
    try:
        yield
    except DeviceMemoryError as exc:
        if exc.hint == hint:
            raise
        raise DeviceMemoryError(exc.detail, hint) from None
    except MemoryError as exc:
        text = str(exc).splitlines()[0] if str(exc) else "allocation failed"
        raise DeviceMemoryError(f"host: out of memory ({text})", hint) from None
    except RuntimeError as exc:
        match = _ALLOC_FAILURE.search(str(exc))
        if match is None:
            raise
        where = match.group(2) or device or "device"
        raise DeviceMemoryError(f"{where}: out of memory allocating {format_bytes(int(match.group(1)))}", hint) from None


# -- sizes ----------------------------------------------------------------------------------------
_UNITS = {"": 1, "k": 1000, "m": 1000**2, "g": 1000**3, "t": 1000**4,
          "ki": 1024, "mi": 1024**2, "gi": 1024**3, "ti": 1024**4}
_SIZE = re.compile(r"^\s*(\d+(?:\.\d*)?|\.\d+)\s*(?:([kmgt]i?)b?|b)?\s*$", re.IGNORECASE)


def parse_memory(value, what: str = "memory") -> int:
    """Bytes from a size: an int (bytes) or text such as ``"8GB"``, ``"512MB"``, ``"2GiB"``,
    ``"1.5G"``, ``"800M"``, ``"4096"``.

    K/M/G/T (with or without B) are powers of 1000, KiB/MiB/GiB/TiB powers of 1024.
    Raises ``ValueError`` naming ``what`` unless the size is a positive whole number of bytes.
    """
    if isinstance(value, bool):
        raise ValueError(f"{what}: expected a size such as 8GB, 512MB or 2GiB, got {value!r}")
    if isinstance(value, (int, np.integer)):
        if value <= 0:
            raise ValueError(f"{what}: expected a positive number of bytes, got {value!r}")
        return int(value)
    if isinstance(value, (float, np.floating)):
        if not (math.isfinite(value) and value >= 1):
            raise ValueError(f"{what}: expected a positive number of bytes, got {value!r}")
        return int(value)
    match = _SIZE.match(str(value)) if isinstance(value, str) else None
    if match is None:
        raise ValueError(f"{what}: expected a size such as 8GB, 512MB or 2GiB, got {value!r}")
    number = float(match.group(1))
    unit = (match.group(2) or "").lower()
    size = number * _UNITS[unit]
    if not (math.isfinite(size) and size >= 1):
        raise ValueError(f"{what}: expected a positive size such as 8GB, 512MB or 2GiB, got {value!r}")
    return int(size)


def format_bytes(n: int | float, round_up: bool = False) -> str:
    """``1536 -> "1.5 KiB"`` (binary units); ``round_up``: never below ``n`` (for a budget a
    message asks for, which must then be enough)."""
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            if round_up:
                n = math.ceil(n) if unit == "B" else math.ceil(n * 10) / 10
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"  # pragma: no cover


# -- the ledger -----------------------------------------------------------------------------------
class _Ledger:
    """Books the buffers a streaming call allocates against the budget, per memory pool
    (``"host"`` and ``"device"``; one pool when the device is the CPU)."""

    def __init__(self, budget: int | None, separate_pools: bool):
        self.budget = budget
        self.one_pool = not separate_pools
        self.current = {"host": 0, "device": 0}
        self.peak = {"host": 0, "device": 0}

    def _pool(self, where: str) -> str:
        return "host" if self.one_pool else where

    def take(self, what: str, nbytes: int, where: str) -> int:
        pool = self._pool(where)
        self.current[pool] += int(nbytes)
        self.peak[pool] = max(self.peak[pool], self.current[pool])
        if self.budget is not None and self.current[pool] > self.budget:
            # the plan is meant to prevent this: a bug, reported as such
            raise RuntimeError(f"internal error: the memory plan exceeds the budget ({what}: {pool} would hold "
                               f"{format_bytes(self.current[pool])} of {format_bytes(self.budget)})")
        return int(nbytes)

    def room(self, where: str) -> int | None:
        """Bytes the budget still leaves in ``where``'s pool (None: no budget)."""
        if self.budget is None:
            return None
        return max(0, self.budget - self.current[self._pool(where)])

    def give(self, nbytes: int, where: str) -> None:
        self.current[self._pool(where)] -= int(nbytes)

    @contextlib.contextmanager
    def hold(self, what: str, nbytes: int, where: str):
        self.take(what, nbytes, where)
        try:
            yield
        finally:
            self.give(nbytes, where)


def _floor_to(n: int, multiple: int) -> int:
    return (int(n) // multiple) * multiple


def _too_small(budget: int, need: int, what: str, remedy: str = "give a larger budget") -> ValueError:
    exc = ValueError(f"memory: {format_bytes(budget)} is too small: {what} needs at least {format_bytes(need, round_up=True)}; {remedy}")
    exc.need_bytes = int(need)
    return exc


_TO_FILE = "write the result to a file or give a larger budget"


# -- FDK plan -------------------------------------------------------------------------------------
class _PlanDict:
    """``to_dict`` of the plans (JSON-ready: the slabs as lists).  Both plans also end with the
    same trailing fields (estimated peak, method, sampler, plane axes, copy and build bytes) so
    that their dicts read alike; dataclass fields stay written out in each (a shared base would
    put its defaulted fields before theirs)."""

    def to_dict(self) -> dict:
        d = asdict(self)
        d["slabs"] = [list(s) for s in self.slabs]
        return d


@dataclass(frozen=True)
class FdkPlan(_PlanDict):
    """How :func:`cbct.fdk` (streaming) splits the work (sizes in bytes, counts in views and planes).

    ``store``: where the filtered views are kept between the two phases: ``"device"``,
    ``"host"`` or ``"disk"`` (an anonymous temporary file).  ``slabs``: the z ranges
    reconstructed one after another; ``filter_chunk`` / ``backprojection_chunk``: views per
    chunk.  ``estimated_peak``: the plan's bound on the memory it allocates, per pool.
    """

    budget_bytes: int | None
    device: str
    separate_pools: bool
    backprojector: str
    device_filter: bool
    store: str
    store_bytes: int
    filter_chunk: int
    backprojection_chunk: int
    slab_planes: int
    slabs: tuple
    staging_planes: int
    result_in_memory: bool
    estimated_peak: dict = field(default_factory=dict)
    method: str = "siddon"
    sampler: str = "exact"
    plane_axes: tuple = ()
    copy_bytes: int = 0
    build_bytes: int = 0


def _views_per_pixels(pixels_per_view: int) -> int:
    from .fdk import _FDK_CHUNK_PIXELS

    return max(1, _FDK_CHUNK_PIXELS // max(1, pixels_per_view))


def _host_filter_bytes(nv: int, nu: int, short: bool) -> int:
    """Upper bound of numpy/scipy's allocations while filtering one view on the host
    (:func:`cbct.fdk._filter_chunk`: float64 per-pixel factors, the weighted view, the padded
    FFT and its output; measured about 56 bytes per pixel plus the FFT rows), and the Parker
    weights of a short scan (float64 fan angles and weights)."""
    from .fdk import _padded_length

    npad = _padded_length(nu)
    per = 64 * nv * nu + 4 * nv * npad + 256
    if short:
        per += 96 * nv * nu
    return per


def _device_filter_bytes(nv: int, nu: int, short: bool) -> int:
    """Device bytes per view of the CUDA filter: the uploaded view, the packed complex rows,
    the bordered output, and the uploaded Parker weights (short scans)."""
    from .fdk import _padded_length

    npad = _padded_length(nu)
    per = nv * nu * 4 + (nv + 1) * npad * 4 + (nv + 2) * (nu + 2) * 4 + 256
    if short:
        per += nv * nu * 4
    return per


def _kernel_copy_bytes(backprojector: str, device: str, nv: int, nu: int) -> int:
    """Bytes per view of the copy of a chunk the backprojection kernel samples besides the
    bordered views: the quad stack of the quad kernels (16 bytes per quad, 8 for float16;
    :mod:`kernels.quad_backprojection`), the 3-D texture, else nothing."""
    from .fdk import _QUAD_KERNELS, _resolve_kernel

    kernel = _resolve_kernel(backprojector, device, None)
    if kernel in _QUAD_KERNELS:
        return (nv + 1) * (nu + 1) * (8 if _QUAD_KERNELS[kernel][1] else 16)
    if kernel == "texture":
        return (nv + 2) * (nu + 2) * 4
    return 0


def plan_fdk(geometry: Geometry, grid: VolumeGrid, *, memory_bytes=None, device=None, backprojector: str = "columns",
             short_scan: bool = False, result_in_memory: bool = True, separate_pools: bool | None = None) -> FdkPlan:
    """The work split :func:`cbct.fdk` (streaming) uses for a budget (see :class:`FdkPlan`).

    ``memory_bytes``: None (no limit: one slab, views in the in-memory chunks) or a size
    (:func:`parse_memory`); ``short_scan``: whether Parker weights are computed (more host
    memory while filtering); ``result_in_memory``: whether the whole volume is returned as an
    array (it then counts against the host budget).  Raises ``ValueError`` when the budget
    cannot hold one slab of the kernel's column length and one view.  ``separate_pools``
    (default: the device is not the CPU) plans device and host memory as two pools, with
    device-side filtering and staging copies; on the CPU that runs the CUDA data path.
    """
    from .fdk import BACKPROJECTORS, _slab_alignment

    if backprojector not in BACKPROJECTORS:
        raise ValueError(f"backprojector: expected one of {', '.join(BACKPROJECTORS)}, got {backprojector!r}")
    device = resolve_device(device)
    budget = None if memory_bytes is None else parse_memory(memory_bytes)
    n, (nv, nu) = geometry.n_views, geometry.shape
    nz, ny, nx = grid.shape
    cuda = device != "cpu" if separate_pools is None else bool(separate_pools)
    device_filter = cuda and backprojector != "voxel"
    padded = backprojector != "voxel"
    view_store = (nv + 2) * (nu + 2) * 4 if padded else nv * nu * 4
    view_raw = nv * nu * 4
    plane = ny * nx * 4
    volume_bytes = nz * plane
    align = min(_slab_alignment(backprojector, device), nz)
    fixed = _FIXED_BYTES + _PER_VIEW_FIXED_BYTES * n
    store_bytes = n * view_store
    host_filter = _host_filter_bytes(nv, nu, short_scan)
    kernel_copy = _kernel_copy_bytes(backprojector, device, nv, nu)

    if budget is None:
        chunk = min(n, _views_per_pixels(nv * nu))
        store = "device" if cuda else "host"
        slabs = ((0, nz),)
        copy = chunk * kernel_copy
        peak = {"host": fixed + store_bytes * (not cuda) + max(chunk * (view_raw + host_filter), copy * (not cuda))
                + volume_bytes,
                "device": (store_bytes + max(chunk * _device_filter_bytes(nv, nu, short_scan), copy) + volume_bytes)
                if cuda else 0}
        return FdkPlan(None, device, cuda, backprojector, device_filter, store, store_bytes, chunk, chunk, nz, slabs,
                       nz, result_in_memory, peak)

    planner = _plan_fdk_cuda if cuda else _plan_fdk_cpu
    args = dict(budget=budget, device=device, backprojector=backprojector, device_filter=device_filter, n=n, nv=nv,
                nu=nu, nz=nz, plane=plane, align=align, fixed=fixed, view_raw=view_raw, view_store=view_store,
                store_bytes=store_bytes, host_filter=host_filter, kernel_copy=kernel_copy, short=short_scan,
                result_in_memory=result_in_memory)
    def attempt(budget):
        # the filtered views stay in memory (on the device for CUDA) when that leaves room, else spill
        candidates = (["host"] if not cuda else ["device"]) if store_bytes <= budget // 2 else []
        error = None
        for store in candidates + ["disk"]:
            try:
                return planner(store=store, **{**args, "budget": budget})
            except ValueError as exc:
                error = error or exc
                last = exc
        raise last if candidates else error

    try:
        return attempt(budget)
    except ValueError as exc:
        # the message names the first requirement the budget misses; a budget that meets it
        # may still miss the next one, so also give the smallest budget that plans at all
        smallest = _smallest_budget(attempt, budget)
        need = getattr(exc, "need_bytes", None)
        if smallest is None or need is None or format_bytes(smallest, round_up=True) == format_bytes(need, round_up=True):
            raise
        what, remedy = str(exc).split("; ", 1)
        raise ValueError(f"{what} (the whole run at least {format_bytes(smallest, round_up=True)}); {remedy}") from None


def _smallest_budget(attempt, refused: int) -> int | None:
    """Smallest budget (bytes) above ``refused`` for which ``attempt`` returns a plan: doubling,
    then bisection (the planners are arithmetic only, so the ~60 attempts are cheap)."""
    hi = max(2 * refused, 1 << 16)
    while True:
        try:
            attempt(hi)
            break
        except ValueError:
            if hi > 1 << 60:
                return None
            hi *= 2
    lo = refused
    while hi - lo > 1:
        mid = (lo + hi) // 2
        try:
            attempt(mid)
            hi = mid
        except ValueError:
            lo = mid
    return hi


def _plan_fdk_cpu(*, budget, device, backprojector, device_filter, n, nv, nu, nz, plane, align, fixed, view_raw,
                  view_store, store_bytes, host_filter, kernel_copy, short, result_in_memory, store) -> FdkPlan:
    """CPU: one pool for everything."""
    ny_nx = plane // 4
    volume_bytes = nz * plane
    resident = fixed + (store_bytes if store == "host" else 0) + (volume_bytes if result_in_memory else 0)
    per_view_filter = view_raw + host_filter + (view_store if store == "disk" else 0)
    if budget - resident < per_view_filter:
        what = "filtering one view" + (" besides the returned volume" if result_in_memory else "")
        raise _too_small(budget, resident + per_view_filter, what, _TO_FILE if result_in_memory else "give a larger budget")
    filter_chunk = int(min(n, (budget - resident) // per_view_filter))
    avail = budget - resident
    chunk_cost = (view_store if store == "disk" else 0) + kernel_copy
    if result_in_memory:
        bp_chunk = n if chunk_cost == 0 else int(min(n, avail // chunk_cost))
        if bp_chunk < 1:
            raise _too_small(budget, resident + chunk_cost, "backprojecting one view besides the returned volume",
                             _TO_FILE)
        slab_planes = nz
    else:
        bp_chunk = n if chunk_cost == 0 else int(min(n, max(1, (avail // 8) // chunk_cost)))
        if chunk_cost:  # the view chunk shrinks (to one view) before the slab drops below `align` planes
            bp_chunk = int(max(1, min(bp_chunk, (avail - align * plane) // chunk_cost)))
        slab_planes = min(nz, _floor_to((avail - bp_chunk * chunk_cost) // plane, align))
        if slab_planes < align:
            raise _too_small(budget, resident + chunk_cost + align * plane,
                             f"a slab of {align} plane(s) of {ny_nx} voxels")
    slabs = tuple((z, min(z + slab_planes, nz)) for z in range(0, nz, slab_planes))
    phase1 = resident + filter_chunk * per_view_filter
    phase2 = resident + bp_chunk * chunk_cost + (0 if result_in_memory else slab_planes * plane)
    return FdkPlan(budget, device, False, backprojector, False, store, store_bytes, filter_chunk, bp_chunk, slab_planes,
                   slabs, slab_planes, result_in_memory, {"host": max(phase1, phase2), "device": 0})


def _plan_fdk_cuda(*, budget, device, backprojector, device_filter, n, nv, nu, nz, plane, align, fixed, view_raw,
                   view_store, store_bytes, host_filter, kernel_copy, short, result_in_memory, store) -> FdkPlan:
    """CUDA: the budget bounds the device pool and the host pool, each."""
    ny_nx = plane // 4
    volume_bytes = nz * plane
    dev_resident = fixed + (store_bytes if store == "device" else 0)
    host_resident = fixed + (volume_bytes if result_in_memory else 0)
    # phase 1 (filtering): per view on the device and on the host
    if device_filter:
        dev_per_view = _device_filter_bytes(nv, nu, short)
        host_per_view = view_raw + (96 * nv * nu if short else 0) + (view_store if store == "disk" else 0)
    else:
        dev_per_view = view_store if store == "device" else 0
        host_per_view = view_raw + host_filter + view_store
    if budget < dev_resident + dev_per_view:
        raise _too_small(budget, dev_resident + dev_per_view, "filtering one view on the device")
    if budget < host_resident + host_per_view:
        what = "reading and filtering one view on the host" + (" besides the returned volume" if result_in_memory else "")
        raise _too_small(budget, host_resident + host_per_view, what, _TO_FILE if result_in_memory else "give a larger budget")
    filter_chunk = int(min(n, (budget - dev_resident) // max(1, dev_per_view), (budget - host_resident) // host_per_view))
    # phase 2 (backprojection): slab + chunk on the device; chunk, staging or result on the host
    dev_chunk_cost = (view_store if store != "device" else 0) + kernel_copy
    host_chunk_cost = view_store if store == "disk" else 0
    avail_dev = budget - dev_resident
    bp_chunk = n if dev_chunk_cost == 0 else int(min(n, max(1, (avail_dev // 8) // dev_chunk_cost)))
    if host_chunk_cost:
        bp_chunk = int(min(bp_chunk, max(1, ((budget - host_resident) // 8) // host_chunk_cost)))
    if dev_chunk_cost:  # the view chunk shrinks (to one view) before the slab drops below `align` planes
        bp_chunk = int(max(1, min(bp_chunk, (avail_dev - align * plane) // dev_chunk_cost)))
    slab_planes = min(nz, _floor_to(max(0, avail_dev - bp_chunk * dev_chunk_cost) // plane, align))
    if slab_planes < align:
        raise _too_small(budget, dev_resident + dev_chunk_cost + align * plane,
                         f"a slab of {align} plane(s) of {ny_nx} voxels on the device")
    avail_host = budget - host_resident - bp_chunk * host_chunk_cost
    if result_in_memory:
        staging = slab_planes
    else:
        if avail_host < plane:
            raise _too_small(budget, budget - avail_host + plane, "staging one plane of the volume on the host")
        # copies to the output go through a host buffer of at most an eighth of the budget
        staging = int(min(slab_planes, max(1, min(avail_host, budget // 8) // plane)))
    slabs = tuple((z, min(z + slab_planes, nz)) for z in range(0, nz, slab_planes))
    peak_dev = max(dev_resident + filter_chunk * dev_per_view,
                   dev_resident + bp_chunk * dev_chunk_cost + slab_planes * plane)
    peak_host = max(host_resident + filter_chunk * host_per_view,
                    host_resident + bp_chunk * host_chunk_cost + (0 if result_in_memory else staging * plane))
    return FdkPlan(budget, device, True, backprojector, device_filter, store, store_bytes, filter_chunk, bp_chunk,
                   slab_planes, slabs, staging, result_in_memory, {"host": peak_host, "device": peak_dev})


# -- the filtered-view store ----------------------------------------------------------------------
class _SpillFile:
    """An anonymous temporary file (unlinked at once where the OS allows, so nothing is left
    behind even after a kill) holding the filtered views, read and written with plain file I/O
    (no memory map, so the process's memory stays bounded)."""

    def __init__(self, folder: str, view_shape: tuple[int, int]):
        fd, path = tempfile.mkstemp(prefix=".cbct-filtered-", suffix=".tmp", dir=folder)
        self.file = os.fdopen(fd, "r+b")
        try:
            os.unlink(path)
            self.path = None
        except OSError:  # pragma: no cover - platforms that cannot unlink open files
            self.path = path
        self.view_bytes = int(np.prod(view_shape)) * 4
        self.view_shape = view_shape

    def write(self, start: int, block: np.ndarray) -> None:
        self.file.seek(start * self.view_bytes)
        self.file.write(memoryview(np.ascontiguousarray(block, dtype=np.float32)).cast("B"))

    def read_into(self, start: int, out: np.ndarray) -> None:
        self.file.seek(start * self.view_bytes)
        view = memoryview(out).cast("B")
        got = self.file.readinto(view)
        if got != view.nbytes:
            raise OSError(f"spill file: read {got} of {view.nbytes} bytes")

    def close(self) -> None:
        self.file.close()
        if self.path:
            with contextlib.suppress(OSError):
                os.unlink(self.path)


def _check_nan_policy(nan_policy) -> str:
    if nan_policy not in NAN_POLICIES:
        raise ValueError(f"nan_policy: expected one of {', '.join(NAN_POLICIES)}, got {nan_policy!r}")
    return nan_policy


def _apply_nan_policy(block: np.ndarray, start: int, policy: str, name: str, hint: str | None = None) -> int:
    """Check a block of views for NaN/Inf: raise naming the first bad view (``"error"``) or set
    those values to 0 in place (``"zero"``); returns how many values were replaced."""
    finite = np.isfinite(block)
    if finite.all():
        return 0
    bad = int(np.flatnonzero(~finite.reshape(len(block), -1).all(axis=1))[0])
    if policy == "error":
        raise NonFiniteProjectionsError(name, start + bad, *(() if hint is None else (hint,)))
    count = int(finite.size - np.count_nonzero(finite))
    block[~finite] = 0.0
    return count


def _open_source(projections, shape):
    from . import io

    if isinstance(projections, io.BlockReader):
        if projections.shape != tuple(shape):
            raise ValueError(f"{projections.name}: expected shape {tuple(shape)} (n_views, nv, nu), got {projections.shape}")
        return projections, False
    wp = init_warp()
    if isinstance(projections, wp.array):
        projections = projections.numpy()
    return io.open_projections_reader(projections, shape), True


@contextlib.contextmanager
def _open_target(out, shape, kind: str, grid_or_geometry, attrs, inputs=()):
    """``(writer or None, result array or None)`` for ``out``: None (return an array), a file
    name (written atomically), a :class:`cbct.io.BlockWriter`, an array/dataset or a callable."""
    from . import io

    if out is None:
        yield None, np.zeros(shape, dtype=np.float32)
    elif isinstance(out, io.BlockWriter):
        if out.shape != tuple(shape):
            raise ValueError(f"out: expected a writer of shape {tuple(shape)}, got {out.shape}")
        yield out, None
    elif isinstance(out, (str, os.PathLike)):
        from .config import check_output_path

        check_output_path(os.path.abspath(os.fspath(out)), inputs, "out")
        opener = io.volume_writer if kind == "volume" else io.projections_writer
        with opener(out, grid_or_geometry, attrs=attrs) as writer:
            yield writer, None
    else:
        yield io.array_writer(out, shape), None


def _paths(source) -> list:
    if isinstance(source, (str, os.PathLike)):
        return [os.path.abspath(os.fspath(source))]
    name = getattr(getattr(source, "file", None), "filename", None) or getattr(source, "filename", None)
    return [os.path.abspath(name)] if isinstance(name, str) else []


# the largest pinned staging buffer a streamed download books (floats; two of them at once)
_DOWNLOAD_STAGE_ELEMENTS = 1 << 24
# below this many floats per buffer the staging is not worth its set-up: a plain copy instead
_MIN_DOWNLOAD_STAGE_ELEMENTS = 1 << 16


def _download(wp, source, dest: np.ndarray, ledger: "_Ledger") -> None:
    """``dest[:] = source`` (a device array into a C-contiguous host array): from CUDA through
    two pinned staging buffers booked in ``ledger`` for the copy's duration, sized to what the
    budget leaves (a CUDA copy into pageable memory runs at ~1.3 GB/s, through pinned at
    10-20 GB/s); a plain ``wp.copy`` on the CPU or when the budget leaves no room."""
    room = ledger.room("host")
    elements = _DOWNLOAD_STAGE_ELEMENTS if room is None else min(_DOWNLOAD_STAGE_ELEMENTS, room // 8)
    if source.device.is_cuda and elements >= _MIN_DOWNLOAD_STAGE_ELEMENTS and dest.flags.c_contiguous:
        with ledger.hold("download staging", 8 * elements, "host"):
            to_host(source, out=dest, stage_elements=elements, keep_staging=False)
        return
    wp.copy(_wrap_host(wp, dest), source)
    wp.synchronize_device(source.device)


def _host_staging(wp, shape: tuple, device) -> tuple:
    """A float32 host buffer of ``shape`` for copies from ``device``: pinned for a CUDA device
    (the driver's DMA reads and writes it at the bus's speed), ``(numpy view, owner)``."""
    if wp.get_device(device).is_cuda:
        owner = wp.empty(shape, dtype=wp.float32, device="cpu", pinned=True)
        return owner.numpy(), owner
    return np.zeros(shape, dtype=np.float32), None


def _wrap_host(wp, array: np.ndarray):
    """A zero-copy CPU ``wp.array`` view of a C-contiguous float32 numpy array."""
    return wp.array(array, dtype=wp.float32, device="cpu", copy=False)


# -- what a streamed call returns -----------------------------------------------------------------
@dataclass(frozen=True)
class StreamResult:
    """What :func:`cbct.fdk` and :func:`cbct.forward_project` return when given ``out=``.

    Attributes
    ----------
    out : the target the result was written to (the ``out`` argument).
    plan : :class:`FdkPlan` or :class:`ForwardPlan` -- the budget, slabs, view chunks, store.
    peak_host_bytes, peak_device_bytes : int -- the most this call held at once in each pool,
        as booked in its ledger (one pool on the CPU: both are that pool's peak).
    cuda_mempool_high_bytes : int or None -- Warp's CUDA memory pool high-water mark, where available.
    non_finite_replaced : int -- NaN/Inf projection values set to 0 (``nan_policy="zero"``; FDK only).
    """

    out: object
    plan: object
    peak_host_bytes: int
    peak_device_bytes: int
    cuda_mempool_high_bytes: Optional[int] = None
    non_finite_replaced: int = 0

    def as_dict(self) -> dict:
        """The statistics as the deprecated ``stats=`` dict held them."""
        d = {"plan": self.plan.to_dict(), "peak_host_bytes": self.peak_host_bytes,
             "peak_device_bytes": self.peak_device_bytes, "non_finite_replaced": self.non_finite_replaced}
        if self.cuda_mempool_high_bytes is not None:
            d["cuda_mempool_high_bytes"] = self.cuda_mempool_high_bytes
        return d


def _result(out, plan, ledger: "_Ledger", replaced: int) -> StreamResult:
    high = None
    if plan.device != "cpu":
        wp = init_warp()
        with contextlib.suppress(Exception):
            high = int(wp.get_mempool_used_mem_high(plan.device))
    return StreamResult(out, plan, ledger.peak["host"], ledger.peak["host"] if ledger.one_pool else ledger.peak["device"],
                        high, replaced)


def streamed_input(source) -> bool:
    """Whether ``source`` must be read block by block: a file name, a :class:`cbct.io.BlockReader`
    or an h5py dataset (arrays, ``np.memmap`` and ``wp.array`` can be used in memory)."""
    if isinstance(source, (str, os.PathLike)):
        return True
    from . import io

    return isinstance(source, io.BlockReader) or type(source).__module__.startswith("h5py")


def _deprecated(old: str, new: str) -> None:
    import warnings

    warnings.warn(f"{old} is deprecated and goes in the next release: use {new}", DeprecationWarning, stacklevel=3)


# -- FDK ------------------------------------------------------------------------------------------
def fdk_streaming(projections, geometry: Geometry, grid: VolumeGrid, *, memory_bytes=None, out=None,
                  stats: dict | None = None, nan_hint: str | None = None, **options):
    """Deprecated: ``cbct.fdk(projections, geometry, grid, memory=..., out=...)`` does this.

    Kept for one release: runs :func:`cbct.fdk`'s streaming path, fills ``stats`` (the dict of
    :meth:`StreamResult.as_dict`) and returns the volume when ``out`` is None, else None;
    ``nan_hint`` replaces the fix a :class:`NonFiniteProjectionsError` suggests.
    """
    _deprecated("cbct.streaming.fdk_streaming", "cbct.fdk(..., memory=, out=)")
    try:
        array, res = _fdk_stream(projections, geometry, grid, memory_bytes=memory_bytes, out=out, **options)
    except NonFiniteProjectionsError as exc:
        if nan_hint is None:
            raise
        raise NonFiniteProjectionsError(exc.source, exc.view, nan_hint) from None
    if stats is not None:
        stats.update(res.as_dict())
    return array


def _fdk_stream(

    projections,
    geometry: Geometry,
    grid: VolumeGrid,
    *,
    memory_bytes=None,
    out=None,
    filter: str = "ram-lak",
    cutoff: float = 1.0,
    short_scan=None,
    angular_weights=True,
    rotation_axis=None,
    device=None,
    backprojector: str = "columns",
    nan_policy: str = "error",
    spill_dir: str | None = None,
    progress: Progress = None,
    attrs: dict | None = None,
    _separate_pools: bool | None = None,
):
    """FDK reconstruction within a memory budget, streaming views and slabs: the path
    :func:`cbct.fdk` takes with ``memory=`` or ``out=``.  Returns ``(volume or None, StreamResult)``.

    Parameters
    ----------
    projections : the line integrals ``(n_views, nv, nu)``: a file name (raw float32 LE, HDF5
        dataset ``projections``, TIFF stack), a numpy array or ``np.memmap``, an h5py dataset,
        or a :class:`cbct.io.BlockReader`.  Read one chunk of views at a time.
    geometry, grid : as for :func:`cbct.fdk` (every voxel in front of the source in every view).
    memory_bytes : int or text such as ``"8GB"`` (:func:`parse_memory`), or None (no limit).
        Bounds the memory this call allocates on the device and on the host (each).
    out : None (return the volume as a float32 array; it counts against the budget), a file name
        (``.raw``/``.vol``, ``.h5``, ``.tif``: written slab by slab, atomically, with provenance
        ``attrs``), a :class:`cbct.io.BlockWriter`, a float32 array / writable ``np.memmap`` /
        h5py dataset of the grid's shape, or a callable ``out(z_start, slab)``.
    filter, cutoff, short_scan, angular_weights, rotation_axis, backprojector
        As for :func:`cbct.fdk`.
    device : None, ``"cpu"``, ``"cuda"``, ``"cuda:N"``.
    nan_policy : ``"error"`` (default: :class:`NonFiniteProjectionsError` naming the source and
        the first view holding NaN or Inf) or ``"zero"`` (such values are set to 0; the count is
        in ``stats["non_finite_replaced"]``).
    spill_dir : folder for the anonymous spill file of filtered views when they do not fit the
        budget (default: the output file's folder, else the system temporary folder).
    progress : callable ``progress(done, total)`` over filtering and backprojection work:
        ``total`` is ``n_views * (1 + number of z-slabs)`` (every view filtered once, then
        backprojected into each slab); a callable with a true ``takes_stage`` attribute (as
        :class:`cbct.progress.ProgressBar`) also gets ``stage=`` text such as ``"filtered
        164/364 views"`` or ``"backprojected 73/364 views"``.
    attrs : provenance for a file ``out`` (default: :func:`cbct.provenance.provenance_record`
        of the device and the reconstruction options).

    Returns
    -------
    ``(volume, StreamResult)``: the volume ``(nz, ny, nx)`` float32 when ``out`` is None, else
    None.  Bit-identical to the in-memory :func:`cbct.fdk` on the CPU (float rounding on CUDA)
    for every budget.
    """
    import importlib

    from .projectors import _check_geometry, _check_grid, _report

    F = importlib.import_module("cbct.fdk")  # the module (``cbct.fdk`` is the function)

    geometry = _check_geometry(geometry)
    grid = _check_grid(grid)
    device = resolve_device(device)
    name = F._canonical_filter(filter)
    c = F._check_cutoff(cutoff)
    policy = _check_nan_policy(nan_policy)
    n, (nv, nu) = geometry.n_views, geometry.shape
    # geometry and budget checks first (voxels behind the source, trajectory), before anything is read
    plan, angles, short, matrices = _preflight_fdk(geometry, grid, memory_bytes, device, backprojector, rotation_axis,
                                                   short_scan, out is None, _separate_pools)
    weights = F._fdk_view_weights(angles, short, angular_weights, n)
    if attrs is None and isinstance(out, (str, os.PathLike)):
        from .provenance import provenance_record

        attrs = provenance_record(device=device, configuration={
            "function": "cbct.fdk", "filter": name, "cutoff": c, "short_scan": short,
            "backprojector": backprojector, "memory_bytes": plan.budget_bytes, "nan_policy": policy})
    if spill_dir is None:
        spill_dir = os.path.dirname(os.path.abspath(os.fspath(out))) if isinstance(out, (str, os.PathLike)) else tempfile.gettempdir()
    ledger = _Ledger(plan.budget_bytes, plan.separate_pools)
    wp = init_warp()
    reader, owned = _open_source(projections, (n, nv, nu))
    replaced = 0
    try:
        with memory_errors(device), _open_target(out, grid.shape, "volume", grid, attrs, _paths(projections)) as (writer, result):
            if result is not None:
                # the plan counts the result from the start when it is returned
                ledger.take("result", result.nbytes, "host")
            # progress counts every view filtered once and backprojected into each slab; the
            # stage text says which (``takes_stage`` callables, see cbct.progress)
            total = n + len(plan.slabs) * n
            done = [0]

            def step(k, stage=None):
                done[0] += k
                _report(progress, done[0], total, stage)

            store, spill = _fdk_filter_phase(wp, reader, geometry, angles, name, c, short, plan, ledger, policy,
                                             spill_dir, step)
            replaced = store.pop("replaced")
            try:
                _fdk_backprojection_phase(wp, grid, matrices, weights, plan, ledger, store, spill, writer, result, step)
            finally:
                if spill is not None:
                    spill.close()
    finally:
        if owned:
            reader.close()
    return result, _result(out, plan, ledger, replaced)


def _preflight_fdk(geometry, grid, memory_bytes, device, backprojector, rotation_axis, short_scan, result_in_memory,
                   separate_pools):
    import importlib

    # the ramp filter's import, here and not on the first filtered view: callers open their output
    # (a temporary file) after these checks, and an import is not safe to interrupt (a Ctrl-C inside
    # scipy's second-long first import can be lost, leave a half-made module or end the process by
    # SIGINT past the CLI's handler)
    importlib.import_module("scipy.fft")
    F = importlib.import_module("cbct.fdk")
    angles = F.trajectory_angles(geometry, rotation_axis=rotation_axis)
    short = F._resolve_short_scan(angles, short_scan)
    matrices = F._voxel_matrices(geometry, grid)
    plan = plan_fdk(geometry, grid, memory_bytes=memory_bytes, device=device, backprojector=backprojector,
                    short_scan=short, result_in_memory=result_in_memory, separate_pools=separate_pools)
    return plan, angles, short, matrices


def check_fdk(geometry: Geometry, grid: VolumeGrid, *, memory_bytes=None, device=None, backprojector: str = "columns",
              rotation_axis=None, short_scan=None, result_in_memory: bool = False) -> FdkPlan:
    """Everything :func:`cbct.fdk` (streaming) checks before it reads a projection -- the trajectory,
    voxels behind the source, the budget -- without reading or allocating anything big;
    returns the :class:`FdkPlan` (raises the same one-line ``ValueError``s)."""
    from .projectors import _check_geometry, _check_grid

    return _preflight_fdk(_check_geometry(geometry), _check_grid(grid), memory_bytes, resolve_device(device),
                          backprojector, rotation_axis, short_scan, result_in_memory, None)[0]


def _fdk_filter_phase(wp, reader, geometry, angles, name, c, short, plan, ledger, policy, spill_dir, step):
    """Filter every view once into the store; returns ``(store dict, spill file or None)``."""
    device = plan.device
    n, (nv, nu) = geometry.n_views, geometry.shape
    padded = plan.backprojector != "voxel"
    view_shape = (nv + 2, nu + 2) if padded else (nv, nu)
    store = {"where": plan.store, "replaced": 0}
    spill = None
    if plan.store == "device":
        store["array"] = wp.zeros((n, *view_shape), dtype=wp.float32, device=device)
        ledger.take("filtered views", plan.store_bytes, "device")
    elif plan.store == "host":
        store["array"] = np.zeros((n, *view_shape), dtype=np.float32)
        ledger.take("filtered views", plan.store_bytes, "host")
    else:
        spill = _SpillFile(spill_dir, view_shape)
    store["view_shape"] = view_shape
    try:
        _filter_views(wp, reader, geometry, angles, name, c, short, plan, ledger, policy, step, store, spill)
    except BaseException:
        if spill is not None:
            spill.close()
        raise
    return store, spill


def _filter_views(wp, reader, geometry, angles, name, c, short, plan, ledger, policy, step, store, spill):
    from .fdk import _DeviceFilter, _parker_chunk

    device = plan.device
    n, (nv, nu) = geometry.n_views, geometry.shape
    padded = plan.backprojector != "voxel"
    view_shape = store["view_shape"]
    device_filter = _DeviceFilter(geometry, angles, name, c, device) if plan.device_filter else None
    chunk = plan.filter_chunk
    host_buffer = None
    if plan.store == "disk":
        host_buffer = np.zeros((chunk, *view_shape), dtype=np.float32)
        ledger.take("filtered chunk", host_buffer.nbytes, "host")
    try:
        for a in range(0, n, chunk):
            b = min(a + chunk, n)
            with ledger.hold("projections chunk", (b - a) * nv * nu * 4, "host"):
                block = reader.read(a, b)
                store["replaced"] += _apply_nan_policy(block, a, policy, reader.name)
                pre = None
                if device_filter is not None:
                    with ledger.hold("device filter", (b - a) * _device_filter_bytes(nv, nu, short), "device"), \
                            ledger.hold("parker weights", (b - a) * 96 * nv * nu if short else 0, "host"):
                        pre = _parker_chunk(geometry, angles, a, b) if short else None
                        filtered = device_filter(block, a, b, pre)
                        del pre
                        _store_device_chunk(wp, store, spill, host_buffer, a, b, filtered)
                        del filtered
                else:
                    with ledger.hold("host filter", (b - a) * _host_filter_bytes(nv, nu, short), "host"):
                        pre = _parker_chunk(geometry, angles, a, b) if short else None
                        _filter_host_chunk(wp, store, spill, host_buffer, block, geometry, a, b, angles, name, c, pre,
                                           padded, ledger)
                        del pre
                del block
            step(b - a, f"filtered {b}/{n} views")
    finally:
        if host_buffer is not None:
            ledger.give(host_buffer.nbytes, "host")


def _store_device_chunk(wp, store, spill, host_buffer, a, b, filtered):
    """A filtered, bordered device chunk into the store."""
    if store["where"] == "device":
        wp.copy(store["array"][a:b], filtered)
    elif store["where"] == "host":
        wp.copy(_wrap_host(wp, store["array"][a:b]), filtered)
    else:
        wp.copy(_wrap_host(wp, host_buffer[: b - a]), filtered)
        wp.synchronize_device(filtered.device)  # the host buffer is read next
        spill.write(a, host_buffer[: b - a])


def _filter_host_chunk(wp, store, spill, host_buffer, block, geometry, a, b, angles, name, c, pre, padded, ledger):
    """Filter views ``a:b`` on the host straight into the store (bordered for the column
    kernels), as :func:`cbct.fdk` filters them (the same pieces of arithmetic, so the same bits)."""
    from .fdk import _filter_bordered, _filter_chunk

    view_shape = store["view_shape"]
    staged = None
    if store["where"] == "host":
        dest = store["array"][a:b]
    elif store["where"] == "disk":
        dest = host_buffer[: b - a]
    else:  # on the device (the voxel kernel on CUDA, filtered on the host): staged on the host
        staged = np.zeros((b - a, *view_shape), dtype=np.float32)
        ledger.take("upload chunk", staged.nbytes, "host")
        dest = staged
    try:
        if padded:
            _filter_bordered(block, geometry, a, b, angles, name, c, pre, out=dest)
        else:
            _filter_chunk(block, geometry, a, b, angles, name, c, pre, out=dest)
        if store["where"] == "disk":
            spill.write(a, dest)
        elif staged is not None:
            wp.copy(store["array"][a:b], _wrap_host(wp, staged))
            wp.synchronize_device(store["array"].device)
    finally:
        if staged is not None:
            ledger.give(staged.nbytes, "host")


def _fdk_backprojection_phase(wp, grid, matrices, weights, plan, ledger, store, spill, writer, result, step):
    from .fdk import _Backprojector

    device = plan.device
    nz, ny, nx = grid.shape
    n = len(weights)
    view_shape = store["view_shape"]
    padded = plan.backprojector != "voxel"
    chunk = plan.backprojection_chunk
    cuda = plan.separate_pools
    kernel_copy = _kernel_copy_bytes(plan.backprojector, device, view_shape[0] - 2, view_shape[1] - 2) if padded else 0
    # buffers reused by every slab
    slab_buffer = None
    if not (result is not None and not cuda):
        slab_buffer = wp.zeros((plan.slab_planes, ny, nx), dtype=wp.float32, device=device)
        ledger.take("volume slab", slab_buffer.capacity, "device")
    chunk_host = chunk_device = None
    if store["where"] == "disk":
        chunk_host = np.zeros((chunk, *view_shape), dtype=np.float32)
        ledger.take("views chunk", chunk_host.nbytes, "host")
    if cuda and store["where"] != "device":
        chunk_device = wp.zeros((chunk, *view_shape), dtype=wp.float32, device=device)
        ledger.take("views chunk", chunk_device.capacity, "device")
    staging = staging_owner = None
    if cuda and writer is not None:
        staging, staging_owner = _host_staging(wp, (plan.staging_planes, ny, nx), device)
        ledger.take("staging", staging.nbytes, "host")
    mats = np.ascontiguousarray(matrices)
    n_slabs = len(plan.slabs)
    for s, (z0, z1) in enumerate(plan.slabs):
        if slab_buffer is None:
            volume = _wrap_host(wp, result[z0:z1])  # accumulate straight into the returned array
        else:
            volume = slab_buffer[: z1 - z0]
            volume.zero_()
        bp = _Backprojector(grid, device, plan.backprojector, z_range=(z0, z1), volume=volume)
        for a in range(0, n, chunk):
            b = min(a + chunk, n)
            if store["where"] == "device":
                views = store["array"][a:b]
            elif store["where"] == "host":
                views = _wrap_host(wp, store["array"][a:b])
            else:
                spill.read_into(a, chunk_host[: b - a])
                views = _wrap_host(wp, chunk_host[: b - a])
            if chunk_device is not None:
                wp.copy(chunk_device[: b - a], views)
                views = chunk_device[: b - a]
            # the kernel's copy of the chunk (quads or texture): the plan books it
            with ledger.hold("kernel copy", (b - a) * kernel_copy, "device" if cuda else "host"):
                bp.add(views, mats[a:b], weights[a:b], padded=padded)
            step(b - a, f"backprojected {b}/{n} views" + (f" into slab {s + 1}/{n_slabs}" if n_slabs > 1 else ""))
        _deliver_slab(wp, volume, z0, z1, writer, result, staging, cuda, ledger)
        del bp


def _deliver_slab(wp, volume, z0, z1, writer, result, staging, cuda, ledger):
    if not cuda:
        if writer is not None:
            writer.write(z0, volume.numpy())
        return  # a view of the result: already in place
    if result is not None:
        _download(wp, volume, result[z0:z1], ledger)
        return
    k = staging.shape[0]
    for p in range(0, z1 - z0, k):
        q = min(p + k, z1 - z0)
        wp.copy(_wrap_host(wp, staging[: q - p]), volume[p:q])
        wp.synchronize_device(volume.device)
        writer.write(z0 + p, staging[: q - p])


# -- forward projection ---------------------------------------------------------------------------
@dataclass(frozen=True)
class ForwardPlan(_PlanDict):
    """How :func:`cbct.forward_project` (streaming) splits the work.

    ``resident``: the whole volume is on the device (one pass over chunks of ``view_chunk``
    views; on CUDA it is uploaded ``upload_planes`` planes at a time); otherwise z-slabs of
    ``slab_planes`` planes (plus one halo plane for ray-marching) are swept up and down for
    every chunk of views.  ``method="joseph"`` is always resident: its plane copies of the
    whole volume (for ``plane_axes``, ``copy_bytes`` together, ``build_bytes`` more while the
    quad samplers make them) are built from slabs of ``upload_planes`` planes; the volume
    itself is not kept.
    """

    budget_bytes: int | None
    device: str
    separate_pools: bool
    resident: bool
    view_chunk: int
    slab_planes: int
    slabs: tuple
    upload_planes: int
    result_in_memory: bool
    estimated_peak: dict = field(default_factory=dict)
    method: str = "siddon"
    sampler: str = "exact"
    plane_axes: tuple = ()
    copy_bytes: int = 0
    build_bytes: int = 0


def plan_forward(geometry: Geometry, grid: VolumeGrid, *, memory_bytes=None, device=None,
                 result_in_memory: bool = True, volume_in_place: bool = False,
                 separate_pools: bool | None = None, method: str = "siddon",
                 sampler: str = "exact") -> ForwardPlan:
    """The work split :func:`cbct.forward_project` (streaming) uses (see :class:`ForwardPlan`).

    ``result_in_memory``: the projections are returned as an array (counted against the host
    budget); ``volume_in_place``: the volume is a float32 C-contiguous host array the CPU
    kernels read in place (not counted); ``separate_pools`` as for :func:`plan_fdk`;
    ``method``, ``sampler`` as for :func:`cbct.forward_project` (streaming).  Raises ``ValueError`` when the budget
    cannot hold one view and a slab of two planes (``"joseph"``: one view, one plane and the
    plane copies).
    """
    device = resolve_device(device)
    budget = None if memory_bytes is None else parse_memory(memory_bytes)
    if method == "joseph":
        return _plan_forward_joseph(geometry, grid, budget, device, result_in_memory, volume_in_place,
                                    separate_pools, _streaming_sampler(method, sampler))
    n, (nv, nu) = geometry.n_views, geometry.shape
    nz, ny, nx = grid.shape
    plane = ny * nx * 4
    view = nv * nu * 4
    volume_bytes = nz * plane
    cuda = device != "cpu" if separate_pools is None else bool(separate_pools)
    if cuda:
        volume_in_place = False
    fixed = _FIXED_BYTES + _PER_VIEW_FIXED_BYTES * n
    result_bytes = n * view if result_in_memory else 0
    # a buffer of views besides the result: on CUDA always (device side), on the CPU only when
    # writing to a file (with a result array the kernels write into it)
    per_view_dev = view if cuda else (0 if result_in_memory else view)
    per_view_host = view if (cuda and not result_in_memory) else 0
    slabs_whole = ((0, nz),)
    if budget is None:
        chunk = min(n, max(1, (1 << 24) // max(1, nv * nu)))
        peak = {"host": fixed + result_bytes + (0 if volume_in_place else volume_bytes) + chunk * per_view_host,
                "device": (volume_bytes + chunk * view) if cuda else 0}
        return ForwardPlan(None, device, cuda, True, chunk, nz, slabs_whole, nz, result_in_memory, peak)
    host_avail = budget - fixed - result_bytes
    dev_avail = budget - fixed
    if host_avail < max(per_view_host, 1):
        if result_in_memory:
            raise _too_small(budget, fixed + result_bytes + view, "returning the projections as an array", _TO_FILE)
        raise _too_small(budget, fixed + view, "streaming the projections to out (one view at a time)")
    if cuda:
        upload = int(min(nz, max(1, (host_avail // 4) // plane)))
        if dev_avail >= volume_bytes + view and host_avail >= upload * plane + per_view_host:
            chunk = int(min(n, (dev_avail - volume_bytes) // view,
                            (host_avail - upload * plane) // per_view_host if per_view_host else n))
            return ForwardPlan(budget, device, cuda, True, chunk, nz, slabs_whole, upload, result_in_memory,
                               {"host": fixed + result_bytes + max(upload * plane, chunk * per_view_host),
                                "device": fixed + volume_bytes + chunk * view})
    else:
        vol_cost = 0 if volume_in_place else volume_bytes
        if host_avail >= vol_cost + per_view_dev:
            chunk = n if per_view_dev == 0 else int(min(n, (host_avail - vol_cost) // per_view_dev))
            return ForwardPlan(budget, device, cuda, True, chunk, nz, slabs_whole, nz, result_in_memory,
                               {"host": fixed + result_bytes + vol_cost + chunk * per_view_dev, "device": 0})
    # slab mode: the ray sums of a chunk of views (on the CPU written into the result when there
    # is one) and a slab plus halo plane (on CUDA read on the host, then uploaded).  Half of the
    # budget for each: fewer passes over the volume either way.
    accum_per_view = view if cuda else per_view_dev
    if cuda:
        chunk = int(min(n, max(1, (dev_avail // 2) // view),
                        max(1, (host_avail // 2) // per_view_host) if per_view_host else n))
        planes = min((dev_avail - chunk * view) // plane, (host_avail - chunk * per_view_host) // plane)
    else:
        chunk = n if accum_per_view == 0 else int(min(n, max(1, (host_avail // 2) // accum_per_view)))
        planes = (host_avail - chunk * accum_per_view) // plane
    slab_planes = int(min(nz, planes - 1))
    if slab_planes < 1:
        raise _too_small(budget, fixed + result_bytes + view + 2 * plane,
                         f"one view and a slab of 2 planes of {ny} x {nx} voxels")
    slabs = tuple((z, min(z + slab_planes, nz)) for z in range(0, nz, slab_planes))
    slab_bytes = (slab_planes + 1) * plane
    peak = {"host": fixed + result_bytes + slab_bytes + chunk * (per_view_host if cuda else accum_per_view),
            "device": (fixed + slab_bytes + chunk * view) if cuda else 0}
    return ForwardPlan(budget, device, cuda, False, chunk, slab_planes, slabs, slab_planes + 1, result_in_memory, peak)


def _plan_forward_joseph(geometry, grid, budget, device, result_in_memory, volume_in_place, separate_pools, sampler):
    """:func:`plan_forward` for ``method="joseph"``: the plane copies stay resident while the
    views are projected; the volume passes through in slabs while they are built."""
    from .projectors import _plane_axes, _plane_copy_bytes

    n, (nv, nu) = geometry.n_views, geometry.shape
    nz, ny, nx = grid.shape
    plane, view = ny * nx * 4, nv * nu * 4
    axes = tuple(_plane_axes(geometry, grid))
    copies, build = _plane_copy_bytes(grid, axes, sampler)
    cuda = device != "cpu" if separate_pools is None else bool(separate_pools)
    in_place = volume_in_place and not cuda
    fixed = _FIXED_BYTES + _PER_VIEW_FIXED_BYTES * n
    result_bytes = n * view if result_in_memory else 0
    per_view_dev = view if cuda else (0 if result_in_memory else view)
    per_view_host = view if (cuda and not result_in_memory) else 0
    whole = ((0, nz),)

    def plan(budget_bytes, chunk, upload, host_peak, device_peak):
        return ForwardPlan(budget_bytes, device, cuda, True, int(chunk), nz, whole, int(upload), result_in_memory,
                           {"host": host_peak, "device": device_peak}, "joseph", sampler, axes, copies, build)

    # in the copies' pool (device on CUDA, host on the CPU): while building, the copies, the
    # building temporaries and an upload slab; then the copies and a chunk of views
    slab_cost = 0 if in_place else plane  # per plane of an upload slab
    if budget is None:
        chunk = min(n, max(1, (1 << 24) // max(1, nv * nu)))
        upload = nz
        if cuda:
            return plan(None, chunk, upload, fixed + result_bytes + max(upload * plane, chunk * per_view_host),
                        fixed + copies + max(build + upload * plane, chunk * view))
        return plan(None, chunk, upload,
                    fixed + result_bytes + copies + max(build + upload * slab_cost, chunk * per_view_dev), 0)
    host_avail = budget - fixed - result_bytes
    dev_avail = budget - fixed
    what = (f"method='joseph' (its plane copies of the whole volume, {format_bytes(copies + build, round_up=True)} "
            "while they are built, one plane and one view)")
    remedy = "give a larger budget, or use method='raymarch' (z-slabs within the budget)"
    if cuda:
        need_dev = copies + max(build + plane, view)
        need_host = max(plane, per_view_host)
        if dev_avail < need_dev or host_avail < need_host:
            host_short = dev_avail >= need_dev and result_in_memory  # only the returned array is in the way
            raise _too_small(budget, fixed + max(need_dev, result_bytes + need_host), what,
                             _TO_FILE if host_short else remedy)
        upload = min(nz, max(1, min(host_avail // 4, dev_avail - copies - build) // plane))
        chunk = min(n, (dev_avail - copies) // view, host_avail // per_view_host if per_view_host else n)
        return plan(budget, chunk, upload, fixed + result_bytes + max(upload * plane, chunk * per_view_host),
                    fixed + copies + max(build + upload * plane, chunk * view))
    need = copies + max(build + slab_cost, per_view_dev)
    if host_avail < need:
        raise _too_small(budget, fixed + result_bytes + need, what, remedy)
    upload = nz if in_place else min(nz, max(1, (host_avail - copies - build) // plane))
    chunk = n if per_view_dev == 0 else min(n, (host_avail - copies) // per_view_dev)
    return plan(budget, chunk, upload,
                fixed + result_bytes + copies + max(build + upload * slab_cost, chunk * per_view_dev), 0)


# the samplers the streaming forward projection takes: Joseph's plane-copy ones (the texture samplers
# need the whole volume as a texture)
_STREAMING_SAMPLERS = {"siddon": ("exact",), "raymarch": ("exact",), "joseph": ("exact", "half", "quads", "half-quads")}


def _streaming_sampler(method: str, sampler: str) -> str:
    if sampler not in _STREAMING_SAMPLERS.get(method, ("exact",)):
        raise ValueError(f"sampler: expected one of {', '.join(repr(x) for x in _STREAMING_SAMPLERS[method])} with "
                         f"method={method!r} when streaming, got {sampler!r} (the texture samplers: "
                         "cbct.forward_project with the volume in memory)")
    return sampler


def forward_project_streaming(volume, geometry: Geometry, grid: VolumeGrid, *, memory_bytes=None, out=None,
                              stats: dict | None = None, **options):
    """Deprecated: ``cbct.forward_project(volume, geometry, grid, memory=..., out=...)`` does this.

    Kept for one release: runs :func:`cbct.forward_project`'s streaming path, fills ``stats``
    (:meth:`StreamResult.as_dict` without ``non_finite_replaced``) and returns the projections
    when ``out`` is None, else None.
    """
    _deprecated("cbct.streaming.forward_project_streaming", "cbct.forward_project(..., memory=, out=)")
    array, res = _forward_stream(volume, geometry, grid, memory_bytes=memory_bytes, out=out, **options)
    if stats is not None:
        stats.update(res.as_dict())
        stats.pop("non_finite_replaced", None)
    return array


def _forward_stream(
    volume,
    geometry: Geometry,
    grid: VolumeGrid,
    *,
    memory_bytes=None,
    out=None,
    method: str = "siddon",
    n_steps: int | None = None,
    step_mm: float | None = None,
    device=None,
    progress: Progress = None,
    attrs: dict | None = None,
    sampler: str = "exact",
    _separate_pools: bool | None = None,
):
    """Line integrals within a memory budget: the path :func:`cbct.forward_project` takes with
    ``memory=`` or ``out=``.  Returns ``(projections or None, StreamResult)``.

    Parameters
    ----------
    volume : ``(nz, ny, nx)`` on ``grid``: a file name (raw float32 LE, HDF5 dataset ``volume``,
        TIFF stack), a numpy array or ``np.memmap``, an h5py dataset, or a
        :class:`cbct.io.BlockReader`.
    geometry, grid, method, n_steps, step_mm : as for :func:`cbct.forward_project`.
    memory_bytes : int, text such as ``"8GB"``, or None (no limit); bounds the memory this call
        allocates on the device and on the host (each).  When the volume does not fit, z-slabs
        are swept up and down for every chunk of views (bit-identical results, more passes).
        ``method="joseph"`` keeps its plane copies of the whole volume (one per dominant axis
        in use: :class:`ForwardPlan` ``copy_bytes``) resident and builds them from slabs of
        the volume, so the budget must hold the copies; a smaller one is a one-line error
        suggesting ``"raymarch"``.
    sampler : ``"exact"``; with ``method="joseph"`` also ``"half"`` (float16 copies: half the
        memory), ``"quads"``, ``"half-quads"`` as for :func:`cbct.forward_project` (the texture
        samplers need the volume in memory: use :func:`cbct.forward_project`).
    out : None (return the projections as an array; it counts against the budget), a file name
        (``.raw``/``.vol``, ``.h5``, ``.tif``: written chunk by chunk, atomically), a
        :class:`cbct.io.BlockWriter`, a float32 array / writable ``np.memmap`` / h5py dataset of
        shape ``(n_views, nv, nu)``, or a callable ``out(view_start, chunk)``.
    device, attrs : as for :func:`_fdk_stream`.
    progress : callable ``progress(done, total)`` over passes of views through the volume:
        ``total`` is ``n_views`` when the volume fits, else ``n_views * 2 * number of z-slabs``
        (each chunk of views sweeps the slabs up and down); ``stage=`` text such as
        ``"projected 120/364 views"`` as for :func:`_fdk_stream`.

    Returns
    -------
    ``(projections, StreamResult)``: the projections ``(n_views, nv, nu)`` float32 when ``out``
    is None, else None.  Bit-identical to the in-memory :func:`cbct.forward_project` for every budget.
    """
    from . import io
    from .projectors import _check_geometry, _check_grid, _edge_index_geometry, _load_kernels, _report

    geometry = _check_geometry(geometry)
    grid = _check_grid(grid)
    if method not in ("siddon", "raymarch", "joseph"):
        raise ValueError(f"method: expected 'siddon', 'raymarch' or 'joseph', got {method!r}")
    from .projectors import _VOXEL_CENTRES, _ray_sampling

    n_steps, step_mm = _ray_sampling(method, n_steps, step_mm, grid)
    sampler = _streaming_sampler(method, sampler)
    device = resolve_device(device)
    wp = init_warp()
    if isinstance(volume, wp.array):
        volume = volume.numpy()
    in_place = (device == "cpu" and type(volume) is np.ndarray and volume.dtype == np.float32
                and volume.flags.c_contiguous and volume.shape == grid.shape)
    plan = plan_forward(geometry, grid, memory_bytes=memory_bytes, device=device, result_in_memory=out is None,
                        volume_in_place=in_place, separate_pools=_separate_pools, method=method, sampler=sampler)
    in_place = in_place and not plan.separate_pools
    n, (nv, nu) = geometry.n_views, geometry.shape
    if attrs is None and isinstance(out, (str, os.PathLike)):
        from .provenance import provenance_record

        attrs = provenance_record(device=device, configuration={
            "function": "cbct.forward_project", "method": method, "sampler": sampler, "n_steps": None if step_mm else ("voxel-centres" if method == "joseph" and n_steps == _VOXEL_CENTRES else n_steps), "step_mm": step_mm or None,
            "memory_bytes": plan.budget_bytes})
    ledger = _Ledger(plan.budget_bytes, plan.separate_pools)
    K = _load_kernels(device)
    owned = not isinstance(volume, io.BlockReader)
    reader = io.open_volume_reader(volume, grid) if owned else volume
    try:
        if reader.shape != grid.shape:
            raise ValueError(f"{reader.name}: expected shape {grid.shape} (nz, ny, nx) matching the grid, got {reader.shape}")
        with memory_errors(device), _open_target(out, (n, nv, nu), "projections", geometry, attrs, _paths(volume)) as (writer, result):
            if result is not None:
                ledger.take("result", result.nbytes, "host")
            run = _ForwardRun(wp, K, plan, ledger, grid, _edge_index_geometry(geometry, grid, device), method,
                              (n_steps, step_mm), (nv, nu))
            # progress counts every pass of a view through the volume (two per slab when slabs
            # are swept); the stage text counts the finished views
            total = n * (1 if plan.resident else 2 * len(plan.slabs))
            done = [0]

            def step(k, stage=None):
                done[0] += k
                _report(progress, done[0], total, stage)

            if plan.resident:
                run.resident(reader, volume if in_place else None, writer, result, n, step)
            else:
                run.sweep_slabs(reader, writer, result, n, step)
    finally:
        if owned:
            reader.close()
    return result, _result(out, plan, ledger, 0)


def _check_finite_planes(block: np.ndarray, z_start: int, name: str) -> None:
    """Raise ``ValueError`` naming ``name`` and the first z-plane of ``block`` (planes from
    ``z_start`` on) that holds NaN or Inf: line integrals through such a volume are NaN."""
    finite = np.isfinite(block)
    if finite.all():
        return
    plane = z_start + int(np.flatnonzero(~finite.reshape(len(block), -1).all(axis=1))[0])
    raise ValueError(f"{name}: contains NaN or Inf values (first in z-plane {plane}); its line integrals would be NaN")


class _ForwardRun:
    """The launches of :func:`cbct.forward_project` (streaming)."""

    def __init__(self, wp, K, plan, ledger, grid, geom, method, sampling, det_shape):
        self.wp, self.K, self.plan, self.ledger, self.grid = wp, K, plan, ledger, grid
        self.rays = geom  # kernels.projectors.RayGeometry
        self.method, (self.n_steps, self.step_mm) = method, sampling  # (n_steps, step_mm) of _ray_sampling
        self.nv, self.nu = det_shape
        self.device = plan.device
        self.staged = plan.separate_pools  # device buffers apart from host arrays (CUDA)
        self.dummy = wp.zeros((1, 1, 1), dtype=wp.float32, device=self.device)
        self.joseph = None  # (kernel, plane copies, present flags) once built
        self.shape_xyz = wp.vec3i(grid.nx, grid.ny, grid.nz)

    def launch(self, volume, a, b, out, slab, direction, first, last, accum):
        """Views ``a:b`` into rows ``0 .. b - a`` of ``out`` (and ``accum``), tracing grid planes
        ``slab = (z_lo, z_hi)`` held in ``volume`` from plane ``z_lo`` on; CPU: split over cores."""
        wp, K, device = self.wp, self.K, self.device
        nz = self.grid.nz
        z_lo, z_hi = slab

        def one(piece):
            p, q = piece
            acc = accum[p - a : q - a] if accum is not None else self.dummy
            dest = out[p - a : q - a]
            if self.method == "siddon":
                args = [volume, self.rays, p, 0, nz, z_lo, z_hi, z_lo,
                        direction, first, last, acc, dest]
                wp.launch(K.siddon_forward, dim=(q - p, self.nv, self.nu), inputs=args, device=device)
            elif self.method == "joseph":  # resident only: the whole volume in the plane copies
                forward, copies, present = self.joseph
                args = [*copies, present, self.shape_xyz, self.rays,
                        self.n_steps, p, 0, dest]
                wp.launch(forward, dim=(q - p, self.nv, self.nu), inputs=args, device=device)
            else:
                lo = -K.NO_BOUND if z_lo == 0 else z_lo
                hi = K.NO_BOUND if z_hi == nz else z_hi
                args = [volume, self.rays, self.n_steps, self.step_mm, p, 0,
                        nz, lo, hi,
                        z_lo, direction, first, last, acc, dest]
                wp.launch(K.raymarch_forward, dim=(q - p, self.nv, self.nu), inputs=args, device=device)

        if device == "cpu":
            cpu_parallel_map(one, [(a + s, a + t) for s, t in split_range(b - a, 4 * cpu_workers())])
        else:
            one((a, b))

    def views_buffer(self, writer, result):
        """The device buffer for a chunk of views (None on the CPU with a result array: the
        kernels write into it), and host staging for CUDA writes to a file."""
        wp, chunk = self.wp, self.plan.view_chunk
        buffer = staging = None
        if not (result is not None and not self.staged):
            buffer = wp.zeros((chunk, self.nv, self.nu), dtype=wp.float32, device=self.device)
            self.ledger.take("views chunk", buffer.capacity, "device")
        if self.staged and writer is not None:
            staging, self.staging_owner = _host_staging(wp, (chunk, self.nv, self.nu), self.device)
            self.ledger.take("staging", staging.nbytes, "host")
        return buffer, staging

    def target(self, a, b, result, buffer):
        if buffer is None:
            return _wrap_host(self.wp, result[a:b])
        return buffer[: b - a]

    def deliver(self, a, b, target, writer, result, staging):
        wp = self.wp
        if result is not None:
            if self.staged:
                _download(wp, target, result[a:b], self.ledger)
            return
        if not self.staged:
            writer.write(a, target.numpy())
        else:
            wp.copy(_wrap_host(wp, staging[: b - a]), target)
            wp.synchronize_device(self.device)
            writer.write(a, staging[: b - a])

    def joseph_slabs(self, reader, in_place):
        """The volume's z-slabs of ``upload_planes`` planes on the device, in order (for
        :func:`cbct.projectors._plane_copies`), each booked while it is held."""
        wp, plan, ledger, grid = self.wp, self.plan, self.ledger, self.grid
        if in_place is not None:
            _check_finite_planes(in_place, 0, reader.name)
            yield 0, _wrap_host(wp, in_place)
            return
        plane = grid.ny * grid.nx * 4
        device_slab = None
        if self.staged:
            device_slab = wp.zeros((plan.upload_planes, grid.ny, grid.nx), dtype=wp.float32, device=self.device)
            ledger.take("volume upload", device_slab.capacity, "device")
        try:
            for z in range(0, grid.nz, plan.upload_planes):
                q = min(z + plan.upload_planes, grid.nz)
                with ledger.hold("volume upload", (q - z) * plane, "host"):
                    block = reader.read(z, q)
                    _check_finite_planes(block, z, reader.name)
                    if not self.staged:
                        yield z, _wrap_host(wp, block)
                        continue
                    wp.copy(device_slab[: q - z], _wrap_host(wp, block))
                    wp.synchronize_device(self.device)
                    yield z, device_slab[: q - z]
                    wp.synchronize_device(self.device)  # the copies are made before the slab is reused
                    del block
        finally:
            if device_slab is not None:
                ledger.give(device_slab.capacity, "device")
                del device_slab

    def resident(self, reader, in_place, writer, result, n, step):
        wp, plan, ledger, grid = self.wp, self.plan, self.ledger, self.grid
        nz = grid.nz
        plane = grid.ny * grid.nx * 4
        volume = None
        if self.method == "joseph":
            from .projectors import _plane_copies

            ledger.take("plane copies", plan.copy_bytes, "device")
            with ledger.hold("plane copies (building)", plan.build_bytes, "device"):
                self.joseph = _plane_copies(lambda: self.joseph_slabs(reader, in_place), grid,
                                            list(plan.plane_axes), plan.sampler, self.device)
        elif in_place is not None:
            _check_finite_planes(in_place, 0, reader.name)
            volume = _wrap_host(wp, in_place)
        elif not self.staged:
            volume_host = reader.read(0, nz)
            ledger.take("volume", volume_host.nbytes, "host")
            _check_finite_planes(volume_host, 0, reader.name)
            volume = _wrap_host(wp, volume_host)
        else:
            volume = wp.zeros(grid.shape, dtype=wp.float32, device=self.device)
            ledger.take("volume", volume.capacity, "device")
            for z in range(0, nz, plan.upload_planes):
                q = min(z + plan.upload_planes, nz)
                with ledger.hold("volume upload", (q - z) * plane, "host"):
                    block = reader.read(z, q)
                    _check_finite_planes(block, z, reader.name)
                    wp.copy(volume[z:q], _wrap_host(wp, block))
                    wp.synchronize_device(self.device)
                    del block
        buffer, staging = self.views_buffer(writer, result)
        chunk = plan.view_chunk
        for a in range(0, n, chunk):
            b = min(a + chunk, n)
            target = self.target(a, b, result, buffer)
            self.launch(volume, a, b, target, (0, nz), 0, 1, 1, None)
            self.deliver(a, b, target, writer, result, staging)
            step(b - a, f"projected {b}/{n} views")

    def _load(self, reader, k, device_slab):
        """Slab ``k`` (with the ray-marcher's halo plane) as a device array; returns
        ``(array, host bytes held)``."""
        z_lo, z_hi = self.plan.slabs[k]
        z_end = min(z_hi + (1 if self.method == "raymarch" else 0), self.grid.nz)
        nbytes = (z_end - z_lo) * self.grid.ny * self.grid.nx * 4
        self.ledger.take("volume slab", nbytes, "host")
        block = reader.read(z_lo, z_end)
        _check_finite_planes(block, z_lo, reader.name)
        if not self.staged:
            return _wrap_host(self.wp, block), block, nbytes  # the kernels read the block in place
        self.wp.copy(device_slab[: z_end - z_lo], _wrap_host(self.wp, block))
        self.wp.synchronize_device(self.device)
        del block
        self.ledger.give(nbytes, "host")
        return device_slab[: z_end - z_lo], None, 0

    def sweep_slabs(self, reader, writer, result, n, step):
        wp, plan, ledger, grid = self.wp, self.plan, self.ledger, self.grid
        ny, nx = grid.ny, grid.nx
        device_slab = None
        if self.staged:
            device_slab = wp.zeros((plan.slab_planes + 1, ny, nx), dtype=wp.float32, device=self.device)
            ledger.take("volume slab", device_slab.capacity, "device")
        buffer, staging = self.views_buffer(writer, result)
        S = len(plan.slabs)
        # up for the rays going up, then down for the others: each ray meets its slabs in order
        sweeps = [(k, +1) for k in range(S)] + [(k, -1) for k in reversed(range(S))]
        loaded = None  # (k, device array, host block, host bytes held); kept across view chunks
        chunk = plan.view_chunk
        try:
            for a in range(0, n, chunk):
                b = min(a + chunk, n)
                acc = self.target(a, b, result, buffer)
                passes = 0
                for k, direction in sweeps:
                    if loaded is None or loaded[0] != k:
                        if loaded is not None:
                            ledger.give(loaded[3], "host")
                        loaded = None
                        loaded = (k, *self._load(reader, k, device_slab))
                    first = int(k == 0) if direction > 0 else int(k == S - 1)
                    last = int(k == S - 1) if direction > 0 else int(k == 0)
                    self.launch(loaded[1], a, b, acc, plan.slabs[k], direction, first, last, acc)
                    passes += 1
                    if passes < len(sweeps):
                        step(b - a, f"projected {a}/{n} views, slab pass {passes}/{len(sweeps)}")
                self.deliver(a, b, acc, writer, result, staging)
                step(b - a, f"projected {b}/{n} views")
        finally:
            if loaded is not None:
                ledger.give(loaded[3], "host")
