"""Small tours every solver uses: Held–Karp dynamic programming (the optimal closed tour of a
small cost matrix) and the nearest-neighbour tour.

Used by :mod:`planning.tsp` and :mod:`planning.local_search`; it imports no other solver module,
so they depend on it in one direction.
"""

from __future__ import annotations

import numpy as np

__all__ = ["held_karp_tour", "nearest_neighbour_tour"]


def held_karp_tour(m: np.ndarray):
    """Optimal closed tour of ``m`` by DP over subsets; returns (tour, cost)."""
    size = m.shape[0]
    if size <= 3:
        tour = np.arange(size)
        return tour, float(m[tour, np.roll(tour, -1)].sum())
    k = size - 1  # nodes 1..size-1 are bits 0..k-1; node 0 is the fixed start
    full = (1 << k) - 1
    sub = m[1:, 1:]
    dp = np.full((1 << k, k), np.inf)
    parent = np.zeros((1 << k, k), dtype=np.int8)
    bits = 1 << np.arange(k)
    dp[bits, np.arange(k)] = m[0, 1:]
    masks = np.arange(1 << k)
    popcount = np.zeros(1 << k, dtype=np.int8)
    for b in range(k):
        popcount += ((masks >> b) & 1).astype(np.int8)
    for size_s in range(2, k + 1):
        layer = masks[popcount == size_s]
        for j in range(k):
            sel = layer[(layer >> j) & 1 == 1]
            prev = sel ^ (1 << j)
            vals = dp[prev] + sub[:, j][None, :]  # non-members of prev are inf in dp
            arg = np.argmin(vals, axis=1)
            dp[sel, j] = vals[np.arange(len(sel)), arg]
            parent[sel, j] = arg
    final = dp[full] + m[1:, 0]
    last = int(np.argmin(final))
    cost = float(final[last])
    tour = [last]
    mask = full
    while mask != (1 << last):
        p = int(parent[mask, last])
        mask ^= 1 << last
        last = p
        tour.append(last)
    tour = np.array([0] + [t + 1 for t in reversed(tour)])
    return tour, cost


def nearest_neighbour_tour(costs: np.ndarray, first: int) -> np.ndarray:
    """Greedy closed tour from ``first``: always on to the cheapest unvisited city (ties: the
    lowest index); int64 ``(n,)``."""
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
