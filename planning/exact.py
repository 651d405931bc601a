"""Proven-optimal symmetric TSP tours by branch and cut over the subtour LP (scipy / HiGHS LPs).

The method is the classical one of Padberg–Rinaldi and Concorde, in small:

1. **Upper bound**: a tour from :func:`planning.local_search.local_search_tour`.
2. **Root LP** on a sparse candidate edge set (``k`` nearest neighbours of every city plus the
   tour's edges): degree constraints ``x(δ(v)) = 2``, ``0 <= x <= 1``, subtour cuts
   ``x(E(S)) <= |S| − 1`` found exactly (connected components of the support graph, else
   max-flow minimum cuts with the ``x_e = 1`` paths contracted) and blossom (2-matching comb)
   cuts ``x(E(H)) + Σ x(T_j) <= |H| + (t − 1)/2`` found by the odd-component heuristic (handle:
   a component of the fractional edges; teeth: the ``x_e = 1`` edges leaving it). Edges left out
   are priced with the LP duals and added while any has a negative reduced cost, so the LP value
   is a lower bound for the complete graph.
   The LP point is then rounded to a tour (edges greedily by LP value) and, like the first tour,
   polished by local search over reduced-cost candidate lists, for a better upper bound.
3. **Reduced-cost fixing**: an edge whose reduced cost exceeds ``UB − LB`` is in no tour cheaper
   than the upper bound and is dropped; one whose reduced cost is below ``−(UB − LB)`` is in all
   of them and is fixed to 1.
4. **Branch and cut** on the kept edges: best-first search, each node's LP re-separated with the
   same cuts (the pool is global: every cut is valid for every tour), local reduced-cost fixing
   against the incumbent, branching on the most fractional edge; at nodes 1, 2, 4, 8, ... the
   node's LP point is rounded and polished as at the root (a primal heuristic). An integral LP
   solution that violates no subtour cut is a tour.

The search ends when no open node's bound is below the incumbent, so the tour is optimal over the
kept edges, hence over all tours. With a time limit the best tour and the smallest open bound are
returned (a valid lower bound).
"""

from __future__ import annotations

import time

import numpy as np

from .branch_cut import _LP, _CutPool, _branch_and_cut, _dense_reduced_costs, _greedy_tour, _separate
from .local_search import local_search_tour, merge_tours, neighbour_lists  # noqa: F401 (merge_tours: its old home)

__all__ = ["exact_tour", "merge_tours"]



def exact_tour(m: np.ndarray, time_limit: float | None = None, initial_tour=None, k_neighbours: int = 8,
               device=None, verbose: bool = False, node_rounds: int = 6, node_flows: int | None = None):
    """Optimal closed tour of the symmetric matrix ``m`` (zero diagonal) by branch and cut.

    Parameters
    ----------
    m : numpy.ndarray (n, n)
        Symmetric costs (s), zero diagonal.
    time_limit : float, optional
        Seconds for the whole call; when reached the best tour and bound found are returned.
    initial_tour : array_like, optional
        A tour whose cost is the first upper bound (else local search finds one).
    k_neighbours : int
        Candidate edges per city in the first LP (more are priced in as needed).
    device : str, optional
        Warp device of the local search.
    verbose : bool
        Print progress.
    node_rounds : int
        Cutting rounds per branch-and-cut node.
    node_flows : int, optional
        Max-flow sinks of the subtour separation at branch-and-cut nodes (None: all, exact
        separation; a number: cheaper nodes with possibly weaker bounds).

    Returns
    -------
    (tour, lower_bound, info)
        The tour is optimal when ``lower_bound`` equals its cost.
    """
    t0 = time.perf_counter()
    deadline = None if time_limit is None else t0 + float(time_limit)
    out_of_time = lambda: deadline is not None and time.perf_counter() > deadline  # noqa: E731
    n = m.shape[0]
    log = (lambda *a: print("[exact %.2fs]" % (time.perf_counter() - t0), *a)) if verbose else (lambda *a: None)
    info: dict = {}

    # 1. upper bound
    if initial_tour is not None:
        best = np.asarray(initial_tour, dtype=np.int64)
    else:
        budget = min(2.0, 0.2 + 0.0015 * n)
        if deadline is not None:
            budget = min(budget, 0.3 * float(time_limit))
        best, _ = local_search_tour(m, time_limit=budget, device=device)
    ub = float(m[best, np.roll(best, -1)].sum())
    info["initial_upper_bound"] = ub
    log("upper bound", ub)
    tol = 1e-9 * max(1.0, ub)

    # 2. root LP on candidate edges, with pricing
    nb = neighbour_lists(m, min(k_neighbours, n - 1))
    cand = np.zeros((n, n), dtype=bool)
    cand[np.repeat(np.arange(n), nb.shape[1]), nb.ravel()] = True
    cand[best, np.roll(best, -1)] = True
    cand |= cand.T
    cand = np.triu(cand, 1)
    pool = _CutPool(n)
    lb = 0.0
    lp_rounds = 0
    while True:
        ei, ej = np.nonzero(cand)
        lp = _LP(m, n, ei, ej, pool)
        while True:
            lp_rounds += 1
            status, x, obj, rc_e, u, w = lp.solve()
            added = _separate(n, ei, ej, x, pool)
            log(f"LP {obj:.6f}: +{added} cuts ({len(pool)})")
            if not added or out_of_time():
                break
        if out_of_time():
            break
        rc = _dense_reduced_costs(m, u, pool, w)
        iu = np.triu_indices(n, 1)
        lb = max(lb, obj + float(np.minimum(rc[iu], 0.0).sum() - np.minimum(rc[ei, ej], 0.0).sum()))
        neg = np.triu(rc < -1e-9, 1) & ~cand
        if not neg.any():
            lb = max(lb, obj)
            break
        ii, jj = np.nonzero(neg)
        order = np.argsort(rc[ii, jj])[: 5 * n]
        cand[ii[order], jj[order]] = True
        log(f"LP {obj:.6f}: priced in {len(order)} edges")
    info.update({"lp_bound": float(lb), "lp_rounds": lp_rounds, "cuts": len(pool)})
    log("LP bound", lb, "gap", ub - lb)
    if out_of_time():
        info["timed_out"] = True
        return best, min(lb, ub), info
    if ub - lb <= tol:
        info["solved_by"] = "lp"
        return best, ub, info

    rc = _dense_reduced_costs(m, u, pool, w)
    # a better incumbent keeps fewer edges: search again with the LP's reduced costs as
    # candidate lists (optimal tours use edges of small reduced cost, as LKH's alpha-nearness)
    budget = min(2.0, 0.1 + 0.002 * n)
    if deadline is not None:
        budget = min(budget, 0.2 * max(0.0, deadline - time.perf_counter()))
    order = np.lexsort((m, rc), axis=1)[:, :min(k_neighbours, n - 1)]
    if budget > 0:
        # start from the LP point rounded to a tour: it is close to the optimum already
        rounded = _greedy_tour(m, ei, ej, x - 1e-3 * m[ei, ej] / max(1e-12, m[ei, ej].max()))
        log(f"rounded LP tour: {float(m[rounded, np.roll(rounded, -1)].sum()):.6f}")
        for start in (rounded, best):
            tour, _ = local_search_tour(m, time_limit=budget / 2, initial_tour=start, neighbours=order, seed=1,
                                        device=device)
            z = float(m[tour, np.roll(tour, -1)].sum())
            log(f"reduced-cost local search: {z:.6f}")
            if z < ub - tol:
                best, ub = tour, z
            if ub - lb <= tol:
                info["solved_by"] = "lp"
                return best, ub, info

    # 3. reduced-cost fixing at the root: keep the edges that a tour cheaper than ub may use
    gap = ub - lb
    keep = np.triu(rc <= gap + tol, 1)
    keep[np.minimum(best, np.roll(best, -1)), np.maximum(best, np.roll(best, -1))] = True
    fi, fj = np.nonzero(keep)
    lo0 = (rc[fi, fj] < -(gap + tol)).astype(float)
    info["edges_kept"] = int(len(fi))
    log(f"gap {gap:.6f}: {len(fi)} edges kept of {n * (n - 1) // 2}, {int(lo0.sum())} fixed to 1")

    # 4. best-first branch and cut over the kept edges
    def primal(nodes, x, lp):
        # the node's LP point rounded to a tour and polished (at nodes 1, 2, 4, 8, ...):
        # different LP points lead the local search to other tours
        if nodes & (nodes - 1):
            return None
        pri = x - 1e-3 * lp.cost / max(1e-12, lp.cost.max())
        tour, _ = local_search_tour(m, time_limit=min(0.3, 0.03 + 0.0002 * n),
                                    initial_tour=_greedy_tour(m, fi, fj, pri), neighbours=order,
                                    seed=nodes, device=device)
        return tour

    best, lower, nodes, timed_out = _branch_and_cut(m, fi, fj, lo0, pool, lb, best, ub, rc[fi, fj], deadline,
                                                    node_rounds, primal, log, node_flows=node_flows)
    info.update({"nodes": nodes, "cuts": len(pool), "timed_out": timed_out})
    log(f"done: {nodes} nodes, bound {lower:.6f}, tour {float(m[best, np.roll(best, -1)].sum()):.6f}")
    return best, lower, info
