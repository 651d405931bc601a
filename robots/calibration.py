"""Kinematic calibration of the UTR and the PA-10 (dissertation chapter 2, Methods).

The experiment: the robot visits joint-space poses sampled uniformly over its joint ranges; an
external measuring arm (a FaroArm, 127 um accuracy) reports the position of a probe point on
the end effector in *its own* frame, related to the robot base by an unknown rigid transform
(eq. 2.9, 6 parameters).  The unknowns are those 6 parameters and the deviations of the DH
parameters from nominal -- ``(dtheta, dd, da, dalpha)`` per joint; a joint-offset ("offset from
home switch") deviation is the same as ``dd`` for a prismatic and ``dtheta`` for a revolute
joint.  They are found by trust-region-reflective nonlinear least squares
(``scipy.optimize.least_squares(method="trf")``) of the cost

    E = sum_i |x_i,d - x_i,m|^2 + lambda * sum_n (dp_n)^2

over the fit poses, with the DH deviations ``dp`` in mm and degrees (as the dissertation reports
them) and ``lambda = 1`` by default: the regulariser "drives the variation out of robot
parameters and into the coordinate transform" where the data cannot tell them apart.  The
transform is initialised by a rigid (Kabsch) fit of the nominal model's probe positions to the
measurements -- the role of the dissertation's line fits along the robot axes.

Errors are eqs. 2.10-2.12: ``Error(i) = |x_i,d - x_i,m|`` (mm), RMS and peak over a set.

Identifiability: the singular value decomposition of the identification Jacobian (residuals
with respect to all parameters, at the nominal model) gives the parameter combinations that
position measurements cannot see (e.g. the UTR's tube-tilt offset and twist, which do not move
the probe, or a prismatic joint's offset against the measuring-frame translation along the same
axis).  They are reported, and held by the regulariser rather than left to drift; a parameter
involved in one is marked "n/a" in the deviation table, as the dissertation's tables do.
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass, field

import numpy as np

from .chain import DH_PARAMETER_NAMES, DHChain, homogeneous, rotation_to_vector, small_transform
from .pa10 import pa10_chain
from .utr import utr_chain

__all__ = [
    "FAROARM_ACCURACY_MM",
    "UTR_TABLE_DEVIATIONS",
    "CalibrationResult",
    "robot_chain",
    "table_deviations",
    "random_rigid_transform",
    "rigid_fit",
    "simulate_measurements",
    "calibrate",
    "simulate_calibration",
    "read_measurements_csv",
    "write_measurements_csv",
    "calibrate_from_csv",
    "format_error_table",
    "format_deviation_table",
    "parameter_units",
    "rms",
]

#: FaroArm accuracy (section 2): 127 um.  Used as the 3-D RMS of the simulated measurement error.
FAROARM_ACCURACY_MM = 0.127

#: Tables 2-4, 2-5, 2-6: identified UTR deviations per load, as (dtheta [deg], dd [mm], da [mm],
#: dalpha [deg]) rows for joints 1-5, "n/a" entries as 0 and the home-switch offsets merged into
#: dd (prismatic) / dtheta (revolute).
UTR_TABLE_DEVIATIONS = {
    "unloaded": np.array([[0.0, 0.0, 0.0, -0.1248], [-0.1051, 0.0, 0.0, -0.0261], [0.0, 0.0, 0.0735, -0.0054],
                          [-0.0001, 0.0, 0.0, -0.0], [0.0, 0.0, 0.0, 0.0]]),
    "5kg": np.array([[0.0, 0.0, 0.0, -0.1046], [-0.0907, 0.0, 0.0, -0.0430], [0.0, 0.0, 0.0390, -0.0198],
                     [0.0001, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]]),
    "28kg": np.array([[0.0, 0.0, 0.0, -0.0829], [-0.0951, 0.0, 0.0, -0.1234], [0.0002, 0.0, -0.2203, -0.0468],
                      [-0.0006, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]]),
}
_DATASET_NAMES = {"unloaded": "UTR 50 point unloaded", "5kg": "UTR 50 point 5kg load", "28kg": "UTR 50 point 28kg load"}

#: the joints whose DH deviations chapter 2 fits for the UTR: 1-4 (16 deviations + 6 transform = 22)
UTR_DISSERTATION_JOINTS = (1, 2, 3, 4)
#: the payload of each UTR dataset (kg)
UTR_PAYLOAD_KG = {"unloaded": 0.0, "5kg": 5.0, "28kg": 28.0}
UTR_FULL_PAYLOAD_KG = 28.0
#: the FEA's worst-case end-effector deflection (chapter 2: 250 um; 140 um in a typical loading), mm
UTR_DEFLECTION_WORST_MM = 0.25

# relative singular value below which a parameter combination counts as not identifiable
IDENTIFIABILITY_RTOL = 1e-6
_DEG = np.pi / 180.0


def robot_chain(robot: str) -> DHChain:
    """The nominal chain of ``"utr"`` or ``"pa10"`` in its own base frame (no base, no tool)."""
    key = str(robot).lower().replace("-", "")
    if key == "utr":
        return utr_chain()
    if key == "pa10":
        return pa10_chain()
    raise ValueError(f"robot: expected 'utr' or 'pa10', got {robot!r}")


def table_deviations(load: str = "unloaded") -> np.ndarray:
    """Tables 2-4 to 2-6 as DH deviations (5, 4) in rad / mm for ``load`` in unloaded, 5kg, 28kg."""
    if load not in UTR_TABLE_DEVIATIONS:
        raise ValueError(f"load: expected one of {sorted(UTR_TABLE_DEVIATIONS)}, got {load!r}")
    return UTR_TABLE_DEVIATIONS[load] * np.array([_DEG, 1.0, 1.0, _DEG])


def random_rigid_transform(rng, translation_mm: float = 1000.0) -> np.ndarray:
    """A rigid transform with a uniformly random rotation and translation in +-``translation_mm``."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(rng)
    R = Rotation.random(random_state=rng).as_matrix()
    return homogeneous(R, rng.uniform(-translation_mm, translation_mm, 3))


def _positions(chain: DHChain, q, probe_mm, delta_table=None, transform=None) -> np.ndarray:
    c = chain if delta_table is None else chain.perturbed(delta_table)
    p = c.tool_positions(q, probe_mm)
    if transform is not None:
        p = p @ transform[:3, :3].T + transform[:3, 3]
    return p


def simulate_measurements(chain: DHChain, q, true_deviation, measurement_transform, noise_mm: float, rng,
                          probe_mm=None, deflection=None) -> tuple[np.ndarray, np.ndarray]:
    """Probe positions a measuring arm would report for the robot with ``true_deviation``.

    ``deflection(q)`` (optional) gives an effect the rigid DH model does not have, as a
    displacement ``(N, 3)`` of the probe in the robot's base frame (mm), e.g.
    :func:`utr_payload_deflection`.  Returns ``(measured, exact)`` (N, 3) in the measuring frame
    (mm): ``exact`` is noise-free, ``measured`` adds isotropic Gaussian noise whose 3-D RMS is
    ``noise_mm`` (per-axis sigma ``noise_mm / sqrt(3)``).
    """
    rng = np.random.default_rng(rng)
    exact = _positions(chain, q, probe_mm, true_deviation, measurement_transform)
    if deflection is not None:
        exact = exact + deflection(q) @ measurement_transform[:3, :3].T
    noise = rng.normal(scale=float(noise_mm) / np.sqrt(3.0), size=exact.shape)
    return exact + noise, exact


def rigid_fit(points, targets) -> np.ndarray:
    """The rigid transform T (4x4) minimising sum |R p + t - m|^2 over paired ``(n, 3)`` points
    ``p`` and targets ``m`` (Kabsch; a proper rotation, no reflection)."""
    pc, mc = points.mean(axis=0), targets.mean(axis=0)
    H = (points - pc).T @ (targets - mc)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return homogeneous(R, mc - R @ pc)


def _errors(pred, meas) -> np.ndarray:
    return np.linalg.norm(pred - meas, axis=1)


def rms(errors) -> float:
    """Eq. 2.11: sqrt(mean(Error(i)^2)) (mm)."""
    e = np.asarray(errors, dtype=np.float64)
    return float(np.sqrt(np.mean(e**2)))


@dataclass(eq=False)
class CalibrationResult:
    """Outcome of a calibration (all lengths mm, angles rad unless named ``_deg``).

    Attributes
    ----------
    name : str -- dataset label
    chain : DHChain -- the nominal chain (its own base frame)
    q, measured : (N, n), (N, 3) -- joint values and measured probe positions (measuring frame)
    fit_index, validation_index : index arrays into the poses
    probe_mm : (3,) -- probe point in the tool frame
    dh_deviation : (n, 4) -- identified ``(dtheta, dd, da, dalpha)``
    initial_transform, measurement_transform : (4, 4) -- measuring frame <- robot base, before
        (rigid fit of the nominal model) and after calibration
    errors_before, errors_after : (N,) -- eq. 2.10 per pose, nominal model + initial transform
        vs calibrated model
    parameter_names : list of str
    singular_values : ndarray -- of the scaled identification Jacobian (mm per mm / per deg)
    null_combinations : list of str -- parameter combinations the data cannot identify
    identifiable : (6 + 4n,) bool -- parameter not involved in any such combination
    invisible : (6 + 4n,) bool -- parameter with no effect on the measurements at all
    null_vectors : (6 + 4n, k) -- the k combinations, one per column, in the units of
        :func:`parameter_units` (deg for angles, mm for lengths), largest entry 1
    truth : dict or None -- for simulated data: ``dh_deviation``, ``measurement_transform``,
        ``exact`` (noise-free positions), ``errors_exact_after`` (calibrated model vs noise-free
        truth, all poses) and ``workspace_rms_mm`` (the same over 1000 fresh random poses)
    """

    name: str
    chain: DHChain
    q: np.ndarray
    measured: np.ndarray
    fit_index: np.ndarray
    validation_index: np.ndarray
    probe_mm: np.ndarray
    dh_deviation: np.ndarray
    initial_transform: np.ndarray
    measurement_transform: np.ndarray
    errors_before: np.ndarray
    errors_after: np.ndarray
    parameter_names: list
    singular_values: np.ndarray
    null_combinations: list
    identifiable: np.ndarray
    invisible: np.ndarray
    null_vectors: np.ndarray
    regularisation: float
    nfev: int
    truth: dict | None = field(default=None)
    fitted: np.ndarray | None = field(default=None)  # (n, 4) bool: the DH deviations that were fitted

    @property
    def n_parameters(self) -> int:
        """Parameters fitted: the 6 of the measuring-frame transform plus the fitted DH deviations."""
        return 6 + int(self.fitted.sum() if self.fitted is not None else self.dh_deviation.size)

    def summary(self) -> dict:
        """RMS (eq. 2.11) and peak (eq. 2.12) errors in mm, before/after, on the fit, validation and all poses."""
        out = {}
        for label, e in (("before", self.errors_before), ("after", self.errors_after)):
            for part, idx in (("fit", self.fit_index), ("validation", self.validation_index), ("all", slice(None))):
                sel = e[idx]
                out[f"{part}_rms_{label}"] = rms(sel) if sel.size else float("nan")
                out[f"{part}_peak_{label}"] = float(np.max(sel)) if sel.size else float("nan")
        return out

    @property
    def transform_change(self) -> np.ndarray:
        """Change of the measuring-frame transform by the calibration (Table 2-2): rotation
        vector (rad, 3) and translation (mm, 3) of ``initial^-1 . final``."""
        D = np.linalg.inv(self.initial_transform) @ self.measurement_transform
        return np.concatenate([rotation_to_vector(D[:3, :3]), D[:3, 3]])

    def calibrated_chain(self) -> DHChain:
        """The identified chain, with the measuring frame as its world frame."""
        return self.chain.perturbed(self.dh_deviation).replace(base=self.measurement_transform @ self.chain.base)


def _parameter_names(chain: DHChain) -> list[str]:
    names = ["frame rx", "frame ry", "frame rz", "frame tx", "frame ty", "frame tz"]
    for j in chain.joint_names:
        names.extend(f"{j}.{p}" for p in DH_PARAMETER_NAMES)
    return names


def parameter_units(n_joints: int) -> np.ndarray:
    """Radians or mm per reporting unit (deg or mm) of the parameters ``[frame (6), dh (n * 4)]``:
    frame rotation vector (deg) and translation (mm), then (theta deg, d mm, a mm, alpha deg) per joint."""
    frame = np.array([_DEG, _DEG, _DEG, 1.0, 1.0, 1.0])
    dh = np.tile([_DEG, 1.0, 1.0, _DEG], n_joints)
    return np.concatenate([frame, dh])


def _null_space_report(J: np.ndarray, names: list[str]):
    """Singular values, readable null-space combinations, and per parameter: identifiable (in no
    combination) and invisible (a combination by itself: no effect on the measurements)."""
    _, s, Vt = np.linalg.svd(J, full_matrices=True)
    s_full = np.zeros(J.shape[1])
    s_full[: s.size] = s
    null = s_full < IDENTIFIABILITY_RTOL * s_full[0]
    N = Vt[null].T  # (p, k)
    combos: list[str] = []
    identifiable = np.ones(J.shape[1], dtype=bool)
    invisible = np.zeros(J.shape[1], dtype=bool)
    B = np.zeros((J.shape[1], 0))
    if N.shape[1]:
        from scipy.linalg import qr

        # a basis with one "pivot" parameter per combination (coefficient 1, 0 on the other pivots)
        _, _, piv = qr(N.T, pivoting=True)
        piv = np.sort(piv[: N.shape[1]])
        B = N @ np.linalg.inv(N[piv])
        B[np.abs(B) < 1e-6] = 0.0
        identifiable = np.all(B == 0.0, axis=1)
        for k in range(B.shape[1]):
            col = B[:, k] / np.max(np.abs(B[:, k]))
            nz = np.flatnonzero(col)
            if nz.size == 1:
                invisible[nz[0]] = True
                combos.append(f"{names[nz[0]]} alone (does not move the measured point)")
            else:
                combos.append(" ".join(f"{col[j]:+.3g} {names[j]}" for j in nz))
        B = B / np.max(np.abs(B), axis=0)
    return s, combos, identifiable, invisible, B


def calibrate(chain: DHChain, q, measured, *, fit_index=None, validation_index=None, probe_mm=None,
              regularisation: float = 1.0, name: str = "calibration", truth: dict | None = None,
              fit_joints=None) -> CalibrationResult:
    """Identify the measuring-frame transform and the DH deviations from measured probe positions.

    Parameters
    ----------
    chain : DHChain
        Nominal model (its base is the robot base; a base transform in ``chain`` is kept and
        the measuring-frame transform is applied on top).
    q : (N, n)
        Joint values of the poses (mm / rad).
    measured : (N, 3)
        Probe positions reported by the measuring device in its own frame (mm).
    fit_index, validation_index : index arrays, optional
        Poses used for the fit and held out for validation; default: all poses fit.
    probe_mm : (3,), optional
        Probe point in the tool frame (mm); default the tool origin.
    regularisation : float
        Weight lambda of ``sum (dp)^2`` (dp in mm and deg); 0 turns it off.
    name : str
        Label used in reports.
    truth : dict, optional
        For simulated data (see :class:`CalibrationResult`).
    fit_joints : sequence of int, optional
        The joints (1-based) whose four DH deviations are fitted; the others stay nominal.
        Default all: ``6 + 4 n`` parameters.  The dissertation fits the UTR's joints 1-4 with
        the 6 transform parameters: 22 (:data:`UTR_DISSERTATION_JOINTS`).

    Returns
    -------
    CalibrationResult
    """
    from scipy.optimize import least_squares

    q = chain.check_configuration(q)
    q = np.atleast_2d(q)
    meas = np.asarray(measured, dtype=np.float64)
    if meas.shape != (q.shape[0], 3):
        raise ValueError(f"measured: expected shape ({q.shape[0]}, 3) to match q, got {meas.shape}")
    if not np.all(np.isfinite(meas)):
        raise ValueError("measured: contains non-finite values (NaN or Inf)")
    if not (np.isfinite(regularisation) and regularisation >= 0):
        raise ValueError(f"regularisation: expected a non-negative number, got {regularisation}")
    n_poses, n = q.shape[0], chain.n_joints
    fit = np.arange(n_poses) if fit_index is None else np.asarray(fit_index, dtype=int)
    val = np.zeros(0, dtype=int) if validation_index is None else np.asarray(validation_index, dtype=int)
    probe = np.zeros(3) if probe_mm is None else np.asarray(probe_mm, dtype=np.float64)
    joints = list(range(1, n + 1)) if fit_joints is None else sorted({int(j) for j in fit_joints})
    if not joints or joints[0] < 1 or joints[-1] > n:
        raise ValueError(f"fit_joints: expected joint numbers 1 to {n}, got {fit_joints!r}")
    free = np.zeros((n, 4), dtype=bool)
    free[np.asarray(joints) - 1] = True
    free_flat = np.r_[np.ones(6, dtype=bool), free.ravel()]  # transform parameters always fitted
    n_params = 6 + 4 * n
    n_free = int(free_flat.sum())
    if 3 * fit.size < n_free - 6:
        raise ValueError(f"fit poses: {fit.size} poses give {3 * fit.size} equations, need at least {n_params - 6 + 1}")

    # initial measuring-frame transform: rigid fit of the nominal model to the measurements
    nominal = _positions(chain, q, probe)
    T0 = rigid_fit(nominal[fit], meas[fit])
    scale = parameter_units(n)
    sqrt_lam = np.sqrt(regularisation)

    def full(z_free):
        z = np.zeros(n_params)
        z[free_flat] = z_free
        return z

    def model(z, idx):
        x = z * scale
        T = T0 @ small_transform(x[:6])
        return _positions(chain, q[idx], probe, x[6:].reshape(n, 4), T)

    def residuals(z_free):
        r = (model(full(z_free), fit) - meas[fit]).ravel()
        return np.concatenate([r, sqrt_lam * z_free[6:]]) if regularisation > 0 else r

    # identification Jacobian of the data residuals at the nominal model (central differences)
    h = 1e-4
    z0 = np.zeros(n_params)
    J = np.empty((3 * fit.size, n_params))
    for k in range(n_params):  # one column per parameter
        dz = np.zeros(n_params)
        dz[k] = h
        J[:, k] = ((model(z0 + dz, fit) - model(z0 - dz, fit)).ravel()) / (2 * h)
    names = _parameter_names(chain)
    sv, combos, identifiable, invisible, null_vectors = _null_space_report(J, names)

    sol = least_squares(residuals, np.zeros(n_free), method="trf", x_scale=1.0, xtol=1e-12, ftol=1e-12, gtol=1e-12,
                        max_nfev=200)
    x = full(sol.x) * scale
    T = T0 @ small_transform(x[:6])
    dh = x[6:].reshape(n, 4)
    errors_before = _errors(nominal @ T0[:3, :3].T + T0[:3, 3], meas)
    errors_after = _errors(_positions(chain, q, probe, dh, T), meas)
    if truth is not None:
        truth = dict(truth)
        truth["errors_exact_after"] = _errors(_positions(chain, q, probe, dh, T), truth["exact"])
        rng = np.random.default_rng(12345)
        q_test = chain.random_configurations(1000, rng)
        exact = _positions(chain, q_test, probe, truth["dh_deviation"], truth["measurement_transform"])
        deflect = truth.get("deflection")
        if deflect is not None:  # the unmodelled payload deflection, in the measuring frame
            exact = exact + deflect(q_test) @ truth["measurement_transform"][:3, :3].T
        truth["workspace_rms_mm"] = rms(_errors(_positions(chain, q_test, probe, dh, T), exact))
    return CalibrationResult(
        name=name, chain=chain, q=q, measured=meas, fit_index=fit, validation_index=val, probe_mm=probe,
        dh_deviation=dh, initial_transform=T0, measurement_transform=T, errors_before=errors_before,
        errors_after=errors_after, parameter_names=names, singular_values=sv, null_combinations=combos,
        identifiable=identifiable, invisible=invisible, null_vectors=null_vectors, regularisation=float(regularisation), nfev=int(sol.nfev), truth=truth,
        fitted=free,
    )


def utr_payload_deflection(load_kg: float, deflection_mm: float | None = None):
    """The UTR's elastic deflection under a payload, as ``deflection(q) -> (N, 3)`` mm in its base
    frame: the effect the rigid DH model leaves out.

    The payload's weight, hung 75 mm off the vertical stage (the tilt axis's offset, Table 2-3's
    d5), bends the stage's column like a cantilever of length ``L = 500 mm + S4`` (the home
    offset plus the stage's travel): its top moves sideways, towards the payload, by
    ``k (L / L_max)^2`` and, turned by the column's end slope, the payload drops by
    ``0.5 k L / L_max`` (``L_max`` = 1300 mm, the top of the stage).  The scale ``k`` is linear
    in the load and set so that 28 kg (the full payload) deflects by the FEA's worst case,
    250 um, at the top of the stage (chapter 2's FEA: 140 um in a typical loading, 250 um worst);
    ``deflection_mm`` overrides that worst case.  A constant part of it the calibration absorbs
    into the DH parameters (the dissertation notes the loaded arm's longer joint-3 link); the
    part that grows as ``L^2`` it cannot.
    """
    worst = UTR_DEFLECTION_WORST_MM if deflection_mm is None else float(deflection_mm)
    if not (np.isfinite(load_kg) and load_kg >= 0 and np.isfinite(worst) and worst >= 0):
        raise ValueError(f"load_kg, deflection_mm: expected non-negative numbers, got {load_kg!r}, {deflection_mm!r}")
    chain = utr_chain()
    L_max = 500.0 + float(chain.limits[3, 1])
    k = worst * float(load_kg) / UTR_FULL_PAYLOAD_KG
    along = np.array([1.0, 0.5])
    along = k * along / np.linalg.norm(along)  # so |deflection| = k at the top of the stage

    def deflection(q) -> np.ndarray:
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        frames = chain.frames(q)
        offset = frames[:, 5, :3, 3] - frames[:, 4, :3, 3]  # tilt-axis offset, horizontal
        offset[:, 1] = 0.0
        side = offset / np.maximum(np.linalg.norm(offset, axis=1), 1e-12)[:, None]
        s = (500.0 + q[:, 3]) / L_max
        down = np.array([0.0, -1.0, 0.0])  # base y is up
        return along[0] * s[:, None] ** 2 * side + along[1] * s[:, None] * down

    return deflection


MAX_SIMULATED_POSES = 100_000


def simulate_calibration(robot: str = "utr", *, seed: int = 0, load: str = "unloaded", n_poses: int = 50,
                         n_fit: int = 40, noise_mm: float = FAROARM_ACCURACY_MM, dh_deviation=None,
                         random_mm: float = 0.1, random_deg: float = 0.02, probe_mm=None,
                         regularisation: float = 1.0, return_data: bool = False, fit_joints="dissertation",
                         deflection: bool = True):
    """Simulate the dissertation's calibration experiment and fit it.

    The simulated robot deviates from nominal by ``dh_deviation`` (n, 4; rad / mm) if given,
    else -- UTR -- by Table 2-4/2-5/2-6 (``load``) plus seeded uniform deviations of
    +-``random_mm`` (d, a) and +-``random_deg`` (theta, alpha) on every parameter (the tables list
    only what was identified), or -- PA-10 -- by such uniform deviations of +-0.2 mm / +-0.1 deg.
    The measuring frame is a random rigid transform; ``n_poses`` poses are drawn uniformly over
    the joint ranges, ``n_fit`` of them (randomly chosen) fit and the rest validate; the
    measurement noise has 3-D RMS ``noise_mm`` (FaroArm: 0.127 mm).  Deterministic for a seed.

    ``fit_joints``: the joints whose DH deviations are fitted -- ``"dissertation"`` (default):
    the UTR's joints 1-4, 22 parameters with the transform, as chapter 2 fits them (all joints
    of the PA-10); ``None``: every joint (26 for the UTR); or a list of joint numbers.
    ``deflection`` (UTR, default on): the true robot also deflects under the load's payload
    (:func:`utr_payload_deflection`, 0 / 5 / 28 kg), which the rigid model cannot fit, so the
    errors after calibration grow with the load as Table 2-7's do.  This is a simulation of the
    method: the truth is ours (Tables 2-4 to 2-6 plus random deviations, the deflection model),
    not the dissertation's robot.

    Returns a :class:`CalibrationResult` (with ``truth``), or ``(result, q, measured)`` with
    ``return_data``.
    """
    chain = robot_chain(robot)
    key = "pa10" if chain.name == "PA-10" else "utr"
    for label, val in (("n_poses", n_poses), ("n_fit", n_fit)):
        if int(val) != val or val < 1:
            raise ValueError(f"{label}: expected a positive integer, got {val!r}")
    if n_poses > MAX_SIMULATED_POSES:  # the fit's Jacobian is 3 n_poses x 26 doubles, refused before any allocation
        raise ValueError(f"n_poses: expected at most {MAX_SIMULATED_POSES} simulated poses (the experiment has 50), "
                         f"got {n_poses}")
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    if not n_fit <= n_poses:
        raise ValueError(f"n_fit: expected at most n_poses ({n_poses}), got {n_fit}")
    if not (np.isfinite(noise_mm) and noise_mm >= 0):
        raise ValueError(f"noise_mm: expected a non-negative number, got {noise_mm}")
    # one random stream per (seed, robot, load): each dataset is its own experiment
    stream = (0 if key == "utr" else 1, ("unloaded", "5kg", "28kg").index(load) if load in UTR_TABLE_DEVIATIONS else 3)
    rng = np.random.default_rng([int(seed), *stream])
    n = chain.n_joints
    if dh_deviation is None:
        if key == "utr":
            base = table_deviations(load)
        else:
            base = np.zeros((n, 4))
            random_mm, random_deg = max(random_mm, 0.2), max(random_deg, 0.1)
        bound = np.array([random_deg * _DEG, random_mm, random_mm, random_deg * _DEG])
        true_dev = base + rng.uniform(-1.0, 1.0, size=(n, 4)) * bound
    else:
        true_dev = np.asarray(dh_deviation, dtype=np.float64)
        if true_dev.shape != (n, 4) or not np.all(np.isfinite(true_dev)):
            raise ValueError(f"dh_deviation: expected ({n}, 4) finite values, got shape {true_dev.shape}")
    T_meas = random_rigid_transform(rng)
    q = chain.random_configurations(n_poses, rng)
    deflect = None
    if key == "utr" and deflection:
        deflect = utr_payload_deflection(UTR_PAYLOAD_KG.get(load, 0.0))
    measured, exact = simulate_measurements(chain, q, true_dev, T_meas, noise_mm, rng, probe_mm, deflection=deflect)
    if isinstance(fit_joints, str):
        if fit_joints != "dissertation":
            raise ValueError(f"fit_joints: expected 'dissertation', None or joint numbers, got {fit_joints!r}")
        fit_joints = UTR_DISSERTATION_JOINTS if key == "utr" else None
    order = rng.permutation(n_poses)
    name = _DATASET_NAMES.get(load, f"UTR {n_poses} point {load}") if key == "utr" else f"PA-10 {n_poses} point unloaded"
    result = calibrate(chain, q, measured, fit_index=np.sort(order[:n_fit]), validation_index=np.sort(order[n_fit:]),
                       probe_mm=probe_mm, regularisation=regularisation, name=name, fit_joints=fit_joints,
                       truth={"dh_deviation": true_dev, "measurement_transform": T_meas, "exact": exact,
                              "deflection": deflect})
    return (result, q, measured) if return_data else result


# -- CSV of joint values and measured positions ---------------------------------------------------

def _joint_columns(chain: DHChain, angle_unit: str) -> list[str]:
    return [f"{name}_{'mm' if t == 'P' else angle_unit}" for name, t in zip(chain.joint_names, chain.joint_types)]


def write_measurements_csv(path, chain: DHChain, q, measured, angle_unit: str = "deg") -> None:
    """Write joint values and measured positions as CSV (written atomically).

    Columns: one per joint named ``<joint>_<unit>`` (``mm`` for prismatic, ``deg`` or ``rad``
    for revolute joints), then ``x_mm, y_mm, z_mm`` in the measuring frame.
    """
    if angle_unit not in ("deg", "rad"):
        raise ValueError(f"angle_unit: expected 'deg' or 'rad', got {angle_unit!r}")
    q = np.atleast_2d(chain.check_configuration(q))
    meas = np.asarray(measured, dtype=np.float64)
    vals = np.where(chain.revolute & (angle_unit == "deg"), np.rad2deg(q), q)
    from cbct.atomic import atomic_write  # names the file on errors, keeps the usual permissions

    with atomic_write(path, "w") as f:
        w = csv.writer(f)
        w.writerow(_joint_columns(chain, angle_unit) + ["x_mm", "y_mm", "z_mm"])
        for row in np.concatenate([vals, meas], axis=1):
            w.writerow([repr(float(x)) for x in row])


def read_measurements_csv(path, chain: DHChain) -> tuple[np.ndarray, np.ndarray]:
    """Read a measurements CSV (see :func:`write_measurements_csv`) for ``chain``.

    The header must name the robot's joints in order, each with a unit suffix (``_mm`` for
    prismatic; ``_deg`` or ``_rad`` for revolute joints), then ``x_mm, y_mm, z_mm``.  Returns
    ``(q, measured)`` in mm / rad.  Malformed files raise ``ValueError`` naming file, line and column.
    """
    path = os.fspath(path)
    try:  # utf-8-sig: a byte-order mark (spreadsheet exports) is not part of the first column's name
        with open(path, newline="", encoding="utf-8-sig") as f:
            rows = [r for r in csv.reader(f) if r and any(c.strip() for c in r)]
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a UTF-8 text CSV file (byte {exc.start}: {exc.reason})") from None
    except csv.Error as exc:
        raise ValueError(f"{path}: not a CSV file ({exc})") from None
    if not rows:
        raise ValueError(f"{path}: empty file, expected a header line and data rows")
    header = [c.strip().lower() for c in rows[0]]
    n = chain.n_joints
    if len(header) != n + 3:
        raise ValueError(f"{path}: header has {len(header)} columns, expected {n + 3} ({n} joints of {chain.name} then x_mm, y_mm, z_mm)")
    factors = []
    for j, (col, name, t) in enumerate(zip(header[:n], chain.joint_names, chain.joint_types)):
        stem, _, unit = col.rpartition("_")
        allowed = ("mm",) if t == "P" else ("deg", "rad")
        if stem != name.lower() or unit not in allowed:
            raise ValueError(f"{path}: header column {j + 1} is {rows[0][j]!r}, expected {name}_{'|'.join(allowed)}")
        factors.append(_DEG if unit == "deg" else 1.0)
    if header[n:] != ["x_mm", "y_mm", "z_mm"]:
        raise ValueError(f"{path}: last header columns are {rows[0][n:]}, expected x_mm, y_mm, z_mm")
    if len(rows) < 2:
        raise ValueError(f"{path}: no data rows")
    data = np.empty((len(rows) - 1, n + 3))
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != n + 3:
            raise ValueError(f"{path}: line {i} has {len(row)} values, expected {n + 3}")
        for j, cell in enumerate(row):
            try:
                data[i - 2, j] = float(cell)
            except ValueError:
                raise ValueError(f"{path}: line {i}, column {header[j]}: {cell!r} is not a number") from None
            if not np.isfinite(data[i - 2, j]):
                raise ValueError(f"{path}: line {i}, column {header[j]}: non-finite value {cell!r}")
    q = data[:, :n] * np.array(factors)
    return q, data[:, n:]


def calibrate_from_csv(path, robot: str = "utr", *, seed: int = 0, fit_fraction: float = 0.8, probe_mm=None,
                       regularisation: float = 1.0, fit_joints=None) -> CalibrationResult:
    """Calibrate from a user's CSV of joint values and measured positions.

    A seeded random ``fit_fraction`` of the poses (40 of 50 as in the dissertation) is fitted,
    the rest validates; ``fit_joints`` as for :func:`calibrate` (default every joint).
    """
    chain = robot_chain(robot)
    q, meas = read_measurements_csv(path, chain)
    if not 0 < fit_fraction <= 1:
        raise ValueError(f"fit_fraction: expected a number in (0, 1], got {fit_fraction}")
    n_fit = max(1, int(round(fit_fraction * q.shape[0])))
    order = np.random.default_rng(seed).permutation(q.shape[0])
    return calibrate(chain, q, meas, fit_index=np.sort(order[:n_fit]), validation_index=np.sort(order[n_fit:]),
                     probe_mm=probe_mm, regularisation=regularisation, name=os.path.basename(path),
                     fit_joints=fit_joints)


# -- reports ------------------------------------------------------------------------------------

#: Table 2-7 (RMS, peak error of the calibrated model, mm) by dataset name
TABLE_2_7 = {"UTR 50 point unloaded": (0.160, 0.303), "UTR 50 point 5kg load": (0.174, 0.316),
             "UTR 50 point 28kg load": (0.248, 0.507), "PA-10 50 point unloaded": (0.32, 0.66)}


def format_error_table(results) -> str:
    """RMS (eq. 2.11) and peak (eq. 2.12) errors before/after, in mm, with Table 2-7's beside the
    datasets it has (its PA-10 RMS is a mean, as the dissertation gives it)."""
    head = ("Dataset", "Params", "RMS before", "Peak before", "RMS after", "Peak after", "Valid. RMS", "Valid. peak",
            "Table 2-7 RMS", "Table 2-7 peak")
    rows = []
    for r in results:
        s = r.summary()
        theirs = TABLE_2_7.get(r.name)
        rows.append((r.name, str(r.n_parameters), *(f"{s[k]:.3f}" for k in (
            "all_rms_before", "all_peak_before", "all_rms_after", "all_peak_after", "validation_rms_after",
            "validation_peak_after")), *((f"{theirs[0]:.3f}", f"{theirs[1]:.3f}") if theirs else ("", ""))))
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(head)]
    line = lambda cells: "  ".join(c.ljust(widths[0]) if i == 0 else c.rjust(widths[i]) for i, c in enumerate(cells))
    out = ["Error of the calibrated model (mm; all poses, and the validation poses after calibration) -- a simulation "
           "of the method, beside the dissertation's measured Table 2-7", line(head)]
    out.extend(line(row) for row in rows)
    return "\n".join(out)


def format_deviation_table(result: CalibrationResult) -> str:
    """Table 2-4-like text of the identified DH deviations.

    ``n/a``: the parameter does not move the measured point; ``*``: it is part of a combination
    the data cannot identify, so its value is the regulariser's (minimum-norm) choice.
    """
    chain = result.chain
    ident = result.identifiable[6:].reshape(chain.n_joints, 4)
    invisible = result.invisible[6:].reshape(chain.n_joints, 4)
    dev = result.dh_deviation * np.array([1 / _DEG, 1.0, 1.0, 1 / _DEG])
    head = ("", "theta (deg)", "d (mm)", "a (mm)", "alpha (deg)")
    lines = [f"Identified D-H deviations, {result.name}", "".join(h.rjust(13) if i else h.ljust(10) for i, h in enumerate(head))]
    for j, name in enumerate(chain.joint_names):
        cells = ["n/a" if invisible[j, k] else f"{dev[j, k]:.4f}" + ("" if ident[j, k] else "*") for k in range(4)]
        lines.append(f"Joint {j + 1}".ljust(10) + "".join(c.rjust(13) for c in cells) + f"   ({name})")
    ch = result.transform_change
    lines.append("Change of the measuring-frame transform: rotation (deg) "
                 + " ".join(f"{v:.4f}" for v in np.rad2deg(ch[:3])) + ", translation (mm) "
                 + " ".join(f"{v:.4f}" for v in ch[3:]))
    if result.null_combinations:
        lines.append("Not identifiable from position measurements (* above; held at minimum norm by the regulariser):")
        lines.extend(f"  {c}" for c in result.null_combinations)
    return "\n".join(lines)
