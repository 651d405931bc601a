"""FDK against SIRT and CGLS on a scan a pair of robots can actually take: few views on a short arc.

The under-table source cannot pass over the table, so the robots reach a short arc (here 220
degrees: a short scan, more than 180 degrees plus the fan) and, to keep the imaging time down, only a few
dozen views on it.  FDK (Parker-weighted) streaks on such data; SIRT with non-negativity and
CGLS, on the matched Siddon pair (and SIRT on the trilinear Joseph pair), use the same
projections; SIRT with 10 ordered subsets gets as far in 10 iterations as plain SIRT in 100,
and total-variation regularised least squares (FISTA-TV, the weight from a scan by factors of
3) a little further than SIRT on the same Siddon pair, in 30.

    python examples/sparse_arc_iterative.py [N_VIEWS] [SIZE]

Projections are exact analytic line integrals of the 3D Shepp-Logan phantom (not of its
voxels, so the iterative methods do not meet their own model: no inverse crime).  Prints, for
each method, the relative error and r against the voxelised phantom inside the field of view,
and the time taken on this machine.  Defaults (40 views, 64^3) take well under a minute on two
CPU cores.
"""

from __future__ import annotations

import sys
import time

import numpy as np

import cbct
import cbct.metrics as metrics
import phantoms


def main(n_views: int = 40, size: int = 64) -> None:
    voxel_mm = 192.0 / size
    grid = cbct.VolumeGrid(size, voxel_mm)
    shepp_logan = phantoms.shepp_logan_3d(fov_mm=180.0)
    truth = shepp_logan.voxelize(grid)
    # the dissertation's distances; a detector that sees the whole grid (2x magnification at the isocentre)
    sid, sdd = 647.7, 647.7 + 520.7
    pitch = 2.0 * voxel_mm
    angles = np.radians(np.linspace(-110.0, 110.0, n_views))
    geometry = cbct.circular_geometry(angles, sid, sdd, pitch, (size, int(1.3 * size)))
    projections = shepp_logan.line_integrals(geometry)
    mask = metrics.fov_mask(grid, geometry)

    def report(name, volume, seconds):
        e = metrics.relative_error_percent(volume, truth, mask=mask)
        r = metrics.correlation(volume, truth, mask=mask[size // 2])
        print(f"{name:<30} relative error {e:6.2f} %   r (centre slice) {r:.4f}   {seconds:5.1f} s")

    print(f"{size}^3 voxels of {voxel_mm:g} mm, {n_views} views over 220 degrees "
          f"({geometry.nu} x {geometry.nv} pixels of {pitch:g} mm)")
    t = time.perf_counter()
    report("FDK (Parker, Hann)", cbct.fdk(projections, geometry, grid, filter="hann"), time.perf_counter() - t)
    A = cbct.Projector(geometry, grid)  # the matched Siddon pair; the solvers take the operator
    joseph = cbct.Projector(geometry, grid, method="joseph")
    # one timed call per solver, written out so each line reads as the call a user would make
    t = time.perf_counter()
    sirt, _ = cbct.sirt(A, projections, iterations=100, lower=0.0)
    report("SIRT, 100 iterations, x >= 0", sirt, time.perf_counter() - t)
    t = time.perf_counter()
    os_sirt, _ = cbct.sirt(A, projections, iterations=10, subsets=10, lower=0.0)
    report("OS-SIRT, 10 x 10 subsets", os_sirt, time.perf_counter() - t)
    t = time.perf_counter()
    sirt_joseph, _ = cbct.sirt(joseph, projections, iterations=100, lower=0.0)
    report("SIRT as above, Joseph pair", sirt_joseph, time.perf_counter() - t)
    t = time.perf_counter()
    tv, _ = cbct.fista_tv(A, projections, tv_weight=30.0, iterations=30, lower=0.0)
    report("FISTA-TV, w 30, 30 iterations", tv, time.perf_counter() - t)
    t = time.perf_counter()
    cgls, _ = cbct.cgls(A, projections, iterations=10)
    report("CGLS, 10 iterations", cgls, time.perf_counter() - t)


if __name__ == "__main__":
    args = [int(a) for a in sys.argv[1:3]]
    main(*args)
