"""``cbct backproject CONFIG``: FDK reconstruction from a back-projector config file.

The config file has the keys of the dissertation appendix (see :mod:`cbct.config`); the
appendix example runs as written.  Everything is checked before any output is created: the
config keys and values, the angles or pose file, the projections file size (from ``os.stat``),
the output folder and that the output is not one of the inputs.

The projections are read a chunk of views at a time and the volume is written slab by slab
(:func:`cbct.fdk` with ``memory=`` and ``out=``); ``--memory SIZE`` bounds the memory used on the device
and on the host, streaming as many z-slabs and view chunks as needed (the result is the same).
The volume is written atomically (temporary file, then rename): an error, Ctrl-C or a kill
leaves any previous output in place.  Projections holding NaN or Inf stop the run with the
file and the first bad view named, unless ``--nan-policy zero`` replaces them with 0.
"""

from __future__ import annotations

import json
import os

from ._common import (add_common, add_memory, check_compress, choose_device, describe_output, memory_budget,
                      provenance, run_with_option_names, say)

HELP = ("FDK reconstruction from a back-projector config file (dissertation appendix format); "
        "'algorithm: sirt', 'cgls' or 'fista-tv' in the config reconstructs iteratively")


def add_arguments(parser) -> None:
    parser.add_argument("config", help="config file ('key: value' lines, the appendix's keys)")
    add_common(parser)
    add_memory(parser)
    parser.add_argument("--cluster", metavar="SPEC",
                        help="reconstruct z-slabs on a Dask cluster: local:N or tcp://HOST:PORT (FDK only, HDF5 output: "
                             "one file per slab in OUTPUT.slabs/ and a virtual dataset over them; the workers must "
                             "see the projections file at its path)")
    parser.add_argument("--slab-planes", type=int, metavar="N",
                        help="--cluster: z-planes per slab task (default: two slabs per worker, at most 256 planes)")
    parser.add_argument("--nan-policy", choices=("error", "zero"), default="error",
                        help="projections holding NaN or Inf: stop with an error naming the first bad view "
                             "(error, default) or replace those values with 0 (zero)")


def run(args) -> int:
    # the streaming planner names its budget "memory:"; the user typed --memory
    return run_with_option_names(_run, args, {"memory": "--memory"})


def _run(args) -> int:
    from cbct import io
    from cbct.config import check_backproject_files, load_config
    from cbct.progress import ProgressBar
    from cbct import fdk
    from cbct.preprocess import config_preprocessor
    from cbct.streaming import NonFiniteProjectionsError, check_fdk, format_bytes

    budget = memory_budget(args)
    cfg = load_config(args.config)
    notes = check_backproject_files(cfg)
    pre = config_preprocessor(cfg)  # counts -> line integrals, bad pixels, crop, binning (or None)
    geometry = cfg.geometry if pre is None else pre.geometry(cfg.geometry)
    device = choose_device(args, cfg)
    check_compress(args, cfg.output_path, cfg.where("output file"))
    if args.slab_planes is not None and args.cluster is None:
        raise ValueError("--slab-planes: only used with --cluster")
    if args.cluster is not None:
        return _run_cluster(args, cfg, notes, device, budget, pre)
    if cfg.algorithm != "fdk":
        return _run_iterative(args, cfg, notes, device, budget, pre, geometry)
    check_fdk(geometry, cfg.grid, memory_bytes=budget, device=device)  # geometry and budget, before any output
    io.check_output_space(cfg.output_path, cfg.grid.shape, args.compress)  # and the disk
    say(args, f"cbct backproject: {cfg.summary()}; device {device}"
              + (f"; memory budget {format_bytes(budget)}" if budget is not None else ""))
    for note in cfg.notes + notes:
        say(args, f"cbct backproject: note: {note}")

    shape = (cfg.n_projections, *cfg.detector_shape)
    attrs = _provenance(args, cfg, device)
    try:
        with _open_reader(cfg, shape, pre) as reader, \
                io.volume_writer(cfg.output_path, cfg.grid, compression=args.compress, attrs=attrs) as writer, \
                ProgressBar("cbct backproject", enabled=not args.quiet) as bar:
            result = fdk(reader, geometry, cfg.grid, memory=budget, out=writer, filter=cfg.filter, device=device,
                         progress=bar, nan_policy=args.nan_policy,
                         spill_dir=os.path.dirname(cfg.output_path) if budget is not None else None)
    except NonFiniteProjectionsError as exc:  # the fix, in the CLI's words
        raise NonFiniteProjectionsError(exc.source, exc.view, "use --nan-policy zero to replace them with 0") from None
    if result.non_finite_replaced:
        say(args, f"cbct backproject: note: replaced {result.non_finite_replaced} NaN/Inf projection values with 0")
    _say_preprocessing(args, pre)
    if budget is not None:
        plan = result.plan
        say(args, f"cbct backproject: streamed {len(plan.slabs)} slab(s) of up to {plan.slab_planes} planes, "
                  f"views in chunks of {plan.backprojection_chunk}, filtered views "
                  f"{'spilled to disk' if plan.store == 'disk' else 'kept in memory'}; peak "
                  f"{format_bytes(result.peak_host_bytes)} host"
                  + ("" if device == "cpu" else f", {format_bytes(result.peak_device_bytes)} device"))
    say(args, "cbct backproject: " + describe_output(cfg.output_path, cfg.grid.shape))
    return 0


def _provenance(args, cfg, device) -> dict:
    """What every output of ``cbct backproject`` records: the command, its arguments, the config
    (file name and text), the geometry as understood, the device and the versions."""
    return provenance("backproject", args, cfg.text, device=device) | {"config_file": cfg.path or "",
                                                                        "geometry": cfg.geometry_summary()}


def _open_reader(cfg, shape, pre):
    """The projections as line integrals: any scanner source (image folder or glob, DXchange,
    BigTIFF, the package's formats), converted from counts block by block when ``pre`` is set."""
    from cbct.preprocess import preprocessed_reader
    from cbct.scanner_files import open_scan_reader

    reader = open_scan_reader(cfg.projections_path, shape)
    return reader if pre is None else preprocessed_reader(reader, pre)


def _say_preprocessing(args, pre) -> None:
    if pre is None:
        return
    parts = []
    if pre.counts:
        parts.append("counts converted to line integrals -log((I - dark) / "
                     + ("(flat - dark))" if pre.flat is not None else "I0 of the air region)"))
        parts.append(f"{pre.n_clipped} non-positive I - dark value(s) clipped to {pre.clip_counts:g}")
    if pre.bad is not None:
        parts.append(f"{int(pre.bad.sum())} bad pixel(s) interpolated")
    if pre.crop is not None or pre.binning is not None:
        parts.append(f"detector {pre.detector_shape[1]} x {pre.detector_shape[0]} -> {pre.output_shape[1]} x "
                     f"{pre.output_shape[0]} (x by y)")
    say(args, "cbct backproject: preprocessing: " + "; ".join(parts))


def _run_cluster(args, cfg, notes, device, budget, pre) -> int:
    """``--cluster``: FDK z-slab by z-slab on a Dask cluster (:func:`cbct.distributed.fdk_on_cluster`)."""
    from cbct.distributed import _check_output, cluster_client, fdk_on_cluster, parse_cluster
    from cbct.progress import ProgressBar

    parse_cluster(args.cluster)
    if cfg.algorithm != "fdk":
        raise ValueError(f"--cluster: only 'algorithm: fdk' runs on a cluster, the config asks for {cfg.algorithm!r}")
    if pre is not None:
        raise ValueError("--cluster: the config's preprocessing (counts, bad pixels, crop, binning) does not run on a "
                         "cluster yet; convert the projections to line integrals first (cbct backproject without "
                         "--cluster runs it)")
    if budget is not None:
        raise ValueError("--memory: not used with --cluster (each worker holds one slab and its detector rows; "
                         "set their size with --slab-planes)")
    if args.slab_planes is not None and args.slab_planes < 1:
        raise ValueError(f"--slab-planes: expected a positive integer, got {args.slab_planes}")
    _check_output(cfg.output_path, cfg.where("output file"))
    say(args, f"cbct backproject: {cfg.summary()}; device {device} on each worker")
    for note in cfg.notes + notes:
        say(args, f"cbct backproject: note: {note}")
    attrs = _provenance(args, cfg, device)
    with cluster_client(args.cluster, device=device, log=lambda line: say(args, f"cbct backproject: {line}")) as client, \
            ProgressBar("cbct backproject (slabs)", enabled=not args.quiet) as bar:
        info = fdk_on_cluster(client, cfg.projections_path, cfg.geometry, cfg.grid, cfg.output_path,
                              slab_planes=args.slab_planes, filter=cfg.filter, device=device,
                              compression="gzip" if args.compress else None, attrs=attrs, nan_policy=args.nan_policy,
                              nan_hint="use --nan-policy zero to replace them with 0", progress=bar)
    if info["non_finite_replaced"]:
        say(args, f"cbct backproject: note: replaced {info['non_finite_replaced']} NaN/Inf projection values with 0")
    say(args, f"cbct backproject: {len(info['slabs'])} slab(s) written to {info['slab_folder']}")
    say(args, "cbct backproject: " + describe_output(cfg.output_path, cfg.grid.shape) + ", a virtual dataset over the slabs")
    return 0


def _iterative_bytes(cfg) -> int:
    """Memory the iterative algorithms hold (bytes, on the host and again on a GPU), float32:
    SIRT / CGLS the projections, two more stacks (residual and weights or A p) and four volumes;
    FISTA-TV five stacks (b, its residual, A x, A x_prev and A y) and eleven volumes (x, x_prev,
    y, the gradient step, its gradient and the TV dual's two vec3 fields); ``projector: joseph``
    also its plane copies (at most one per axis)."""
    stack = 4 * cfg.n_projections * cfg.detector_shape[0] * cfg.detector_shape[1]
    copies = 0
    if cfg.projector == "joseph":
        from cbct.projectors import _plane_copy_bytes

        copies = _plane_copy_bytes(cfg.grid, (0, 1, 2))[0]
    stacks, volumes = (5, 11) if cfg.algorithm == "fista-tv" else (3, 4)
    return stacks * stack + volumes * 4 * cfg.grid.n_voxels + copies


def _run_iterative(args, cfg, notes, device, budget, pre, geometry) -> int:
    """``algorithm: sirt`` / ``cgls`` / ``fista-tv``: the whole stack in memory, the volume
    written at the end."""
    import numpy as np

    from cbct import io
    from cbct.iterative import cgls, fista_tv, sirt
    from cbct.operator import Projector
    from cbct.progress import ProgressBar
    from cbct.streaming import _apply_nan_policy, format_bytes

    need = _iterative_bytes(cfg)
    if budget is not None and need > budget:
        raise ValueError(f"--memory: {format_bytes(budget)} is too small: {cfg.algorithm.upper()} keeps the whole "
                         f"projection stack and its work arrays in memory ({format_bytes(need)}); give at least that, "
                         "or use 'algorithm: fdk', which streams")
    from cbct.limits import check_host_memory

    check_host_memory(f"{cfg.path or 'config'}: the projections and work arrays of {cfg.algorithm.upper()} on "
                      f"{cfg.n_projections} views and a {' x '.join(map(str, cfg.grid.shape[::-1]))} volume", need,
                      "use fewer views or a smaller volume, or 'algorithm: fdk', which streams under --memory")
    say(args, f"cbct backproject: {cfg.summary()}; device {device}")
    for note in cfg.notes + notes:
        say(args, f"cbct backproject: note: {note}")
    shape = (cfg.n_projections, *cfg.detector_shape)
    with _open_reader(cfg, shape, pre) as reader:
        projections = np.ascontiguousarray(reader.read(0, shape[0]), dtype=np.float32)
    _say_preprocessing(args, pre)
    replaced = _apply_nan_policy(projections, 0, args.nan_policy, cfg.projections_path,
                                 "use --nan-policy zero to replace them with 0")
    if replaced:
        say(args, f"cbct backproject: note: replaced {replaced} NaN/Inf projection values with 0")
    attrs = _provenance(args, cfg, device)
    A = Projector(geometry, cfg.grid, method=cfg.projector, device=device)
    with ProgressBar(f"cbct backproject ({cfg.algorithm})", enabled=not args.quiet) as bar:
        if cfg.algorithm == "sirt":
            volume, residuals = sirt(A, projections, iterations=cfg.iterations, lower=0.0 if cfg.nonnegative else None,
                                     subsets=cfg.subsets, progress=bar)
        elif cfg.algorithm == "fista-tv":
            volume, residuals = fista_tv(A, projections, tv_weight=cfg.tv_weight, iterations=cfg.iterations,
                                         lower=0.0 if cfg.nonnegative else None, progress=bar)
        else:
            volume, residuals = cgls(A, projections, iterations=cfg.iterations, progress=bar)
    attrs["residual_norms"] = json.dumps([float(r) for r in residuals])  # ||b - A x_k||, k = 0 .. iterations
    io.write_volume(cfg.output_path, volume, cfg.grid, compression=args.compress, attrs=attrs)
    say(args, f"cbct backproject: {cfg.algorithm.upper()} residual ||b - Ax|| {residuals[0]:.4g} -> {residuals[-1]:.4g} "
              f"after {len(residuals) - 1} iterations")
    say(args, "cbct backproject: " + describe_output(cfg.output_path, cfg.grid.shape))
    return 0
