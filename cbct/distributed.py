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
a worker reads only the detector rows its slab projects onto (of every view: the FDK weights
come from the whole trajectory), reconstructs the slab with :func:`cbct.fdk` on the rows'
geometry, and writes it to its own HDF5 file; the output is one HDF5 file whose ``volume`` is a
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
           "slab_rows", "dashboard_line"]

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

def slab_rows(geometry: Geometry, grid: VolumeGrid, margin: int = 2) -> tuple[int, int]:
    """The detector rows ``[r0, r1)`` that the voxels of ``grid`` project onto in any view,
    plus ``margin`` rows either side for the backprojector's interpolation.

    A box seen through a pinhole projects into the convex hull of its corners' projections, so
    the extreme rows are at the corners of the box of voxel centres widened by one voxel.
    """
    nv = geometry.nv
    P = geometry.to_matrices()  # (n, 3, 4): (x, y, z, 1) -> (i w, j w, w)
    axes = grid.axes_mm()  # x, y, z voxel centres
    corners = np.array([[x, y, z, 1.0]
                        for x in (axes[0][0] - grid.voxel_size_mm[0], axes[0][-1] + grid.voxel_size_mm[0])
                        for y in (axes[1][0] - grid.voxel_size_mm[1], axes[1][-1] + grid.voxel_size_mm[1])
                        for z in (axes[2][0] - grid.voxel_size_mm[2], axes[2][-1] + grid.voxel_size_mm[2])])
    p = np.einsum("nij,kj->nki", P, corners)
    if not np.all(p[..., 2] > 0):  # a corner behind a source: no bound from the corners (fdk refuses voxels there)
        return 0, nv
    j = p[..., 1] / p[..., 2]
    r0 = max(0, int(math.floor(float(j.min()))) - margin)
    r1 = min(nv, int(math.ceil(float(j.max()))) + margin + 1)
    return (r0, r1) if r1 > r0 else (0, 0)


def crop_rows(geometry: Geometry, r0: int, r1: int) -> Geometry:
    """The geometry of detector rows ``[r0, r1)`` alone: pixel ``(j, i)`` of the result is pixel
    ``(r0 + j, i)`` of ``geometry``."""
    nv, nu = geometry.shape
    shift = (r0 + (r1 - r0 - 1) / 2.0) - (nv - 1) / 2.0
    return Geometry(geometry.source, geometry.detector + shift * geometry.v, geometry.u, geometry.v, (r1 - r0, nu))


def _slab_grid(grid: VolumeGrid, z0: int, z1: int) -> VolumeGrid:
    ox, oy, oz = grid.origin_mm
    return VolumeGrid((z1 - z0, grid.ny, grid.nx), grid.voxel_size_mm, (ox, oy, oz + z0 * grid.voxel_size_mm[2]))


_READ_VIEWS = 16  # views read at once from a file (bounds a worker's read buffer)


def _read_rows(source, shape, r0: int, r1: int) -> np.ndarray:
    """Rows ``[r0, r1)`` of every view of a projections file: a raw file is memory-mapped and
    only those rows are read; HDF5 and TIFF are read a few views at a time and cropped."""
    from . import io

    n, nv, nu = shape
    out = np.empty((n, r1 - r0, nu), dtype=np.float32)
    with io.open_projections_reader(source, shape) as reader:  # checks the file (size, shape) first
        if io.file_format(source) == "raw":
            rows = np.memmap(source, dtype="<f4", mode="r", shape=tuple(shape))
            for a in range(0, n, _READ_VIEWS):
                out[a : a + _READ_VIEWS] = rows[a : a + _READ_VIEWS, r0:r1]
            del rows
        else:
            for a in range(0, n, _READ_VIEWS):
                b = min(n, a + _READ_VIEWS)
                out[a:b] = reader.read(a, b)[:, r0:r1]
    return out


def _fdk_slab_task(source, shape, geometry: Geometry, grid: VolumeGrid, z0: int, z1: int, rows, options: dict,
                   slab_path: str) -> dict:
    """One slab on a worker: read its rows, reconstruct them, write the slab file (atomically)."""
    from . import fdk, io
    from .device import resolve_device
    from .streaming import _apply_nan_policy

    r0, r1 = rows
    slab = _slab_grid(grid, z0, z1)
    if r1 <= r0:  # the slab sees no detector row: FDK gives zeros
        volume = np.zeros(slab.shape, dtype=np.float32)
        replaced = 0
    else:
        projections = (np.array(source, dtype=np.float32) if isinstance(source, np.ndarray)  # writable: the NaN policy edits it
                       else _read_rows(source, shape, r0, r1))
        name = source if isinstance(source, str) else "projections"
        replaced = _apply_nan_policy(projections, 0, options["nan_policy"], name, options.get("nan_hint"))
        volume = fdk(projections, crop_rows(geometry, r0, r1), slab, filter=options["filter"],
                     cutoff=options["cutoff"], short_scan=options["short_scan"],
                     device=resolve_device(options["device"]))
    io.write_volume_h5(slab_path, volume, slab, compression=options["compression"])
    return {"z": (z0, z1), "rows": (r0, r1), "path": slab_path, "non_finite_replaced": int(replaced)}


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

    Each worker holds one slab and the detector rows it projects onto (:func:`slab_rows`) of every
    view -- the FDK weights (angular shares, Parker's) come from the whole trajectory, so no view
    is left out -- and writes its slab to ``<output>.slabs/z<first>-<last>.h5`` atomically.  The
    output is then written (atomically, last) as an HDF5 file whose dataset ``volume`` is a
    virtual dataset over the slab files; :func:`cbct.io.read_volume`, h5py and any HDF5 >= 1.10
    reader see one ``(nz, ny, nx)`` array.  HDF5 rather than Zarr: h5py is already a core
    dependency and every reader of this package reads HDF5; one file per slab gives each chunk
    exactly one writer without a parallel-HDF5 build; the slab files must stay beside the output.

    Returns a summary: the slabs ``[(z0, z1, rows)]``, the slab folder and the NaN/Inf values
    replaced.  Equal to :func:`cbct.fdk` of the whole volume up to float rounding (the rows'
    geometry is the same detector re-centred).
    """
    distributed = _distributed("client")
    from .fdk import _canonical_filter, _check_cutoff, _resolve_short_scan, trajectory_angles
    from .streaming import _check_nan_policy

    output = _check_output(output, "output")
    _canonical_filter(filter)
    _check_cutoff(cutoff)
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
    short = _resolve_short_scan(trajectory_angles(geometry), short_scan)
    n_workers = max(1, len(client.scheduler_info().get("workers", {})))
    if slab_planes is None:
        slab_planes = min(256, max(1, math.ceil(grid.nz / (2 * n_workers))))
    if isinstance(slab_planes, bool) or not isinstance(slab_planes, (int, np.integer)) or slab_planes < 1:
        raise ValueError(f"slab_planes: expected a positive integer, got {slab_planes!r}")
    folder = slabs_folder(output)
    os.makedirs(folder, exist_ok=True)
    from .atomic import remove_leftover_temporaries

    remove_leftover_temporaries(folder, ".h5")
    options = {"filter": filter, "cutoff": cutoff, "short_scan": short, "device": device,
               "compression": compression, "nan_policy": nan_policy, "nan_hint": nan_hint}
    futures = {}
    slabs = []
    for z0 in range(0, grid.nz, int(slab_planes)):
        z1 = min(grid.nz, z0 + int(slab_planes))
        rows = slab_rows(geometry, _slab_grid(grid, z0, z1))
        path = os.path.join(folder, f"z{z0:05d}-{z1 - 1:05d}.h5")
        part = source
        if isinstance(source, np.ndarray):
            [part] = client.scatter([np.ascontiguousarray(source[:, rows[0]:rows[1]], dtype=np.float32)], hash=False)
        future = client.submit(_fdk_slab_task, part, (n, nv, nu), geometry, grid, z0, z1, rows, options, path,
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
    _write_virtual_volume(output, grid, slabs, attrs)
    keep = {os.path.basename(p) for _, _, p in slabs}
    for name in os.listdir(folder):  # slab files of an earlier, differently cut run
        if re.fullmatch(r"z\d{5}-\d{5}\.h5", name) and name not in keep:
            os.remove(os.path.join(folder, name))
    return {"slabs": [(r["z"][0], r["z"][1], r["rows"]) for r in sorted(done, key=lambda r: r["z"])],
            "slab_folder": folder, "non_finite_replaced": sum(r["non_finite_replaced"] for r in done)}
