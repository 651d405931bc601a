"""The study's run loop: the gold standard, every case x seed, resume from ``partial/``."""

from __future__ import annotations

import json
import os
import time
from typing import Callable

import numpy as np

from .config import METRIC_NAMES, StudyConfig, config_fingerprint

__all__ = ["run_study", "StudyScan", "study_tasks"]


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


def _metrics(f, f0, mask_slice, mask, what: str = "the reconstruction") -> dict:
    from .. import metrics as m

    try:
        return {
            "r": m.correlation(f, f0, mask=mask_slice),
            "rms_eq53": m.rms_error_eq53(f, f0, mask=mask),
            "rms": m.rms_error(f, f0, mask=mask),
            "relative_error_percent": m.relative_error_percent(f, f0, mask=mask),
        }
    except ValueError as exc:  # "f: is constant ...": say which reconstruction and what to change
        raise ValueError(f"{what}: {exc} (too few views or voxels for the metrics; use more --views or a "
                         "larger --size)") from None


# -- the study ----------------------------------------------------------------------------------

class StudyScan:
    """Everything one case x seed needs, built from the configuration alone, so that any process
    (this one, or a Dask worker: :mod:`cbct.distributed`) rebuilds the same scan and draws the
    same errors for a task: the nominal scan and grid, the phantom and its voxels, the
    field-of-view mask, the sine phantom's MTF scan, and the error-free projections the noise is
    drawn on (kept once made).  :meth:`gold` gives the arrays of ``partial/gold.npz``,
    :meth:`case` those of one task's ``partial/`` file."""

    def __init__(self, config: StudyConfig, device: str):
        from .. import metrics as m
        from .scan import mtf_scan, nominal_scan, study_phantom

        self.config, self.device = config, device
        self.nominal, self.grid = nominal_scan(config)
        grid = self.grid
        self.phantom, self.phantom_volume = study_phantom(config, grid, device)
        self.mask = m.fov_mask(grid, self.nominal, margin_px=1.0)
        self.centre = grid.nz // 2
        self.mask_slice = self.mask[self.centre]
        if not self.mask_slice.any():
            raise ValueError("detector: the field of view misses the centre slice; enlarge the detector")
        self.recon_kwargs = dict(filter=config.filter, cutoff=config.cutoff, device=device)
        self.sine = None
        if config.mtf:
            self.sine, self.slab, self.slab_offset, self.mtf_geometry = mtf_scan(config, self.nominal)
        self.noisy = config.noise_i0 is not None
        self.nominal_projections = {}  # scan -> the error-free projections the noise is drawn on (noisy runs)

    def project(self, geometry, stage):
        from .. import forward_project

        config, grid = self.config, self.grid
        if self.phantom is not None and config.projector == "analytic":
            from .scan import band_limit

            # exact line integrals of the sharp phantom, band-limited on the detector like the voxel reference
            return band_limit(self.phantom.line_integrals(geometry, device=self.device, progress=stage), geometry,
                              config.phantom_blur_mm)
        steps = config.ray_steps or 2 * max(grid.shape)
        return forward_project(self.phantom_volume, geometry, grid, method="raymarch", n_steps=steps,
                               device=self.device, progress=stage)

    def nominal_of(self, scan):
        if scan not in self.nominal_projections:
            self.nominal_projections[scan] = (self.project(self.nominal, None) if scan == "scan"
                                              else self.sine.line_integrals(self.mtf_geometry, device=self.device))
        return self.nominal_projections[scan]

    def mtf_of(self, actual_mtf_geometry, stage, noise_seed_of=None, recon_geometry=None):
        from .. import fdk
        from .. import metrics as m
        from .noise import study_noise

        sine, slab, (z0, y0) = self.sine, self.slab, self.slab_offset
        projections = sine.line_integrals(actual_mtf_geometry, device=self.device, progress=stage)
        if noise_seed_of is not None:
            projections += study_noise(self.nominal_of("mtf"), self.config, noise_seed_of, "mtf")
        rec = fdk(projections, self.mtf_geometry if recon_geometry is None else recon_geometry, slab, **self.recon_kwargs)
        full = np.zeros(sine.grid.shape, dtype=np.float32)
        full[z0 : z0 + slab.nz, y0 : y0 + slab.ny, :] = rec
        return m.mtf(full, sine.layout, reference=sine.volume, half_band=self.config.mtf_half_band), rec

    def gold(self, stage=None) -> dict:
        """The error-free reconstruction (and the sine phantom's, with its MTF): gold.npz's arrays."""
        from .. import fdk

        gold_projections = self.project(self.nominal, stage)
        if self.noisy:
            self.nominal_projections["scan"] = gold_projections
        gold = {"volume": fdk(gold_projections, self.nominal, self.grid, **self.recon_kwargs)}
        if self.sine is not None:
            gold_mtf, gold_mtf_slab = self.mtf_of(self.mtf_geometry, None)
            gold["mtf"] = gold_mtf.mtf
            gold["mtf_slab"] = gold_mtf_slab
        return gold

    def case(self, case, seed: int, gold_volume, stage=None) -> dict:
        """One case x seed: the arrays of its ``partial/`` file (record, centre slice, profile row)."""
        from .. import fdk
        from ..device import seconds_since
        from .errors import actual_geometry
        from .noise import study_noise
        from .scan import profile_row_offset

        grid, centre = self.grid, self.centre
        t0 = time.perf_counter()
        actual, info = actual_geometry(case, self.nominal, seed)
        projections = self.project(actual, stage)
        if not np.all(np.isfinite(projections)):
            raise RuntimeError(f"case {case.number}, seed {seed}: projections contain non-finite values")
        if self.noisy:
            projections += study_noise(self.nominal_of("scan"), self.config, seed)
        # the poses the reconstruction uses: nominal, or as a marker calibration / refinement finds them
        from ..pose_correction import corrected_geometry, transfer_poses
        from .noise import noise_seed

        recon_geometry, correction = corrected_geometry(case.correction, projections, self.nominal, actual, grid,
                                                        seed=noise_seed(seed, "markers"), device=self.device)
        volume = fdk(projections, recon_geometry, grid, **self.recon_kwargs)
        record = {
            "case": case.number, "seed": seed,
            "vs_gold": _metrics(volume, gold_volume, self.mask_slice, self.mask,
                                f"case {case.number}, seed {seed} vs the gold standard"),
            "vs_phantom": _metrics(volume, self.phantom_volume, self.mask_slice, self.mask,
                                   f"case {case.number}, seed {seed} vs the phantom"),
            "errors": info,
        }
        if case.correction != "none":
            # the best any correction can do: the actual poses known exactly (FDK of a perturbed
            # trajectory still differs from the gold standard's circle at sharp edges)
            known = fdk(projections, actual, grid, **self.recon_kwargs)
            correction["known_poses_relative_error_percent"] = _metrics(known, gold_volume, self.mask_slice,
                                                                        self.mask)["relative_error_percent"]
            record["correction"] = correction
        if self.sine is not None:
            mtf_actual, _ = actual_geometry(case, self.mtf_geometry, seed)
            # the MTF scan has the same poses on a cropped detector: the same corrections carry over
            mtf_recon = None if case.correction == "none" else transfer_poses(recon_geometry, self.mtf_geometry,
                                                                               self.nominal)
            result, _ = self.mtf_of(mtf_actual, None, seed if self.noisy else None, recon_geometry=mtf_recon)
            record["mtf"] = [float(v) for v in result.mtf]
            record["mtf_raw"] = [float(v) for v in result.raw]
        record["seconds"] = seconds_since(t0)  # compute time: a first run's kernel compilation excluded
        return {"record": np.array(json.dumps(record)), "centre": volume[centre],
                "profile_row": volume[centre, grid.ny // 2 + profile_row_offset(grid, self.config.phantom)]}


def study_tasks(config: StudyConfig) -> list:
    """The study's (case, seed) tasks in report order.  An error-free case is the gold standard
    itself, once; with noise it is the noise floor, per seed."""
    seeds = [config.seed + k for k in range(config.seeds)]
    noisy = config.noise_i0 is not None
    return [(c, s) for c in config.selected_cases() for s in (seeds if noisy or not c.error_free else seeds[:1])]


def run_study(config: StudyConfig, out_dir: str, *, resume: bool = False, progress=None,
              log: Callable[[str], None] | None = None, client=None) -> dict:
    """Run the study and write its outputs under ``out_dir``; returns the ``results.json`` dict.

    ``progress(done, total)`` gets the overall progress; ``log(line)`` gets a line per finished
    case x seed.  With ``resume=True``, case x seed results already in ``out_dir/partial`` (from
    an interrupted run with the same configuration, serial or on a cluster) are reused.
    ``client``: a ``dask.distributed.Client``; the gold standard and every case x seed still to
    do then run as tasks on its workers (:func:`cbct.distributed.run_study_tasks`), each task's
    result written to ``partial/`` here as it arrives; the results equal a serial run's.
    """
    from ..device import resolve_device, seconds_since
    from ..io import remove_leftover_temporaries
    from .figures import write_figures
    from .report import report_markdown
    from .results import summarise, write_results
    from .scan import check_memory

    check_memory(config)  # before anything is allocated or written

    try:
        device = resolve_device(config.device)
    except ValueError:
        if client is None:
            raise
        device = "cpu"  # a client without the workers' GPU builds its phantom and mask on the CPU
    log = log or (lambda line: None)
    out_dir = os.path.abspath(out_dir)
    partial_dir = os.path.join(out_dir, "partial")
    os.makedirs(partial_dir, exist_ok=True)
    remove_leftover_temporaries(partial_dir, ".npz")  # what a killed run's partial writes left
    fingerprint = config_fingerprint(config)

    cases = config.selected_cases()
    robot_cases = [c.number for c in cases if c.kind == "robot"]
    if robot_cases and config.trajectory != "arc":
        raise ValueError(f"case {robot_cases[0]}: robot-derived errors need views the robots can reach; the full circle "
                         "takes the source over the table, so use trajectory = 'arc' (a short scan)")
    seeds = [config.seed + k for k in range(config.seeds)]
    tasks = study_tasks(config)
    started = time.perf_counter()
    from .scan import nominal_scan

    grid = nominal_scan(config)[1]
    mtf = bool(config.mtf)

    gold_path = os.path.join(partial_dir, "gold.npz")
    gold = _load_npz(gold_path, fingerprint, lambda a: _check_gold(a, grid, mtf)) if resume else None
    saved_of = {}
    if resume:
        for case, seed in tasks:
            path = os.path.join(partial_dir, f"case{case.number}_seed{seed}.npz")
            saved = _load_npz(path, fingerprint, lambda a: _check_case(a, grid, mtf, case.number, seed))
            if saved is not None:
                saved_of[case.number, seed] = saved

    def log_record(case, seed):
        g = json.loads(str(saved_of[case.number, seed]["record"]))["vs_gold"]
        log(f"case {case.number} seed {seed}: r={g['r']:.6f} RMSe(eq5.3)={g['rms_eq53']:.3g} "
            f"RMS={g['rms']:.4g} e={g['relative_error_percent']:.3f}%")

    def finished(case, seed, saved):
        _save_npz(os.path.join(partial_dir, f"case{case.number}_seed{seed}.npz"), fingerprint, saved)
        saved_of[case.number, seed] = saved

    pending = [(c, s) for c, s in tasks if (c.number, s) not in saved_of]
    if client is not None:
        # -- on a Dask cluster: the gold standard and the pending tasks run on the workers ----------
        from ..distributed import run_study_tasks  # (it does not import this module: StudyScan is passed)

        for case, seed in tasks:
            if (case.number, seed) in saved_of:
                log_record(case, seed)

        def gold_finished(computed):
            _save_npz(gold_path, fingerprint, computed)

        def task_finished(case, seed, saved):
            finished(case, seed, saved)
            log_record(case, seed)

        # the outputs need the phantom and mask here too: built while the workers compute
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(1) as pool:
            scan_here = pool.submit(StudyScan, config, device)
            gold = run_study_tasks(client, config, fingerprint, StudyScan, pending, gold, gold_finished, task_finished,
                                   progress=progress, n_total=len(tasks) + 1, n_done=len(tasks) - len(pending))
            scan = scan_here.result()
    else:
        # -- serial: here, in task order --------------------------------------------------------------
        scan = StudyScan(config, device)
        tracker = _Progress(progress, len(tasks) + 1)
        if gold is None:
            gold = scan.gold(tracker.stage)
            _save_npz(gold_path, fingerprint, gold)
        tracker.next()
        for case, seed in tasks:
            if (case.number, seed) not in saved_of:
                finished(case, seed, scan.case(case, seed, gold["volume"], tracker.stage))
            log_record(case, seed)
            tracker.next()
    gold_volume = gold["volume"]

    records = []
    centre_slices = {}
    for case, seed in tasks:
        saved = saved_of[case.number, seed]
        records.append(json.loads(str(saved["record"])))
        if seed == seeds[0]:
            centre_slices[case.number] = np.asarray(saved["centre"])

    results = summarise(config, cases, records, gold, grid, scan.nominal, device, seconds_since(started))
    if client is not None:
        workers = client.scheduler_info().get("workers", {})
        results["cluster"] = {"scheduler": client.scheduler.address, "workers": len(workers),
                              "note": "cases ran as Dask tasks on the workers; device above is the client's"}
    write_results(out_dir, results, records)
    figures = write_figures(out_dir, results, centre_slices, gold_volume, scan.phantom_volume, grid)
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
