"""View-ordering planner (dissertation chapter 4): move-time model, TSP solvers, branch choice, `cbct plan`.

Truths used: closed forms and numerical integration of the velocity profiles; brute force and
Held–Karp dynamic programming as independent exact solvers; instances with known optima
(points on a line, points in convex position); the dissertation's Figure 4-3 matrix.
"""

import itertools
import json
import math

import numpy as np
import pytest

from cbct.cli import main as cli_main
from planning import costs as pc
from planning import gtsp, tsp

FIG_4_3 = pc.FIGURE_4_3_COSTS  # the dissertation's Figure 4-3 matrix (the solvers' input, not a result)


def _utr_matrix(n, seed):
    return pc.move_time_matrix(pc.random_configurations(n, rng=seed))


def _random_symmetric(n, seed):
    """Non-metric symmetric costs: solvers must not rely on the triangle inequality."""
    a = np.random.default_rng(seed).uniform(0.0, 10.0, (n, n))
    return a + a.T


def _brute_reference(c, open_path=False, start=None):
    """Independent plain-Python enumeration (no shared code with the solvers)."""
    n = len(c)
    best = math.inf
    for p in itertools.permutations(range(n)):
        if open_path and start is not None and p[0] != start:
            continue
        if not open_path and p[0] != 0:
            continue
        cost = sum(c[p[i]][p[i + 1]] for i in range(n - 1))
        if not open_path:
            cost += c[p[-1]][p[0]]
        best = min(best, cost)
    return best


def _check_result(res, c, open_path=False, start=None):
    n = len(c)
    order = np.asarray(res.order)
    assert sorted(order.tolist()) == list(range(n))
    assert res.cost == pytest.approx(tsp.tour_cost(tsp.validate_costs(c), order, closed=not open_path), abs=1e-9)
    assert res.lower_bound <= res.cost + 1e-9
    if res.optimal:
        assert res.lower_bound == pytest.approx(res.cost, rel=1e-9)
    if open_path and start is not None:
        assert order[0] == start


# ------------------------------------------------------------------ cost model


def test_single_joint_closed_form_and_boundary():
    v, a = 150.0, 500.0
    boundary = v * v / a  # 45 mm: the triangle just reaches v
    t = pc.joint_move_time([0.0, 10.0, boundary, 100.0], v, a)
    assert t[0] == 0.0
    assert t[1] == pytest.approx(2 * math.sqrt(10.0 / 500.0))
    assert t[2] == pytest.approx(2 * v / a)  # both branches agree: D/v + v/a = 2 sqrt(D/a) = 0.6 s
    assert t[3] == pytest.approx(100.0 / 150.0 + 0.3)
    eps = 1e-7
    lo, hi = pc.joint_move_time([boundary - eps, boundary + eps], v, a)
    assert abs(hi - lo) < 1e-8  # continuous at the boundary


@pytest.mark.parametrize("distance", [5.0, 45.0, 300.0])
def test_trapezoid_profile_integrates_to_distance(distance):
    v, a = 150.0, 500.0
    T = float(pc.joint_move_time(distance, v, a))
    t = np.linspace(0.0, T, 200001)
    vel = np.minimum(np.minimum(a * t, a * (T - t)), v)  # the profile of duration T
    travelled = np.trapezoid(vel, t) if hasattr(np, "trapezoid") else np.trapz(vel, t)
    assert travelled == pytest.approx(distance, rel=1e-6)


def _integrate_jerk(segments):
    """Integrate piecewise-constant jerk segments [(jerk, duration)] from rest, exactly (cubic
    per segment). Velocity and acceleration are monotone within each segment of these profiles,
    so their extremes are at segment ends."""
    p = vel = acc = 0.0
    vmax = amax = 0.0
    for jerk, h in segments:
        p += vel * h + acc * h * h / 2 + jerk * h ** 3 / 6
        vel += acc * h + jerk * h * h / 2
        acc += jerk * h
        vmax, amax = max(vmax, abs(vel)), max(amax, abs(acc))
    return p, vel, acc, vmax, amax


@pytest.mark.parametrize(
    "distance,v,a,j",
    [
        (200.0, 100.0, 100.0, 400.0),  # all limits reached: 7 segments
        (30.0, 100.0, 100.0, 400.0),  # acceleration limit reached, not the velocity limit
        (2.0, 100.0, 100.0, 400.0),  # jerk only
    ],
)
def test_s_curve_time_is_realised_by_a_jerk_profile(distance, v, a, j):
    T = float(pc.joint_move_time(distance, v, a, jerk=j))
    # build the symmetric profile from the textbook durations, independently of the formula
    tj = a / j
    if v * j >= a * a:
        ta = v / a - tj
        dv = v * (v / a + a / j)
    else:
        tj, ta = math.sqrt(v / j), 0.0
        dv = v * 2 * tj
    if distance >= dv:
        tv = (distance - dv) / v
    else:
        tv = 0.0
        if distance >= 2 * a ** 3 / j ** 2:
            w = 0.5 * (-a * a / j + math.sqrt((a * a / j) ** 2 + 4 * distance * a))
            tj, ta = a / j, w / a - a / j
        else:
            tj, ta = (distance / (2 * j)) ** (1 / 3), 0.0
    segs = [(j, tj), (0, ta), (-j, tj), (0, tv), (-j, tj), (0, ta), (j, tj)]
    assert sum(d for _, d in segs) == pytest.approx(T, rel=1e-9)
    p, vel, acc, vmax, amax = _integrate_jerk(segs)
    assert p == pytest.approx(distance, rel=1e-9)
    assert abs(vel) < 1e-6 * v and abs(acc) < 1e-6 * a
    assert vmax <= v * (1 + 1e-9) and amax <= a * (1 + 1e-9)


def test_s_curve_tends_to_trapezoid_and_is_slower():
    d = np.linspace(0.0, 400.0, 41)
    trap = pc.joint_move_time(d, 100.0, 100.0)
    assert np.all(pc.joint_move_time(d, 100.0, 100.0, jerk=1e9) == pytest.approx(trap, abs=1e-5))
    assert np.all(pc.joint_move_time(d, 100.0, 100.0, jerk=200.0) >= trap - 1e-12)


@pytest.mark.parametrize("limits,ranges,jerk", [
    (pc.UTR_LIMITS, pc.UTR_JOINT_RANGES, None),
    (pc.BOTH_LIMITS, np.vstack([pc.UTR_JOINT_RANGES, pc.PA10_JOINT_RANGES]), None),
    (pc.UTR_LIMITS, pc.UTR_JOINT_RANGES, 1000.0),
])
def test_matrix_is_symmetric_metric_and_matches_pairwise(limits, ranges, jerk):
    q = pc.random_configurations(40, ranges, rng=7)
    c = pc.move_time_matrix(q, limits, jerk=jerk, block_rows=7)
    assert np.allclose(c, c.T) and np.all(np.diag(c) == 0) and np.all(c[~np.eye(40, dtype=bool)] > 0)
    # triangle inequality over every triple
    assert np.all(c[:, None, :] <= c[:, :, None] + c[None, :, :] + 1e-12)
    i, j = 3, 17
    per_joint = [pc.joint_move_time(q[i, k] - q[j, k], limits[k, 0], limits[k, 1], None if jerk is None else jerk)
                 for k in range(limits.shape[0])]
    assert c[i, j] == pytest.approx(max(per_joint))
    assert pc.move_time(q[i], q[j], limits, jerk=jerk) == pytest.approx(c[i, j])
    d = pc.move_time_matrix(q, limits, jerk=jerk, diagonal=pc.PROHIBITED)
    assert np.all(np.diag(d) == 99999.0)


def test_table_4_3_limits_and_bad_limits():
    assert pc.UTR_LIMITS[2] == pytest.approx(np.deg2rad([45.0, 135.0]))
    assert pc.UTR_LIMITS[3] == pytest.approx([100.0, 100.0])
    with pytest.raises(ValueError, match="limits"):
        pc.move_time_matrix(np.zeros((3, 5)), np.ones((5, 3)))
    with pytest.raises(ValueError, match="configs"):
        pc.move_time_matrix(np.zeros((3, 4)))


# ------------------------------------------------------------------ solvers


@pytest.mark.parametrize("open_path,start", [(False, None), (True, None), (True, 2)])
def test_exact_solvers_agree_with_enumeration(open_path, start):
    rng = np.random.default_rng(11 + (start or 0) + open_path)
    for trial in range(8):
        n = int(rng.integers(4, 9))
        c = _utr_matrix(n, trial) if trial % 2 else _random_symmetric(n, trial)
        ref = _brute_reference(c.tolist(), open_path, start)
        for solver in (tsp.solve_brute_force, tsp.solve_held_karp, tsp.solve_branch_and_bound, tsp.solve_exact):
            res = solver(c, open_path=open_path, start=start)
            _check_result(res, c, open_path, start)
            assert res.optimal, solver.__name__
            assert res.cost == pytest.approx(ref, rel=1e-12, abs=1e-12), solver.__name__
        for solver in (tsp.solve_nearest_neighbour, tsp.solve_local_search):
            res = solver(c, open_path=open_path, start=start)
            _check_result(res, c, open_path, start)
            assert res.cost >= ref - 1e-9
        ttr = tsp.solve_branch_and_bound(c, open_path=open_path, start=start, to_the_right=True)
        _check_result(ttr, c, open_path, start)
        assert ttr.cost >= ref - 1e-9 and ttr.lower_bound <= ref + 1e-9


@pytest.mark.parametrize("n", [13, 15])
def test_exact_and_little_agree_with_held_karp(n):
    for seed in range(2):
        c = _utr_matrix(n, 100 + seed)
        hk = tsp.solve_held_karp(c)
        ex = tsp.solve_exact(c)
        bb = tsp.solve_branch_and_bound(c)
        for r in (ex, bb):
            _check_result(r, c)
            assert r.optimal and r.cost == pytest.approx(hk.cost, rel=1e-12)
        op = tsp.solve_exact(c, open_path=True, start=4)
        assert op.optimal and op.cost == pytest.approx(tsp.solve_held_karp(c, open_path=True, start=4).cost)


def test_figure_4_3_matrix():
    exact = tsp.solve_brute_force(FIG_4_3)
    assert exact.cost == pytest.approx(_brute_reference(np.where(np.eye(10, dtype=bool), 0, FIG_4_3).tolist()))
    bb = tsp.solve_branch_and_bound(FIG_4_3)
    assert bb.optimal and bb.cost == pytest.approx(exact.cost)
    ttr = tsp.solve_branch_and_bound(FIG_4_3, to_the_right=True)
    _check_result(ttr, FIG_4_3)
    assert ttr.lower_bound <= exact.cost <= ttr.cost
    # Little's root bound is the sum of the row and column reductions
    m = FIG_4_3.astype(float).copy()
    np.fill_diagonal(m, np.inf)
    r = m.min(1)
    col = (m - r[:, None]).min(0)
    assert ttr.lower_bound >= r.sum() + col.sum() - 1e-9


def test_line_and_circle_instances_with_known_optima():
    rng = np.random.default_rng(5)
    x = np.sort(rng.uniform(0, 100, 80))
    rng.shuffle(x)
    line = np.abs(x[:, None] - x[None, :])
    res = tsp.solve_exact(line)
    _check_result(res, line)
    assert res.optimal and res.cost == pytest.approx(2 * (x.max() - x.min()))
    path = tsp.solve_exact(line, open_path=True)
    assert path.optimal and path.cost == pytest.approx(x.max() - x.min())
    # convex position: the optimal tour is the polygon (perimeter known)
    ang = np.sort(rng.uniform(0, 2 * np.pi, 120))
    pts = np.c_[np.cos(ang), np.sin(ang)] * 500.0
    perim = float(np.linalg.norm(pts - np.roll(pts, -1, axis=0), axis=1).sum())
    perm = rng.permutation(120)
    circ = np.linalg.norm(pts[perm][:, None] - pts[perm][None], axis=2)
    for res in (tsp.solve_exact(circ), tsp.solve_local_search(circ, time_limit=0.3)):
        _check_result(res, circ)
        assert res.cost == pytest.approx(perim, rel=1e-9)
    nn = tsp.solve_nearest_neighbour(circ)
    _check_result(nn, circ)
    assert nn.cost >= perim - 1e-9


def test_larger_utr_instance_local_near_exact_and_time_limit():
    c = _utr_matrix(150, 3)
    ex = tsp.solve_exact(c)
    _check_result(ex, c)
    assert ex.optimal
    loc = tsp.solve_local_search(c, time_limit=0.5, use_fast_tsp=False)
    _check_result(loc, c)
    nn = tsp.solve_nearest_neighbour(c)
    assert ex.cost <= loc.cost <= nn.cost
    assert loc.cost <= 1.02 * ex.cost
    ttr = tsp.solve(c, "to-the-right")
    _check_result(ttr, c)
    assert ttr.lower_bound <= ex.cost + 1e-9 <= ttr.cost + 2e-9
    short = tsp.solve(c, "exact", time_limit=0.05)
    _check_result(short, c)
    assert short.lower_bound <= ex.cost + 1e-9
    bb = tsp.solve(c, "bnb", time_limit=0.3)
    _check_result(bb, c)
    assert bb.lower_bound <= ex.cost + 1e-9


@pytest.mark.parametrize("bad,match", [
    (np.ones((3, 4)), "square"),
    (np.array([[0, 1, 2], [1, 0, 3], [2, 3.5, 0]]), "symmetric"),
    (np.array([[0, -1], [-1, 0]]), "negative"),
    (np.array([[0, np.nan], [np.nan, 0]]), "NaN"),
    (np.zeros((1, 1)), "at least 2"),
    ([["a", "b"], ["c", "d"]], "numeric"),
])
def test_bad_matrices_raise(bad, match):
    with pytest.raises(ValueError, match=match):
        tsp.solve(bad, "exact")
    with pytest.raises(ValueError, match="method"):
        tsp.solve(np.ones((3, 3)), "genetic")
    with pytest.raises(ValueError, match="start"):
        tsp.solve(np.ones((3, 3)), "exact", open_path=True, start=5)


# ------------------------------------------------------------------ IK branches (generalised TSP)


def _gtsp_reference(d, closed):
    """Every order × every branch choice, in plain Python."""
    n, k = d.shape[:2]
    present = [[b for b in range(k) if np.isfinite(d[i, b]).any()] for i in range(n)]
    best = math.inf
    for perm in itertools.permutations(range(1, n)):
        order = (0,) + perm if closed else None
        orders = [order] if closed else [p for p in itertools.permutations(range(n))]
        for o in orders:
            for br in itertools.product(*[present[v] for v in o]):
                c = sum(d[o[t], br[t], o[t + 1], br[t + 1]] for t in range(n - 1))
                if closed:
                    c += d[o[-1], br[-1], o[0], br[0]]
                best = min(best, c)
        if not closed:
            break
    return best


@pytest.mark.parametrize("closed", [True, False])
def test_gtsp_exact_and_heuristic_agree_with_enumeration(closed):
    rng = np.random.default_rng(21 + closed)
    for trial in range(3):
        n = int(rng.integers(3, 6))
        views = [pc.random_configurations(int(rng.integers(1, 4)), rng=rng) for _ in range(n)]
        d = gtsp.branch_cost_tensor(views)
        ref = _gtsp_reference(d, closed)
        for method in ("exact", "brute_force", "heuristic"):
            res = gtsp.solve_gtsp(d, method, open_path=not closed)
            assert sorted(res.order.tolist()) == list(range(n))
            assert res.cost == pytest.approx(gtsp.plan_cost(d, res.order, res.branches, closed))
            assert res.lower_bound <= ref + 1e-9 and res.cost >= ref - 1e-9
            if method != "heuristic":
                assert res.optimal and res.cost == pytest.approx(ref)


@pytest.mark.parametrize("closed", [True, False])
def test_gtsp_integer_program_and_local_search_on_16_branch_views(closed):
    """7 views x 16 IK-like branches, where the heuristic does not prove itself: the integer
    program (fans, cuts, reduced-cost fixing) against enumeration of every order; its root LP
    bound lies between the cheapest-pair bound and the optimum; the local search keeps its
    tracked cost and never worsens its start."""
    for seed in (3, 4):
        d = gtsp._validate_tensor(gtsp.branch_cost_tensor(gtsp.synthetic_branches(7, rng=seed), pc.BOTH_LIMITS))
        ref_order, ref_br, ref = gtsp._brute_force(d, closed)
        start = np.random.default_rng(seed).permutation(7)
        br0, c0 = gtsp.choose_branches(d, start, closed)
        (order, br), cost, lower, info = gtsp._exact_program(d, closed, None, (start, br0, c0))
        assert sorted(order.tolist()) == list(range(7))
        assert cost == pytest.approx(ref, rel=1e-12) == pytest.approx(gtsp.plan_cost(d, order, br, closed))
        assert lower == pytest.approx(ref, rel=1e-12)
        min_pair = tsp.solve_exact(gtsp._min_pair_matrix(d), open_path=not closed).cost
        assert min_pair - 1e-9 <= info["lp_bound"] <= ref + 1e-9
        o2, b2, c2 = gtsp._reinsert(d, start, br0, closed)
        assert c2 == pytest.approx(gtsp.plan_cost(d, o2, b2, closed)) and c2 <= c0 + 1e-12
        o3, b3, c3 = gtsp._local_gtsp(d, start, closed, 0.2, seed=seed)
        assert sorted(o3.tolist()) == list(range(7))
        assert c3 == pytest.approx(gtsp.plan_cost(d, o3, b3, closed)) and ref - 1e-9 <= c3 <= c0 + 1e-12


@pytest.mark.parametrize("closed", [True, False])
def test_dominated_branches_dropped_keep_the_optimum(closed):
    """Removing dominated branches keeps the optimum (brute force over every order and the
    branch DP on both tensors, 7 views x 16 branches, and random costs with planted dominated
    copies); every removed branch has a kept one no worse on every move; each view keeps one."""
    rng = np.random.default_rng(5 + closed)
    cases = [gtsp._validate_tensor(gtsp.branch_cost_tensor(gtsp.synthetic_branches(7, rng=s), pc.BOTH_LIMITS))
             for s in (1, 2)]
    raw = rng.uniform(1.0, 3.0, (6, 3, 6, 3))
    raw = 0.5 * (raw + raw.transpose(2, 3, 0, 1))
    raw[:, 2] = raw[:, 0] + rng.uniform(0.0, 0.5, (6, 6, 3))  # branch 2 no better than 0 from there
    raw[:, :, :, 2] = raw[:, :, :, 0] + rng.uniform(0.0, 0.5, (6, 3, 6))
    raw[:, 2, :, 2] = raw[:, 0, :, 0] + 1.0
    cases.append(gtsp._validate_tensor(raw))
    for d in cases:
        red, live = gtsp.drop_dominated_branches(d)
        assert live.any(axis=1).all() and (~live).any()
        assert np.array_equal(np.isfinite(red).any(axis=(2, 3)), live)
        n = d.shape[0]
        for i, b in zip(*np.nonzero(np.isfinite(d).any(axis=(2, 3)) & ~live)):
            other = live.copy()
            other[i] = False
            assert any((d[i, a][other] <= d[i, b][other]).all() and (d[:, :, i, a][other] <= d[:, :, i, b][other]).all()
                       for a in np.flatnonzero(live[i]))
        ref = gtsp._brute_force(d, closed)[2]
        got_order, got_br, got = gtsp._brute_force(red, closed)
        assert got == pytest.approx(ref, rel=1e-12)
        assert gtsp.plan_cost(d, got_order, got_br, closed) == pytest.approx(ref, rel=1e-12)
        assert live[np.arange(n), got_br].all()


def test_branch_dp_is_optimal_for_its_order_and_beats_nearest_branch():
    views = gtsp.synthetic_branches(7, rng=4)
    d = gtsp.branch_cost_tensor(views, pc.BOTH_LIMITS)
    order = np.random.default_rng(0).permutation(7)
    br, cost = gtsp.choose_branches(d, order)
    assert cost == pytest.approx(gtsp.plan_cost(d, order, br))
    # enumerate all 16^2 choices of the first two views with the DP on the rest? full check on 4 views
    sub = d[:4, :, :4, :]
    o = np.array([2, 0, 3, 1])
    best = min(gtsp.plan_cost(sub, o, np.array(b)) for b in itertools.product(range(16), repeat=4))
    assert gtsp.choose_branches(sub, o)[1] == pytest.approx(best)
    nb = gtsp.nearest_branch_plan(d, order)
    assert nb.cost >= cost - 1e-9


def test_gtsp_from_robot_ik_views():
    import cbct
    from planning.views import configurations_from_geometry

    ang = np.deg2rad(np.linspace(-170, -10, 6))
    g = cbct.circular_geometry(ang, 647.7, 647.7 + 520.7, (0.388, 0.776), (4, 4))
    qs = configurations_from_geometry(g, "both")
    assert len(qs) == 6 and all(q.shape[1] == 11 and q.shape[0] >= 1 for q in qs)
    d = gtsp.branch_cost_tensor(qs, pc.BOTH_LIMITS)
    ex = gtsp.solve_gtsp(d, "exact", time_limit=20)
    bf = gtsp.solve_gtsp(d, "brute_force")
    assert ex.optimal and ex.cost == pytest.approx(bf.cost)


# ------------------------------------------------------------------ command line


def _write(path, text):
    path.write_text(text)
    return str(path)


def test_cli_costs_json(tmp_path, capsys):
    f = tmp_path / "c.csv"
    np.savetxt(f, FIG_4_3, delimiter=",")
    ref = tsp.solve_brute_force(FIG_4_3).cost
    for method in ("exact", "bnb", "to-the-right", "nearest", "local"):
        assert cli_main(["plan", "--costs", str(f), "--method", method, "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert set(out) >= {"order", "cost", "lower_bound", "optimal", "seconds"}
        assert sorted(out["order"]) == list(range(10))
        assert out["cost"] == pytest.approx(tsp.tour_cost(tsp.validate_costs(FIG_4_3), out["order"]))
        assert out["lower_bound"] <= ref + 1e-9 <= out["cost"] + 2e-9
        if method in ("exact", "bnb"):
            assert out["optimal"] and out["cost"] == pytest.approx(ref)
    assert cli_main(["plan", "--costs", str(f), "--open", "--start", "3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["order"][0] == 3 and out["optimal"]
    assert out["cost"] == pytest.approx(
        _brute_reference(np.where(np.eye(10, dtype=bool), 0, FIG_4_3).tolist(), True, 3))


def test_cli_views_and_random_views(tmp_path, capsys):
    q = pc.random_configurations(8, rng=2)
    f = tmp_path / "v.csv"
    np.savetxt(f, q, delimiter=",", header="s1,s2,theta3,s4,theta5", comments="")
    assert cli_main(["plan", "--configs", str(f), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    c = pc.move_time_matrix(q)
    assert out["optimal"] and out["cost"] == pytest.approx(_brute_reference(c.tolist()))
    assert out["given_order_cost"] == pytest.approx(tsp.tour_cost(c, np.arange(8)))
    # several branches per view through a 'view' column
    views = gtsp.synthetic_branches(4, rng=1)
    rows = np.concatenate([np.c_[np.full(len(v), i), v] for i, v in enumerate(views)])
    f2 = tmp_path / "b.csv"
    np.savetxt(f2, rows, delimiter=",", header="view," + ",".join(f"j{k}" for k in range(11)), comments="")
    assert cli_main(["plan", "--configs", str(f2), "--robot", "both", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    d = gtsp.branch_cost_tensor(views, pc.BOTH_LIMITS)
    assert out["optimal"] and out["cost"] == pytest.approx(_gtsp_reference(d, True))
    assert out["given_order_nearest_branch_cost"] >= out["given_order_cost"] - 1e-9
    assert cli_main(["plan", "--random-views", "9", "--seed", "3"]) == 0
    text = capsys.readouterr().out
    assert "random order" in text and "optimised" in text


@pytest.mark.parametrize("content,args", [
    ("1,2\n3\n", []),
    ("0,1,2\n1,0,3\n2,4,0\n", []),
    ("0,-1\n-1,0\n", []),
    ("0,nan\nnan,0\n", []),
    ("0\n", []),
    ("a,b\nc,d\n", []),
    ("0,1\n1,0\n", ["--time-limit", "-1"]),
])
def test_cli_bad_input(tmp_path, capsys, content, args):
    f = _write(tmp_path / "bad.csv", content)
    assert cli_main(["plan", "--costs", f, *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cbct plan: error:")
    assert cli_main(["plan", "--costs", str(tmp_path / "missing.csv")]) == 2
    assert "missing.csv" in capsys.readouterr().err
    bad_views = _write(tmp_path / "v.csv", "a,b\n1,2\n")
    assert cli_main(["plan", "--configs", bad_views]) == 2
    assert "joint columns" in capsys.readouterr().err


# ------------------------------------------------------------------ views through the robots


def test_random_view_ranges_lie_inside_the_robots_joint_limits():
    from robots.pa10 import PA10_DEFAULT_LIMITS
    from robots.utr import UTR, UTR_DEFAULT_LIMITS

    r = pc.UTR_JOINT_RANGES
    assert np.all(r[:, 0] >= UTR_DEFAULT_LIMITS[:, 0]) and np.all(r[:, 1] <= UTR_DEFAULT_LIMITS[:, 1])
    assert r[:, 1] - r[:, 0] == pytest.approx(2 * pc.UTR_IMAGING_HALF_WIDTHS)
    assert np.array_equal(pc.PA10_JOINT_RANGES, PA10_DEFAULT_LIMITS)
    q = pc.random_configurations(200, rng=1)
    UTR().chain.check_configuration(q, "q", enforce_limits=True)  # raises if any joint is outside
    # tube elevation about vertical: the focal spot's central ray points upwards (base +y)
    assert np.all(UTR().tube(q)[1][:, 1] > np.sin(np.deg2rad(45.0)) - 1e-9)


def _arc_geometry(degrees):
    import cbct

    return cbct.circular_geometry(np.deg2rad(np.asarray(degrees, float)), 647.7, 647.7 + 520.7, (0.388, 0.776), (4, 4))


def _assert_realises(g, view, q_both):
    """Forward kinematics of a [UTR, PA-10] row puts source and detector where view asks."""
    from cbct import Geometry
    from robots import realised_poses

    r = Geometry.from_poses(*realised_poses(q_both[None, :5], q_both[None, 5:]), (4, 4), (0.388, 0.776))
    assert r.source[0] == pytest.approx(g.source[view], abs=1e-6)
    assert r.detector[0] == pytest.approx(g.detector[view], abs=1e-6)
    assert r.u[0] == pytest.approx(g.u[view], abs=1e-9) and r.v[0] == pytest.approx(g.v[view], abs=1e-9)


def test_view_branches_are_robot_pairs_that_realise_each_view():
    from planning.views import view_branches

    g = _arc_geometry([-250, -120, -60, 40])
    vb = view_branches(g, "both")
    assert vb.n_views == 4 and list(vb.views) == [1, 2] and [i for i, _ in vb.unreachable] == [0, 3]
    assert all("outside" in reason for _, reason in vb.unreachable)
    for m, view in enumerate(vb.views):
        assert vb.configs[m].shape[1] == 11 and vb.configs[m].shape[0] >= 2
        assert len({tuple(np.round(q, 9)) for q in vb.configs[m]}) == vb.configs[m].shape[0]
        for q in vb.configs[m]:
            _assert_realises(g, view, q)
    utr = view_branches(g, "utr")
    assert [c.shape[1] for c in utr.configs] == [5, 5]
    # a pair move takes as long as the slower robot
    a, b = vb.configs[0][0], vb.configs[1][-1]
    t = max(pc.move_time(a[:5], b[:5], pc.UTR_LIMITS), pc.move_time(a[5:], b[5:], pc.PA10_LIMITS))
    assert pc.move_time(a, b, pc.BOTH_LIMITS) == pytest.approx(t)


def test_cli_views_pose_file_through_the_robots(tmp_path, capsys):
    from cbct.io import write_poses
    from planning.views import view_branches

    deg = [-250, -150, -95, -40, -175, 55, -120]  # views 0 and 5 are out of the robots' reach
    g = _arc_geometry(deg)
    f = tmp_path / "poses.txt"
    write_poses(f, g)
    assert cli_main(["plan", "--views", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "2 of 7 views cannot be reached" in err[0] and "view 0: " in err[0]
    assert cli_main(["plan", "--views", str(f), "--skip-unreachable", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [u["view"] for u in out["unreachable"]] == [0, 5] and all(u["reason"] for u in out["unreachable"])
    assert sorted(out["order"]) == [1, 2, 3, 4, 6] and out["robot"] == "both"
    vb = view_branches(g, "both")
    d = gtsp.branch_cost_tensor(vb.configs, pc.BOTH_LIMITS)
    ref = gtsp.solve_gtsp(d, "brute_force")
    assert out["optimal"] and out["cost"] == pytest.approx(ref.cost, rel=1e-9)
    # the printed configurations, in visiting order, are the chosen branches and realise the views
    qs = np.array(out["configurations"])
    for view, q in zip(out["order"], qs):
        assert out["branches"][str(view)] < out["branch_counts"][str(view)]
        _assert_realises(g, view, q)
    moves = pc.move_time_matrix(qs, pc.BOTH_LIMITS)
    assert out["cost"] == pytest.approx(tsp.tour_cost(moves, np.arange(len(qs))), rel=1e-9)
    assert out["random_order_nearest_branch_cost"] >= out["random_order_cost"] - 1e-9 >= out["cost"] - 2e-9
    assert cli_main(["plan", "--views", str(f), "--skip-unreachable", "--robot", "utr"]) == 0
    text = capsys.readouterr().out
    assert "random order" in text and "optimised" in text and "unreachable  view 5: " in text
    bad = _write(tmp_path / "bad.txt", "1 2 3\n")
    assert cli_main(["plan", "--views", bad]) == 2
    assert "12 numbers" in capsys.readouterr().err


# ------------------------------------------------------------------ solver internals


def _all_tours(n):
    """Every closed tour of 0..n-1 as an (count, n) array (city 0 first, one direction)."""
    rest = [p for p in itertools.permutations(range(1, n)) if p[0] < p[-1]]
    return np.array([(0,) + p for p in rest])


def test_cuts_found_are_valid_for_every_tour_and_cut_off_the_lp_point():
    from planning import exact

    found = {"subtour": 0, "comb": 0}
    rng = np.random.default_rng(3)
    for seed in range(14):
        if seed < 10:
            n = 8
            c = _utr_matrix(n, seed) if seed % 2 else _random_symmetric(n, seed)
        else:
            # two triangles joined by a matching (the subtour LP's half-integral "prism"), then
            # two more cities: its LP point violates a blossom with the triangle as handle
            n = 8
            c = np.full((n, n), 10.0) + rng.uniform(0, 0.1, (n, n))
            for tri in ((0, 1, 2), (3, 4, 5)):
                for i, j in itertools.combinations(tri, 2):
                    c[i, j] = 1.0 + rng.uniform(0, 0.1)
            for i, j in ((0, 3), (1, 4), (6, 7), (2, 6), (5, 7)):
                c[i, j] = rng.uniform(0, 0.1)
            c = np.triu(c, 1) + np.triu(c, 1).T
        tours = _all_tours(n)  # 2520 tours
        a, b = tours, np.roll(tours, -1, axis=1)
        ei, ej = np.triu_indices(n, 1)
        pool = exact._CutPool(n)
        lp = exact._LP(c, n, ei, ej, pool)
        for _ in range(10):
            status, x, obj, *_ = lp.solve()
            before = len(pool)
            if not exact._separate(n, ei, ej, x, pool):
                break
            rows = pool.rows(ei, ej, ("test", seed)).toarray()
            # every new cut is violated by the LP point it was separated from
            assert np.all(rows[before:] @ x > np.asarray(pool.rhs[before:]) + 1e-7)
        if not len(pool):
            continue
        rows = pool.rows(ei, ej, ("test", seed)).toarray()
        # incidence vectors of all tours on the edge list (ei < ej)
        idx = np.full((n, n), -1)
        idx[ei, ej] = np.arange(len(ei))
        inc = np.zeros((len(tours), len(ei)))
        np.put_along_axis(inc, idx[np.minimum(a, b), np.maximum(a, b)], 1.0, axis=1)
        assert np.all(inc @ rows.T <= np.asarray(pool.rhs)[None, :] + 1e-9)
        for kind in pool.kinds:
            found[kind] += 1
        # the LP with the cuts stays a lower bound: below the best tour
        assert obj <= float((inc @ c[ei, ej]).min()) + 1e-9
    assert found["subtour"] > 0 and found["comb"] > 0


def test_warm_started_lp_equals_the_linprog_lp_and_both_prove_the_same_optimum(monkeypatch):
    """The branch and cut's warm-started HiGHS LP (SciPy's bindings) against linprog from
    scratch: the same optimum value and reduced costs under the same cuts and the random bounds
    of branch-and-cut nodes, infeasible nodes included; then the whole exact solver on both."""
    from planning import _lp, exact

    if _lp.highs_core() is None:
        pytest.skip("this SciPy has no HiGHS bindings: only the linprog path exists")
    rng = np.random.default_rng(8)
    n = 40
    c = _utr_matrix(n, 21)
    ei, ej = np.triu_indices(n, 1)
    pool = exact._CutPool(n)
    warm, cold = exact._LP(c, n, ei, ej, pool), exact._LP(c, n, ei, ej, pool, warm=False)
    assert warm.lp.warm and not cold.lp.warm
    for _ in range(8):  # cutting rounds: rows are added to the warm LP between solves
        s_w, x_w, obj_w, rc_w, *_ = warm.solve()
        s_c, x_c, obj_c, rc_c, *_ = cold.solve()
        assert s_w == s_c == 0 and obj_w == pytest.approx(obj_c, rel=1e-10)
        if not exact._separate(n, ei, ej, x_c, pool):
            break
    assert len(pool) > 0
    statuses = set()
    for _ in range(30):  # node bounds: some edges fixed to 0 or 1
        lo, hi = np.zeros(len(ei)), np.ones(len(ei))
        pick = rng.choice(len(ei), 6, replace=False)
        ones = pick[:rng.integers(0, 4)]
        lo[ones] = 1.0
        hi[pick[len(ones):]] = 0.0
        (s_w, _, obj_w, rc_w, *_), (s_c, _, obj_c, rc_c, *_) = warm.solve(lo, hi), cold.solve(lo, hi)
        assert s_w == s_c
        statuses.add(s_w)
        if s_w == 0:
            assert obj_w == pytest.approx(obj_c, rel=1e-9)
            # the duals may differ (degenerate LPs) but each must be a valid certificate: forcing
            # a free edge into the LP raises its value by at least that edge's reduced cost
            free = np.flatnonzero((lo == 0) & (hi == 1))
            for rc, obj in ((rc_w, obj_w), (rc_c, obj_c)):
                for e in free[np.argsort(-rc[free])][:2]:
                    forced = lo.copy()
                    forced[e] = 1.0
                    s_f, _, obj_f, *_ = cold.solve(forced, hi)
                    assert s_f == 2 or obj_f >= obj + rc[e] - 1e-7 * obj
    assert 0 in statuses
    ref = tsp.solve_exact(c)
    monkeypatch.setattr(_lp, "highs_core", lambda: None)
    slow = tsp.solve_exact(c)
    assert ref.optimal and slow.optimal and ref.cost == pytest.approx(slow.cost, rel=1e-12)


def test_local_search_moves_keep_the_tracked_cost_and_beat_two_opt_alone():
    from planning.local_search import local_search_tour

    c = _utr_matrix(300, 9)
    deep, info = local_search_tour(c, time_limit=None, kicks=3000, use_fast_tsp=False, seed=2)
    assert sorted(deep.tolist()) == list(range(300))
    # the kernel accumulates move gains; they must add up to the recomputed tour cost
    assert info["tracked_cost"] == pytest.approx(tsp.tour_cost(c, deep), abs=1e-9)
    plain, info0 = local_search_tour(c, time_limit=None, kicks=0, use_fast_tsp=False, k_deep=0)
    descent, info1 = local_search_tour(c, time_limit=None, kicks=0, use_fast_tsp=False, k_deep=5)
    assert info1["tracked_cost"] == pytest.approx(tsp.tour_cost(c, descent), abs=1e-9)
    # a 3-opt local optimum is a 2-opt/Or-opt one too, reached from the same start: not worse
    assert tsp.tour_cost(c, descent) <= tsp.tour_cost(c, plain) + 1e-9
    assert tsp.tour_cost(c, deep) <= tsp.tour_cost(c, descent) + 1e-9


def _held_karp_cost(c):
    return tsp.solve_held_karp(c).cost


def test_lin_kernighan_chains_keep_the_tracked_cost_and_beat_plain_three_opt():
    from planning.local_search import local_search_tour, neighbour_lists

    c = _utr_matrix(400, 4)
    nb = neighbour_lists(c, 8)
    start = np.random.default_rng(0).permutation(400)
    costs = {}
    for steps in (1, 10):
        # the same start and candidates: 3-opt descent vs LK descent, then with kicks
        t, info = local_search_tour(c, time_limit=None, kicks=0, initial_tour=start, neighbours=nb, chains=1,
                                    lk_steps=steps)
        assert sorted(t.tolist()) == list(range(400))
        assert info["tracked_cost"] == pytest.approx(tsp.tour_cost(c, t), abs=1e-9)
        costs[steps] = tsp.tour_cost(c, t)
        t2, info2 = local_search_tour(c, time_limit=None, kicks=1000, initial_tour=t, neighbours=nb, chains=1,
                                      lk_steps=steps, seed=3)
        assert info2["tracked_cost"] == pytest.approx(tsp.tour_cost(c, t2), abs=1e-9)
        assert tsp.tour_cost(c, t2) <= costs[steps] + 1e-9  # never worse than its start
    # deep moves reach a much better local optimum from a random tour (typically 2-3x closer)
    assert costs[10] < costs[1]


def test_heuristic_with_merging_agrees_with_held_karp_and_never_worsens_its_start():
    from planning.local_search import local_search_tour

    for seed in range(3):
        c = _utr_matrix(14, seed) if seed < 2 else _random_symmetric(14, seed)
        opt = _held_karp_cost(c)
        start = np.random.default_rng(seed).permutation(14)
        t, info = local_search_tour(c, time_limit=0.3, merge=True, chains=3, initial_tour=start, seed=seed)
        assert sorted(t.tolist()) == list(range(14))
        assert info["tracked_cost"] == pytest.approx(tsp.tour_cost(c, t), abs=1e-9)
        assert tsp.tour_cost(c, t) == pytest.approx(opt, rel=1e-9)
        assert info["merges"] and all(m["cost"] <= m["best_parent_cost"] + 1e-9 for m in info["merges"])
    c = _utr_matrix(200, 5)
    start = np.random.default_rng(1).permutation(200)
    res = tsp.solve_local_search(c, time_limit=0.6, initial_order=start, use_fast_tsp=False)
    _check_result(res, c)
    assert res.cost <= tsp.tour_cost(c, start)
    assert len(res.info["merges"]) == 2


def test_merge_tours_is_optimal_over_the_union_graph():
    from planning.exact import merge_tours

    rng = np.random.default_rng(7)
    for seed in range(4):
        n = 12
        c = _utr_matrix(n, 20 + seed) if seed % 2 else _random_symmetric(n, seed)
        tours = [rng.permutation(n) for _ in range(3)]
        merged, info = merge_tours(c, tours)
        assert sorted(merged.tolist()) == list(range(n))
        # independent truth: Held-Karp on the matrix where edges outside the union cost more
        # than any tour
        allowed = np.zeros((n, n), dtype=bool)
        for t in tours:
            allowed[t, np.roll(t, -1)] = allowed[np.roll(t, -1), t] = True
        a, b = merged, np.roll(merged, -1)
        assert allowed[a, b].all()  # the merged tour uses union edges only
        restricted = np.where(allowed, c, c + 1000.0)
        assert tsp.tour_cost(c, merged) == pytest.approx(_held_karp_cost(restricted), rel=1e-9)
        assert tsp.tour_cost(c, merged) <= min(tsp.tour_cost(c, t) for t in tours) + 1e-9
    with pytest.raises(ValueError, match="tours"):
        merge_tours(c, [np.arange(n - 1)])


def test_alpha_values_are_the_forced_one_tree_increase_and_the_bound_is_valid():
    from scipy.sparse.csgraph import minimum_spanning_tree

    from planning.local_search import _alpha_values, alpha_neighbour_lists

    n = 9
    c = _utr_matrix(n, 11)
    pi = np.random.default_rng(2).uniform(-0.3, 0.3, n)
    alpha = _alpha_values(c, pi)
    cp = c + pi[:, None] + pi[None, :]

    def one_tree(w):
        # minimum spanning tree of nodes 1..n-1 plus node 0's two cheapest edges
        sub = w[1:, 1:] + 100.0  # positive weights: zeros are "no edge" for scipy
        np.fill_diagonal(sub, 0.0)
        return minimum_spanning_tree(sub).sum() - 100.0 * (n - 2) + np.sort(w[0, 1:])[:2].sum()

    base = one_tree(cp)
    for i in range(n):
        for j in range(i + 1, n):
            forced = cp.copy()
            forced[i, j] = forced[j, i] = cp[i, j] - 50.0  # cheap enough to be in every 1-tree
            assert alpha[i, j] == pytest.approx(one_tree(forced) + 50.0 - base, abs=1e-9)
            assert alpha[i, j] >= -1e-9
    # the ascent's 1-tree bound is below the optimum, the lists are valid candidates
    c = _utr_matrix(13, 3)
    lists, bound = alpha_neighbour_lists(c, 5)
    assert bound <= _held_karp_cost(c) + 1e-9
    assert lists.shape == (13, 5) and np.all(lists != np.arange(13)[:, None])
    assert all(len(set(row)) == 5 for row in lists.tolist())


@pytest.mark.parametrize("closed", [True, False])
@pytest.mark.parametrize("flow", [True, False])
def test_gtsp_integer_program_guessed_gaps_and_flow_match_enumeration(closed, flow):
    """The integer program's guessed-gap rounds (reduced-cost fixing at fractions of the gap,
    a cutoff, then the full gap) with and without the view-level flow rows: the optimum of
    every order enumerated with the branch DP, from a poor start plan, on synthetic IK branches
    and on random costs (many cheap subtours)."""
    rng = np.random.default_rng(11 + 2 * closed + flow)
    cases = [gtsp._validate_tensor(gtsp.branch_cost_tensor(gtsp.synthetic_branches(7, rng=s), pc.BOTH_LIMITS))
             for s in (6, 7)]
    for _ in range(2):
        d = rng.uniform(1.0, 10.0, (8, 3, 8, 3))
        cases.append(gtsp._validate_tensor(np.minimum(d, d.transpose(2, 3, 0, 1))))
    for d in cases:
        n = d.shape[0]
        ref = gtsp._brute_force(d, closed)[2]
        start = rng.permutation(n)
        br0, c0 = gtsp.choose_branches(d, start, closed)
        for fractions in ((0.25, 0.5), (0.05, 0.1, 0.2, 0.4, 0.8), ()):
            (order, br), cost, lower, info = gtsp._exact_program(d, closed, None, (start, br0, c0),
                                                                 guess_fractions=fractions, flow=flow)
            assert sorted(order.tolist()) == list(range(n))
            assert cost == pytest.approx(ref, rel=1e-12) == pytest.approx(gtsp.plan_cost(d, order, br, closed))
            assert lower == pytest.approx(ref, rel=1e-12)


def test_binary_program_cutoff_and_start():
    """solve_binary_program against enumeration of every 0/1 point: the optimum, "infeasible"
    below a cutoff under the optimum, the optimum again with a cutoff above it or a start."""
    import itertools

    from planning._lp import solve_binary_program

    rng = np.random.default_rng(3)
    c = rng.uniform(-5.0, 5.0, 8)
    a = rng.integers(0, 3, (3, 8)).astype(float)
    hi = np.array([6.0, 5.0, 7.0])
    pts = np.array(list(itertools.product([0, 1], repeat=8)), dtype=float)
    ok = (pts @ a.T <= hi).all(axis=1)
    best = float((pts[ok] @ c).min())
    lo = np.full(3, -np.inf)
    st, x, obj, _ = solve_binary_program(c, a, lo, hi)
    assert st == "optimal" and obj == pytest.approx(best) and (a @ x <= hi + 1e-9).all()
    assert solve_binary_program(c, a, lo, hi, cutoff=best - 0.1)[0] == "infeasible"
    assert solve_binary_program(c, a, lo, hi, cutoff=best + 0.1)[2] == pytest.approx(best)
    feasible = pts[ok][np.argmax(pts[ok] @ c)]
    assert solve_binary_program(c, a, lo, hi, start=feasible)[2] == pytest.approx(best)
    # continuous columns: all continuous is the LP (scipy's linprog), half continuous lies between
    from scipy.optimize import linprog

    hi_f = hi - 0.5  # fractional right-hand sides: the LP optimum is fractional
    best_f = float((pts[(pts @ a.T <= hi_f).all(axis=1)] @ c).min())
    lp = linprog(c, A_ub=a, b_ub=hi_f, bounds=(0, 1), method="highs").fun
    st, x, obj, _ = solve_binary_program(c, a, lo, hi_f, integer=np.zeros(8, dtype=bool))
    assert st == "optimal" and obj == pytest.approx(lp) and lp < best_f - 1e-6
    half = np.arange(8) < 4
    st, x, obj, _ = solve_binary_program(c, a, lo, hi_f, integer=half)
    assert lp - 1e-9 <= obj <= best_f + 1e-9 and np.allclose(x[half], np.rint(x[half]))
    # integer columns with upper bounds above one: enumeration over {0, 1, 2}
    pts2 = np.array(list(itertools.product([0, 1, 2], repeat=8)), dtype=float)
    ok2 = (pts2 @ a.T <= hi).all(axis=1)
    st, x, obj, _ = solve_binary_program(c, a, lo, hi, upper=np.full(8, 2.0))
    assert obj == pytest.approx(float((pts2[ok2] @ c).min()))


@pytest.mark.parametrize("seed", [0, 1])
def test_gtsp_heuristic_reaches_brute_force_optimum(seed):
    # 8 views x 6 branches: the iterated local search runs (n >= 8) on the dominance-reduced
    # tensor; its plan must cost what it reports on the full tensor and match every order x DP
    views = [v[:6] for v in gtsp.synthetic_branches(8, rng=seed)]
    d = gtsp.branch_cost_tensor(views, pc.BOTH_LIMITS)
    h = gtsp.solve_gtsp(d, "heuristic", time_limit=2.0, seed=seed)
    bf = gtsp.solve_gtsp(d, "brute_force")
    assert sorted(h.order.tolist()) == list(range(8))
    assert h.cost == pytest.approx(gtsp.plan_cost(d, h.order, h.branches), rel=1e-12)
    assert h.cost == pytest.approx(bf.cost, rel=1e-9)
    assert h.lower_bound <= h.cost + 1e-9
