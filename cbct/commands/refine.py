"""``cbct refine CONFIG --output POSES``: marker-free correction of each view's pose.

Reads the back-projector config (its projections, its geometry -- angles or a pose file -- and
its volume grid), runs :func:`cbct.refine_poses` (FDK + CGLS reconstruction alternated with 2D/3D
registration of every view, coarse to fine, with the matched projector on the device) and
writes the refined poses as a pose file (``input file geometry:`` in a config reconstructs
with them) and, with ``--record``, the convergence record as JSON.  Outputs are written
atomically.  The config's ``output file`` is not used (nothing is reconstructed here).
"""

from __future__ import annotations

import json
import os

from ._common import add_common, choose_device, say

HELP = ("marker-free pose refinement: correct each view's source/detector pose so that the projections agree with "
        "their reconstruction (alternating reconstruction and 2D/3D registration, coarse to fine); writes a pose file")


def _ints(option):
    def parse(text):
        try:
            values = tuple(int(x) for x in str(text).split(","))
        except ValueError:
            raise ValueError(f"{option}: expected comma-separated integers, got {text!r}") from None
        return values
    return parse


def add_arguments(parser) -> None:
    parser.add_argument("config", help="back-projector config file (projections, geometry and grid are taken from it)")
    parser.add_argument("--output", required=True, metavar="POSES.txt", help="refined pose file to write (12 numbers per view)")
    parser.add_argument("--record", metavar="FILE.json", help="also write the convergence record (cost per iteration)")
    parser.add_argument("--levels", default="4,2,1", help="binning factors, coarse to fine (default 4,2,1)")
    parser.add_argument("--iterations", default="6,4,3", help="rounds per level (default 6,4,3)")
    parser.add_argument("--parameters", default=None,
                        help="comma-separated pose parameters to fit per view (default: "
                             "detector_u,detector_v,detector_roll,detector_n; see cbct.refine.PARAMETERS)")
    parser.add_argument("--method", default="joseph", choices=("joseph", "siddon"), help="matched projector (default joseph)")
    parser.add_argument("--model", default="poses", choices=("poses", "robots"),
                        help="poses: free per-view poses (default); robots: the robots' DH deviations, which needs "
                             "each view's joint values: not available from a config (use cbct.refine_poses)")
    add_common(parser)


def run(args) -> int:
    import numpy as np

    from cbct import io
    from cbct.config import load_config
    from cbct.refine import DEFAULT_PARAMETERS, refine_poses

    if args.compress:
        raise ValueError("--compress: refine writes a text pose file; nothing to compress")
    if args.model == "robots":
        raise ValueError("--model robots: needs each view's UTR and PA-10 joint values, which a back-projector config "
                         "does not hold; call cbct.refine_poses(..., model='robots', robot_joints=(q_utr, q_pa10))")
    levels = _ints("--levels")(args.levels)
    iterations = _ints("--iterations")(args.iterations)
    if len(iterations) == 1:
        iterations = iterations * len(levels)
    if len(iterations) != len(levels):
        raise ValueError(f"--iterations: expected one count per level ({len(levels)}), got {args.iterations!r}")
    parameters = DEFAULT_PARAMETERS if args.parameters is None else tuple(p.strip() for p in args.parameters.split(","))
    for option, path in (("--output", args.output), ("--record", args.record)):
        if path is None:
            continue
        folder = os.path.dirname(os.path.abspath(path))
        if not os.path.isdir(folder):
            raise ValueError(f"{option}: output folder {folder} does not exist")
        if os.path.isdir(path):
            raise ValueError(f"{option}: {path} is a folder, expected a file name")
    cfg = load_config(args.config)  # its 'output file' is not used: refine writes --output
    inputs = {os.path.abspath(p) for p in cfg.input_paths}
    if os.path.abspath(args.output) in inputs:
        raise ValueError(f"--output: {args.output} is one of the config's input files")
    device = choose_device(args, cfg)
    shape = (cfg.n_projections, *cfg.detector_shape)
    reader = io.open_projections_reader(cfg.projections_path, shape)
    try:
        projections = np.asarray(reader.read(0, shape[0]), dtype=np.float32)
    finally:
        reader.close()
    if not np.all(np.isfinite(projections)):
        raise ValueError(f"{cfg.projections_path}: projections contain NaN or Inf")
    say(args, f"cbct refine: {cfg.geometry_summary()}; parameters {', '.join(parameters)}; levels "
              f"{','.join(map(str, levels))}; device {device}")

    def progress(level, iteration, cost):
        say(args, f"cbct refine: level {level} iteration {iteration + 1}: relative misfit {cost:.6g}")

    result = refine_poses(projections, cfg.geometry, cfg.grid, parameters=parameters, levels=levels,
                          iterations=iterations, method=args.method, device=device, callback=progress)
    io.write_poses(args.output, result.geometry)
    if args.record:
        record = {"levels": result.levels, "cost": result.cost, "start_cost": result.start_cost,
                  "rejected_rounds": result.rejected_rounds, "parameters": list(result.parameters),
                  "corrections": result.corrections.tolist(), "config": os.path.abspath(args.config)}
        with io.atomic_write(args.record, "w") as f:
            json.dump(record, f, indent=1)
    say(args, f"cbct refine: wrote {args.output} ({result.geometry.n_views} views)"
              + (f" and {args.record}" if args.record else ""))
    return 0
