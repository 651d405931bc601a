"""Marker phantom and marker calibration."""

import numpy as np
import pytest

import cbct
from cbct.marker_calibration import (MarkerDetections, calibrate_from_markers, detect_markers, dlt_matrices,
                                     pose_errors, project_points)
from phantoms import marker_phantom
from cbct.study import actual_geometry, default_cases

# Table 5-1's case 6 (1.8 mm and 1.2 deg bounds) exactly as the study draws and applies it
CASE_6 = {c.number: c for c in default_cases()}[6]


def _case_6(nominal, seed):
    return actual_geometry(CASE_6, nominal, seed)[0]

# the dissertation's scanner (SID 647.7 mm, SDD 1168.4 mm, 1014 x 374 pixels of 0.388 x 0.776 mm)
SID, SDD, PITCH, SHAPE = 647.7, 1168.4, (0.388, 0.776), (374, 1014)


def _scan(n_views, shape=SHAPE):
    return cbct.circular_geometry(np.linspace(0, 2 * np.pi, n_views, endpoint=False), SID, SDD, PITCH, shape)


def test_marker_phantom_chords_are_exact():
    mk = marker_phantom("helix", n_balls=12, radius_mm=30, height_mm=40, ball_diameter_mm=2.0, density=0.3)
    assert mk.n_balls == 12 and np.allclose(mk.radii_mm, 1.0)
    assert np.allclose(np.hypot(mk.centres_mm[:, 0], mk.centres_mm[:, 1]), 30) and np.ptp(mk.centres_mm[:, 2]) == 40
    # a ray through a ball's centre crosses one diameter of steel (0.3/mm x 2 mm) and nothing else
    c = mk.centres_mm[5]
    direction = np.array([-c[1], c[0], 0.0]) / np.hypot(c[0], c[1])  # tangent: misses the other balls
    g = cbct.Geometry(c - 600 * direction, c + 500 * direction, np.cross(direction, [0, 0, 1]) * 0.01,
                      np.array([0, 0, 0.01]), (1, 1))
    assert mk.line_integrals(g, device="cpu")[0, 0, 0] == pytest.approx(0.6, rel=1e-5)
    rings = marker_phantom("rings", n_balls=16, holder_density=0.02)
    assert np.allclose(rings.densities + 0.02, 0.3) and rings.holder[2] == 0.02
    with pytest.raises(ValueError, match="n_balls"):
        marker_phantom("rings", n_balls=15)
    with pytest.raises(ValueError, match="layout"):
        marker_phantom("spiral")
    with pytest.raises(ValueError, match="intersect"):
        marker_phantom("helix", n_balls=200, radius_mm=5, height_mm=5)


def test_dlt_recovers_the_projection_matrix():
    g = _scan(3)
    mk = marker_phantom("helix", n_balls=16)
    x = project_points(g, mk.centres_mm)
    P = dlt_matrices(mk.centres_mm, x, np.ones(x.shape[:2], bool))
    ref = g.to_matrices()
    ref = ref / np.linalg.norm(ref[:, 2, :3], axis=1)[:, None, None]
    assert np.allclose(P * np.sign(P[:, 2, 3])[:, None, None], ref, atol=1e-9 * np.abs(ref).max())
    # exact centres: the 9-parameter fit returns the true poses
    cal = calibrate_from_markers(None, g, mk, detections=MarkerDetections(x, np.ones(x.shape[:2], bool),
                                                                          np.ones(x.shape[:2])), bias_rounds=0, fit_rounds=0)
    err = pose_errors(cal.geometry, g)
    assert err["source_mm"].max() < 1e-6 and err["detector_mm"].max() < 1e-6 and err["orientation_deg"].max() < 1e-7


def test_case_6_errors_recovered_from_noisy_marker_scan():
    """Table 5-1 case 6 (1800 um, 1.2 deg per view) on the dissertation's detector, 64 steel balls
    of 3 mm on a helix (radius 80 mm, 120 mm tall), Poisson noise at 1e5 photons per pixel."""
    n = 12
    nominal = _scan(n)
    mk = marker_phantom("helix", n_balls=64, radius_mm=80, height_mm=120, turns=2, ball_diameter_mm=3.0)
    actual = _case_6(nominal, 3)
    before = pose_errors(nominal, actual)
    assert before["detector_mm"].max() > 1.5 and before["orientation_deg"].max() > 1.0
    projections = cbct.transmission_noise(mk.line_integrals(actual, device="cpu"), 1e5, seed=1)
    cal = calibrate_from_markers(projections, nominal, mk)
    assert cal.detections.n_used.min() >= 25  # overlapping and edge balls skipped, most used
    err = pose_errors(cal.geometry, actual)
    assert err["source_mm"].max() < 0.05
    assert err["detector_mm"].max() < 0.05
    assert err["orientation_deg"].max() < 0.02
    assert cal.reprojection_error_px.max() < 0.01
    # the raw centroids are off by a few hundredths of a pixel (sampling bias) and noisier than the fit
    raw = calibrate_from_markers(projections, nominal, mk, detections=cal.detections, bias_rounds=0, fit_rounds=0)
    assert pose_errors(raw.geometry, actual)["source_mm"].max() > 4 * err["source_mm"].max()
    centroids = calibrate_from_markers(projections, nominal, mk, detections=cal.detections, fit_rounds=0)
    assert pose_errors(centroids.geometry, actual)["source_mm"].max() > 1.2 * err["source_mm"].max()
    assert np.allclose(cal.geometry.pixel_pitch_mm, PITCH)


def test_overlapping_shadows_are_skipped():
    # a three-turn helix: the front and back turns' shadows cross, so balls overlap in some views
    n = 8
    nominal = _scan(n, (200, 480))
    mk = marker_phantom("helix", n_balls=36, radius_mm=40, height_mm=50, turns=3)
    actual = _case_6(nominal, 5)
    projections = mk.line_integrals(actual, device="cpu")
    det = detect_markers(projections, nominal, mk)
    truth = project_points(actual, mk.centres_mm)
    gap = np.linalg.norm((truth[:, :, None] - truth[:, None]) * np.array(PITCH), axis=3)
    gap[:, np.arange(36), np.arange(36)] = np.inf
    touching = gap.min(axis=2) < 2 * 1.0 * SDD / (SID - 40)  # shadows (radius 1 mm x magnification) meet
    assert touching.sum() >= 10
    assert not (det.valid & touching).any()
    assert det.n_used.min() >= 12
    e = np.abs(det.centres_px - truth)[det.valid]
    assert e.max() < 0.15  # raw centroids, before the bias correction
    cal = calibrate_from_markers(projections, nominal, mk, detections=det)
    assert cal.reprojection_error_px.max() < 0.01


def test_bad_input():
    g = _scan(2, (50, 60))
    mk = marker_phantom()
    with pytest.raises(ValueError, match="projections"):
        detect_markers(np.zeros((3, 50, 60)), g, mk)
    with pytest.raises(ValueError, match="markers"):
        detect_markers(np.zeros((2, 50, 60)), g, object())
    with pytest.raises(ValueError, match="view 0 has 0 usable balls"):
        calibrate_from_markers(np.zeros((2, 50, 60), np.float32), g, mk)


def test_marker_calibration_of_a_study_scan():
    """The study's '6 + marker calibration': the calibration scan on the whole panel, its poses
    carried over to the study's cropped detector."""
    from cbct.pose_correction import marker_calibrated_geometry, transfer_poses
    from cbct.study import StudyConfig, nominal_scan

    nominal, grid = nominal_scan(StudyConfig(size=32, views=8, seeds=1, mtf=False))
    assert nominal.shape != (374, 1014)
    actual = _case_6(nominal, 0)
    corrected, info = marker_calibrated_geometry(nominal, actual, seed=0, device="cpu")
    assert corrected.shape == nominal.shape
    err = pose_errors(corrected, actual)
    assert err["source_mm"].max() < 0.05 and err["detector_mm"].max() < 0.05 and err["orientation_deg"].max() < 0.02
    assert info["residual_source_mm_max"] == pytest.approx(err["source_mm"].max())
    # carrying the true poses over reproduces them exactly
    full = lambda g: cbct.Geometry(g.source, g.detector, g.u, g.v, (374, 1014))  # noqa: E731
    assert np.allclose(transfer_poses(full(actual), nominal, full(nominal)).to_cone_vec(), actual.to_cone_vec())
    with pytest.raises(ValueError, match="target_nominal"):
        transfer_poses(full(actual), nominal[:4], full(nominal))


def test_pose_errors_align_rigid_is_the_least_squares_motion_of_the_whole_scan():
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    truth = cbct.circular_geometry(np.linspace(0, 2 * np.pi, 24, endpoint=False), 500.0, 1000.0, 1.0, (20, 28))
    R = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    t = np.array([5.0, -3.0, 2.0])
    # a pure motion of the whole scan: nothing left after the alignment, the motion undone
    moved = truth.transformed(R, t)
    assert pose_errors(moved, truth)["source_mm"].min() > 5.0
    e = pose_errors(moved, truth, align="rigid")
    for key in ("source_mm", "detector_mm", "orientation_deg"):
        assert np.abs(e[key]).max() < 1e-6, key
    assert np.allclose(e["rotation"], R.T, atol=1e-12) and np.allclose(e["translation_mm"], -R.T @ t, atol=1e-9)
    # per-view errors as well: the motion found is the one a general least-squares fit finds
    rng = np.random.default_rng(3)
    jittered = truth.with_poses(source=truth.source + rng.normal(0, 0.5, truth.source.shape),
                                detector=truth.detector + rng.normal(0, 0.5, truth.detector.shape)).transformed(R, t)
    e = pose_errors(jittered, truth, align="rigid")
    a = np.vstack([jittered.source, jittered.detector])
    b = np.vstack([truth.source, truth.detector])
    fit = least_squares(lambda p: (a @ Rotation.from_rotvec(p[:3]).as_matrix().T + p[3:] - b).ravel(),
                        np.concatenate([Rotation.from_matrix(R.T).as_rotvec() * 0.9, np.zeros(3)]), xtol=1e-14,
                        ftol=1e-14, gtol=1e-14)
    assert np.allclose(e["rotation"], Rotation.from_rotvec(fit.x[:3]).as_matrix(), atol=1e-9)
    assert np.allclose(e["translation_mm"], fit.x[3:], atol=1e-6)
    residual = np.sqrt((fit.fun.reshape(-1, 3) ** 2).sum(axis=1))
    assert np.allclose(e["source_mm"], residual[:24], atol=1e-6) and np.allclose(e["detector_mm"], residual[24:], atol=1e-6)
    with pytest.raises(ValueError, match=r"^align: expected None or 'rigid', got 'affine'$"):
        pose_errors(moved, truth, align="affine")
