"""Positioning-error models for the sensitivity study (dissertation chapter 5).

Two models give the *actual* end-effector poses the projector should see, while the
reconstruction uses the nominal ones.  This module knows no CT: it takes and returns points,
axes and 4x4 poses (mm, world); :mod:`cbct.study.errors` turns them into a ``cbct.Geometry``.

(a) **Table 5-1** -- independent uniform errors per view, bounded by a position magnitude on the
    x, y, z of the source and the detector and by an orientation magnitude on three small
    rotations about the world x, y, z axes.  :func:`draw_unit_errors` draws the U[-1, 1] numbers
    once (seeded); :func:`uniform_pose_perturbations` scales them by the magnitudes, so cases that
    share a magnitude share the draws and case 3's errors are exactly twice case 2's.  The
    orientation error turns each end effector about the point its robot turns it about
    (:func:`end_effector_levers`: the UTR's rotary-stage axis, the PA-10's wrist centre).

(b) **Robot-derived** -- :func:`robot_derived_poses` solves each view for the two robots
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
    "rigid_perturbations",
    "uniform_pose_perturbations",
    "end_effector_levers",
    "table_5_1_cases",
    "small_rotations",
    "robot_derived_poses",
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


def rigid_perturbations(rotations, pivots_mm, translations_mm) -> np.ndarray:
    """World-frame perturbations ``E`` ``(n, 4, 4)``: ``x -> c + R (x - c) + t`` -- turn by ``R``
    about the pivot ``c``, then move by ``t``.  The actual pose of a frame is ``E @ T_nominal``."""
    R = np.asarray(rotations, dtype=np.float64)
    c = np.asarray(pivots_mm, dtype=np.float64)
    t = np.asarray(translations_mm, dtype=np.float64)
    E = np.zeros((R.shape[0], 4, 4))
    E[:, :3, :3] = R
    E[:, :3, 3] = c - np.einsum("nij,nj->ni", R, c) + t
    E[:, 3, 3] = 1.0
    return E


def _points(name, value, n=None) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or (n is not None and a.shape[0] != n) or not np.all(np.isfinite(a)):
        want = f"({n}, 3)" if n is not None else "(n, 3)"
        raise ValueError(f"{name}: expected finite points of shape {want} (mm), got shape {a.shape}")
    return a


def uniform_pose_perturbations(source_mm, detector_mm, unit_errors: UnitPoseErrors, position_mm: float,
                               orientation_rad: float, *, source_lever_mm=None, detector_lever_mm=None):
    """Table 5-1 errors of one view set as world-frame perturbations of the two end effectors.

    Parameters
    ----------
    source_mm, detector_mm : (n, 3)
        Nominal focal spots and detector centres (mm, world).
    unit_errors : UnitPoseErrors
        Draws from :func:`draw_unit_errors` (one row per view).
    position_mm : float
        Bound of the uniform position error on each of x, y, z (mm), source and detector.
    orientation_rad : float
        Bound of each of the three small rotations about the world x, y, z axes (rad,
        ``R = Rz Ry Rx``), source and detector.
    source_lever_mm, detector_lever_mm : (n, 3) or (3,), optional
        Vector from the point the robot turns the tube / the detector about (its pivot) to the
        focal spot / the detector centre (mm, world), e.g. :func:`end_effector_levers`.  Default
        zero: each turns about itself (a point source's orientation then has no effect).

    Returns
    -------
    (E_source, E_detector), each ``(n, 4, 4)``: actual = ``E @ nominal`` for a pose, ``E @ (x, 1)``
    for a point.  The position error moves the focal spot / the detector centre by
    ``position_mm * e_position``; the orientation error turns it about its pivot by
    ``R = small_rotations(orientation_rad * e_orientation)``, which also moves it by ``(R - I) lever``.
    """
    if not isinstance(unit_errors, UnitPoseErrors):
        raise ValueError(f"unit_errors: expected UnitPoseErrors from draw_unit_errors, got {type(unit_errors).__name__}")
    n = unit_errors.n_views
    s = _points("source_mm", source_mm)
    if s.shape[0] != n:
        raise ValueError(f"unit_errors: drawn for {n} views, the geometry has {s.shape[0]}")
    d = _points("detector_mm", detector_mm, n)
    pos = _magnitude("position_mm", position_mm)
    ori = _magnitude("orientation_rad", orientation_rad)
    out = []
    for label, point, lever, e_pos, e_ori in (
            ("source_lever_mm", s, source_lever_mm, unit_errors.source_position, unit_errors.source_orientation),
            ("detector_lever_mm", d, detector_lever_mm, unit_errors.detector_position, unit_errors.detector_orientation)):
        arm = np.zeros((n, 3)) if lever is None else _points(label, np.broadcast_to(np.asarray(lever, dtype=np.float64), (n, 3)), n)
        out.append(rigid_perturbations(small_rotations(ori * e_ori), point - arm, pos * e_pos))
    return out[0], out[1]


def end_effector_levers(source_mm, detector_mm, detector_normal, placement=None):
    """Where the two robots turn their end effectors about, as lever vectors (mm, world).

    * **Source (UTR)**: the tube's orientation is set by the rotary stage (theta3, about the
      vertical) and the tilt axis (theta5, through the focal spot, Table 2-3).  An orientation
      error turns the tube about the rotary stage's axis: the focal spot sits on the tilt arm
      at ``sqrt(a3^2 + d5^2)`` = 213.6 mm (200 mm arm, 75 mm tilt-axis offset) from that axis.
      The pivot is the point of the theta3 axis at the focal spot's height; the lever is the
      horizontal vector from it to the focal spot, for the IK branch that points the central
      ray at the detector (eqs. 2.3-2.4; azimuth 0 for a vertical ray).
    * **Detector (PA-10)**: the panel's orientation is set by the spherical wrist; an orientation
      error turns it about the wrist centre, ``D6`` = 70 mm behind the flange, and the panel
      centre is ``placement.detector_offset_mm`` (100 mm) in front of the flange: the lever is
      170 mm along the detector normal.

    Parameters
    ----------
    source_mm, detector_mm : (n, 3)
        Focal spots and detector centres (mm, world: +y up, as :mod:`robots.views`).
    detector_normal : (n, 3)
        Detector normals pointing towards the source (``u x v``).
    placement : robots.views.RoomPlacement, optional
        Robot bases and mounts (default :func:`robots.views.default_placement`).

    Returns
    -------
    (source_lever, detector_lever), each ``(n, 3)``: the vector from the pivot to the focal spot /
    the detector centre.
    """
    from .chain import homogeneous
    from .pa10 import D6
    from .utr import UTR
    from .views import default_placement

    s = _points("source_mm", source_mm)
    n = s.shape[0]
    d = _points("detector_mm", detector_mm, n)
    normal = _points("detector_normal", detector_normal, n)
    normal = normal / np.linalg.norm(normal, axis=1)[:, None]
    placement = default_placement() if placement is None else placement
    base = np.asarray(placement.utr_base, dtype=np.float64)
    ray = d - s
    rb = (ray / np.linalg.norm(ray, axis=1)[:, None]) @ base[:3, :3]  # R^T r: the ray in base axes
    horiz = np.hypot(rb[:, 0], rb[:, 2])
    q = np.zeros((n, 5))
    q[:, 2] = np.where(horiz < 1e-12, 0.0, np.arctan2(rb[:, 0], rb[:, 2]))  # azimuth (eq. 2.3)
    q[:, 4] = np.arctan2(rb[:, 1], horiz)  # elevation (eq. 2.4)
    chain = UTR(base=homogeneous(), focal_spot_mm=placement.focal_spot_mm).chain
    focal = chain.fk(q)[:, :3, 3]
    axis_frame = chain.frames(q)[:, 2]  # theta3 turns about frame 2's z axis
    axis, origin = axis_frame[:, :3, 2], axis_frame[:, :3, 3]
    along = np.einsum("ij,ij->i", focal - origin, axis)
    source_lever = (focal - origin - along[:, None] * axis) @ base[:3, :3].T  # back to world axes
    detector_lever = (float(placement.detector_offset_mm) + D6) * normal
    return source_lever, detector_lever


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


def robot_derived_poses(source_mm, detector_mm, u, v, *, seed, encoder: bool = True, dh_residual_mm: float = 0.05,
                           dh_residual_deg: float = 0.005, calibrated: bool = False, load_kg: float = 0.0,
                           source_load_kg: float = 0.0, placement=None, choose: str = "first",
                           utr_encoder_step=None, pa10_encoder_step=None):
    """Actual end-effector poses when real (imperfect) robots realise the nominal views.

    A view is the focal spot ``source_mm``, the detector centre ``detector_mm`` and the detector
    axes ``u``, ``v`` (each ``(n, 3)``, mm, world; ``u``, ``v`` perpendicular).  Each view is solved for the two robots (:func:`robots.views.solve_views`; one pair per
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
    (source_poses, detector_poses, info)
        The actual tube frames (origin the focal spot, x the central ray) and detector frames
        (origin the centre, x along ``u``, y along ``v``), each ``(n, 4, 4)``, and ``info``:
        ``q_utr`` (n, 5), ``q_pa10`` (n, 6), the true
        ``utr_dh_deviation`` / ``pa10_dh_deviation`` residuals (rad / mm), ``source_error_mm``
        and ``detector_error_mm`` (n, 3), ``detector_rotation_rad`` (n,), ``n_pairs`` (n,).

    Raises ``ValueError`` naming the first unreachable view and why.
    """
    from .pa10 import PA10_ENCODER_STEP
    from .utr import UTR_ENCODER_STEP
    from .views import default_placement, solve_view_arrays

    source = _points("source_mm", source_mm)
    n = source.shape[0]
    detector, u, v = (_points(name, a, n) for name, a in (("detector_mm", detector_mm), ("u", u), ("v", v)))
    if choose not in ("first", "continuous"):
        raise ValueError(f"choose: expected 'first' or 'continuous', got {choose!r}")
    res_mm = _magnitude("dh_residual_mm", dh_residual_mm)
    res_rad = np.deg2rad(_magnitude("dh_residual_deg", dh_residual_deg))
    load = _magnitude("load_kg", load_kg)
    source_load = _magnitude("source_load_kg", source_load_kg)
    placement = default_placement() if placement is None else placement
    solutions = solve_view_arrays(source, detector, u, v, placement)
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
    info = {
        "q_utr": q_u,
        "q_pa10": q_p,
        "utr_dh_deviation": chains["utr"][2],
        "pa10_dh_deviation": chains["pa10"][2],
        "source_error_mm": Ts[:, :3, 3] - source,
        "detector_error_mm": Td[:, :3, 3] - detector,
        "detector_rotation_rad": _rotation_angle(Td, detector, u, v),
        "n_pairs": solutions.n_pairs,
    }
    return Ts, Td, info


def _rotation_angle(Td, detector, u, v) -> np.ndarray:
    """Angle (rad) of the rotation taking the nominal detector frame (u, v, n) to the actual one."""
    from .views import detector_pose

    nominal = detector_pose(detector, u, v)
    R = np.swapaxes(nominal[:, :3, :3], 1, 2) @ Td[:, :3, :3]
    c = np.clip(0.5 * (np.trace(R, axis1=1, axis2=2) - 1.0), -1.0, 1.0)
    s = 0.5 * np.linalg.norm(np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1), axis=1)
    return np.arctan2(s, c)
