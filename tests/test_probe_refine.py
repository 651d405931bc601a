"""The direction split that benchmarks/probe_refine_identifiability.py (and README / RESULTS) read
the refinement's residuals by, checked on motions whose split is known."""

import numpy as np

import cbct
from benchmarks.probe_refine_identifiability import _detector_only_fit_error, _residual_split

SOD, SDD, PITCH = 500.0, 1000.0, 1.0  # magnification 2


def _circle(angles):
    return cbct.circular_geometry(np.asarray(angles), SOD, SDD, PITCH, (40, 60))


def test_a_turn_of_each_view_about_the_isocentre_is_the_view_rotation():
    angles = np.linspace(0, 2 * np.pi, 36, endpoint=False)
    turn = 0.01 * np.where(np.arange(36) % 2 == 0, 1.0, -1.0)  # rad, alternating: no motion of the whole scan
    split = _residual_split(_circle(angles + turn), _circle(angles), radius_mm=50.0)
    # first order: the source moves SOD x turn across its ray, the view turns by the angle, and the
    # image of a point 50 mm out moves by angle x 50 mm x M
    assert np.isclose(split["view_rotation_source_mm"], SOD * 0.01, rtol=1e-3)
    assert np.isclose(split["view_rotation_deg"], np.degrees(0.01), rtol=1e-3)
    assert np.isclose(split["view_rotation_image_px"], 0.01 * 50.0 * 2.0 / PITCH, rtol=1e-3)
    # what is left is second order: the chord's part along the ray, SOD (1 - cos 0.01) = 0.025 mm
    assert split["image_shift_px"] < 1e-3 and split["other_across_source_mm"] < 1e-3
    assert np.isclose(split["along_ray_source_mm"], SOD * (1 - np.cos(0.01)), rtol=0.02)


def test_a_shift_across_the_rays_and_along_them():
    truth = _circle(np.linspace(0, 2 * np.pi, 24, endpoint=False))
    across = truth.u / np.linalg.norm(truth.u, axis=1)[:, None] * np.where(np.arange(24) % 2 == 0, 1.0, -1.0)[:, None]
    ray = (truth.detector - truth.source) / SDD
    # the source moves 1 mm across its ray: the image shifts by (1 - M) x 1 mm, 1 px; split as half
    # a rotation about the isocentre (source 0.5 mm, detector 0.5 mm the other way) and half the rest
    moved = truth.with_poses(source=truth.source + across)
    split = _residual_split(moved, truth, radius_mm=50.0)
    assert np.isclose(split["image_shift_px"], 1.0, rtol=1e-6)
    # (1, 0) onto the mode (1, -(M - 1)) = (1, -1): amplitude 1/2 each way
    assert np.isclose(split["view_rotation_source_mm"], 0.5, rtol=1e-6)
    assert np.isclose(split["other_across_source_mm"], 0.5, rtol=1e-6)
    assert np.isclose(split["other_across_detector_mm"], 0.5, rtol=1e-6)
    # a detector-only fit that cancels that shift leaves the detector (M - 1) x 1 mm away
    assert np.isclose(_detector_only_fit_error(moved, truth), 1.0, rtol=1e-6)
    # the detector 2 mm further along its ray: M = SDD / SOD grows by 2 mm / SOD = 0.004, and the
    # image of a point 50 mm out moves by 50 mm x 0.004 = 0.2 mm = 0.2 px
    split = _residual_split(truth.with_poses(detector=truth.detector + 2.0 * ray), truth, radius_mm=50.0)
    assert np.isclose(split["along_ray_detector_mm"], 2.0) and np.isclose(split["along_ray_image_px"], 50 * 2 * 2.0 / SDD)
    assert split["image_shift_px"] < 1e-9 and split["view_rotation_source_mm"] < 1e-9
