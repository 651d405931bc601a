"""Marker-free pose refinement: each view's pose corrected from the object's own projections.

Alternates reconstruction and 2D/3D registration (as Wicklein et al.'s online calibration, which
the dissertation cites for correcting misalignment), coarse to fine:

1. reconstruct with the current poses (FDK, then a few CGLS iterations with the matched
   projector so that the volume agrees with projections truncated by a small detector);
2. for every view at once, a damped Gauss-Newton step on that view's pose parameters that
   lowers ``|| A_v x - p_v ||^2``, the misfit between the measured projection ``p_v`` and the
   reprojection of the reconstruction ``x`` with the matched projector ``A`` (Joseph or
   Siddon, :class:`cbct.Projector`).  The Jacobian comes from forward differences: one
   reprojection of *all* views per parameter (each view's parameter moved at once; the views
   are independent), so a step costs ``n_parameters`` reprojections, one or more to check it per view, and a
   reconstruction and reprojection to check the round.
   A view whose misfit does not fall keeps its pose and gets more damping;
3. the mean correction over the views is taken off every step: a correction common to all
   views (the whole scanner moving) only moves the reconstruction, so the refined poses keep
   the nominal geometry's position and orientation on average (the gauge);
4. the round is kept only if the misfit against the volume reconstructed from the moved poses
   is lower than before (else half the step, else no move), so the cost never rises;
5. repeat; then the same on a finer detector binning and voxel grid.

With ``model="robots"`` step 2 fits the two robots' DH deviations through their forward
kinematics instead (:class:`RobotKinematics`): far fewer parameters, all views coupled.

Parameters per view (any subset, :data:`PARAMETERS`), in the view's current detector frame
(unit ``u``, unit ``v``, normal ``n`` towards the detector):
``detector_u``, ``detector_v``, ``detector_n`` (mm), ``detector_roll`` (rad, right-handed about ``n``),
``detector_tilt_u``, ``detector_tilt_v`` (rad, about ``u`` / ``v``), ``source_u``,
``source_v``, ``source_n`` (mm).  The default fits the four a projection of a compact object
determines best (shifts along u, v, the normal, and the roll of the detector): a source shift
across the ray looks almost exactly like a detector shift (they differ only by the parallax
across the object's depth), the detector's tilts are second-order, and the split of the
magnification between source and detector distance is invisible.  Fitting more parameters
lowers the misfit a little further but moves the poses along those near-degenerate directions:
the refined geometry reproduces the *projections* (the reconstruction improves), not the
robots' true source and detector positions.

Units: mm and rad.  Everything that touches voxels or pixels runs in Warp kernels on ``device``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .geometry import Geometry, VolumeGrid, _check_geometry, _check_grid

__all__ = ["PARAMETERS", "DEFAULT_PARAMETERS", "RefinementResult", "RobotKinematics", "refine_poses",
           "apply_pose_corrections", "pose_differences", "bin_projections", "bin_geometry"]

#: every pose parameter refine_poses can fit, with what a unit of it moves the image of a point
#: at the rim of the object: the finite-difference steps and the step limits are set so that
#: each parameter moves the rim by a fixed fraction of a pixel.  Arguments: the binned pixel
#: pitch ``p``, the rim's radius on the detector ``R`` (mm), the source-detector distance ``D``
#: and the magnification ``M`` (all per view, mm).
PARAMETERS = {
    "detector_u": lambda p, R, D, M: 1.0,
    "detector_v": lambda p, R, D, M: 1.0,
    "detector_n": lambda p, R, D, M: R / D,
    "detector_roll": lambda p, R, D, M: R,
    "detector_tilt_u": lambda p, R, D, M: R * R / D,
    "detector_tilt_v": lambda p, R, D, M: R * R / D,
    "source_u": lambda p, R, D, M: M - 1.0,
    "source_v": lambda p, R, D, M: M - 1.0,
    "source_n": lambda p, R, D, M: R * M / D,
}
#: finite-difference step and largest step per iteration, as rim displacements in pixels
_FD_PIXELS = 0.25
_MAX_STEP_PIXELS = 2.0
DEFAULT_PARAMETERS = ("detector_u", "detector_v", "detector_roll", "detector_n")
#: model="robots": typical DH deviations of an uncalibrated robot (the fit's parameter scales)
_DH_SCALE = {"mm": 0.3, "rad": float(np.deg2rad(0.05))}
#: model="robots": directions of the deviations whose curvature is below this part of the largest are not moved
_ROBOT_SVD_CUT = 1e-2
#: model="robots": initial Levenberg-Marquardt damping, relative to the largest curvature
_ROBOT_DAMPING = 1e-2
#: CGLS iterations after FDK in each intermediate reconstruction (see refine_poses)
DEFAULT_RECONSTRUCTION_ITERATIONS = 5
_ROTATIONS = {"detector_roll": 2, "detector_tilt_u": 0, "detector_tilt_v": 1}


@dataclass(frozen=True, eq=False)
class RefinementResult:
    """Result of :func:`refine_poses`.

    Attributes
    ----------
    geometry : the refined views (full resolution).
    cost : the misfit ``sum_v ||A_v x - p_v||^2 / sum_v ||p_v||^2`` after each iteration (relative,
        at that iteration's level), in order.
    levels : the binning factor of each entry of ``cost``.
    corrections : ``model="poses"``: (n_views, n_parameters) total correction of each parameter
        (mm, rad); ``model="robots"``: (50,) the fitted DH deviations (:class:`RobotKinematics`).
    parameters : the names of the columns (entries) of ``corrections``.
    start_cost : the cost of the poses entering each level, at that level's binning (one entry
        per level); within a level ``cost`` never rises above it or above an earlier round's.
    rejected_rounds : how many rounds kept their poses because the step raised the cost.
    model : ``"poses"`` or ``"robots"``.
    """

    geometry: Geometry
    cost: list = field(default_factory=list)
    levels: list = field(default_factory=list)
    corrections: np.ndarray | None = None
    parameters: tuple = ()
    start_cost: list = field(default_factory=list)
    rejected_rounds: int = 0
    model: str = "poses"


def _rotate(vectors, axes, angles):
    """Rotate ``vectors`` (n, 3) about unit ``axes`` (n, 3) by ``angles`` (n,) (Rodrigues)."""
    c, s = np.cos(angles)[:, None], np.sin(angles)[:, None]
    dot = np.einsum("ni,ni->n", axes, vectors)[:, None]
    return vectors * c + np.cross(axes, vectors) * s + axes * dot * (1 - c)


def apply_pose_corrections(geometry: Geometry, corrections, parameters=DEFAULT_PARAMETERS) -> Geometry:
    """``geometry`` with per-view corrections ``(n_views, len(parameters))`` applied, each in the
    view's own detector frame (see the module docstring): translations first, then the
    detector's rotations about its centre."""
    geometry = _check_geometry(geometry)
    parameters = _check_parameters(parameters)
    delta = np.asarray(corrections, dtype=np.float64).reshape(geometry.n_views, len(parameters))
    uh = geometry.u / np.linalg.norm(geometry.u, axis=1)[:, None]
    vh = geometry.v / np.linalg.norm(geometry.v, axis=1)[:, None]
    nh = geometry.normal
    frame = (uh, vh, nh)
    source, detector, u, v = (np.array(a) for a in (geometry.source, geometry.detector, geometry.u, geometry.v))
    for k, name in enumerate(parameters):
        d = delta[:, k][:, None]
        if name.startswith("source_"):
            source += d * frame["uvn".index(name[-1])]
        elif name in ("detector_u", "detector_v", "detector_n"):
            detector += d * frame["uvn".index(name[-1])]
    for k, name in enumerate(parameters):
        if name in _ROTATIONS:
            axis = frame[_ROTATIONS[name]]
            u = _rotate(u, axis, delta[:, k])
            v = _rotate(v, axis, delta[:, k])
    return Geometry(source, detector, u, v, geometry.shape)


def _check_parameters(parameters) -> tuple:
    if isinstance(parameters, str):
        parameters = (parameters,)
    parameters = tuple(parameters)
    bad = [p for p in parameters if p not in PARAMETERS]
    if bad or not parameters or len(set(parameters)) != len(parameters):
        raise ValueError(f"parameters: expected distinct names from {', '.join(PARAMETERS)}, got {parameters!r}")
    return parameters


def bin_projections(projections, factor: int) -> np.ndarray:
    """Mean over ``factor x factor`` pixel blocks ``(n_views, nv // f, nu // f)`` (trailing rows and
    columns that do not fill a block are dropped, as :func:`bin_geometry` does)."""
    p = np.asarray(projections, dtype=np.float32)
    if factor == 1:
        return p
    n, nv, nu = p.shape
    mv, mu = nv // factor, nu // factor
    return p[:, : mv * factor, : mu * factor].reshape(n, mv, factor, mu, factor).mean(axis=(2, 4))


def bin_geometry(geometry: Geometry, factor: int) -> Geometry:
    """The geometry of :func:`bin_projections`' output: pixels ``factor`` times larger, centred on
    the blocks they average."""
    if factor == 1:
        return geometry
    nv, nu = geometry.shape
    mv, mu = nv // factor, nu // factor
    # centre of the kept pixels (the first mu * factor columns, mv * factor rows)
    shift_i = (mu * factor - 1) / 2.0 - (nu - 1) / 2.0
    shift_j = (mv * factor - 1) / 2.0 - (nv - 1) / 2.0
    detector = geometry.detector + shift_i * geometry.u + shift_j * geometry.v
    return Geometry(geometry.source, detector, factor * geometry.u, factor * geometry.v, (mv, mu))


def _bin_grid(grid: VolumeGrid, factor: int) -> VolumeGrid:
    if factor == 1:
        return grid
    shape = tuple(max(1, n // factor) for n in grid.shape)
    size = tuple(factor * s for s in grid.voxel_size_mm)
    centre = grid.centre_mm
    nz, ny, nx = shape
    origin = tuple(c - (n - 1) / 2.0 * s for c, n, s in zip(centre, (nx, ny, nz), size))
    return VolumeGrid(shape, size, origin)


def _bin_volume(volume, factor: int, shape) -> np.ndarray:
    """Block means of ``volume`` matching :func:`_bin_grid` (trailing voxels dropped)."""
    if factor == 1:
        return volume
    nz, ny, nx = shape
    v = volume[: nz * factor, : ny * factor, : nx * factor]
    return v.reshape(nz, factor, ny, factor, nx, factor).mean(axis=(1, 3, 5)).astype(np.float32)


def _per_view_step(H, g, damping, max_step, gauge, current, parameters, volume, misfit, c0):
    """The free-pose model's step: per-view Levenberg-Marquardt on ``H``, ``g`` (damping grown
    until most views' misfit against ``volume`` falls); views whose misfit does not fall keep
    their pose.  Returns ``(delta, better, damping)``."""
    n_par = H.shape[1]
    diag = np.einsum("vkk->vk", H)
    for _ in range(4):
        A = H + damping[:, None, None] * np.einsum("vk,kl->vkl", diag, np.eye(n_par))
        delta = -np.linalg.solve(A, g[..., None])[..., 0]
        delta = np.clip(delta, -max_step, max_step)  # a trust region per parameter
        if gauge:
            delta -= delta.mean(axis=0)  # the gauge: no correction common to all views
        _, c1 = misfit(apply_pose_corrections(current, delta, parameters), volume)
        better = c1 < c0
        if better.mean() > 0.5:
            break
        damping = damping * 10.0
    delta[~better] = 0.0
    if gauge:
        delta -= delta.mean(axis=0)
    return delta, better, damping


def pose_differences(reference: Geometry, moved: Geometry) -> np.ndarray:
    """``(n_views, 9)``: the first-order pose parameters (:data:`PARAMETERS`, in that order) that
    take ``reference``'s views to ``moved``'s, in ``reference``'s detector frames (mm, rad):
    the shifts of the source and the detector centre along unit ``u``, ``v`` and the normal,
    and the small rotation of the detector's axes about the normal, ``u`` and ``v``."""
    uh = reference.u / np.linalg.norm(reference.u, axis=1)[:, None]
    vh = reference.v / np.linalg.norm(reference.v, axis=1)[:, None]
    nh = reference.normal
    frame = (uh, vh, nh)

    def axes(g):
        a = g.u / np.linalg.norm(g.u, axis=1)[:, None]
        b = g.v / np.linalg.norm(g.v, axis=1)[:, None]
        return np.stack([a, b, np.cross(a, b)], axis=2)  # columns

    R = axes(moved) @ np.swapaxes(axes(reference), 1, 2)
    omega = 0.5 * np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    ds, dd = moved.source - reference.source, moved.detector - reference.detector
    out = np.empty((reference.n_views, len(PARAMETERS)))
    for k, name in enumerate(PARAMETERS):
        if name.startswith("source_"):
            out[:, k] = np.einsum("ni,ni->n", ds, frame["uvn".index(name[-1])])
        elif name in ("detector_u", "detector_v", "detector_n"):
            out[:, k] = np.einsum("ni,ni->n", dd, frame["uvn".index(name[-1])])
        else:
            out[:, k] = np.einsum("ni,ni->n", omega, frame[_ROTATIONS[name]])
    return out


class RobotKinematics:
    """The views of a scan as the two robots' forward kinematics at fixed joint values, with
    DH deviations to fit (``refine_poses(..., model="robots")``).

    The deviations, in this order (:attr:`names`; rad and mm): ``(dtheta, dd, da, dalpha)`` of
    the UTR's joints 1-5 (20; joint 5's dtheta and dalpha turn the tube about the focal spot
    and do not move it, so the images cannot see them and they stay put), of the PA-10's
    joints 1-6 (24), and the PA-10 base's rigid correction ``(rx, ry, rz, tx, ty, tz)`` (6,
    :meth:`robots.DHChain.perturbed`'s ``delta_base``), 50 in all.  The UTR's base is the frame
    of reference.  A rigid motion of the whole scanner only moves the reconstruction (the
    gauge): :func:`refine_poses` keeps its steps free of one (:meth:`gauge`).  The
    source is the UTR's tool point, the detector frame the PA-10's (:mod:`robots.views`), the pixel
    pitch and detector shape ``geometry``'s.

    Parameters
    ----------
    robot_joints : ``(q_utr, q_pa10)``, ``(n_views, 5)`` and ``(n_views, 6)`` joint values (mm, rad)
        that realise ``geometry``'s views on the nominal robots (e.g. from
        :func:`robots.solve_views`, as :func:`robots.errors.robot_derived_poses` reports them in
        ``info["q_utr"]`` / ``info["q_pa10"]``).
    geometry : the nominal views; the nominal robots at ``robot_joints`` must give them (1 um).
    placement : :class:`robots.RoomPlacement` (default :func:`robots.default_placement`).
    """

    def __init__(self, robot_joints, geometry: Geometry, placement=None):
        from robots.views import default_placement

        try:
            q_utr, q_pa10 = robot_joints
        except (TypeError, ValueError):
            raise ValueError("robot_joints: expected a pair (q_utr, q_pa10) of joint arrays") from None
        self.placement = default_placement() if placement is None else placement
        self.utr = self.placement.utr().chain
        self.pa10 = self.placement.pa10().chain
        self.q_utr = np.atleast_2d(self.utr.check_configuration(q_utr, "robot_joints (q_utr)"))
        self.q_pa10 = np.atleast_2d(self.pa10.check_configuration(q_pa10, "robot_joints (q_pa10)"))
        for label, q in (("q_utr", self.q_utr), ("q_pa10", self.q_pa10)):
            if q.shape[0] != geometry.n_views:
                raise ValueError(f"robot_joints ({label}): expected {geometry.n_views} configurations (one per view), "
                                 f"got {q.shape[0]}")
        self.shape = geometry.shape
        self.pitch = geometry.pixel_pitch_mm
        dh = ("dtheta", "dd", "da", "dalpha")
        self.names = tuple([f"utr_joint{j}_{p}" for j in range(1, 6) for p in dh]
                           + [f"pa10_joint{j}_{p}" for j in range(1, 7) for p in dh]
                           + [f"pa10_base_{p}" for p in ("rx", "ry", "rz", "tx", "ty", "tz")])
        # finite-difference steps: 0.1 um, 1e-7 rad (the forward kinematics are smooth, float64)
        self._fd = np.array([1e-4 if _is_length(n) else 1e-7 for n in self.names])
        nominal = self.geometry(np.zeros(self.n_parameters))
        worst = max(float(np.abs(nominal.source - geometry.source).max()),
                    float(np.abs(nominal.detector - geometry.detector).max()),
                    float(np.abs(nominal.u - geometry.u).max()) * max(geometry.nu, 1),
                    float(np.abs(nominal.v - geometry.v).max()) * max(geometry.nv, 1))
        if not worst <= 1e-3:
            raise ValueError(f"robot_joints: the nominal robots at these joint values do not give geometry's views "
                             f"(largest difference {worst:.3g} mm)")

    @property
    def n_parameters(self) -> int:
        return len(self.names)

    def chains(self, theta):
        """The UTR and PA-10 chains with deviations ``theta`` (:attr:`names`)."""
        theta = np.asarray(theta, dtype=np.float64)
        return (self.utr.perturbed(theta[:20].reshape(5, 4)),
                self.pa10.perturbed(theta[20:44].reshape(6, 4), delta_base=theta[44:50]))

    def geometry(self, theta) -> Geometry:
        """The views the robots with deviations ``theta`` realise at the joint values."""
        utr, pa10 = self.chains(theta)
        return Geometry.from_poses(utr.fk(self.q_utr), pa10.fk(self.q_pa10), self.shape, self.pitch)

    @staticmethod
    def gauge(reference: Geometry) -> np.ndarray:
        """``(n_views, 9, 6)``: each view's pose parameters per unit rigid motion of the whole
        scanner (translations along world x, y, z in mm, rotations about them through the
        origin in rad): the motions the images cannot see."""
        h = 1e-6
        G = np.empty((reference.n_views, len(PARAMETERS), 6))
        for k in range(3):
            t = np.zeros(3)
            t[k] = h
            G[:, :, k] = pose_differences(reference, reference.transformed(np.eye(3), t)) / h
            w = np.zeros(3)
            w[k] = h
            c, s = np.cos(h), np.sin(h)
            R = np.eye(3)
            i, j = [(1, 2), (2, 0), (0, 1)][k]
            R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
            G[:, :, 3 + k] = pose_differences(reference, reference.transformed(R, np.zeros(3))) / h
        return G

    def jacobian(self, theta, reference: Geometry | None = None) -> np.ndarray:
        """``(n_views, 9, n_parameters)``: each view's pose parameters (:func:`pose_differences`,
        in the frames of ``reference``, default the views at ``theta``) per unit of each
        deviation, by central differences of the forward kinematics."""
        theta = np.asarray(theta, dtype=np.float64)
        reference = self.geometry(theta) if reference is None else reference
        K = np.empty((reference.n_views, len(PARAMETERS), self.n_parameters))
        for k, h in enumerate(self._fd):  # 50 deviations; each moves every view at once
            e = np.zeros(self.n_parameters)
            e[k] = h
            K[:, :, k] = (pose_differences(reference, self.geometry(theta + e))
                          - pose_differences(reference, self.geometry(theta - e))) / (2 * h)
        return K


def _robot_step(Ht, gt, K, kinematics, current, max_step, mu, gauge: bool) -> np.ndarray:
    """The robots model's Gauss-Newton step on the DH deviations (``Ht``, ``gt``: the normal
    equations by the chain rule), regularised three ways: the deviations are scaled by
    :data:`_DH_SCALE` (an uncalibrated robot's magnitudes); with ``gauge`` the step carries no
    rigid motion of the whole scanner (its view motions, in step limits, are orthogonal to
    :meth:`RobotKinematics.gauge`); and of the rest only the directions whose curvature is at
    least :data:`_ROBOT_SVD_CUT` of the largest are moved (truncated eigen-decomposition: the
    images hardly see the others, and left free they drift by millimetres at no cost in
    misfit), with Levenberg-Marquardt damping ``mu`` (relative to the largest curvature)."""
    cut = _ROBOT_SVD_CUT
    scale = np.array([_DH_SCALE["mm"] if _is_length(n) else _DH_SCALE["rad"] for n in kinematics.names])
    Hs = Ht * scale[:, None] * scale[None, :]
    gs = gt * scale
    basis = np.eye(len(scale))
    if gauge:
        G = kinematics.gauge(current) / max_step[None, :, None]
        C = np.einsum("vkg,vka->ga", G, K / max_step[None, :, None]) * scale[None, :]
        _, sv, vt = np.linalg.svd(C)
        basis = vt[np.count_nonzero(sv > 1e-12 * sv.max()):].T  # the null space of C
    Hr = basis.T @ Hs @ basis
    gr = basis.T @ gs
    lam, vec = np.linalg.eigh(Hr)
    top = float(lam.max()) if lam.size else 0.0
    if not top > 0:
        return np.zeros_like(gt)
    keep = lam >= cut * top
    coeff = -(vec[:, keep].T @ gr) / (lam[keep] + mu * top)
    return scale * (basis @ (vec[:, keep] @ coeff))


def _is_length(name: str) -> bool:
    return name.endswith(("_dd", "_da", "_tx", "_ty", "_tz"))


def refine_poses(projections, geometry: Geometry, grid: VolumeGrid, *, parameters=None,
                 levels=(4, 2, 1), iterations=(6, 4, 3), method: str = "joseph", filter: str = "hann",
                 reference_volume=None, smooth_px: float = 1.0, max_correction_mm: float = 10.0,
                 max_correction_rad: float = 0.05, reconstruction_iterations: int | None = None,
                 model: str = "poses", robot_joints=None, placement=None, device=None,
                 callback=None) -> RefinementResult:
    """Correct each view's pose so that the projections agree with a reconstruction from them.

    Parameters
    ----------
    projections : (n_views, nv, nu) measured line integrals.
    geometry : the poses the views were meant to have (the robots' nominal poses).
    grid : the reconstruction grid (the registration reconstructs on it, binned per level).
    parameters : names from :data:`PARAMETERS` to fit per view (None, the default:
        :data:`DEFAULT_PARAMETERS`, the detector's shifts along u, v and the normal, and its roll).
    levels : detector and voxel binning factors, coarse to fine (each a positive integer).
    iterations : reconstruction + registration rounds at each level (one number or one per level).
    method : the matched projector for the reprojections (``"joseph"`` or ``"siddon"``).
    filter : FDK's ramp window for the intermediate reconstructions (see :func:`cbct.fdk`).
    reference_volume : optional ``grid.shape`` volume (e.g. a prior scan of the object, already
        in the world frame) to register every view against instead of reconstructing: plain
        2D/3D registration, no alternation, and no gauge (the volume fixes the frame).  Binned
        by block means at coarse levels.
    smooth_px : standard deviation (binned pixels) of a Gaussian low-pass applied to the residual
        images before the misfit is taken (0: none).  The reprojection of a voxel volume and the
        measured projections differ most at high frequencies (voxel aliasing of sharp edges);
        that mismatch pulls the fit, so comparing low-passed images helps (measured on the
        study's case 6 at 48^3: 54.4% relative error after refinement without, 51.7% with 1 pixel).
    max_correction_mm, max_correction_rad : bounds on each parameter's total correction per view
        (default 10 mm and 0.05 rad, several times case 6's errors): parameters the images hardly
        see (the magnification of a small object) cannot wander off.
    reconstruction_iterations : CGLS iterations (:func:`cbct.cgls`, with the matched projector)
        started from FDK for every intermediate reconstruction (0: FDK alone; None, the
        default: 5, or 0 with ``reference_volume``, where nothing is reconstructed).  FDK's volume is
        inconsistent with the projections where the object is wider or longer than the
        detector's field of view (at the dissertation's size the Shepp-Logan phantom filling the
        256 mm grid is 236 mm across against a 215 mm field of view, and 230 mm long against
        about 160 mm): the truncation's misfit, not the poses, then drove the fit, and the
        refined error got worse than the unrefined one.  A few least-squares iterations on the
        whole grid make the volume agree with the projections.  Measured on case 6 at 64^3 of
        4 mm with the dissertation's detector binned 8x (126 x 46, 90 views, levels 2, 1 with 3, 2
        rounds; unrefined 28.9% against the gold standard, case 2 6.7%): refined 25.6% with 0
        iterations (the cost check below rejecting most rounds; 43.7% before it), 21.1% with 2,
        18.0% with 5, 16.1% with 10 (33, 52, 81 and 224 s on 2 shared CPU cores), 14.6% with 20
        (``benchmarks/probe_refine_settings.py``; 90 s on 2 unshared cores, 31 s with 5).  Masking instead the
        pixels whose rays cross voxels outside the field of view did not help (21.3% with 5).  At 128^3 of 2 mm
        with the detector binned 4x (253 x 93, 90 views, levels 2, 1 with 3, 1 rounds; the coarse
        level of the full-size run): 38.5% before, 21.2% after with 5 (case 2 11.0%; 694 s).
    model : ``"poses"`` (default): free per-view poses (``parameters``); ``"robots"``: the views
        are the robots' forward kinematics at the joint values ``robot_joints`` and the fit is of
        the robots' 50 DH deviations (:class:`RobotKinematics`), which couples the views: one
        Gauss-Newton step on the deviations by the chain rule from each view's 9-parameter image
        Jacobian (9 reprojections a round), with no rigid motion of the whole scanner (the gauge)
        and only the directions the images see well (:func:`_robot_step`).  ``parameters``,
        ``max_correction_mm`` and ``max_correction_rad`` do not apply (``parameters`` is
        refused).  Measured with DH deviations of an uncalibrated robot's size (+-0.3 mm,
        +-0.05 deg on every parameter, seed 1: mean position errors 0.46 mm source, 1.13 mm
        detector; 0.63 / 0.65 mm after the best rigid motion of the whole scan): at 32^3 voxels
        of 3 mm (a 96 mm phantom), 20 views, 6 rounds, 0.29 / 0.32 mm after that rigid motion
        (raw 0.35 / 0.82 mm: the rigid part, 0.41 mm here, is invisible to the images); at 48^3 of
        2 mm, 30 views, levels 2, 1 with 4, 3 rounds, 0.28 / 0.24 mm (raw 0.42 / 0.74 mm).  Free
        per-view poses on the first made the detector error worse (1.13 -> 1.29 mm).  The 200 um
        target is not met in these measurements, and the images of such an object cannot give
        it (``benchmarks/probe_refine_identifiability.py``): the voxel model's error moves the best
        fit millimetres away (against the exact voxelised phantom, with the weakly seen
        directions allowed to move, poses 2.4 mm from the truth fit better than the truth), so
        those directions are held (the curvature cut); with data consistent with the voxel
        model the fit reaches 0.15 / 0.13 mm.
    robot_joints : ``model="robots"`` only: ``(q_utr, q_pa10)``, each view's joint values
        (``(n_views, 5)`` mm / rad and ``(n_views, 6)`` rad) with which the nominal robots
        realise ``geometry`` (e.g. ``info["q_utr"]``, ``info["q_pa10"]`` of
        :func:`robots.errors.robot_derived_poses`, or :func:`robots.solve_views`' pairs).
    placement : ``model="robots"`` only: the :class:`robots.RoomPlacement` (default
        :func:`robots.default_placement`).
    device : None (CUDA if present, else CPU), ``"cpu"``, ``"cuda"``...
    callback : optional ``callback(level, iteration, cost)`` after each iteration.

    The cost of a set of poses is the misfit of the projections against the reconstruction from
    those poses.  A round's step (chosen against the round's reconstruction, per view) is kept
    only if the cost, reconstructed anew from the moved poses, falls; else half the step is
    tried, and failing that the round keeps its poses and the damping grows.  So within a level
    the recorded cost never rises.

    Returns
    -------
    :class:`RefinementResult` with the refined geometry and the cost per iteration.
    """
    from scipy.ndimage import gaussian_filter

    from .device import resolve_device
    from .fdk import fdk
    from .iterative import cgls
    from .operator import Projector

    geometry = _check_geometry(geometry)
    grid = _check_grid(grid)
    if model not in ("poses", "robots"):
        raise ValueError(f"model: expected 'poses' or 'robots', got {model!r}")
    kinematics = None
    if model == "robots":
        if parameters is not None:
            raise ValueError("parameters: does not apply with model='robots' (the robots' DH deviations are fitted)")
        if robot_joints is None:
            raise ValueError("robot_joints: model='robots' needs the joint values (q_utr, q_pa10) of every view")
        kinematics = RobotKinematics(robot_joints, geometry, placement)
        parameters = tuple(PARAMETERS)  # the images' Jacobian: every pose parameter of each view
    else:
        if robot_joints is not None or placement is not None:
            raise ValueError("robot_joints: applies only with model='robots'")
        parameters = _check_parameters(DEFAULT_PARAMETERS if parameters is None else parameters)
    proj = np.asarray(projections)
    if proj.shape != (geometry.n_views, *geometry.shape):
        raise ValueError(f"projections: expected shape {(geometry.n_views, *geometry.shape)} (n_views, nv, nu), got {proj.shape}")
    if not np.all(np.isfinite(proj)):
        raise ValueError("projections: contain non-finite values")
    levels = tuple(levels)
    if not levels or any(isinstance(f, bool) or not isinstance(f, (int, np.integer)) or f < 1 for f in levels):
        raise ValueError(f"levels: expected positive integer binning factors, got {levels!r}")
    for f in levels:
        if min(geometry.nv, geometry.nu) // f < 4 or min(grid.shape) // f < 4:
            raise ValueError(f"levels: binning by {f} leaves fewer than 4 detector pixels or voxels along an axis "
                             f"(detector {geometry.nv} x {geometry.nu}, grid {grid.shape})")
    if isinstance(iterations, (int, np.integer)):
        iterations = (int(iterations),) * len(levels)
    iterations = tuple(iterations)
    if len(iterations) != len(levels) or any(isinstance(i, bool) or not isinstance(i, (int, np.integer)) or i < 0
                                             for i in iterations):
        raise ValueError(f"iterations: expected one non-negative integer per level ({len(levels)}), got {iterations!r}")
    if isinstance(smooth_px, bool) or not isinstance(smooth_px, (int, float)) or not (np.isfinite(smooth_px) and smooth_px >= 0):
        raise ValueError(f"smooth_px: expected a non-negative number of pixels, got {smooth_px!r}")
    for name, value in (("max_correction_mm", max_correction_mm), ("max_correction_rad", max_correction_rad)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name}: expected a positive number, got {value!r}")
    if method not in ("joseph", "siddon"):
        raise ValueError(f"method: expected 'joseph' or 'siddon', got {method!r}")
    if geometry.n_views < 2:
        raise ValueError("geometry: refinement needs at least 2 views (the mean correction is fixed at zero)")
    if reference_volume is not None:
        reference_volume = np.asarray(reference_volume, dtype=np.float32)
        grid.check_volume(reference_volume, "reference_volume")
    if reconstruction_iterations is None:
        reconstruction_iterations = 0 if reference_volume is not None else DEFAULT_RECONSTRUCTION_ITERATIONS
    if isinstance(reconstruction_iterations, bool) or not isinstance(reconstruction_iterations, (int, np.integer)) \
            or reconstruction_iterations < 0:
        raise ValueError(f"reconstruction_iterations: expected a non-negative integer, got {reconstruction_iterations!r}")
    if reconstruction_iterations and reference_volume is not None:
        raise ValueError("reconstruction_iterations: does not apply with reference_volume (nothing is reconstructed); "
                         "pass 0")
    device = resolve_device(device)
    n_views, n_par = geometry.n_views, len(parameters)
    gauge = reference_volume is None and kinematics is None  # a fixed volume fixes the frame itself
    total = np.zeros((n_views, n_par))
    theta = None if kinematics is None else np.zeros(kinematics.n_parameters)
    mu = _ROBOT_DAMPING  # the robots' Levenberg-Marquardt damping, relative to the largest curvature
    current = geometry if kinematics is None else kinematics.geometry(theta)
    cost_log, level_log, start_log, rejected = [], [], [], 0
    for factor, n_iter in zip(levels, iterations):
        measured = bin_projections(proj, factor)
        sub_grid = _bin_grid(grid, factor)
        binned = bin_geometry(current, factor)
        pitch = float(np.mean(binned.pixel_pitch_mm))
        sdd = float(np.mean(binned.source_to_detector_mm))
        mag = sdd / float(np.mean(binned.source_to_isocentre_mm))
        rim = 0.5 * float(np.min(np.array(sub_grid.voxel_size_mm) * np.array(sub_grid.shape[::-1]))) * mag
        per_unit = np.array([PARAMETERS[p](pitch, rim, sdd, mag) for p in parameters]) / pitch  # pixels per unit
        is_rotation = np.array([p in _ROTATIONS for p in parameters])
        # weakly seen parameters (magnification, tilts of a small object) get no giant steps
        steps = np.minimum(_FD_PIXELS / per_unit, np.where(is_rotation, 5e-3, 1.0))
        max_step = np.minimum(_MAX_STEP_PIXELS / per_unit, np.where(is_rotation, 1e-2, 2.0))
        bound = np.where(is_rotation, max_correction_rad, max_correction_mm)
        damping = np.full(n_views, 1e-3)

        def misfit(g, volume):
            r = Projector(bin_geometry(g, factor), sub_grid, method, device=device)(volume) - measured
            if smooth_px > 0:  # compare low-passed images: voxel aliasing is mostly high-frequency
                r = gaussian_filter(r, (0.0, smooth_px, smooth_px), mode="constant").astype(np.float32)
            return r, np.einsum("vab,vab->v", r, r, dtype=np.float64)

        def reconstruct(g):
            if reference_volume is None:
                binned_g = bin_geometry(g, factor)
                volume = fdk(measured, binned_g, sub_grid, filter=filter, device=device)
                if reconstruction_iterations:
                    volume = cgls(Projector(binned_g, sub_grid, method, device=device), measured,
                                  iterations=int(reconstruction_iterations), x0=volume).volume
                return volume
            return _bin_volume(reference_volume, factor, sub_grid.shape)

        # the cost of a set of poses is the misfit of the projections against the reconstruction
        # *from those poses*: a round is kept only if it lowers that cost (see the docstring)
        volume = reconstruct(current)
        norm = float(np.sum(measured.astype(np.float64) ** 2)) or 1.0
        r0, c0 = misfit(current, volume)
        start_log.append(float(np.sum(c0)) / norm)
        for it in range(n_iter):
            n_pix = r0[0].size
            J = np.empty((n_views, n_par, n_pix), dtype=np.float32)
            for k in range(n_par):  # parameters: few; each moves every view at once
                e = np.zeros((n_views, n_par))
                e[:, k] = steps[k]
                rk, _ = misfit(apply_pose_corrections(current, e, parameters), volume)
                J[:, k] = ((rk - r0) / steps[k]).reshape(n_views, n_pix)
            # per-view normal equations by batched matrix products (float64 for the solve)
            H = np.matmul(J, J.transpose(0, 2, 1)).astype(np.float64)
            g = np.matmul(J, r0.reshape(n_views, n_pix, 1))[..., 0].astype(np.float64)
            del J
            if kinematics is None:
                delta, better, damping = _per_view_step(H, g, damping, max_step, gauge, current, parameters, volume,
                                                        misfit, c0)
                damping = np.where(better, np.maximum(damping / 3.0, 1e-6), damping * 10.0)
                delta = np.clip(total + delta, -bound, bound) - total  # no view moves beyond the bounds

                def candidate(scale):
                    return apply_pose_corrections(current, scale * delta, parameters)
                moved = bool(np.any(delta))
            else:
                # Gauss-Newton on the DH deviations by the chain rule: K (view pose parameters per
                # deviation, from the forward kinematics) carries each view's normal equations
                K = kinematics.jacobian(theta, current)  # (n_views, n_par, n_theta)
                Ht = np.einsum("vka,vkl,vlb->ab", K, H, K)
                gt = np.einsum("vka,vk->a", K, g)
                step = _robot_step(Ht, gt, K, kinematics, current, max_step, mu, gauge=reference_volume is None)
                moves = np.abs(np.einsum("vka,a->vk", K, step)) / max_step  # in step limits per view parameter
                if moves.max() > 1.0:
                    step /= moves.max()  # the trust region: no view moves more than a step limit

                def candidate(scale):
                    return kinematics.geometry(theta + scale * step)
                moved = bool(np.any(step))
            # the round's check: reconstruct from the moved poses and keep them only if the
            # misfit against that reconstruction is lower; else halve the step, then give up
            # the round (poses and cost unchanged, more damping)
            accepted = False
            for scale in (1.0, 0.5) if kinematics is None else (1.0, 0.5, 0.25):
                if not moved:
                    break
                trial = candidate(scale)
                trial_volume = reconstruct(trial)
                r1, c1 = misfit(trial, trial_volume)
                if np.sum(c1) < np.sum(c0):
                    current, volume, r0, c0 = trial, trial_volume, r1, c1
                    if kinematics is None:
                        total += scale * delta
                    else:
                        theta = theta + scale * step
                        mu = max(mu / 3.0, 1e-6)
                    accepted = True
                    break
            if not accepted:
                rejected += 1
                damping *= 10.0
                mu *= 10.0
            cost = float(np.sum(c0)) / norm
            cost_log.append(cost)
            level_log.append(int(factor))
            if callback is not None:
                callback(int(factor), it, cost)
    if kinematics is not None:
        return RefinementResult(current, cost_log, level_log, theta, kinematics.names, start_log, rejected, "robots")
    return RefinementResult(current, cost_log, level_log, total, parameters, start_log, rejected)
