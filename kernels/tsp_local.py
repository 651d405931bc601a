"""Warp kernel: iterated local search (2-opt, Or-opt, Lin–Kernighan) for symmetric TSP tours.

One thread runs one independent search chain over its own rows of the state arrays (array
representation of the tour with a position index, a FIFO of "active" cities with don't-look
bits). Moves: 2-opt and Or-opt over neighbour lists, then Lin–Kernighan moves built of sequential
3-opt sub-moves (as LKH's with 3-opt basic moves): every alternative of a step is evaluated on the
tour as it stands, the first gainful sub-move ends the move, else the one of largest open gain is
applied and the chain goes on from it; a chain without gain is undone from its flip log. Each kick
is a double bridge (three consecutive segments B C D -> D C B, a non-sequential 4-change that
sequential moves cannot undo), either local (short random segments) or between cities near in
space (cut after a random city and three of its neighbours' neighbours), followed by local search
from the touched cities; a kicked tour that ends worse than the chain's best is rolled back. The
kernel is pure: costs, neighbour lists and state arrays in, state arrays out.
"""

import warp as wp


@wp.func
def _succ(tour: wp.array2d(dtype=wp.int32), pos: wp.array2d(dtype=wp.int32), c: int, x: int, n: int):
    return tour[c, (pos[c, x] + 1) % n]


@wp.func
def _pred(tour: wp.array2d(dtype=wp.int32), pos: wp.array2d(dtype=wp.int32), c: int, x: int, n: int):
    return tour[c, (pos[c, x] + n - 1) % n]


@wp.func
def _reverse(tour: wp.array2d(dtype=wp.int32), pos: wp.array2d(dtype=wp.int32), c: int, i0: int, j0: int, n: int):
    """Reverse tour positions i0..j0 (cyclic, forward); reverses the complement when shorter,
    which gives the same cycle."""
    length = (j0 - i0 + n) % n + 1
    i = int(i0)
    j = int(j0)
    if 2 * length > n:
        i = (j0 + 1) % n
        j = (i0 + n - 1) % n
        length = n - length
    for _k in range(length // 2):
        a = tour[c, i]
        b = tour[c, j]
        tour[c, i] = b
        pos[c, b] = i
        tour[c, j] = a
        pos[c, a] = j
        i = (i + 1) % n
        j = (j + n - 1) % n


@wp.func
def _two_opt_move(tour: wp.array2d(dtype=wp.int32), pos: wp.array2d(dtype=wp.int32), c: int,
                  x: int, y: int, u: int, v: int, n: int):
    """Remove edges (x, y), (u, v), add (x, u), (y, v); the tour must read x y ... u v in one
    direction."""
    if _succ(tour, pos, c, x, n) == y:
        _reverse(tour, pos, c, pos[c, y], pos[c, u], n)
    else:
        _reverse(tour, pos, c, pos[c, u], pos[c, y], n)


@wp.func
def _push(queue: wp.array2d(dtype=wp.int32), inq: wp.array2d(dtype=wp.int32), qstate: wp.array2d(dtype=wp.int32),
          c: int, x: int, n: int):
    if inq[c, x] == 0:
        inq[c, x] = 1
        queue[c, (qstate[c, 0] + qstate[c, 1]) % n] = x
        qstate[c, 1] = qstate[c, 1] + 1


@wp.func
def _in_segment(pos: wp.array2d(dtype=wp.int32), c: int, s1: int, x: int, length: int, fwd: int, n: int):
    off = int(0)
    if fwd == 1:
        off = (pos[c, x] - pos[c, s1] + n) % n
    else:
        off = (pos[c, s1] - pos[c, x] + n) % n
    return off < length


@wp.func
def _improve_city(costs: wp.array2d(dtype=wp.float64), neigh: wp.array2d(dtype=wp.int32),
                  tour: wp.array2d(dtype=wp.int32), pos: wp.array2d(dtype=wp.int32),
                  queue: wp.array2d(dtype=wp.int32), inq: wp.array2d(dtype=wp.int32),
                  qstate: wp.array2d(dtype=wp.int32), c: int, a: int, n: int, k_neigh: int):
    """Apply the first improving 2-opt or Or-opt move involving city ``a``; returns the gain
    (0 when none)."""
    eps = wp.float64(1e-10)
    zero = wp.float64(0.0)
    # ---- 2-opt, both tour directions
    for fwd in range(2):
        an = int(0)
        if fwd == 1:
            an = _succ(tour, pos, c, a, n)
        else:
            an = _pred(tour, pos, c, a, n)
        d1 = costs[a, an]
        for k in range(k_neigh):
            cc = neigh[a, k]
            g1 = d1 - costs[a, cc]
            if g1 <= eps:
                break
            cn = int(0)
            if fwd == 1:
                cn = _succ(tour, pos, c, cc, n)
            else:
                cn = _pred(tour, pos, c, cc, n)
            if cc == an or cn == a:
                continue
            gain = g1 + costs[cc, cn] - costs[an, cn]
            if gain > eps:
                _two_opt_move(tour, pos, c, a, an, cc, cn, n)
                _push(queue, inq, qstate, c, a, n)
                _push(queue, inq, qstate, c, an, n)
                _push(queue, inq, qstate, c, cc, n)
                _push(queue, inq, qstate, c, cn, n)
                return gain
    # ---- Or-opt: move a segment of 1..3 cities that ends at `a` next to one of a's neighbours
    for length in range(1, 4):
        if n < length + 5:
            break
        for fwd in range(2):
            s1 = int(a)
            s2 = int(a)
            p = int(0)
            nx = int(0)
            if fwd == 1:
                for _s in range(length - 1):
                    s2 = _succ(tour, pos, c, s2, n)
                p = _pred(tour, pos, c, s1, n)
                nx = _succ(tour, pos, c, s2, n)
            else:
                for _s in range(length - 1):
                    s2 = _pred(tour, pos, c, s2, n)
                p = _succ(tour, pos, c, s1, n)
                nx = _pred(tour, pos, c, s2, n)
            g_rem = costs[p, s1] + costs[s2, nx] - costs[p, nx]
            if g_rem <= eps:
                continue
            for k in range(k_neigh):
                cc = neigh[a, k]
                if costs[s1, cc] >= g_rem:
                    break
                if cc == p or cc == nx or _in_segment(pos, c, s1, cc, length, fwd, n):
                    continue
                for side in range(2):
                    dd = int(0)
                    if side == 0:
                        dd = _succ(tour, pos, c, cc, n)
                    else:
                        dd = _pred(tour, pos, c, cc, n)
                    if dd == p or dd == nx or _in_segment(pos, c, s1, dd, length, fwd, n):
                        continue
                    gain = g_rem - (costs[cc, s1] + costs[s2, dd] - costs[cc, dd])
                    if gain > eps:
                        # the first of {cc, dd} met walking from nx away from the segment
                        nx_fwd = _succ(tour, pos, c, s2, n) == nx
                        cfirst = int(dd)
                        dsecond = int(cc)
                        if nx_fwd:
                            if _succ(tour, pos, c, cc, n) == dd:
                                cfirst = cc
                                dsecond = dd
                        else:
                            if _pred(tour, pos, c, cc, n) == dd:
                                cfirst = cc
                                dsecond = dd
                        # two 2-opt moves leave edges (p, nx), (cfirst, s2), (s1, dsecond)
                        _two_opt_move(tour, pos, c, p, s1, cfirst, dsecond, n)
                        _two_opt_move(tour, pos, c, p, cfirst, nx, s2, n)
                        if cfirst == cc and length > 1:
                            # flip the segment so that s1 sits next to cc
                            _two_opt_move(tour, pos, c, cfirst, s2, s1, dsecond, n)
                        _push(queue, inq, qstate, c, p, n)
                        _push(queue, inq, qstate, c, nx, n)
                        _push(queue, inq, qstate, c, cc, n)
                        _push(queue, inq, qstate, c, dd, n)
                        _push(queue, inq, qstate, c, s1, n)
                        _push(queue, inq, qstate, c, s2, n)
                        return gain
    return zero


@wp.func
def _step(tour: wp.array2d(dtype=wp.int32), pos: wp.array2d(dtype=wp.int32), c: int, x: int, n: int, fwd: int):
    """The city after ``x`` walking the tour forwards (``fwd`` = 1) or backwards."""
    if fwd == 1:
        return _succ(tour, pos, c, x, n)
    return _pred(tour, pos, c, x, n)


@wp.func
def _between(pos: wp.array2d(dtype=wp.int32), c: int, a: int, x: int, b: int, fwd: int, n: int):
    """True when ``x`` lies on the walk from ``a`` to ``b`` (inclusive) in direction ``fwd``."""
    if fwd == 1:
        return (pos[c, x] - pos[c, a] + n) % n <= (pos[c, b] - pos[c, a] + n) % n
    return (pos[c, a] - pos[c, x] + n) % n <= (pos[c, a] - pos[c, b] + n) % n


@wp.func
def _flip_logged(tour: wp.array2d(dtype=wp.int32), pos: wp.array2d(dtype=wp.int32),
                 lk_log: wp.array2d(dtype=wp.int32), slot: int, c: int, x: int, y: int, u: int, n: int):
    """The 2-opt move of :func:`_two_opt_move` (remove (x, y), (u, v), add (x, u), (y, v)),
    recording the reversed positions in ``lk_log[c, slot..slot+1]``: reversing them again
    undoes it."""
    i0 = int(0)
    j0 = int(0)
    if _succ(tour, pos, c, x, n) == y:
        i0 = pos[c, y]
        j0 = pos[c, u]
    else:
        i0 = pos[c, u]
        j0 = pos[c, y]
    lk_log[c, slot] = i0
    lk_log[c, slot + 1] = j0
    _reverse(tour, pos, c, i0, j0, n)


@wp.func
def _tabu(lk_log: wp.array2d(dtype=wp.int32), c: int, base: int, steps: int, x: int, y: int):
    """True when (x, y) is an edge added by one of the first ``steps`` sub-moves of the chain
    (its cities t2..t6 are stored from ``base``, five per step: added edges (t2, t3), (t4, t5))."""
    for d in range(steps):
        a = lk_log[c, base + 5 * d]
        b = lk_log[c, base + 5 * d + 1]
        e = lk_log[c, base + 5 * d + 2]
        f = lk_log[c, base + 5 * d + 3]
        if (a == x and b == y) or (a == y and b == x) or (e == x and f == y) or (e == y and f == x):
            return True
    return False


@wp.func
def _best_sub_move(costs: wp.array2d(dtype=wp.float64), neigh: wp.array2d(dtype=wp.int32),
                   tour: wp.array2d(dtype=wp.int32), pos: wp.array2d(dtype=wp.int32),
                   lk_log: wp.array2d(dtype=wp.int32), c: int, t1: int, t2: int, g0: wp.float64, n: int,
                   k_neigh: int, k_deep: int, base: int, steps: int, scratch: int):
    """The first gainful sequential 2- or 3-opt sub-move that removes (t1, t2) (partial gains
    from ``g0`` = gain so far + c(t1, t2)), else the one whose open gain
    g0 − c(t2,t3) + c(t3,t4) − c(t4,t5) + c(t5,t6) is largest (to continue the chain from
    (t1, t6)). Writes kind (−1 none; 0 2-opt; 1 two 2-opt moves; 2, 3 segment exchanges),
    gainful flag and t3..t6 to ``lk_log[c, scratch..]``; returns the closed gain (gainful) or
    the open gain. Removed edges never are edges the chain added (``_tabu``)."""
    eps = wp.float64(1e-10)
    fwd = int(0)
    if _succ(tour, pos, c, t1, n) == t2:
        fwd = 1
    lk_log[c, scratch] = -1
    lk_log[c, scratch + 1] = 0
    best_open = wp.float64(-1.0e300)
    for k3 in range(k_neigh):
        t3 = neigh[t2, k3]
        g1 = g0 - costs[t2, t3]
        if g1 <= eps:
            break
        if t3 == t1 or t3 == _step(tour, pos, c, t2, n, fwd):
            continue
        for side in range(2):
            t4 = int(0)
            if side == 0:
                t4 = _step(tour, pos, c, t3, n, 1 - fwd)
            else:
                t4 = _step(tour, pos, c, t3, n, fwd)
            if t4 == t2 or t4 == t1:
                continue
            if _tabu(lk_log, c, base, steps, t3, t4):
                continue
            g2 = g1 + costs[t3, t4]
            if side == 0:
                gain2 = g2 - costs[t4, t1]
                if gain2 > eps:
                    lk_log[c, scratch] = 0
                    lk_log[c, scratch + 1] = 1
                    lk_log[c, scratch + 2] = t3
                    lk_log[c, scratch + 3] = t4
                    lk_log[c, scratch + 4] = -1
                    lk_log[c, scratch + 5] = -1
                    return gain2
            for k5 in range(k_deep):
                t5 = neigh[t4, k5]
                g3 = g2 - costs[t4, t5]
                if g3 <= eps:
                    break
                if t5 == t1 or t5 == t3:
                    continue
                if side == 0:
                    # after the 2-opt move the tour reads t1 t4 ... t2 t3 ...; t6 precedes t5
                    t6 = int(0)
                    if _between(pos, c, t2, t5, t4, fwd, n):
                        t6 = _step(tour, pos, c, t5, n, fwd)
                    else:
                        t6 = _step(tour, pos, c, t5, n, 1 - fwd)
                    if t6 == t4 or t6 == t1:
                        continue
                    if _tabu(lk_log, c, base, steps, t5, t6):
                        continue
                    g_open = g3 + costs[t5, t6]
                    gain = g_open - costs[t6, t1]
                    if gain > eps or g_open > best_open:
                        lk_log[c, scratch] = 1
                        lk_log[c, scratch + 2] = t3
                        lk_log[c, scratch + 3] = t4
                        lk_log[c, scratch + 4] = t5
                        lk_log[c, scratch + 5] = t6
                        best_open = g_open
                        if gain > eps:
                            lk_log[c, scratch + 1] = 1
                            return gain
                else:
                    # the other orientation of the 3-opt sub-move: the same gain test and log
                    # writes as above, kept inline (a wp.func would need the log row and the
                    # early return threaded through it)
                    if not _between(pos, c, t2, t5, t3, fwd, n):
                        continue
                    for s6 in range(2):
                        t6 = int(0)
                        if s6 == 0:
                            t6 = _step(tour, pos, c, t5, n, fwd)
                        else:
                            if t5 == t2:
                                continue
                            t6 = _step(tour, pos, c, t5, n, 1 - fwd)
                        if _tabu(lk_log, c, base, steps, t5, t6):
                            continue
                        g_open = g3 + costs[t5, t6]
                        gain = g_open - costs[t6, t1]
                        if gain > eps or g_open > best_open:
                            lk_log[c, scratch] = 2 + s6
                            lk_log[c, scratch + 2] = t3
                            lk_log[c, scratch + 3] = t4
                            lk_log[c, scratch + 4] = t5
                            lk_log[c, scratch + 5] = t6
                            best_open = g_open
                            if gain > eps:
                                lk_log[c, scratch + 1] = 1
                                return gain
    return best_open


@wp.func
def _apply_sub_move(tour: wp.array2d(dtype=wp.int32), pos: wp.array2d(dtype=wp.int32),
                    lk_log: wp.array2d(dtype=wp.int32), c: int, flips: int, kind: int,
                    t1: int, t2: int, t3: int, t4: int, t5: int, t6: int, n: int):
    """Apply a sub-move of :func:`_best_sub_move` as 2-opt moves logged from flip ``flips``;
    returns the number of flips."""
    if kind == 0:
        _flip_logged(tour, pos, lk_log, 2 * flips, c, t1, t2, t4, n)
        return 1
    if kind == 1:
        _flip_logged(tour, pos, lk_log, 2 * flips, c, t1, t2, t4, n)
        _flip_logged(tour, pos, lk_log, 2 * flips + 2, c, t1, t4, t6, n)
        return 2
    if kind == 2:
        # t1 [t2..t5][t6..t3] t4 -> t1 [t6..t3][t2..t5] t4
        _flip_logged(tour, pos, lk_log, 2 * flips, c, t1, t2, t3, n)
        _flip_logged(tour, pos, lk_log, 2 * flips + 2, c, t1, t3, t6, n)
        _flip_logged(tour, pos, lk_log, 2 * flips + 4, c, t3, t5, t2, n)
        return 3
    # t1 [t2..t6][t5..t3] t4 -> t1 [t6..t2][t3..t5] t4
    _flip_logged(tour, pos, lk_log, 2 * flips, c, t1, t2, t6, n)
    _flip_logged(tour, pos, lk_log, 2 * flips + 2, c, t2, t5, t3, n)
    return 2


@wp.func
def _lk_chain_city(costs: wp.array2d(dtype=wp.float64), neigh: wp.array2d(dtype=wp.int32),
                   tour: wp.array2d(dtype=wp.int32), pos: wp.array2d(dtype=wp.int32),
                   queue: wp.array2d(dtype=wp.int32), inq: wp.array2d(dtype=wp.int32),
                   qstate: wp.array2d(dtype=wp.int32), lk_log: wp.array2d(dtype=wp.int32), c: int, t1: int,
                   n: int, k_neigh: int, k_deep: int, max_steps: int):
    """Lin–Kernighan move from ``t1`` built of sequential 3-opt sub-moves (as LKH's with 3-opt
    basic moves): each step picks, among the sub-moves that remove the chain's open edge
    (t1, t2), the first gainful one (applied, done) or else the one of largest open gain, which is
    applied (a worse tour that has edge (t1, t6)) and the chain goes on from (t1, t6), up to
    ``max_steps`` sub-moves. Alternatives are evaluated on the tour as it stands (no trial flips);
    a chain that ends without gain is undone from the flip log. ``max_steps`` = 1 is plain
    sequential 3-opt. Returns the gain (0, tour unchanged, when none)."""
    zero = wp.float64(0.0)
    eps = wp.float64(1e-10)
    base = 6 * max_steps
    scratch = 11 * max_steps
    for fwd0 in range(2):
        t2 = _step(tour, pos, c, t1, n, fwd0)
        gained = wp.float64(0.0)
        flips = int(0)
        for step in range(max_steps):
            value = _best_sub_move(costs, neigh, tour, pos, lk_log, c, t1, t2, gained + costs[t1, t2], n,
                                   k_neigh, k_deep, base, step, scratch)
            kind = lk_log[c, scratch]
            if kind < 0:
                break
            gainful = lk_log[c, scratch + 1]
            if gainful == 0 and (step == max_steps - 1 or value <= eps):
                break
            t3 = lk_log[c, scratch + 2]
            t4 = lk_log[c, scratch + 3]
            t5 = lk_log[c, scratch + 4]
            t6 = lk_log[c, scratch + 5]
            flips = flips + _apply_sub_move(tour, pos, lk_log, c, flips, kind, t1, t2, t3, t4, t5, t6, n)
            lk_log[c, base + 5 * step] = t2
            lk_log[c, base + 5 * step + 1] = t3
            lk_log[c, base + 5 * step + 2] = t4
            lk_log[c, base + 5 * step + 3] = t5
            lk_log[c, base + 5 * step + 4] = t6
            if gainful == 1:
                _push(queue, inq, qstate, c, t1, n)
                for d in range(step + 1):
                    for k in range(5):
                        x = lk_log[c, base + 5 * d + k]
                        if x >= 0:
                            _push(queue, inq, qstate, c, x, n)
                return value
            gained = value - costs[t6, t1]
            if _succ(tour, pos, c, t1, n) != t6 and _pred(tour, pos, c, t1, n) != t6:
                break  # not the expected tour (cannot happen for a valid sub-move): stop, undo
            t2 = t6
        # no gain: undo this chain's flips, last first
        while flips > 0:
            flips = flips - 1
            _reverse(tour, pos, c, lk_log[c, 2 * flips], lk_log[c, 2 * flips + 1], n)
    return zero


@wp.func
def _local_search(costs: wp.array2d(dtype=wp.float64), neigh: wp.array2d(dtype=wp.int32),
                  tour: wp.array2d(dtype=wp.int32), pos: wp.array2d(dtype=wp.int32),
                  queue: wp.array2d(dtype=wp.int32), inq: wp.array2d(dtype=wp.int32),
                  qstate: wp.array2d(dtype=wp.int32), lk_log: wp.array2d(dtype=wp.int32), c: int, n: int,
                  k_neigh: int, k_deep: int, lk_steps: int):
    """Run moves until the queue of active cities is empty; returns the total gain."""
    total = wp.float64(0.0)
    while qstate[c, 1] > 0:
        a = queue[c, qstate[c, 0]]
        qstate[c, 0] = (qstate[c, 0] + 1) % n
        qstate[c, 1] = qstate[c, 1] - 1
        inq[c, a] = 0
        g = _improve_city(costs, neigh, tour, pos, queue, inq, qstate, c, a, n, k_neigh)
        if g == wp.float64(0.0) and k_deep > 0:
            g = _lk_chain_city(costs, neigh, tour, pos, queue, inq, qstate, lk_log, c, a, n, k_neigh, k_deep,
                               lk_steps)
        total = total + g
    return total

@wp.func
def _tour_length(costs: wp.array2d(dtype=wp.float64), tour: wp.array2d(dtype=wp.int32), c: int, n: int):
    total = wp.float64(0.0)
    for i in range(n):
        total = total + costs[tour[c, i], tour[c, (i + 1) % n]]
    return total


@wp.kernel
def ils_kernel(
    costs: wp.array2d(dtype=wp.float64),
    neigh: wp.array2d(dtype=wp.int32),
    tour: wp.array2d(dtype=wp.int32),
    pos: wp.array2d(dtype=wp.int32),
    best: wp.array2d(dtype=wp.int32),
    best_cost: wp.array(dtype=wp.float64),
    queue: wp.array2d(dtype=wp.int32),
    inq: wp.array2d(dtype=wp.int32),
    qstate: wp.array2d(dtype=wp.int32),
    buf: wp.array2d(dtype=wp.int32),
    lk_log: wp.array2d(dtype=wp.int32),
    n: int,
    k_neigh: int,
    k_deep: int,
    lk_steps: int,
    kicks: int,
    seg_max: int,
    seed: int,
    first_round: int,
    chain_offset: int,
):
    """Chain ``c``: (first round) local-search ``tour[c]``; then ``kicks`` kick + local-search
    steps, keeping the best tour in ``best[c]``/``best_cost[c]``."""
    c = wp.tid() + chain_offset
    eps = wp.float64(1e-10)
    if first_round == 1:
        for i in range(n):
            pos[c, tour[c, i]] = i
            inq[c, i] = 0
        qstate[c, 0] = 0
        qstate[c, 1] = 0
        for i in range(n):
            _push(queue, inq, qstate, c, tour[c, i], n)
        _local_search(costs, neigh, tour, pos, queue, inq, qstate, lk_log, c, n, k_neigh, k_deep, lk_steps)
        best_cost[c] = _tour_length(costs, tour, c, n)
        for i in range(n):
            best[c, i] = tour[c, i]
    else:
        for i in range(n):
            tour[c, i] = best[c, i]
            pos[c, best[c, i]] = i
            inq[c, i] = 0
        qstate[c, 0] = 0
        qstate[c, 1] = 0
        best_cost[c] = _tour_length(costs, tour, c, n)
    cur = best_cost[c]
    state = wp.rand_init(seed, c)
    smax = wp.min(seg_max, (n - 2) / 3)
    if smax < 1 or n < 8:
        return
    for _kick in range(kicks):
        # segment-local double bridge (non-sequential 4-change, which sequential 3-opt moves
        # cannot undo): ... t[i] | B | C | D | e ... -> ... t[i] | D | C | B | e ...
        i = wp.randi(state, 0, n)
        l1 = wp.randi(state, 1, smax + 1)
        l2 = wp.randi(state, 1, smax + 1)
        l3 = wp.randi(state, 1, smax + 1)
        if k_neigh >= 2 and wp.randi(state, 0, 2) == 1:
            # the same move between parts of the tour that are near in space but maybe far
            # apart in the tour: cut after a random city and three of its (neighbours')
            # neighbours, in tour order
            x1 = tour[c, i]
            x2 = neigh[x1, wp.randi(state, 0, k_neigh)]
            x3 = neigh[x1, wp.randi(state, 0, k_neigh)]
            x4 = neigh[x2, wp.randi(state, 0, k_neigh)]
            p1 = pos[c, x1]
            p2 = pos[c, x2]
            p3 = pos[c, x3]
            p4 = pos[c, x4]
            # sort the four positions
            if p1 > p2:
                tmp = p1
                p1 = p2
                p2 = tmp
            if p3 > p4:
                tmp = p3
                p3 = p4
                p4 = tmp
            if p1 > p3:
                tmp = p1
                p1 = p3
                p3 = tmp
            if p2 > p4:
                tmp = p2
                p2 = p4
                p4 = tmp
            if p2 > p3:
                tmp = p2
                p2 = p3
                p3 = tmp
            if p1 < p2 and p2 < p3 and p3 < p4 and p4 - p1 < n - 1:
                i = p1
                l1 = p2 - p1
                l2 = p3 - p2
                l3 = p4 - p3
        a = tour[c, i]
        b1 = tour[c, (i + 1) % n]
        b2 = tour[c, (i + l1) % n]
        c1 = tour[c, (i + l1 + 1) % n]
        c2 = tour[c, (i + l1 + l2) % n]
        d1 = tour[c, (i + l1 + l2 + 1) % n]
        d2 = tour[c, (i + l1 + l2 + l3) % n]
        e = tour[c, (i + l1 + l2 + l3 + 1) % n]
        delta = (costs[a, d1] + costs[d2, c1] + costs[c2, b1] + costs[b2, e]
                 - costs[a, b1] - costs[b2, c1] - costs[c2, d1] - costs[d2, e])
        total_len = l1 + l2 + l3
        for k in range(total_len):
            buf[c, k] = tour[c, (i + 1 + k) % n]
        # D, then C, then B
        for k in range(l3):
            x = buf[c, l1 + l2 + k]
            tour[c, (i + 1 + k) % n] = x
            pos[c, x] = (i + 1 + k) % n
        for k in range(l2):
            x = buf[c, l1 + k]
            tour[c, (i + 1 + l3 + k) % n] = x
            pos[c, x] = (i + 1 + l3 + k) % n
        for k in range(l1):
            x = buf[c, k]
            tour[c, (i + 1 + l3 + l2 + k) % n] = x
            pos[c, x] = (i + 1 + l3 + l2 + k) % n
        _push(queue, inq, qstate, c, c2, n)
        _push(queue, inq, qstate, c, d2, n)
        cur = cur + delta
        _push(queue, inq, qstate, c, a, n)
        _push(queue, inq, qstate, c, b1, n)
        _push(queue, inq, qstate, c, b2, n)
        _push(queue, inq, qstate, c, c1, n)
        _push(queue, inq, qstate, c, d1, n)
        _push(queue, inq, qstate, c, e, n)
        cur = cur - _local_search(costs, neigh, tour, pos, queue, inq, qstate, lk_log, c, n, k_neigh, k_deep, lk_steps)
        if cur < best_cost[c] - eps:
            best_cost[c] = cur
            for k in range(n):
                best[c, k] = tour[c, k]
        elif cur > best_cost[c] + eps:
            # roll back to the best tour
            for k in range(n):
                tour[c, k] = best[c, k]
                pos[c, best[c, k]] = k
            cur = best_cost[c]
