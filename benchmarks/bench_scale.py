"""Scale: out-of-core FDK of a 2048^3 volume on one GPU under a memory budget, with peak memory.

Problem (full size, one GPU): a 2048^3 grid of 0.1 mm voxels (204.8 mm), 400 views on a circle,
SID 1000 mm, SDD 1500 mm, a flat detector of 0.3 mm pixels cropped to cover the volume
(1472 x 1206 pixels; 7.1 MB per view, 2.8 GB in all), the exact analytic line integrals of the
modified Shepp-Logan phantom (unit cube = the grid's width) written to a raw file on disk,
then reconstructed by :func:`cbct.fdk` (``memory=``, ``out=``) from that file with a 16 GB budget
(``CBCT_BENCH_MEMORY`` overrides it) into a slab sink that keeps the centre slice: the 32 GiB
volume never exists in host memory.  On the CPU or with ``quick=True`` the same pipeline runs
at 72^3 with the largest budget that cuts it into 3 slabs (about 2 MB).

Rows (``python -m benchmarks --only scale``):

* ``projections to disk``: analytic line integrals, written chunk by chunk (seconds, GB).
* ``fdk-streaming N^3``: the reconstruction; ``rate`` in GUPS (voxels x views / s); the plan
  (slabs, planes per slab, where the filtered views were kept); peak memory from the budget
  ledger (``peak_host_bytes``, ``peak_device_bytes``) and, on CUDA, Warp's memory-pool
  high-water mark (``cuda_mempool_high_bytes``, process-wide, so it also bounds the ledger) and
  the lowest free device memory seen (``cuda_min_free_bytes``); accuracy of the centre slice
  against the phantom (correlation ``r`` and median ratio in the brain region).
* ``streaming vs in-memory M^3``: the same projections (a smaller grid that fits both ways)
  reconstructed with a budget that forces slabs and with none: ``max_abs_diff`` relative to
  the volume's maximum (0 on the CPU; float rounding on CUDA).
"""

from __future__ import annotations

import os
import tempfile
import time

import numpy as np

from .timing import synchronize

FULL = dict(size=2048, voxel_mm=0.1, views=400, pitch_mm=0.3, sid=1000.0, sdd=1500.0, memory="16GB", check_size=512)
QUICK = dict(size=72, voxel_mm=1.0, views=24, pitch_mm=4.0, sid=200.0, sdd=300.0, memory=None, check_size=72)


def _scan(p):
    import cbct
    from cbct.study import detector_covering

    grid = cbct.VolumeGrid(p["size"], p["voxel_mm"])
    nv, nu = detector_covering(grid, p["sid"], p["sdd"], (p["pitch_mm"],) * 2, 4)
    angles = np.linspace(0.0, 2 * np.pi, p["views"], endpoint=False)
    return cbct.circular_geometry(angles, p["sid"], p["sdd"], p["pitch_mm"], (nv, nu)), grid


class _CentreSlice:
    """A slab sink (``out(z_start, slab)``) that keeps the centre slice and the running extremes."""

    def __init__(self, grid):
        self.z = grid.nz // 2
        self.slice = None
        self.max_abs = 0.0
        self.slabs = 0

    def __call__(self, z0, slab):
        self.slabs += 1
        self.max_abs = max(self.max_abs, float(np.max(np.abs(slab))))
        if z0 <= self.z < z0 + len(slab):
            self.slice = np.array(slab[self.z - z0])


def _centre_truth(phantom, grid, device):
    import cbct

    z = grid.nz // 2
    ox, oy, oz = grid.origin_mm
    one = cbct.VolumeGrid((1, grid.ny, grid.nx), grid.voxel_size_mm, (ox, oy, oz + z * grid.voxel_size_mm[2]))
    return phantom.voxelize(one, supersample=1, device=device)[0]


def run(quick: bool = False, device=None) -> list[dict]:
    import phantoms

    import cbct
    from cbct import io
    from cbct.device import init_warp, resolve_device
    from cbct.streaming import parse_memory

    dev = resolve_device(device)
    wp = init_warp()
    p = dict(QUICK if (quick or dev == "cpu") else FULL)
    if os.environ.get("CBCT_BENCH_MEMORY"):
        p["memory"] = os.environ["CBCT_BENCH_MEMORY"]
    geometry, grid = _scan(p)
    # quick: the largest budget that still cuts the volume into 3 slabs
    budget = parse_memory(p["memory"]) if p["memory"] else _tight_budget(geometry, grid, dev)
    n, (nv, nu) = geometry.n_views, geometry.shape
    width = grid.nx * grid.voxel_size_mm[0]
    phantom = phantoms.shepp_logan_3d(fov_mm=width, scale_density=0.02)
    rows = []
    with tempfile.TemporaryDirectory(prefix="cbct-bench-scale-", dir=os.environ.get("CBCT_BENCH_TMP")) as folder:
        path = os.path.join(folder, "projections.raw")
        chunk = max(1, min(n, (256 << 20) // (nv * nu * 4)))
        t0 = time.perf_counter()
        with io.projections_writer(path, geometry) as out:
            for a in range(0, n, chunk):
                b = min(a + chunk, n)
                out.write(a, phantom.line_integrals(geometry[a:b], device=dev))
        seconds = time.perf_counter() - t0
        rows.append({"name": "projections to disk", "size": f"{n} views of {nu}x{nv}", "seconds": seconds,
                     "bytes": os.path.getsize(path), "rate": os.path.getsize(path) / seconds / 1e9, "rate_unit": "GB/s"})

        sink = _CentreSlice(grid)
        min_free = [None]
        cuda = dev != "cpu"

        def progress(done, total):
            if cuda:
                free = wp.get_device(dev).free_memory
                min_free[0] = free if min_free[0] is None else min(min_free[0], free)

        synchronize(dev)
        t0 = time.perf_counter()
        stats = cbct.fdk(path, geometry, grid, memory=budget, out=sink, device=dev, progress=progress,
                         spill_dir=folder).as_dict()
        synchronize(dev)
        seconds = time.perf_counter() - t0
        plan = stats["plan"]
        truth = _centre_truth(phantom, grid, dev)
        rec = sink.slice
        x, y = np.meshgrid(*(np.arange(k) - (k - 1) / 2 for k in (grid.nx, grid.ny)))
        fov = np.hypot(x, y) < 0.45 * grid.nx
        brain = fov & np.isclose(truth, 0.02 * 0.2, rtol=0, atol=1e-6)
        row = {
            "name": f"fdk-streaming {grid.nx}^3", "size": f"{grid.nx}^3 x {n} views of {nu}x{nv}", "seconds": seconds,
            "rate": grid.n_voxels * n / seconds / 1e9, "rate_unit": "GUPS", "memory_budget_bytes": budget,
            "peak_host_bytes": stats["peak_host_bytes"], "peak_device_bytes": stats["peak_device_bytes"],
            "slabs": len(plan["slabs"]), "slab_planes": plan["slab_planes"], "filtered_views": plan["store"],
            "view_chunk": plan["backprojection_chunk"], "volume_bytes": grid.n_voxels * 4,
            "centre_r": float(np.corrcoef(rec[fov], truth[fov])[0, 1]),
            "brain_median_ratio": float(np.median(rec[brain]) / (0.02 * 0.2)) if brain.any() else None,
        }
        if cuda:
            row["cuda_mempool_high_bytes"] = stats.get("cuda_mempool_high_bytes")
            row["cuda_min_free_bytes"] = min_free[0]
            row["cuda_total_bytes"] = wp.get_device(dev).total_memory
        rows.append(row)

        # exactness of the streaming path at a size that also fits in memory
        m = p["check_size"]
        small = cbct.VolumeGrid(m, width / m)
        whole = cbct.fdk(path, geometry, small, device=dev)
        sliced = np.zeros(small.shape, np.float32)
        try:
            tight = _tight_budget(geometry, small, dev)
            st = cbct.fdk(path, geometry, small, memory=tight, out=sliced, device=dev, spill_dir=folder).as_dict()
            diff = float(np.abs(sliced - whole).max() / max(np.abs(whole).max(), 1e-30))
            rows.append({"name": f"streaming vs in-memory {m}^3", "size": f"{m}^3", "seconds": None,
                         "slabs": len(st["plan"]["slabs"]), "max_abs_diff": diff,
                         "bit_identical": bool(np.array_equal(sliced.view(np.uint32), whole.view(np.uint32))),
                         "note": f"max |diff| / max = {diff:.2e} over {len(st['plan']['slabs'])} slabs"})
        except ValueError as exc:  # no budget makes slabs of this size: report, do not fail
            rows.append({"name": f"streaming vs in-memory {m}^3", "skipped": True, "note": str(exc)})
    return rows


def _tight_budget(geometry, grid, device) -> int:
    """The largest budget (of a geometric ladder) whose plan cuts ``grid`` into 3 or more slabs."""
    from cbct.streaming import plan_fdk

    volume = grid.n_voxels * 4
    for budget in np.geomspace(8 * volume + (64 << 20), 256 << 10, 400).astype(np.int64):
        try:
            plan = plan_fdk(geometry, grid, memory_bytes=int(budget), device=device, result_in_memory=False)
        except ValueError:
            continue
        if len(plan.slabs) >= 3:
            return int(budget)
    raise ValueError(f"no budget cuts the {grid.nx}^3 check volume into 3 slabs")
