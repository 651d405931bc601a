"""refine_poses' settings on a CPU stand-in for the full-size case-6 row (issue 26).

``python -m benchmarks.probe_refine_settings VARIANT [VARIANT ...]`` (2-core CPU: 30-100 s each, after ~40 s of set-up).

The dissertation's scan scaled down as in ``refine_poses``' docstring: case 6 (Table 5-1, seed 0)
at 64^3 voxels of 4 mm (the 256 mm grid), the 374 x 1014 detector binned 8x, 90 views, the
modified Shepp-Logan phantom filling the grid (wider and longer than the field of view, as at
full size); refined with levels 2, 1 and 3, 2 rounds, then each variant's change.  Prints one
JSON line per variant: the relative errors against the gold standard (error-free FDK) of case 2,
case 6 and case 6 refined, the ratio to case 2, the cost per round and the mean detector position
error after.  Measured on 2026-12-20 (``benchmarks/NOTES-gpu.md``): base 17.95% (case 2 6.67%),
cg10 16.05%, cg20 14.60%, cg10-tilts 17.37%, cg10-smooth0 16.92%, tilts 17.11%, smooth0 16.99%,
it64 21.08%, smooth2 21.72%, src 21.38%, l421 23.00%.
"""

from __future__ import annotations

import json
import sys
import time

VARIANTS = {
    "base": {},
    "cg10": dict(reconstruction_iterations=10),
    "cg20": dict(reconstruction_iterations=20),
    "cg10-tilts": dict(reconstruction_iterations=10, parameters=("detector_u", "detector_v", "detector_roll", "detector_n",
                                                                 "detector_tilt_u", "detector_tilt_v")),
    "cg10-smooth0": dict(reconstruction_iterations=10, smooth_px=0.0),
    "tilts": dict(parameters=("detector_u", "detector_v", "detector_roll", "detector_n", "detector_tilt_u",
                              "detector_tilt_v")),
    "src": dict(parameters=("detector_u", "detector_v", "detector_roll", "detector_n", "source_u", "source_v")),
    "smooth0": dict(smooth_px=0.0),
    "smooth2": dict(smooth_px=2.0),
    "it64": dict(iterations=(6, 4)),
    "l421": dict(levels=(4, 2, 1), iterations=(4, 3, 2)),
}


def main(argv=None) -> int:
    import cbct
    from benchmarks.bench_calibration import case_6_scan
    from cbct import metrics as m
    from cbct.marker_calibration import pose_errors
    from cbct.refine import refine_poses
    from cbct.study import StudyConfig, nominal_scan

    names = sys.argv[1:] if argv is None else argv
    unknown = [n for n in names if n not in VARIANTS]
    if not names or unknown:
        print(f"VARIANT: expected some of {', '.join(VARIANTS)}, got {' '.join(unknown) or 'none'}", file=sys.stderr)
        return 2
    config = StudyConfig(size=64, slices=None, voxel_size_mm=4.0, views=90, detector=(374 // 8, 1014 // 8),
                         pixel_pitch_mm=(0.388 * 8, 0.776 * 8), seeds=1, mtf=False)
    nominal, grid = nominal_scan(config)
    _, gold, mask, error, actual, projections = case_6_scan(nominal, grid, "cpu")
    for name in names:
        options = dict(levels=(2, 1), iterations=(3, 2))
        options.update(VARIANTS[name])
        t0 = time.perf_counter()
        result = refine_poses(projections, nominal, grid, device="cpu", **options)
        seconds = time.perf_counter() - t0
        refined = m.relative_error_percent(cbct.fdk(projections, result.geometry, grid, device="cpu"), gold, mask=mask)
        print(json.dumps({"variant": name, "seconds": round(seconds, 1), "case2_percent": round(error[2], 2),
                          "case6_percent": round(error[6], 2), "refined_percent": round(refined, 2),
                          "ratio_to_case2": round(refined / error[2], 2), "cost": [float(f"{c:.4g}") for c in result.cost],
                          "rejected_rounds": result.rejected_rounds,
                          "detector_error_mean_mm": round(float(pose_errors(result.geometry, actual)["detector_mm"].mean()), 3)}),
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
