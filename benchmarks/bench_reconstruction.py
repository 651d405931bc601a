"""Projector and FDK timings: the dissertation's problem and a ladder of sizes.

The dissertation's problem (its reference scan, chapter 5 Methods): a 512^3 volume of 0.5 mm voxels, 360 views on a circle,
a 1014 x 374 detector of 0.388 x 0.776 mm, SID 647.7 mm, isocentre to detector 520.7 mm, 2048
ray-marching steps.  Rows (``python -m benchmarks --only reconstruction``):

* ``backprojection/<kernel>``: voxel-driven FDK backprojection with the filtered stack already
  on the device, for the ``columns`` (the scalar 8-voxel column kernel, the baseline),
  ``columns-long`` (the CPU's 32-voxel kernel), ``texture`` (hardware bilinear), ``voxel``
  (plain one-voxel-per-thread) and, on CUDA, the quad-stack kernels (``quads-wide`` is what
  ``backprojector="columns"`` runs on CUDA, ``quads-half2`` is ``"half"``); rate in GUPS =
  voxels x views / s.
* ``backprojection accuracy``: the columns kernel against a float64 numpy bilinear reference on
  random voxels, and the texture kernel against the columns kernel (relative to the max).
* ``filtering``: cosine weights + ramp filter + scaling of all views on the device.
* ``fdk device->device`` and ``fdk host->host``: the whole algorithm with the default
  backprojector; ``fdk device->device (half)`` with the float16 one.
* ``forward/raymarch-<sampler>`` (G samples/s) and ``forward/siddon``.
* the ladder 128^3 ... 1024^3 (2048^3 where the device has the memory) with the same views.

``quick=True`` runs tiny sizes (what CI runs so the suite never rots).
"""

from __future__ import annotations

import functools

import numpy as np

from . import quad_variants
from .timing import synchronize, time_call

quad_variants.register()  # the runners-up become _Backprojector kernel names in this process

REFERENCE = dict(views=360, detector=(374, 1014), pitch=(0.388, 0.776), sid=647.7, sdd=647.7 + 520.7, voxel=0.5)


def _problem(size: int, views: int, detector, voxel_mm: float, sid: float, sdd: float, pitch):
    import cbct

    angles = np.linspace(0.0, 2 * np.pi, views, endpoint=False)
    geometry = cbct.circular_geometry(angles, sid, sdd, pitch, detector)
    return geometry, cbct.VolumeGrid(size, voxel_mm)


def _reference_sample(filtered: np.ndarray, geometry, grid, weights: np.ndarray, n_voxels: int, rng):
    """Float64 numpy bilinear backprojection at ``n_voxels`` random voxels: (indices, values)."""
    from scipy.ndimage import map_coordinates

    idx = np.stack([rng.integers(0, n, n_voxels) for n in grid.shape], axis=1)  # (z, y, x)
    x, y, z = grid.axes_mm()
    pts = np.stack([x[idx[:, 2]], y[idx[:, 1]], z[idx[:, 0]], np.ones(n_voxels)], axis=1)
    out = np.zeros(n_voxels)
    for k, P in enumerate(geometry.to_matrices()):
        h = pts @ P.T
        i, j, w = h[:, 0] / h[:, 2], h[:, 1] / h[:, 2], h[:, 2]
        out += weights[k] / w**2 * map_coordinates(filtered[k].astype(np.float64), [j, i], order=1,
                                                   mode="grid-constant", cval=0.0)
    return idx, out


# label -> (_Backprojector kernel, cpu_tuned): the GPU-oriented 8-voxel columns, the 32-voxel
# loop columns tuned for Warp's CPU back end, the texture sampler, the one-voxel-per-thread baseline
VARIANTS = {
    "columns": ("columns", False),
    "columns-long": ("columns", True),
    "texture": ("texture", None),
    "voxel": ("voxel", None),
}
# the quad-stack column kernels (kernels.quad_backprojection): the library's two (quads-wide is
# CUDA "columns", quads-half2 is "half") and the runners-up of benchmarks/quad_variants.py, 8 or 16
# voxels per thread, float32 or float16 quads; timed on CUDA only (on the CPU the columns-long
# kernel is the one used)
QUAD_VARIANTS = {name: (name, None) for name in ("quads-wide", "quads-half2", *quad_variants.VARIANTS)}
VARIANTS.update(QUAD_VARIANTS)


def _backprojection_rows(geometry, grid, device, filtered_host, kernels, label, repeat, keep=True):
    """Time the backprojection kernels on one problem with the data already on the device.

    ``keep=False`` frees each kernel's volume before the next one runs (large ladder sizes:
    one 2048^3 volume is 32 GiB)."""
    import warp as wp

    from cbct.fdk import _Backprojector, _voxel_matrices, view_weights

    matrices = _voxel_matrices(geometry, grid)
    weights = view_weights(geometry) * 0.5
    n, nv, nu = filtered_host.shape
    padded_host = np.zeros((n, nv + 2, nu + 2), dtype=np.float32)
    padded_host[:, 1:-1, 1:-1] = filtered_host
    padded = wp.array(padded_host, dtype=wp.float32, device=device)
    plain = wp.array(filtered_host, dtype=wp.float32, device=device)
    rows, volumes = [], {}
    updates = grid.n_voxels * geometry.n_views
    for name in kernels:
        kernel, cpu_tuned = VARIANTS[name]
        bp = _Backprojector(grid, device, kernel, cpu_tuned=cpu_tuned)
        is_padded = kernel != "voxel"
        views = bp._views(padded, padded=True) if is_padded else plain  # outside the timing

        def once():
            bp.volume.zero_()
            if is_padded:
                bp.add(views, matrices, weights, padded=True)
            else:
                bp.add(views, matrices, weights)

        t = time_call(once, device=device, warmup=1, repeat=repeat)
        if keep:
            volumes[name] = bp.volume
        bp = None  # release the device arrays (not del: the closure above reads bp)
        rows.append({"name": f"backprojection/{name}", "size": label, "seconds": t["seconds"],
                     "rate": updates / t["seconds"] / 1e9, "rate_unit": "GUPS", "runs": t["runs"]})
    return rows, volumes, matrices, weights


def _accuracy_rows(filtered, geometry, grid, weights, volumes, label, suffix, rng) -> list[dict]:
    """Each kernel's volume against the float64 numpy bilinear reference at 2000 random voxels."""
    idx, ref = _reference_sample(filtered, geometry, grid, weights, 2000, rng)
    rows = []
    for name, vol in volumes.items():
        got = vol.numpy()[idx[:, 0], idx[:, 1], idx[:, 2]]
        rows.append({"name": f"backprojection accuracy/{name} vs float64{suffix}", "size": label, "seconds": None,
                     "rate": float(np.abs(got - ref).max() / np.abs(ref).max()), "rate_unit": "max rel. error"})
    return rows


def _ladder(default: list[int]) -> list[int]:
    """Sizes of the ladder: ``CBCT_BENCH_LADDER="128,256,1024"`` (or ``none``) overrides the default."""
    import os

    text = os.environ.get("CBCT_BENCH_LADDER")
    if not text:
        return default
    if text.strip().lower() == "none":
        return []
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"CBCT_BENCH_LADDER: expected comma-separated sizes, got {text!r}") from None


def _selection(variable: str, default: list[str]) -> list[str]:
    """``default``, or the comma-separated subset named by environment variable ``variable``
    (to fit a short device lease: e.g. ``CBCT_BENCH_KERNELS=columns,quads-wide``)."""
    import os

    text = os.environ.get(variable)
    if not text:
        return default
    chosen = [v.strip() for v in text.split(",") if v.strip()]
    unknown = [v for v in chosen if v not in default]
    if unknown:
        raise ValueError(f"{variable}: unknown {', '.join(unknown)}; expected some of {', '.join(default)}")
    return chosen


def run(quick: bool = False, device=None) -> list[dict]:
    import warp as wp

    import cbct
    from cbct.device import resolve_device
    from cbct.fdk import _DeviceFilter, _filter_chunk, trajectory_angles

    device = resolve_device(device)
    on_gpu = device != "cpu"
    rng = np.random.default_rng(0)
    rows: list[dict] = []
    if quick:
        main = dict(size=32, views=48, detector=(40, 56), voxel=1.0, sid=300.0, sdd=500.0, pitch=(1.0, 1.0))
        ladder, steps, repeat = [], 64, 2
    elif on_gpu:
        main = dict(size=512, views=REFERENCE["views"], detector=REFERENCE["detector"], voxel=REFERENCE["voxel"],
                    sid=REFERENCE["sid"], sdd=REFERENCE["sdd"], pitch=REFERENCE["pitch"])
        ladder, steps, repeat = _ladder([128, 256, 1024, 2048]), 2048, 5
    else:  # a CPU: the RTK-comparison size (FDK of 128^3 from 180 views of 128^2)
        main = dict(size=128, views=180, detector=(128, 128), voxel=0.5, sid=600.0, sdd=1000.0, pitch=(0.8, 0.8))
        ladder, steps, repeat = [64, 256], 256, 3
    geometry, grid = _problem(main["size"], main["views"], main["detector"], main["voxel"], main["sid"], main["sdd"],
                              main["pitch"])
    label = f"{main['size']}^3 x {main['views']} x {main['detector'][1]}x{main['detector'][0]}"
    projections = rng.random((geometry.n_views, *geometry.shape), dtype=np.float32)
    angles = trajectory_angles(geometry)
    filtered = _filter_chunk(projections, geometry, 0, geometry.n_views, angles, "ram-lak", 1.0)

    kernels = _selection("CBCT_BENCH_KERNELS",
                         list(VARIANTS) if on_gpu else [k for k in VARIANTS if k not in QUAD_VARIANTS])
    parts = _selection("CBCT_BENCH_PARTS", ["tilted", "filtering", "fdk", "forward", "iterative"])
    bp_rows, volumes, matrices, weights = _backprojection_rows(geometry, grid, device, filtered, kernels, label, repeat)
    rows += bp_rows
    rows += _accuracy_rows(filtered, geometry, grid, weights, volumes, label, "", rng)
    del volumes
    if on_gpu and "tilted" in parts:
        # arbitrary poses: the same scan tilted by 20 degrees about x and shifted, so no view's
        # z-columns project to detector columns (the quad kernels' general path)
        from scipy.spatial.transform import Rotation

        tilted = geometry.transformed(rotation=Rotation.from_rotvec([np.radians(20.0), 0.0, 0.0]).as_matrix(),
                                      translation=[3.0, -2.0, 5.0])
        tilted_kernels = [k for k in ("columns", "quads-wide", "quads-half-wide", "quads-half2")
                          if k in kernels]
        t_rows, t_vols, _, t_weights = _backprojection_rows(tilted, grid, device, filtered, tilted_kernels,
                                                            label + " tilted", repeat)
        for row in t_rows:
            row["name"] += " (tilted poses)"
        rows += t_rows
        rows += _accuracy_rows(filtered, tilted, grid, t_weights, t_vols, label, " (tilted poses)", rng)
        del t_vols

    # filtering alone and FDK end to end
    proj_dev = wp.array(projections, dtype=wp.float32, device=device)
    if on_gpu and "filtering" in parts:
        device_filter = _DeviceFilter(geometry, angles, "ram-lak", 1.0, device)
        t = time_call(lambda: device_filter(proj_dev, 0, geometry.n_views), device=device, repeat=repeat)
        rows.append({"name": "filtering (device)", "size": label, "seconds": t["seconds"],
                     "rate": projections.size / t["seconds"] / 1e9, "rate_unit": "Gpixel/s"})
    if "filtering" in parts:
        t = time_call(lambda: _filter_chunk(projections, geometry, 0, geometry.n_views, angles, "ram-lak", 1.0),
                      repeat=max(1, repeat // 2))
        rows.append({"name": "filtering (host, scipy)", "size": label, "seconds": t["seconds"],
                     "rate": projections.size / t["seconds"] / 1e9, "rate_unit": "Gpixel/s"})
    updates = grid.n_voxels * geometry.n_views
    if "fdk" in parts:
        t = time_call(lambda: cbct.fdk(proj_dev, geometry, grid, device=device, return_device=True), device=device,
                      repeat=repeat)
        rows.append({"name": "fdk device->device", "size": label, "seconds": t["seconds"],
                     "rate": updates / t["seconds"] / 1e9, "rate_unit": "GUPS"})
        t = time_call(lambda: cbct.fdk(projections, geometry, grid, device=device), device=device,
                      repeat=max(2, repeat // 2))
        rows.append({"name": "fdk host->host", "size": label, "seconds": t["seconds"],
                     "rate": updates / t["seconds"] / 1e9, "rate_unit": "GUPS"})
        # the public float16 option, and the quad-stack variants by their internal names
        # ("columns" on CUDA is quads-wide: benchmarks/NOTES-gpu.md)
        t = time_call(lambda: cbct.fdk(proj_dev, geometry, grid, device=device, return_device=True,
                                       backprojector="half"), device=device, repeat=repeat)
        rows.append({"name": "fdk device->device (half)", "size": label, "seconds": t["seconds"],
                     "rate": updates / t["seconds"] / 1e9, "rate_unit": "GUPS"})
        for name in [k for k in ("quads-half-wide-clamp", "quads-half2") if on_gpu and k in kernels]:
            t = time_call(lambda: cbct.fdk(proj_dev, geometry, grid, device=device, return_device=True,
                                           backprojector=name), device=device, repeat=repeat)
            rows.append({"name": f"fdk device->device ({name})", "size": label, "seconds": t["seconds"],
                         "rate": updates / t["seconds"] / 1e9, "rate_unit": "GUPS"})
    proj_dev = None  # release (not del: closures above read it)

    # forward projection
    volume = rng.random(grid.shape, dtype=np.float32)
    vol_dev = wp.array(volume, dtype=wp.float32, device=device)
    rays = geometry.n_views * geometry.nv * geometry.nu
    fwd = {}
    samplers = ("exact", "texture", "texture-half") if on_gpu else ("exact", "texture")
    for sampler in samplers if "forward" in parts else ():
        def once(sampler=sampler):
            fwd[sampler] = cbct.forward_project(vol_dev, geometry, grid, method="raymarch", n_steps=steps,
                                                device=device, return_device=True, sampler=sampler)
        t = time_call(once, device=device, repeat=max(2, repeat // 2))
        rows.append({"name": f"forward/raymarch-{sampler} ({steps} steps)", "size": label, "seconds": t["seconds"],
                     "rate": rays * steps / t["seconds"] / 1e9, "rate_unit": "G samples/s"})
    if "forward" in parts:
        # the step-length reading of the dissertation's "2048 steps": SDD / 2048 per step, so each
        # ray samples only its chord through the volume (fewer samples than 2048 per chord)
        step = float(np.median(geometry.source_to_detector_mm)) / steps
        t = time_call(lambda: cbct.forward_project(vol_dev, geometry, grid, method="raymarch", step_mm=step,
                                                   device=device, return_device=True,
                                                   sampler="texture" if on_gpu else "exact"),
                      device=device, repeat=max(2, repeat // 2))
        rows.append({"name": f"forward/raymarch-{'texture' if on_gpu else 'exact'} (step SDD/{steps} = {step:.3g} mm)",
                     "size": label, "seconds": t["seconds"], "rate": rays / t["seconds"] / 1e9,
                     "rate_unit": "G rays/s"})
    # Joseph-type: the samples on planes of each ray's dominant axis (2048 planes across the
    # support: the ray-marcher's samples for rays through both faces normal to that axis)
    joseph_samplers = ("exact", "half", "quads", "half-quads") + (("texture-quads", "texture-half-quads") if on_gpu else ())
    for sampler in joseph_samplers if "forward" in parts else ():
        def once(sampler=sampler):
            fwd["joseph-" + sampler] = cbct.forward_project(vol_dev, geometry, grid, method="joseph", n_steps=steps,
                                                            device=device, return_device=True, sampler=sampler)
        t = time_call(once, device=device, repeat=max(2, repeat // 2))
        rows.append({"name": f"forward/joseph-{sampler} ({steps} planes)", "size": label, "seconds": t["seconds"],
                     "rate": rays / t["seconds"] / 1e9, "rate_unit": "G rays/s"})
    if fwd:
        a = fwd.pop("exact").numpy()
        joseph = fwd.pop("joseph-exact", None)
        joseph_rest = {name: fwd.pop(name) for name in [n for n in fwd if n.startswith("joseph-")]}
        for sampler, out in fwd.items():
            b = out.numpy()
            rows.append({"name": f"forward accuracy/{sampler} vs exact raymarch", "size": label, "seconds": None,
                         "rate": float(np.abs(a - b).max() / np.abs(a).max()), "rate_unit": "max rel. error"})
        if joseph is not None:
            b = joseph.numpy()
            diff = np.abs(a - b) / np.abs(a).max()
            rows.append({"name": "forward difference/joseph-exact vs exact raymarch", "size": label, "seconds": None,
                         "rate": float(diff.max()), "rate_unit": "max rel. difference",
                         "note": f"sampling, not error: {100 * float((diff <= 1e-5).mean()):.1f}% of rays within 1e-5 "
                                 "(the rays through both faces normal to their axis); the others take the planes "
                                 "their chord crosses"})
            for name, out in joseph_rest.items():
                rows.append({"name": f"forward accuracy/{name} vs joseph-exact", "size": label, "seconds": None,
                             "rate": float(np.abs(out.numpy() - b).max() / np.abs(b).max()),
                             "rate_unit": "max rel. error"})
        del a
    fwd = None  # release (not del: closures above read it)
    if "forward" in parts:
        t = time_call(lambda: cbct.forward_project(vol_dev, geometry, grid, method="siddon", device=device,
                                                   return_device=True), device=device, repeat=max(2, repeat // 2))
        rows.append({"name": "forward/siddon", "size": label, "seconds": t["seconds"],
                     "rate": rays / t["seconds"] / 1e9, "rate_unit": "G rays/s"})
    if "iterative" in parts:
        # seconds per iteration: the difference of 3 and 1 iterations over 2 leaves the set-up
        # (SIRT's weights, CGLS's first residual) out; one iteration is one Siddon forward
        # projection and one matched backprojection
        # (the Joseph pair: one sample per voxel along each ray's axis, max(grid.shape) planes)
        b_dev = wp.array(projections, dtype=wp.float32, device=device)
        # (FISTA-TV: the same pair plus its TV step, 10 FGP steps on the volume)
        fista_tv = functools.partial(cbct.fista_tv, tv_weight=1.0)
        solvers = [(method, fn, projector) for method, fn in (("sirt", cbct.sirt), ("cgls", cbct.cgls),
                                                              ("fista-tv", fista_tv))
                   for projector in ("siddon", "joseph")]
        for method, fn, projector in solvers:
            steps = {"n_steps": max(grid.shape)} if projector == "joseph" else {}
            A = cbct.Projector(geometry, grid, method=projector, device=device, **steps)  # the solvers take the operator
            times = {}
            for k in (1, 3):
                times[k] = time_call(lambda fn=fn, k=k, A=A: fn(A, b_dev, iterations=k, return_device=True),
                                     device=device, repeat=max(1, repeat // 2))["seconds"]
            per = max(times[3] - times[1], 0.0) / 2
            name = f"iterative/{method} per iteration" + ("" if projector == "siddon" else f" ({projector})")
            rows.append({"name": name, "size": label, "seconds": per,
                         "rate": 2 * updates / per / 1e9 if per > 0 else None, "rate_unit": "GUPS (A and A^T)"})
        del b_dev
    vol_dev = None  # release (not del: closures above read it)
    synchronize(device)

    # the size ladder: backprojection of the same views with the data on the device
    ladder_kernels = [k for k in ["columns", "columns-long", "texture"]
                      + (["quads-wide", "quads-half-wide", "quads-half2"] if on_gpu else []) if k in kernels]
    for size in ladder:
        g = cbct.VolumeGrid(size, main["voxel"] * main["size"] / size)
        need = 4 * (g.n_voxels + filtered.size * 1.1) * 1.2
        if on_gpu and need > wp.get_device(device).free_memory:
            rows.append({"name": "backprojection/columns", "size": f"{size}^3", "seconds": None, "skipped": True,
                         "note": f"needs {need / 2**30:.1f} GiB of device memory"})
            continue
        r, vols, _, _ = _backprojection_rows(geometry, g, device, filtered, ladder_kernels,
                                             f"{size}^3 x {main['views']}", max(1, min(repeat, 3)), keep=False)
        if on_gpu and r:
            r[0]["peak_device_bytes"] = int(4 * (g.n_voxels + filtered.size))
        rows += r
        del vols
        synchronize(device)
    return rows


if __name__ == "__main__":
    import sys

    from .__main__ import main as _main

    sys.exit(_main(["--only", "reconstruction", *sys.argv[1:]]))
