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
    "Order views for the shortest imaging time. From imaging views (--views POSES, the SPEC pose "
    "file: 12 numbers per line, source, detector centre, u, v in mm) planned through the robots' "
    "inverse kinematics (every UTR x PA-10 solution pair is a branch; a move takes as long as the "
    "slower robot), from joint configurations (--configs CSV, or --random-views N) or from a cost "
    "matrix (--costs, seconds, CSV). Move times come from the joint velocity/acceleration limits "
    "(Table 4-3). Prints the order (0-based), random vs optimised imaging time (Table 4-4), a proven "
    "lower bound and whether the plan is optimal; views the robots cannot reach are named with the "
    "reason."
)

METHOD_CHOICES = ("exact", "bnb", "to-the-right", "nearest", "local")


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--views", metavar="POSES",
                     help="imaging views, one per line: sx sy sz dx dy dz ux uy uz vx vy vz (mm), as cbct's "
                          "pose files / the config key 'input file geometry'; planned through the robots' IK")
    src.add_argument("--configs", metavar="CONFIGS.csv",
                     help="joint configurations, one per row with a header; an optional 'view' column "
                          "groups IK branches of one view")
    src.add_argument("--costs", metavar="COSTS.csv", help="square matrix of move costs (s), comma separated")
    src.add_argument("--random-views", type=int, metavar="N",
                     help="draw N random UTR views uniformly over the imaging workspace (ch. 2 Methods)")
    p.add_argument("--method", choices=METHOD_CHOICES, default="exact", help="ordering method (default exact)")
    p.add_argument("--open", action="store_true", help="open path (no return to the first view)")
    p.add_argument("--start", type=int, default=None, help="first view (0-based; one branch per view only)")
    p.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="seconds for the solver (best plan and bound so far when reached; default: none, "
                        "10 s with several branches per view)")
    p.add_argument("--robot", choices=("utr", "pa10", "both"), default=None,
                   help="joints planned and their limits: --views default both (UTR x PA-10 pairs), "
                        "--configs/--random-views default utr")
    p.add_argument("--skip-unreachable", action="store_true",
                   help="--views: plan the reachable views and list the others (default: refuse)")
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
_OPTION_OF = {"start": "--start", "time_limit": "--time-limit"}


def run(args) -> int:
    for option in ("costs", "views", "configs"):
        path = getattr(args, option)
        if path is not None and not os.path.isfile(path):
            raise ValueError(f"--{option}: {path}: " + ("file does not exist" if not os.path.exists(path) else "is not a file"))
    return run_with_option_names(_run, args, _OPTION_OF)


def _run(args) -> int:
    from planning.tsp import solve, tour_cost

    _positive_time(args.time_limit)
    if args.costs is not None:
        from planning.views import read_costs_csv

        costs = read_costs_csv(args.costs)
        res = solve(costs, args.method, open_path=args.open, start=args.start, time_limit=args.time_limit)
        out = res.to_dict()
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
        views = [q[None, :] for q in random_views(args.random_views, rng=args.seed)]
        source = "--random-views"
    else:
        views = read_view_configurations(args.configs, robot=robot, degrees=args.degrees)
        source = args.configs
    n = len(views)
    if n < 2:
        raise ValueError(f"{source}: expected at least 2 views, got {n}")
    rng = np.random.default_rng(args.seed)
    random_order = rng.permutation(n)
    given_order = np.arange(n)
    closed = not args.open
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
        d = branch_cost_tensor(views, limits)
        method = "exact" if args.method == "exact" else "heuristic"
        res = solve_gtsp(d, method, open_path=args.open,
                         time_limit=args.time_limit if args.time_limit is not None else 10.0)
        out = res.to_dict()
        out["seconds"] = time.perf_counter() - t0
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
