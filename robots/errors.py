"""Positioning-error models for the sensitivity study (dissertation chapter 5).

Two models give the *actual* geometry the projector should see, while the reconstruction uses
the nominal one:

(a) **Table 5-1** -- independent uniform errors per view, bounded by a position magnitude on the
    x, y, z of the source and the detector and by an orientation magnitude on three small
    rotations about the world x, y, z axes.  :func:`draw_unit_errors` draws the U[-1, 1] numbers
    once (seeded); :func:`apply_uniform_errors` scales them by the magnitudes, so cases that share
    a magnitude share the draws and case 3's errors are exactly twice case 2's.

(b) **Robot-derived** -- :func:`robot_derived_geometry` solves each view for the two robots
    (:mod:`robots.views`), then drives perturbed robots to those joint values: residual DH
    deviations after calibration, joint-encoder quantisation (UTR: 5 um / 0.0025 deg / 0.18 deg
    per step, section 2) and optionally the deflection of compliant joints under the payload,
    all pushed through forward kinematics.

Units: mm and rad (degrees only where a name says ``_deg``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "UnitPoseErrors",
    "ErrorCase",
    "draw_unit_errors",
    "apply_uniform_errors",
    "table_5_1_cases",
    "small_rotations",
    "robot_derived_geometry",
    "GRAVITY_MM_S2",
]

GRAVITY_MM_S2 = 9810.0


@dataclass(frozen=True, eq=False)
class UnitPoseErrors:
    """Independent U[-1, 1] draws per view, each ``(n_views, 3)``, to be scaled by magnitudes.

    ``source_position``, ``detector_position``: along world x, y, z.
    ``source_orientation``, ``detector_orientation``: rotations about world x, y, z.
    """

    source_position: np.ndarray
    source_orientation: np.ndarray
    detector_position: np.ndarray
    detector_orientation: np.ndarray

    def __post_init__(self):
        shapes = {np.shape(getattr(self, k)) for k in ("source_position", "source_orientation", "detector_position", "detector_orientation")}
        if len(shapes) != 1 or len(next(iter(shapes))) != 2 or next(iter(shapes))[1] != 3:
            raise ValueError(f"unit errors: expected four arrays of one shape (n_views, 3), got shapes {sorted(shapes)}")
        for k in ("source_position", "source_orientation", "detector_position", "detector_orientation"):
            arr = np.array(getattr(self, k), dtype=np.float64)
            if not np.all(np.isfinite(arr)) or np.any(np.abs(arr) > 1.0):
                raise ValueError(f"unit errors: {k} must hold finite values in [-1, 1]")
            arr.setflags(write=False)
            object.__setattr__(self, k, arr)

    @property
    def n_views(self) -> int:
        return self.source_position.shape[0]


@dataclass(frozen=True)
class ErrorCase:
    """One row of Table 5-1: ``position_mm`` bound on each coordinate, ``orientation_rad`` on each angle."""

    number: int
    description: str
    position_mm: float
    orientation_rad: float


def table_5_1_cases() -> list[ErrorCase]:
    """The six cases of Table 5-1 (bounds of the uniform errors; mm and rad)."""
    rows = [(1, "no error", 0.0, 0.0), (2, "500 um, 0 deg", 0.5, 0.0), (3, "1000 um, 0 deg", 1.0, 0.0),
            (4, "500 um, 0.1 deg", 0.5, 0.1), (5, "1000 um, 0.1 deg", 1.0, 0.1), (6, "1800 um, 1.2 deg", 1.8, 1.2)]
    return [ErrorCase(n, d, p, float(np.deg2rad(a))) for n, d, p, a in rows]


def draw_unit_errors(n_views: int, seed) -> UnitPoseErrors:
    """Independent U[-1, 1] draws for ``n_views`` views, reproducible for a ``seed``.

    The draws are made view by view (12 numbers each), so view ``i`` gets the same errors
    whatever ``n_views`` is (as long as it includes view ``i``).
    """
    if isinstance(n_views, bool) or int(n_views) != n_views or n_views < 1:
        raise ValueError(f"n_views: expected a positive integer, got {n_views!r}")
    draws = np.random.default_rng(seed).uniform(-1.0, 1.0, size=(int(n_views), 4, 3))
    return UnitPoseErrors(draws[:, 0], draws[:, 1], draws[:, 2], draws[:, 3])


def small_rotations(angles_rad) -> np.ndarray:
    """Rotation matrices ``(n, 3, 3)`` for angles ``(n, 3)`` about the world x, y, z axes, applied
    in that order: ``R = Rz(gamma) Ry(beta) Rx(alpha)``."""
    a = np.asarray(angles_rad, dtype=np.float64)
    cx, sx, cy, sy, cz, sz = np.cos(a[:, 0]), np.sin(a[:, 0]), np.cos(a[:, 1]), np.sin(a[:, 1]), np.cos(a[:, 2]), np.sin(a[:, 2])
    R = np.empty((a.shape[0], 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 0, 2] = cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx
    R[:, 1, 0], R[:, 1, 1], R[:, 1, 2] = sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx
    R[:, 2, 0], R[:, 2, 1], R[:, 2, 2] = -sy, cy * sx, cy * cx
    return R


def _magnitude(name: str, value) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a non-negative number, got {value!r}") from None
    if not (np.isfinite(x) and x >= 0):
        raise ValueError(f"{name}: expected a non-negative number, got {value!r}")
    return x


def apply_uniform_errors(geometry, unit_errors: UnitPoseErrors, position_mm: float, orientation_rad: float, *,
                         source_lever_mm: float = 0.0, detector_lever_mm: float = 0.0):
    """The actual (perturbed) geometry for Table 5-1-type errors.

    Parameters
    ----------
    geometry : cbct.Geometry
        Nominal views.
    unit_errors : UnitPoseErrors
        Draws from :func:`draw_unit_errors` (one row per view).
    position_mm : float
        Bound of the uniform position error on each of x, y, z (mm), source and detector.
    orientation_rad : float
        Bound of each of the three small rotations (rad), source and detector.
    source_lever_mm : float
        Distance (mm) from the source's rotation centre to the focal spot; the centre lies on the
        central ray, ``source_lever_mm`` behind the focal spot (away from the detector centre).
        A point source's orientation does not change the projection, so with the default 0 the
        source orientation draws have no effect; with a lever arm, rotating the tube about its
        centre moves the focal spot by ``(R - I) . lever * ray``.
    detector_lever_mm : float
        Distance (mm) from the detector's rotation centre to its face centre; the centre lies on
        the central ray, ``detector_lever_mm`` behind the face (away from the source), as the
        flange of the arm holding it does.  With the default 0 the detector turns about its own
        centre; with a lever arm the face centre also moves by ``(R - I) . (-lever * ray)``,
        about ``lever * angle`` sideways, which moves the central ray too (the turn about the
        centre does not).

    Returns
    -------
    cbct.Geometry with: detector centre ``d + position_mm * e_d`` (+ its lever-arm term); detector
    axes ``u, v`` rotated by ``R = Rz Ry Rx`` of ``orientation_rad * e_o`` (world axes); source
    ``s + position_mm * e_s`` (+ its lever-arm term).  The ray direction of the lever arms is the
    nominal central ray's.
    """
    from cbct.geometry import Geometry

    if not isinstance(geometry, Geometry):
        raise ValueError(f"geometry: expected a cbct.Geometry, got {type(geometry).__name__}")
    if not isinstance(unit_errors, UnitPoseErrors):
        raise ValueError(f"unit_errors: expected UnitPoseErrors from draw_unit_errors, got {type(unit_errors).__name__}")
    if unit_errors.n_views != geometry.n_views:
        raise ValueError(f"unit_errors: drawn for {unit_errors.n_views} views, the geometry has {geometry.n_views}")
    pos = _magnitude("position_mm", position_mm)
    ori = _magnitude("orientation_rad", orientation_rad)
    source_lever = _magnitude("source_lever_mm", source_lever_mm)
    detector_lever = _magnitude("detector_lever_mm", detector_lever_mm)
    ray = geometry.detector - geometry.source
    ray /= np.linalg.norm(ray, axis=1)[:, None]
    R_det = small_rotations(ori * unit_errors.detector_orientation)
    detector = geometry.detector + pos * unit_errors.detector_position
    if detector_lever > 0 and ori > 0:
        arm = -detector_lever * ray  # from the rotation centre (behind the face) to the face centre
        detector = detector + np.einsum("nij,nj->ni", R_det, arm) - arm
    u = np.einsum("nij,nj->ni", R_det, geometry.u)
    v = np.einsum("nij,nj->ni", R_det, geometry.v)
    source = geometry.source + pos * unit_errors.source_position
    if source_lever > 0 and ori > 0:
        R_src = small_rotations(ori * unit_errors.source_orientation)
        arm = source_lever * ray  # from the rotation centre to the focal spot
        source = source + np.einsum("nij,nj->ni", R_src, arm) - arm
    return geometry.with_poses(source=source, detector=detector, u=u, v=v)


# -- (b) robot-derived errors -----------------------------------------------------------------

#: Default joint stiffness of the PA-10 for the optional load deflection (N mm / rad): of the
#: order of harmonic-drive arms of its class (joints 1-3 stiffer than the wrist).  An assumption.
PA10_JOINT_STIFFNESS = np.array([5e7, 5e7, 5e7, 1e7, 1e7, 1e7])
#: UTR: axial stiffness of the stages (N / mm) and torsional stiffness of the rotary axes (N mm / rad).
#: Gravity loads only the vertical stage axially and only the tube-tilt axis in torsion, and
#: neither moves the focal spot much: the UTR's structural bending (FEA: 140-250 um at full
#: acceleration) is not a joint compliance and is not modelled here.
UTR_JOINT_STIFFNESS = np.array([1e5, 1e5, 1e8, 1e5, 1e7])


def _uniform_dh(rng, n, bound_mm, bound_rad) -> np.ndarray:
    return rng.uniform(-1.0, 1.0, size=(n, 4)) * np.array([bound_rad, bound_mm, bound_mm, bound_rad])


def _deflection(chain, q, load_kg, stiffness) -> np.ndarray:
    """Joint deflections dq = tau / k with tau = J_lin^T F for the payload's weight at the tool."""
    if load_kg <= 0:
        return np.zeros_like(q)
    J = chain.jacobian(q)[:, :3, :]  # mm per joint unit
    force = np.array([0.0, -load_kg * GRAVITY_MM_S2 / 1000.0, 0.0])  # N, world -y is down
    tau = np.einsum("nij,i->nj", J, force)  # N mm (revolute) or N (prismatic)
    return tau / stiffness


def _choose_pairs(solutions, choose: str):
    n = solutions.n_views
    qu = np.zeros((n, 5))
    qp = np.zeros((n, 6))
    prev_u = prev_p = None
    for i in range(n):  # per view
        U, P = solutions.utr[i], solutions.pa10[i]
        if choose == "first" or prev_u is None:
            a, b = 0, 0
        else:  # keep the trajectory continuous: nearest solutions to the previous view's
            a = int(np.argmin(np.sum(((U - prev_u) / np.array([100.0, 100.0, 1.0, 100.0, 1.0])) ** 2, axis=1)))
            b = int(np.argmin(np.sum((P - prev_p) ** 2, axis=1)))
        qu[i], qp[i] = U[a], P[b]
        prev_u, prev_p = qu[i], qp[i]
    return qu, qp


def robot_derived_geometry(geometry, *, seed, encoder: bool = True, dh_residual_mm: float = 0.05,
                           dh_residual_deg: float = 0.005, calibrated: bool = False, load_kg: float = 0.0,
                           source_load_kg: float = 0.0, placement=None, choose: str = "first",
                           utr_encoder_step=None, pa10_encoder_step=None):
    """Actual views when real (imperfect) robots realise the nominal ``geometry``.

    Each view is solved for the two robots (:func:`robots.views.solve_views`; one pair per
    view, ``choose="first"`` or ``"continuous"`` -- nearest to the previous view's
    configuration).  The controller commands those joint values; the actual robots differ:

    * **DH residuals**: each robot's true DH table deviates from its model by uniform
      deviations within +-``dh_residual_mm`` (d, a) and +-``dh_residual_deg`` (theta, alpha) --
      what is left after calibration.  With ``calibrated=True`` the residuals are instead those
      of a simulated calibration of each robot (:func:`robots.calibration.simulate_calibration`
      with this seed): true minus identified DH deviations *and* base transform.
    * **encoder** quantisation: each joint sits anywhere within +-half a step of the command
      (UTR steps :data:`robots.utr.UTR_ENCODER_STEP`, PA-10 :data:`robots.pa10.PA10_ENCODER_STEP`,
      or the given arrays, mm / rad).
    * **load deflection** (optional): the weight of ``load_kg`` (detector, on the PA-10) and
      ``source_load_kg`` (tube, on the UTR) at the tool point deflects compliant joints by
      ``tau / k`` (:data:`PA10_JOINT_STIFFNESS`, :data:`UTR_JOINT_STIFFNESS`); world -y is down.

    The actual tool pose is ``T_nominal(q) . T_model(q)^-1 . T_true(q + dq)`` (with the model
    equal to the nominal chain unless ``calibrated``): the commanded pose carried by the
    difference between what the controller's model predicts and what the true robot does.
    The source moves with the UTR's focal spot; the detector centre and its ``u``/``v``
    directions with the PA-10's tool frame (pixel pitch unchanged).

    Returns
    -------
    (cbct.Geometry, dict)
        The actual geometry and ``info``: ``q_utr`` (n, 5), ``q_pa10`` (n, 6), the true
        ``utr_dh_deviation`` / ``pa10_dh_deviation`` residuals (rad / mm), ``source_error_mm``
        and ``detector_error_mm`` (n, 3), ``detector_rotation_rad`` (n,), ``n_pairs`` (n,).

    Raises ``ValueError`` naming the first unreachable view and why.
    """
    from cbct.geometry import Geometry

    from .pa10 import PA10_ENCODER_STEP
    from .utr import UTR_ENCODER_STEP
    from .views import default_placement, solve_views

    if not isinstance(geometry, Geometry):
        raise ValueError(f"geometry: expected a cbct.Geometry, got {type(geometry).__name__}")
    if choose not in ("first", "continuous"):
        raise ValueError(f"choose: expected 'first' or 'continuous', got {choose!r}")
    res_mm = _magnitude("dh_residual_mm", dh_residual_mm)
    res_rad = np.deg2rad(_magnitude("dh_residual_deg", dh_residual_deg))
    load = _magnitude("load_kg", load_kg)
    source_load = _magnitude("source_load_kg", source_load_kg)
    placement = default_placement() if placement is None else placement
    solutions = solve_views(geometry, placement)
    bad = solutions.unreachable
    if bad:
        i, why = bad[0]
        raise ValueError(f"geometry: view {i} cannot be realised by the robots ({len(bad)} view(s) in all): {why}")
    q_u, q_p = _choose_pairs(solutions, choose)

    rng = np.random.default_rng(seed)
    utr_nom, pa10_nom = placement.utr().chain, placement.pa10().chain
    steps = {}
    for label, given, default, nj in (("utr", utr_encoder_step, UTR_ENCODER_STEP, 5), ("pa10", pa10_encoder_step, PA10_ENCODER_STEP, 6)):
        step = default if given is None else np.broadcast_to(np.asarray(given, dtype=np.float64), (nj,))
        if step.shape != (nj,) or not np.all(np.isfinite(step)) or np.any(step < 0):
            raise ValueError(f"{label}_encoder_step: expected {nj} non-negative values (mm / rad), got {given!r}")
        steps[label] = step
    if calibrated:
        from .calibration import simulate_calibration

        chains = {}
        for label, nom, robot in (("utr", utr_nom, "utr"), ("pa10", pa10_nom, "pa10")):
            cal = simulate_calibration(robot, seed=rng.integers(2**32))
            model = nom.perturbed(cal.dh_deviation)
            true_base = nom.base @ np.linalg.inv(cal.measurement_transform) @ cal.truth["measurement_transform"]
            true = nom.perturbed(cal.truth["dh_deviation"]).replace(base=true_base)
            chains[label] = (model, true, cal.truth["dh_deviation"] - cal.dh_deviation)
    else:
        chains = {
            label: (nom, nom.perturbed(dev), dev)
            for label, nom, dev in (("utr", utr_nom, _uniform_dh(rng, 5, res_mm, res_rad)),
                                    ("pa10", pa10_nom, _uniform_dh(rng, 6, res_mm, res_rad)))
        }
    actual = {}
    for label, nom, q, weight, stiffness in (("utr", utr_nom, q_u, source_load, UTR_JOINT_STIFFNESS),
                                             ("pa10", pa10_nom, q_p, load, PA10_JOINT_STIFFNESS)):
        model, true, _ = chains[label]
        dq = np.zeros_like(q)
        if encoder:
            dq += rng.uniform(-0.5, 0.5, size=q.shape) * steps[label]
        dq += _deflection(true, q, weight, stiffness)
        actual[label] = nom.fk(q) @ np.linalg.inv(model.fk(q)) @ true.fk(q + dq)
    Ts, Td = actual["utr"], actual["pa10"]
    pitch = geometry.pixel_pitch_mm
    actual_geometry = geometry.with_poses(source=Ts[:, :3, 3], detector=Td[:, :3, 3],
                                          u=pitch[:, :1] * Td[:, :3, 0], v=pitch[:, 1:] * Td[:, :3, 1])
    info = {
        "q_utr": q_u,
        "q_pa10": q_p,
        "utr_dh_deviation": chains["utr"][2],
        "pa10_dh_deviation": chains["pa10"][2],
        "source_error_mm": actual_geometry.source - geometry.source,
        "detector_error_mm": actual_geometry.detector - geometry.detector,
        "detector_rotation_rad": _rotation_angle(Td, geometry),
        "n_pairs": solutions.n_pairs,
    }
    return actual_geometry, info


def _rotation_angle(Td, geometry) -> np.ndarray:
    """Angle (rad) of the rotation taking the nominal detector frame (u, v, n) to the actual one."""
    from .views import detector_pose

    nominal = detector_pose(geometry.detector, geometry.u, geometry.v)
    R = np.swapaxes(nominal[:, :3, :3], 1, 2) @ Td[:, :3, :3]
    c = np.clip(0.5 * (np.trace(R, axis1=1, axis2=2) - 1.0), -1.0, 1.0)
    s = 0.5 * np.linalg.norm(np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1), axis=1)
    return np.arctan2(s, c)
