"""From a prior to an imaging plan: reachable poses (both robots), the fastest order, the plan file.

Truths used: forward kinematics of the planned joints against the requested poses, the joint
limits, move times recomputed pair by pair with planning.costs.move_time (not the solver's
tensor), a view the UTR cannot reach (source straight above the patient), the plan file read
back through a config as the geometry of cbct project.
"""

import json

import numpy as np
import pytest

from cbct.cli import main as cli_main
from planning.costs import BOTH_LIMITS, move_time
from planning.imaging import ImagingPlan, plan_poses
from planning.salient import salient_views, sphere_directions, view_poses
from robots import default_placement, solve_poses

SID, ISO_DET = 647.7, 520.7


def _cube(n=24, size=2.0, half=12.0):
    ax = (np.arange(n) - (n - 1) / 2) * size
    Z, Y, X = np.meshgrid(ax, ax, ax, indexing="ij")
    return ((np.abs(X) <= half) & (np.abs(Y) <= half) & (np.abs(Z) <= half)).astype(np.float32)


@pytest.fixture(scope="module")
def cube_plan():
    cand = sphere_directions(300)
    reach = solve_poses(*view_poses(cand, SID, ISO_DET)).reachable
    sv = salient_views(_cube(), {"voxel_size_mm": 2.0}, 7, candidates=cand[reach], source_distance_mm=SID)
    src, det = view_poses(sv.directions, SID, ISO_DET)
    return src, det, plan_poses(src, det, open_path=True, time_limit=5.0)


def test_every_planned_pose_is_reachable_and_fk_reproduces_it(cube_plan):
    src, det, plan = cube_plan
    assert plan.n_views == 7 and sorted(plan.view_index.tolist()) == list(range(7)) and not plan.unreachable
    # the robots' forward kinematics at the planned joints put source and detector where asked
    np.testing.assert_allclose(plan.source_poses[:, :3, 3], src[plan.view_index], atol=1e-6)
    np.testing.assert_allclose(plan.detector_poses, det[plan.view_index], atol=1e-6)
    placement = default_placement()
    for chain, q in ((placement.utr().chain, plan.q_utr), (placement.pa10().chain, plan.q_pa10)):
        lo, hi = np.asarray(chain.limits, dtype=float).T
        assert np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9)
        np.testing.assert_allclose(chain.fk(q), plan.source_poses if q.shape[1] == 5 else plan.detector_poses,
                                   atol=1e-9)
    # the UTR points the central ray at the detector centre: its tool x axis (the tube's
    # central ray) runs from the focal spot to the detector centre
    ray = plan.detector_poses[:, :3, 3] - plan.source_poses[:, :3, 3]
    ray /= np.linalg.norm(ray, axis=1)[:, None]
    np.testing.assert_allclose(np.einsum("ij,ij->i", ray, -plan.detector_poses[:, :3, 2]), 1.0, atol=1e-9)


def test_plan_time_is_the_sum_of_its_cost_matrix_entries(cube_plan):
    _, _, plan = cube_plan
    k = np.arange(plan.n_views)
    entries = plan.cost_matrix_s[k[:-1], k[1:]]
    assert plan.total_time_s == pytest.approx(entries.sum(), rel=1e-12)
    np.testing.assert_allclose(plan.move_times_s, entries, rtol=1e-12)
    # each entry is the synchronised move between the two robots' consecutive configurations
    q = np.concatenate([plan.q_utr, plan.q_pa10], axis=1)
    again = [move_time(q[i], q[i + 1], BOTH_LIMITS) for i in range(plan.n_views - 1)]
    np.testing.assert_allclose(plan.move_times_s, again, rtol=1e-12)
    assert plan.lower_bound_s <= plan.total_time_s + 1e-9
    assert plan.total_time_s <= plan.given_order_s + 1e-9 and plan.total_time_s <= plan.random_order_s + 1e-9
    # the plan survives its file format
    back = ImagingPlan.from_dict(json.loads(json.dumps(plan.to_dict())))
    np.testing.assert_array_equal(back.detector_poses, plan.detector_poses)
    assert back.total_time_s == plan.total_time_s and back.view_index.tolist() == plan.view_index.tolist()


def test_an_unreachable_view_is_reported_with_its_reason():
    # beta = -90 deg (source below: reachable), 0 deg, and the source straight above the patient
    d = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    src, det = view_poses(d, SID, ISO_DET)
    with pytest.raises(ValueError, match=r"^views: view 2 cannot be reached \(UTR: .*S4"):
        plan_poses(src, det)
    plan = plan_poses(src, det, skip_unreachable=True, time_limit=2.0)
    assert [i for i, _ in plan.unreachable] == [2] and "UTR" in plan.unreachable[0][1]
    assert sorted(plan.view_index.tolist()) == [0, 1, 3] and plan.n_requested == 4


def _write_cube(tmp_path):
    from cbct import VolumeGrid, io

    path = tmp_path / "prior.h5"
    io.write_volume(str(path), _cube(), VolumeGrid((24, 24, 24), 2.0))
    return path


def test_cli_prior_to_plan_to_projections(tmp_path, capsys):
    from cbct import Geometry, io
    from cbct.config import load_config

    prior = _write_cube(tmp_path)
    plan_path = tmp_path / "plan.json"
    assert cli_main(["plan", "--prior", str(prior), "--views", "5", "--n-candidates", "300", "--open",
                     "--time-limit", "3", "--output", str(plan_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    data = json.loads(plan_path.read_text())
    assert out["views"] == data["views"] == 5 and data["format"] == "cbct imaging plan"
    assert data["total_time_s"] == pytest.approx(sum(data["move_times_s"]), rel=1e-12)
    assert data["info"]["select"] == "hough" and len(data["info"]["requested_directions"]) == 5
    cfg = tmp_path / "scan.cfg"
    cfg.write_text("input file volume: proj.h5\ninput file geometry: plan.json\noutput file: rec.h5\n"
                   "number of projections: 5\nvoxel size (isotropic): 2\nisocenter: -23\n"
                   "detector element size x (mm): 3\ndetector element size y (mm): 2.5\n"
                   "number of detectors x: 20\nnumber of detectors y: 16\nvolume size: 24\n")
    g = load_config(str(cfg)).geometry
    # the views are the requested directions in the planned order, with the config's detector
    d = np.asarray(data["info"]["requested_directions"])[data["order"]]
    src, det = view_poses(d, SID, ISO_DET)
    S = np.tile(np.eye(4), (5, 1, 1))
    S[:, :3, 3] = src
    want = Geometry.from_poses(S, det, (16, 20), (3.0, 2.5))
    np.testing.assert_allclose(g.source, src, atol=1e-6)
    np.testing.assert_allclose(g.detector, want.detector, atol=1e-6)
    np.testing.assert_allclose(g.u, want.u, atol=1e-8)
    np.testing.assert_allclose(g.v, want.v, atol=1e-8)
    assert cli_main(["project", str(cfg), str(prior), "--device", "cpu", "-q"]) == 0
    proj, stored = io.read_projections(str(tmp_path / "proj.h5"))[:2]
    assert proj.shape == (5, 16, 20) and proj.max() > 20.0  # ~24 mm of a unit-density cube
    # any file name with 'geometry format: plan'; the same views
    (tmp_path / "plan.txt").write_text(plan_path.read_text())
    text = cfg.read_text()
    cfg.write_text(text.replace("plan.json", "plan.txt") + "geometry format: plan\n")
    np.testing.assert_array_equal(load_config(str(cfg)).geometry.detector, g.detector)
    cfg.write_text(text)
    # a plan file needs the pixel pitch from the config
    cfg.write_text(cfg.read_text().replace("detector element size x (mm): 3\n", ""))
    with pytest.raises(ValueError, match="detector element size"):
        load_config(str(cfg))


def test_cli_prior_errors(tmp_path, capsys):
    prior = _write_cube(tmp_path)

    def fails(args, text):
        assert cli_main(["plan", *args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and text in err[0], err

    fails(["--prior", str(prior)], "--views N")
    fails(["--prior", str(prior), "--views", "abc"], "--views: with --prior expected a number")
    fails(["--prior", str(prior), "--views", "5", "--costs", "x.csv"], "--costs: not with --prior")
    fails(["--prior", str(prior), "--views", "5", "--robot", "utr"], "--robot: not with --prior")
    fails(["--prior", str(prior), "--views", "5", "--output", str(tmp_path / "p.txt")], "expected a .json plan file")
    fails(["--prior", str(tmp_path / "none.h5"), "--views", "5"], "does not exist")
    fails(["--random-views", "5", "--output", str(tmp_path / "p.json")], "--output: only with --prior")
    # unconstrained choice: the cube's face normals include views the robots cannot reach
    fails(["--prior", str(prior), "--views", "6", "--candidates", "sphere", "--n-candidates", "300"],
          "cannot be reached")
    assert not (tmp_path / "p.json").exists()
    # --skip-unreachable plans the others and lists each unreachable choice with the robots' reason
    assert cli_main(["plan", "--prior", str(prior), "--views", "6", "--candidates", "sphere", "--n-candidates", "300",
                     "--skip-unreachable", "--open", "--time-limit", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["unreachable"] and all(("UTR" in u["reason"]) or ("PA-10" in u["reason"]) for u in out["unreachable"])
    assert sorted(out["order"] + [u["view"] for u in out["unreachable"]]) == list(range(6))
