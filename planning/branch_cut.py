"""Branch and cut over the subtour LP with blossom cuts: the machinery of :mod:`planning.exact`
(proven-optimal tours) and of tour merging (:func:`merge_union`, the best tour of the union graph
of a few tours, used by :mod:`planning.local_search`).

It imports neither: primal heuristics (local search) come in as callables, so the solvers
depend on it in one direction (``tsp -> exact -> local_search -> branch_cut``).
"""

from __future__ import annotations

import heapq
import time

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import breadth_first_order, connected_components, maximum_flow

__all__ = ["merge_union"]

_X_EPS = 1e-6
#: a cut is added when violated by more than this
_VIOLATION = 1e-6


class _CutPool:
    """Cuts ``Σ_{T ∈ sets(k)} x(E(T)) <= rhs_k`` over city sets; subtour cuts have one set,
    combs a handle and their teeth. Valid for every tour, hence at every branch-and-cut node."""

    def __init__(self, n):
        self.n = n
        self.sets: list[np.ndarray] = []  # boolean city masks
        self.owner: list[int] = []  # cut of each set
        self.rhs: list[float] = []
        self.kinds: list[str] = []
        self.keys: set[bytes] = set()
        self._cache = None  # (edge key, n_cuts, rows)

    def __len__(self):
        return len(self.rhs)

    def add_subtour(self, mask) -> bool:
        mask = np.asarray(mask, dtype=bool)
        if mask.sum() > self.n // 2:
            mask = ~mask  # x(δ(S)) >= 2 is the same cut for S and its complement
        size = int(mask.sum())
        if size < 3:
            return False  # |S| <= 2: implied by the degree constraints and x <= 1
        key = b"S" + np.packbits(mask).tobytes()
        if key in self.keys:
            return False
        self.keys.add(key)
        self._append([mask], float(size - 1), "subtour")
        return True

    def add_comb(self, handle, teeth) -> bool:
        teeth = [np.asarray(t, dtype=bool) for t in teeth]
        if len(teeth) < 3 or len(teeth) % 2 == 0:
            return False
        handle = np.asarray(handle, dtype=bool)
        key = b"C" + np.packbits(handle).tobytes() + b"".join(sorted(np.packbits(t).tobytes() for t in teeth))
        if key in self.keys:
            return False
        self.keys.add(key)
        rhs = handle.sum() + sum(int(t.sum()) - 1 for t in teeth) - (len(teeth) + 1) // 2
        self._append([handle] + teeth, float(rhs), "comb")
        return True

    def _append(self, masks, rhs, kind):
        k = len(self.rhs)
        self.sets.extend(masks)
        self.owner.extend([k] * len(masks))
        self.rhs.append(rhs)
        self.kinds.append(kind)

    def rows(self, ei, ej, key) -> sparse.csr_matrix:
        """Coefficient rows of all cuts on the edges ``(ei, ej)`` (cached per edge set ``key``)."""
        start = 0
        parts = []
        if self._cache is not None and self._cache[0] == key:
            start = self._cache[1]
            parts = [self._cache[2]]
        if start < len(self.rhs):
            first_set = self.owner.index(start)
            b = np.array(self.sets[first_set:])
            inside = sparse.csr_matrix((b[:, ei] & b[:, ej]).astype(np.float64))
            own = np.asarray(self.owner[first_set:]) - start
            agg = sparse.csr_matrix((np.ones(len(own)), (own, np.arange(len(own)))),
                                    shape=(len(self.rhs) - start, len(own)))
            parts.append((agg @ inside).tocsr())
        if not parts:
            rows = sparse.csr_matrix((0, len(ei)))
        else:
            rows = parts[0] if len(parts) == 1 else sparse.vstack(parts).tocsr()
        self._cache = (key, len(self.rhs), rows)
        return rows

    def dual_matrix(self, w) -> np.ndarray:
        """``Σ_k w_k Σ_{T ∈ sets(k)} [i ∈ T][j ∈ T]`` as a dense ``(n, n)`` matrix."""
        w = np.asarray(w, dtype=float)
        if not len(w) or not np.any(w != 0):
            return np.zeros((self.n, self.n))
        own = np.asarray(self.owner)
        ws = w[own[own < len(w)]]
        sel = np.flatnonzero(ws != 0)
        b = np.array([self.sets[i] for i in sel], dtype=np.float64)
        return (b.T * ws[sel]) @ b


def _degree_matrix(n, ei, ej):
    e = len(ei)
    rows = np.concatenate([ei, ej])
    cols = np.concatenate([np.arange(e), np.arange(e)])
    return sparse.csr_matrix((np.ones(2 * e), (rows, cols)), shape=(n, e))


def _components(n, ei, ej, x, thresh):
    keep = x > thresh
    g = sparse.csr_matrix((np.ones(keep.sum()), (ei[keep], ej[keep])), shape=(n, n))
    return connected_components(g, directed=False)


def _min_cut_sets(n, ei, ej, x, max_sets=50, below=2.0, with_paths=False, max_flows=None):
    """City sets with x(δ(S)) < ``below`` (2: the violated subtour cuts) from max-flow minimum
    cuts on the support graph with x_e = 1 edges contracted (which hides no violated cut).
    ``with_paths`` also returns the contracted paths of 3 or more cities. ``max_flows`` limits the
    flows to that many sinks (evenly spread over the supernodes; the rest are skipped): a
    heuristic separation, cheaper by as much (any set of valid cuts gives a valid bound)."""
    one = x > 1.0 - _X_EPS
    nsup, label = connected_components(
        sparse.csr_matrix((np.ones(one.sum()), (ei[one], ej[one])), shape=(n, n)), directed=False
    )
    found = []
    if with_paths:
        sizes = np.bincount(label, minlength=nsup)
        found.extend(label == s for s in np.flatnonzero(sizes >= 3))
    if nsup <= 2:
        return found
    frac = (x > _X_EPS) & ~one
    a, b, w = label[ei[frac]], label[ej[frac]], x[frac]
    keep = a != b
    a, b, w = a[keep], b[keep], w[keep]
    scale = 1_000_000
    cap = np.rint(w * scale).astype(np.int64)
    g = sparse.coo_matrix((np.concatenate([cap, cap]), (np.concatenate([a, b]), np.concatenate([b, a]))),
                          shape=(nsup, nsup)).tocsr()
    g.sum_duplicates()
    g = g.astype(np.int32)
    seen = set()
    threshold = int(below * scale * (1.0 - 1e-6))
    # each supernode's cut value is known without a flow: check those first
    sinks = np.arange(1, nsup)
    if max_flows is not None and len(sinks) > max_flows:
        sinks = sinks[np.random.default_rng(len(ei) + nsup).permutation(len(sinks))[:max_flows]]
    for t in sinks.tolist():
        res = maximum_flow(g, 0, t)
        if res.flow_value >= threshold:
            continue
        resid = g - res.flow
        resid.data = np.maximum(resid.data, 0)
        resid.eliminate_zeros()
        reach = np.zeros(nsup, dtype=bool)
        reach[breadth_first_order(resid, 0, directed=True, return_predecessors=False)] = True
        key = reach.tobytes()
        if key in seen:
            continue
        seen.add(key)
        found.append(reach[label])
        if len(found) >= max_sets:
            break
    return found


def _blossoms(n, ei, ej, x):
    """Blossom cuts by the odd-component heuristic: each connected component H of the fractional
    edges (0 < x_e < 1) whose boundary holds an odd number t >= 3 of x_e = 1 edges (the teeth)
    gives the comb ``x(E(H)) + Σ x(T_j) <= |H| + (t − 1)/2``, violated by about
    ``1 − x(δ(H) \\ T)``. Teeth sharing an outside city are dropped and the city joins H (the
    parity is kept). Returns a list of (handle mask, [tooth masks])."""
    frac = (x > _X_EPS) & (x < 1.0 - _X_EPS)
    if not frac.any():
        return []
    ncomp, lab = _components(n, ei[frac], ej[frac], np.ones(int(frac.sum())), 0.5)
    sizes = np.bincount(lab, minlength=ncomp)
    one = np.flatnonzero(x >= 1.0 - _X_EPS)
    found = []
    for c in np.flatnonzero(sizes >= 2):
        handle = lab == c
        for _ in range(4):  # a shared outside city joins the handle; repeat until teeth disjoint
            ins_i, ins_j = handle[ei[one]], handle[ej[one]]
            tooth = one[ins_i ^ ins_j]
            outside = np.where(handle[ei[tooth]], ej[tooth], ei[tooth])
            counts = np.bincount(outside, minlength=n)
            shared = np.flatnonzero(counts >= 2)
            if not shared.size:
                break
            handle = handle.copy()
            handle[shared] = True
        else:
            continue
        t = len(tooth)
        if t < 3 or t % 2 == 0:
            continue
        in_h = handle[ei] & handle[ej]
        lhs = float(x[in_h].sum() + x[tooth].sum())
        rhs = handle.sum() + (t - 1) // 2
        if lhs <= rhs + _VIOLATION:
            continue
        teeth = []
        for e in tooth:
            m = np.zeros(n, dtype=bool)
            m[[ei[e], ej[e]]] = True
            teeth.append(m)
        found.append((handle, teeth))
    return found


def _tour_from_edges(n, ei, ej):
    nbr = [[] for _ in range(n)]
    for a, b in zip(ei.tolist(), ej.tolist()):
        nbr[a].append(b)
        nbr[b].append(a)
    tour = [0]
    prev, cur = -1, 0
    for _ in range(n - 1):
        nxt = nbr[cur][0] if nbr[cur][0] != prev else nbr[cur][1]
        tour.append(nxt)
        prev, cur = cur, nxt
    return np.array(tour)


def _greedy_tour(m, ei, ej, priority):
    """A tour from edges taken greedily in order of ``priority`` (highest first), skipping those
    that would give a city a third edge or close a cycle early, the fragments then joined
    nearest end first. With LP values as priorities this rounds the LP point to a tour."""
    n = m.shape[0]
    parent = np.arange(n)

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    deg = np.zeros(n, dtype=np.int64)
    adj = [[] for _ in range(n)]
    taken = 0
    for e in np.argsort(-priority, kind="stable").tolist():
        a, b = int(ei[e]), int(ej[e])
        if deg[a] >= 2 or deg[b] >= 2:
            continue
        ra, rb = find(a), find(b)
        if ra == rb:
            continue
        parent[ra] = rb
        deg[a] += 1
        deg[b] += 1
        adj[a].append(b)
        adj[b].append(a)
        taken += 1
        if taken == n - 1:
            break
    # walk the fragments (paths), joining each path's end to the nearest free end of another
    visited = np.zeros(n, dtype=bool)
    tour = []
    ends = [v for v in range(n) if deg[v] < 2]
    cur = ends[0] if ends else 0
    while len(tour) < n:
        prev = -1
        while True:  # walk one path from its end `cur`
            tour.append(cur)
            visited[cur] = True
            nxt = [v for v in adj[cur] if v != prev and not visited[v]]
            if not nxt:
                break
            prev, cur = cur, nxt[0]
        if len(tour) == n:
            break
        free = np.array([v for v in ends if not visited[v]])
        cur = int(free[np.argmin(m[tour[-1], free])])
    return np.asarray(tour, dtype=np.int64)


class _LP:
    """The LP over a fixed edge list: degree equations, the pool's cuts (added as rows when
    they appear), per-edge bounds; warm-started between solves where SciPy's HiGHS bindings
    exist (:class:`planning._lp.RowLP`), else solved from scratch (``warm=False`` forces that)."""

    def __init__(self, m, n, ei, ej, pool: _CutPool, warm: bool = True):
        from ._lp import RowLP

        self.n, self.ei, self.ej, self.pool = n, ei, ej, pool
        self.cost = m[ei, ej]
        self.key = (len(ei), hash(ei.tobytes()), hash(ej.tobytes()))
        self.lp = RowLP(self.cost, _degree_matrix(n, ei, ej), np.full(n, 2.0), np.full(n, 2.0), warm=warm)
        self.n_cuts = 0

    def solve(self, lo=None, hi=None):
        """Returns (status, x, objective, reduced costs on the edges, degree duals, cut duals);
        status 0 solved, 2 infeasible."""
        rows = self.pool.rows(self.ei, self.ej, self.key)
        if rows.shape[0] > self.n_cuts:
            rhs = np.asarray(self.pool.rhs[self.n_cuts:], dtype=np.float64)
            self.lp.add_rows(rows[self.n_cuts:], np.full(len(rhs), -np.inf), rhs)
            self.n_cuts = rows.shape[0]
        status, x, obj, duals, _ = self.lp.solve(lo, hi)
        if status == 2:
            return 2, None, np.inf, None, None, None
        u, w = duals[: self.n], np.minimum(duals[self.n:], 0.0)
        rc = self.cost - u[self.ei] - u[self.ej]
        if rows.shape[0]:
            rc -= rows.T @ w
        return 0, x, obj, rc, u, w


def _separate(n, ei, ej, x, pool: _CutPool, exact_subtours=True, max_flows=None) -> int:
    """Add violated cuts for the LP point ``x``; returns how many were added."""
    added = 0
    ncomp, lab = _components(n, ei, ej, x, _X_EPS)
    if ncomp > 1:
        for k in range(ncomp):
            added += pool.add_subtour(lab == k)
    elif exact_subtours:
        for s in _min_cut_sets(n, ei, ej, x, max_flows=max_flows):
            added += pool.add_subtour(s)
    for handle, teeth in _blossoms(n, ei, ej, x):
        added += pool.add_comb(handle, teeth)
    return added


def _dense_reduced_costs(m, u, pool: _CutPool, w):
    rc = m - u[:, None] - u[None, :] - pool.dual_matrix(w)
    np.fill_diagonal(rc, np.inf)
    return rc


def _branch_and_cut(m, fi, fj, lo0, pool, lb, best, ub, rc_root, deadline, node_rounds, primal, log,
                    node_flows=None):
    """Best-first branch and cut over the edges ``(fi, fj)`` from the root bound ``lb`` and the
    incumbent ``best`` (cost ``ub``); ``rc_root`` are the root LP's reduced costs on those edges
    (root fixing against the improving incumbent), ``primal(nodes, x, lp)`` an optional primal
    heuristic returning a tour or None; ``node_flows`` limits the max-flow separation at the
    nodes (see :func:`_min_cut_sets`). Returns (best tour, lower bound, nodes, timed out)."""
    n = m.shape[0]
    tol = 1e-9 * max(1.0, ub)
    out_of_time = lambda: deadline is not None and time.perf_counter() > deadline  # noqa: E731
    lp = _LP(m, n, fi, fj, pool)

    def improve(tour, heap, what):
        """A cheaper tour becomes the incumbent and prunes the open nodes it beats."""
        nonlocal best, ub
        z = float(m[tour, np.roll(tour, -1)].sum())
        if z >= ub - tol:
            return heap
        best, ub = tour, z
        log(f"node {nodes}: {what} {ub:.6f}")
        heap = [h for h in heap if h[0] < ub - tol]
        heapq.heapify(heap)
        return heap

    counter = 0
    heap = [(lb, counter, lo0, np.ones(len(fi)))]
    nodes = 0
    timed_out = False
    while heap:
        bound, _, lo, hi = heapq.heappop(heap)
        if bound >= ub - tol:
            heap.clear()
            break
        if out_of_time():
            heapq.heappush(heap, (bound, -1, lo, hi))
            timed_out = True
            break
        nodes += 1
        # root reduced-cost fixing against the incumbent, which may have improved since
        lo = np.where(rc_root < -(ub - lb + tol), 1.0, lo)
        hi = np.where((rc_root > ub - lb + tol) & (lo == 0), 0.0, hi)
        obj = bound
        x = None
        pruned = False
        for _round in range(node_rounds):
            status, x, obj, rc_e, u, w = lp.solve(lo, hi)
            if status == 2 or obj >= ub - tol:
                pruned = True
                break
            # exact (max-flow) subtour separation once per node: later rounds re-check only
            # connectivity and blossoms, which is where most of a node's bound comes from
            if not _separate(n, fi, fj, x, pool, exact_subtours=_round == 0, max_flows=node_flows):
                break
        else:
            status, x, obj, rc_e, u, w = lp.solve(lo, hi)
            pruned = status == 2 or obj >= ub - tol
        if pruned:
            continue
        integral = np.all((x < _X_EPS) | (x > 1.0 - _X_EPS))
        if integral:
            ncomp, _ = _components(n, fi, fj, x, 0.5)
            if ncomp == 1:
                sel = x > 0.5
                heap = improve(_tour_from_edges(n, fi[sel], fj[sel]), heap, "new tour")
                continue
            # integral but disconnected: the components are cuts (rounds ran out)
            _separate(n, fi, fj, x, pool)
            counter += 1
            heapq.heappush(heap, (obj, counter, lo, hi))
            continue
        tour = None if primal is None else primal(nodes, x, lp)
        if tour is not None:
            heap = improve(tour, heap, "heuristic tour")
            if obj >= ub - tol:
                continue
        # local reduced-cost fixing against the incumbent
        node_gap = ub - obj
        lo = lo.copy()
        hi = hi.copy()
        hi[(rc_e > node_gap + tol) & (lo == 0)] = 0.0
        lo[(rc_e < -(node_gap + tol)) & (hi == 1)] = 1.0
        frac = np.flatnonzero((x > _X_EPS) & (x < 1.0 - _X_EPS))
        score = np.abs(x[frac] - 0.5) - 1e-3 * lp.cost[frac] / max(1e-12, lp.cost.max())
        e = int(frac[np.argmin(score)])
        for value in (1.0, 0.0):
            clo, chi = lo.copy(), hi.copy()
            clo[e] = chi[e] = value
            counter += 1
            heapq.heappush(heap, (obj, counter, clo, chi))
        if nodes % 20 == 0:
            log(f"node {nodes}: bound {obj:.6f}, open {len(heap)}, cuts {len(pool)}")
    lower = ub if not heap else min(ub, min(h[0] for h in heap))
    return best, lower, nodes, timed_out


def merge_union(m: np.ndarray, tours, time_limit: float | None = None, node_rounds: int = 6,
                fix_common: bool = False, polish=None, polish_kicks: int | None = None,
                node_flows: int | None = 30, verbose: bool = False):
    """Best tour of the graph formed by the edges of ``tours`` (tour merging, as Applegate,
    Bixby, Chvátal and Cook's, here by branch and cut on that sparse graph).

    Good tours of one instance share most edges and differ in small regions; the union of their
    edges is a sparse graph (a few more edges than cities) that holds them all, so its best tour
    is never worse than the best of them and often better than any, taking each region from
    whichever tour (or mix of tours) does it best. The LP is the subtour LP with blossoms over the
    union edges only, so it is small and fast.

    Parameters
    ----------
    m : numpy.ndarray (n, n)
        Symmetric costs (s), zero diagonal.
    tours : sequence of array_like
        Closed tours (permutations of ``0..n-1``).
    time_limit : float, optional
        Seconds; when reached the best tour found so far is returned.
    node_rounds : int
        Cutting rounds per branch-and-cut node.
    fix_common : bool
        Keep the edges that every tour uses (a restriction that makes the search faster; the
        result is then the best tour of the union graph through all common edges).
    polish : callable ``(initial_tour, kicks, seed) -> tour``, optional
        Local search that polishes rounded LP points at nodes 1, 2, 4, ... (a primal heuristic;
        :func:`planning.local_search.merge_tours` passes its iterated local search).  None: no polishing.
    polish_kicks : int, optional
        Kicks of each polish (default ``n // 2``, 0 for none).
    node_flows : int, optional
        Max-flow sinks of the subtour separation at branch-and-cut nodes (None: all, exact).
    verbose : bool
        Print progress.

    Returns
    -------
    (tour, info)
        ``tour`` is optimal over the union graph unless ``info["timed_out"]``; its cost is at
        most the cheapest input tour's.
    """
    t0 = time.perf_counter()
    deadline = None if time_limit is None else t0 + float(time_limit)
    n = m.shape[0]
    polish_kicks = n // 2 if polish_kicks is None else int(polish_kicks)
    log = (lambda *a: print("[merge %.2fs]" % (time.perf_counter() - t0), *a)) if verbose else (lambda *a: None)
    tours = [np.asarray(t, dtype=np.int64) for t in tours]
    if not tours:
        raise ValueError("tours: expected at least one tour")
    for t in tours:
        if t.shape != (n,) or not np.array_equal(np.sort(t), np.arange(n)):
            raise ValueError(f"tours: expected permutations of 0..{n - 1}")
    costs = [float(m[t, np.roll(t, -1)].sum()) for t in tours]
    k = int(np.argmin(costs))
    best, ub = tours[k], costs[k]
    keys = np.unique(np.concatenate([np.minimum(t, np.roll(t, -1)) * n + np.maximum(t, np.roll(t, -1))
                                     for t in tours]))
    fi, fj = keys // n, keys % n
    info = {"union_edges": int(len(fi)), "best_input": ub}
    if len(fi) == n:  # all tours are the same cycle
        return best, info
    tol = 1e-9 * max(1.0, ub)
    pool = _CutPool(n)
    lp = _LP(m, n, fi, fj, pool)
    lo_common = np.zeros(len(fi))
    if fix_common:
        count = np.zeros(len(fi), dtype=np.int64)
        for t in tours:
            count += np.isin(keys, np.minimum(t, np.roll(t, -1)) * n + np.maximum(t, np.roll(t, -1)))
        lo_common = (count == len(tours)).astype(float)
    rounds = 0
    while True:
        rounds += 1
        status, x, lb, rc_e, u, w = lp.solve(lo_common)
        if status != 0 or deadline is not None and time.perf_counter() > deadline:
            break
        added = _separate(n, fi, fj, x, pool)
        log(f"LP {lb:.6f}: +{added} cuts ({len(pool)})")
        if not added or lb >= ub - tol:
            break
    info.update({"lp_rounds": rounds, "lp_bound": float(lb)})
    if status != 0 or lb >= ub - tol:
        info.update({"nodes": 0, "timed_out": deadline is not None and time.perf_counter() > deadline})
        return best, info
    # reduced-cost fixing is valid here too: within the union graph
    gap = ub - lb
    lo0 = np.maximum(lo_common, (rc_e < -(gap + tol)).astype(float))
    def primal(nodes, x, lp):
        # at nodes 1, 2, 4, ...: the LP point rounded to a tour and polished by a short local
        # search (a time-limited merge then still gains where the LP is nearly integral)
        if nodes & (nodes - 1) or polish is None or polish_kicks <= 0:
            return None
        pri = x - 1e-3 * lp.cost / max(1e-12, lp.cost.max())
        return polish(_greedy_tour(m, fi, fj, pri), polish_kicks, nodes)

    best, lower, nodes, timed_out = _branch_and_cut(m, fi, fj, lo0, pool, lb, best, ub, rc_e, deadline,
                                                    node_rounds, primal, log, node_flows=node_flows)
    info.update({"nodes": nodes, "timed_out": timed_out, "cuts": len(pool)})
    log(f"done: {nodes} nodes, tour {float(m[best, np.roll(best, -1)].sum()):.6f}")
    return best, info
