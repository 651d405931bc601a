"""``cbct project CONFIG VOLUME``: forward-project a volume file with a config's geometry.

The geometry (angles or pose file, detector, distances) and the volume grid come from the
same back-projector config file ``cbct backproject`` reads, so ``cbct phantom`` ->
``cbct project`` -> ``cbct backproject`` with one config makes and reconstructs test data.
The projections go to ``--output`` or, by default, to the config's ``input file volume`` (the
file ``cbct backproject`` reads), in the format of the extension: raw float32 LE
``(n_views, nv, nu)``, HDF5 with the geometry, or a multi-page TIFF (one page per view).

A raw volume must have the config's ``volume size``^3 shape; an HDF5 or TIFF volume written by
this package carries its own grid, which is used (and reported) instead of the config's.

``--phantom shepp-logan|ball`` (instead of a volume file) writes the phantom's EXACT line
integrals (analytic chord lengths, no voxel model), centred on the config's grid and sized as
``cbct phantom`` would size it on that grid (``--fov``, ``--radius``, ``--density``,
``--original`` as there), so the voxelised phantom from ``cbct phantom --config`` is the truth
to compare a reconstruction with.

The volume is read slab by slab and the projections are written a chunk of views at a time
(:func:`cbct.forward_project` with ``memory=`` and ``out=``), atomically; ``--memory SIZE`` bounds the
memory used on the device and on the host (a volume that does not fit is swept in z-slabs;
the projections are the same).  ``--method joseph`` (:func:`cbct.forward_project`'s plane-sampled
trilinear sum) builds its plane copies of the whole volume (one per dominant axis in use, float32)
from slabs and keeps them, so ``--memory`` must hold the copies; a smaller budget is refused in
one line naming what it needs.  ``--sampler half`` halves the copies (float16 voxels).

``--noise-i0 PHOTONS`` adds transmission noise (:func:`cbct.noise.transmission_noise`: Poisson
counts of ``i0 * exp(-p)`` plus ``--electronic-sigma`` counts of Gaussian noise, then
``-log(max(counts, 1) / i0)``), seeded by ``--noise-seed`` (default 0) per view, so the noisy
file is the same for any ``--memory``.  The output's metadata records ``noise_i0``,
``noise_seed`` (also as ``seed``), ``noise_electronic_sigma`` and ``noise_min_counts``.
"""

from __future__ import annotations

import argparse
import math
import os

from ._common import (add_common, add_memory, analytic_phantom, check_compress, choose_device, describe_output,
                      memory_budget, provenance, run_with_option_names, say)

HELP = "forward-project a volume file with the geometry of a back-projector config file"


def _steps(text: str):
    """``--steps``: a positive integer, or ``voxel-centres``."""
    if text == "voxel-centres":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer or voxel-centres, got {text!r}") from None


def add_arguments(parser) -> None:
    parser.add_argument("config", help="back-projector config file (geometry, detector and volume grid)")
    parser.add_argument("volume", nargs="?", default=None,
                        help="volume file (.raw/.vol float32 LE (volume size)^3, .h5, .tif); or use --phantom")
    parser.add_argument("--phantom", choices=("shepp-logan", "ball"), default=None,
                        help="project this analytic phantom exactly instead of a volume file")
    parser.add_argument("--fov", type=float, default=None, help="--phantom shepp-logan: span of its unit cube, mm (default: grid width)")
    parser.add_argument("--original", action="store_true", help="--phantom shepp-logan: original low-contrast densities")
    parser.add_argument("--radius", type=float, default=None, help="--phantom ball: radius in mm (default: a third of the grid width)")
    parser.add_argument("--density", type=float, default=None, help="--phantom: multiply every density by this (default 1)")
    parser.add_argument("-o", "--output", default=None,
                        help="projections file (.raw/.vol, .h5, .tif); default: the config's 'input file volume'")
    parser.add_argument("--method", choices=("siddon", "raymarch", "joseph"), default="siddon",
                        help="exact intersection lengths (siddon, default), trilinear ray marching, or the same "
                             "trilinear sum on planes of each ray's dominant axis (joseph: plane copies of the volume in memory)")
    parser.add_argument("--steps", type=_steps, default=None, metavar="N",
                        help="samples per ray for --method raymarch, planes per axis for --method joseph "
                             "(default: the projector's); --method joseph also takes voxel-centres (one plane "
                             "per voxel centre, ASTRA's rule)")
    parser.add_argument("--step-mm", type=float, default=None, metavar="MM",
                        help="--method raymarch: longest step (mm) instead of --steps; each ray takes "
                             "ceil(chord / MM) steps over its chord through the volume")
    parser.add_argument("--sampler", choices=("exact", "half", "quads", "half-quads"), default=None,
                        help="--method joseph: float32 plane copies (exact, default), float16 ones (half: half the "
                             "memory, each voxel rounded to 2^-11), or quads of in-plane neighbours (4x the memory)")
    parser.add_argument("--noise-i0", type=float, default=None, metavar="PHOTONS",
                        help="add transmission noise: unattenuated photons per pixel (Poisson counts of i0*exp(-p), "
                             "then -log(max(counts, 1)/i0))")
    parser.add_argument("--noise-seed", type=int, default=None, metavar="N",
                        help="--noise-i0: random seed, an integer >= 0 (default 0; the same seed gives the same noise)")
    parser.add_argument("--electronic-sigma", type=float, default=None, metavar="COUNTS",
                        help="--noise-i0: standard deviation of additive Gaussian detector noise, in counts (default 0)")
    add_common(parser)
    add_memory(parser)


def _check_phantom_options(args) -> None:
    if args.phantom is None:
        used = [o for o, v in (("--fov", args.fov), ("--radius", args.radius)) if v is not None]
        used += ["--original"] if args.original else []
        used += ["--density"] if args.density is not None else []
        if used:
            raise ValueError(f"{used[0]}: only used with --phantom")
        if args.volume is None:
            raise ValueError("volume: give a volume file or --phantom shepp-logan|ball")
    elif args.volume is not None:
        raise ValueError(f"--phantom: give either a volume file ({args.volume}) or --phantom, not both")
    if args.phantom is not None and (args.method != "siddon" or args.steps is not None or args.step_mm is not None):
        raise ValueError("--method/--steps/--step-mm: not used with --phantom (its line integrals are exact)")


def _noise_options(args) -> dict | None:
    """The transmission-noise settings (None without ``--noise-i0``); errors name the option."""
    from cbct.noise import _scalar

    if args.noise_i0 is None:
        used = [o for o, v in (("--noise-seed", args.noise_seed), ("--electronic-sigma", args.electronic_sigma)) if v is not None]
        if used:
            raise ValueError(f"{used[0]}: only used with --noise-i0")
        return None
    i0 = _scalar("--noise-i0", args.noise_i0, positive=True)
    if i0 > 1e18:
        raise ValueError(f"--noise-i0: expected at most 1e18 photons per pixel, got {args.noise_i0:g}")
    sigma = 0.0 if args.electronic_sigma is None else _scalar("--electronic-sigma", args.electronic_sigma, positive=False)
    seed = 0 if args.noise_seed is None else args.noise_seed
    if seed < 0:
        raise ValueError(f"--noise-seed: expected an integer >= 0, got {seed}")
    return {"i0": i0, "seed": seed, "electronic_sigma": sigma}


def _noise_attrs(noise: dict) -> dict:
    """What the output's metadata records about the noise (besides ``seed``)."""
    from cbct.noise import DEFAULT_MIN_COUNTS

    return {
        "noise": "transmission: counts = Poisson(noise_i0 * exp(-p)) + Normal(0, noise_electronic_sigma^2), "
                 "stored -log(max(counts, noise_min_counts) / noise_i0); seeds per view from SeedSequence(noise_seed)",
        "noise_i0": noise["i0"],
        "noise_seed": noise["seed"],
        "noise_electronic_sigma": noise["electronic_sigma"],
        "noise_min_counts": DEFAULT_MIN_COUNTS,
    }


def _noisy(writer, noise: dict):
    """``out(view_start, chunk)`` that writes the chunk to ``writer`` with transmission noise,
    one view at a time (bounded memory; the noise does not depend on how views are chunked)."""
    from cbct.noise import transmission_noise

    def write(start, block):
        for k in range(block.shape[0]):
            writer.write(start + k, transmission_noise(block[k : k + 1], noise["i0"], seed=noise["seed"],
                                                       electronic_sigma=noise["electronic_sigma"], first_view=start + k))

    return write


def run(args) -> int:
    # the streaming planner names its budget "memory:", the projectors "n_steps:"; the user typed the options
    return run_with_option_names(_run, args, {"memory": "--memory", "n_steps": "--steps", "step_mm": "--step-mm"})


def _run(args) -> int:
    from cbct import io
    from cbct.config import check_output_path, load_config
    from cbct.progress import ProgressBar
    from cbct import forward_project
    from cbct.streaming import format_bytes, memory_errors, plan_forward

    _check_phantom_options(args)
    noise = _noise_options(args)
    budget = memory_budget(args)
    cfg = load_config(args.config)
    volume_path = None
    if args.volume is not None:
        volume_path = os.path.abspath(args.volume)
        if not os.path.isfile(volume_path):
            raise ValueError(
                f"volume {args.volume}: file does not exist" if not os.path.exists(volume_path) else f"volume {args.volume}: is not a file"
            )
        io.file_format(volume_path, "volume")
    output = os.path.abspath(args.output) if args.output else cfg.projections_path
    where = "--output" if args.output else cfg.where("input file volume")
    inputs = [p for p in cfg.input_paths if p != cfg.projections_path] + [volume_path]
    check_output_path(output, inputs, where)
    check_compress(args, output, where)
    if args.steps == "voxel-centres" and args.method != "joseph":
        raise ValueError("--steps: voxel-centres is a rule of --method joseph")
    if isinstance(args.steps, int) and args.steps <= 0:
        raise ValueError(f"--steps: expected a positive integer, got {args.steps}")
    if args.steps is not None and args.method not in ("raymarch", "joseph"):
        raise ValueError("--steps: only used with --method raymarch or joseph")
    if args.sampler is not None and args.method != "joseph":
        raise ValueError("--sampler: only used with --method joseph")
    if args.step_mm is not None:
        if not (math.isfinite(args.step_mm) and args.step_mm > 0):
            raise ValueError(f"--step-mm: expected a positive step length in mm, got {args.step_mm}")
        if args.method != "raymarch" or args.steps is not None:
            raise ValueError("--step-mm: only used with --method raymarch, and not with --steps")
    if volume_path is not None:  # steps the kernels can count, before any work
        from cbct.projectors import _ray_sampling

        _ray_sampling(args.method, args.steps, args.step_mm, cfg.grid)

    head = cfg.geometry_summary()
    for note in cfg.notes:
        say(args, f"cbct project: note: {note}")
    memory_note = f"; memory budget {format_bytes(budget)}" if budget is not None else ""
    geometry = cfg.geometry
    noise_note, seed, reserve = "", None, 0
    if noise is not None:
        from cbct.noise import NOISE_BYTES_PER_PIXEL

        noise_note = (f"; transmission noise i0 {noise['i0']:g} photons/pixel"
                      + (f", electronic sigma {noise['electronic_sigma']:g}" if noise["electronic_sigma"] else "")
                      + f", seed {noise['seed']}")
        seed = noise["seed"]
        # drawn one view at a time: the temporaries and the noisy view come out of the budget
        reserve = geometry.nv * geometry.nu * (NOISE_BYTES_PER_PIXEL + 4)
        if budget is not None and budget <= reserve:
            raise ValueError(f"--memory: {format_bytes(budget)} is too small: the noise of one view needs "
                             f"{format_bytes(reserve)} besides the projection")
    project_budget = None if budget is None else budget - reserve
    io.check_output_space(output, (geometry.n_views, *geometry.shape), args.compress)  # the disk, before any work
    if volume_path is None:
        phantom, what = analytic_phantom(args.phantom, cfg.grid, fov=args.fov, radius=args.radius,
                                         density=1.0 if args.density is None else args.density,
                                         original=args.original)
        device = choose_device(args, cfg)
        # views in chunks: each ray's integral is independent of the others
        view_bytes = geometry.nv * geometry.nu * 4
        chunk = max(1, min(geometry.n_views, (project_budget // (4 * view_bytes)) if budget else (1 << 26) // view_bytes))
        if budget is not None and project_budget < 4 * view_bytes:
            raise ValueError(f"--memory: {format_bytes(budget)} is too small: one view needs {format_bytes(4 * view_bytes + reserve)}")
        say(args, f"cbct project: {head}; exact line integrals of the {what}{noise_note}; device {device}{memory_note} -> "
                  f"{os.path.basename(output)}")
        attrs = provenance("project", args, cfg.text, device=device, seed=seed)
        if noise is not None:
            attrs.update(_noise_attrs(noise))
        with io.projections_writer(output, geometry, compression=args.compress, attrs=attrs) as writer, \
                ProgressBar("cbct project", enabled=not args.quiet) as bar, memory_errors(device):
            write = writer.write if noise is None else _noisy(writer, noise)
            for a in range(0, geometry.n_views, chunk):
                b = min(a + chunk, geometry.n_views)
                write(a, phantom.line_integrals(geometry[a:b], device=device))
                bar(b, geometry.n_views)
    else:
        # None for raw volumes, whose size the reader checks against the config grid before reading
        stored_shape = io.volume_file_shape(volume_path)
        reader = io.open_volume_reader(volume_path, cfg.grid if stored_shape is None else None)
        with reader:
            grid = reader.grid
            if grid is None:  # an HDF5/TIFF volume without grid metadata: the config's grid, if the shape fits
                if reader.shape != cfg.grid.shape:
                    raise ValueError(
                        f"volume {args.volume}: shape {reader.shape} has no grid metadata and does not match the config's "
                        f"'volume size' {cfg.grid.shape}"
                    )
                grid = cfg.grid
            device = choose_device(args, cfg)
            try:
                plan = plan_forward(geometry, grid, memory_bytes=project_budget, device=device, result_in_memory=False,
                                    method=args.method, sampler=args.sampler or "exact")
            except ValueError as exc:
                if not reserve or budget is None:
                    raise
                raise ValueError(f"{exc} (--memory {format_bytes(budget)} less {format_bytes(reserve)} kept for the noise "
                                 "of one view)") from None
            source = "config" if grid == cfg.grid else f"the volume file (not the config's {cfg.grid.nx}^3)"
            nz, ny, nx = grid.shape
            say(
                args,
                f"cbct project: {head}; volume grid from {source}: {nx} x {ny} x {nz} of {grid.voxel_size_mm[0]:g} mm; "
                f"method {args.method}{noise_note}; device {device}{memory_note} -> {os.path.basename(output)}",
            )
            if budget is not None and not plan.resident:
                say(args, f"cbct project: the volume does not fit: {len(plan.slabs)} slab(s) of up to "
                          f"{plan.slab_planes} planes, views in chunks of {plan.view_chunk}")
            kwargs = {"method": args.method, "device": device, "memory": project_budget}
            if args.steps is not None:
                kwargs["n_steps"] = args.steps
            if args.step_mm is not None:
                kwargs["step_mm"] = args.step_mm
            if args.sampler is not None:
                kwargs["sampler"] = args.sampler
            attrs = provenance("project", args, cfg.text, device=device, seed=seed)
            if noise is not None:
                attrs.update(_noise_attrs(noise))
            with io.projections_writer(output, geometry, compression=args.compress, attrs=attrs) as writer, \
                    ProgressBar("cbct project", enabled=not args.quiet) as bar:
                out = writer if noise is None else _noisy(writer, noise)
                forward_project(reader, geometry, grid, out=out, progress=bar, **kwargs)
    say(args, "cbct project: " + describe_output(output, (geometry.n_views, *geometry.shape)))
    return 0
