"""Marker-free pose refinement: cbct.refine_poses and `cbct refine`."""

import json

import numpy as np
import pytest

import cbct
from cbct import io
from cbct import metrics as m
from cbct.cli import main
from cbct.marker_calibration import pose_errors, project_points
from cbct.refine import apply_pose_corrections, bin_geometry, bin_projections, refine_poses
from phantoms import ball, shepp_logan_3d
from cbct.study import StudyCase, actual_geometry, default_cases


def test_pose_corrections_move_the_detector_in_its_own_frame():
    g = cbct.circular_geometry(np.deg2rad([0.0, 90.0]), 600.0, 1100.0, (0.5, 0.8), (20, 30))
    params = ("detector_u", "detector_v", "detector_n", "detector_roll", "source_u")
    c = np.array([[1.0, 2.0, 3.0, 0.1, 0.5], [0.0, 0.0, 0.0, 0.0, 0.0]])
    h = apply_pose_corrections(g, c, params)
    uh, vh, n = np.array([0, 1.0, 0]), np.array([0, 0, 1.0]), np.array([-1.0, 0, 0])  # view 0's frame
    assert np.allclose(h.detector[0], g.detector[0] + 1 * uh + 2 * vh + 3 * n)
    assert np.allclose(h.source[0], g.source[0] + 0.5 * uh)
    # roll: right-handed about the normal towards the detector (here -x, and u x v = +x), so u
    # turns away from v by 0.1 rad; lengths kept
    assert np.allclose(h.u[0], 0.5 * (np.cos(0.1) * uh - np.sin(0.1) * vh))
    assert np.allclose(h.v[0], 0.8 * (np.sin(0.1) * uh + np.cos(0.1) * vh))
    assert h[1] == g[1]
    with pytest.raises(ValueError, match="parameters"):
        apply_pose_corrections(g, c[:, :1], ("detector_x",))


def test_binned_geometry_matches_binned_projections():
    g = cbct.circular_geometry(np.deg2rad([0.0, 40.0]), 600.0, 1100.0, (0.4, 0.8), (41, 63))
    ph = ball(6.0, 1.0, (1.0, -2.0, 0.5))
    fine = ph.line_integrals(g, device="cpu")
    coarse = ph.line_integrals(bin_geometry(g, 3), device="cpu")
    binned = bin_projections(fine, 3)
    assert binned.shape == coarse.shape == (2, 13, 21)
    # the ball's shadow: the same total and the same centroid (to a small part of a binned pixel)
    assert binned.sum() == pytest.approx(coarse.sum(), rel=3e-3)
    jj, ii = np.mgrid[:13, :21]
    for a in (binned, coarse):
        a /= a.sum(axis=(1, 2))[:, None, None]
    assert np.allclose((binned * ii).sum(axis=(1, 2)), (coarse * ii).sum(axis=(1, 2)), atol=0.02)
    assert np.allclose((binned * jj).sum(axis=(1, 2)), (coarse * jj).sum(axis=(1, 2)), atol=0.02)


def test_registration_against_a_known_volume_recovers_detector_shifts():
    """Plain 2D/3D registration (reference_volume): detector shifts of up to 1.5 mm along u and v
    per view, recovered from the exact projections against the voxelised phantom."""
    from cbct.study import StudyConfig, nominal_scan

    nominal, grid = nominal_scan(StudyConfig(size=32, views=12, seeds=1, mtf=False))
    phantom = shepp_logan_3d(fov_mm=grid.nx * grid.voxel_size_mm[0])
    params = ("detector_u", "detector_v")
    truth = np.random.default_rng(0).uniform(-1.5, 1.5, (12, 2))
    projections = phantom.line_integrals(apply_pose_corrections(nominal, truth, params), device="cpu")
    result = refine_poses(projections, nominal, grid, parameters=params, levels=(2, 1), iterations=(3, 3),
                          reference_volume=phantom.voxelize(grid, device="cpu"), device="cpu")
    error = np.abs(result.corrections - truth)
    assert error.max() < 0.05 and error.mean() < 0.02  # mm; the pixels are 0.388 x 0.776 mm
    with pytest.raises(ValueError, match="reference_volume"):
        refine_poses(projections, nominal, grid, parameters=params, reference_volume=np.zeros((3, 3, 3)))
    with pytest.raises(ValueError, match="smooth_px"):
        refine_poses(projections, nominal, grid, smooth_px=-1)


@pytest.fixture(scope="module")
def case_6():
    """The study's scan at a CI size (48^3 voxels of 0.5 mm, 60 views, the reference detector
    pitch and distances), the modified Shepp-Logan phantom's exact projections, Table 5-1's cases
    2 and 6 as the study draws and applies them (seed 0), and case 6 refined."""
    from cbct.study import StudyConfig, nominal_scan

    nominal, grid = nominal_scan(StudyConfig(size=48, views=60, seeds=1, mtf=False))
    phantom = shepp_logan_3d(fov_mm=grid.nx * grid.voxel_size_mm[0])
    mask = m.fov_mask(grid, nominal, margin_px=1.0)
    gold = cbct.fdk(phantom.line_integrals(nominal, device="cpu"), nominal, grid, device="cpu")
    cases = {c.number: c for c in default_cases()}
    error = {}
    for n in (2, 6):
        actual, _ = actual_geometry(cases[n], nominal, 0)
        projections = phantom.line_integrals(actual, device="cpu")
        error[n] = m.relative_error_percent(cbct.fdk(projections, nominal, grid, device="cpu"), gold, mask=mask)
    # 2 CGLS iterations after FDK instead of the default 5: the same refined error here (68.5%
    # vs 68.7%) in about two thirds of the time
    result = refine_poses(projections, nominal, grid, levels=(2, 1), iterations=(4, 2), reconstruction_iterations=2,
                          device="cpu")
    refined = cbct.fdk(projections, result.geometry, grid, device="cpu")
    error["refined"] = m.relative_error_percent(refined, gold, mask=mask)
    return nominal, actual, grid, result, error


def test_refinement_brings_case_6_to_case_2_quality(case_6):
    nominal, actual, grid, result, error = case_6
    assert error[6] > 1.4 * error[2]  # case 6 is much worse than case 2 before refinement
    assert error["refined"] <= 1.5 * error[2]
    assert result.levels == [2, 2, 2, 2, 1, 1] and result.cost[3] < 0.75 * result.start_cost[0]
    _assert_cost_never_rises(result)
    # the views' projections of the object's points move about 3 pixels; after, under half that
    pts = np.random.default_rng(0).uniform(-5.0, 5.0, (200, 3))
    before = np.linalg.norm(project_points(nominal, pts) - project_points(actual, pts), axis=2).mean()
    after = np.linalg.norm(project_points(result.geometry, pts) - project_points(actual, pts), axis=2).mean()
    assert after < 0.5 * before


def _assert_cost_never_rises(result):
    """Within each level the recorded cost starts at or below the level's start cost and never rises."""
    levels = np.array(result.levels)
    for k, factor in enumerate(dict.fromkeys(result.levels)):
        costs = [result.start_cost[k]] + [c for c, f in zip(result.cost, levels) if f == factor]
        assert np.all(np.diff(costs) <= 0), (factor, costs)


@pytest.fixture(scope="module")
def truncated_case_6():
    """Case 6 on the dissertation's scan scaled down: the 256 mm grid at 48^3 (5.33 mm voxels),
    the 374 x 1014 detector binned 12x (31 x 84 pixels of 4.66 x 9.31 mm), 40 views, the
    modified Shepp-Logan phantom filling the grid.  As at full size the phantom is wider
    (236 mm) than the field of view (215 mm) and longer (230 mm) than the detector's cone
    (about 160 mm), so FDK from these projections is inconsistent with them."""
    from cbct.study import StudyConfig, nominal_scan

    nominal, grid = nominal_scan(StudyConfig(size=48, slices=None, voxel_size_mm=256 / 48, views=40,
                                             detector=(374 // 12, 1014 // 12), pixel_pitch_mm=(0.388 * 12, 0.776 * 12),
                                             seeds=1, mtf=False))
    phantom = shepp_logan_3d(fov_mm=256.0)
    mask = m.fov_mask(grid, nominal, margin_px=1.0)
    gold = cbct.fdk(phantom.line_integrals(nominal, device="cpu"), nominal, grid, device="cpu")
    actual, _ = actual_geometry({c.number: c for c in default_cases()}[6], nominal, 0)
    projections = phantom.line_integrals(actual, device="cpu")
    unrefined = m.relative_error_percent(cbct.fdk(projections, nominal, grid, device="cpu"), gold, mask=mask)

    def refined_error(geometry):
        return m.relative_error_percent(cbct.fdk(projections, geometry, grid, device="cpu"), gold, mask=mask)

    return nominal, grid, projections, unrefined, refined_error


def test_refinement_of_a_truncated_scan_lowers_the_error(truncated_case_6):
    """The full-size bug (benchmarks/RESULTS.md, NVIDIA H200: 33.6% -> 57.8%, the cost rising
    round after round) reproduced small: before the fix this refinement took the error from
    35.1% to 44.4% with the cost rising from 0.0500 to 0.0519; the CGLS iterations after FDK
    make the reconstruction agree with the truncated projections (measured 23.5%)."""
    nominal, grid, projections, unrefined, refined_error = truncated_case_6
    result = refine_poses(projections, nominal, grid, levels=(2,), iterations=(4,), device="cpu")
    _assert_cost_never_rises(result)
    assert result.cost[-1] < 0.9 * result.start_cost[0]
    assert unrefined > 30.0 and refined_error(result.geometry) < 0.8 * unrefined


def test_a_round_that_raises_the_cost_is_rejected(truncated_case_6):
    """With FDK alone the registration's steps (each lowering the misfit against the round's
    volume) raise the misfit against the volume reconstructed from the moved poses: every
    round is rejected and the poses and the error stay as they were (before the check, the
    cost rose and the error went to 44.4%)."""
    nominal, grid, projections, unrefined, refined_error = truncated_case_6
    result = refine_poses(projections, nominal, grid, levels=(2,), iterations=(3,), reconstruction_iterations=0,
                          device="cpu")
    _assert_cost_never_rises(result)
    assert result.rejected_rounds >= 1
    assert refined_error(result.geometry) <= unrefined + 0.5
    with pytest.raises(ValueError, match="reconstruction_iterations"):
        refine_poses(projections, nominal, grid, reconstruction_iterations=-1)
    with pytest.raises(ValueError, match="reconstruction_iterations"):
        refine_poses(projections, nominal, grid, reference_volume=np.zeros(grid.shape, np.float32),
                     reconstruction_iterations=2)


@pytest.mark.xfail(strict=True, reason="the target of recovered source/detector positions within 200 um on average "
                   "is not met by free per-view poses: the images of a 24 mm object hardly separate a source shift from "
                   "a detector shift (measured with the robots' pivots: mean detector error 2.74 mm after refinement, "
                   "3.09 mm before; source 3.79 mm, not fitted; fitting source_u/v too made both worse, and even "
                   "registering against the exact volume sends them to several mm). Of case 6's errors (3.7 / 3.0 mm after "
                   "the rigid alignment) 2.3 mm is each view's rotation about the 24 mm field and 1.7 mm runs along the "
                   "source's rays, which move the images by 0.20 and 0.07 px, and the detector's 2.74 mm is where it must sit "
                   "to cancel the image shift of the source's error: 2.83 mm predicted from the errors alone "
                   "(benchmarks/probe_refine_identifiability.py)")
def test_refinement_recovers_positions_within_200_um(case_6):
    nominal, actual, grid, result, error = case_6
    err = pose_errors(result.geometry, actual)
    assert err["source_mm"].mean() < 0.2 and err["detector_mm"].mean() < 0.2


def test_refine_cli(tmp_path):
    n_views, shape = 24, (24, 40)
    g = cbct.circular_geometry(np.linspace(0, 2 * np.pi, n_views, endpoint=False), 200.0, 300.0, (1.0, 1.0), shape)
    actual, _ = actual_geometry(StudyCase(9, "1 mm", position_mm=1.0), g, 1)
    io.write_raw(tmp_path / "proj.raw", shepp_logan_3d(fov_mm=20.0).line_integrals(actual, device="cpu"))
    io.write_angles(tmp_path / "angles.txt", np.linspace(0, 360, n_views, endpoint=False))
    (tmp_path / "scan.cfg").write_text(
        "input file volume: proj.raw\ninput file angles: angles.txt\noutput file: out.raw\n"
        f"number of projections: {n_views}\nvoxel size (isotropic): 1\nisocenter: -9.5\n"
        "detector element size x (mm): 1\ndetector element size y (mm): 1\n"
        f"number of detectors x: {shape[1]}\nnumber of detectors y: {shape[0]}\n"
        "source to isocenter: 200\nisocenter to detector: 100\nvolume size: 20\n")
    out, record = tmp_path / "refined.txt", tmp_path / "record.json"
    assert main(["refine", str(tmp_path / "scan.cfg"), "--output", str(out), "--record", str(record),
                 "--levels", "1", "--iterations", "2", "--device", "cpu", "-q"]) == 0
    refined = io.read_poses(out, shape, expected_count=n_views)
    rec = json.loads(record.read_text())
    assert rec["levels"] == [1, 1] and rec["cost"][1] <= rec["cost"][0] <= rec["start_cost"][0]
    assert not np.allclose(refined.detector, g.detector)
    assert main(["refine", str(tmp_path / "scan.cfg"), "--output", str(out), "--levels", "2,x"]) == 2
    assert main(["refine", str(tmp_path / "scan.cfg"), "--output", str(out), "--model", "robots"]) == 2
    assert main(["refine", str(tmp_path / "scan.cfg"), "--output", str(out), "--parameters", "detector_x"]) == 2
    assert main(["refine", str(tmp_path / "scan.cfg"), "--output", str(tmp_path / "no" / "p.txt")]) == 2


def test_corrected_geometry_choices():
    from cbct.pose_correction import corrected_geometry

    g = cbct.circular_geometry(np.linspace(0, 2 * np.pi, 4, endpoint=False), 200.0, 300.0, 1.0, (8, 8))
    grid = cbct.VolumeGrid(4, 1.0)
    assert corrected_geometry("none", None, g, g, grid, seed=0) == (g, {})
    with pytest.raises(ValueError, match="correction"):
        corrected_geometry("fiducials", None, g, g, grid, seed=0)
    with pytest.raises(ValueError, match="max_correction_mm"):
        refine_poses(np.zeros((4, 8, 8), np.float32), g, grid, levels=(1,), iterations=1, max_correction_mm=0)
    with pytest.raises(ValueError, match="levels: binning by 4"):
        refine_poses(np.zeros((4, 8, 8), np.float32), g, grid, levels=(4, 1))


# -- model="robots": the robots' DH deviations instead of free per-view poses ------------------

def _arc_scan(**overrides):
    """The study's short scan (-190 to 10 deg, the arc the robots reach) at a small size."""
    from cbct.study import StudyConfig, nominal_scan

    options = dict(size=32, slices=None, views=20, seeds=1, mtf=False, trajectory="arc", phantom="shepp-logan",
                   voxel_size_mm=3.0, pixel_pitch_mm=(0.388 * 6, 0.776 * 6))
    options.update(overrides)
    return nominal_scan(StudyConfig(**options))


def _robot_truth(nominal, seed=1):
    """Actual poses from DH deviations of an uncalibrated robot's magnitude (+-0.3 mm, +-0.05 deg
    on every DH parameter of both robots, no encoder noise): the robots' own error model."""
    from robots.errors import robot_derived_poses

    Ts, Td, info = robot_derived_poses(nominal.source, nominal.detector, nominal.u, nominal.v, seed=seed,
                                       encoder=False, dh_residual_mm=0.3, dh_residual_deg=0.05)
    truth = np.concatenate([info["utr_dh_deviation"].ravel(), info["pa10_dh_deviation"].ravel(), np.zeros(6)])
    return cbct.Geometry.from_poses(Ts, Td, nominal.shape, nominal.pixel_pitch_mm), info, truth


def test_robot_kinematics_are_the_robots_error_model():
    """RobotKinematics' views at the true deviations are robots.errors.robot_derived_poses'
    actual views; its Jacobian and gauge match finite motions to first order."""
    from cbct.refine import PARAMETERS, RobotKinematics, pose_differences

    nominal, _ = _arc_scan(views=6)
    actual, info, truth = _robot_truth(nominal)
    kin = RobotKinematics((info["q_utr"], info["q_pa10"]), nominal)
    assert kin.n_parameters == 50 and kin.names[0] == "utr_joint1_dtheta" and kin.names[-1] == "pa10_base_tz"
    got = kin.geometry(truth)
    for name in ("source", "detector", "u", "v"):
        assert np.allclose(getattr(got, name), getattr(actual, name), atol=1e-9), name
    assert 0.3 < np.linalg.norm(actual.detector - nominal.detector, axis=1).mean() < 3.0  # mm: errors of ~1 mm
    # first order: the Jacobian's view motions reproduce the forward kinematics' to 1% of the motion
    K = kin.jacobian(np.zeros(50))
    small = 0.2 * truth
    lin = apply_pose_corrections(nominal, K @ small, tuple(PARAMETERS))
    exact = kin.geometry(small)
    motion = np.abs(exact.detector - nominal.detector).max()
    assert np.abs(lin.detector - exact.detector).max() < 0.01 * motion
    assert np.abs(lin.source - exact.source).max() < 0.01 * np.abs(exact.source - nominal.source).max()
    # the gauge: a rigid motion of the whole scanner (0.5 mm, 1e-3 rad about z through the isocentre)
    c, s = np.cos(1e-3), np.sin(1e-3)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    moved = pose_differences(nominal, nominal.transformed(R, (0.5, 0.0, 0.0)))
    predicted = kin.gauge(nominal) @ np.array([0.5, 0.0, 0.0, 0.0, 0.0, 1e-3])
    assert np.abs(moved - predicted).max() < 1e-3 * np.abs(moved).max()  # second order: (1e-3)^2 x 650 mm
    with pytest.raises(ValueError, match="robot_joints"):
        RobotKinematics((info["q_utr"][:5], info["q_pa10"]), nominal)
    with pytest.raises(ValueError, match="do not give geometry's views"):
        RobotKinematics((info["q_utr"], info["q_pa10"]), actual)
    p = np.zeros((6, *nominal.shape), np.float32)
    grid = cbct.VolumeGrid(8, 4.0)
    with pytest.raises(ValueError, match="robot_joints"):
        refine_poses(p, nominal, grid, model="robots")
    with pytest.raises(ValueError, match="parameters"):
        refine_poses(p, nominal, grid, model="robots", robot_joints=(info["q_utr"], info["q_pa10"]),
                     parameters=("detector_u",))
    with pytest.raises(ValueError, match="robot_joints"):
        refine_poses(p, nominal, grid, robot_joints=(info["q_utr"], info["q_pa10"]))
    with pytest.raises(ValueError, match="model"):
        refine_poses(p, nominal, grid, model="dh")


@pytest.fixture(scope="module")
def robots_case():
    """A 96 mm Shepp-Logan phantom (32^3 voxels of 3 mm) on the robots' short scan (20 views,
    the detector binned 6x), its exact projections through poses that the robots' DH
    deviations made (seed 1: mean errors 0.46 mm source, 1.13 mm detector), refined with
    model="robots" (one level, 6 rounds)."""
    nominal, grid = _arc_scan()
    actual, info, truth = _robot_truth(nominal)
    phantom = shepp_logan_3d(fov_mm=grid.nx * grid.voxel_size_mm[0])
    projections = phantom.line_integrals(actual, device="cpu")
    result = refine_poses(projections, nominal, grid, model="robots", robot_joints=(info["q_utr"], info["q_pa10"]),
                          levels=(1,), iterations=(6,), device="cpu")
    return nominal, actual, result


def test_robots_model_corrects_the_robots_errors(robots_case):
    """Fitting the 50 DH deviations through the forward kinematics (the views coupled) moves the
    poses towards the truth where free per-view poses (measured on the same data, default
    parameters: detector error 1.13 -> 1.29 mm) do not: after the rigid motion of the whole scan
    that the images cannot see, the mean position errors fall from 0.63 / 0.66 mm (source /
    detector) to about 0.3 mm; raw, the detector's from 1.13 to 0.82 mm."""
    nominal, actual, result = robots_case
    _assert_cost_never_rises(result)
    assert result.model == "robots" and result.corrections.shape == (50,) and len(result.parameters) == 50
    before, after = (pose_errors(g, actual, align="rigid") for g in (nominal, result.geometry))
    for key in ("source_mm", "detector_mm"):
        assert after[key].mean() < 0.6 * before[key].mean(), key
    assert pose_errors(result.geometry, actual)["detector_mm"].mean() < 0.8 * pose_errors(nominal, actual)["detector_mm"].mean()


@pytest.mark.xfail(strict=True, reason="the 200 um target is not met by model='robots' either: 0.29 / 0.32 mm "
                   "(source / detector, after the rigid motion of the whole scan the images cannot see) at 32^3 of 3 mm, "
                   "20 views; raw 0.35 / 0.82 mm. benchmarks/probe_refine_identifiability.py (2026-12-20) shows why: the "
                   "voxel model's own error moves the best fit millimetres from the truth (against the exact voxelised "
                   "phantom, with the weak directions free, poses 2.4 mm away fit the analytic projections better than the "
                   "true ones: cost 1.796e-3 vs 1.809e-3), while with projections consistent with the voxel model the same "
                   "refinement reaches 0.15 / 0.13 mm; 40 views, 48^3 of 2 mm or a 192 mm phantom do no better. What is left "
                   "is chiefly each view turned about the object by 0.026 deg, 1.7% of a pixel at the phantom's edge")
def test_robots_model_recovers_positions_within_200_um(robots_case):
    nominal, actual, result = robots_case
    err = pose_errors(result.geometry, actual, align="rigid")
    assert err["source_mm"].mean() < 0.2 and err["detector_mm"].mean() < 0.2
