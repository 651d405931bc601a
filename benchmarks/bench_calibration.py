"""Geometry-correction benchmarks: marker calibration and marker-free refinement.

Rows (the projections are simulated before the clock starts; kernel compilation is kept out by
a small warm-up run of the same functions):

* ``marker calibration``: :func:`cbct.calibrate_from_markers` on a case-6 scan (Table 5-1,
  1.8 mm / 1.2 deg) of a 64-ball helix (3 mm balls) on the dissertation's 1014 x 374 detector, 1e5 photons
  per pixel: ball detection, DLT, the 9-parameter fits, the bias correction and the shadow fit (numpy/scipy on
  the host, whatever the device); the mean and largest pose errors after it.
* ``refine_poses``: :func:`cbct.refine_poses` (default parameters, levels 4, 2, 1 with 4, 2, 1
  rounds) on a case-6 scan of the modified Shepp-Logan phantom: full size is the dissertation's
  problem (512^3 voxels of 0.5 mm, 360 views of 1014 x 374); quick (CI, CPU) 48^3 voxels, 60
  views, the detector cropped to the volume, levels 2, 1 with 4, 2 rounds.  The row gives the
  relative error against the gold standard (error-free FDK) before and after, and case 2's, the
  cost per round and at the start of each level (it never rises within a level) and the number
  of rounds whose step was rejected.

``CBCT_BENCH_CALIBRATION=refine`` (or ``markers``; default both) runs only those rows, e.g. to
fit the full-size refinement into a short device lease.  ``CBCT_BENCH_REFINE_CGLS=N`` gives the
refinement N CGLS iterations after FDK per reconstruction instead of the library's default.
"""

from __future__ import annotations

import time

import numpy as np

from benchmarks.timing import synchronize

SID, SDD, PITCH = 647.7, 647.7 + 520.7, (0.388, 0.776)


def _case(n):
    from cbct.study import default_cases

    return {c.number: c for c in default_cases()}[n]


def _marker_row(quick: bool, device) -> dict:
    import cbct
    from cbct.marker_calibration import calibrate_from_markers, pose_errors
    from phantoms import marker_phantom
    from cbct.study import actual_geometry

    n = 6 if quick else 60
    nominal = cbct.circular_geometry(np.linspace(0, 2 * np.pi, n, endpoint=False), SID, SDD, PITCH, (374, 1014))
    mk = marker_phantom("helix", n_balls=64, radius_mm=80, height_mm=120, turns=2, ball_diameter_mm=3.0)
    actual, _ = actual_geometry(_case(6), nominal, 3)
    projections = cbct.transmission_noise(mk.line_integrals(actual, device=device), 1e5, seed=1)
    calibrate_from_markers(projections[:2], nominal[:2], mk)  # warm-up
    t0 = time.perf_counter()
    cal = calibrate_from_markers(projections, nominal, mk)
    seconds = time.perf_counter() - t0
    err = pose_errors(cal.geometry, actual)
    return {"name": "marker calibration", "size": f"{n}x374x1014, 64 balls", "seconds": seconds,
            "rate": n / seconds, "rate_unit": "views/s",
            "source_error_mean_mm": float(err["source_mm"].mean()), "source_error_max_mm": float(err["source_mm"].max()),
            "detector_error_mean_mm": float(err["detector_mm"].mean()),
            "detector_error_max_mm": float(err["detector_mm"].max()),
            "orientation_error_max_deg": float(err["orientation_deg"].max()),
            "balls_used_min": int(cal.detections.n_used.min())}


def case_6_scan(nominal, grid, device):
    """Case 6 (seed 0) of the modified Shepp-Logan phantom filling ``grid``, as the refinement rows
    score it: ``(phantom, gold, mask, errors, actual, projections)`` -- the gold standard (FDK of
    the error-free projections), the field-of-view mask, the unrefined relative errors (%) of
    cases 2 and 6 against it, and case 6's actual poses and exact projections."""
    import cbct
    from cbct import metrics as m
    from cbct.study import actual_geometry
    from phantoms import shepp_logan_3d

    phantom = shepp_logan_3d(fov_mm=grid.nx * grid.voxel_size_mm[0])
    mask = m.fov_mask(grid, nominal, margin_px=1.0)
    gold = cbct.fdk(phantom.line_integrals(nominal, device=device), nominal, grid, device=device)
    errors = {}
    for n in (2, 6):
        actual, _ = actual_geometry(_case(n), nominal, 0)
        projections = phantom.line_integrals(actual, device=device)
        errors[n] = m.relative_error_percent(cbct.fdk(projections, nominal, grid, device=device), gold, mask=mask)
    return phantom, gold, mask, errors, actual, projections


def _refine_row(quick: bool, device) -> dict:
    import cbct
    from cbct import metrics as m
    from cbct.marker_calibration import pose_errors
    from cbct.refine import DEFAULT_RECONSTRUCTION_ITERATIONS, refine_poses
    from cbct.study import StudyConfig, nominal_scan

    config = StudyConfig(size=48, views=60, seeds=1, mtf=False) if quick else StudyConfig.full(seeds=1, mtf=False)
    nominal, grid = nominal_scan(config)
    levels, iterations = ((2, 1), (4, 2)) if quick else ((4, 2, 1), (4, 2, 1))
    phantom, gold, mask, errors, actual, projections = case_6_scan(nominal, grid, device)
    # warm-up: the same kernels on a tiny problem
    tiny_nominal, tiny_grid = nominal_scan(StudyConfig(size=16, views=8, seeds=1, mtf=False))
    refine_poses(phantom.line_integrals(tiny_nominal, device=device), tiny_nominal, tiny_grid, levels=(2, 1),
                 iterations=(1, 1), device=device)
    synchronize(device)
    t0 = time.perf_counter()
    cgls_iterations = _cgls_iterations(DEFAULT_RECONSTRUCTION_ITERATIONS)
    result = refine_poses(projections, nominal, grid, levels=levels, iterations=iterations,
                          reconstruction_iterations=cgls_iterations, device=device)
    synchronize(device)
    seconds = time.perf_counter() - t0
    refined = m.relative_error_percent(cbct.fdk(projections, result.geometry, grid, device=device), gold, mask=mask)
    nv, nu = nominal.shape
    # mean position errors before and after, as they are and after the rigid motion of the whole
    # scan that images of an unknown object cannot see (the 200 um target)
    positions = {}
    for when, g in (("before", nominal), ("after", result.geometry)):
        for align, tag in ((None, ""), ("rigid", "_aligned")):
            err = pose_errors(g, actual, align=align)
            positions[f"source_error_{when}{tag}_mm"] = float(err["source_mm"].mean())
            positions[f"detector_error_{when}{tag}_mm"] = float(err["detector_mm"].mean())
    return {"name": "refine_poses case 6", "size": f"{grid.nx}x{grid.ny}x{grid.nz}, {nominal.n_views}x{nv}x{nu}", "seconds": seconds,
            "rate": sum(iterations) / seconds, "rate_unit": "rounds/s", "levels": list(levels),
            "iterations": list(iterations), "relative_error_case6_percent": errors[6],
            "relative_error_refined_percent": refined, "relative_error_case2_percent": errors[2],
            "cost": result.cost, "start_cost": result.start_cost, "rejected_rounds": result.rejected_rounds,
            "reconstruction_iterations": cgls_iterations, **positions}


def _cgls_iterations(default: int) -> int:
    import os

    text = os.environ.get("CBCT_BENCH_REFINE_CGLS")
    if text is None:
        return default
    if not text.isdigit():
        raise ValueError(f"CBCT_BENCH_REFINE_CGLS: expected a non-negative integer, got {text!r}")
    return int(text)


ROWS = {"markers": _marker_row, "refine": _refine_row}


def run(quick: bool = False, device=None) -> list[dict]:
    import os

    from cbct.device import resolve_device

    text = os.environ.get("CBCT_BENCH_CALIBRATION")
    chosen = list(ROWS) if not text else [v.strip() for v in text.split(",") if v.strip()]
    unknown = [v for v in chosen if v not in ROWS]
    if unknown or not chosen:
        raise ValueError(f"CBCT_BENCH_CALIBRATION: unknown {', '.join(unknown) or 'empty list'}; expected some of "
                         f"{', '.join(ROWS)}")
    dev = resolve_device(device)
    return [ROWS[name](quick, dev) for name in chosen]


if __name__ == "__main__":
    import sys

    for row in run(quick="--quick" in sys.argv):
        print(row)
