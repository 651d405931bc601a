"""The study's run loop: the gold standard, every case x seed, resume from ``partial/``."""

from __future__ import annotations

import json
import os
import time
from typing import Callable

import numpy as np

from .config import METRIC_NAMES, StudyConfig, config_fingerprint

__all__ = ["run_study"]


class _Progress:
    """Maps per-task progress onto one overall bar (tasks x fractions)."""

    def __init__(self, bar, n_tasks: int):
        self.bar, self.n_tasks, self.task = bar, max(1, n_tasks), 0
        self.scale = 1000

    def stage(self, done, total):
        if self.bar is not None and total:
            self.bar(int(self.scale * (self.task + min(1.0, done / total)) / self.n_tasks), self.scale)

    def next(self):
        self.task = min(self.task + 1, self.n_tasks)
        if self.bar is not None:
            self.bar(int(self.scale * self.task / self.n_tasks), self.scale)


def _metrics(f, f0, mask_slice, mask) -> dict:
    from .. import metrics as m

    return {
        "r": m.correlation(f, f0, mask=mask_slice),
        "rms_eq53": m.rms_error_eq53(f, f0, mask=mask),
        "rms": m.rms_error(f, f0, mask=mask),
        "relative_error_percent": m.relative_error_percent(f, f0, mask=mask),
    }


# -- the study ----------------------------------------------------------------------------------

def run_study(config: StudyConfig, out_dir: str, *, resume: bool = False, progress=None,
              log: Callable[[str], None] | None = None) -> dict:
    """Run the study and write its outputs under ``out_dir``; returns the ``results.json`` dict.

    ``progress(done, total)`` gets the overall progress; ``log(line)`` gets a line per finished
    case x seed.  With ``resume=True``, case x seed results already in ``out_dir/partial`` (from
    an interrupted run with the same configuration) are reused.
    """
    from .. import fdk, forward_project
    from .. import metrics as m
    from ..device import resolve_device, seconds_since
    from ..io import remove_leftover_temporaries
    from .errors import actual_geometry
    from .figures import write_figures
    from .noise import study_noise
    from .report import report_markdown
    from .results import summarise, write_results
    from .scan import check_memory, mtf_scan, nominal_scan, profile_row_offset, study_phantom

    check_memory(config)  # before anything is allocated or written

    device = resolve_device(config.device)
    log = log or (lambda line: None)
    out_dir = os.path.abspath(out_dir)
    partial_dir = os.path.join(out_dir, "partial")
    os.makedirs(partial_dir, exist_ok=True)
    remove_leftover_temporaries(partial_dir, ".npz")  # what a killed run's partial writes left
    fingerprint = config_fingerprint(config)

    nominal, grid = nominal_scan(config)
    cases = config.selected_cases()
    robot_cases = [c.number for c in cases if c.kind == "robot"]
    if robot_cases and config.trajectory != "arc":
        raise ValueError(f"case {robot_cases[0]}: robot-derived errors need views the robots can reach; the full circle "
                         "takes the source over the table, so use trajectory = 'arc' (a short scan)")
    seeds = [config.seed + k for k in range(config.seeds)]
    noisy = config.noise_i0 is not None
    # an error-free case is the gold standard itself, once; with noise it is the noise floor, per seed
    tasks = [(c, s) for c in cases for s in (seeds if noisy or not c.error_free else seeds[:1])]
    tracker = _Progress(progress, len(tasks) + 1)
    started = time.perf_counter()

    # the phantom and the gold standard (error-free reconstruction)
    phantom, phantom_volume = study_phantom(config, grid, device)
    mask = m.fov_mask(grid, nominal, margin_px=1.0)
    centre = grid.nz // 2
    mask_slice = mask[centre]
    if not mask_slice.any():
        raise ValueError("detector: the field of view misses the centre slice; enlarge the detector")
    recon_kwargs = dict(filter=config.filter, cutoff=config.cutoff, device=device)

    def project(geometry, stage):
        if phantom is not None and config.projector == "analytic":
            return phantom.line_integrals(geometry, device=device, progress=stage)
        steps = config.ray_steps or 2 * max(grid.shape)
        return forward_project(phantom_volume, geometry, grid, method="raymarch", n_steps=steps,
                               device=device, progress=stage)

    sine = None
    if config.mtf:
        sine, slab, (z0, y0), mtf_geometry = mtf_scan(config, nominal)

    nominal_projections = {}  # scan -> the error-free projections the noise is drawn on (noisy runs)

    def nominal_of(scan):
        if scan not in nominal_projections:
            nominal_projections[scan] = (project(nominal, None) if scan == "scan"
                                         else sine.line_integrals(mtf_geometry, device=device))
        return nominal_projections[scan]

    def mtf_of(actual_mtf_geometry, stage, noise_seed_of=None):
        projections = sine.line_integrals(actual_mtf_geometry, device=device, progress=stage)
        if noise_seed_of is not None:
            projections += study_noise(nominal_of("mtf"), config, noise_seed_of, "mtf")
        rec = fdk(projections, mtf_geometry, slab, **recon_kwargs)
        full = np.zeros(sine.grid.shape, dtype=np.float32)
        full[z0 : z0 + slab.nz, y0 : y0 + slab.ny, :] = rec
        return m.mtf(full, sine.layout, reference=sine.volume, half_band=config.mtf_half_band), rec

    gold_path = os.path.join(partial_dir, "gold.npz")
    gold = _load_npz(gold_path, fingerprint, lambda a: _check_gold(a, grid, sine is not None)) if resume else None
    if gold is None:
        gold_projections = project(nominal, tracker.stage)
        if noisy:
            nominal_projections["scan"] = gold_projections
        gold_volume = fdk(gold_projections, nominal, grid, **recon_kwargs)
        gold = {"volume": gold_volume}
        if sine is not None:
            gold_mtf, gold_mtf_slab = mtf_of(mtf_geometry, None)
            gold["mtf"] = gold_mtf.mtf
            gold["mtf_slab"] = gold_mtf_slab
        _save_npz(gold_path, fingerprint, gold)
    gold_volume = gold["volume"]
    tracker.next()

    records = []
    centre_slices = {}
    for case, seed in tasks:
        key = f"case{case.number}_seed{seed}"
        path = os.path.join(partial_dir, key + ".npz")
        saved = _load_npz(path, fingerprint, lambda a: _check_case(a, grid, sine is not None, case.number, seed)) if resume else None
        if saved is None:
            t0 = time.perf_counter()
            actual, info = actual_geometry(case, nominal, seed)
            projections = project(actual, tracker.stage)
            if not np.all(np.isfinite(projections)):
                raise RuntimeError(f"case {case.number}, seed {seed}: projections contain non-finite values")
            if noisy:
                projections += study_noise(nominal_of("scan"), config, seed)
            volume = fdk(projections, nominal, grid, **recon_kwargs)
            record = {
                "case": case.number, "seed": seed,
                "vs_gold": _metrics(volume, gold_volume, mask_slice, mask),
                "vs_phantom": _metrics(volume, phantom_volume, mask_slice, mask),
                "errors": info,
            }
            if sine is not None:
                mtf_actual, _ = actual_geometry(case, mtf_geometry, seed)
                result, _ = mtf_of(mtf_actual, None, seed if noisy else None)
                record["mtf"] = [float(v) for v in result.mtf]
                record["mtf_raw"] = [float(v) for v in result.raw]
            record["seconds"] = seconds_since(t0)  # compute time: a first run's kernel compilation excluded
            saved = {"record": np.array(json.dumps(record)), "centre": volume[centre],
                     "profile_row": volume[centre, grid.ny // 2 + profile_row_offset(grid)]}
            _save_npz(path, fingerprint, saved)
        record = json.loads(str(saved["record"]))
        records.append(record)
        if seed == seeds[0]:
            centre_slices[case.number] = np.asarray(saved["centre"])
        g = record["vs_gold"]
        log(f"case {case.number} seed {seed}: r={g['r']:.6f} RMSe(eq5.3)={g['rms_eq53']:.3g} "
            f"RMS={g['rms']:.4g} e={g['relative_error_percent']:.3f}%")
        tracker.next()

    results = summarise(config, cases, records, gold, grid, nominal, device, seconds_since(started))
    write_results(out_dir, results, records)
    figures = write_figures(out_dir, results, centre_slices, gold_volume, phantom_volume, grid)
    from ..io import atomic_write

    with atomic_write(os.path.join(out_dir, "report.md"), "w") as fh:
        fh.write(report_markdown(results, figures))
    return results


def _save_npz(path: str, fingerprint: str, arrays: dict) -> None:
    from ..io import atomic_write

    with atomic_write(path, "wb") as fh:
        np.savez(fh, fingerprint=np.array(fingerprint), **arrays)


def _load_npz(path: str, fingerprint: str, check: Callable[[dict], None] | None = None):
    """The arrays of a partial result saved by :func:`_save_npz` for this configuration, or
    None when there is none to reuse: absent, of another configuration, or damaged in any way
    (empty, truncated, bit-flipped, not an npz, or missing what ``check(arrays)`` -- which
    raises on a bad entry -- looks for).  A damaged partial file is recomputed and replaced."""
    if not os.path.exists(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            if "fingerprint" not in data.files or str(data["fingerprint"]) != fingerprint:
                return None
            arrays = {k: data[k] for k in data.files}
        if check is not None:
            check(arrays)
        return arrays
    except Exception:  # noqa: BLE001 - zipfile.BadZipFile, EOFError, zlib.error, KeyError, ...: all mean damaged
        return None


def _check_gold(arrays: dict, grid, mtf: bool) -> None:
    if arrays["volume"].shape != grid.shape or arrays["volume"].dtype.kind != "f":
        raise ValueError("gold volume of the wrong shape")
    if mtf:
        arrays["mtf"], arrays["mtf_slab"]  # noqa: B018 - a KeyError marks the file damaged


def _check_case(arrays: dict, grid, mtf: bool, number: int, seed: int) -> None:
    record = json.loads(str(arrays["record"]))
    if record["case"] != number or record["seed"] != seed or not isinstance(record["errors"], dict):
        raise ValueError("another case's record")
    float(record["seconds"])
    for key in METRIC_NAMES:
        float(record["vs_gold"][key]), float(record["vs_phantom"][key])
    if mtf:
        record["mtf"], record["mtf_raw"]  # noqa: B018
    if arrays["centre"].shape != grid.shape[1:] or arrays["profile_row"].shape != (grid.nx,):
        raise ValueError("centre slice or profile of the wrong shape")
