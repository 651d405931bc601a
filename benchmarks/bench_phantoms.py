"""Phantom benchmarks: exact line integrals and voxelisation at the dissertation's sizes.

Full sizes: 360 views of 1014 x 374 rays (the dissertation's reference scan, chapter 5 Methods) through the 3D Shepp-Logan phantom and the
sine-wave MTF phantom, and the Shepp-Logan phantom voxelised on 512^3 with 3^3 supersampling.
``quick`` uses 4 views and 128^3.
"""

from __future__ import annotations

import numpy as np

from benchmarks.timing import time_call


def run(quick: bool = False, device=None) -> list[dict]:
    import phantoms
    from cbct.device import resolve_device
    from cbct.geometry import VolumeGrid, circular_geometry

    dev = resolve_device(device)
    n_views = 4 if quick else 360
    n_vox = 128 if quick else 512
    repeat = 1 if not quick and dev == "cpu" else 3
    geometry = circular_geometry(
        np.linspace(0.0, 2 * np.pi, n_views, endpoint=False), 647.7, 647.7 + 520.7, (0.388, 0.776), (374, 1014)
    )
    rays = n_views * 374 * 1014
    shepp = phantoms.shepp_logan_3d()
    sine = phantoms.sine_phantom()
    rows = []
    for name, phantom in (("shepp-logan line integrals", shepp), ("sine phantom line integrals", sine)):
        t = time_call(lambda: phantom.line_integrals(geometry, device=dev), device=dev, repeat=repeat)
        rows.append({"name": name, "size": f"{n_views}x374x1014", "rate": rays / t["seconds"] / 1e6,
                     "rate_unit": "Mrays/s", **t})
    grid = VolumeGrid(n_vox, 256.0 / n_vox)
    t = time_call(lambda: shepp.voxelize(grid, supersample=3, device=dev), device=dev, repeat=repeat)
    rows.append({"name": "shepp-logan voxelize (3^3)", "size": f"{n_vox}^3", "rate": n_vox**3 / t["seconds"] / 1e6,
                 "rate_unit": "Mvoxels/s", **t})
    return rows
