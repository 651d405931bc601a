"""Device choice and CPU parallelism for Warp launches.

Every public call takes ``device=``: ``None`` means ``"cuda"`` when a CUDA GPU is present,
else ``"cpu"``.  Warp runs a CPU launch on one thread, but ``wp.launch`` releases the GIL, so
work split into independent pieces (volume slabs, view chunks) and launched from a thread
pool uses every core: :func:`cpu_parallel_map` does that.

Host arrays reach a CUDA device and come back through :func:`to_device` and :func:`to_host`,
which copy through pinned staging buffers (a copy from pageable memory runs at a few GB/s, from
pinned memory at the bus's speed).
"""

from __future__ import annotations

import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterable, Sequence, TypeVar

import numpy as np

__all__ = ["init_warp", "resolve_device", "cuda_available", "cpu_workers", "cpu_parallel_map",
           "preload_kernels", "compile_seconds", "seconds_since", "to_device", "to_host"]

T = TypeVar("T")
R = TypeVar("R")

_init_lock = threading.Lock()
_initialised = False


def init_warp():
    """Import and initialise Warp once, quietly; returns the ``warp`` module."""
    global _initialised
    import warp as wp

    if not _initialised:
        with _init_lock:
            if not _initialised:
                wp.config.quiet = True
                if hasattr(wp, "LOG_WARNING"):
                    wp.config.log_level = wp.LOG_WARNING
                if os.environ.get("CBCT_WARP_VERBOSE"):
                    wp.init()
                else:
                    _init_without_driver_warning(wp)
                _watch_compiles(wp)
                _initialised = True
    return wp


# --- first-run kernel compilation -------------------------------------------------------------
# Warp compiles a module's kernels the first time they run on a device and caches the binary
# (``wp.config.kernel_cache_dir``, ~/.cache/warp by default).  On a 2-core CPU a first run spends
# up to a minute there, which a user must be told about, and which no reported timing may count.
# Every compile in the process passes through ``Module._compile``; wrapping it lets us say so
# once on stderr before the first compile starts, and record when compiles ran, so
# :func:`seconds_since` can report compute time without them.

_compile_lock = threading.Lock()
_compile_intervals: list[tuple[float, float]] = []  # (start, end) of each compile, perf_counter s
_compile_notice_given = False
compile_notice_stream = None  # None: sys.stderr at the time of the notice (tests may set a stream)


def _compile_notice(wp) -> None:
    global _compile_notice_given
    with _compile_lock:
        if _compile_notice_given:
            return
        _compile_notice_given = True
    stream = compile_notice_stream if compile_notice_stream is not None else sys.stderr
    try:
        cache = wp.config.kernel_cache_dir
    except AttributeError:
        cache = "~/.cache/warp"
    # a leading newline ends a progress bar drawn in place, so the notice is never glued to it
    lead = "\n" if getattr(stream, "isatty", lambda: False)() else ""
    stream.write(f"{lead}cbct: compiling Warp kernels for this machine (first run only, up to a minute on "
                 f"a 2-core CPU; cached in {cache})\n")
    stream.flush()


def _watch_compiles(wp) -> None:
    """Wrap Warp's per-module compile step (once per process): a notice before the first real
    compile, and the interval of every compile for :func:`seconds_since`."""
    module_class = getattr(getattr(wp, "_src", None), "context", None)
    module_class = getattr(module_class, "Module", None)
    original = getattr(module_class, "_compile", None)
    if original is None or getattr(original, "_cbct_watched", False):
        return  # another Warp layout: no notice, timings as measured

    def _compile(self, device=None, output_dir=None, output_name=None, *args, **kwargs):
        try:
            cached = (output_dir is not None and output_name is not None and wp.config.cache_kernels
                      and os.path.exists(os.path.join(os.fspath(output_dir), output_name)))
        except Exception:  # noqa: BLE001 - never let the notice break a compile
            cached = False
        if not cached:
            _compile_notice(wp)
        start = time.perf_counter()
        try:
            return original(self, device, output_dir, output_name, *args, **kwargs)
        finally:
            end = time.perf_counter()
            if not cached:
                with _compile_lock:
                    _compile_intervals.append((start, end))

    _compile._cbct_watched = True
    module_class._compile = _compile


def compile_seconds() -> float:
    """Wall time this process has spent compiling Warp kernels so far (s; overlaps merged)."""
    return _compile_time_between(-float("inf"), time.perf_counter())


def _compile_time_between(t0: float, t1: float) -> float:
    with _compile_lock:
        spans = sorted((max(s, t0), min(e, t1)) for s, e in _compile_intervals if e > t0 and s < t1)
    total, cur_start, cur_end = 0.0, None, None
    for s, e in spans:  # merge overlapping compiles (several threads may compile at once)
        if cur_end is None or s > cur_end:
            if cur_end is not None:
                total += cur_end - cur_start
            cur_start, cur_end = s, e
        else:
            cur_end = max(cur_end, e)
    if cur_end is not None:
        total += cur_end - cur_start
    return total


def seconds_since(t0: float) -> float:
    """``time.perf_counter() - t0`` less the time spent compiling Warp kernels meanwhile (s).

    Every time the package reports (the planner's solver time, the study's per-case times,
    benchmark rows) is measured with this, so a first run's compilation is never counted.
    """
    now = time.perf_counter()
    return max(0.0, now - t0 - _compile_time_between(t0, now))


def preload_kernels(modules: Iterable[str], device=None) -> None:
    """Compile (first run) and load the named kernel modules now, e.g.
    ``preload_kernels(["kernels.projectors"], "cpu")``, so that a command's compilation happens
    at one visible moment, before its progress bar starts, rather than inside the first launch.
    Kernels built per size at run time (``module="unique"``, e.g. the ramp filters) still compile
    on first use."""
    from importlib import import_module

    wp = init_warp()
    device = resolve_device(device)
    for name in modules:
        wp.load_module(import_module(name), device=device)


def _init_without_driver_warning(wp) -> None:
    """``wp.init()`` with the native "no CUDA driver" notice dropped from stderr.

    On CPU-only machines (CI, laptops) Warp's native library prints that notice on every start;
    the command line promises one-line errors on stderr, so the notice is filtered out (the
    device choice already tells the user when a GPU was asked for and is absent).  Everything
    else the native code prints is passed through.
    """
    import tempfile

    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no real stderr (embedded interpreters)
        wp.init()
        return
    with tempfile.TemporaryFile(mode="w+b") as capture:
        os.dup2(capture.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        capture.seek(0)
        text = capture.read().decode(errors="replace")
    kept = [line for line in text.splitlines() if "Could not find or load the NVIDIA CUDA driver" not in line]
    if kept:
        print("\n".join(kept), file=sys.stderr)


def cuda_available() -> bool:
    """True when Warp sees at least one CUDA device."""
    wp = init_warp()
    return wp.get_cuda_device_count() > 0


def resolve_device(device=None) -> str:
    """Normalise a ``device=`` argument to a Warp device name.

    ``None``/``"auto"`` -> ``"cuda:0"`` if present else ``"cpu"``; ``"cpu"``; ``"cuda"`` or
    ``"cuda:N"``.  Asking for CUDA on a machine without a GPU is a ``ValueError`` naming the
    argument, never a silent fall-back to the CPU.
    """
    wp = init_warp()
    if device is None or (isinstance(device, str) and device.lower() == "auto"):
        return "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"
    if not isinstance(device, str):
        # a wp.context.Device
        name = getattr(device, "alias", None)
        if name is None:
            raise ValueError(f"device: expected 'cpu', 'cuda', 'cuda:N' or None, got {device!r}")
        return name
    name = device.lower().strip()
    if name == "cpu":
        return "cpu"
    if name == "cuda" or name.startswith("cuda:"):
        count = wp.get_cuda_device_count()
        if count == 0:
            raise ValueError(f"device: {device!r} was asked for but no CUDA GPU is available (use device='cpu')")
        index = 0 if name == "cuda" else name[5:]
        try:
            index = int(index)
        except ValueError:
            raise ValueError(f"device: expected 'cuda:N' with an integer N, got {device!r}") from None
        if not 0 <= index < count:
            raise ValueError(f"device: {device!r} does not exist ({count} CUDA device(s) present)")
        return f"cuda:{index}"
    raise ValueError(f"device: expected 'cpu', 'cuda', 'cuda:N' or None, got {device!r}")


def cpu_workers() -> int:
    """Threads for CPU launches: ``CBCT_CPU_THREADS`` if set, else the usable core count."""
    env = os.environ.get("CBCT_CPU_THREADS")
    if env:
        try:
            n = int(env)
        except ValueError:
            raise ValueError(f"CBCT_CPU_THREADS: expected a positive integer, got {env!r}") from None
        if n > 0:
            return n
        raise ValueError(f"CBCT_CPU_THREADS: expected a positive integer, got {env!r}")
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def cpu_parallel_map(func: Callable[[T], R], items: Sequence[T] | Iterable[T], workers: int | None = None) -> list[R]:
    """``[func(x) for x in items]`` on a thread pool, results in input order.

    Meant for functions whose time is spent inside ``wp.launch`` on the CPU device (or in
    numpy calls that release the GIL).  With one worker or one item it runs inline.
    """
    items = list(items)
    workers = cpu_workers() if workers is None else max(1, int(workers))
    if workers == 1 or len(items) <= 1:
        return [func(x) for x in items]
    with ThreadPoolExecutor(max_workers=min(workers, len(items))) as pool:
        return list(pool.map(func, items))


def split_range(n: int, parts: int) -> list[tuple[int, int]]:
    """Split ``range(n)`` into at most ``parts`` contiguous non-empty ``(start, stop)`` pieces."""
    parts = max(1, min(int(parts), int(n)))
    edges = [round(k * n / parts) for k in range(parts + 1)]
    return [(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a]


# -- host <-> device copies through pinned staging ---------------------------------------------------
# CUDA copies a pageable host array through the driver's own small pinned buffer, synchronously:
# 1.4-8 GB/s measured on an H200 host against 55 GB/s from pinned memory
# (benchmarks/probe_transfers.py).  Large copies therefore go through two pinned buffers: the host
# copies one piece into a buffer (numpy on several threads) while the DMA of the other runs.
_STAGE_ELEMENTS = 1 << 24  # float32 per staging buffer: 64 MiB
_DIRECT_ELEMENTS = 1 << 18  # below 1 MiB one plain copy costs less than the staging's set-up
_HOST_COPY_THREADS = 8


class _Staging:
    """Two pinned host buffers and the events that say when each one's last copy finished."""

    def __init__(self, wp, elements: int):
        self.lock = threading.Lock()
        self.buffers = [wp.empty(elements, dtype=wp.float32, device="cpu", pinned=True) for _ in range(2)]
        self.views = [b.numpy() for b in self.buffers]
        self.events = [None, None]


_staging_buffers: dict[tuple[str, int], _Staging] = {}
_staging_lock = threading.Lock()
_copy_pool: ThreadPoolExecutor | None = None


def _staging(wp, device: str, elements: int) -> _Staging:
    with _staging_lock:
        stage = _staging_buffers.get((device, elements))
        if stage is None:
            stage = _staging_buffers[(device, elements)] = _Staging(wp, elements)
        return stage


def _host_copy(dst, src) -> None:
    """``dst[:] = src`` for 1-D float32 arrays, split over threads (numpy releases the GIL)."""
    global _copy_pool
    threads = min(_HOST_COPY_THREADS, cpu_workers(), max(1, dst.size // _DIRECT_ELEMENTS))
    if threads == 1:
        np.copyto(dst, src)
        return
    with _staging_lock:
        if _copy_pool is None:
            _copy_pool = ThreadPoolExecutor(max_workers=_HOST_COPY_THREADS, thread_name_prefix="cbct-copy")
    pieces = split_range(dst.size, threads)
    list(_copy_pool.map(lambda ab: np.copyto(dst[ab[0]:ab[1]], src[ab[0]:ab[1]]), pieces))


def _chunks(n: int, size: int) -> list[tuple[int, int]]:
    return [(a, min(a + size, n)) for a in range(0, n, size)]


def to_device(host, device: str, stage_elements: int = _STAGE_ELEMENTS):
    """A float32 ``wp.array`` on ``device`` holding ``host`` (a numpy array of any shape).

    On the CPU it shares ``host``'s memory when that is C-contiguous float32 (else a converted
    copy).  On a CUDA device the copy goes through two pinned staging buffers of
    ``stage_elements`` floats, the host filling one while the other's DMA runs; it has finished
    when this returns, so ``host`` may be changed at once.
    """
    wp = init_warp()
    host = np.ascontiguousarray(host, dtype=np.float32)
    if not str(device).startswith("cuda"):
        return wp.array(host, dtype=wp.float32, device=device, copy=False)
    dest = wp.empty(host.shape, dtype=wp.float32, device=device)
    flat = host.reshape(-1)
    if flat.size <= _DIRECT_ELEMENTS:
        wp.copy(dest, wp.array(flat, dtype=wp.float32, device="cpu", copy=False), count=flat.size)
        return dest
    stage = _staging(wp, device, int(stage_elements))
    stream = wp.get_stream(device)
    with stage.lock:
        for k, (a, b) in enumerate(_chunks(flat.size, int(stage_elements))):
            slot = k % 2
            if stage.events[slot] is not None:
                wp.synchronize_event(stage.events[slot])  # this buffer's previous DMA is done
            _host_copy(stage.views[slot][: b - a], flat[a:b])
            wp.copy(dest, stage.buffers[slot], dest_offset=a, count=b - a, stream=stream)
            stage.events[slot] = stream.record_event()
        for slot in range(2):
            if stage.events[slot] is not None:
                wp.synchronize_event(stage.events[slot])
                stage.events[slot] = None
    return dest


def to_host(array, out=None, stage_elements: int = _STAGE_ELEMENTS, *, keep_staging: bool = True) -> np.ndarray:
    """The contents of the float32 ``wp.array`` ``array`` as a numpy array.

    ``out``: a C-contiguous float32 numpy array of the same size to write into (returned, with
    ``array``'s shape); else a new array (on the CPU, a view of ``array``'s memory).  From a CUDA
    device the copy goes through two pinned staging buffers, the device filling one while the
    host empties the other; it waits for the kernels queued before it on the device's stream.
    ``keep_staging=False``: buffers of this call only, freed when it returns (a caller that
    books its memory, as the streaming paths do), instead of the ones kept per device.
    """
    wp = init_warp()
    shape = tuple(array.shape)
    if out is not None:
        if (not isinstance(out, np.ndarray) or out.dtype != np.float32 or not out.flags.c_contiguous
                or not out.flags.writeable or out.size != array.size):
            raise ValueError(f"out: expected a writable C-contiguous float32 numpy array of {array.size} elements "
                             f"(shape {shape}), got {getattr(out, 'dtype', type(out).__name__)} "
                             f"{getattr(out, 'shape', '')}")
    if not array.device.is_cuda:
        values = array.numpy()
        if out is None:
            return values
        np.copyto(out.reshape(shape), values)
        return out.reshape(shape)
    result = np.empty(shape, dtype=np.float32) if out is None else out.reshape(shape)
    flat = result.reshape(-1)
    if not array.is_contiguous:
        array = array.contiguous()
    if flat.size <= _DIRECT_ELEMENTS:
        wp.copy(wp.array(flat, dtype=wp.float32, device="cpu", copy=False), array, count=flat.size)
        return result
    if keep_staging:
        stage = _staging(wp, str(array.device), int(stage_elements))
    else:
        stage = _Staging(wp, int(stage_elements))
    stream = wp.get_stream(array.device)
    chunks = _chunks(flat.size, int(stage_elements))

    def fetch(k: int) -> None:
        a, b = chunks[k]
        wp.copy(stage.buffers[k % 2], array, src_offset=a, count=b - a, stream=stream)
        stage.events[k % 2] = stream.record_event()

    with stage.lock:
        for k in range(min(2, len(chunks))):
            fetch(k)
        for k, (a, b) in enumerate(chunks):
            slot = k % 2
            wp.synchronize_event(stage.events[slot])
            stage.events[slot] = None
            _host_copy(flat[a:b], stage.views[slot][: b - a])
            if k + 2 < len(chunks):
                fetch(k + 2)
    return result
