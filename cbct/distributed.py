"""Sensitivity studies and large FDK reconstructions on a Dask cluster (``dask.distributed``).

Dask is an optional dependency (``pip install 'robotic-cbct[cluster]'``); this module imports it
only when a cluster is used.

Clusters (:func:`cluster_client`, ``--cluster`` on the command line):

* ``local:N`` -- a cluster of ``N`` worker processes on this machine, one task at a time each
  (``nthreads=1``), each launching Warp's CPU work on ``cores // N`` threads
  (``CBCT_CPU_THREADS``).  With CUDA GPUs present (and a device other than ``cpu``), worker ``i``
  sees only GPU ``i mod n_gpus`` through ``CUDA_VISIBLE_DEVICES`` (one GPU per worker; with
  more workers than GPUs, GPUs are shared round-robin), so every worker's ``cuda`` is its own card.
* ``tcp://HOST:PORT`` -- an existing scheduler (``dask scheduler`` with ``dask worker``
  processes, dask-jobqueue on SLURM, ...).  An address where no scheduler answers is refused in
  one line after Dask's connect timeout (``distributed.comm.timeouts.connect``, 30 s by
  default; ``DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT=5s`` shortens it).

The study (:func:`run_study_tasks`, ``run_study(..., client=)``): the gold standard is one task
and each (case, seed) another that depends on it; a worker rebuilds the scan, phantom and mask
from the configuration (once per process, :class:`cbct.study.StudyScan`), makes the projections
itself and returns only the task's small ``partial/`` entry (metrics, centre slice, profile row).
The gold volume moves between workers peer to peer, never through the scheduler.  The client
writes each entry to ``partial/`` atomically as it arrives, so ``--resume`` works across serial
and cluster runs alike; a worker killed mid-task has written nothing, and Dask runs its task
again on another worker.  The draws depend only on (case, seed), so the numbers equal a serial
run's whichever worker runs a task.

Large reconstructions (:func:`fdk_on_cluster`): the volume is cut into z-slabs, one task each;
a worker reads only the views its slab falls on and, of each, only the detector rows the slab
projects onto in that view's pose (:func:`slab_plan`), reconstructs the slab from them with the
whole trajectory's FDK weights, and writes it to its own HDF5 file; the output is one HDF5 file whose ``volume`` is a
virtual dataset over the slab files (see :func:`fdk_on_cluster` for why HDF5 and not Zarr).
"""

from __future__ import annotations

import contextlib
import importlib.util
import math
import os
import re
import threading
from typing import Callable, Iterator

import numpy as np

from .geometry import Geometry, VolumeGrid

__all__ = ["parse_cluster", "cluster_client", "local_worker_specs", "run_study_tasks", "fdk_on_cluster",
           "slab_rows", "view_rows", "slab_plan", "crop_view_rows", "read_view_rows", "dashboard_line"]

INSTALL_HINT = "pip install 'robotic-cbct[cluster]' (dask[distributed])"


def _distributed(what: str = "--cluster"):
    try:
        import distributed
    except ImportError:
        raise ValueError(f"{what}: Dask is not installed; {INSTALL_HINT}") from None
    return distributed


def parse_cluster(spec, what: str = "--cluster") -> tuple[str, object]:
    """``("local", N)`` for ``local:N`` or ``("address", "tcp://HOST:PORT")``; anything else a
    one-line ValueError naming ``what``."""
    if not isinstance(spec, str):
        raise ValueError(f"{what}: expected local:N or tcp://HOST:PORT, got {spec!r}")
    match = re.fullmatch(r"local:(\d+)", spec.strip())
    if match:
        n = int(match.group(1))
        if n < 1:
            raise ValueError(f"{what}: local:N needs at least one worker, got {spec!r}")
        return "local", n
    match = re.fullmatch(r"(tcp|tls)://([^\s:/]+|\[[0-9a-fA-F:]+\]):(\d{1,5})", spec.strip())
    if match and 0 < int(match.group(3)) < 65536:
        return "address", spec.strip()
    raise ValueError(f"{what}: expected local:N (N worker processes here) or tcp://HOST:PORT (a running Dask "
                     f"scheduler), got {spec!r}")


def _visible_gpus() -> list[str]:
    """The CUDA devices this process may hand out (CUDA_VISIBLE_DEVICES' entries if set)."""
    from .device import cuda_available, init_warp

    if not cuda_available():
        return []
    count = init_warp().get_cuda_device_count()
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible:
        return [v.strip() for v in visible.split(",") if v.strip()][:count]
    return [str(i) for i in range(count)]


def local_worker_specs(n_workers: int, *, gpus: list[str] | None = None, cpu_threads: int | None = None,
                       memory_limit: int | None = None) -> dict:
    """The ``SpecCluster`` worker specs of ``local:N``: ``n_workers`` Nanny-supervised processes
    of one thread, each with ``CBCT_CPU_THREADS`` cores for Warp's CPU launches and, when
    ``gpus`` is non-empty, ``CUDA_VISIBLE_DEVICES`` set to ``gpus[i % len(gpus)]``."""
    import logging

    from distributed import Nanny

    from .device import cpu_workers

    threads = cpu_threads or max(1, cpu_workers() // n_workers)
    specs = {}
    for i in range(n_workers):
        env = {"CBCT_CPU_THREADS": str(threads)}
        if gpus:
            env["CUDA_VISIBLE_DEVICES"] = gpus[i % len(gpus)]
        options = {"nthreads": 1, "env": env, "host": "127.0.0.1", "silence_logs": logging.ERROR}
        if memory_limit is not None:
            options["memory_limit"] = memory_limit
        specs[f"cbct-{i}"] = {"cls": Nanny, "options": options}
    return specs


def dashboard_line(client) -> str:
    """Where the scheduler's dashboard is, or why there is none (its pages need bokeh)."""
    try:
        services = client.scheduler_info().get("services", {})
        has_bokeh = client.run_on_scheduler(lambda: importlib.util.find_spec("bokeh") is not None)
    except Exception:  # noqa: BLE001 - a scheduler that cannot say: print what it advertises
        has_bokeh = True
    if "dashboard" in services and has_bokeh:
        return f"Dask dashboard: {client.dashboard_link}"
    return "Dask dashboard: not available (the scheduler needs bokeh: pip install 'bokeh>=3.1')"


@contextlib.contextmanager
def cluster_client(spec, *, device=None, log: Callable[[str], None] | None = None,
                   what: str = "--cluster") -> Iterator:
    """A ``dask.distributed.Client`` on ``spec`` (``local:N`` or ``tcp://HOST:PORT``), closed
    (and a local cluster shut down) on exit.  ``device``: the study's or reconstruction's device
    (``"cpu"`` keeps local workers off the GPUs).  ``log(line)`` gets the cluster and dashboard
    lines."""
    kind, value = parse_cluster(spec, what)
    distributed = _distributed(what)
    log = log or (lambda line: None)
    if kind == "local":
        import logging

        from distributed import Scheduler, SpecCluster
        from distributed.system import MEMORY_LIMIT

        gpus = [] if device == "cpu" else _visible_gpus()
        if gpus and isinstance(device, str) and re.fullmatch(r"cuda:\d+", device) and device != "cuda:0":
            raise ValueError(f"{what}: on local:N each worker sees one GPU (CUDA_VISIBLE_DEVICES) as cuda:0; "
                             f"use --device cuda instead of {device}")
        workers = local_worker_specs(value, gpus=gpus, memory_limit=int(MEMORY_LIMIT // value))
        scheduler = {"cls": Scheduler, "options": {"host": "127.0.0.1", "dashboard_address": ":0"}}
        cluster = SpecCluster(workers=workers, scheduler=scheduler, silence_logs=logging.ERROR, name="cbct")
        try:
            client = distributed.Client(cluster)
            try:
                placement = (f"one GPU each (CUDA_VISIBLE_DEVICES {', '.join(gpus[i % len(gpus)] for i in range(value))})"
                             if gpus else f"CPU, {workers['cbct-0']['options']['env']['CBCT_CPU_THREADS']} thread(s) each")
                log(f"Dask cluster: {value} local worker process(es), {placement}; scheduler {cluster.scheduler_address}")
                log(dashboard_line(client))
                yield client
            finally:
                client.close()
        finally:
            cluster.close()
        return
    try:
        client = distributed.Client(value)
    except (OSError, TimeoutError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ValueError(f"{what}: no Dask scheduler answers at {value} ({reason[:160]})") from None
    try:
        n = len(client.scheduler_info().get("workers", {}))
        log(f"Dask cluster: scheduler {value}, {n} worker(s) now")
        log(dashboard_line(client))
        yield client
    finally:
        client.close()


class _Tally:
    """One progress bar across the cluster: tasks done of total."""

    def __init__(self, progress, total: int, done: int = 0):
        self.progress, self.total, self.done = progress, max(1, total), done
        self.report()

    def report(self):
        if self.progress is not None:
            self.progress(min(self.done, self.total), self.total)

    def step(self):
        self.done += 1
        self.report()


# -- the study -------------------------------------------------------------------------------------

_SCANS: dict = {}
_SCANS_LOCK = threading.Lock()


def _worker_scan(config, fingerprint: str, scan_class):
    """This process's ``scan_class(config, device)`` (:class:`cbct.study.StudyScan`), built once
    per worker and study."""
    from .device import resolve_device

    key = (fingerprint, config.device)
    with _SCANS_LOCK:
        scan = _SCANS.get(key)
        if scan is None:
            _SCANS.clear()  # one study at a time per worker: the previous one's arrays go
            scan = _SCANS[key] = scan_class(config, resolve_device(config.device))
    return scan


def _study_gold_task(config, fingerprint: str, scan_class) -> dict:
    return _worker_scan(config, fingerprint, scan_class).gold()


def _study_case_task(config, fingerprint: str, scan_class, number: int, seed: int, gold: dict) -> dict:
    scan = _worker_scan(config, fingerprint, scan_class)
    case = next(c for c in config.selected_cases() if c.number == number)
    return scan.case(case, seed, gold["volume"])


def run_study_tasks(client, config, fingerprint: str, scan_class, pending, gold, gold_finished, task_finished, *,
                    progress=None, n_total: int, n_done: int = 0) -> dict:
    """Run the study's gold standard (unless ``gold`` is given: resumed) and the ``pending``
    ``(case, seed)`` tasks on ``client``'s workers; each worker builds ``scan_class(config,
    device)`` (:class:`cbct.study.StudyScan`; passed in, so that this module does not import the
    study's) once and runs ``.gold()`` and ``.case(case, seed, gold_volume)`` on it.

    ``gold_finished(gold)`` and ``task_finished(case, seed, saved)`` are called here, on the
    client, as the results arrive (in completion order; the caller writes ``partial/``).
    ``progress(done, total)``: tasks done of ``n_total`` (``n_done`` already done before).
    Returns the gold standard's arrays.  A task's error is raised here, the other tasks cancelled.
    """
    distributed = _distributed()
    prefix = f"cbct-study-{fingerprint}"
    tally = _Tally(progress, n_total, n_done + (gold is not None))
    futures = {}
    try:
        if gold is None:
            gold_future = client.submit(_study_gold_task, config, fingerprint, scan_class, key=f"{prefix}-gold", pure=False)
        else:
            [gold_future] = client.scatter([gold], hash=False)  # to one worker; others fetch it from there
        for case, seed in pending:
            future = client.submit(_study_case_task, config, fingerprint, scan_class, case.number, seed, gold_future,
                                   key=f"{prefix}-case{case.number}-seed{seed}", pure=False)
            futures[future] = (case, seed)
        if gold is None:
            gold = gold_future.result()
            gold_finished(gold)
            tally.step()
        for future in distributed.as_completed(list(futures)):
            case, seed = futures.pop(future)
            task_finished(case, seed, future.result())
            future.release()
            tally.step()
    finally:
        if futures:
            client.cancel(list(futures))
    return gold


# -- large reconstructions -------------------------------------------------------------------------

def view_rows(geometry: Geometry, grid: VolumeGrid, margin: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Per view, the detector rows ``[start, stop)`` that the voxels of ``grid`` project onto,
    plus ``margin`` rows either side for the backprojector's interpolation; ``start == stop
    == 0`` for a view in which the voxels fall off the detector (above or below it).

    A box seen through a pinhole projects into the convex hull of its corners' projections, so
    each view's extreme rows are at the corners of the box of voxel centres widened by one
    voxel; any pose (tilted, shifted, per-view) is handled by the views' projection matrices.
    A view with a corner behind its source gets all rows (no bound from the corners).
    """
    nv = geometry.nv
    P = geometry.to_matrices()  # (n, 3, 4): (x, y, z, 1) -> (i w, j w, w)
    axes = grid.axes_mm()  # x, y, z voxel centres
    corners = np.array([[x, y, z, 1.0]
                        for x in (axes[0][0] - grid.voxel_size_mm[0], axes[0][-1] + grid.voxel_size_mm[0])
                        for y in (axes[1][0] - grid.voxel_size_mm[1], axes[1][-1] + grid.voxel_size_mm[1])
                        for z in (axes[2][0] - grid.voxel_size_mm[2], axes[2][-1] + grid.voxel_size_mm[2])])
    p = np.einsum("nij,kj->nki", P, corners)  # (n, 8, 3)
    in_front = np.all(p[..., 2] > 0, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        j = np.where(in_front[:, None], p[..., 1] / np.where(in_front[:, None], p[..., 2], 1.0), 0.0)
    start = np.clip(np.floor(j.min(axis=1)).astype(np.int64) - margin, 0, nv)
    stop = np.clip(np.ceil(j.max(axis=1)).astype(np.int64) + margin + 1, 0, nv)
    start = np.where(in_front, start, 0)
    stop = np.where(in_front, stop, nv)
    empty = stop <= start
    return np.where(empty, 0, start), np.where(empty, 0, stop)


def slab_rows(geometry: Geometry, grid: VolumeGrid, margin: int = 2) -> tuple[int, int]:
    """The detector rows ``[r0, r1)`` that the voxels of ``grid`` project onto in any view (the
    union of :func:`view_rows`), ``(0, 0)`` when they project onto none."""
    start, stop = view_rows(geometry, grid, margin)
    seen = stop > start
    if not seen.any():
        return 0, 0
    return int(start[seen].min()), int(stop[seen].max())


def crop_view_rows(geometry: Geometry, starts, height: int) -> Geometry:
    """The geometry of ``height`` detector rows per view starting at row ``starts`` (one per
    view, or one for all): pixel ``(j, i)`` of view ``k`` of the result is pixel
    ``(starts[k] + j, i)`` of view ``k`` of ``geometry`` -- the same physical pixels, so the FDK
    weights (cosine, virtual-detector pitch, Parker's) computed on the result are the whole
    detector's."""
    nv, nu = geometry.shape
    starts = np.broadcast_to(np.asarray(starts, dtype=np.float64), (geometry.n_views,))
    shift = (starts + (height - 1) / 2.0) - (nv - 1) / 2.0
    return Geometry(geometry.source, geometry.detector + shift[:, None] * geometry.v, geometry.u, geometry.v,
                    (int(height), nu))


def crop_rows(geometry: Geometry, r0: int, r1: int) -> Geometry:
    """The geometry of detector rows ``[r0, r1)`` alone (of every view)."""
    return crop_view_rows(geometry, r0, r1 - r0)


def slab_plan(geometry: Geometry, grid: VolumeGrid, margin: int = 2) -> tuple[np.ndarray, np.ndarray, int]:
    """What a slab's worker reads: ``(views, starts, height)`` -- the views in which the slab's
    voxels fall on the detector (the others are skipped: they add nothing to the slab) and, per
    such view, the first of ``height`` rows to read (:func:`view_rows`, every band grown to the
    tallest one's height, kept on the detector, so that the rows form one array)."""
    start, stop = view_rows(geometry, grid, margin)
    views = np.flatnonzero(stop > start)
    if views.size == 0:
        return views, views.copy(), 0
    height = int((stop - start)[views].max())
    return views, np.minimum(start[views], geometry.nv - height), height


def _slab_grid(grid: VolumeGrid, z0: int, z1: int) -> VolumeGrid:
    ox, oy, oz = grid.origin_mm
    return VolumeGrid((z1 - z0, grid.ny, grid.nx), grid.voxel_size_mm, (ox, oy, oz + z0 * grid.voxel_size_mm[2]))


def read_view_rows(source: str, shape, views, starts, height: int) -> np.ndarray:
    """Rows ``[starts[i], starts[i] + height)`` of view ``views[i]`` of a projections file, as a
    float32 array ``(len(views), height, nu)``; nothing else of the projections is read.

    * raw float32 LE: one positioned read (``os.preadv``) per view of its rows, which are
      contiguous in the file;
    * HDF5 (dataset ``projections``): one hyperslab read per view (``read_direct``).  The HDF5
      library itself reads whole chunks of a chunked dataset: this package writes chunks of
      one view, so a gzip-compressed file still has each read view decompressed whole;
    * TIFF: only the views read, but each page decoded whole (Pillow decodes whole pages) and
      cropped.
    """
    from . import io

    n, nv, nu = (int(x) for x in shape)
    views = np.asarray(views, dtype=np.int64)
    starts = np.asarray(starts, dtype=np.int64)
    out = np.empty((len(views), int(height), nu), dtype="<f4")
    if len(views) == 0:
        return out.astype(np.float32, copy=False)
    if not (np.all((0 <= views) & (views < n)) and np.all((0 <= starts) & (starts + height <= nv))):
        raise ValueError(f"{source}: rows outside the projections' shape {(n, nv, nu)} requested")
    fmt = io.file_format(source)
    if fmt == "raw":
        expected = io.check_raw_size(source, (n, nv, nu), 4)
        offsets = ((views * nv + starts) * nu * 4).tolist()
        length = int(height) * nu * 4
        with open(source, "rb", buffering=0) as f:
            fd = f.fileno()
            for i, offset in enumerate(offsets):  # views, not pixels: one read of a view's band each
                got = _pread_into(f, fd, out[i], offset)
                if got != length:
                    raise ValueError(f"{source}: file ended at byte {offset + got}, expected {expected} "
                                     "(truncated while reading?)")
    elif fmt == "hdf5":
        import h5py

        with h5py.File(source, "r") as f:
            d = f["projections"]
            if d.shape != (n, nv, nu):
                raise ValueError(f"{source}: projections have shape {d.shape}, expected {(n, nv, nu)} (n_views, nv, nu)")
            for i, (k, s) in enumerate(zip(views.tolist(), starts.tolist())):  # views, not pixels
                d.read_direct(out, np.s_[k, s : s + height, :], np.s_[i])
    else:
        with io.open_projections_reader(source, shape) as reader:
            for i, (k, s) in enumerate(zip(views.tolist(), starts.tolist())):  # views (pages), not pixels
                out[i] = reader.read(k, k + 1)[0, s : s + height]
    return out.astype(np.float32, copy=False)


def _pread_into(f, fd: int, out: np.ndarray, offset: int) -> int:
    """Read ``out.nbytes`` bytes at ``offset`` into ``out``; the bytes read."""
    buffer = memoryview(out).cast("B")
    if hasattr(os, "preadv"):
        got = 0
        while got < len(buffer):
            step = os.preadv(fd, [buffer[got:]], offset + got)
            if step == 0:
                break
            got += step
        return got
    f.seek(offset)  # no preadv (Windows): seek and read into the buffer
    return f.readinto(buffer) or 0


def _fdk_slab_task(source, shape, geometry: Geometry, grid: VolumeGrid, z0: int, z1: int, plan, options: dict,
                   slab_path: str) -> dict:
    """One slab on a worker: read its views' rows (``plan``: :func:`slab_plan`), reconstruct
    them with the whole scan's weights, write the slab file (atomically)."""
    import dataclasses

    from . import io
    from .device import resolve_device
    from .fdk import _fdk_view_weights, _fdk_with_angles
    from .streaming import _apply_nan_policy

    views, starts, height = plan
    slab = _slab_grid(grid, z0, z1)
    replaced = 0
    if len(views) == 0:  # the slab falls on the detector in no view: FDK gives zeros
        volume = np.zeros(slab.shape, dtype=np.float32)
    else:
        projections = (np.array(source, dtype=np.float32) if isinstance(source, np.ndarray)  # writable: the NaN policy edits it
                       else read_view_rows(source, shape, views, starts, height))
        name = source if isinstance(source, str) else "projections"
        finite = np.isfinite(projections).reshape(len(views), -1).all(axis=1)
        if not finite.all():
            if options["nan_policy"] == "error":  # names the first bad view by its number in the scan
                first = int(np.flatnonzero(~finite)[0])
                _apply_nan_policy(projections[first : first + 1], int(views[first]), "error", name, options.get("nan_hint"))
            replaced = _apply_nan_policy(projections, 0, options["nan_policy"], name, options.get("nan_hint"))
        angles, short = options["angles"], options["short_scan"]
        weights = _fdk_view_weights(angles, short, True, geometry.n_views)[views]
        subset = dataclasses.replace(angles, azimuth_rad=angles.azimuth_rad[views], step_rad=angles.step_rad[views],
                                     arc_step_rad=angles.arc_step_rad[views])
        device = resolve_device(options["device"])
        volume = _fdk_with_angles(projections, crop_view_rows(geometry[views], starts, height), slab, subset, short,
                                  weights, options["filter"], options["cutoff"], device, on_device=device != "cpu")
    io.write_volume_h5(slab_path, volume, slab, compression=options["compression"])
    return {"z": (z0, z1), "views": int(len(views)), "rows": int(height), "path": slab_path,
            "non_finite_replaced": int(replaced)}


def _write_virtual_volume(path: str, grid: VolumeGrid, slabs: list[tuple[int, int, str]], attrs: dict | None):
    """The output file: dataset ``volume`` (the layout of :func:`cbct.io.write_volume_h5`) as an
    HDF5 virtual dataset over the slab files, named relative to the output's folder."""
    import h5py

    from . import io
    from .atomic import atomic_path

    folder = os.path.dirname(os.path.abspath(path))
    layout = h5py.VirtualLayout(shape=grid.shape, dtype="<f4")
    for z0, z1, slab_path in slabs:
        relative = os.path.relpath(os.path.abspath(slab_path), folder)
        layout[z0:z1] = h5py.VirtualSource(relative, "volume", shape=(z1 - z0, grid.ny, grid.nx))
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        d = f.create_virtual_dataset("volume", layout, fillvalue=np.nan)
        d.attrs["voxel_size_mm"] = np.array(grid.voxel_size_mm, dtype=np.float64)
        d.attrs["origin_mm"] = np.array(grid.origin_mm, dtype=np.float64)
        d.attrs["units"] = io.VOLUME_UNITS
        d.attrs["axes"] = "z, y, x"
        d.attrs["origin_is"] = "world position (x, y, z) of the centre of voxel [0, 0, 0], mm"
        d.attrs["slab_files"] = "virtual dataset over the z-slab files in " + os.path.relpath(
            os.path.dirname(os.path.abspath(slabs[0][2])), folder)
        for key, value in io._provenance(attrs).items():
            f.attrs[key] = value


def slabs_folder(output: str) -> str:
    """Where :func:`fdk_on_cluster` puts the slab files of ``output``: ``<output>.slabs/``."""
    return os.fspath(output) + ".slabs"


def _check_output(output, what: str) -> str:
    from . import io

    output = os.fspath(output)
    if io.file_format(output, what) != "hdf5":
        raise ValueError(f"{what}: {output}: a reconstruction on a cluster writes HDF5 (.h5): one file per z-slab "
                         "and a virtual dataset over them")
    parent = os.path.dirname(os.path.abspath(output))
    if not os.path.isdir(parent):
        raise ValueError(f"{what}: the folder {parent} does not exist")
    return output


def fdk_on_cluster(client, projections, geometry: Geometry, grid: VolumeGrid, output, *, slab_planes: int | None = None,
                   filter: str = "ram-lak", cutoff: float = 1.0, short_scan=None, device=None, compression=None,
                   attrs: dict | None = None, nan_policy: str = "error", nan_hint: str | None = None,
                   progress=None) -> dict:
    """FDK of ``projections`` into ``output`` (HDF5), z-slab by z-slab on ``client``'s workers.

    Parameters
    ----------
    client : dask.distributed.Client
    projections : a projections file name (raw with ``geometry``'s shape, HDF5, TIFF) that every
        worker can open at that path (a shared file system), or an in-memory array
        ``(n_views, nv, nu)``, whose rows each slab needs are sent to that slab's worker (client
        to worker, not through the scheduler).
    geometry, grid : the scan and the output voxels, as for :func:`cbct.fdk`.
    slab_planes : z-planes per slab (default: the volume cut into 2 slabs per worker, at most
        256 planes each).
    filter, cutoff, short_scan : as for :func:`cbct.fdk`; the short-scan choice is made once on
        the whole trajectory.
    device : each worker's device (None: CUDA if the worker has it, else CPU).
    compression : None or ``"gzip"``, for the slab files.
    attrs : provenance attributes for the output's root.
    nan_policy : ``"error"`` or ``"zero"`` (:func:`cbct.streaming.fdk_streaming`).
    progress : ``progress(done, total)`` over slabs.

    Each worker holds one slab and reads only the views it needs and, of each, only the detector
    rows the slab projects onto (:func:`slab_plan`: per view, from that view's pose; views in
    which the slab falls off the detector are skipped; :func:`read_view_rows` says how each
    format is read).  The ramp filter acts along the rows only, so a band of rows filters as in
    the whole detector; the cosine, pitch and Parker weights are computed at the rows' own
    detector positions (:func:`crop_view_rows`) and the angular shares and Parker's arc come from
    the whole trajectory, so the views read are weighted as in the whole scan.  The worker writes
    its slab to ``<output>.slabs/z<first>-<last>.h5`` atomically (a temporary, then a rename):
    should a worker die mid-slab, Dask runs the slab's task again on another worker, and the dead
    worker's half-written temporary is removed once every slab is written.  The
    output is then written (atomically, last) as an HDF5 file whose dataset ``volume`` is a
    virtual dataset over the slab files; :func:`cbct.io.read_volume`, h5py and any HDF5 >= 1.10
    reader see one ``(nz, ny, nx)`` array.  HDF5 rather than Zarr: h5py is already a core
    dependency and every reader of this package reads HDF5; one file per slab gives each chunk
    exactly one writer without a parallel-HDF5 build; the slab files must stay beside the output.

    Returns a summary: the slabs ``[(z0, z1, views_read, rows_per_view)]``, ``bytes_read`` (the
    projection bytes all slabs read together, against ``bytes_whole`` for the whole stack once),
    the slab folder and the NaN/Inf values replaced (in the rows read; a value read by two slabs
    counts twice).  Equal to :func:`cbct.fdk` of the whole volume up to float rounding.
    """
    distributed = _distributed("client")
    from .fdk import _canonical_filter, _check_cutoff, _resolve_short_scan, trajectory_angles
    from .streaming import _check_nan_policy

    output = _check_output(output, "output")
    filter_name = _canonical_filter(filter)
    cutoff = _check_cutoff(cutoff)
    _check_nan_policy(nan_policy)
    n, (nv, nu) = geometry.n_views, geometry.shape
    if isinstance(projections, (str, os.PathLike)):
        source = os.path.abspath(os.fspath(projections))
        from . import io

        with io.open_projections_reader(source, (n, nv, nu)):
            pass  # the file exists and has the geometry's shape, before any task
    else:
        source = np.asarray(projections)
        if source.shape != (n, nv, nu):
            raise ValueError(f"projections: expected shape {(n, nv, nu)} (n_views, nv, nu), got {source.shape}")
    angles = trajectory_angles(geometry)  # of the whole scan: every slab's views are weighted by it
    short = _resolve_short_scan(angles, short_scan)
    n_workers = max(1, len(client.scheduler_info().get("workers", {})))
    if slab_planes is None:
        slab_planes = min(256, max(1, math.ceil(grid.nz / (2 * n_workers))))
    if isinstance(slab_planes, bool) or not isinstance(slab_planes, (int, np.integer)) or slab_planes < 1:
        raise ValueError(f"slab_planes: expected a positive integer, got {slab_planes!r}")
    folder = slabs_folder(output)
    os.makedirs(folder, exist_ok=True)
    from .atomic import TEMPORARY_MARK, remove_leftover_temporaries

    remove_leftover_temporaries(folder, ".h5")
    options = {"filter": filter_name, "cutoff": cutoff, "angles": angles, "short_scan": short, "device": device,
               "compression": compression, "nan_policy": nan_policy, "nan_hint": nan_hint}
    futures = {}
    slabs = []
    for z0 in range(0, grid.nz, int(slab_planes)):
        z1 = min(grid.nz, z0 + int(slab_planes))
        plan = slab_plan(geometry, _slab_grid(grid, z0, z1))
        views, starts, height = plan
        path = os.path.join(folder, f"z{z0:05d}-{z1 - 1:05d}.h5")
        part = source
        if isinstance(source, np.ndarray):  # the slab's rows of its views only, client to worker
            band = source[views[:, None], starts[:, None] + np.arange(height)[None, :]]
            [part] = client.scatter([np.ascontiguousarray(band, dtype=np.float32)], hash=False)
        future = client.submit(_fdk_slab_task, part, (n, nv, nu), geometry, grid, z0, z1, plan, options, path,
                               key=f"cbct-fdk-{os.path.basename(output)}-{z0}-{z1}-{id(futures):x}", pure=False)
        futures[future] = (z0, z1, path)
        slabs.append((z0, z1, path))
    tally = _Tally(progress, len(futures))
    done = []
    try:
        for future in distributed.as_completed(list(futures)):
            done.append(future.result())
            futures.pop(future)
            tally.step()
    finally:
        if futures:
            client.cancel(list(futures))
    keep = {os.path.basename(p) for _, _, p in slabs}
    # every slab is written: a temporary left beside a slab file is a killed (or lost) worker's
    # half-written copy of a slab that another worker has since written whole
    for name in os.listdir(folder):
        if TEMPORARY_MARK in name and name.startswith(".") and name[1:].split(TEMPORARY_MARK)[0] in keep:
            with contextlib.suppress(FileNotFoundError):
                os.remove(os.path.join(folder, name))
    _write_virtual_volume(output, grid, slabs, attrs)
    for name in os.listdir(folder):  # slab files of an earlier, differently cut run
        if re.fullmatch(r"z\d{5}-\d{5}\.h5", name) and name not in keep:
            os.remove(os.path.join(folder, name))
    done.sort(key=lambda r: r["z"])
    return {"slabs": [(r["z"][0], r["z"][1], r["views"], r["rows"]) for r in done],
            "bytes_read": sum(4 * r["views"] * r["rows"] * nu for r in done), "bytes_whole": 4 * n * nv * nu,
            "slab_folder": folder, "non_finite_replaced": sum(r["non_finite_replaced"] for r in done)}
