"""Iterated Lin–Kernighan search and tour merging on a symmetric cost matrix (Warp kernel
driver).

The search itself is :func:`kernels.tsp_local.ils_kernel`: each chain starts from a
nearest-neighbour (or given) tour, descends with 2-opt, Or-opt and Lin–Kernighan moves (chains of
sequential 3-opt sub-moves) over candidate lists, then repeats kick (double bridge, local or
between cities near in space) + descent, keeping its best tour. Candidates are by default the 6
alpha-nearest cities of each (Helsgaun's alpha-nearness from a Held–Karp 1-tree ascent,
:func:`alpha_neighbour_lists`), else the cheapest, or lists given by the caller. On the CPU the
chains run as separate launches from a thread pool (Warp CPU launches are serial and release the
GIL), on CUDA as one launch. Time limits are honoured between launches of ``round_kicks`` kicks.

With a time limit (n >= 100) the search runs in rounds: several chains from different starts,
then their best tours are *merged* (:func:`planning.exact.merge_tours`: the best tour of the
graph of their edges, by branch and cut on that sparse graph); the next round's chains start from
the merged tour and are merged with it again. Good tours differ in small regions, so the merged
tour takes each region from whichever tour does it best.

When the optional ``fast-tsp`` package (MIT licence) is installed it is run first on the
matrix rounded to 16-bit integers, and its tour seeds the chains, which then polish it on the
exact floating-point costs.
"""

from __future__ import annotations

import time

import numpy as np

from cbct.device import cpu_parallel_map, cpu_workers, resolve_device

from .branch_cut import merge_union
from .tours import held_karp_tour, nearest_neighbour_tour

__all__ = ["local_search_tour", "merge_tours", "neighbour_lists", "alpha_neighbour_lists", "fast_tsp_available"]


def fast_tsp_available() -> bool:
    """True when the optional ``fast_tsp`` package can be imported."""
    try:
        import fast_tsp  # noqa: F401
    except ImportError:
        return False
    return True


def neighbour_lists(costs: np.ndarray, k: int) -> np.ndarray:
    """``(n, k)`` int32: the ``k`` cheapest other cities of each city, cheapest first."""
    n = costs.shape[0]
    k = max(1, min(int(k), n - 1))
    c = costs.copy()
    np.fill_diagonal(c, np.inf)
    part = np.argpartition(c, k - 1, axis=1)[:, :k]
    vals = np.take_along_axis(c, part, axis=1)
    order = np.argsort(vals, axis=1, kind="stable")
    return np.ascontiguousarray(np.take_along_axis(part, order, axis=1).astype(np.int32))



def alpha_neighbour_lists(costs: np.ndarray, k: int, iterations: int = 100, k_graph: int = 10):
    """``(n, k)`` int32 candidate lists by Helsgaun's alpha-nearness (LKH), and a lower bound.

    A subgradient ascent on Held and Karp's 1-tree bound (node 0 special; the spanning trees on
    the ``k_graph`` nearest-neighbour graph) gives node penalties ``pi``; on the transformed
    costs ``c_ij + pi_i + pi_j`` the alpha value of an edge is how much the minimum 1-tree grows
    when it must contain that edge: the cost less the largest edge on the tree path between its
    ends, which is the single-linkage cophenetic distance (``scipy.cluster.hierarchy``). Optimal
    tour edges have small alpha: on UTR move-time instances the 5 alpha-nearest cover nearly all
    of them, where the 8–10 cheapest are needed. Ties are broken by cost.

    Returns
    -------
    (lists, lower_bound) : ((n, k) int32, float)
        Candidates best first; the best 1-tree bound found (s), a valid lower bound on every tour.
    """
    from scipy import sparse
    from scipy.sparse.csgraph import minimum_spanning_tree

    n = costs.shape[0]
    k = max(1, min(int(k), n - 1))
    if n < 5:
        return neighbour_lists(costs, k), 0.0
    nb = neighbour_lists(costs, min(int(k_graph), n - 1))
    a = np.repeat(np.arange(n), nb.shape[1])
    b = nb.ravel().astype(np.int64)
    key = np.unique(np.minimum(a, b) * n + np.maximum(a, b))
    ei, ej = key // n, key % n
    inner = (ei != 0) & (ej != 0)
    ei, ej = ei[inner], ej[inner]
    base = costs[ei, ej]
    pi = np.zeros(n)
    best_lb, best_pi = -np.inf, pi
    step = 0.01 * float(base.mean())
    shift = 1.0 + float(costs.max())  # keeps tree weights positive (zero entries are "no edge")
    for it in range(int(iterations)):
        w = base + pi[ei] + pi[ej]
        tree = minimum_spanning_tree(sparse.csr_matrix((w + shift, (ei, ej)), shape=(n, n))).tocoo()
        if tree.nnz != n - 2:
            break  # the candidate graph is disconnected: keep the last complete bound
        deg = np.bincount(tree.row, minlength=n) + np.bincount(tree.col, minlength=n)
        r0 = costs[0] + pi + pi[0]
        r0[0] = np.inf
        two = np.argpartition(r0, 1)[:2]
        deg[two] += 1
        deg[0] = 2
        lb = float(tree.data.sum() - shift * (n - 2) + r0[two].sum() - 2.0 * pi.sum())
        if lb > best_lb:
            best_lb, best_pi = lb, pi.copy()
        v = deg - 2
        if not v.any():
            break  # the 1-tree is a tour
        pi = pi + step * v
        if it % 10 == 9:
            step *= 0.7
    alpha = _alpha_values(costs, best_pi)
    order = np.lexsort((costs, alpha), axis=1)[:, :k]
    return np.ascontiguousarray(order.astype(np.int32)), float(best_lb)


def _alpha_values(costs: np.ndarray, pi: np.ndarray) -> np.ndarray:
    """Alpha-nearness of every edge on the costs ``c_ij + pi_i + pi_j``: the increase of the
    minimum 1-tree (node 0 special) when the edge must be in it; inf on the diagonal."""
    from scipy.cluster.hierarchy import cophenet, linkage
    from scipy.spatial.distance import squareform

    n = costs.shape[0]
    cp = costs + pi[:, None] + pi[None, :]
    sub = cp[1:, 1:]
    # the largest edge on the minimum spanning tree path between two nodes is their
    # single-linkage merge height (shifted so that all distances are positive)
    lift = 1.0 - float(sub.min())
    d = sub + lift
    np.fill_diagonal(d, 0.0)
    beta = squareform(cophenet(linkage(squareform(d, checks=False), method="single"))) - lift
    alpha = np.empty((n, n))
    alpha[1:, 1:] = sub - beta
    # node 0 keeps its two cheapest edges: another edge replaces the second cheapest
    r0 = cp[0].copy()
    r0[0] = np.inf
    second = np.partition(r0, 1)[1]
    alpha[0, :] = alpha[:, 0] = np.maximum(cp[0] - second, 0.0)
    np.fill_diagonal(alpha, np.inf)
    return alpha


def _fast_tsp_tour(costs: np.ndarray, seconds: float):
    import fast_tsp

    top = float(costs.max())
    scale = 65000.0 / top if top > 0 else 1.0
    ints = np.rint(costs * scale).astype(np.int64)
    np.fill_diagonal(ints, 0)
    ints = np.maximum(ints, ints.T)  # exact symmetry after rounding
    tour = fast_tsp.find_tour(ints, duration_seconds=max(0.05, float(seconds)), max_threads=None)
    return np.asarray(tour, dtype=np.int64)


def _cost(costs, tour):
    return float(costs[tour, np.roll(tour, -1)].sum())


def local_search_tour(costs: np.ndarray, time_limit: float | None = 1.0, initial_tour=None, seed: int = 0,
                      kicks: int | None = None, chains: int | None = None, k_neighbours: int = 6,
                      use_fast_tsp: bool = True, round_kicks: int | None = None, neighbours=None,
                      k_deep: int = 6, lk_steps: int = 10, merge: bool | None = None,
                      merge_chains: int = 4, merge_after: float = 0.75, kick_segment: int = 50,
                      candidates: str = "alpha", merge_rounds: int = 2, device=None):
    """Best closed tour found by iterated local search, optionally followed by tour merging.

    Parameters
    ----------
    costs : numpy.ndarray (n, n)
        Symmetric, validated costs with a zero diagonal.
    time_limit : float or None
        Wall-clock budget in seconds. ``None`` runs exactly ``kicks`` kicks per chain.
    initial_tour : array_like, optional
        Starting tour (else nearest neighbour, or fast-tsp's tour when available).
    seed : int
        Random seed of the kicks.
    kicks : int, optional
        Kicks per chain (default: until the time limit; ``50·n`` when ``time_limit`` is None).
    chains : int, optional
        Independent chains (default: the CPU worker count on CPU, 64 on CUDA).
    k_neighbours : int
        Neighbour-list length of the moves.
    use_fast_tsp : bool
        Seed with the optional fast-tsp package when installed (half of the time budget).
    round_kicks : int, optional
        Kicks per launch between time checks.
    k_deep : int
        Candidates tried for the third exchange of the 3-opt sub-moves of Lin–Kernighan moves
        (0: 2-opt and Or-opt only).
    lk_steps : int
        Most 3-opt sub-moves of one Lin–Kernighan move (1: plain sequential 3-opt).
    neighbours : array_like (n, k), optional
        Candidate lists of the moves (each row a city's candidates, best first); default the
        ``k_neighbours`` cheapest cities. The exact solver passes LP reduced-cost neighbours.
    merge : bool, optional
        Merge the chains' best tours at the end (:func:`merge_tours`: the best
        tour of the graph of their edges). Default: with a time limit and n >= 100.
    merge_chains : int
        Chains when merging and ``chains`` is not given (diverse tours to merge).
    merge_after : float
        Fraction of each round's time given to the chains; merging gets the rest.
    merge_rounds : int
        Rounds of chains + merge when merging; the chains of later rounds start from the
        merged tour and the next merge includes it.
    kick_segment : int
        Longest segment (cities) of a local double-bridge kick.
    candidates : str
        ``"nearest"`` (the ``k_neighbours`` cheapest cities) or ``"alpha"``
        (:func:`alpha_neighbour_lists`); ignored when ``neighbours`` is given.
    device : str, optional
        Warp device (None: CUDA if present, else CPU).

    Returns
    -------
    (tour, info) : (numpy.ndarray of int64, dict)
    """
    t0 = time.perf_counter()
    costs = np.ascontiguousarray(costs, dtype=np.float64)
    n = costs.shape[0]
    info = {"seeded_by": "nearest"}
    if n <= 3:
        return np.arange(n), info
    start = None
    if initial_tour is not None:
        start = np.asarray(initial_tour, dtype=np.int64)
        info["seeded_by"] = "given"
    elif use_fast_tsp and fast_tsp_available() and n > 3:
        budget = 0.5 * time_limit if time_limit is not None else min(2.0, 0.002 * n)
        start = _fast_tsp_tour(costs, budget)
        info["seeded_by"] = "fast-tsp"
        info["fast_tsp_cost"] = _cost(costs, start)
    if start is None:
        start = nearest_neighbour_tour(costs, 0)
    if n < 8:
        # too small for the kernel's moves (and trivial for dynamic programming)
        info["seeded_by"] = "held_karp"
        return held_karp_tour(costs)[0], info

    if merge is None:
        merge = time_limit is not None and kicks is None and n >= 100
    merge = bool(merge) and n >= 12
    rounds = max(1, int(merge_rounds)) if merge else 1
    if merge and chains is None:
        chains = merge_chains
    if neighbours is None and candidates == "alpha":
        # once for all rounds
        neighbours = alpha_neighbour_lists(costs, k_neighbours)[0]
    tour, tour_cost = start, _cost(costs, start)
    starts = "given" if initial_tour is not None else "nearest"
    info["merges"] = []
    total_kicks = 0
    for r in range(rounds):
        ils_limit = time_limit
        if merge and time_limit is not None:
            # this round's share of the time left; merging gets the part after merge_after
            left = time_limit - (time.perf_counter() - t0)
            ils_limit = merge_after * left / (rounds - r)
        tours, tour_costs, run = _ils_chains(costs, tour, ils_limit, seed + 7919 * r, kicks, chains, k_neighbours,
                                             round_kicks, neighbours, k_deep, lk_steps, kick_segment,
                                             device, starts, candidates)
        total_kicks += run["kicks_per_chain"]
        info.update(run)
        c = int(np.argmin(tour_costs))
        if r == 0 or tour_costs[c] < tour_cost:
            tour, tour_cost = tours[c].astype(np.int64), float(tour_costs[c])
        if merge and len(tours) > 1:
            left = None
            if time_limit is not None:
                left = (time_limit - (time.perf_counter() - t0)) / (rounds - r)
            parents = np.vstack([tours.astype(np.int64), tour[None, :]]) if r > 0 else tours.astype(np.int64)
            merged, minfo = merge_tours(costs, parents, time_limit=left, fix_common=True, device=device)
            z = _cost(costs, merged)
            info["merges"].append({"best_parent_cost": float(min(tour_cost, tour_costs.min())), "cost": z,
                                   "union_edges": minfo["union_edges"], "nodes": minfo.get("nodes", 0),
                                   "timed_out": bool(minfo.get("timed_out", False))})
            if z < tour_cost:
                tour, tour_cost = merged, z
        # later rounds start every chain from the incumbent (their kicks differ by seed)
        starts = "given"
    info["kicks_per_chain"] = total_kicks
    info["tracked_cost"] = tour_cost
    return tour, info


def merge_tours(m: np.ndarray, tours, time_limit: float | None = None, node_rounds: int = 6,
                fix_common: bool = False, polish_kicks: int | None = None, node_flows: int | None = 30,
                device=None, verbose: bool = False):
    """Best tour of the graph formed by the edges of ``tours`` (tour merging), with rounded LP
    points polished by this module's local search: :func:`planning.branch_cut.merge_union` with
    ``polish`` set.  ``device`` is the Warp device of that local search; the other parameters and
    the ``(tour, info)`` result are :func:`~planning.branch_cut.merge_union`'s.
    """

    def polish(initial_tour, kicks, seed):
        tour, _ = local_search_tour(m, time_limit=None, kicks=kicks, chains=1, merge=False, seed=seed,
                                    initial_tour=initial_tour, use_fast_tsp=False, device=device)
        return tour

    return merge_union(m, tours, time_limit=time_limit, node_rounds=node_rounds, fix_common=fix_common,
                       polish=polish, polish_kicks=polish_kicks, node_flows=node_flows, verbose=verbose)


def _ils_chains(costs, start, time_limit, seed, kicks, chains, k_neighbours, round_kicks, neighbours, k_deep,
                lk_steps, kick_segment, device, starts="given", candidates="nearest"):
    """Run the kernel's chains from ``start``; returns (every chain's best tour (chains, n),
    their costs, info)."""
    t0 = time.perf_counter()
    n = costs.shape[0]
    import kernels.tsp_local
    from cbct.device import init_warp
    from kernels.tsp_local import ils_kernel

    wp = init_warp()
    dev = resolve_device(device)
    # compile/load once here, not concurrently from the launch threads
    wp.load_module(kernels.tsp_local, device=dev)
    on_cpu = dev == "cpu"
    if chains is None:
        chains = cpu_workers() if on_cpu else 64
    chains = max(1, int(chains))
    if neighbours is not None:
        neigh = np.ascontiguousarray(neighbours, dtype=np.int32)
        if neigh.ndim != 2 or neigh.shape[0] != n or neigh.min() < 0 or neigh.max() >= n:
            raise ValueError(f"neighbours: expected an (n, k) array of city indices, got shape {neigh.shape}")
        k = neigh.shape[1]
    else:
        k = max(1, min(int(k_neighbours), n - 1))
        neigh = alpha_neighbour_lists(costs, k)[0] if candidates == "alpha" else neighbour_lists(costs, k)
    rng = np.random.default_rng(seed)
    tours = np.empty((chains, n), dtype=np.int32)
    tours[0] = start
    for c in range(1, chains):
        if starts == "given":
            # other chains start from the same tour rotated: their kicks differ by seed
            tours[c] = np.roll(start, int(rng.integers(n)))
        else:
            # diverse tours (to merge): nearest neighbour from other first cities
            tours[c] = nearest_neighbour_tour(costs, int(rng.integers(n)))
    seg_max = max(1, min(int(kick_segment), n // 10))
    with wp.ScopedDevice(dev):
        d_costs = wp.array(costs, dtype=wp.float64)
        d_neigh = wp.array(neigh, dtype=wp.int32)
        d_tour = wp.array(tours, dtype=wp.int32)
        d_pos = wp.zeros((chains, n), dtype=wp.int32)
        d_best = wp.zeros((chains, n), dtype=wp.int32)
        d_best_cost = wp.zeros(chains, dtype=wp.float64)
        d_queue = wp.zeros((chains, n), dtype=wp.int32)
        d_inq = wp.zeros((chains, n), dtype=wp.int32)
        d_q = wp.zeros((chains, 2), dtype=wp.int32)
        d_buf = wp.zeros((chains, n + 3), dtype=wp.int32)
        lk_steps = max(1, int(lk_steps))
        d_lk_log = wp.zeros((chains, 11 * lk_steps + 6), dtype=wp.int32)

        def launch(kick_count, first, round_seed):
            def one(chain):
                wp.launch(ils_kernel, dim=1 if on_cpu else chains, device=dev,
                          inputs=[d_costs, d_neigh, d_tour, d_pos, d_best, d_best_cost, d_queue, d_inq, d_q, d_buf,
                                  d_lk_log, n, k, int(k_deep), lk_steps, int(kick_count), seg_max, int(round_seed), int(first), int(chain)])
            if on_cpu:
                cpu_parallel_map(one, range(chains), workers=chains)
            else:
                one(0)
            wp.synchronize_device(dev)

        total_kicks = kicks if kicks is not None else (None if time_limit is not None else 50 * n)
        # with a time limit start small (a kick costs 10 µs to 1 ms) and let the rounds grow
        per_round = int(round_kicks) if round_kicks else (max(200, 20 * n) if time_limit is None else 100)
        if total_kicks is not None:
            per_round = min(per_round, int(total_kicks))
        done = 0
        rounds = 0
        launch(0, 1, int(rng.integers(1 << 30)))
        while True:
            if total_kicks is not None and done >= total_kicks:
                break
            elapsed = time.perf_counter() - t0
            if time_limit is not None and elapsed >= time_limit:
                break
            this = per_round if total_kicks is None else min(per_round, total_kicks - done)
            t_round = time.perf_counter()
            launch(this, 0, int(rng.integers(1 << 30)))
            done += this
            rounds += 1
            if time_limit is not None:
                # aim for ~10 time checks over the budget
                spent = time.perf_counter() - t_round
                left = time_limit - (time.perf_counter() - t0)
                if spent > 0 and left > 0:
                    per_round = int(max(50, min(this * 4, this * (0.1 * time_limit) / spent, this * left / spent)))
        best_costs = d_best_cost.numpy()
        best = d_best.numpy()
    info = {"kicks_per_chain": int(done), "chains": chains, "rounds": rounds, "device": dev}
    return best, best_costs, info
