"""CPU FDK side by side with RTK's CPU FDK (``itk-rtk``), same process, same data, same geometry.

The problem (the CPU comparison target): FDK of a 128^3 volume of 0.5 mm voxels from 180 views over
360 degrees on a circle, detector 128 x 128 of 0.8 mm, source to isocentre 600 mm, source to
detector 1000 mm (field of view radius 30.7 mm at the isocentre).  Projections are the exact
analytic line integrals of the 3D modified Shepp-Logan phantom scaled to a 60 mm cube
(``phantoms.shepp_logan_3d(60).line_integrals(geometry, device="cpu")``), Ram-Lak filter (no
window), both codes on the CPU with the same number of threads.  ``quick=True``: 32^3 of 2 mm,
36 views of 32^2 of 3.2 mm (same field of view).

How RTK is set up to compute the same function (checked by the relative-difference row):

* World frames: RTK rotates about its y axis, ours about z.  RTK's physical point is
  ``R @ ours`` with ``R = [[1,0,0],[0,0,1],[0,-1,0]]`` (a proper rotation); RTK's gantry
  angle is our azimuth + 90 degrees (its source is at ``SID (sin t, 0, cos t)``, ours at
  ``SID (cos b, sin b, 0)``), which also makes its detector u axis ours.
* Volume: an ITK image with direction ``R``, spacing = voxel size and origin ``R @`` our
  grid's voxel-[0,0,0] centre, so RTK's array ``[k, j, i]`` is our ``volume[z, y, x]``.
* Projections: the same ``(n_views, nv, nu)`` array as an ITK image of spacing (du, dv, 1) and
  origin ``(-(nu-1)/2 du, -(nv-1)/2 dv, 0)`` (pixel centres as in :mod:`cbct.geometry`).
* Filter: ``FDKConeBeamReconstructionFilter`` with truncation correction 0 (plain zero padding,
  as ours) and Hann cut 0 (no window); RTK's ramp is the same band-limited spatial kernel as
  ours, zero padded to the same power of two, its angular weights come from the angular gaps
  like ours.  The two agree to float rounding (relative difference ~5e-6 inside the field of
  view).

Rows: ``fdk/ours`` (``cbct.fdk``, default backprojector), ``fdk/ours voxel baseline`` (the
plain one-voxel-per-thread kernel), ``fdk/rtk``, the RTK/ours time ratio, the relative
difference ``||ours - rtk|| / ||rtk||`` inside the field of view (``cbct.metrics.fov_mask``, 2
pixels inside the detector edge), each against the voxelised phantom, and the stages of ours:
filtering (as ``cbct.fdk`` runs it on the CPU), then backprojection of the same filtered views
with the CPU column kernel, the GPU-oriented column kernel and the voxel kernel.  Timings: one
warm-up call each, then ``repeat`` rounds in which every contender runs once (interleaved, so
load from other processes hits all of them alike); the median is reported.  Always on the CPU
with ``cbct.device.cpu_workers()`` threads for both codes (``CBCT_CPU_THREADS`` sets it): RTK's
CPU FDK is the peer, so ``device`` is ignored.  Without ``itk-rtk`` the RTK rows are skipped
with a note.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

# RTK physical coordinates = _RTK_FROM_OURS @ ours (rotation axis z -> RTK's y)
_RTK_FROM_OURS = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

FULL = dict(size=128, voxel_mm=0.5, views=180, pixels=128, pitch_mm=0.8, sid_mm=600.0, sdd_mm=1000.0, repeat=5)
QUICK = dict(size=32, voxel_mm=2.0, views=36, pixels=32, pitch_mm=3.2, sid_mm=600.0, sdd_mm=1000.0, repeat=2)
PHANTOM_FOV_MM = 60.0


def _problem(p: dict):
    import cbct
    import phantoms

    angles = np.linspace(0.0, 2 * np.pi, p["views"], endpoint=False)
    geometry = cbct.circular_geometry(angles, p["sid_mm"], p["sdd_mm"], (p["pitch_mm"], p["pitch_mm"]),
                                      (p["pixels"], p["pixels"]))
    grid = cbct.VolumeGrid(p["size"], p["voxel_mm"])
    phantom = phantoms.shepp_logan_3d(PHANTOM_FOV_MM)
    projections = phantom.line_integrals(geometry, device="cpu")
    return angles, geometry, grid, phantom, projections


def _rtk_reconstructor(angles, geometry, grid, projections, p: dict, threads: int):
    """A callable running RTK's CPU FDK on our problem, returning ``(nz, ny, nx)`` float32."""
    import itk
    from itk import RTK as rtk

    itk.MultiThreaderBase.SetGlobalDefaultNumberOfThreads(int(threads))
    rtk_geometry = rtk.ThreeDCircularProjectionGeometry.New()
    for beta in angles:
        rtk_geometry.AddProjection(p["sid_mm"], p["sdd_mm"], float(np.degrees(beta) + 90.0), 0.0, 0.0)
    nv, nu = geometry.shape
    stack = itk.image_from_array(np.ascontiguousarray(projections, dtype=np.float32))
    stack.SetSpacing([p["pitch_mm"], p["pitch_mm"], 1.0])
    stack.SetOrigin([-(nu - 1) / 2 * p["pitch_mm"], -(nv - 1) / 2 * p["pitch_mm"], 0.0])
    image_type = itk.Image[itk.F, 3]
    origin = (_RTK_FROM_OURS @ np.asarray(grid.origin_mm, dtype=np.float64)).tolist()
    direction = itk.matrix_from_array(_RTK_FROM_OURS.copy())

    def reconstruct() -> np.ndarray:
        # a fresh pipeline per call: the filter works in place on its input volume
        volume = itk.image_from_array(np.zeros(grid.shape, dtype=np.float32))
        volume.SetSpacing([float(s) for s in grid.voxel_size_mm])
        volume.SetOrigin(origin)
        volume.SetDirection(direction)
        fdk = rtk.FDKConeBeamReconstructionFilter[image_type].New()
        fdk.SetInput(0, volume)
        fdk.SetInput(1, stack)
        fdk.SetGeometry(rtk_geometry)
        fdk.GetRampFilter().SetTruncationCorrection(0.0)
        fdk.GetRampFilter().SetHannCutFrequency(0.0)
        fdk.Update()
        return itk.array_from_image(fdk.GetOutput())

    return reconstruct, itk.Version.GetITKVersion()


def _rtk_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("itk-rtk")
    except PackageNotFoundError:
        return "?"


def _interleaved(contenders: dict, repeat: int) -> dict:
    """Median seconds of each callable: one untimed call each, then ``repeat`` rounds of one
    timed call each (results of the last round kept)."""
    results = {name: fn() for name, fn in contenders.items()}
    times = {name: [] for name in contenders}
    for _ in range(repeat):
        for name, fn in contenders.items():
            t0 = time.perf_counter()
            results[name] = fn()
            times[name].append(time.perf_counter() - t0)
    return {name: (statistics.median(t), min(t), results[name]) for name, t in times.items()}


def _relative(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    return float(np.linalg.norm((a - b)[mask]) / np.linalg.norm(b[mask]))


def run(quick: bool = False, device=None) -> list[dict]:
    import cbct
    from cbct.device import cpu_workers
    from cbct.fdk import _Backprojector, _filter_bordered, _voxel_matrices, trajectory_angles
    from cbct.metrics import fov_mask

    p = QUICK if quick else FULL
    angles, geometry, grid, phantom, projections = _problem(p)
    label = f"{p['size']}^3 x {p['views']} x {p['pixels']}^2"
    updates = grid.n_voxels * geometry.n_views
    threads = cpu_workers()
    # voxels every view sees, two pixels inside the detector's edge
    mask = fov_mask(grid, geometry, margin_px=2.0)
    truth = phantom.voxelize(grid, device="cpu")
    base = {"size": label, "device": "cpu", "threads": threads, "note": f"CPU, {threads} threads"}

    contenders = {
        "ours": lambda: cbct.fdk(projections, geometry, grid, device="cpu"),
        "ours voxel baseline": lambda: cbct.fdk(projections, geometry, grid, device="cpu", backprojector="voxel"),
    }
    rtk_note = None
    try:
        reconstruct, itk_version = _rtk_reconstructor(angles, geometry, grid, projections, p, threads)
        contenders["rtk"] = reconstruct
    except ImportError as exc:
        rtk_note = f"itk-rtk not installed ({exc}); pip install itk-rtk"
    timed = _interleaved(contenders, p["repeat"])

    rows: list[dict] = []
    names = {"ours": "fdk/ours (cbct.fdk, columns)", "ours voxel baseline": "fdk/ours voxel baseline",
             "rtk": f"fdk/rtk FDKConeBeamReconstructionFilter (itk-rtk {_rtk_version()})"}
    for key, (median, fastest, _) in timed.items():
        rows.append({"name": names[key], **base, "seconds": median, "min_seconds": fastest,
                     "rate": updates / median / 1e9, "rate_unit": "GUPS"})
    ours = timed["ours"][2]
    rows.append({"name": "accuracy/ours vs ours voxel baseline (in FOV)", **base, "seconds": None,
                 "rate": _relative(ours, timed["ours voxel baseline"][2], mask), "rate_unit": "rel. diff"})
    rows.append({"name": "accuracy/ours vs phantom (in FOV)", **base, "seconds": None,
                 "rate": _relative(ours, truth, mask), "rate_unit": "rel. error"})
    if rtk_note is None:
        rtk = timed["rtk"][2]
        rows.append({"name": "speed/rtk time over ours", **base, "seconds": None,
                     "rate": timed["rtk"][0] / timed["ours"][0], "rate_unit": "x"})
        rows.append({"name": "accuracy/ours vs rtk (in FOV)", **base, "seconds": None,
                     "rate": _relative(ours, rtk, mask), "rate_unit": "rel. diff", "itk": itk_version})
        rows.append({"name": "accuracy/rtk vs phantom (in FOV)", **base, "seconds": None,
                     "rate": _relative(rtk, truth, mask), "rate_unit": "rel. error"})
    else:
        rows.append({"name": "fdk/rtk", **base, "seconds": None, "skipped": True, "note": rtk_note})

    # stages of ours: filtering (as cbct.fdk runs it on the CPU: in pieces on all cores, into the
    # zero-bordered stack), then the backprojectors on the same filtered views
    traj = trajectory_angles(geometry)
    matrices = _voxel_matrices(geometry, grid)
    weights = 0.5 * traj.step_rad

    def filtering():
        return _filter_bordered(projections, geometry, 0, geometry.n_views, traj, "ram-lak", 1.0)

    padded = filtering()
    filtered = np.ascontiguousarray(padded[:, 1:-1, 1:-1])
    backprojectors = {
        "columns, CPU kernel": _Backprojector(grid, "cpu", "columns"),
        "columns, GPU-oriented kernel": _Backprojector(grid, "cpu", "columns", cpu_tuned=False),
        "voxel": _Backprojector(grid, "cpu", "voxel"),
    }

    def backproject(bp):
        def once():
            bp.volume.zero_()
            if bp.kernel == "voxel":
                bp.add(filtered, matrices, weights)
            else:
                bp.add(bp._views(padded, padded=True), matrices, weights, padded=True)
            return bp.volume

        return once

    stages = {"filtering": filtering}
    stages.update({f"backprojection/{k}": backproject(bp) for k, bp in backprojectors.items()})
    for key, (median, fastest, _) in _interleaved(stages, p["repeat"]).items():
        row = {"name": f"stage/{key}", **base, "seconds": median, "min_seconds": fastest}
        if key.startswith("backprojection"):
            row.update(rate=updates / median / 1e9, rate_unit="GUPS")
        rows.append(row)
    return rows


if __name__ == "__main__":
    import sys

    from .__main__ import main as _main

    sys.exit(_main(["--only", "rtk", *sys.argv[1:]]))
