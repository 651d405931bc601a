"""Choosing one inverse-kinematics branch per view and the visiting order together
(generalised TSP; dissertation eq. 4.2: PA-10 up to 8 × UTR 2 configurations per view).

Each view ``i`` has ``k_i`` candidate joint configurations ("branches"). A plan picks one branch
per view and an order; its cost is the sum of move times between consecutive chosen
configurations. Problems are given either as a list of per-view configuration arrays
(:func:`branch_cost_tensor` builds the costs with :mod:`planning.costs`) or directly as a cost
tensor ``D[i, a, j, b]`` = time from branch ``a`` of view ``i`` to branch ``b`` of view ``j``
(``inf`` where view ``i`` has fewer than ``a + 1`` branches).

Solvers:

* :func:`choose_branches`: for a fixed order, the optimal branches by dynamic programming
  (exact, O(n·k³)).
* :func:`solve_gtsp` with ``method="exact"``: Fischetti, Salazar-González and Toth's integer
  program over branch nodes with fan and view-subtour cuts, reduced-cost fixing from the
  heuristic's plan, solved by HiGHS (:func:`_exact_program`); or ``"brute_force"`` (every
  order × DP, n <= 8).
* :func:`solve_gtsp` with ``method="heuristic"``: alternate optimal re-ordering for the chosen
  branches (TSP solvers of :mod:`planning.tsp`) and optimal re-choice of branches for the order,
  from several starts, then iterated local search on plans (a view re-inserted elsewhere with a
  new branch, 2-opt, branches re-chosen, double-bridge kicks). Its lower bound is the optimal
  tour on the view-level matrix of cheapest branch pairs, which no plan can beat.
* :func:`nearest_branch_plan`: the usual practice to compare with: order the views, then at each
  view take the branch nearest to the previous configuration.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

# solver times exclude a first run's Warp kernel compilation (the local search is a Warp kernel)
from cbct.device import seconds_since as _elapsed
from scipy import sparse

from .costs import UTR_LIMITS, move_time_matrix
from .tsp import REL_TOL, _permutations, solve_exact, solve_local_search

__all__ = [
    "PlanResult",
    "branch_cost_tensor",
    "choose_branches",
    "drop_dominated_branches",
    "plan_cost",
    "solve_gtsp",
    "nearest_branch_plan",
    "synthetic_branches",
]


@dataclass
class PlanResult:
    """A plan over views with several branches each.

    Attributes
    ----------
    order : numpy.ndarray of int
        Visiting order of the views (0-based).
    branches : numpy.ndarray of int
        ``branches[i]``: the branch chosen for view ``i`` (indexed by view, not by position).
    cost : float
        Plan cost recomputed from ``order`` and ``branches`` (s).
    lower_bound : float
        Proven lower bound on the best plan's cost.
    optimal : bool
        True when ``lower_bound`` equals ``cost`` within tolerance.
    seconds : float
    method : str
    info : dict
    """

    # TourResult's fields plus the branches: a record of its own (its order indexes views and
    # branches), not a subclass, so that each result's fields read in one place
    order: np.ndarray
    branches: np.ndarray
    cost: float
    lower_bound: float
    optimal: bool
    seconds: float
    method: str
    info: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "order": [int(i) for i in self.order],
            "branches": [int(b) for b in self.branches],
            "cost": float(self.cost),
            "lower_bound": float(self.lower_bound),
            "optimal": bool(self.optimal),
            "seconds": float(self.seconds),
            "method": self.method,
        }


def branch_cost_tensor(view_configs, limits=UTR_LIMITS, jerk=None) -> np.ndarray:
    """Move-time tensor ``D[i, a, j, b]`` (s) between branch ``a`` of view ``i`` and ``b`` of ``j``.

    Parameters
    ----------
    view_configs : sequence of array_like, each (k_i, n_joints)
        Candidate joint configurations of every view (mm, rad); ``k_i >= 1``.
    limits, jerk : see :func:`planning.costs.move_time_matrix`.

    Returns
    -------
    numpy.ndarray, shape (n, k_max, n, k_max)
        ``inf`` for missing branches and within a view (i == j).
    """
    views = [np.atleast_2d(np.asarray(v, dtype=float)) for v in view_configs]
    if len(views) < 2:
        raise ValueError(f"view_configs: expected at least 2 views, got {len(views)}")
    for i, v in enumerate(views):
        if v.shape[0] < 1:
            raise ValueError(f"view_configs[{i}]: expected at least one configuration")
    n = len(views)
    kmax = max(v.shape[0] for v in views)
    allc = np.concatenate(views)
    labels = np.concatenate([np.full(v.shape[0], i) for i, v in enumerate(views)])
    branch = np.concatenate([np.arange(v.shape[0]) for v in views])
    flat = move_time_matrix(allc, limits, jerk=jerk)
    d = np.full((n, kmax, n, kmax), np.inf)
    d[labels[:, None], branch[:, None], labels[None, :], branch[None, :]] = flat
    d[np.arange(n), :, np.arange(n), :] = np.inf
    return d


def _validate_tensor(d) -> np.ndarray:
    t = np.asarray(d, dtype=float)
    if t.ndim != 4 or t.shape[0] != t.shape[2] or t.shape[1] != t.shape[3]:
        raise ValueError(f"costs: expected a tensor of shape (n, k, n, k), got {t.shape}")
    n, k = t.shape[:2]
    if n < 2:
        raise ValueError(f"costs: expected at least 2 views, got {n}")
    if np.isnan(t).any() or (t < 0).any():
        raise ValueError("costs: branch costs must be >= 0 (inf marks a missing branch), NaN found or negative")
    t = t.copy()
    t[np.arange(n), :, np.arange(n), :] = np.inf
    present = np.isfinite(t).any(axis=(2, 3))  # (n, k): branch exists
    if not present.any(axis=1).all():
        raise ValueError("costs: every view needs at least one branch with finite costs")
    return t


def plan_cost(d, order, branches, closed: bool = True) -> float:
    """Cost (s) of visiting ``order`` with ``branches[view]`` on tensor ``d``."""
    o = np.asarray(order, dtype=np.int64)
    b = np.asarray(branches, dtype=np.int64)[o]
    total = float(d[o[:-1], b[:-1], o[1:], b[1:]].sum())
    if closed:
        total += float(d[o[-1], b[-1], o[0], b[0]])
    return total


def choose_branches(d, order, closed: bool = True):
    """Optimal branch per view for a fixed order (dynamic programming over positions).

    Returns ``(branches, cost)``, ``branches`` indexed by view.
    """
    d = np.asarray(d, dtype=float)
    o = np.asarray(order, dtype=np.int64)
    n = len(o)
    k = d.shape[1]
    if closed:
        # f[s, b]: best cost from start branch s of o[0] to branch b of the current view
        f = np.full((k, k), np.inf)
        np.fill_diagonal(f, 0.0)
        back = np.zeros((n, k, k), dtype=np.int64)
        for t in range(n - 1):
            step = d[o[t], :, o[t + 1], :]  # (b, b')
            tot = f[:, :, None] + step[None, :, :]
            back[t + 1] = np.argmin(tot, axis=1)
            f = np.min(tot, axis=1)
        close = f + d[o[-1], :, o[0], :].T  # (s, b) + cost b -> s
        s, b = np.unravel_index(np.argmin(close), close.shape)
        cost = float(close[s, b])
        chosen = np.empty(n, dtype=np.int64)
        chosen[n - 1] = b
        for t in range(n - 1, 0, -1):
            chosen[t - 1] = back[t, s, chosen[t]]
    else:
        f = np.where(np.isfinite(d[o[0]]).any(axis=(1, 2)), 0.0, np.inf)
        back = np.zeros((n, k), dtype=np.int64)
        for t in range(n - 1):
            tot = f[:, None] + d[o[t], :, o[t + 1], :]
            back[t + 1] = np.argmin(tot, axis=0)
            f = np.min(tot, axis=0)
        b = int(np.argmin(f))
        cost = float(f[b])
        chosen = np.empty(n, dtype=np.int64)
        chosen[n - 1] = b
        for t in range(n - 1, 0, -1):
            chosen[t - 1] = back[t, chosen[t]]
    branches = np.zeros(n, dtype=np.int64)
    branches[o] = chosen
    return branches, cost


def drop_dominated_branches(d):
    """The tensor with every *dominated* branch removed (its costs set to ``inf``).

    Branch ``b`` of view ``i`` is dominated by branch ``a`` of the same view when every move to
    and from ``a`` costs no more than the same move to and from ``b``: ``D[i, a, j, c] <=
    D[i, b, j, c]`` and ``D[j, c, i, a] <= D[j, c, i, b]`` for every other view's live branch
    ``(j, c)``. Any plan through ``b`` then costs at least as much as the same plan through
    ``a``, so some optimal plan avoids ``b`` and removing it keeps the optimum (of the closed tour
    and of the open path alike). Of branches with identical costs the lowest-numbered one stays.
    Removal can make more branches dominated (fewer moves left to compare), so the passes
    repeat until none is found. Synthetic 2 × 8 families lose about 60% of their branches this
    way (the PA-10 wrist flip hardly ever changes a move time); robot-IK views about 12%.

    Returns ``(reduced tensor, live)``, ``live[i, b]`` True for the branches kept.
    """
    d = np.array(d, dtype=float)
    n = d.shape[0]
    live = np.isfinite(d).any(axis=(2, 3))
    changed = True
    while changed:
        changed = False
        for i in range(n):
            bs = np.flatnonzero(live[i])
            if len(bs) < 2:
                continue
            other = live.copy()
            other[i] = False
            prof = np.concatenate([d[i][bs][:, other], d[:, :, i, :][other][:, bs].T], axis=1)
            le = (prof[:, None, :] <= prof[None, :, :]).all(axis=2)  # le[a, b]: a no worse than b
            np.fill_diagonal(le, False)
            idx = np.arange(len(bs))
            dominated = (le & (~le.T | (idx[:, None] < idx[None, :]))).any(axis=0)
            if dominated.any():
                gone = bs[dominated]
                d[i, gone] = np.inf
                d[:, :, i, gone] = np.inf
                live[i, gone] = False
                changed = True
    return d, live


def _selected_matrix(d, branches):
    n = d.shape[0]
    idx = np.arange(n)
    m = d[idx[:, None], branches[:, None], idx[None, :], branches[None, :]].copy()
    np.fill_diagonal(m, 0.0)
    return m


def _min_pair_matrix(d):
    m = d.min(axis=(1, 3))
    np.fill_diagonal(m, 0.0)
    return m


def nearest_branch_plan(d, order, closed: bool = True, first_branch=None) -> PlanResult:
    """Baseline: visit ``order``, taking at each view the branch nearest (in move time) to the
    previous configuration. The first view's branch is ``first_branch`` or, by default, the
    one giving the cheapest plan."""
    t0 = time.perf_counter()
    d = _validate_tensor(d)
    o = np.asarray(order, dtype=np.int64)
    n, k = d.shape[:2]
    starts = [int(first_branch)] if first_branch is not None else [
        b for b in range(k) if np.isfinite(d[o[0], b]).any()]
    best = None
    for s in starts:
        br = np.zeros(n, dtype=np.int64)
        br[o[0]] = s
        for t in range(1, n):
            br[o[t]] = int(np.argmin(d[o[t - 1], br[o[t - 1]], o[t], :]))
        c = plan_cost(d, o, br, closed)
        if best is None or c < best[1]:
            best = (br, c)
    return PlanResult(o, best[0], best[1], 0.0, False, _elapsed(t0), "nearest-branch")


def _tsp_order(m, closed, time_limit, initial=None, exact=True):
    if exact:
        r = solve_exact(m, open_path=not closed, time_limit=time_limit, initial_order=initial)
    else:
        r = solve_local_search(m, open_path=not closed, time_limit=time_limit, initial_order=initial)
    return r


def _brute_force(d, closed):
    n = d.shape[0]
    if n > 8:
        raise ValueError(f"costs: GTSP brute force is limited to 8 views (got {n})")
    best = None
    first = 0
    rest = np.arange(1, n)
    perms = _permutations(n - 1)
    for p in perms:
        if closed and n > 2 and p[0] > p[-1]:
            continue  # the reverse order has the same cost
        order = np.concatenate([[first], rest[p.astype(np.int64)]])
        if not closed:
            # open paths: every start matters; enumerate all rotations via full permutations
            pass
        br, c = choose_branches(d, order, closed)
        if best is None or c < best[2]:
            best = (order, br, c)
    if not closed:
        for p in _permutations(n):
            if p[0] > p[-1]:
                continue
            order = p.astype(np.int64)
            br, c = choose_branches(d, order, closed)
            if c < best[2]:
                best = (order, br, c)
    return best


def _exact_program(d, closed, time_limit, upper, guess_fractions=(0.25, 0.5), flow=True):
    """Proven-optimal plan: Fischetti, Salazar-González and Toth's GTSP model, cut at the root,
    fixed by reduced costs, then solved as an integer program (HiGHS).

    Variables: ``x_e`` for each move between branches of different views, ``y_v`` for each
    branch (chosen or not). Rows: degrees ``x(δ(v)) = 2 y_v`` and one branch per view; then, as
    cuts, *fans* ``x(v, J) <= y_v`` (at most one move from a branch to any other view, and only
    from a chosen branch: they stop the LP from splitting a view's flow over several branches;
    on 30 views x 16 branches they lift the root bound from 4.5% to about 0.6% under the
    optimum) and view-level subtour cuts ``x(δ(∪S)) >= 2``, both separated exactly (fans by
    summing, subtours by components, then max-flow over the views), the LP re-solved warm
    (:class:`planning._lp.RowLP`). With the upper bound ``upper = (order, branches, cost)`` every
    variable whose root reduced cost exceeds the gap is dropped. The integer programs (HiGHS
    through :func:`planning._lp.solve_binary_program`: restarts off, a cutoff, the upper bound's
    plan as start) first guess a smaller gap ``g = f * gap`` for each ``f`` in
    ``guess_fractions``: only moves of reduced cost <= ``g`` and only plans cheaper than
    ``lower + g``; a tour found there is optimal, none found raises the lower bound to
    ``lower + g``. The last program keeps every move that can beat the upper bound. With ``flow``
    each program also has a binary ``z`` per pair of views (the sum of its moves) and a
    single-commodity flow over the views (view 0 sends a unit to every other view along the
    joined pairs) that excludes subtours, so each program is solved once; only ``y`` and ``z``
    are integer there (see ``flow_model``). Without ``flow`` every column is binary and a
    solution's subtours are cut and the program re-solved until it is one tour.

    Returns ((order, branches) of the best plan, its cost, lower bound, info)."""
    from scipy.sparse.csgraph import breadth_first_order, connected_components, maximum_flow

    from ._lp import RowLP

    t0 = time.perf_counter()
    n0, k = d.shape[:2]
    dd, n = d, n0
    if not closed:
        # open path: a depot view with one branch joined to every branch at no cost
        dd = np.full((n0 + 1, k, n0 + 1, k), np.inf)
        dd[:n0, :, :n0, :] = d
        present0 = np.isfinite(d).any(axis=(2, 3))
        dd[n0, 0, :n0, :] = np.where(present0, 0.0, np.inf)
        dd[:n0, :, n0, 0] = np.where(present0, 0.0, np.inf)
        n = n0 + 1
    nodes = np.argwhere(np.isfinite(dd).any(axis=(2, 3)))  # (N, 2): view, branch
    view_of = nodes[:, 0]
    nn = len(nodes)
    flat = dd[nodes[:, 0][:, None], nodes[:, 1][:, None], nodes[:, 0][None, :], nodes[:, 1][None, :]]
    iu, ju = np.triu_indices(nn, 1)
    ok = (view_of[iu] != view_of[ju]) & np.isfinite(flat[iu, ju])
    ub_order, ub_br, ub = np.asarray(upper[0]), np.asarray(upper[1]), float(upper[2])
    if not closed:
        ub_order, ub_br = np.concatenate([[n0], ub_order]), np.concatenate([ub_br, [0]])
    node_id = {(int(a), int(b)): i for i, (a, b) in enumerate(nodes.tolist())}
    tol = 1e-9 * max(1.0, ub)
    subtours: list = []  # view masks
    subtour_keys: set = set()
    fans = np.zeros(0, dtype=np.int64)  # keys v * n + J

    class Problem:
        """The LP over the moves (ei, ej) and the live branch nodes, with the cuts so far."""

        def __init__(self, ei, ej, alive):
            self.ei, self.ej = ei, ej
            self.ne = ne = len(ei)
            self.ys = np.flatnonzero(alive)
            self.ycol = np.full(nn, -1)
            self.ycol[self.ys] = ne + np.arange(len(self.ys))
            self.yc = self.ycol[self.ys]
            self.ncol = ne + len(self.ys)
            self.fan1 = ei * n + view_of[ej]  # the fan key each move counts in, from either end
            self.fan2 = ej * n + view_of[ei]
            e_idx = np.arange(ne)
            deg = sparse.csr_matrix((np.concatenate([np.ones(2 * ne), -2.0 * np.ones(len(self.ys))]),
                                     (np.concatenate([ei, ej, self.ys]), np.concatenate([e_idx, e_idx, self.yc]))),
                                    shape=(nn, self.ncol))
            one = sparse.csr_matrix((np.ones(len(self.ys)), (view_of[self.ys], self.yc)), shape=(n, self.ncol))
            self.lp = RowLP(np.concatenate([flat[ei, ej], np.zeros(len(self.ys))]), sparse.vstack([deg, one]),
                            np.concatenate([np.zeros(nn), np.ones(n)]), np.concatenate([np.zeros(nn), np.ones(n)]))
            self.add_subtours(subtours)
            self.add_fans(fans)

        def add_subtours(self, masks):
            if not masks:
                return
            b = np.asarray(masks)
            r, c = np.nonzero(b[:, view_of[self.ei]] ^ b[:, view_of[self.ej]])
            self.lp.add_rows(sparse.csr_matrix((np.ones(len(r)), (r, c)), shape=(len(masks), self.ncol)),
                             np.full(len(masks), 2.0), np.full(len(masks), np.inf))

        def add_fans(self, keys):
            keys = np.asarray(keys, dtype=np.int64)
            keys = keys[self.ycol[keys // n] >= 0]
            if not len(keys):
                return
            keys = np.sort(keys)
            rows, cols = [np.arange(len(keys))], [self.ycol[keys // n]]
            vals = [-np.ones(len(keys))]
            for f in (self.fan1, self.fan2):
                pos = np.clip(np.searchsorted(keys, f), 0, len(keys) - 1)
                hit = keys[pos] == f
                rows.append(pos[hit])
                cols.append(np.flatnonzero(hit))
                vals.append(np.ones(int(hit.sum())))
            a = sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                                  shape=(len(keys), self.ncol))
            self.lp.add_rows(a, np.full(len(keys), -np.inf), np.zeros(len(keys)))

        def separate(self, x):
            """Add the violated fans and view-level subtour cuts; returns how many."""
            nonlocal fans
            xe = x[: self.ne]
            y = np.zeros(nn)
            y[self.ys] = x[self.yc]
            load = np.bincount(self.fan1, xe, minlength=nn * n) + np.bincount(self.fan2, xe, minlength=nn * n)
            viol = np.flatnonzero(load - np.repeat(y, n) > 1e-6)
            viol = viol[~np.isin(viol, fans)]
            if len(viol):
                fans = np.concatenate([fans, viol])
                self.add_fans(viol)
            w = sparse.coo_matrix((xe, (view_of[self.ei], view_of[self.ej])), shape=(n, n)).tocsr()
            w = (w + w.T).tocsr()
            ncomp, lab = connected_components(w.multiply(w > 1e-6), directed=False)
            sets = [lab == c for c in range(ncomp)] if ncomp > 1 else []
            if ncomp == 1:
                cap = sparse.csr_matrix(np.rint(w.toarray() * 1e6).astype(np.int32))
                for t in range(1, n):
                    f = maximum_flow(cap, 0, t)
                    if f.flow_value < 2e6 * (1 - 1e-6):
                        resid = cap - f.flow
                        resid.data = np.maximum(resid.data, 0)
                        resid.eliminate_zeros()
                        reach = np.zeros(n, dtype=bool)
                        reach[breadth_first_order(resid, 0, directed=True, return_predecessors=False)] = True
                        sets.append(reach)
            new = []
            for s in sets:
                s = ~s if s.sum() > n // 2 else s
                if s.sum() >= 2 and s.tobytes() not in subtour_keys:
                    subtour_keys.add(s.tobytes())
                    new.append(s)
            subtours.extend(new)
            self.add_subtours(new)
            return len(viol) + len(new)

        def solve(self, lo, hi, rounds, stop):
            for _ in range(rounds):
                status, x, obj, _, rc = self.lp.solve(lo, hi)
                if status == 2 or obj >= stop or not self.separate(x):
                    return status, x, obj, rc
            status, x, obj, _, rc = self.lp.solve(lo, hi)
            return status, x, obj, rc

        def plan(self, x):
            """(order, branches, cost) of an integral LP point that is one tour, else None."""
            on = x[: self.ne] > 0.5
            a, b = view_of[self.ei[on]], view_of[self.ej[on]]
            ncomp, _ = connected_components(sparse.csr_matrix((np.ones(len(a)), (a, b)), shape=(n, n)), directed=False)
            if ncomp != 1:
                return None
            br = np.zeros(n, dtype=np.int64)
            chosen = self.ys[x[self.yc] > 0.5]
            br[view_of[chosen]] = nodes[chosen, 1]
            nbr = [[] for _ in range(n)]
            for p, q in zip(a.tolist(), b.tolist()):
                nbr[p].append(q)
                nbr[q].append(p)
            order, prev = [0], -1
            for _ in range(n - 1):
                cur = order[-1]
                nxt = nbr[cur][0] if nbr[cur][0] != prev else nbr[cur][1]
                prev = cur
                order.append(nxt)
            return np.asarray(order), br, float(flat[self.ei[on], self.ej[on]].sum())

    info = {}
    # ---- root: every move, cuts until none is violated, then reduced-cost fixing
    prob = Problem(iu[ok], ju[ok], np.ones(nn, dtype=bool))
    status, x, lower, rc = prob.solve(None, None, 100, np.inf)
    if status != 0:
        raise RuntimeError("gtsp exact: the root LP is infeasible")
    info.update({"lp_bound": float(lower), "root_subtours": len(subtours), "root_fans": len(fans),
                 "warm_lp": prob.lp.warm, "root_seconds": _elapsed(t0)})
    best = (ub_order, ub_br)
    gap = ub - lower
    if gap <= tol:
        info["solved_by"] = "lp"
        return (upper[0], upper[1]), ub, ub, info
    root, root_lower, rc = prob, lower, rc
    seq = [node_id[(int(v), int(ub_br[v]))] for v in ub_order]
    edge_id = {(int(a), int(b)): i for i, (a, b) in enumerate(zip(root.ei.tolist(), root.ej.tolist()))}
    ub_edges = [edge_id[(min(a_, b_), max(a_, b_))] for a_, b_ in zip(seq, seq[1:] + seq[:1])]

    def reduced(g, with_ub):
        """The moves and branches whose root reduced cost is at most ``g``: every plan costing
        at most ``root_lower + g`` uses only those (with_ub: and the upper bound's plan)."""
        keep_e = rc[: root.ne] <= g + tol
        alive = np.zeros(nn, dtype=bool)
        alive[root.ys[rc[root.yc] <= g + tol]] = True
        if with_ub:
            keep_e[ub_edges] = True
            alive[seq] = True
        keep_e &= alive[root.ei] & alive[root.ej]
        p = Problem(root.ei[keep_e], root.ej[keep_e], alive)
        # every fan of the kept moves: the LP needed few, the integer program's branches need more
        everything = np.unique(np.concatenate([p.fan1, p.fan2]))
        p.add_fans(everything[~np.isin(everything, fans)])
        return p

    # ---- integer programs (HiGHS), their solutions' subtours cut until one tour. First with a
    # guessed gap g < ub - lower: only moves of reduced cost <= g, only plans cheaper than
    # root_lower + g (the cutoff). A tour found there is optimal (every cheaper plan is in the
    # reduced problem); none found proves lower >= cutoff, and g grows. The last round keeps
    # every move that can beat ub and starts from the upper bound's plan.
    from ._lp import solve_binary_program

    def flow_model(p, a_all, row_lo, row_hi, start):
        """The program with one binary per pair of views (``z_q``: the tour joins them, the
        sum of the pair's moves) and a single-commodity flow over the views (view 0 sends one
        unit to every other view, only along joined pairs): no subtour survives, one solve
        suffices. Only the branches ``y`` and the pairs ``z`` are integer: with those integral
        the fans leave each joined pair exactly one move (between its chosen branches), so the
        moves ``x`` are integral too, and HiGHS branches on far fewer variables. The view-level
        subtour cuts are written on the pairs (same cuts, far fewer nonzeros), with each view's
        degree."""
        vi, vj = view_of[p.ei], view_of[p.ej]
        pair_key, pair_of = np.unique(np.minimum(vi, vj) * n + np.maximum(vi, vj), return_inverse=True)
        npair = len(pair_key)
        pu, pv = pair_key // n, pair_key % n
        au = np.concatenate([pu, pv])  # arcs u -> v, both directions of every pair
        av = np.concatenate([pv, pu])
        apair = np.concatenate([np.arange(npair)] * 2)
        keep = av != 0
        au, av, apair = au[keep], av[keep], apair[keep]
        na = len(au)
        zc, fc = p.ncol, p.ncol + npair  # first pair column, first arc column
        ncol = fc + na
        # z_q - (the pair's moves) = 0
        link = sparse.csr_matrix((np.concatenate([np.ones(npair), -np.ones(p.ne)]),
                                  (np.concatenate([np.arange(npair), pair_of]),
                                   np.concatenate([zc + np.arange(npair), np.arange(p.ne)]))), shape=(npair, ncol))
        # capacity: f_uv - cap_u * z_q <= 0
        cap = np.where(au == 0, n - 1.0, n - 2.0)
        capm = sparse.csr_matrix((np.concatenate([np.ones(na), -cap]),
                                  (np.concatenate([np.arange(na)] * 2), np.concatenate([fc + np.arange(na), zc + apair]))),
                                 shape=(na, ncol))
        # conservation at every view but 0: inflow - outflow = 1
        cons = sparse.csr_matrix((np.concatenate([np.ones(na), -np.ones(na)]),
                                  (np.concatenate([av, au]), fc + np.concatenate([np.arange(na)] * 2))),
                                 shape=(n, ncol))[1:]
        # the subtour rows (lower bound 2, the only such rows) again on the pairs; view degrees
        is_sub = (row_lo == 2.0) & (row_hi == np.inf)
        a_all, row_lo, row_hi = a_all[~is_sub], row_lo[~is_sub], row_hi[~is_sub]
        masks = np.asarray(subtours, dtype=bool).reshape(-1, n)
        r, q = np.nonzero(masks[:, pu] ^ masks[:, pv])
        subz = sparse.csr_matrix((np.ones(len(r)), (r, zc + q)), shape=(len(masks), ncol))
        degz = sparse.csr_matrix((np.ones(2 * npair), (np.concatenate([pu, pv]),
                                                        zc + np.concatenate([np.arange(npair)] * 2))), shape=(n, ncol))
        a2 = sparse.vstack([sparse.hstack([a_all, sparse.csr_matrix((a_all.shape[0], npair + na))]),
                            link, capm, cons, subz, degz]).tocsr()
        lo2 = np.concatenate([row_lo, np.zeros(npair), np.full(na, -np.inf), np.ones(n - 1),
                              np.full(len(masks), 2.0), np.full(n, 2.0)])
        hi2 = np.concatenate([row_hi, np.zeros(npair), np.zeros(na), np.ones(n - 1),
                              np.full(len(masks), np.inf), np.full(n, 2.0)])
        cost2 = np.concatenate([p.lp.cost, np.zeros(npair + na)])
        integer = np.zeros(ncol, dtype=bool)
        integer[p.ne:fc] = True  # branches and pairs
        upper_col = np.concatenate([np.ones(fc), np.full(na, n - 1.0)])
        start2 = None
        if start is not None:
            start2 = np.concatenate([start, np.zeros(npair + na)])
            start2[zc + np.unique(pair_of[start[: p.ne] > 0.5])] = 1.0
            o = np.asarray(ub_order)
            r0 = int(np.flatnonzero(o == 0)[0])
            o = np.concatenate([o[r0:], o[:r0]])
            arc_id = {(int(u), int(v)): t for t, (u, v) in enumerate(zip(au.tolist(), av.tolist()))}
            for t in range(n - 1):
                start2[fc + arc_id[(int(o[t]), int(o[t + 1]))]] = n - 1 - t
        return a2, lo2, hi2, cost2, integer, upper_col, start2

    guesses = [f * gap for f in guess_fractions if f * gap < gap - tol] + [gap]
    done = False
    for g in guesses:
        final = g >= gap - tol
        if not final and root_lower + g <= lower + tol:
            continue
        prob = reduced(g, final)
        info.setdefault("moves_kept", []).append(int(prob.ne))
        info.setdefault("branches_kept", []).append(int(len(prob.ys)))
        cutoff = ub - tol if final else root_lower + g
        start = None
        if final:
            start = np.zeros(prob.ncol)
            pos = {(int(a), int(b)): i for i, (a, b) in enumerate(zip(prob.ei.tolist(), prob.ej.tolist()))}
            for a_, b_ in zip(seq, seq[1:] + seq[:1]):
                start[pos[(min(a_, b_), max(a_, b_))]] = 1.0
            start[prob.ycol[seq]] = 1.0
        while True:
            left = None
            if time_limit is not None:
                left = time_limit - (_elapsed(t0))
                if left <= 0:
                    info["timed_out"] = True
                    done = True
                    break
            a_all, row_lo, row_hi = prob.lp.rows()
            cost_all, integer, upper_col = prob.lp.cost, None, None
            if flow:
                a_all, row_lo, row_hi, cost_all, integer, upper_col, start = flow_model(prob, a_all, row_lo,
                                                                                        row_hi, start)
            status, xr, obj, dual = solve_binary_program(cost_all, a_all, row_lo, row_hi, cutoff=cutoff,
                                                         start=start, time_limit=left, integer=integer,
                                                         upper=upper_col)
            if xr is not None:
                xr = xr[: prob.ncol]
            start = None  # a plan violates no cut; after the first round HiGHS keeps no incumbent
            info["milp_rounds"] = info.get("milp_rounds", 0) + 1
            info.setdefault("milp_seconds", []).append(round(_elapsed(t0), 2))
            if status == "infeasible":
                # nothing in the reduced problem below the cutoff, and every plan outside costs more
                lower = max(lower, min(cutoff, ub))
                if final:
                    lower = ub
                    done = True
                break
            if status == "stopped" or xr is None:
                if np.isfinite(dual):
                    lower = max(lower, min(float(dual), cutoff, ub))
                info["timed_out"] = True
                done = True
                break
            x = np.rint(xr)
            lower = max(lower, min(float(obj), cutoff, ub))  # a relaxation's optimum (cuts may be missing)
            plan = prob.plan(x)
            if plan is not None:
                if plan[2] < ub:
                    best, ub = (plan[0], plan[1]), plan[2]
                lower = ub
                done = True
                break
            prob.separate(x)  # the solution's components: subtour cuts it violates
        if done:
            break
    order, br = best
    if not closed:
        kdep = int(np.flatnonzero(order == n0)[0])
        order = np.concatenate([order[kdep + 1:], order[:kdep]])
        br = br[:n0]
    info.update({"subtours": len(subtours), "fans": len(fans)})
    return (order, br), ub, lower, info


def _two_opt(m, order, closed):
    """First-improvement 2-opt on the matrix ``m`` (fixed branches), vectorised per pass."""
    order = np.asarray(order, dtype=np.int64).copy()
    n = len(order)
    for _ in range(10 * n):
        o = order
        nxt = np.roll(o, -1)
        # replacing (o[i], o[i+1]) and (o[j], o[j+1]) by (o[i], o[j]) and (o[i+1], o[j+1])
        i, j = np.triu_indices(n, 2)
        if not closed:
            keep = j < n - 1
            i, j = i[keep], j[keep]
        elif n > 3:
            keep = ~((i == 0) & (j == n - 1))
            i, j = i[keep], j[keep]
        delta = m[o[i], o[j]] + m[nxt[i], nxt[j]] - m[o[i], nxt[i]] - m[o[j], nxt[j]]
        if not len(delta) or delta.min() >= -1e-12:
            break
        b = int(np.argmin(delta))
        order[i[b] + 1:j[b] + 1] = order[i[b] + 1:j[b] + 1][::-1].copy()
    return order


def _reinsert(d, order, br, closed):
    """Move each view to its best position with its best branch for that position, while that
    helps (one view at a time, O(n k) per view). Returns (order, branches, cost)."""
    order, br = np.asarray(order, dtype=np.int64).copy(), np.asarray(br, dtype=np.int64).copy()
    n = len(order)
    improved = True
    while improved:
        improved = False
        for view in order.tolist():
            p = int(np.flatnonzero(order == view)[0])
            rest = np.delete(order, p)
            bv = br[view]
            prev_ = order[p - 1] if (p > 0 or closed) else None
            next_ = order[(p + 1) % n] if (p < n - 1 or closed) else None
            removal = 0.0
            if prev_ is not None:
                removal += d[prev_, br[prev_], view, bv]
            if next_ is not None:
                removal += d[view, bv, next_, br[next_]]
            if prev_ is not None and next_ is not None:
                removal -= d[prev_, br[prev_], next_, br[next_]]
            a, b = rest, np.roll(rest, -1)
            # insertion between a[q] and b[q] with branch c: (n - 1, k)
            ins = d[a, br[a]][:, view, :] + d[view][:, b, br[b]].T - d[a, br[a], b, br[b]][:, None]
            if not closed:
                ins = ins[:-1]  # no wrap-around edge; the ends are handled below
                head = d[view, :, rest[0], br[rest[0]]]
                tail = d[rest[-1], br[rest[-1]], view, :]
                ins = np.vstack([ins, tail[None, :], head[None, :]])
            q, c = np.unravel_index(np.argmin(ins), ins.shape)
            if ins[q, c] < removal - 1e-9 * max(1.0, removal):
                if not closed and q == len(rest) - 1:
                    order = np.concatenate([rest, [view]])
                elif not closed and q == len(rest):
                    order = np.concatenate([[view], rest])
                else:
                    order = np.insert(rest, q + 1, view)
                br[view] = c
                improved = True
    return order, br, plan_cost(d, order, br, closed)


def _local_gtsp(d, order, closed, time_limit, seed=0, lower=-np.inf):
    """Iterated local search on plans: descents of re-insertion (a view moves with a new
    branch), optimal branches for the order (DP) and 2-opt for the branches; kicks are random
    double bridges of the best order. Returns (order, branches, cost)."""
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()

    def descend(order):
        br, c = choose_branches(d, order, closed)
        while True:
            order = _two_opt(_selected_matrix(d, br), order, closed)
            order, br, _ = _reinsert(d, order, br, closed)
            br, c_new = choose_branches(d, order, closed)
            if c_new >= c - 1e-9 * max(1.0, c):
                return order, br, c_new
            c = c_new

    best = descend(np.asarray(order, dtype=np.int64))
    n = len(order)
    while _elapsed(t0) < time_limit and n >= 8 and best[2] > lower:
        o = best[0]
        cut = np.sort(rng.choice(np.arange(1, n), 3, replace=False))
        kicked = np.concatenate([o[:cut[0]], o[cut[2]:], o[cut[1]:cut[2]], o[cut[0]:cut[1]]])
        cand = descend(kicked)
        if cand[2] < best[2] - 1e-9 * max(1.0, best[2]):
            best = cand
    order, br = best[0], best[1]
    return order, br, plan_cost(d, order, br, closed)


def _alternate(d, order, closed, exact_orders):
    """From an order: optimal branches for it (DP), the best order for those branches (TSP),
    and again, until neither improves. Returns (order, branches, cost, rounds)."""
    order = np.asarray(order, dtype=np.int64)
    br, c = choose_branches(d, order, closed)
    n = len(order)
    rounds = 0
    for _ in range(20):
        rounds += 1
        r = _tsp_order(_selected_matrix(d, br), closed, None if exact_orders else min(1.0, 0.02 + 0.001 * n),
                       initial=order, exact=exact_orders)
        new_br, new_c = choose_branches(d, r.order, closed)
        if new_c < c - REL_TOL * max(1.0, abs(c)):
            order, br, c = r.order, new_br, new_c
        else:
            break
    return order, br, c, rounds


def solve_gtsp(costs, method: str = "heuristic", open_path: bool = False, time_limit: float | None = 10.0,
               restarts: int = 3, seed: int = 0) -> PlanResult:
    """Choose one branch per view and the order together.

    Parameters
    ----------
    costs : array_like (n, k, n, k)
        Branch-to-branch costs (s), e.g. from :func:`branch_cost_tensor`.
    method : {"heuristic", "exact", "brute_force"}
        See the module docstring.
    open_path : bool
        Open path with a free start instead of a closed tour.
    time_limit : float or None
        Seconds (exact: returns the best bound found when reached).
    restarts : int
        Heuristic: number of starting orders.
    seed : int
        Random seed of the heuristic's restarts.
    """
    t0 = time.perf_counter()
    d = _validate_tensor(costs)
    closed = not open_path
    tol = lambda c: REL_TOL * max(1.0, abs(c)) + 1e-9 * max(1.0, abs(c))  # noqa: E731
    full = d
    if method == "exact":
        # same optimum on fewer branches (see drop_dominated_branches)
        d, _ = drop_dominated_branches(d)
    # lower bound valid for every method: the best tour over cheapest branch pairs
    lb_res = solve_exact(_min_pair_matrix(d), open_path=open_path,
                         time_limit=None if time_limit is None else 0.5 * time_limit)
    lower = lb_res.lower_bound

    if method == "brute_force":
        order, br, c = _brute_force(d, closed)
        return PlanResult(order, br, plan_cost(d, order, br, closed), c, True, _elapsed(t0),
                          "brute_force")
    if method == "exact":
        # a good plan first: its cost lets the LP fix most variables
        h_order, h_br, h_cost, _ = _heuristic(d, closed, lb_res, None if time_limit is None else 0.3 * time_limit,
                                              restarts, seed)
        if h_cost - lower <= tol(h_cost):
            return PlanResult(h_order, h_br, h_cost, h_cost, True, _elapsed(t0), "exact",
                              {"solved_by": "heuristic"})
        left = None if time_limit is None else max(0.0, time_limit - (_elapsed(t0)))
        (order, br), c, bc_lb, info = _exact_program(d, closed, left, (h_order, h_br, h_cost))
        info["min_pair_bound"] = lower
        info["branches_live"] = int(np.isfinite(d).any(axis=(2, 3)).sum())
        c = plan_cost(full, order, br, closed)
        if c > h_cost:
            order, br, c = h_order, h_br, h_cost
        lb = min(max(lower, bc_lb), c)
        return PlanResult(order, br, c, lb, c - lb <= tol(c), _elapsed(t0), "exact", info)
    if method != "heuristic":
        raise ValueError(f"method: expected 'heuristic', 'exact' or 'brute_force', got {method!r}")

    order, br, c, rounds = _heuristic(d, closed, lb_res, time_limit, restarts, seed)
    optimal = c - lower <= tol(c)
    return PlanResult(order, br, c, min(lower, c), optimal, _elapsed(t0), "heuristic",
                      {"rounds": rounds, "min_pair_bound": lower})


def _heuristic(d, closed, lb_res, time_limit, restarts, seed):
    """:func:`solve_gtsp`'s heuristic from the cheapest-pair tour ``lb_res`` (its order is the
    first start, its bound the stopping test). Returns (order, branches, cost, rounds)."""
    t0 = time.perf_counter()
    n = d.shape[0]
    lower = lb_res.lower_bound
    tol = lambda c: REL_TOL * max(1.0, abs(c)) + 1e-9 * max(1.0, abs(c))  # noqa: E731
    rng = np.random.default_rng(seed)
    exact_orders = n <= 200
    starts = [lb_res.order]
    for _ in range(max(0, restarts - 1)):
        starts.append(rng.permutation(n))
    full = d
    # same optimum on fewer branches: the DP and re-insertion scan only live branches' costs
    d, _ = drop_dominated_branches(d)
    found = []
    rounds_total = 0
    for s_order in starts:
        order, br, c, rounds = _alternate(d, s_order, closed, exact_orders)
        rounds_total += rounds
        found.append((order, br, c))
        if min(f[2] for f in found) - lower <= tol(min(f[2] for f in found)):
            break
        if time_limit is not None and _elapsed(t0) > time_limit:
            break
    found.sort(key=lambda f: f[2])
    order, br, c = found[0]
    # iterated local search (views re-inserted with new branches, 2-opt, branches re-chosen,
    # double-bridge kicks): one chain from each start's plan, best first, sharing its own time
    # budget (separate chains escape each other's local optima better than one long chain)
    # the search's share counts from the heuristic's start, as the starts' time (the exact
    # solver calls this for its first upper bound and gains little from a longer search)
    search = min(2.0, 0.5 * time_limit) if time_limit is not None else 2.0
    search = max(0.0, search - (_elapsed(t0)))
    if c - lower > tol(c) and n >= 8:
        t_ils = time.perf_counter()
        for i, (o_i, _, _) in enumerate(found):
            left = search - (time.perf_counter() - t_ils)
            if left <= 0:
                break
            cand = _local_gtsp(d, o_i, closed, left / (len(found) - i), seed=seed + i,
                               lower=lower + tol(lower))
            if cand[2] < c:
                order, br, c = cand
            if c - lower <= tol(c):
                break
    d = full
    return order, br, plan_cost(d, order, br, closed), rounds_total


def _wrap(angle):
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def synthetic_branches(n_views: int, rng=None, utr_ranges=None, pa10_scale: float = 0.5) -> list:
    """Random views with IK-like branch families, a stand-in until :mod:`robots` supplies IK.

    Each view gets a random UTR configuration (uniform over
    :data:`planning.costs.UTR_JOINT_RANGES`) and a random PA-10 configuration (uniform over
    ``pa10_scale`` × its joint ranges). The UTR's second branch turns the rotary stage by π and
    mirrors the tube elevation about vertical as :meth:`robots.UTR.ik` does (θ3 + π, π − θ5, the
    X/Y stages shifted by the 200 mm arm), and the
    PA-10's 8 branches combine the usual shoulder (q1 + π, −q2, −q3), elbow (q2 + q3, −q3) and
    wrist (q4 + π, −q5, q6 + π) flips. The 2 × 8 combinations give 16 ``[UTR, PA-10]`` rows
    (11 joints, mm and rad) per view, as eq. 4.2 counts them.

    Returns
    -------
    list of numpy.ndarray, each (16, 11)
    """
    from .costs import PA10_JOINT_RANGES, UTR_JOINT_RANGES, random_configurations

    gen = np.random.default_rng(rng)
    utr = random_configurations(n_views, UTR_JOINT_RANGES if utr_ranges is None else utr_ranges, gen)
    pa = random_configurations(n_views, PA10_JOINT_RANGES * pa10_scale, gen)
    arm = 200.0
    utr2 = utr.copy()
    utr2[:, 2] = _wrap(utr[:, 2] + np.pi)
    utr2[:, 4] = np.pi - utr[:, 4]
    utr2[:, 0] = utr[:, 0] + 2.0 * arm * np.cos(utr[:, 2])
    utr2[:, 1] = utr[:, 1] + 2.0 * arm * np.sin(utr[:, 2])
    utr_b = [utr, utr2]
    pa_b = []
    for shoulder in (0, 1):
        for elbow in (0, 1):
            for wrist in (0, 1):
                q = pa.copy()
                if shoulder:
                    q[:, 0] = _wrap(q[:, 0] + np.pi)
                    q[:, 1] = -q[:, 1]
                    q[:, 2] = -q[:, 2]
                if elbow:
                    q[:, 1] = q[:, 1] + q[:, 2]
                    q[:, 2] = -q[:, 2]
                if wrist:
                    q[:, 3] = _wrap(q[:, 3] + np.pi)
                    q[:, 4] = -q[:, 4]
                    q[:, 5] = _wrap(q[:, 5] + np.pi)
                pa_b.append(q)
    views = []
    for i in range(n_views):
        rows = [np.concatenate([u[i], p[i]]) for u in utr_b for p in pa_b]
        views.append(np.array(rows))
    return views
