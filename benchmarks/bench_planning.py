"""View-ordering benchmarks (dissertation chapter 4): ``python -m benchmarks.bench_planning [--quick]``.

Instances are UTR move-time matrices (Table 4-3 limits) of random views drawn uniformly in
joint space as in ch. 2 Methods (:data:`planning.costs.UTR_JOINT_RANGES`). Rows:

* ``cost-matrix``: building the n × n move-time matrix.
* ``table-4-1``: exact solution at the dissertation's brute-force sizes (5–15 views) with its
  times beside ours (brute force up to 10 views, then Held–Karp / the exact solver).
* ``table-4-2``: Little's branch and bound with the to-the-right variation at 30–200 views
  (dissertation times beside), its gap to the proven optimum, and our exact solver's time.
* ``exact``: proven optima at n = 200, 500, 1000 (several seeds).
* ``heuristic``: local search at n = 1000 in 2 s, with and without fast-tsp, gap to the optimum.
* ``peer``: fast-tsp, elkai (LKH-3), python-tsp, OR-Tools guided local search, nearest neighbour
  and a random order on the same instances, when those optional packages are installed
  (skipped with a note otherwise).
* ``table-4-4``: 20 random views, given/random order vs optimised.
* ``gtsp``: 30 views × 16 IK pairs (synthetic branch families) and robot-IK views, branches and
  order chosen together, against the nearest-branch practice.

``--quick`` (CI) runs one small case of most rows in a few seconds; the full mode is the one whose
numbers are reported.
"""

from __future__ import annotations

import time

import numpy as np

from cbct.device import seconds_since  # planner rows exclude a first run's kernel compilation

from planning import costs as pc
from planning import gtsp, tsp

DISSERTATION_TABLE_4_1 = {5: 0.049, 9: 0.855, 10: 8.35, 11: 90.958, 12: 18.191 * 60, 13: 3.94 * 3600,
                          14: 2.29 * 86400, 15: 34.48 * 86400}
DISSERTATION_TABLE_4_2 = {30: 0.006, 50: 0.037, 80: 0.405, 100: 1.663, 150: 13.351, 200: 68.479}
#: the dissertation's Figure 4-3 cost matrix (10 views, seconds; 99999 on the diagonal as printed)
DISSERTATION_FIG_4_3 = pc.FIGURE_4_3_COSTS


def figure_4_3_row() -> dict:
    """The optimum of the dissertation's Figure 4-3 matrix (brute force, proven) and what Little's
    branch and bound with the to-the-right variation returns on it."""
    exact = tsp.solve_brute_force(DISSERTATION_FIG_4_3)
    ttr = tsp.solve_branch_and_bound(DISSERTATION_FIG_4_3, to_the_right=True)
    return _row("fig-4-3", 10, exact.seconds, method="brute force (the dissertation's Figure 4-3 matrix)",
                cost=exact.cost, optimal=True, order=[int(i) for i in exact.order],
                to_the_right_seconds=ttr.cost, to_the_right_lower_bound=ttr.lower_bound)


def _instance(n, seed):
    return pc.move_time_matrix(pc.random_configurations(n, rng=seed))


def _gap(cost, opt):
    return 100.0 * (cost - opt) / opt


def _row(name, n, seconds, **extra):
    r = {"name": name, "n": int(n), "seconds": float(seconds)}
    r.update(extra)
    return r


def _table_4_2_rows(c, n, device, rows):
    """Little's branch and bound with the to-the-right variation against the proven optimum on
    ``c`` (Table 4-2 rows, dissertation times beside); returns the exact result."""
    ex = tsp.solve_exact(c, device=device)
    ttr = tsp.solve_branch_and_bound(c, to_the_right=True)
    rows.append(_row("table-4-2", n, ttr.seconds, method="to-the-right", cost=ttr.cost,
                     lower_bound=ttr.lower_bound, optimal=ttr.optimal, gap_percent=_gap(ttr.cost, ex.cost),
                     dissertation_seconds=DISSERTATION_TABLE_4_2[n]))
    rows.append(_row("table-4-2", n, ex.seconds, method="exact", cost=ex.cost, lower_bound=ex.lower_bound,
                     optimal=ex.optimal, dissertation_seconds=DISSERTATION_TABLE_4_2[n]))
    return ex


def _peers(c, opt, n, seed, quick, rows):
    """Optional peer solvers on matrix ``c`` with known optimum ``opt``."""
    budget = 2.0
    try:
        import fast_tsp

        ints = np.rint(c * (65000.0 / c.max())).astype(np.int64)
        t0 = time.perf_counter()
        tour = fast_tsp.find_tour(ints, duration_seconds=budget)
        dt = seconds_since(t0)
        cost = tsp.tour_cost(c, tour)
        rows.append(_row("peer", n, dt, method="fast-tsp (MIT)", seed=seed, cost=cost, gap_percent=_gap(cost, opt)))
    except ImportError:
        rows.append(_row("peer", n, 0.0, method="fast-tsp", note="not installed"))
    try:
        import elkai

        # LKH works on integers: 1e-5 s resolution
        ints = np.rint(c * 1e5).astype(np.int64).tolist()
        t0 = time.perf_counter()
        tour = elkai.DistanceMatrix(ints).solve_tsp(runs=1 if quick else 3)
        dt = seconds_since(t0)
        cost = tsp.tour_cost(c, tour[:-1] if tour[0] == tour[-1] else tour)
        rows.append(_row("peer", n, dt, method="elkai (LKH-3, research-only licence)", seed=seed, cost=cost,
                         gap_percent=_gap(cost, opt)))
    except ImportError:
        rows.append(_row("peer", n, 0.0, method="elkai", note="not installed"))
    try:
        from python_tsp.heuristics import solve_tsp_local_search, solve_tsp_simulated_annealing

        for label, fn in (("python-tsp local search", solve_tsp_local_search),
                          ("python-tsp simulated annealing", solve_tsp_simulated_annealing)):
            t0 = time.perf_counter()
            perm, _ = fn(c, max_processing_time=2.0 if quick else 10.0)
            dt = seconds_since(t0)
            cost = tsp.tour_cost(c, perm)
            rows.append(_row("peer", n, dt, method=label, seed=seed, cost=cost, gap_percent=_gap(cost, opt)))
    except ImportError:
        rows.append(_row("peer", n, 0.0, method="python-tsp", note="not installed"))
    try:
        from ortools.constraint_solver import pywrapcp, routing_enums_pb2

        ints = np.rint(c * 1e4).astype(np.int64)
        mgr = pywrapcp.RoutingIndexManager(n, 1, 0)
        routing = pywrapcp.RoutingModel(mgr)
        cb = routing.RegisterTransitCallback(lambda i, j: int(ints[mgr.IndexToNode(i), mgr.IndexToNode(j)]))
        routing.SetArcCostEvaluatorOfAllVehicles(cb)
        params = pywrapcp.DefaultRoutingSearchParameters()
        params.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PATH_CHEAPEST_ARC
        params.local_search_metaheuristic = routing_enums_pb2.LocalSearchMetaheuristic.GUIDED_LOCAL_SEARCH
        params.time_limit.seconds = 2 if quick else 10
        t0 = time.perf_counter()
        sol = routing.SolveWithParameters(params)
        dt = seconds_since(t0)
        idx, tour = routing.Start(0), []
        while not routing.IsEnd(idx):
            tour.append(mgr.IndexToNode(idx))
            idx = sol.Value(routing.NextVar(idx))
        cost = tsp.tour_cost(c, tour)
        rows.append(_row("peer", n, dt, method="OR-Tools guided local search", seed=seed, cost=cost,
                         gap_percent=_gap(cost, opt)))
    except ImportError:
        rows.append(_row("peer", n, 0.0, method="OR-Tools", note="not installed"))
    nn = tsp.solve_nearest_neighbour(c)
    rows.append(_row("peer", n, nn.seconds, method="nearest neighbour", seed=seed, cost=nn.cost,
                     gap_percent=_gap(nn.cost, opt)))
    rnd = tsp.tour_cost(c, np.random.default_rng(seed).permutation(n))
    rows.append(_row("peer", n, 0.0, method="random order", seed=seed, cost=rnd, gap_percent=_gap(rnd, opt),
                     ratio_to_optimum=rnd / opt))


def _run_quick(device=None) -> list[dict]:
    """A few seconds: one small instance of every row kind (CI smoke run)."""
    rows: list[dict] = []
    q = pc.random_configurations(300, rng=0)
    t0 = time.perf_counter()
    pc.move_time_matrix(q)
    rows.append(_row("cost-matrix", 300, seconds_since(t0), method="trapezoid, UTR"))
    for n in (5, 9):
        c = _instance(n, n)
        r = tsp.solve_brute_force(c)
        rows.append(_row("table-4-1", n, r.seconds, method="brute_force", cost=r.cost, optimal=r.optimal,
                         dissertation_seconds=DISSERTATION_TABLE_4_1[n]))
    for n in (5, 9, 12):
        c = _instance(n, n)
        r = tsp.solve_exact(c)
        rows.append(_row("table-4-1", n, r.seconds, method="exact", cost=r.cost, optimal=r.optimal,
                         dissertation_seconds=DISSERTATION_TABLE_4_1[n]))
    for n in (30, 50):
        _table_4_2_rows(_instance(n, 1000 + n), n, device, rows)
    c = _instance(100, 0)
    ex = tsp.solve_exact(c, device=device)
    rows.append(_row("exact", 100, ex.seconds, method="exact", seed=0, cost=ex.cost, lower_bound=ex.lower_bound,
                     optimal=ex.optimal, edges_kept=ex.info.get("edges_kept"), nodes=ex.info.get("nodes")))
    r = tsp.solve_local_search(c, time_limit=0.3, use_fast_tsp=False, device=device)
    rows.append(_row("heuristic", 100, r.seconds, method="local (pure)", seed=0, cost=r.cost,
                     gap_percent=_gap(r.cost, ex.cost)))
    q = pc.random_configurations(20, rng=0)
    c = pc.move_time_matrix(q)
    ex = tsp.solve_exact(c)
    rows.append(_row("table-4-4", 20, ex.seconds, method="exact", seed=0,
                     given_order_seconds=tsp.tour_cost(c, np.arange(20)), optimised_seconds=ex.cost,
                     dissertation_random=56.18, dissertation_optimised=25.11))
    views = gtsp.synthetic_branches(10, rng=0)
    d = gtsp.branch_cost_tensor(views, pc.BOTH_LIMITS)
    e = gtsp.solve_gtsp(d, "exact", time_limit=1.0)
    rows.append(_row("gtsp", 10, e.seconds, method="exact, 1 s limit (synthetic 2x8 branches)", cost=e.cost,
                     lower_bound=e.lower_bound, optimal=e.optimal, gap_percent=_gap(e.cost, e.lower_bound)))
    return rows


def run(quick: bool = False, device=None) -> list[dict]:
    rows: list[dict] = []
    # warm the Warp kernel so compilation stays out of the numbers
    tsp.solve_local_search(_instance(50, 0), time_limit=0.05, device=device)
    if quick:
        return rows + _run_quick(device)

    # cost matrix
    q = pc.random_configurations(1000, rng=0)
    t0 = time.perf_counter()
    pc.move_time_matrix(q)
    rows.append(_row("cost-matrix", 1000, seconds_since(t0), method="trapezoid, UTR"))
    t0 = time.perf_counter()
    pc.move_time_matrix(np.c_[q, pc.random_configurations(1000, pc.PA10_JOINT_RANGES, rng=1)], pc.BOTH_LIMITS)
    rows.append(_row("cost-matrix", 1000, seconds_since(t0), method="trapezoid, UTR + PA-10"))

    # Table 4-1 sizes
    for n in (5, 9, 10, 11, 12, 13, 14, 15):
        c = _instance(n, n)
        if n <= 10:
            r = tsp.solve_brute_force(c)
            rows.append(_row("table-4-1", n, r.seconds, method="brute_force", cost=r.cost, optimal=r.optimal,
                             dissertation_seconds=DISSERTATION_TABLE_4_1[n]))
        r = tsp.solve_exact(c)
        rows.append(_row("table-4-1", n, r.seconds, method="exact", cost=r.cost, optimal=r.optimal,
                         dissertation_seconds=DISSERTATION_TABLE_4_1[n]))
        if n <= (13 if quick else 15):
            r = tsp.solve_held_karp(c)
            rows.append(_row("table-4-1", n, r.seconds, method="held_karp", cost=r.cost, optimal=r.optimal,
                             dissertation_seconds=DISSERTATION_TABLE_4_1[n]))

    # Table 4-2 sizes: to-the-right vs proven optimum
    optima = {}
    for n in (30, 50, 80, 100, 150, 200):
        c = _instance(n, 1000 + n)
        ex = _table_4_2_rows(c, n, device, rows)
        optima[(n, 1000 + n)] = ex.cost
        if n <= 30:
            bb = tsp.solve_branch_and_bound(c, time_limit=30.0)
            rows.append(_row("table-4-2", n, bb.seconds, method="bnb (Little, exact)", cost=bb.cost,
                             lower_bound=bb.lower_bound, optimal=bb.optimal, nodes=bb.info.get("nodes"),
                             dissertation_seconds=DISSERTATION_TABLE_4_2[n]))

    # proven optima at scale
    sizes = [(200, range(3)), (500, range(1))] if quick else [(100, range(6)), (200, range(6)), (500, range(3)),
                                                              (1000, range(2))]
    from planning.local_search import fast_tsp_available

    ub_from = "fast-tsp + local search" if fast_tsp_available() else "local search (pure)"
    exact_1000 = {}
    for n, seeds in sizes:
        for seed in seeds:
            c = _instance(n, seed)
            r = tsp.solve_exact(c, device=device)
            rows.append(_row("exact", n, r.seconds, method="exact", seed=seed, cost=r.cost, lower_bound=r.lower_bound,
                             optimal=r.optimal, upper_bound_from=ub_from, edges_kept=r.info.get("edges_kept"),
                             nodes=r.info.get("nodes")))
            if n in (200, 1000):
                exact_1000[(n, seed)] = (c, r.cost)

    # heuristics and peers against the proven optima
    for (n, seed), (c, opt) in sorted(exact_1000.items()):
        if n != max(k[0] for k in exact_1000):
            continue
        for use_fast in ((True, False) if fast_tsp_available() else (False,)):
            r = tsp.solve_local_search(c, time_limit=2.0, use_fast_tsp=use_fast, device=device)
            rows.append(_row("heuristic", n, r.seconds, method="local" + (" (fast-tsp seed)" if use_fast else " (pure)"),
                             seed=seed, cost=r.cost, gap_percent=_gap(r.cost, opt),
                             seeded_by=r.info.get("seeded_by")))
        ttr = tsp.solve_branch_and_bound(c, to_the_right=True)
        rows.append(_row("heuristic", n, ttr.seconds, method="to-the-right", seed=seed, cost=ttr.cost,
                         gap_percent=_gap(ttr.cost, opt)))
        _peers(c, opt, n, seed, quick, rows)
        if quick:
            break

    rows.append(figure_4_3_row())

    # Table 4-4: 20 random views (synthetic: the dissertation's views are not available)
    for seed in range(1 if quick else 5):
        q = pc.random_configurations(20, rng=seed)
        c = pc.move_time_matrix(q)
        ex = tsp.solve_exact(c)
        ttr = tsp.solve_branch_and_bound(c, to_the_right=True)
        rows.append(_row("table-4-4", 20, ex.seconds, method="exact", seed=seed,
                         given_order_seconds=tsp.tour_cost(c, np.arange(20)), optimised_seconds=ex.cost,
                         to_the_right_seconds=ttr.cost, to_the_right_lower_bound=ttr.lower_bound,
                         dissertation_random=56.18, dissertation_optimised=25.11))

    # generalised TSP: 30 views x 16 IK pairs
    for seed in range(1 if quick else 3):
        views = gtsp.synthetic_branches(30, rng=seed)
        d = gtsp.branch_cost_tensor(views, pc.BOTH_LIMITS)
        h = gtsp.solve_gtsp(d, "heuristic", time_limit=10.0)
        base_order = tsp.solve_exact(d[:, 0, :, 0]).order
        nb = gtsp.nearest_branch_plan(d, base_order)
        rows.append(_row("gtsp", 30, h.seconds, method="heuristic (synthetic 2x8 branches)", seed=seed, cost=h.cost,
                         lower_bound=h.lower_bound, optimal=h.optimal, gap_percent=_gap(h.cost, h.lower_bound),
                         nearest_branch_cost=nb.cost))
        e = gtsp.solve_gtsp(d, "exact", time_limit=10.0)
        rows.append(_row("gtsp", 30, e.seconds, method="exact, 10 s limit (synthetic 2x8 branches)", seed=seed,
                         cost=e.cost, lower_bound=e.lower_bound, optimal=e.optimal,
                         gap_percent=_gap(e.cost, e.lower_bound)))
        if seed == 0:  # once: how long the proof takes without a limit
            e = gtsp.solve_gtsp(d, "exact", time_limit=600.0)
            rows.append(_row("gtsp", 30, e.seconds, method="exact, no limit (synthetic 2x8 branches)", seed=seed,
                             cost=e.cost, lower_bound=e.lower_bound, optimal=e.optimal,
                             gap_percent=_gap(e.cost, e.lower_bound)))
    if not quick:  # more synthetic families, exact only: how often the 10 s proof succeeds
        for seed in range(3, 10):
            d = gtsp.branch_cost_tensor(gtsp.synthetic_branches(30, rng=seed), pc.BOTH_LIMITS)
            e = gtsp.solve_gtsp(d, "exact", time_limit=10.0)
            rows.append(_row("gtsp", 30, e.seconds, method="exact, 10 s limit (synthetic 2x8 branches)", seed=seed,
                             cost=e.cost, lower_bound=e.lower_bound, optimal=e.optimal,
                             gap_percent=_gap(e.cost, e.lower_bound)))
    try:
        import cbct
        from planning.views import configurations_from_geometry

        rng = np.random.default_rng(0)
        ang = np.deg2rad(rng.uniform(-190.0, 10.0, 30))
        g = cbct.circular_geometry(ang, 647.7, 647.7 + 520.7, (0.388, 0.776), (4, 4))
        qs = configurations_from_geometry(g, "both")
        d = gtsp.branch_cost_tensor(qs, pc.BOTH_LIMITS)
        e = gtsp.solve_gtsp(d, "exact", time_limit=10.0)
        # practice: order on the first IK pair of every view, then nearest branch along it
        first = tsp.solve_exact(d[:, 0, :, 0]).order
        nb = gtsp.nearest_branch_plan(d, first)
        rows.append(_row("gtsp", 30, e.seconds, method="exact (robot IK views on a 200° arc)", cost=e.cost,
                         lower_bound=e.lower_bound, optimal=e.optimal, pairs=int(sum(len(x) for x in qs)),
                         nearest_branch_cost=nb.cost))
        if not quick:
            e = gtsp.solve_gtsp(d, "exact", time_limit=600.0)
            rows.append(_row("gtsp", 30, e.seconds, method="exact, no limit (robot IK views on a 200° arc)",
                             cost=e.cost, lower_bound=e.lower_bound, optimal=e.optimal,
                             gap_percent=_gap(e.cost, e.lower_bound)))
    except (ImportError, ValueError) as exc:  # robots not available or a view unreachable
        rows.append(_row("gtsp", 30, 0.0, method="robot IK views", note=str(exc)))
    return rows


def _print(rows):
    keys = ["name", "n", "method", "seconds", "cost", "lower_bound", "optimal", "gap_percent"]
    for r in rows:
        extra = {k: v for k, v in r.items() if k not in keys}
        cells = []
        for k in keys:
            v = r.get(k, "")
            cells.append(f"{v:.4g}" if isinstance(v, float) else str(v))
        print(" | ".join(cells), "|", extra)


if __name__ == "__main__":  # pragma: no cover
    import argparse
    import json

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--device", default=None)
    ap.add_argument("--json", default=None, help="write the rows to this file")
    a = ap.parse_args()
    out = run(quick=a.quick, device=a.device)
    _print(out)
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1, default=str)
