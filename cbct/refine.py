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

__all__ = ["PARAMETERS", "DEFAULT_PARAMETERS", "RefinementResult", "refine_poses", "apply_pose_corrections",
           "bin_projections", "bin_geometry"]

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
    corrections : (n_views, n_parameters) total correction of each parameter (mm, rad).
    parameters : the names of the columns of ``corrections``.
    start_cost : the cost of the poses entering each level, at that level's binning (one entry
        per level); within a level ``cost`` never rises above it or above an earlier round's.
    rejected_rounds : how many rounds kept their poses because the step raised the cost.
    """

    geometry: Geometry
    cost: list = field(default_factory=list)
    levels: list = field(default_factory=list)
    corrections: np.ndarray | None = None
    parameters: tuple = ()
    start_cost: list = field(default_factory=list)
    rejected_rounds: int = 0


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


def refine_poses(projections, geometry: Geometry, grid: VolumeGrid, *, parameters=DEFAULT_PARAMETERS,
                 levels=(4, 2, 1), iterations=(6, 4, 3), method: str = "joseph", filter: str = "hann",
                 reference_volume=None, smooth_px: float = 1.0, max_correction_mm: float = 10.0,
                 max_correction_rad: float = 0.05, reconstruction_iterations: int | None = None, device=None,
                 callback=None) -> RefinementResult:
    """Correct each view's pose so that the projections agree with a reconstruction from them.

    Parameters
    ----------
    projections : (n_views, nv, nu) measured line integrals.
    geometry : the poses the views were meant to have (the robots' nominal poses).
    grid : the reconstruction grid (the registration reconstructs on it, binned per level).
    parameters : names from :data:`PARAMETERS` to fit per view (default
        :data:`DEFAULT_PARAMETERS`: the detector's shifts along u, v and the normal, and its roll).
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
        18.0% with 5, 16.1% with 10 (33, 52, 81 and 224 s on 2 shared CPU cores).  Masking instead the
        pixels whose rays cross voxels outside the field of view did not help (21.3% with 5).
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
    parameters = _check_parameters(parameters)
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
    gauge = reference_volume is None  # a fixed volume fixes the frame itself
    total = np.zeros((n_views, n_par))
    current = geometry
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
            # scale-free damping: Levenberg-Marquardt on the diagonal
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
                damping *= 10.0
            delta[~better] = 0.0
            if gauge:
                delta -= delta.mean(axis=0)
            damping = np.where(better, np.maximum(damping / 3.0, 1e-6), damping * 10.0)
            delta = np.clip(total + delta, -bound, bound) - total  # no view moves beyond the bounds
            # the round's check: reconstruct from the moved poses and keep them only if the
            # misfit against that reconstruction is lower; else halve the step, then give up
            # the round (poses and cost unchanged, more damping)
            accepted = False
            for scale in (1.0, 0.5):
                if not np.any(delta):
                    break
                trial = apply_pose_corrections(current, scale * delta, parameters)
                trial_volume = reconstruct(trial)
                r1, c1 = misfit(trial, trial_volume)
                if np.sum(c1) < np.sum(c0):
                    current, volume, r0, c0 = trial, trial_volume, r1, c1
                    total += scale * delta
                    accepted = True
                    break
            if not accepted:
                rejected += 1
                damping *= 10.0
            cost = float(np.sum(c0)) / norm
            cost_log.append(cost)
            level_log.append(int(factor))
            if callback is not None:
                callback(int(factor), it, cost)
    return RefinementResult(current, cost_log, level_log, total, parameters, start_log, rejected)
