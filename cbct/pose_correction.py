"""The two ways to correct positioning errors, as the study applies them to a scan.

* :func:`marker_calibrated_geometry` -- a calibration scan of a marker phantom with the same
  robot poses (the robots repeat their errors: Table 5-1's errors are per *pose*, so a
  calibration scan along the same trajectory sees the same ones), ball detection and the
  per-view fit of :func:`cbct.calibrate_from_markers`.  The calibration scan uses the whole
  reference detector (1014 x 374 of 0.388 x 0.776 mm) even when the object scan reads out a
  crop of it, so the marker phantom can be large (a 64-ball helix of radius 80 mm), then the
  calibrated poses are carried over to the object scan's detector (:func:`transfer_poses`).
* :func:`cbct.refine_poses` -- marker-free, from the object scan itself.

Units: mm, rad.
"""

from __future__ import annotations

import numpy as np

from .geometry import Geometry, _check_geometry

__all__ = ["CALIBRATION_DETECTOR", "CALIBRATION_I0", "CORRECTIONS", "calibration_phantom", "marker_calibrated_geometry",
           "transfer_poses", "corrected_geometry"]

#: the corrections a study case may apply: none (reconstruct with the nominal poses), a marker
#: calibration along the same poses, or marker-free refinement from the scan itself
CORRECTIONS = ("none", "markers", "refine")

#: the detector the calibration scan reads out, (nv, nu): the dissertation's whole panel
CALIBRATION_DETECTOR = (374, 1014)
#: photons per pixel of the calibration scan (a flat-panel's usual exposure)
CALIBRATION_I0 = 1e5


def calibration_phantom(geometry: Geometry, shape=CALIBRATION_DETECTOR):
    """A 64-ball helix (3 mm steel balls, two turns) sized to fill about three quarters of the
    calibration detector's field of view at the isocentre (radius 80 mm, 120 mm tall on the
    reference panel)."""
    from phantoms import marker_phantom

    geometry = _check_geometry(geometry)
    magnification = float(np.mean(geometry.source_to_detector_mm / geometry.source_to_isocentre_mm))
    pitch = geometry.pixel_pitch_mm.mean(axis=0)
    width = shape[1] * pitch[0] / magnification
    height = shape[0] * pitch[1] / magnification
    return marker_phantom("helix", n_balls=64, radius_mm=0.367 * width, height_mm=0.745 * height, turns=2,
                          ball_diameter_mm=3.0)


def transfer_poses(calibrated: Geometry, target_nominal: Geometry, calibration_nominal: Geometry) -> Geometry:
    """Carry per-view corrections from one detector readout to another of the same poses.

    ``calibration_nominal`` and ``target_nominal`` are the nominal views of the two readouts
    (the same sources and detector axes; centres may differ by a crop); the result is
    ``target_nominal`` moved exactly as ``calibration_nominal`` was moved to ``calibrated``: the
    same source, detector orientation, and the target's centre offset (in the detector's own
    pixel axes) kept.
    """
    for name, g in (("calibrated", calibrated), ("target_nominal", target_nominal),
                    ("calibration_nominal", calibration_nominal)):
        _check_geometry(g)
    n = calibrated.n_views
    if target_nominal.n_views != n or calibration_nominal.n_views != n:
        raise ValueError(f"target_nominal: expected {n} views like the calibration, got {target_nominal.n_views}")
    if not (np.allclose(target_nominal.source, calibration_nominal.source)
            and np.allclose(target_nominal.u / np.linalg.norm(target_nominal.u, axis=1)[:, None],
                            calibration_nominal.u / np.linalg.norm(calibration_nominal.u, axis=1)[:, None])):
        raise ValueError("target_nominal: its views are not the calibration scan's poses (sources or detector axes differ)")
    # the target's centre in the calibration detector's pixel axes, then those axes as calibrated
    offset = target_nominal.detector - calibration_nominal.detector
    a = np.einsum("ni,ni->n", offset, calibration_nominal.u) / np.einsum("ni,ni->n", calibration_nominal.u,
                                                                          calibration_nominal.u)
    b = np.einsum("ni,ni->n", offset, calibration_nominal.v) / np.einsum("ni,ni->n", calibration_nominal.v,
                                                                          calibration_nominal.v)
    detector = calibrated.detector + a[:, None] * calibrated.u + b[:, None] * calibrated.v
    scale_u = (np.linalg.norm(target_nominal.u, axis=1) / np.linalg.norm(calibration_nominal.u, axis=1))[:, None]
    scale_v = (np.linalg.norm(target_nominal.v, axis=1) / np.linalg.norm(calibration_nominal.v, axis=1))[:, None]
    return Geometry(calibrated.source, detector, calibrated.u * scale_u, calibrated.v * scale_v, target_nominal.shape)


def marker_calibrated_geometry(nominal: Geometry, actual: Geometry, *, seed: int, i0: float = CALIBRATION_I0,
                               device=None) -> tuple[Geometry, dict]:
    """The object scan's geometry as a marker calibration along the same poses measures it.

    Simulates the calibration scan (the marker phantom's exact line integrals with the
    ``actual`` poses on the whole reference panel, Poisson noise of ``i0`` photons per pixel
    drawn with ``seed``), calibrates it against the ``nominal`` poses and carries the result
    over to ``nominal``'s detector.  Returns the geometry and a summary: the calibration's
    largest reprojection error (pixels), the fewest balls used in a view, and the mean and
    largest remaining source / detector position errors (mm) and orientation errors (deg).
    """
    from .marker_calibration import calibrate_from_markers, pose_errors
    from .noise import transmission_noise

    nominal, actual = _check_geometry(nominal), _check_geometry(actual)
    full_nominal = Geometry(nominal.source, nominal.detector, nominal.u, nominal.v, CALIBRATION_DETECTOR)
    full_actual = Geometry(actual.source, actual.detector, actual.u, actual.v, CALIBRATION_DETECTOR)
    markers = calibration_phantom(nominal)
    scan = markers.line_integrals(full_actual, device=device)
    scan = transmission_noise(scan, i0, seed=seed)
    calibration = calibrate_from_markers(scan, full_nominal, markers)
    corrected = transfer_poses(calibration.geometry, nominal, full_nominal)
    errors = pose_errors(calibration.geometry, full_actual)
    summary = {
        "calibration_reprojection_max_px": float(calibration.reprojection_error_px.max()),
        "calibration_balls_used_min": int(calibration.detections.n_used.min()),
        **{f"residual_{k}_mean": float(v.mean()) for k, v in errors.items()},
        **{f"residual_{k}_max": float(v.max()) for k, v in errors.items()},
    }
    return corrected, summary


def corrected_geometry(correction: str, projections, nominal: Geometry, actual: Geometry, grid, *, seed: int,
                       device=None, refine_options: dict | None = None) -> tuple[Geometry, dict]:
    """The geometry to reconstruct a scan with, after ``correction`` (one of :data:`CORRECTIONS`).

    ``"none"``: ``nominal``.  ``"markers"``: :func:`marker_calibrated_geometry` (the calibration
    scan's noise drawn from ``seed``).  ``"refine"``: :func:`cbct.refine_poses` on
    ``projections`` (``refine_options`` passed on).  ``actual`` (the poses the projector saw) is
    used only by the calibration scan's simulation and for the summary: the mean and largest
    remaining source / detector position errors (mm) and orientation errors (deg) of the result,
    and the seconds the correction took.
    """
    import time

    from .marker_calibration import pose_errors

    if correction not in CORRECTIONS:
        raise ValueError(f"correction: expected one of {', '.join(CORRECTIONS)}, got {correction!r}")
    if correction == "none":
        return nominal, {}
    t0 = time.perf_counter()
    if correction == "markers":
        geometry, info = marker_calibrated_geometry(nominal, actual, seed=seed, device=device)
    else:
        from .refine import refine_poses

        result = refine_poses(projections, nominal, grid, device=device, **(refine_options or {}))
        geometry = result.geometry
        errors = pose_errors(geometry, actual)
        info = {"refinement_cost": [float(c) for c in result.cost], "refinement_levels": list(result.levels),
                "refinement_rejected_rounds": int(result.rejected_rounds),
                **{f"residual_{k}_mean": float(v.mean()) for k, v in errors.items()},
                **{f"residual_{k}_max": float(v.max()) for k, v in errors.items()}}
    info["correction_seconds"] = time.perf_counter() - t0
    return geometry, info
