"""``cbct plan``: order views for the shortest imaging time (dissertation chapter 4)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from ._common import run_with_option_names

HELP = (
    "Order views for the shortest imaging time. From a prior volume (--prior VOLUME --views N: N views "
    "chosen from its edges, Hough clusters of edge orientations and views tangent to the dominant "
    "edges, or --select tuy for coverage of Tuy's condition; then both robots' IK, the fastest order "
    "and --output PLAN.json, which a config's 'input file geometry' accepts for cbct project and "
    "cbct backproject), from imaging views (--views POSES, a pose "
    "file: 12 numbers per line, source, detector centre, u, v in mm) planned through the robots' "
    "inverse kinematics (every UTR x PA-10 solution pair is a branch; a move takes as long as the "
    "slower robot), from joint configurations (--configs CSV, or --random-views N) or from a cost "
    "matrix (--costs, seconds, CSV). Move times come from the joint velocity/acceleration limits "
    "(Table 4-3). Prints the order (0-based), random vs optimised imaging time (Table 4-4), a proven "
    "lower bound and whether the plan is optimal; views the robots cannot reach are named with the "
    "reason."
)

METHOD_CHOICES = ("exact", "bnb", "to-the-right", "nearest", "local")
SOURCES = ("views", "configs", "costs", "random_views", "prior")
#: the dissertation's reference distances (chapter 5 Methods): source to isocentre, isocentre to detector (mm)
DEFAULT_SID_MM, DEFAULT_ISO_DET_MM = 647.7, 520.7


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--views", metavar="POSES|N",
                   help="imaging views, one per line: sx sy sz dx dy dz ux uy uz vx vy vz (mm), as cbct's "
                        "pose files / the config key 'input file geometry'; planned through the robots' IK. "
                        "With --prior: the number of views to choose")
    p.add_argument("--configs", metavar="CONFIGS.csv",
                   help="joint configurations, one per row with a header; an optional 'view' column "
                        "groups IK branches of one view")
    p.add_argument("--costs", metavar="COSTS.csv", help="square matrix of move costs (s), comma separated")
    p.add_argument("--random-views", type=int, metavar="N",
                   help="draw N random UTR views uniformly over the imaging workspace (ch. 2 Methods)")
    p.add_argument("--prior", metavar="VOLUME",
                   help="prior scan (HDF5/TIFF with its grid, or raw with its sidecar): choose --views N views "
                        "from it, solve both robots' IK and order them; --output writes the plan")
    prior = p.add_argument_group("with --prior")
    prior.add_argument("--select", choices=("hough", "tuy"), default=None,
                       help="how views are chosen: hough (default; edge points, Hough clusters, views tangent to "
                            "the dominant edges, dissertation ch. 4) or tuy (greedy coverage of Tuy's condition)")
    prior.add_argument("--candidates", choices=("reachable", "sphere"), default=None,
                       help="directions to choose from: reachable (default: those both robots reach) or sphere "
                            "(all; unreachable choices are then reported, see --skip-unreachable)")
    prior.add_argument("--n-candidates", type=int, default=None, metavar="M",
                       help="candidate directions on the sphere (default 1000)")
    prior.add_argument("--source-distance", type=float, default=None, metavar="MM",
                       help=f"source to isocentre (default {DEFAULT_SID_MM})")
    prior.add_argument("--detector-distance", type=float, default=None, metavar="MM",
                       help=f"isocentre to detector centre (default {DEFAULT_ISO_DET_MM})")
    prior.add_argument("--output", metavar="PLAN.json", default=None,
                       help="write the plan (poses, joints, order, move times, bound, unreachable views)")
    p.add_argument("--method", choices=METHOD_CHOICES, default="exact",
                   help="ordering method (default exact; with several branches per view: exact, or any other "
                        "for the heuristic)")
    p.add_argument("--open", action="store_true", help="open path (no return to the first view)")
    p.add_argument("--start", type=int, default=None, help="first view (0-based; one branch per view only)")
    p.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="seconds for the solver (best plan and bound so far when reached; default: none, "
                        "10 s with several branches per view)")
    p.add_argument("--robot", choices=("utr", "pa10", "both"), default=None,
                   help="joints planned and their limits: --views default both (UTR x PA-10 pairs), "
                        "--configs/--random-views default utr")
    p.add_argument("--skip-unreachable", action="store_true",
                   help="--views/--prior: plan the reachable views and list the others (default: refuse)")
    p.add_argument("--degrees", action="store_true", help="revolute joints in --configs are in degrees")
    p.add_argument("--seed", type=int, default=0, help="seed for --random-views and the random order")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _positive_time(value):
    if value is not None and not (np.isfinite(value) and value > 0):
        raise ValueError(f"--time-limit: expected a positive number of seconds, got {value}")


def _unreachable_message(path, unreachable, n_views) -> str:
    shown = "; ".join(f"view {i}: {reason}" for i, reason in unreachable[:3])
    more = f"; and {len(unreachable) - 3} more" if len(unreachable) > 3 else ""
    return (f"{path}: {len(unreachable)} of {n_views} views cannot be reached by the robots ({shown}{more}); "
            "--skip-unreachable plans the others")


# Python parameter names in the planners' messages -> the options that set them
_OPTION_OF = {"start": "--start", "time_limit": "--time-limit", "n_views": "--views", "source_distance_mm": "--source-distance",
              "detector_distance_mm": "--detector-distance", "n": "--n-candidates"}


def _check_sources(args) -> None:
    given = [name for name in SOURCES if getattr(args, name) is not None]
    if args.prior is not None:
        given.remove("prior")
        if args.views is None:
            raise ValueError("--prior: give the number of views with --views N")
        given.remove("views")
        if given:
            raise ValueError(f"--{given[0].replace('_', '-')}: not with --prior (the views come from the prior)")
        for option in ("start", "robot"):
            if getattr(args, option) is not None:
                raise ValueError(f"--{option}: not with --prior (both robots are planned, every IK branch pair)")
        if args.degrees:
            raise ValueError("--degrees: only for --configs")
        return
    for option in ("select", "candidates", "n_candidates", "source_distance", "detector_distance", "output"):
        if getattr(args, option) is not None:
            raise ValueError(f"--{option.replace('_', '-')}: only with --prior")
    if len(given) != 1:
        raise ValueError("expected one of --views, --configs, --costs, --random-views or --prior" if not given else
                         f"--{given[1].replace('_', '-')}: not with --{given[0].replace('_', '-')} (one source of views)")


def run(args) -> int:
    _check_sources(args)
    if args.seed < 0:  # numpy's own message ("expected non-negative integer") names nothing
        raise ValueError(f"--seed: expected a non-negative integer, got {args.seed}")
    if args.prior is not None:
        return run_with_option_names(_run_prior, args, _OPTION_OF)
    for option in ("costs", "views", "configs"):
        path = getattr(args, option)
        if path is not None and not os.path.isfile(path):
            raise ValueError(f"--{option}: {path}: " + ("file does not exist" if not os.path.exists(path) else "is not a file"))
    return run_with_option_names(_run, args, _OPTION_OF)


def _refuse_unused(args) -> None:
    """Options that do not apply to the chosen input are refused, never ignored."""
    if args.degrees and args.configs is None:
        raise ValueError("--degrees: only used with --configs (joint values read from a CSV)")
    if args.skip_unreachable and args.views is None:
        raise ValueError("--skip-unreachable: only used with --views (poses planned through the robots' IK)")
    if args.costs is not None and args.robot is not None:
        raise ValueError("--robot: not used with --costs (the matrix already holds the move times)")
    if args.time_limit is not None and args.method == "nearest":
        raise ValueError("--time-limit: not used by --method nearest (it stops by itself at once)")


def _run(args) -> int:
    from planning.tsp import solve, tour_cost

    from ..device import preload_kernels, seconds_since

    _positive_time(args.time_limit)
    _refuse_unused(args)
    if args.costs is not None:
        from planning.views import read_costs_csv

        costs = read_costs_csv(args.costs)
        preload_kernels(["kernels.tsp_local"])
        res = solve(costs, args.method, open_path=args.open, start=args.start, time_limit=args.time_limit)
        out = res.to_dict()
        n = costs.shape[0]  # the file order and a random order (--seed), for Table 4-4's comparison
        out["given_order_cost"] = tour_cost(costs, np.arange(n), not args.open)
        out["random_order_cost"] = tour_cost(costs, np.random.default_rng(args.seed).permutation(n), not args.open)
        _emit(args, out)
        return 0

    from planning.views import ROBOTS, random_views, read_view_configurations

    robot = args.robot or ("both" if args.views is not None else "utr")
    limits = ROBOTS[robot][0]
    labels = None  # file view index of each planned view (--views)
    unreachable = []
    if args.views is not None:
        from planning.views import view_branches

        from ..io import read_poses

        geometry = read_poses(args.views, (1, 1))  # planning needs only the poses: a 1 x 1 placeholder detector
        vb = view_branches(geometry, robot)
        if vb.unreachable and not args.skip_unreachable:
            raise ValueError(_unreachable_message(args.views, vb.unreachable, vb.n_views))
        views, labels, unreachable = vb.configs, vb.views, vb.unreachable
        if len(views) < 2:
            raise ValueError(f"{args.views}: expected at least 2 reachable views, got {len(views)} of {vb.n_views}")
        source = args.views
    elif args.random_views is not None:
        if robot != "utr":
            raise ValueError("--random-views: only UTR views are drawn (use --robot utr)")
        if args.random_views < 2:
            raise ValueError(f"--random-views: expected at least 2 views, got {args.random_views}")
        _check_matrix_memory("--random-views", args.random_views, limits.shape[0])
        views = [q[None, :] for q in random_views(args.random_views, rng=args.seed)]
        source = "--random-views"
    else:
        views = read_view_configurations(args.configs, robot=robot, degrees=args.degrees)
        source = args.configs
    n = len(views)
    if n < 2:
        raise ValueError(f"{source}: expected at least 2 views, got {n}")
    _check_matrix_memory(source, sum(v.shape[0] for v in views), limits.shape[0])
    rng = np.random.default_rng(args.seed)
    random_order = rng.permutation(n)
    given_order = np.arange(n)
    closed = not args.open
    # the solvers' local search is a Warp kernel: compile it (first run) before the clock starts
    preload_kernels(["kernels.tsp_local"])
    t0 = time.perf_counter()
    if all(v.shape[0] == 1 for v in views):
        from planning.costs import move_time_matrix

        q = np.concatenate(views)
        costs = move_time_matrix(q, limits)
        start = args.start
        if start is not None and labels is not None:
            start = _planned_index(start, labels, unreachable)
        res = solve(costs, args.method, open_path=args.open, start=start, time_limit=args.time_limit)
        out = res.to_dict()
        out["given_order_cost"] = tour_cost(costs, given_order, closed)
        out["random_order_cost"] = tour_cost(costs, random_order, closed)
        if labels is not None:
            out["branches"] = [0] * n
    else:
        from planning.gtsp import branch_cost_tensor, choose_branches, nearest_branch_plan, solve_gtsp

        if args.start is not None:
            raise ValueError("--start: not supported with several IK branches per view")
        if args.method not in ("exact", "local"):
            raise ValueError(f"--method {args.method}: not available with several IK branches per view "
                             "(exact, or local for the heuristic search)")
        d = branch_cost_tensor(views, limits)
        method = "exact" if args.method == "exact" else "heuristic"
        res = solve_gtsp(d, method, open_path=args.open,
                         time_limit=args.time_limit if args.time_limit is not None else 10.0)
        out = res.to_dict()
        out["seconds"] = seconds_since(t0)
        out["given_order_cost"] = choose_branches(d, given_order, closed)[1]
        out["given_order_nearest_branch_cost"] = nearest_branch_plan(d, given_order, closed).cost
        out["random_order_cost"] = choose_branches(d, random_order, closed)[1]
        out["random_order_nearest_branch_cost"] = nearest_branch_plan(d, random_order, closed).cost
    out["views"] = n
    out["robot"] = robot
    if labels is not None:
        # report the pose file's view numbers, and the joint values of the chosen branches
        br = np.asarray(out["branches"], dtype=np.int64)
        out["configurations"] = [views[m][br[m]].tolist() for m in out["order"]]
        out["order"] = [int(labels[m]) for m in out["order"]]
        out["branches"] = {str(int(labels[m])): int(br[m]) for m in range(n)}
        out["branch_counts"] = {str(int(labels[m])): int(views[m].shape[0]) for m in range(n)}
        out["unreachable"] = [{"view": int(i), "reason": r} for i, r in unreachable]
    _emit(args, out)
    return 0


def _run_prior(args) -> int:
    from planning.imaging import plan_poses
    from planning.salient import salient_views, sphere_directions, view_poses

    try:
        n_views = int(args.views)
    except ValueError:
        raise ValueError(f"--views: with --prior expected a number of views, got {args.views!r}") from None
    if n_views < 2:
        raise ValueError(f"--views: expected at least 2 views, got {n_views}")
    _positive_time(args.time_limit)
    sid = DEFAULT_SID_MM if args.source_distance is None else args.source_distance
    iso_det = DEFAULT_ISO_DET_MM if args.detector_distance is None else args.detector_distance
    for option, value in (("--source-distance", sid), ("--detector-distance", iso_det)):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{option}: expected a positive distance in mm, got {value}")
    n_cand = 1000 if args.n_candidates is None else args.n_candidates
    if n_cand < n_views:
        raise ValueError(f"--n-candidates: expected at least --views ({n_views}) candidate directions, got {n_cand}")
    if args.output is not None:
        from cbct.planfile import is_plan_file

        if not is_plan_file(args.output):
            raise ValueError(f"--output: {args.output}: expected a .json plan file")
        folder = os.path.dirname(os.path.abspath(args.output))
        if not os.path.isdir(folder):
            raise ValueError(f"--output: {args.output}: folder {folder} does not exist")
    if not os.path.isfile(args.prior):
        raise ValueError(f"--prior: {args.prior}: " + ("file does not exist" if not os.path.exists(args.prior) else "is not a file"))
    from cbct import io

    volume, grid = io.read_volume(args.prior)
    if grid is None:
        raise ValueError(f"--prior: {args.prior}: no volume grid stored (expected an HDF5/TIFF volume written by cbct, "
                         "or a raw file with its sidecar)")
    select = args.select or "hough"
    candidates = args.candidates or "reachable"
    t0 = time.perf_counter()
    directions = sphere_directions(n_cand)
    n_reachable = None
    if candidates == "reachable":
        from robots import solve_poses

        reach = solve_poses(*view_poses(directions, sid, iso_det)).reachable
        n_reachable = int(reach.sum())
        if n_reachable < n_views:
            raise ValueError(f"--views: the robots reach {n_reachable} of {n_cand} candidate directions, fewer than "
                             f"{n_views} (more with --n-candidates)")
        directions = directions[reach]
    chosen = salient_views(volume, grid, n_views, method=select, candidates=directions, source_distance_mm=sid)
    select_seconds = time.perf_counter() - t0
    if chosen.n_views < n_views:
        raise ValueError(f"--views: only {chosen.n_views} of {n_views} views are more than 3 deg apart among the "
                         f"{directions.shape[0]} candidates (more with --n-candidates)")
    info = {
        "prior": os.path.abspath(args.prior),
        "select": select,
        "candidates": candidates,
        "n_candidates": n_cand,
        "n_reachable_candidates": n_reachable,
        "source_to_isocentre_mm": sid,
        "isocentre_to_detector_mm": iso_det,
        "requested_directions": chosen.directions.tolist(),
        "scores": chosen.scores.tolist(),
        "gains": chosen.gains.tolist(),
        "coverage": chosen.coverage,
        "select_seconds": select_seconds,
    }
    src, det = view_poses(chosen.directions, sid, iso_det)
    try:
        plan = plan_poses(src, det, method="exact" if args.method == "exact" else "heuristic", open_path=args.open,
                          time_limit=10.0 if args.time_limit is None else args.time_limit,
                          skip_unreachable=args.skip_unreachable, seed=args.seed, info=info)
    except ValueError as exc:
        message = str(exc)
        if message.startswith("views: view"):
            raise ValueError(f"--prior: chosen {message[len('views: '):]}; --skip-unreachable plans the others, "
                             "--candidates reachable chooses among reachable views only") from None
        raise
    if args.output is not None:
        from cbct.planfile import write_plan

        from ._common import provenance

        write_plan(args.output, plan, provenance("plan", args))
    out = plan.to_dict()
    if args.json:
        out["output"] = args.output
        print(json.dumps(out))
        return 0
    w = sys.stdout.write
    w(f"views        {plan.n_views} of {plan.n_requested} chosen by {select} from {directions.shape[0]} "
      f"{'reachable ' if candidates == 'reachable' else ''}directions (coverage {chosen.coverage:.3f})\n")
    w(f"order        {' '.join(str(i) for i in plan.view_index)} ({'closed tour' if plan.closed else 'open path'})\n")
    w(f"moves        {' '.join(f'{t:.2f}' for t in plan.move_times_s)} s\n")
    w(f"given order  {plan.given_order_s:.3f} s\n")
    w(f"random order {plan.random_order_s:.3f} s\n")
    w(f"optimised    {plan.total_time_s:.3f} s\n")
    w(f"lower bound  {plan.lower_bound_s:.3f} s ({'optimal' if plan.optimal else 'not proven optimal'})\n")
    w(f"solver time  {plan.solve_seconds:.3f} s (view choice {select_seconds:.3f} s)\n")
    for i, reason in plan.unreachable:
        w(f"unreachable  view {i}: {reason}\n")
    if args.output is not None:
        w(f"wrote        {args.output}\n")
    return 0


def _planned_index(view, labels, unreachable) -> int:
    hits = np.flatnonzero(np.asarray(labels) == view)
    if hits.size:
        return int(hits[0])
    if any(i == view for i, _ in unreachable):
        raise ValueError(f"--start: view {view} cannot be reached by the robots")
    raise ValueError(f"--start: expected a view index of the pose file, got {view}")


def _emit(args, out: dict) -> None:
    if args.json:
        print(json.dumps(out))
    else:
        _print_human(out)


def _print_human(out: dict) -> None:
    w = sys.stdout.write
    w(f"method       {out['method']}\n")
    if "robot" in out:
        w(f"robot        {out['robot']} ({out['views']} views)\n")
    w(f"order        {' '.join(str(i) for i in out['order'])}\n")
    if "branches" in out:
        br = out["branches"]
        cells = [str(br[str(v)]) if isinstance(br, dict) else str(br[v]) for v in out["order"]]
        w(f"branches     {' '.join(cells)} (in visiting order)\n")
    if "given_order_cost" in out:
        w(f"given order  {out['given_order_cost']:.3f} s\n")
        w(f"random order {out['random_order_cost']:.3f} s")
        if "random_order_nearest_branch_cost" in out:
            w(f" (best branches; {out['random_order_nearest_branch_cost']:.3f} s taking the nearest branch)")
        w("\n")
    w(f"optimised    {out['cost']:.3f} s\n")
    w(f"lower bound  {out['lower_bound']:.3f} s ({'optimal' if out['optimal'] else 'not proven optimal'})\n")
    w(f"solver time  {out['seconds']:.3f} s\n")
    for item in out.get("unreachable", []):
        w(f"unreachable  view {item['view']}: {item['reason']}\n")


def _check_matrix_memory(source: str, n_configs: int, n_joints: int) -> None:
    """Refuse, before anything is allocated, a plan whose move-time matrix cannot fit: the
    matrix is n x n float64, built from n x n x joints float64 differences (a lower bound)."""
    from cbct.limits import check_host_memory

    check_host_memory(f"{source}: {n_configs} joint configurations (a {n_configs} x {n_configs} move-time matrix)",
                      8.0 * n_configs * n_configs * (n_joints + 2), "plan fewer views (or split them into groups)")
