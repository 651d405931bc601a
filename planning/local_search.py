"""Iterated local search (2-opt, Or-opt, sequential 3-opt) on a symmetric cost matrix (Warp
kernel driver).

The search itself is :func:`kernels.tsp_local.ils_kernel`: each chain starts from a
nearest-neighbour (or given) tour, descends with 2-opt, Or-opt and sequential 3-opt moves over
the ``k`` nearest neighbours of each city (or given candidate lists), then repeats kick (double
bridge, local or between cities near in space) + descent, keeping its best tour. On the CPU
the chains run as separate launches from a thread pool (Warp CPU launches are serial and
release the GIL), on CUDA as one launch. Time limits are honoured between
launches of ``round_kicks`` kicks.

When the optional ``fast-tsp`` package (MIT licence) is installed it is run first on the
matrix rounded to 16-bit integers, and its tour seeds the chains, which then polish it on the
exact floating-point costs.
"""

from __future__ import annotations

import time

import numpy as np

from cbct.device import cpu_parallel_map, cpu_workers, resolve_device

__all__ = ["local_search_tour", "neighbour_lists", "fast_tsp_available"]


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


def _nearest_neighbour(costs: np.ndarray, first: int) -> np.ndarray:
    n = costs.shape[0]
    visited = np.zeros(n, dtype=bool)
    tour = np.empty(n, dtype=np.int64)
    cur = first
    for k in range(n):
        tour[k] = cur
        visited[cur] = True
        if k < n - 1:
            cur = int(np.argmin(np.where(visited, np.inf, costs[cur])))
    return tour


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
                      kicks: int | None = None, chains: int | None = None, k_neighbours: int = 10,
                      use_fast_tsp: bool = True, round_kicks: int | None = None, neighbours=None,
                      k_deep: int = 5, lk_depth: int = 10, lk_breadth: tuple = (3, 1), merge: bool | None = None,
                      merge_chains: int = 6, merge_after: float = 0.65, device=None):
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
        Candidates tried for the third exchange of sequential 3-opt moves (0: 2-opt and Or-opt
        only).
    lk_depth : int
        Most 2-opt flips of one Lin–Kernighan move (0: no LK moves).
    lk_breadth : (int, int)
        Candidates tried at the first and second level of an LK move.
    neighbours : array_like (n, k), optional
        Candidate lists of the moves (each row a city's candidates, best first); default the
        ``k_neighbours`` cheapest cities. The exact solver passes LP reduced-cost neighbours.
    merge : bool, optional
        Merge the chains' best tours at the end (:func:`planning.exact.merge_tours`: the best
        tour of the graph of their edges). Default: with a time limit and n >= 100.
    merge_chains : int
        Chains when merging and ``chains`` is not given (diverse tours to merge).
    merge_after : float
        Fraction of ``time_limit`` given to the chains; merging gets the rest.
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
        start = _nearest_neighbour(costs, 0)
    if n < 8:
        # too small for the kernel's moves (and trivial for dynamic programming)
        from .tsp import _held_karp_tour

        info["seeded_by"] = "held_karp"
        return _held_karp_tour(costs)[0], info

    if merge is None:
        merge = time_limit is not None and kicks is None and n >= 100
    merge = bool(merge) and n >= 12
    if merge and chains is None:
        chains = merge_chains
    ils_limit = time_limit
    if merge and time_limit is not None:
        ils_limit = merge_after * time_limit - (time.perf_counter() - t0)
    tours, tour_costs, run = _ils_chains(costs, start, ils_limit, seed, kicks, chains, k_neighbours, round_kicks,
                                         neighbours, k_deep, lk_depth, lk_breadth, device,
                                         "given" if initial_tour is not None else "nearest")
    info.update(run)
    c = int(np.argmin(tour_costs))
    tour = tours[c].astype(np.int64)
    info["tracked_cost"] = float(tour_costs[c])
    if merge and len(tours) > 1:
        from .exact import merge_tours

        left = None if time_limit is None else max(0.0, time_limit - (time.perf_counter() - t0))
        merged, minfo = merge_tours(costs, tours.astype(np.int64), time_limit=left, fix_common=True, device=device)
        info["merge"] = {"best_chain_cost": float(tour_costs[c]), "union_edges": minfo["union_edges"],
                         "nodes": minfo.get("nodes", 0), "timed_out": bool(minfo.get("timed_out", False))}
        if _cost(costs, merged) < _cost(costs, tour):
            tour = merged
        info["tracked_cost"] = _cost(costs, tour)
    return tour, info


def _ils_chains(costs, start, time_limit, seed, kicks, chains, k_neighbours, round_kicks, neighbours, k_deep,
                lk_depth, lk_breadth, device, starts="given"):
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
        neigh = neighbour_lists(costs, k)
    rng = np.random.default_rng(seed)
    tours = np.empty((chains, n), dtype=np.int32)
    tours[0] = start
    for c in range(1, chains):
        if starts == "given":
            # other chains start from the same tour rotated: their kicks differ by seed
            tours[c] = np.roll(start, int(rng.integers(n)))
        else:
            # diverse tours (to merge): nearest neighbour from other first cities
            tours[c] = _nearest_neighbour(costs, int(rng.integers(n)))
    seg_max = max(1, min(50, n // 10))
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
        lk_depth = max(0, int(lk_depth))
        b1, b2 = (int(b) for b in lk_breadth)
        d_lk_log = wp.zeros((chains, 11 * max(1, lk_depth) + 6), dtype=wp.int32)

        def launch(kick_count, first, round_seed):
            def one(chain):
                wp.launch(ils_kernel, dim=1 if on_cpu else chains, device=dev,
                          inputs=[d_costs, d_neigh, d_tour, d_pos, d_best, d_best_cost, d_queue, d_inq, d_q, d_buf,
                                  d_lk_log, n, k, int(k_deep), b1, b2, lk_depth, int(kick_count), seg_max, int(round_seed), int(first), int(chain)])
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
