"""Travelling-salesman solvers for view ordering (dissertation chapter 4).

Every solver takes a square cost matrix ``costs`` (seconds between views, from
:func:`planning.costs.move_time_matrix`, or any other non-negative costs) and returns a
:class:`TourResult`. The diagonal is ignored, so the dissertation's 99999 "prohibited" marker and a
zero diagonal give the same answer. Three problem shapes:

* closed tour (default): visit every view and come back; ``order`` starts at ``start`` (or 0);
* open path with a free start (``open_path=True``): the shortest Hamiltonian path;
* open path from a fixed view (``open_path=True, start=s``).

Open paths are solved as closed tours over one extra "depot" node joined to every view at no cost
(and, for a fixed start, at a penalty ``M`` larger than any path except to ``start``), so each
closed-tour solver handles all three shapes.

Solvers (:func:`solve` dispatches by name):

=====================  ===========================================================  =========
``brute_force``        every permutation, vectorised (the "global optimal solution",  n <= 10
                       Table 4-1)
``held_karp``          dynamic programming over subsets, vectorised                  n <= 18
``bnb``                Little et al.'s branch and bound on the reduced matrix          exact
                       (Fig. 4-3), depth first with a heuristic upper bound
``to-the-right``       the same, stopping at the first complete tour (Table 4-2)     heuristic
``nearest``            nearest neighbour                                            heuristic
``local``              iterated Lin–Kernighan search (Warp kernel, alpha-nearness    heuristic
                       candidates) with tour merging; polishes a fast-tsp tour when
                       that optional package is installed
``exact``              branch and cut over the subtour LP (subtour and blossom cuts,  exact
                       reduced-cost edge fixing; warm-started HiGHS LPs), proves
                       optimality
=====================  ===========================================================  =========

Every result's ``cost`` is recomputed from ``order`` on the caller's matrix; ``lower_bound`` is a
proven lower bound on the optimum; ``optimal`` is true only when the bound meets the cost.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

# solver times exclude a first run's Warp kernel compilation (the local search is a Warp kernel)
from cbct.device import seconds_since as _elapsed

from .tours import held_karp_tour, nearest_neighbour_tour

__all__ = [
    "TourResult",
    "validate_costs",
    "tour_cost",
    "solve",
    "solve_brute_force",
    "solve_held_karp",
    "solve_branch_and_bound",
    "solve_nearest_neighbour",
    "solve_local_search",
    "solve_exact",
    "METHODS",
]

#: relative tolerance used for "bound equals cost" and for pruning
REL_TOL = 1e-9


@dataclass
class TourResult:
    """Result of a solver.

    Attributes
    ----------
    order : numpy.ndarray of int
        The visiting order, a permutation of ``0..n-1`` (0-based view indices). For a closed tour
        the return to ``order[0]`` is implied.
    cost : float
        Cost of ``order`` on the input matrix (seconds for move-time matrices).
    lower_bound : float
        A proven lower bound on the optimal cost (0 when the method gives none).
    optimal : bool
        True when ``order`` is proven optimal (``lower_bound`` equals ``cost`` within tolerance).
    seconds : float
        Wall-clock time of the solver.
    method : str
        Name of the solver.
    info : dict
        Solver-specific extras (node counts, rounds, ...).
    """

    # (planning.gtsp.PlanResult and planning.imaging's plan repeat some of these fields: records
    # of their own, each readable in one place)
    order: np.ndarray
    cost: float
    lower_bound: float
    optimal: bool
    seconds: float
    method: str
    info: dict = field(default_factory=dict)

    @property
    def gap_percent(self) -> float:
        """``100·(cost − lower_bound)/cost``: how far from proven the result is."""
        return 0.0 if self.cost <= 0 else 100.0 * max(0.0, self.cost - self.lower_bound) / self.cost

    def to_dict(self) -> dict:
        """Plain JSON-friendly dict with keys order, cost, lower_bound, optimal, seconds, method."""
        return {
            "order": [int(i) for i in self.order],
            "cost": float(self.cost),
            "lower_bound": float(self.lower_bound),
            "optimal": bool(self.optimal),
            "seconds": float(self.seconds),
            "method": self.method,
        }


# --------------------------------------------------------------------------------------------
# input checks and helpers


def validate_costs(costs, symmetric: bool = True, name: str = "costs") -> np.ndarray:
    """Check a cost matrix and return it as float64 with a zero diagonal.

    Requires a square 2-D array of at least 2×2 whose off-diagonal entries are finite and
    non-negative and, if ``symmetric``, equal to their transposes (relative tolerance 1e-9).
    The diagonal may hold anything (0, 99999, inf): it is ignored.

    Raises
    ------
    ValueError
        One line naming ``name`` and what was expected.
    """
    try:
        c = np.array(costs, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a square numeric matrix") from None
    if c.ndim != 2 or c.shape[0] != c.shape[1]:
        raise ValueError(f"{name}: expected a square matrix, got shape {c.shape}")
    n = c.shape[0]
    if n < 2:
        raise ValueError(f"{name}: expected at least 2 views, got {n}")
    off = ~np.eye(n, dtype=bool)
    vals = c[off]
    if np.isnan(vals).any():
        raise ValueError(f"{name}: NaN off the diagonal")
    if not np.isfinite(vals).all():
        raise ValueError(f"{name}: infinite cost off the diagonal (every move must be possible)")
    if (vals < 0).any():
        raise ValueError(f"{name}: negative cost off the diagonal (costs must be >= 0)")
    np.fill_diagonal(c, 0.0)
    if symmetric:
        scale = max(1.0, float(np.abs(vals).max()))
        if not np.allclose(c, c.T, rtol=0.0, atol=1e-9 * scale):
            i, j = np.unravel_index(np.argmax(np.abs(c - c.T)), c.shape)
            raise ValueError(
                f"{name}: expected a symmetric matrix, but costs[{i},{j}]={c[i, j]:g} and costs[{j},{i}]={c[j, i]:g}"
            )
        c = 0.5 * (c + c.T)
    return c


def tour_cost(costs, order, closed: bool = True) -> float:
    """Cost of visiting ``order`` on ``costs``; ``closed`` adds the return to ``order[0]``."""
    c = np.asarray(costs, dtype=float)
    o = np.asarray(order, dtype=np.int64)
    total = float(c[o[:-1], o[1:]].sum())
    if closed and len(o) > 1:
        total += float(c[o[-1], o[0]])
    return total


def _check_start(start, n):
    if start is None:
        return None
    try:
        s = int(start)
    except (TypeError, ValueError):
        raise ValueError(f"start: expected a view index in 0..{n - 1}, got {start!r}") from None
    if not 0 <= s < n or s != start:
        raise ValueError(f"start: expected a view index in 0..{n - 1}, got {start!r}")
    return s


class _Problem:
    """A validated instance and its closed-tour form (with a depot node for open paths)."""

    def __init__(self, costs, open_path=False, start=None, symmetric=True):
        self.costs = validate_costs(costs, symmetric=symmetric)
        self.n = self.costs.shape[0]
        self.open_path = bool(open_path)
        self.start = _check_start(start, self.n)
        self.penalty = 0.0
        if not self.open_path:
            self.tour_matrix = self.costs
            return
        n = self.n
        m = np.zeros((n + 1, n + 1))
        m[:n, :n] = self.costs
        if self.start is not None:
            # every tour meets the depot twice; charging M on all depot edges but the one to
            # `start` makes tours through depot–start cheaper than any other by more than any
            # difference in path cost
            self.penalty = float(n * self.costs.max() + 1.0)
            m[n, :n] = m[:n, n] = self.penalty
            m[n, self.start] = m[self.start, n] = 0.0
        self.tour_matrix = m

    @property
    def size(self) -> int:
        return self.tour_matrix.shape[0]

    def order_from_tour(self, tour) -> np.ndarray:
        """Closed tour over ``tour_matrix`` -> order over the original views."""
        t = np.asarray(tour, dtype=np.int64)
        if not self.open_path:
            first = 0 if self.start is None else self.start
            k = int(np.flatnonzero(t == first)[0])
            t = np.roll(t, -k)
            # pick the direction with the smaller second element: a canonical form only
            if len(t) > 2 and t[-1] < t[1]:
                t = np.concatenate([t[:1], t[1:][::-1]])
            return t
        k = int(np.flatnonzero(t == self.n)[0])
        path = np.concatenate([t[k + 1:], t[:k]])
        if self.start is not None and path[0] != self.start:
            path = path[::-1]
        return path

    def tour_from_order(self, order) -> np.ndarray:
        o = np.asarray(order, dtype=np.int64)
        return o if not self.open_path else np.concatenate([[self.n], o])

    def order_cost(self, order) -> float:
        return tour_cost(self.costs, order, closed=not self.open_path)

    def tour_bound_to_order_bound(self, bound: float) -> float:
        return max(0.0, float(bound) - self.penalty)

    def result(self, tour, tour_lower_bound, t0, method, info=None, proven=None) -> TourResult:
        order = self.order_from_tour(tour)
        if self.start is not None and self.open_path and order[0] != self.start:
            raise RuntimeError(f"{method}: internal error, path does not start at view {self.start}")
        cost = self.order_cost(order)
        lb = min(self.tour_bound_to_order_bound(tour_lower_bound), cost)
        tol = REL_TOL * max(1.0, abs(cost)) + 1e-12
        optimal = (cost - lb) <= tol if proven is None else bool(proven and (cost - lb) <= max(tol, 1e-7 * cost))
        if optimal:
            lb = cost
        return TourResult(order, cost, lb, bool(optimal), _elapsed(t0), method, dict(info or {}))


def _tour_matrix_cost(m, tour) -> float:
    return tour_cost(m, tour, closed=True)


# --------------------------------------------------------------------------------------------
# brute force


def _permutations(m: int) -> np.ndarray:
    """All permutations of ``range(m)`` as an ``(m!, m)`` int8 array (built by insertion)."""
    perms = np.zeros((1, 0), dtype=np.int8)
    for k in range(m):
        rows = perms.shape[0]
        out = np.empty((rows * (k + 1), k + 1), dtype=np.int8)
        for p in range(k + 1):
            block = out[p * rows:(p + 1) * rows]
            block[:, :p] = perms[:, :p]
            block[:, p] = k
            block[:, p + 1:] = perms[:, p:]
        perms = out
    return perms


def solve_brute_force(costs, open_path: bool = False, start=None, max_n: int = 10) -> TourResult:
    """Exhaustive search over all orders (the dissertation's "global optimal solution").

    Parameters
    ----------
    costs : array_like (n, n)
        Symmetric non-negative costs (s); diagonal ignored.
    open_path : bool
        Open path instead of a closed tour.
    start : int, optional
        First view (fixes the start of an open path; rotates a closed tour).
    max_n : int
        Refuse larger problems (the work grows as n!).

    Returns
    -------
    TourResult with ``optimal=True``.
    """
    t0 = time.perf_counter()
    prob = _Problem(costs, open_path, start)
    if prob.n > max_n:
        raise ValueError(f"costs: brute force is limited to {max_n} views (got {prob.n}); use method 'exact'")
    m = prob.tour_matrix
    size = prob.size
    # node 0 (or the depot, the last node) is fixed first; enumerate the rest
    first = size - 1 if prob.open_path else 0
    rest = np.array([i for i in range(size) if i != first])
    best_cost, best_perm = math.inf, None
    perms = _permutations(len(rest))
    chunk = 1 << 18
    for a in range(0, perms.shape[0], chunk):
        p = rest[perms[a:a + chunk].astype(np.int64)]
        total = m[first, p[:, 0]] + m[p[:, -1], first]
        if p.shape[1] > 1:
            total = total + m[p[:, :-1], p[:, 1:]].sum(axis=1)
        k = int(np.argmin(total))
        if total[k] < best_cost:
            best_cost, best_perm = float(total[k]), p[k]
    tour = np.concatenate([[first], best_perm])
    return prob.result(tour, best_cost, t0, "brute_force", {"tours": int(perms.shape[0])})


# --------------------------------------------------------------------------------------------
# Held–Karp dynamic programming


def solve_held_karp(costs, open_path: bool = False, start=None, max_n: int = 18) -> TourResult:
    """Exact solution by Held–Karp dynamic programming, O(2ⁿ n²) time and O(2ⁿ n) memory.

    Parameters as :func:`solve_brute_force`; ``max_n`` limits the size (memory grows as 2ⁿ).
    """
    t0 = time.perf_counter()
    prob = _Problem(costs, open_path, start)
    if prob.size > max_n + (1 if prob.open_path else 0):
        raise ValueError(f"costs: Held-Karp is limited to {max_n} views (got {prob.n}); use method 'exact'")
    tour, cost = held_karp_tour(prob.tour_matrix)
    return prob.result(tour, cost, t0, "held_karp")


# --------------------------------------------------------------------------------------------
# Little et al.'s branch and bound (dissertation Fig. 4-3)


class _LittleNode:
    __slots__ = ("mat", "rows", "cols", "bound", "succ", "pred", "edges")

    def __init__(self, mat, rows, cols, bound, succ, pred, edges):
        self.mat, self.rows, self.cols, self.bound = mat, rows, cols, bound
        self.succ, self.pred, self.edges = succ, pred, edges


def _reduce(mat: np.ndarray) -> float:
    """Row then column reduction in place; returns the sum of the reducing constants (inf if a
    row or column has no allowed entry)."""
    r = mat.min(axis=1)
    if not np.all(np.isfinite(r)):
        return math.inf
    mat -= r[:, None]
    c = mat.min(axis=0)
    if not np.all(np.isfinite(c)):
        return math.inf
    mat -= c[None, :]
    return float(r.sum() + c.sum())


def _second_smallest(mat: np.ndarray, axis: int) -> np.ndarray:
    if mat.shape[axis] < 2:
        return np.full(mat.shape[1 - axis], np.inf)
    return np.partition(mat, 1, axis=axis).take(1, axis=axis)


def _little_finish(node: _LittleNode, m: np.ndarray):
    """Complete a node whose matrix is 2×2: return (tour, cost) or None if infeasible."""
    r0, r1 = node.rows
    c0, c1 = node.cols
    best = None
    for pairs in (((r0, c0), (r1, c1)), ((r0, c1), (r1, c0))):
        if any(not np.isfinite(node.mat[node.rows.index(a), node.cols.index(b)]) for a, b in pairs):
            continue
        succ = dict(node.succ)
        for a, b in pairs:
            succ[a] = b
        size = m.shape[0]
        if len(succ) != size:
            continue
        tour = [0]
        for _ in range(size - 1):
            tour.append(succ[tour[-1]])
        if len(set(tour)) != size or succ[tour[-1]] != 0:
            continue
        cost = _tour_matrix_cost(m, tour)
        if best is None or cost < best[1]:
            best = (np.array(tour), cost)
    return best


def _little_children(node: _LittleNode):
    """Branch on the zero with the largest exclusion penalty (Fig. 4-3): returns
    (include child or None, exclude child or None)."""
    mat = node.mat
    zeros_r, zeros_c = np.nonzero(mat == 0.0)
    # penalty of excluding (i, j) = smallest other entry of row i + of column j (Little et al.)
    row2 = _second_smallest(mat, 1)
    col2 = _second_smallest(mat, 0)
    pen = row2[zeros_r] + col2[zeros_c]
    z = int(np.argmax(pen))
    ki, li = int(zeros_r[z]), int(zeros_c[z])
    k, l = node.rows[ki], node.cols[li]
    penalty = float(pen[z])

    # exclude (k, l): forbid it and reduce row k and column l again (adds exactly the penalty)
    exclude = None
    if np.isfinite(penalty):
        em = mat.copy()
        em[ki, li] = np.inf
        s = _reduce(em)
        exclude = _LittleNode(em, node.rows, node.cols, node.bound + s, node.succ, node.pred, node.edges)

    # include (k, l): delete row k, column l, forbid the edge closing the fragment early
    im = np.delete(np.delete(mat, ki, axis=0), li, axis=1)
    rows = node.rows[:ki] + node.rows[ki + 1:]
    cols = node.cols[:li] + node.cols[li + 1:]
    succ = dict(node.succ)
    pred = dict(node.pred)
    succ[k] = l
    pred[l] = k
    head = k
    while head in pred:
        head = pred[head]
    tail = l
    while tail in succ:
        tail = succ[tail]
    if tail in rows and head in cols and len(rows) > 1:
        im[rows.index(tail), cols.index(head)] = np.inf
    s = _reduce(im)
    include = None
    if np.isfinite(s):
        include = _LittleNode(im, rows, cols, node.bound + s, succ, pred, node.edges + 1)
    return include, exclude


def _little_search(m: np.ndarray, to_the_right: bool, upper_tour=None, time_limit=None, node_limit=None):
    """Depth-first Little branch and bound on the closed-tour matrix ``m``.

    Returns (tour, cost, lower_bound, complete, nodes)."""
    t0 = time.perf_counter()
    size = m.shape[0]
    root_mat = m.astype(float).copy()
    np.fill_diagonal(root_mat, np.inf)
    root_bound = _reduce(root_mat)
    root = _LittleNode(root_mat, list(range(size)), list(range(size)), root_bound, {}, {}, 0)
    best_tour, best_cost = None, math.inf
    if upper_tour is not None:
        best_tour = np.asarray(upper_tour)
        best_cost = _tour_matrix_cost(m, best_tour)
    def limit():
        # prune at the incumbent's cost less a relative tolerance (no incumbent: nothing pruned)
        return best_cost - REL_TOL * max(1.0, abs(best_cost)) if np.isfinite(best_cost) else math.inf

    stack = [root]
    nodes = 0
    complete = True
    while stack:
        if (time_limit is not None and _elapsed(t0) > time_limit) or (
            node_limit is not None and nodes >= node_limit
        ):
            complete = False
            break
        node = stack.pop()
        if node.bound >= limit():
            continue
        nodes += 1
        if len(node.rows) == 2:
            done = _little_finish(node, m)
            if done is not None and done[1] < best_cost:
                best_tour, best_cost = done
            if to_the_right and best_tour is not None:
                complete = False
                break
            continue
        include, exclude = _little_children(node)
        # LIFO: push the exclusion first so the inclusion (the "right" branch) is explored first
        if exclude is not None and exclude.bound < limit():
            stack.append(exclude)
        if include is not None and include.bound < limit():
            stack.append(include)
    pending = [nd.bound for nd in stack if nd.bound < best_cost]
    lower = min([best_cost] + pending) if best_tour is not None else min(pending + [root_bound])
    if complete:
        lower = best_cost
    return best_tour, best_cost, lower, complete, nodes


def solve_branch_and_bound(costs, open_path: bool = False, start=None, to_the_right: bool = False,
                           time_limit: float | None = None, initial_order=None,
                           node_limit: int | None = None) -> TourResult:
    """Little, Murty, Sweeney and Karel's branch and bound on the reduced cost matrix (Fig. 4-3).

    At each node the matrix is row- and column-reduced (the reducing constants are the node's
    lower bound); among its zeros the one whose exclusion would cost most (smallest other entry
    of its row plus of its column) is branched on: the branch *with* the pair deletes its row
    and column and forbids the edge that would close a sub-tour, the branch *without* it forbids
    the pair. (The dissertation's pseudo-code takes the max of the two minima; their sum is
    Little's penalty and is the larger, still valid, bound.)

    Parameters
    ----------
    costs : array_like (n, n)
        Symmetric non-negative costs (s); diagonal ignored.
    open_path, start : see module docstring.
    to_the_right : bool
        The dissertation's "to-the-right" variation: follow the with-pair branches to the first
        complete tour and stop. Its ``lower_bound`` is the smallest bound among the branches left
        unexplored (22.28 s for the dissertation's 20-view example).
    time_limit : float, optional
        Seconds; the exact search stops there and returns the best tour and bound so far.
    initial_order : array_like, optional
        A known order whose cost seeds the upper bound (exact search only). By default the
        exact search is seeded with the tour of :func:`solve_local_search`.
    node_limit : int, optional
        Stop after this many expanded nodes.
    """
    t0 = time.perf_counter()
    prob = _Problem(costs, open_path, start)
    m = prob.tour_matrix
    upper = None
    if not to_the_right:
        if initial_order is None:
            seed = solve_local_search(prob.costs, open_path, prob.start, time_limit=None,
                                      use_fast_tsp=False, kicks=20 * prob.size)
            initial_order = seed.order
        upper = prob.tour_from_order(np.asarray(initial_order, dtype=np.int64))
        if sorted(upper.tolist()) != list(range(prob.size)):
            raise ValueError(f"initial_order: expected a permutation of 0..{prob.n - 1}")
    remaining = None if time_limit is None else max(0.0, time_limit - (_elapsed(t0)))
    tour, cost, lower, complete, nodes = _little_search(m, to_the_right, upper, remaining, node_limit)
    name = "to-the-right" if to_the_right else "bnb"
    return prob.result(tour, lower, t0, name, {"nodes": nodes, "complete": complete})


# --------------------------------------------------------------------------------------------
# nearest neighbour


def solve_nearest_neighbour(costs, open_path: bool = False, start=None) -> TourResult:
    """Nearest-neighbour order: from ``start`` (default view 0) always go to the closest
    unvisited view. For a free-start open path the walk starts at the depot, i.e. at view 0."""
    t0 = time.perf_counter()
    prob = _Problem(costs, open_path, start)
    first = prob.size - 1 if prob.open_path else (prob.start or 0)
    tour = nearest_neighbour_tour(prob.tour_matrix, first)
    return prob.result(tour, 0.0, t0, "nearest")


# --------------------------------------------------------------------------------------------
# local search and exact solvers live in their own modules (Warp kernel, MILP)


def solve_local_search(costs, open_path: bool = False, start=None, time_limit: float | None = 1.0,
                       initial_order=None, seed: int = 0, kicks: int | None = None,
                       use_fast_tsp: bool = False, device=None) -> TourResult:
    """Iterated Lin–Kernighan search with tour merging (see :mod:`planning.local_search`).

    ``use_fast_tsp`` seeds it with the optional fast-tsp package's tour (half of the time): off
    by default, as the pure search from nearest neighbour came closer to the optimum in the same
    2 s at n = 1000 in every benchmarked run (``benchmarks/RESULTS.md``, ``heuristic`` rows)."""
    from .local_search import local_search_tour

    t0 = time.perf_counter()
    prob = _Problem(costs, open_path, start)
    init = None if initial_order is None else prob.tour_from_order(np.asarray(initial_order, dtype=np.int64))
    tour, info = local_search_tour(prob.tour_matrix, time_limit=time_limit, initial_tour=init, seed=seed,
                                   kicks=kicks, use_fast_tsp=use_fast_tsp, device=device)
    return prob.result(tour, 0.0, t0, "local", info)


def solve_exact(costs, open_path: bool = False, start=None, time_limit: float | None = None,
                initial_order=None, device=None, verbose: bool = False) -> TourResult:
    """Proven-optimal tour by integer programming (see :mod:`planning.exact`)."""
    from .exact import exact_tour

    t0 = time.perf_counter()
    prob = _Problem(costs, open_path, start)
    if prob.size <= 15:
        # small: dynamic programming is exact and faster than building an LP
        tour, cost = held_karp_tour(prob.tour_matrix)
        return prob.result(tour, cost, t0, "exact", {"solver": "held_karp"})
    init = None if initial_order is None else prob.tour_from_order(np.asarray(initial_order, dtype=np.int64))
    remaining = None if time_limit is None else max(0.0, time_limit - (_elapsed(t0)))
    tour, lower, info = exact_tour(prob.tour_matrix, time_limit=remaining, initial_tour=init, device=device,
                                   verbose=verbose)
    return prob.result(tour, lower, t0, "exact", info)


METHODS = {
    "exact": solve_exact,
    "bnb": solve_branch_and_bound,
    "to-the-right": lambda costs, **kw: solve_branch_and_bound(costs, to_the_right=True, **kw),
    "nearest": solve_nearest_neighbour,
    "local": solve_local_search,
    "brute_force": solve_brute_force,
    "held_karp": solve_held_karp,
}


def solve(costs, method: str = "exact", open_path: bool = False, start=None, time_limit: float | None = None,
          **options) -> TourResult:
    """Order views with the named method (one of :data:`METHODS`).

    ``time_limit`` (s) is passed to the methods that take one (exact, bnb, local) and ignored by
    the others.
    """
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    kw = dict(open_path=open_path, start=start, **options)
    if method in ("exact", "bnb", "local"):
        kw["time_limit"] = time_limit
    return METHODS[method](costs, **kw)
