"""Why marker-free refinement does not recover the robots' positions to 200 um (issue 26).

``python -m benchmarks.probe_refine_identifiability [--json OUT]`` (2-core CPU: ~4 min);
``--resolution``: the default refinement at finer voxels and pixels and with more views (~14 min).

The scan of ``tests/test_refine.py``'s ``robots_case``: a 96 mm Shepp-Logan phantom (32^3 voxels
of 3 mm), the robots' short arc (20 views, the reference detector binned 6x), the views made by
DH deviations of an uncalibrated robot's size (+-0.3 mm, +-0.05 deg, seed 1), refined with
``model="robots"`` (one level).  Each row gives the mean source / detector position errors after
the one rigid motion of the whole scan that the images cannot see, and the refinement's cost (the
misfit of the projections against the reconstruction from the poses, low-passed by ``smooth_px``,
relative to the projections' norm) at the refined poses and at the true ones:

* the analytic projections (the phantom's exact line integrals), the volume reconstructed from the
  poses (what ``refine_poses`` does), with the directions of the DH deviations whose curvature is
  under 1e-2 (the default), 1e-3 and 1e-4 of the largest left unmoved;
* the analytic projections against the exact voxelised phantom (``reference_volume``): no
  reconstruction, only the voxel model's own error;
* projections *consistent with the voxel model* (Joseph projections of the voxelised phantom
  through the true poses), reconstructed from the poses (the reconstruction's own misfit left:
  FDK and 5 CGLS iterations from a 200-degree arc do not reproduce the data) and against that
  volume (no model error at all).

The reading (``benchmarks/RESULTS.md``): where the model is exact the same refinement converges
towards the truth (under 200 um once the weak directions are allowed to move); with the analytic
projections poses millimetres away fit the images as well as the truth, or better.  The positions
are then limited by the voxel model's error, not by the optimiser.  A second table splits each
row's error by direction (:func:`_residual_split`): what the default refinement leaves is chiefly
each view's small rotation about the isocentre, whose imprint on the images is a few hundredths
of a pixel.  Two last rows split the study's case 6 errors themselves (seed 0, no refinement) at
the size of its test in ``tests/test_refine.py`` and at the dissertation's size.

The curvature cut is ``cbct.refine._ROBOT_SVD_CUT``, a module constant; this probe sets it for its
own rows and puts it back.
"""

from __future__ import annotations

import argparse
import json
import time
from contextlib import contextmanager

import numpy as np

SMOOTH_PX = 1.0


@contextmanager
def _svd_cut(value):
    import cbct.refine as refine

    saved = refine._ROBOT_SVD_CUT
    refine._ROBOT_SVD_CUT = value
    try:
        yield
    finally:
        refine._ROBOT_SVD_CUT = saved


def _scan(size: int = 32, voxel_mm: float = 3.0, binning: int = 6, views: int = 20):
    """The robots' arc scan of tests/test_refine.py (_arc_scan, _robot_truth); the default is its
    size (the 96 mm phantom at 32^3 of 3 mm, the reference detector binned 6x, 20 views)."""
    import cbct
    from cbct.study import StudyConfig, nominal_scan
    from robots.errors import robot_derived_poses

    nominal, grid = nominal_scan(StudyConfig(size=size, slices=None, views=views, seeds=1, mtf=False, trajectory="arc",
                                             phantom="shepp-logan", voxel_size_mm=voxel_mm,
                                             pixel_pitch_mm=(0.388 * binning, 0.776 * binning)))
    Ts, Td, info = robot_derived_poses(nominal.source, nominal.detector, nominal.u, nominal.v, seed=1, encoder=False,
                                       dh_residual_mm=0.3, dh_residual_deg=0.05)
    actual = cbct.Geometry.from_poses(Ts, Td, nominal.shape, nominal.pixel_pitch_mm)
    return nominal, grid, actual, (info["q_utr"], info["q_pa10"])


def _aligned_errors(geometry, actual) -> tuple[float, float]:
    """Mean source / detector position errors (mm) after the best rigid motion of the whole scan."""
    from cbct.marker_calibration import pose_errors

    err = pose_errors(geometry, actual, align="rigid")
    return float(err["source_mm"].mean()), float(err["detector_mm"].mean())


def _ray_frame(estimate, actual):
    """Per view of ``actual``: the central ray's unit direction, SDD, SOD (the isocentre at the
    origin, SPEC), the magnification M, and ``estimate``'s source / detector errors split into
    their parts along the ray (signed, mm) and across it (vectors)."""
    ray = actual.detector - actual.source
    sdd = np.linalg.norm(ray, axis=1)
    ray /= sdd[:, None]
    sod = np.linalg.norm(actual.source, axis=1)
    ds, dd = estimate.source - actual.source, estimate.detector - actual.detector
    along_s, along_d = np.sum(ds * ray, axis=1), np.sum(dd * ray, axis=1)
    return (ray, sdd, sod, sdd / sod, along_s, along_d, ds - along_s[:, None] * ray, dd - along_d[:, None] * ray)


def _residual_split(geometry, actual, radius_mm: float) -> dict:
    """Where the position error left after the rigid alignment lies, view by view, in the frame of
    the view's central ray: along the ray, and across it split into the small rotation of the
    view about the isocentre (the source moves by a, the detector centre by -(M - 1) a, M the
    magnification) and the rest.  The rotation turns the view direction by |a| / SOD: it moves
    the image of a point ``radius_mm`` from the isocentre by that angle x radius x M, which is
    what the images can see of it; the rest shifts the whole image and is seen at once.  Along
    the ray the magnification changes: ``along_ray_image_px`` is how far that moves the same point."""
    from cbct.marker_calibration import pose_errors

    err = pose_errors(geometry, actual, align="rigid")
    moved = geometry.transformed(err["rotation"], err["translation_mm"])
    _, sdd, sod, m, along_s, along_d, across_s, across_d = _ray_frame(moved, actual)
    # least squares of the across parts onto the mode (a, -(M - 1) a)
    a = (across_s - (m - 1)[:, None] * across_d) / (1 + (m - 1) ** 2)[:, None]
    angle = np.linalg.norm(a, axis=1) / sod
    pitch = np.linalg.norm(actual.u, axis=1)
    # along the ray, the magnification M = SDD / SOD changes (the source moving along the ray
    # shortens both distances, the detector lengthens SDD): the image of that point moves by
    # radius x dM
    d_magnification = m * ((along_d - along_s) / sdd + along_s / sod)
    return {"along_ray_source_mm": float(np.abs(along_s).mean()),
            "along_ray_detector_mm": float(np.abs(along_d).mean()),
            "along_ray_image_px": float((np.abs(d_magnification) * radius_mm / pitch).mean()),
            "view_rotation_source_mm": float(np.linalg.norm(a, axis=1).mean()),
            "view_rotation_deg": float(np.degrees(angle).mean()),
            "view_rotation_image_px": float((angle * radius_mm * m / pitch).mean()),
            "other_across_source_mm": float(np.linalg.norm(across_s - a, axis=1).mean()),
            "other_across_detector_mm": float(np.linalg.norm(across_d + (m - 1)[:, None] * a, axis=1).mean()),
            "image_shift_px": float((np.linalg.norm(across_s * (1 - m)[:, None] - across_d, axis=1) / pitch).mean())}


def _cost(projections, geometry, grid, volume, smooth_px) -> float:
    """refine_poses' cost at level 1: the low-passed misfit against ``volume`` (None: FDK then
    the default CGLS iterations from ``geometry``), relative to the projections' norm."""
    from scipy.ndimage import gaussian_filter

    import cbct
    from cbct.operator import Projector
    from cbct.refine import DEFAULT_RECONSTRUCTION_ITERATIONS

    A = Projector(geometry, grid, "joseph", device="cpu")
    if volume is None:
        volume = cbct.fdk(projections, geometry, grid, filter="hann", device="cpu")
        volume = cbct.cgls(A, projections, iterations=DEFAULT_RECONSTRUCTION_ITERATIONS, x0=volume).volume
    r = A(volume) - projections
    if smooth_px > 0:
        r = gaussian_filter(r, (0.0, smooth_px, smooth_px), mode="constant")
    return float(np.sum(r.astype(np.float64) ** 2) / np.sum(projections.astype(np.float64) ** 2))


def run() -> list[dict]:
    from cbct.operator import Projector
    from cbct.refine import refine_poses
    from phantoms import shepp_logan_3d

    nominal, grid, actual, joints = _scan()
    phantom = shepp_logan_3d(fov_mm=grid.nx * grid.voxel_size_mm[0])
    analytic = phantom.line_integrals(actual, device="cpu")
    voxels = phantom.voxelize(grid, device="cpu")
    consistent = Projector(actual, grid, "joseph", device="cpu")(voxels)
    rows = []
    source0, detector0 = _aligned_errors(nominal, actual)
    radius_mm = grid.nx * grid.voxel_size_mm[0] / 2
    rows.append({"name": "nominal poses (before)", "source_mm": source0, "detector_mm": detector0,
                 **_residual_split(nominal, actual, radius_mm)})
    cases = [("analytic data, reconstructed volume", analytic, None, cut, 6, SMOOTH_PX) for cut in (1e-2, 1e-3, 1e-4)]
    cases += [("analytic data, reconstructed volume", analytic, None, 1e-4, 6, 3.0),
              ("analytic data, exact voxelised volume", analytic, voxels, 1e-2, 6, SMOOTH_PX),
              ("analytic data, exact voxelised volume", analytic, voxels, 1e-6, 12, SMOOTH_PX),
              ("voxel-consistent data, reconstructed volume", consistent, None, 1e-2, 8, SMOOTH_PX),
              ("voxel-consistent data, reconstructed volume", consistent, None, 1e-6, 12, SMOOTH_PX),
              ("voxel-consistent data, exact voxelised volume", consistent, voxels, 1e-2, 8, SMOOTH_PX),
              ("voxel-consistent data, exact voxelised volume", consistent, voxels, 1e-6, 12, SMOOTH_PX),
              ("voxel-consistent data, exact voxelised volume", consistent, voxels, 1e-6, 30, SMOOTH_PX)]
    for name, data, volume, cut, rounds, smooth_px in cases:
        t0 = time.perf_counter()
        with _svd_cut(cut):
            result = refine_poses(data, nominal, grid, model="robots", robot_joints=joints, levels=(1,),
                                  iterations=(rounds,), reference_volume=volume, smooth_px=smooth_px, device="cpu")
        seconds = time.perf_counter() - t0
        source, detector = _aligned_errors(result.geometry, actual)
        rows.append({"name": name, "curvature_cut": cut, "rounds": rounds, "smooth_px": smooth_px, "seconds": seconds,
                     "source_mm": source, "detector_mm": detector, **_residual_split(result.geometry, actual, radius_mm),
                     "cost_refined": _cost(data, result.geometry, grid, volume, smooth_px),
                     "cost_recorded": result.cost[-1], "cost_truth": _cost(data, actual, grid, volume, smooth_px)})
    return rows


def case_6_split() -> list[dict]:
    """The study's case 6 (seed 0, no refinement): how its errors split by direction at the size
    of ``tests/test_refine.py``'s case-6 test and at the dissertation's size."""
    from cbct.study import StudyConfig, actual_geometry, default_cases, nominal_scan

    case = {c.number: c for c in default_cases()}[6]
    rows = []
    for name, config in (("case 6, 48x48x32 of 0.5 mm, 60 views", StudyConfig(size=48, views=60, seeds=1, mtf=False)),
                         ("case 6, full size", StudyConfig.full(seeds=1, mtf=False))):
        nominal, grid = nominal_scan(config)
        actual, _ = actual_geometry(case, nominal, 0)
        source, detector = _aligned_errors(nominal, actual)
        rows.append({"name": name, "source_mm": source, "detector_mm": detector,
                     "detector_mm_if_only_it_is_fitted": _detector_only_fit_error(nominal, actual),
                     **_residual_split(nominal, actual, grid.nx * grid.voxel_size_mm[0] / 2)})
    return rows


def _detector_only_fit_error(nominal, actual) -> float:
    """Mean detector position error (mm) after a fit of the detector alone (``refine_poses``'
    default: the source stays nominal) that removes every image shift: the detector must then
    sit (M - 1) x the source's error across the ray away from the truth (the image shift of a
    source error ds across the ray is (1 - M) ds, of a detector error -dd), plus its own error
    along the ray, which the images do not see."""
    ray, _, _, m, _, along_d, across_s, _ = _ray_frame(nominal, actual)
    left = (1 - m)[:, None] * across_s + along_d[:, None] * ray
    return float(np.linalg.norm(left, axis=1).mean())


# (voxels per side, voxel mm, detector binning, views, curvature cut): the same 96 mm phantom finer
# and with more views, at the default cut and one lower
RESOLUTION_ROWS = [(32, 3.0, 6, 20, 1e-2), (48, 2.0, 4, 20, 1e-2), (64, 1.5, 3, 20, 1e-2), (96, 1.0, 2, 20, 1e-2),
                   (32, 3.0, 6, 60, 1e-2), (64, 1.5, 3, 60, 1e-2), (64, 1.5, 3, 60, 1e-3), (96, 1.0, 2, 60, 1e-3)]


def resolution(rows_spec=RESOLUTION_ROWS, device: str = "cpu") -> list[dict]:
    """The default refinement (``model="robots"``, one level, 6 rounds) of the analytic projections
    at ``rows_spec``' sizes (default :data:`RESOLUTION_ROWS`) on ``device``: whether finer voxels and pixels or more views take the
    error below 200 um (2-core CPU: ~14 min)."""
    from cbct.refine import refine_poses
    from phantoms import shepp_logan_3d

    rows = []
    for size, voxel_mm, binning, views, cut in rows_spec:
        nominal, grid, actual, joints = _scan(size, voxel_mm, binning, views)
        projections = shepp_logan_3d(fov_mm=96.0).line_integrals(actual, device=device)
        t0 = time.perf_counter()
        with _svd_cut(cut):
            result = refine_poses(projections, nominal, grid, model="robots", robot_joints=joints, levels=(1,),
                                  iterations=(6,), device=device)
        seconds = time.perf_counter() - t0
        source0, detector0 = _aligned_errors(nominal, actual)
        source, detector = _aligned_errors(result.geometry, actual)
        rows.append({"name": f"{size}^3 of {voxel_mm} mm, detector binned {binning}x {nominal.shape}, {views} views",
                     "curvature_cut": cut, "seconds": seconds, "source_before_mm": source0, "detector_before_mm": detector0,
                     "source_mm": source, "detector_mm": detector, **_residual_split(result.geometry, actual, 48.0)})
        r = rows[-1]
        print(f"{r['name']:58s} cut {cut:5.0e}: {source0:.3f}/{detector0:.3f} -> {source:.3f}/{detector:.3f} mm; "
              f"along {r['along_ray_source_mm']:.3f}/{r['along_ray_detector_mm']:.3f} mm, view rotation "
              f"{r['view_rotation_source_mm']:.3f} mm ({r['view_rotation_image_px']:.3f} px), rest "
              f"{r['other_across_source_mm']:.3f}/{r['other_across_detector_mm']:.3f} mm ({seconds:.0f} s)", flush=True)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.probe_refine_identifiability", description=__doc__.split("\n")[0])
    parser.add_argument("--json", metavar="OUT", help="write the rows to this JSON file")
    parser.add_argument("--resolution", action="store_true",
                        help="instead, the default refinement at finer voxels and pixels and with more views")
    parser.add_argument("--device", default="cpu", help="--resolution: the device to refine on (default cpu)")
    args = parser.parse_args(argv)
    if args.device != "cpu" and not args.resolution:
        parser.error("--device: only used with --resolution")
    if args.resolution:
        rows = resolution(device=args.device)
        if args.json:
            from cbct.atomic import atomic_write

            with atomic_write(args.json, "w") as f:
                json.dump({"rows": rows}, f, indent=1)
        return 0
    rows = run() + case_6_split()
    print(f"{'case':46s} {'cut':>6s} {'rounds':>6s} {'smooth':>6s} {'source':>8s} {'detector':>8s} {'cost refined':>13s} "
          f"{'cost truth':>11s}")
    for r in rows:
        if "along_ray_image_px" in r and "rounds" not in r and r["name"].startswith("case 6"):
            print(f"{r['name']:46s} {'(the errors themselves, no refinement)':>22s} {r['source_mm']:6.3f}mm {r['detector_mm']:6.3f}mm"
                  f"; a detector-only fit that removes every image shift leaves the detector "
                  f"{r['detector_mm_if_only_it_is_fitted']:.3f} mm (unaligned) from the truth")
            continue
        if "cost_truth" in r:
            settings = f"{r['curvature_cut']:6.0e} {r['rounds']:6d} {r['smooth_px']:4.1f}px"
            costs = f"{r['cost_refined']:13.4e} {r['cost_truth']:11.4e}"
        else:
            settings, costs = f"{'-':>6s} {'-':>6s} {'-':>6s}", ""
        print(f"{r['name']:46s} {settings} {r['source_mm']:6.3f}mm {r['detector_mm']:6.3f}mm {costs}")
    print(f"\n{'case (same order): error left after the rigid alignment, by direction':72s}")
    print(f"{'along ray s/d':>14s} {'its image':>10s} {'view rotation (s)':>18s} {'its image':>10s} "
          f"{'other across s/d':>17s} {'image shift':>11s}")
    for r in rows:
        print(f"{r['along_ray_source_mm']:6.3f}/{r['along_ray_detector_mm']:.3f}mm {r['along_ray_image_px']:8.4f}px "
              f"{r['view_rotation_source_mm']:7.3f}mm {r['view_rotation_deg']:6.4f}deg {r['view_rotation_image_px']:8.4f}px "
              f"{r['other_across_source_mm']:7.3f}/{r['other_across_detector_mm']:.3f}mm {r['image_shift_px']:9.4f}px")
    if args.json:
        from cbct.atomic import atomic_write

        with atomic_write(args.json, "w") as f:
            json.dump({"rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
