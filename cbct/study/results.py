"""The study's result files: the per-case summaries over seeds (``results.json``) and one CSV
row per case and seed (``results.csv``)."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import platform
from typing import Sequence

import numpy as np

from .config import METRIC_NAMES

__all__ = ["summarise", "write_results", "stats"]


def stats(values: Sequence[float]) -> dict:
    a = np.asarray(values, dtype=np.float64)
    return {"mean": float(a.mean()), "std": float(a.std(ddof=1)) if a.size > 1 else 0.0,
            "min": float(a.min()), "max": float(a.max()), "n": int(a.size)}


def summarise(config, cases, records, gold, grid, nominal, device, seconds) -> dict:
    from .. import __version__
    from .errors import predicted_jitter_mtf, ray_shift_variance
    from .noise import noise_summary

    try:
        import warp

        warp_version = warp.config.version
    except Exception:  # pragma: no cover
        warp_version = None
    from ..device import init_warp

    wp = init_warp()
    out_cases = []
    for case in cases:
        mine = [r for r in records if r["case"] == case.number]
        entry = {
            "case": case.number,
            "name": case.name,
            "kind": case.kind,
            "description": case.describe(),
            "position_mm": case.position_mm,
            "orientation_deg": math.degrees(case.orientation_rad),
            "source_lever_mm": case.source_lever_mm,
            "detector_lever_mm": case.detector_lever_mm,
            "pivots": case.pivots,
            "ray_shift_variance": ray_shift_variance(case, nominal),
            "seeds": [r["seed"] for r in mine],
            "vs_gold": {k: stats([r["vs_gold"][k] for r in mine]) for k in METRIC_NAMES},
            "vs_phantom": {k: stats([r["vs_phantom"][k] for r in mine]) for k in METRIC_NAMES},
            # per seed (in the order of "seeds"), for paired comparisons between cases (common random numbers)
            "per_seed_vs_gold": {k: [r["vs_gold"][k] for r in mine] for k in METRIC_NAMES},
        }
        entry["correction"] = case.correction
        if case.correction != "none":
            scalars = [k for k, v in mine[0]["correction"].items() if isinstance(v, (int, float))]
            entry["correction_residuals"] = {k: stats([r["correction"][k] for r in mine]) for k in scalars}
        if case.kind == "robot":
            entry["robot"] = case.robot
            entry["errors"] = {k: stats([r["errors"][k] for r in mine]) for k in mine[0]["errors"]}
        if "mtf" in mine[0]:
            curves = np.array([r["mtf"] for r in mine])
            entry["mtf"] = {"mean": curves.mean(axis=0).tolist(),
                            "std": (curves.std(axis=0, ddof=1) if len(mine) > 1 else 0 * curves[0]).tolist()}
            from phantoms.sine import DEFAULT_MTF_FREQUENCIES

            predicted = predicted_jitter_mtf(case, nominal, config.mtf_frequencies or DEFAULT_MTF_FREQUENCIES)
            if predicted is not None and "mtf" in gold:
                # what the error-free system's MTF becomes when the errors jitter the rays
                entry["mtf"]["predicted_from_errors"] = (np.asarray(gold["mtf"]) * predicted).tolist()
        out_cases.append(entry)
    freqs = None
    if config.mtf:
        from phantoms.sine import DEFAULT_MTF_FREQUENCIES

        freqs = list(config.mtf_frequencies or DEFAULT_MTF_FREQUENCIES)
    return {
        "configuration": config.to_dict(),
        "scan": {"volume_shape": list(grid.shape), "voxel_size_mm": list(grid.voxel_size_mm),
                 "views": nominal.n_views, "detector": [nominal.nv, nominal.nu],
                 "pixel_pitch_mm": list(config.pixel_pitch_mm)},
        "software": {"cbct": __version__, "warp": warp_version, "numpy": np.__version__,
                     "python": platform.python_version()},
        "device": {"name": device, "description": wp.get_device(device).name},
        "seconds": seconds,
        "mtf_frequencies_lp_per_mm": freqs,
        "gold_mtf": [float(v) for v in gold["mtf"]] if "mtf" in gold else None,
        "noise": noise_summary(config),
        "phantom": phantom_summary(config),
        "cases": out_cases,
    }


def phantom_summary(config) -> dict:
    """What the report and the figures say about the phantom: its name, units and band limit."""
    if config.phantom_volume:
        name = f"the volume {os.path.basename(config.phantom_volume)}"
        units = "volume units"
    elif config.phantom == "head":
        name = "the life-size analytic head (phantoms.head_phantom_3d)"
        units = "attenuation / water (bone 1.8, brain 1.045)"
    else:
        name = "Toft's modified Shepp-Logan phantom filling the grid"
        units = "density (skull 1, brain 0.2)"
    blur = float(config.phantom_blur_mm)
    if blur > 0:
        f50 = math.sqrt(math.log(2) / 2) / (math.pi * blur)
        name += f", band-limited by a Gaussian PSF of sigma {blur:g} mm (MTF 0.5 at {f50:.2f} lp/mm)"
    return {"name": name, "units": units, "blur_mm": blur, "kind": "volume" if config.phantom_volume else config.phantom}


def write_results(out_dir: str, results: dict, records: list) -> None:
    """Write ``results.json`` (the summaries) and ``results.csv`` (one row per case and seed), atomically."""
    from ..io import atomic_write

    with atomic_write(os.path.join(out_dir, "results.json"), "w") as fh:
        json.dump(results, fh, indent=2)
    buf = io.StringIO()
    writer = csv.writer(buf)
    freqs = results["mtf_frequencies_lp_per_mm"] or []
    # the noise level of every row (empty: noise-free projections), so pooled CSVs stay apart
    noise = results.get("noise") or {}
    noise_cells = [repr(noise["i0"]) if noise else "", repr(noise["electronic_sigma"]) if noise else ""]
    header = ["case", "seed", "noise_i0", "noise_electronic_sigma"]
    header += [f"{ref}_{k}" for ref in ("vs_gold", "vs_phantom") for k in METRIC_NAMES]
    header += [f"mtf_{f:g}" for f in freqs]
    writer.writerow(header)
    for r in records:
        row = [r["case"], r["seed"]] + noise_cells
        row += [repr(r[ref][k]) for ref in ("vs_gold", "vs_phantom") for k in METRIC_NAMES]
        row += [repr(v) for v in r.get("mtf", [])]
        writer.writerow(row)
    with atomic_write(os.path.join(out_dir, "results.csv"), "w") as fh:
        fh.write(buf.getvalue())

