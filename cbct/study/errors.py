"""Positioning errors as the projector sees them: each case's actual geometry (from the robots'
pose perturbations, :mod:`robots.errors`) and the MTF its errors predict on their own."""

from __future__ import annotations

import numpy as np

from ..geometry import Geometry
from .config import StudyCase

__all__ = ["actual_geometry", "apply_uniform_errors", "robot_derived_geometry", "error_levers", "predicted_jitter_mtf"]


def _apply(geometry: Geometry, E_source, E_detector) -> Geometry:
    """The views after world-frame perturbations ``E`` (4x4 each) of the tube and detector poses."""
    source_poses, detector_poses = geometry.to_poses()
    return Geometry.from_poses(E_source @ source_poses, E_detector @ detector_poses, geometry.shape,
                               geometry.pixel_pitch_mm)


def error_levers(geometry: Geometry, pivots: str = "robots", source_lever_mm: float = 0.0,
                 detector_lever_mm: float = 0.0):
    """Lever vectors ``(n, 3)`` (mm, world) from the point each end effector turns about to the
    focal spot and to the detector centre.

    ``pivots="robots"`` (default): where the robots turn them
    (:func:`robots.errors.end_effector_levers`: the UTR's rotary-stage axis, 213.6 mm from the
    focal spot; the PA-10's wrist centre, 170 mm behind the detector centre).  ``"self"``: each
    turns about itself (Table 5-1 read literally).  A non-zero ``source_lever_mm`` /
    ``detector_lever_mm`` instead puts that end effector's pivot that far behind the focal spot /
    the detector face on the nominal central ray.
    """
    from robots.errors import end_effector_levers

    if pivots not in ("robots", "self"):
        raise ValueError(f"pivots: expected 'robots' or 'self', got {pivots!r}")
    n = geometry.n_views
    ray = geometry.detector - geometry.source
    ray /= np.linalg.norm(ray, axis=1)[:, None]
    if pivots == "robots":
        source_lever, detector_lever = end_effector_levers(geometry.source, geometry.detector, -geometry.normal)
    else:
        source_lever, detector_lever = np.zeros((n, 3)), np.zeros((n, 3))
    if source_lever_mm:
        source_lever = source_lever_mm * ray  # the pivot behind the focal spot (away from the detector) to the spot
    if detector_lever_mm:
        detector_lever = -detector_lever_mm * ray  # the pivot behind the face (away from the source) to the face
    return source_lever, detector_lever


def apply_uniform_errors(geometry: Geometry, unit_errors, position_mm: float, orientation_rad: float, *,
                         source_lever_mm: float = 0.0, detector_lever_mm: float = 0.0,
                         pivots: str = "self") -> Geometry:
    """The actual geometry for Table 5-1-type errors (:func:`robots.errors.uniform_pose_perturbations`).

    ``pivots``/``source_lever_mm``/``detector_lever_mm``: where the orientation error turns the
    focal spot and the detector (:func:`error_levers`; default ``"self"``: about themselves, so
    a point source's orientation has no effect).  The detector axes ``u``, ``v`` turn by the
    detector's rotation; the pixel pitch is unchanged.
    """
    from robots.errors import uniform_pose_perturbations

    if not isinstance(geometry, Geometry):
        raise ValueError(f"geometry: expected a cbct.Geometry, got {type(geometry).__name__}")
    source_lever, detector_lever = error_levers(geometry, pivots, source_lever_mm, detector_lever_mm)
    if position_mm == 0 and orientation_rad == 0 and unit_errors.n_views == geometry.n_views:
        return geometry  # no error: the nominal views, bit for bit
    E_source, E_detector = uniform_pose_perturbations(
        geometry.source, geometry.detector, unit_errors, position_mm, orientation_rad,
        source_lever_mm=source_lever, detector_lever_mm=detector_lever)
    return _apply(geometry, E_source, E_detector)


def robot_derived_geometry(geometry: Geometry, *, seed, **options) -> tuple[Geometry, dict]:
    """The actual geometry when real robots realise ``geometry``'s views
    (:func:`robots.errors.robot_derived_poses`, whose options it takes); returns it and ``info``."""
    from robots.errors import robot_derived_poses

    if not isinstance(geometry, Geometry):
        raise ValueError(f"geometry: expected a cbct.Geometry, got {type(geometry).__name__}")
    Ts, Td, info = robot_derived_poses(geometry.source, geometry.detector, geometry.u, geometry.v, seed=seed, **options)
    return Geometry.from_poses(Ts, Td, geometry.shape, geometry.pixel_pitch_mm), info


def actual_geometry(case: StudyCase, nominal: Geometry, seed: int) -> tuple[Geometry, dict]:
    """The perturbed poses the projector sees for ``case`` and ``seed``."""
    if case.error_free:
        return nominal, {}
    if case.kind == "uniform":
        from robots.errors import draw_unit_errors

        unit = draw_unit_errors(nominal.n_views, seed)
        return apply_uniform_errors(nominal, unit, case.position_mm, case.orientation_rad, pivots=case.pivots,
                                    source_lever_mm=case.source_lever_mm, detector_lever_mm=case.detector_lever_mm), {}
    try:
        actual, info = robot_derived_geometry(nominal, seed=seed, **case.robot)
    except TypeError as exc:
        raise ValueError(f"case {case.number}: robot options: {exc}") from None
    summary = {}
    for key in ("source_error_mm", "detector_error_mm"):
        if key in info:
            err = np.linalg.norm(np.asarray(info[key]), axis=-1)
            summary[key.replace("_mm", "_rms_mm")] = float(np.sqrt(np.mean(err**2)))
            summary[key.replace("_mm", "_max_mm")] = float(err.max())
    return actual, summary


def predicted_jitter_mtf(case: StudyCase, nominal: Geometry, frequencies_lp_per_mm) -> np.ndarray | None:
    """The factor by which a uniform case's errors alone lower the MTF of a pattern along x
    (no FDK needed); the error-free MTF times this factor is the case's predicted MTF.

    A source displaced by ``ds`` and a detector displaced by ``dd`` shift a ray where it crosses
    the isocentre by ``c_s ds + c_d dd`` (across the ray) with ``c_s = (SDD - SID)/SDD`` and
    ``c_d = SID/SDD``.  A pattern along x is reconstructed from the views whose rays run across x;
    there the shift's x component is a sum of independent uniform terms: ``b e_x`` for each
    position error and ``o e_k (k x lever)_x`` for each of the three orientation angles, whose
    lever (:func:`error_levers`) turns the focal spot or the detector centre about its pivot.
    Averaging ``cos(2 pi f shift)`` over independent uniform terms ``U[-a, a]`` multiplies
    ``sinc(2 f a)`` factors (``np.sinc(x) = sin(pi x)/(pi x)``); the factor is averaged over the
    views whose rays are within 10 deg of the y axis.  Left out: the detector's own tilt and
    in-plane turn (they move rays in proportion to the distance from the detector centre, which
    is small for the pattern near the isocentre).  None for robot-derived cases.
    """
    if case.kind != "uniform" or case.correction != "none":  # a corrected case's errors are mostly gone
        return None
    sid = float(np.mean(nominal.source_to_isocentre_mm))
    sdd = float(np.mean(nominal.source_to_detector_mm))
    f = np.asarray(frequencies_lp_per_mm, dtype=np.float64)[:, None]
    c_s, c_d = (sdd - sid) / sdd, sid / sdd
    b, o = case.position_mm, case.orientation_rad
    ray = nominal.detector - nominal.source
    ray /= np.linalg.norm(ray, axis=1)[:, None]
    across = np.abs(ray[:, 0]) < np.sin(np.deg2rad(10.0))
    if not across.any():
        across = np.abs(ray[:, 0]) <= np.abs(ray[:, 0]).min()
    source_lever, detector_lever = error_levers(nominal[np.flatnonzero(across)], case.pivots, case.source_lever_mm, case.detector_lever_mm)
    factor = np.sinc(2 * f * b * c_s) * np.sinc(2 * f * b * c_d)
    for lever, c in ((source_lever, c_s), (detector_lever, c_d)):
        for k in range(3):
            axis = np.zeros(3)
            axis[k] = 1.0
            reach = np.abs(np.cross(axis, lever)[:, 0])  # x shift per radian about world axis k
            factor = factor * np.sinc(2 * f * o * reach[None, :] * c)
    return factor.mean(axis=1)


def ray_shift_variance(case: StudyCase, nominal: Geometry) -> dict | None:
    """Variances (mm^2) of a ray's shift across itself at the isocentre that a uniform case's
    errors cause, summed over the two transverse directions and averaged over the views:
    ``position`` from the translations, ``orientation`` from the rotations about their pivots
    (``c_s = (SDD - SID)/SDD`` of the focal spot's shift, ``c_d = SID/SDD`` of the detector's; a
    uniform draw on ``[-a, a]`` has variance ``a^2/3``).  In the linear regime (shifts small
    against the object's blur) e grows as the square root of their sum, which is how the report
    predicts Table 5-2's ratios from the error model.  None for robot-derived cases."""
    if case.kind != "uniform":
        return None
    sid = float(np.mean(nominal.source_to_isocentre_mm))
    sdd = float(np.mean(nominal.source_to_detector_mm))
    c_s, c_d = (sdd - sid) / sdd, sid / sdd
    ray = nominal.detector - nominal.source
    ray /= np.linalg.norm(ray, axis=1)[:, None]
    across = np.eye(3)[None, :, :] - ray[:, :, None] * ray[:, None, :]  # projector onto the plane across the ray
    position = 2 * (c_s**2 + c_d**2) * case.position_mm**2 / 3
    source_lever, detector_lever = error_levers(nominal, case.pivots, case.source_lever_mm, case.detector_lever_mm)
    orientation = 0.0
    for lever, c in ((source_lever, c_s), (detector_lever, c_d)):
        for k in range(3):
            move = np.cross(np.eye(3)[k], lever)  # per radian about world axis k
            orientation += c**2 * case.orientation_rad**2 / 3 * float(np.mean(np.sum(np.einsum("nij,nj->ni", across, move) ** 2, axis=1)))
    return {"position_mm2": position, "orientation_mm2": orientation}
