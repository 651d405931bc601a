"""Study throughput on a Dask cluster (issue 25): serial, ``local:1`` and ``local:2``.

The same study (``quick``: 32^3 voxels, 60 views, cases 2-6 x 2 seeds = 10 tasks, no MTF; full:
64^3, 180 views, cases 2-6 x 3 seeds = 15 tasks) runs serially in this process and then on a
``LocalCluster`` of 1 and of 2 worker processes (:func:`cbct.distributed.cluster_client`).

Rows: ``seconds`` is the study's wall time from ``run_study`` call to return, the cluster already
started (its start is ``cluster_start_seconds``); the gold standard is one more task.  Each
cluster runs the study twice: "first run" (fresh workers) and "warm workers" (the same
workers again: each keeps its scan, so the difference is the per-worker start-up cost).  Kernel
compilation is kept out by a warm-up study in this process first (the workers then load the
compiled kernels from Warp's cache: that load, a new process importing Warp, numpy and the
package, and building the phantom and mask once per worker, are part of the cluster's
overhead and stay in).  ``overhead_per_task_seconds`` = (cluster wall - serial wall) / tasks:
what a task costs on the cluster beyond its computation, amortised over this study (the warm
row's is the per-task overhead proper).  The load average before each row is recorded: on a
shared 2-core machine other processes' load changes every number.
``task_compute_seconds`` is the mean of the tasks' own compute times (``record["seconds"]``).
``dask task round trip``: Dask's own cost of one task (submit, run a no-op on a scattered
study-sized volume, fetch the result), one at a time on a warm ``local:1``.

With 2 cores, serial runs Warp's CPU launches on both cores; ``local:2`` runs two tasks at once
with one core each (``CBCT_CPU_THREADS=1``), ``local:1`` one task with both.  With
``--device cuda`` each worker gets a GPU through ``CUDA_VISIBLE_DEVICES`` (round robin): on a
single-GPU host ``local:2``'s two workers share the one card (each row's ``note`` says which),
so that row measures the cluster's per-task overhead and two processes' contention for one GPU,
not a gain.  Without Dask installed the area gives one skipped row saying so.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time


def _config(quick: bool, device):
    from cbct.study import StudyConfig

    if quick:
        return StudyConfig(size=32, views=60, seeds=2, cases=(2, 3, 4, 5, 6), mtf=False, device=device)
    return StudyConfig(size=64, views=180, seeds=3, cases=(2, 3, 4, 5, 6), mtf=False, device=device)


def _timed_study(config, out, client=None):
    from cbct.study import run_study

    t0 = time.perf_counter()
    results = run_study(config, out, client=client)
    seconds = time.perf_counter() - t0
    return seconds, results


def _task_compute_seconds(out: str) -> float:
    """Mean compute time of the case tasks of a finished study (their ``record["seconds"]``)."""
    import glob
    import json

    import numpy as np

    seconds = []
    for path in glob.glob(os.path.join(out, "partial", "case*_seed*.npz")):
        with np.load(path) as data:
            seconds.append(json.loads(str(data["record"]))["seconds"])
    return float(np.mean(seconds))


def _same(results: dict, reference: dict) -> bool:
    return all(abs(a["vs_gold"][k]["mean"] - b["vs_gold"][k]["mean"]) <= 1e-6 * abs(b["vs_gold"][k]["mean"]) + 1e-12
               for a, b in zip(results["cases"], reference["cases"]) for k in ("rms", "r", "relative_error_percent"))


def _echo_shape(volume) -> tuple:
    return volume.shape


def _round_trip_row(client, config) -> dict:
    """Dask's own cost of a task: one at a time, a task that does nothing with a gold-sized
    argument (float32 volume of the study's size, scattered once), submitted and its small
    result fetched."""
    import numpy as np

    [volume] = client.scatter([np.zeros((config.size,) * 3, dtype=np.float32)], hash=False)
    client.submit(_echo_shape, volume, pure=False).result()  # warm-up
    n = 20
    t0 = time.perf_counter()
    for _ in range(n):
        client.submit(_echo_shape, volume, pure=False).result()
    seconds = (time.perf_counter() - t0) / n
    return {"name": "dask task round trip (local:1)", "size": f"no-op on a {config.size}^3 float32 argument",
            "seconds": seconds, "rate": 1 / seconds, "rate_unit": "tasks/s", "workers": 1, "tasks": n,
            "load_average_1min_before": _load()}


def _load() -> float | None:
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else None


def run(quick: bool = False, device=None) -> list[dict]:
    try:
        import distributed  # noqa: F401
    except ImportError:  # the 'cluster' extra is not installed
        return [{"name": "study on a Dask cluster", "skipped": True,
                 "note": "dask.distributed is not installed: pip install 'robotic-cbct[cluster]' (on the GPU host: "
                         "bash .device/dask/install.sh, then export PYTHONPATH=/tmp/site:$PYTHONPATH)"}]
    import dataclasses

    from cbct.device import cpu_workers, resolve_device
    from cbct.distributed import _visible_gpus, cluster_client
    from cbct.study import study_tasks

    device = resolve_device(device)
    gpus = [] if device == "cpu" else _visible_gpus()

    def placement(workers: int) -> str:
        if not gpus:
            return f"CPU, {max(1, cpu_workers() // workers)} Warp thread(s) per worker"
        if workers > len(gpus):
            return (f"{workers} workers share {len(gpus)} GPU(s) (CUDA_VISIBLE_DEVICES round robin): tasks of "
                    "different workers run on the same card at once")
        return f"one GPU per worker ({workers} of {len(gpus)})"

    config = _config(quick, device)
    n_tasks = len(study_tasks(config)) + 1  # + the gold standard
    size = f"{config.size}^3, {config.views} views, {n_tasks} tasks"
    rows = []
    with tempfile.TemporaryDirectory(prefix="cbct-bench-cluster-") as tmp:
        # warm-up: compile (first run) everything the study launches, in this process
        _timed_study(dataclasses.replace(config, seeds=1, cases=(2,)), os.path.join(tmp, "warm"))
        load = _load()
        serial_seconds, serial = _timed_study(config, os.path.join(tmp, "serial"))
        rows.append({"name": "study serial", "size": size, "seconds": serial_seconds, "rate": n_tasks / serial_seconds,
                     "rate_unit": "tasks/s", "workers": 0, "tasks": n_tasks,
                     "task_compute_seconds": _task_compute_seconds(os.path.join(tmp, "serial")),
                     "note": f"this process, device {device}", "load_average_1min_before": load})
        for workers in (1, 2):
            t0 = time.perf_counter()
            with cluster_client(f"local:{workers}", device=device) as client:
                client.wait_for_workers(workers)
                start = time.perf_counter() - t0
                # first run: the workers import the package, load the kernels and build the scan;
                # second run: the same study on warm workers (each keeps its scan), what a long
                # study's tasks see after the first on each worker
                for run_name in ("first run", "warm workers"):
                    out = os.path.join(tmp, f"local{workers}-{run_name[:5]}")
                    load = _load()
                    seconds, results = _timed_study(config, out, client=client)
                    rows.append({"name": f"study local:{workers} ({run_name})", "size": size, "seconds": seconds,
                                 "rate": n_tasks / seconds, "rate_unit": "tasks/s", "workers": workers,
                                 "tasks": n_tasks, "task_compute_seconds": _task_compute_seconds(out),
                                 "cluster_start_seconds": start,
                                 "overhead_per_task_seconds": (seconds - serial_seconds) / n_tasks,
                                 "speedup_vs_serial": serial_seconds / seconds,
                                 "results_equal_serial": _same(results, serial), "note": placement(workers),
                                 "gpus": len(gpus), "load_average_1min_before": load})
                    shutil.rmtree(out)
                if workers == 1:
                    rows.append(_round_trip_row(client, config))
    return rows
