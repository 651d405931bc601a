"""Robots: kinematics against independent implementations, IK round trips, the view solver,
calibration on simulated data, positioning-error models, CSV and CLI input handling."""

import numpy as np
import pytest
from scipy.linalg import logm

from cbct.geometry import Geometry, circular_geometry
from robots.calibration import (FAROARM_ACCURACY_MM, calibrate, calibrate_from_csv, parameter_units,
                                read_measurements_csv, robot_chain, simulate_calibration, write_measurements_csv)
from robots.chain import DHChain, homogeneous, pose_difference
from cbct.study.errors import apply_uniform_errors, robot_derived_geometry
from robots.errors import (draw_unit_errors, small_rotations,
                           table_5_1_cases)
from robots.pa10 import PA10
from robots.utr import UTR, UTR_ENCODER_STEP
from robots.views import default_placement, realised_poses, solve_views

SID, IDD = 647.7, 520.7  # the dissertation's reference circle: source-isocentre, isocentre-detector (mm)
PITCH, SHAPE = (0.388, 0.776), (374, 1014)


def _reference_circle(beta_deg):
    return circular_geometry(np.deg2rad(beta_deg), SID, SID + IDD, PITCH, SHAPE)


def _rot(axis, angle):
    c, s = np.cos(angle), np.sin(angle)
    R = {"x": [[1, 0, 0], [0, c, -s], [0, s, c]], "z": [[c, -s, 0], [s, c, 0], [0, 0, 1]]}[axis]
    return homogeneous(np.array(R))


def _trans(x=0.0, y=0.0, z=0.0):
    return homogeneous(translation=(x, y, z))


def _placed_chains():
    """UTR and PA-10 with non-trivial base and tool transforms."""
    base_u = homogeneous(small_rotations(np.array([[0.3, -0.2, 1.1]]))[0], (10.0, -1150.0, 40.0))
    base_p = default_placement().pa10_base
    utr = UTR(base=base_u, focal_spot_mm=(5.0, -3.0, 12.0)).chain
    pa10 = PA10(base=base_p, tool=homogeneous(small_rotations(np.array([[0.1, 0.2, -0.3]]))[0], (4.0, 7.0, 100.0))).chain
    return utr, pa10


# -- forward kinematics ----------------------------------------------------------------------

def _independent_dh_fk(data, q):
    """FK from the exported table with elementary matrices (a second implementation)."""
    T = np.array(data["base"])
    for (theta, d, a, alpha), t, off, qi in zip(data["table"], data["joint_types"], data["joint_offsets"], q):
        if t == "R":
            theta = theta + qi + off
        else:
            d = d + qi + off
        T = T @ _rot("z", theta) @ _trans(z=d) @ _trans(x=a) @ _rot("x", alpha)
    return T @ np.array(data["tool"])


def _poe_fk(chain, q):
    """Product of exponentials from the screw axes at q = 0 (a third, independent formulation)."""
    data = chain.as_dict()
    frames = [np.array(data["base"])]
    for (theta, d, a, alpha), t, off in zip(data["table"], data["joint_types"], data["joint_offsets"]):
        th, dd = (theta + off, d) if t == "R" else (theta, d + off)
        frames.append(frames[-1] @ _rot("z", th) @ _trans(z=dd) @ _trans(x=a) @ _rot("x", alpha))
    M = frames[-1] @ np.array(data["tool"])
    T = np.eye(4)
    for i, t in enumerate(data["joint_types"]):
        w, o = frames[i][:3, 2], frames[i][:3, 3]
        E = np.eye(4)
        if t == "R":  # exponential of the twist (w, -w x o) by the closed form (Lynch & Park 3.51)
            K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
            th = q[i]
            E[:3, :3] = np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K
            E[:3, 3] = (np.eye(3) * th + (1 - np.cos(th)) * K + (th - np.sin(th)) * K @ K) @ -np.cross(w, o)
        else:
            E[:3, 3] = w * q[i]
        T = T @ E
    return T @ M


@pytest.mark.parametrize("which", ["utr", "pa10"])
def test_fk_matches_independent_implementations(which):
    chain = dict(zip(["utr", "pa10"], _placed_chains()))[which]
    q = chain.random_configurations(40, np.random.default_rng(3))
    T = chain.fk(q)
    assert T.shape == (40, 4, 4)
    for qi, Ti in zip(q, T):
        np.testing.assert_allclose(Ti, _independent_dh_fk(chain.as_dict(), qi), atol=1e-9)
        np.testing.assert_allclose(Ti, _poe_fk(chain, qi), atol=1e-8)
    # batch and single evaluations agree, and the exported data rebuilds the same chain
    np.testing.assert_allclose(chain.fk(q[7]), T[7], atol=1e-12)
    np.testing.assert_array_equal(DHChain(**chain.as_dict()).fk(q), T)


@pytest.mark.parametrize("which", ["utr", "pa10"])
def test_fk_matches_roboticstoolbox(which):
    try:
        import roboticstoolbox as rtb
        from spatialmath import SE3
    except ImportError as exc:  # optional test dependency (extra "robotics-test")
        pytest.skip(f"roboticstoolbox-python not available ({exc}); FK is still checked against two other implementations")

    chain = dict(zip(["utr", "pa10"], _placed_chains()))[which]
    data = chain.as_dict()
    links = []
    for (theta, d, a, alpha), t, off in zip(data["table"], data["joint_types"], data["joint_offsets"]):
        if t == "R":
            links.append(rtb.RevoluteDH(d=d, a=a, alpha=alpha, offset=theta + off))
        else:
            links.append(rtb.PrismaticDH(theta=theta, a=a, alpha=alpha, offset=d + off))
    robot = rtb.DHRobot(links, base=SE3(np.array(data["base"]), check=False), tool=SE3(np.array(data["tool"]), check=False))
    q = chain.random_configurations(30, np.random.default_rng(4))
    T = chain.fk(q)
    for qi, Ti in zip(q, T):
        np.testing.assert_allclose(robot.fkine(qi).A, Ti, atol=1e-8)


def test_utr_closed_forms():
    utr = UTR()
    T0 = utr.fk(np.zeros(5))
    np.testing.assert_allclose(T0[:3, 3], [75.0, 500.0, 200.0], atol=1e-12)  # the UTR base of robots.utr
    q = utr.chain.random_configurations(25, np.random.default_rng(5))
    S1, S2, t3, S4, t5 = q.T
    # hand-derived from Table 2-3: S1 along base z, S2 along x, S4 along y (up), theta3 about y
    expected = np.stack([S2 + 200 * np.sin(t3) + 75 * np.cos(t3), S4 + 500.0, S1 + 200 * np.cos(t3) - 75 * np.sin(t3)], 1)
    ray = np.cos(t5)[:, None] * np.stack([np.sin(t3), 0 * t3, np.cos(t3)], 1) + np.sin(t5)[:, None] * [0.0, 1.0, 0.0]
    spot, central = utr.tube(q)
    np.testing.assert_allclose(spot, expected, atol=1e-9)
    np.testing.assert_allclose(central, ray, atol=1e-12)


def test_pa10_closed_forms():
    pa10 = PA10()
    T0 = pa10.fk(np.zeros(6))
    np.testing.assert_allclose(T0, homogeneous(translation=(0, 0, 317 + 450 + 480 + 70)), atol=1e-12)  # upright
    rng = np.random.default_rng(6)
    t1, t2 = rng.uniform(-3, 3, 10), rng.uniform(-1.5, 1.5, 10)
    q = np.zeros((10, 6))
    q[:, 0], q[:, 1] = t1, t2
    # straight arm tilted by q2 in the vertical plane at azimuth q1: 1000 mm from the shoulder
    expected = np.stack([1000 * np.sin(t2) * np.cos(t1), 1000 * np.sin(t2) * np.sin(t1), 317 + 1000 * np.cos(t2)], 1)
    np.testing.assert_allclose(pa10.fk(q)[:, :3, 3], expected, atol=1e-9)


# -- Jacobian and condition number -----------------------------------------------------------

@pytest.mark.parametrize("which", ["utr", "pa10"])
def test_jacobian_matches_central_differences(which):
    chain = dict(zip(["utr", "pa10"], _placed_chains()))[which]
    q = chain.random_configurations(5, np.random.default_rng(7))
    J = chain.jacobian(q)
    assert J.shape == (5, 6, chain.n_joints)
    for k, qk in enumerate(q):
        Jfd = np.zeros((6, chain.n_joints))
        for j in range(chain.n_joints):
            h = 1e-5 if chain.revolute[j] else 1e-3
            dq = np.zeros(chain.n_joints)
            dq[j] = h
            Tp, Tm = chain.fk(qk + dq), chain.fk(qk - dq)
            Jfd[:3, j] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
            W = np.real(logm(Tp[:3, :3] @ Tm[:3, :3].T))
            Jfd[3:, j] = np.array([W[2, 1], W[0, 2], W[1, 0]]) / (2 * h)
        assert np.linalg.norm(Jfd - J[k]) <= 1e-6 * np.linalg.norm(J[k])
        np.testing.assert_allclose(chain.jacobian(qk), J[k], atol=1e-12)


def test_condition_number_blows_up_at_the_pa10_wrist_singularity():
    pa10 = PA10()
    q = np.array([0.3, 0.5, 1.0, 0.4, 0.8, -0.2])
    c_generic = pa10.chain.condition_number(q)
    # eq. 3.1 literally: ||J|| ||J^-1|| in the 2-norm (length-scaled, so dimensionless)
    J = pa10.chain.jacobian(q)
    J[:3] /= pa10.chain.characteristic_length_mm
    assert np.isclose(c_generic, np.linalg.norm(J, 2) * np.linalg.norm(np.linalg.inv(J), 2), rtol=1e-9)
    assert c_generic < 50
    cs = []
    for q5 in (1e-1, 1e-3, 1e-5):  # joints 4 and 6 align as q5 -> 0
        qs = q.copy()
        qs[4] = q5
        cs.append(pa10.chain.condition_number(qs))
    assert cs[0] < cs[1] < cs[2] and cs[2] > 1e4 * c_generic
    qs = q.copy()
    qs[4] = 0.0
    assert pa10.chain.condition_number(qs) > 1e12


# -- inverse kinematics ----------------------------------------------------------------------

def test_pa10_ik_round_trip_1000_configurations():
    pa10 = PA10(tool=homogeneous(translation=(0.0, 0.0, 100.0)))
    q = pa10.chain.random_configurations(1000, np.random.default_rng(8))
    T = pa10.fk(q)
    sols = pa10.ik_batch(T, turns="all")
    for qi, Ti, s in zip(q, T, sols):
        assert len(s) > 0
        assert np.min(np.max(np.abs(s.q - qi), axis=1)) < 1e-6
        assert np.all(pa10.chain.within_limits(s.q))
        dp, dr = pose_difference(pa10.fk(s.q), Ti[None])
        assert dp.max() < 1e-6 and dr.max() < 1e-9


def test_pa10_ik_gives_eight_solutions_and_reports_unreachable():
    wide = np.tile([-2 * np.pi, 2 * np.pi], (6, 1))
    pa10 = PA10(limits=wide)
    T = pa10.fk(np.array([0.4, 0.6, 0.9, 0.5, 0.7, 0.3]))
    s = pa10.ik(T)
    assert len(s) == 8
    assert len({tuple(np.round(np.mod(x, 2 * np.pi), 6)) for x in s.q}) == 8  # 8 distinct, not turns
    assert len(PA10().ik(T)) <= 8
    far = homogeneous(translation=(2000.0, 0.0, 300.0))
    res = PA10().ik(far)
    assert not res.reachable and "out of reach" in res.reason
    with pytest.raises(ValueError, match="pose"):
        PA10().ik(np.full((4, 4), np.nan))


def test_ik_at_singular_poses():
    pa10 = PA10()
    q2 = 0.5
    shoulder = np.array([0.2, q2, np.arcsin(-450 * np.sin(q2) / 480) - q2, 0.3, 0.6, 0.1])  # wrist centre on axis 1
    for q in (np.zeros(6), np.array([0.3, 0.5, 1.0, 0.4, 0.0, -0.2]), shoulder):  # upright / q5 = 0 / shoulder
        T = pa10.fk(q)
        s = pa10.ik(T, q_ref=q)
        assert len(s) >= 1 and np.min(np.max(np.abs(s.q - q), axis=1)) < 1e-9  # the hint fixes the free angle
        dp, dr = pose_difference(pa10.fk(s.q), T[None])
        assert dp.max() < 1e-6 and dr.max() < 1e-9
    # UTR: a vertical central ray (source straight below the isocentre) leaves the azimuth free
    utr = default_placement().utr()
    s = utr.ik([0.0, -SID, 0.0], [0.0, IDD, 0.0], theta3_hint=0.4)
    assert len(s) == 2 and np.isclose(s.q[0, 2], 0.4) and np.allclose(s.q[:, 4], np.pi / 2)
    spot, ray = utr.tube(s.q)
    np.testing.assert_allclose(spot, [[0.0, -SID, 0.0]] * 2, atol=1e-9)
    np.testing.assert_allclose(ray, [[0.0, 1.0, 0.0]] * 2, atol=1e-12)


def test_utr_ik_round_trip_1000_configurations():
    utr = UTR(base=_placed_chains()[0].base, focal_spot_mm=(5.0, -3.0, 12.0))
    q = utr.chain.random_configurations(1000, np.random.default_rng(9))
    spot, ray = utr.tube(q)
    sols = utr.ik_batch(spot, spot + 700.0 * ray, turns="all")
    for qi, p, r, s in zip(q, spot, ray, sols):
        assert 1 <= len(s) <= 2 * 2  # two branches (times 2 pi turns of theta5 at most)
        assert np.min(np.max(np.abs(s.q - qi), axis=1)) < 1e-6
        p2, r2 = utr.tube(s.q)
        assert np.abs(p2 - p).max() < 1e-6
        assert np.arccos(np.clip(r2 @ r, -1, 1)).max() < 1e-9 or np.linalg.norm(r2 - r, axis=1).max() < 1e-9


def test_utr_ik_two_branches_and_limits():
    utr = UTR(limits=np.array([[-2000, 2000], [-2000, 2000], [-np.pi, np.pi], [-2000, 2000], [-np.pi, np.pi]]))
    s = utr.ik([100.0, 300.0, -50.0], [400.0, 900.0, 250.0])
    assert len(s) == 2
    a, b = s.q
    assert np.isclose(abs(np.angle(np.exp(1j * (a[2] - b[2])))), np.pi)  # theta3 + pi
    assert np.isclose(np.angle(np.exp(1j * (a[4] + b[4]))), np.pi)  # theta5 -> pi - theta5
    far = UTR().ik([3000.0, 0.0, 0.0], [3000.0, 500.0, 0.0])
    assert not far.reachable and "UTR" in far.reason and "limits" in far.reason
    with pytest.raises(ValueError, match="target_mm"):
        UTR().ik([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="source_mm"):
        UTR().ik([np.nan, 0.0, 0.0], [0.0, 1.0, 0.0])


# -- two-robot view solver -------------------------------------------------------------------

def test_view_solver_reaches_a_short_scan_arc_and_reproduces_views():
    g = _reference_circle(np.linspace(-190.0, 10.0, 41))
    sol = solve_views(g)
    assert sol.reachable.all() and sol.n_pairs.min() >= 1 and not sol.unreachable
    for i in range(g.n_views):
        pairs = sol.pairs(i)
        h = Geometry.from_poses(*realised_poses(np.array([a for a, _ in pairs]), np.array([b for _, b in pairs])),
                                g.shape, PITCH)
        for key in ("source", "detector", "u", "v"):
            np.testing.assert_allclose(getattr(h, key), np.broadcast_to(getattr(g, key)[i], getattr(h, key).shape), atol=1e-6)


def test_view_solver_explains_unreachable_views():
    g = _reference_circle([-90.0, 90.0])  # source straight below (fine) / straight above the patient
    sol = solve_views(g)
    assert sol.reachable.tolist() == [True, False]
    assert sol.unreachable[0][0] == 1 and "UTR" in sol.unreachable[0][1]
    flipped = g.with_poses(u=-g.u)  # detector would face away from the source
    assert "faces away" in solve_views(flipped).reasons[0]
    skewed = g.with_poses(v=g.v + 0.1 * g.u)
    assert "not perpendicular" in solve_views(skewed).reasons[0]
    with pytest.raises(ValueError, match="q_utr"):
        qu, qp = solve_views(g[0]).first_pairs()
        qu[0, 3] = 5000.0  # S4 beyond its stage
        realised_poses(qu, qp)


def test_realised_geometry_is_gone_and_says_what_replaces_it():
    """robots know no CT: the views are built on the CT side from the poses the robots return."""
    import robots
    import robots.views

    for owner in (robots, robots.views):
        with pytest.raises(AttributeError, match=r"realised_geometry was removed: .*cbct\.Geometry\.from_poses"):
            owner.realised_geometry  # noqa: B018
    with pytest.raises(ImportError, match="cannot import name 'realised_geometry'"):
        from robots.views import realised_geometry

        realised_geometry()
    assert "realised_geometry" not in robots.__all__ and "realised_geometry" not in dir(robots)
    with pytest.raises(AttributeError, match="has no attribute 'no_such_name'"):
        robots.views.no_such_name  # noqa: B018


# -- calibration -----------------------------------------------------------------------------

@pytest.mark.parametrize("robot", ["utr", "pa10"])
def test_simulated_calibration_recovers_the_robot(robot):
    res = simulate_calibration(robot, seed=2)
    s = res.summary()
    assert res.fit_index.size == 40 and res.validation_index.size == 10
    assert s["validation_rms_after"] <= 1.5 * FAROARM_ACCURACY_MM
    assert s["all_rms_after"] < s["all_rms_before"] / 3
    # against the noise-free truth the identified model is better than the measuring arm
    assert res.truth["workspace_rms_mm"] < 0.6 * FAROARM_ACCURACY_MM
    again = simulate_calibration(robot, seed=2)
    np.testing.assert_array_equal(again.dh_deviation, res.dh_deviation)
    np.testing.assert_array_equal(again.errors_after, res.errors_after)


def test_reported_unidentifiable_combinations_are_really_invisible():
    res = simulate_calibration("utr", seed=1)
    names = res.parameter_names
    assert res.null_vectors.shape[1] == len(res.null_combinations) > 0
    assert any("theta5.theta alone" in c for c in res.null_combinations)  # tube tilt offset: point does not move
    assert res.identifiable[names.index("S1.alpha")]
    chain, q = res.chain, res.q
    units = parameter_units(chain.n_joints)

    def positions(x):
        from robots.chain import small_transform

        return chain.perturbed(x[6:].reshape(-1, 4)).replace(base=small_transform(x[:6])).tool_positions(q)

    p0 = positions(np.zeros(len(names)))
    for k in range(res.null_vectors.shape[1]):  # 0.01 deg / 0.01 mm along each reported combination
        dp = np.abs(positions(0.01 * res.null_vectors[:, k] * units) - p0).max()
        assert dp < 1e-5, res.null_combinations[k]
    # and a single identifiable parameter does move the point
    x = np.zeros(len(names))
    x[names.index("S1.alpha")] = 0.01 * units[names.index("S1.alpha")]
    assert np.abs(positions(x) - p0).max() > 1e-3


def test_calibration_from_csv_round_trip_and_bad_files(tmp_path):
    res, q, meas = simulate_calibration("utr", seed=3, load="28kg", return_data=True)
    path = tmp_path / "utr.csv"
    write_measurements_csv(path, robot_chain("utr"), q, meas)
    q2, m2 = read_measurements_csv(path, robot_chain("utr"))
    np.testing.assert_allclose(q2, q, atol=1e-12)
    np.testing.assert_array_equal(m2, meas)
    fitted = calibrate_from_csv(path, "utr", seed=0)
    assert fitted.summary()["validation_rms_after"] < 1.5 * FAROARM_ACCURACY_MM
    direct = calibrate(robot_chain("utr"), q, meas, fit_index=fitted.fit_index, validation_index=fitted.validation_index)
    np.testing.assert_allclose(direct.errors_after, fitted.errors_after, atol=1e-5)  # deg<->rad in the file

    text = path.read_text().splitlines()
    cases = {
        "header": ["S1_mm,S2_mm,theta3_mm,S4_mm,theta5_deg,x_mm,y_mm,z_mm"] + text[1:],
        "number": text[:2] + [text[2].replace(text[2].split(",")[3], "abc", 1)] + text[3:],
        "nan": text[:2] + [",".join(["nan"] + text[2].split(",")[1:])] + text[3:],
        "columns": text[:3] + [",".join(text[3].split(",")[:-1])] + text[4:],
    }
    expect = {"header": "header column 3", "number": "line 3", "nan": "non-finite", "columns": "line 4"}
    for key, lines in cases.items():
        bad = tmp_path / f"{key}.csv"
        bad.write_text("\n".join(lines) + "\n")
        with pytest.raises(ValueError, match=expect[key]):
            read_measurements_csv(bad, robot_chain("utr"))
    with pytest.raises(ValueError, match="robot"):
        robot_chain("kuka")


# -- positioning-error models ----------------------------------------------------------------

def test_unit_errors_are_seeded_uniform_draws():
    from scipy.stats import kstest

    a, b = draw_unit_errors(2000, seed=11), draw_unit_errors(2000, seed=11)
    c = draw_unit_errors(2000, seed=12)
    for key in ("source_position", "source_orientation", "detector_position", "detector_orientation"):
        x = getattr(a, key)
        assert x.shape == (2000, 3)
        np.testing.assert_array_equal(x, getattr(b, key))
        assert not np.array_equal(x, getattr(c, key))
        assert np.abs(x).max() <= 1.0
        assert kstest(x.ravel(), "uniform", args=(-1.0, 2.0)).pvalue > 1e-3
    # view i's draws do not depend on how many views are drawn
    np.testing.assert_array_equal(draw_unit_errors(5, seed=11).detector_position, a.detector_position[:5])
    with pytest.raises(ValueError, match="n_views"):
        draw_unit_errors(0, seed=1)


def test_uniform_errors_follow_table_5_1():
    cases = {c.number: c for c in table_5_1_cases()}
    assert [(c.position_mm, round(np.rad2deg(c.orientation_rad), 6)) for c in cases.values()] == [
        (0.0, 0.0), (0.5, 0.0), (1.0, 0.0), (0.5, 0.1), (1.0, 0.1), (1.8, 1.2)]
    g = _reference_circle(np.linspace(0, 359, 360))
    e = draw_unit_errors(g.n_views, seed=5)
    actual = {k: apply_uniform_errors(g, e, c.position_mm, c.orientation_rad) for k, c in cases.items()}
    assert actual[1] == g
    d2, d3 = actual[2].detector - g.detector, actual[3].detector - g.detector
    np.testing.assert_allclose(d3, 2 * d2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(actual[3].source - g.source, 2 * (actual[2].source - g.source), atol=1e-12)
    assert np.abs(d2).max() <= 0.5 and np.abs(d2).max() > 0.49
    np.testing.assert_allclose(actual[2].u, g.u, rtol=0, atol=1e-12)  # no orientation error in case 2 (pose round trip rounding)
    # case 6: recover the detector rotation from (u, v, n) and check it against the bounded draws
    c6 = cases[6]
    g6 = actual[6]
    np.testing.assert_allclose(g6.source, g.source + 1.8 * e.source_position, rtol=0, atol=1e-9)  # point source: orientation is moot
    frame = lambda geo: np.stack([geo.u / np.linalg.norm(geo.u, axis=1)[:, None],
                                  geo.v / np.linalg.norm(geo.v, axis=1)[:, None], geo.normal], axis=2)
    R = frame(g6) @ np.swapaxes(frame(g), 1, 2)
    np.testing.assert_allclose(R, small_rotations(c6.orientation_rad * e.detector_orientation), atol=1e-12)
    beta_y = -np.arcsin(R[:, 2, 0])  # R = Rz Ry Rx
    assert np.abs(beta_y).max() <= c6.orientation_rad + 1e-12
    np.testing.assert_allclose(g6.pixel_pitch_mm, g.pixel_pitch_mm, atol=1e-12)
    # a focal spot 100 mm from the tube's rotation centre does move with the orientation error
    lever = apply_uniform_errors(g, e, 0.0, c6.orientation_rad, source_lever_mm=100.0)
    moved = lever.source - g.source
    shift = np.linalg.norm(moved, axis=1)
    max_angle = np.sqrt(3) * c6.orientation_rad  # three bounded angles compose to at most this
    assert shift.max() > 0.5 and shift.max() <= 100.0 * max_angle
    ray = (g.detector - g.source) / np.linalg.norm(g.detector - g.source, axis=1)[:, None]
    along = np.einsum("ij,ij->i", moved, ray)  # a rotation about a point on the ray moves the spot sideways
    assert np.all(along <= 0) and np.all(-along <= 100.0 * max_angle**2 / 2)
    # a detector turned about a flange 300 mm behind its face: the face centre swings on a sphere
    # about the flange, and the detector's frame turns by the same rotation as without the lever
    flange = apply_uniform_errors(g, e, 0.0, c6.orientation_rad, detector_lever_mm=300.0)
    centre = g.detector + 300.0 * ray
    np.testing.assert_allclose(np.linalg.norm(flange.detector - centre, axis=1), 300.0, rtol=1e-12)
    np.testing.assert_allclose(frame(flange), frame(g6), atol=1e-12)
    np.testing.assert_allclose((flange.detector - centre) / 300.0, -flange.normal, atol=1e-12)  # the arm stays normal to the face
    swing = np.linalg.norm(flange.detector - g.detector, axis=1)
    assert swing.max() > 0.5 * 300.0 * c6.orientation_rad and swing.max() <= 300.0 * max_angle
    np.testing.assert_allclose(flange.source, g.source, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="unit_errors"):
        apply_uniform_errors(g[:10], e, 0.5, 0.0)
    with pytest.raises(ValueError, match="position_mm"):
        apply_uniform_errors(g, e, float("nan"), 0.0)


def test_robot_derived_errors():
    g = _reference_circle(np.linspace(-180.0, 0.0, 19))
    exact, info = robot_derived_geometry(g, seed=0, encoder=False, dh_residual_mm=0.0, dh_residual_deg=0.0)
    for key in ("source", "detector", "u", "v"):
        np.testing.assert_allclose(getattr(exact, key), getattr(g, key), atol=1e-9)
    # encoder quantisation alone: the focal spot moves by at most sum |J| * half a step
    enc, info = robot_derived_geometry(g, seed=1, dh_residual_mm=0.0, dh_residual_deg=0.0)
    J = default_placement().utr().chain.jacobian(info["q_utr"])[:, :3, :]
    bound = np.sum(np.abs(J) * UTR_ENCODER_STEP / 2, axis=2)
    err = np.abs(enc.source - g.source)
    assert np.all(err <= bound + 1e-12) and err.max() > 0
    a1, i1 = robot_derived_geometry(g, seed=4)
    a2, i2 = robot_derived_geometry(g, seed=4)
    assert a1 == a2
    src = np.linalg.norm(i1["source_error_mm"], axis=1)
    assert 0 < src.max() < 1.0  # calibrated-robot-sized errors
    np.testing.assert_allclose(a1.pixel_pitch_mm, g.pixel_pitch_mm, atol=1e-12)
    sagging, _ = robot_derived_geometry(g, seed=0, encoder=False, dh_residual_mm=0.0, dh_residual_deg=0.0, load_kg=5.0)
    assert np.all(sagging.detector[:, 1] < g.detector[:, 1] + 1e-9)  # the detector sags under its weight
    with pytest.raises(ValueError, match="view 1 cannot be realised"):
        robot_derived_geometry(_reference_circle([-90.0, 90.0]), seed=0)


# -- configurations and CLI ------------------------------------------------------------------

def test_configuration_checks():
    chain = PA10().chain
    with pytest.raises(ValueError, match="non-finite"):
        chain.fk([0.0, np.nan, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="shape"):
        chain.fk([0.0, 0.0])
    with pytest.raises(ValueError, match="E1 = "):
        chain.check_configuration([0, 0, 3.0, 0, 0, 0], enforce_limits=True)
    with pytest.raises(ValueError, match="joint_types"):
        DHChain(np.zeros((2, 4)), "RX")


def test_cli_calibrate(capsys, tmp_path):
    from cbct.cli import main

    out_csv = tmp_path / "pa10.csv"
    assert main(["calibrate", "--robot", "pa10", "--seed", "1", "--write-measurements", str(out_csv)]) == 0
    out = capsys.readouterr().out
    assert "PA-10 50 point unloaded" in out and "RMS before" in out and "Not identifiable" in out
    assert main(["calibrate", "--robot", "pa10", "--measurements", str(out_csv), "--quiet"]) == 0
    assert "pa10.csv" in capsys.readouterr().out
    assert main(["calibrate", "--robot", "abb"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--robot" in err[0]
    assert main(["calibrate", "--robot", "utr", "--measurements", str(out_csv)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "header" in err[0]
    assert main(["calibrate", "--measurements", str(tmp_path / "missing.csv")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_22_parameter_fit_recovers_known_deviations():
    """The dissertation's 22 parameters (transform + joints 1-4): with known deviations on joints
    1-4 only and noise-free measurements, the fit reproduces the true robot everywhere in its
    workspace (positions, the identifiable part), not just at the fit poses."""
    from robots.calibration import simulate_calibration

    true = np.zeros((5, 4))
    true[:4] = np.array([[0.0, 0.3, -0.2, np.deg2rad(0.1)], [np.deg2rad(-0.1), 0.2, 0.1, np.deg2rad(-0.05)],
                         [np.deg2rad(0.05), -0.1, 0.07, np.deg2rad(0.02)], [np.deg2rad(0.02), 0.4, -0.3, 0.0]])
    # a vanishing regulariser: its pull (lambda sum dp^2) would otherwise bias noise-free data by a few um
    result = simulate_calibration("utr", seed=3, noise_mm=0.0, dh_deviation=true, deflection=False, regularisation=1e-8)
    assert result.n_parameters == 22 and result.fitted[:4].all() and not result.fitted[4].any()
    assert result.summary()["all_rms_before"] > 0.3  # the deviations are there to be found
    assert result.summary()["all_rms_after"] < 1e-4 and result.truth["workspace_rms_mm"] < 1e-3
    np.testing.assert_array_equal(result.dh_deviation[4], 0.0)  # joint 5 stays nominal
    assert simulate_calibration("utr", seed=3, noise_mm=0.0, dh_deviation=true, deflection=False,
                                fit_joints=None).n_parameters == 26


def test_payload_deflection_is_unmodelled_and_grows_with_the_load():
    """The UTR's payload deflection (250 um worst case at 28 kg, linear in the load) is what a rigid
    DH model cannot fit: noise-free, the residual after calibration is zero unloaded and grows
    with the load."""
    from robots.calibration import simulate_calibration, utr_payload_deflection, UTR_DEFLECTION_WORST_MM

    top = np.array([[0.0, 0.0, 0.3, 800.0, 0.2]])  # vertical stage at the top of its travel
    np.testing.assert_allclose(np.linalg.norm(utr_payload_deflection(28.0)(top), axis=1), UTR_DEFLECTION_WORST_MM)
    np.testing.assert_allclose(utr_payload_deflection(5.0)(top), 5.0 / 28.0 * utr_payload_deflection(28.0)(top))
    after = {load: simulate_calibration("utr", seed=0, load=load, noise_mm=0.0, random_mm=0.0, random_deg=0.0,
                                        regularisation=1e-8)
             .summary()["all_rms_after"] for load in ("unloaded", "5kg", "28kg")}
    assert after["unloaded"] < 1e-4 < after["5kg"] < after["28kg"] < UTR_DEFLECTION_WORST_MM, after
    assert after["28kg"] > 0.01  # a measurable share of the 250 um survives the fit
