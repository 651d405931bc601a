"""Iterative reconstruction with a matched projector pair: SIRT, CGLS and FISTA-TV.

They solve ``A x ~ b`` with ``A`` a :class:`cbct.Projector` -- ``sirt(A, projections, ...)``;
``A = cbct.Projector(geometry, grid)`` is ``forward_project(., method="siddon")`` (exact
intersection lengths, mm) and its exact transpose :func:`cbct.backproject`, for any per-view
poses, ``method="joseph"`` the trilinear pair.  ``sirt(projections, geometry, grid,
projector=...)`` builds that operator for you.

Return convention (as every reconstruction call of the package): the result in memory, here
``IterativeResult(volume, residual_norms)``, which unpacks as ``volume, residuals = sirt(...)``.

They are what FDK cannot be: usable on few, unevenly spread or truncated-arc views, as a robotic C-arm
that dodges the table often gets them.

* :func:`sirt` -- Simultaneous Iterative Reconstruction Technique in the form ASTRA, TIGRE and
  tomosipo use: ``x <- x + lambda C A^T R (b - A x)`` with ``R = 1 / (A 1)`` (inverse ray
  lengths) and ``C = 1 / (A^T 1)`` (inverse voxel sensitivities); optional box constraints
  (e.g. non-negative attenuation) applied after every update.  For ``0 < lambda < 2`` it
  converges to a minimiser of the ``R``-weighted residual ``||b - A x||_R``.  With
  ``subsets=`` it updates once per ordered subset of the views (OS-SIRT, block-iterative with
  one diagonal weight for all blocks, so it still converges).
* :func:`fista_tv` -- total-variation regularised least squares,
  ``min 0.5 ||A x - b||^2 + w TV(x)`` with optional box constraints, by Beck and Teboulle's
  FISTA (*SIAM J. Imaging Sci.* 2, 2009) with the TV step solved by their FGP on the dual
  (*IEEE Trans. Image Process.* 18, 2009), warm-started: the sparse-view workhorse (TIGRE's
  FISTA and ASD-POCS do the same job).  :func:`tv_denoise` is that TV step on its own.
* :func:`cgls` -- conjugate gradients on the normal equations ``A^T A x = A^T b`` (Hestenes and
  Stiefel's CGLS, as in Bjorck's *Numerical Methods for Least Squares Problems*, alg. 7.4.1):
  from ``x0 = 0`` its iterates are the least-squares solutions on growing Krylov spaces, so the
  iteration count is the regularisation parameter; it converges to the minimum-norm
  least-squares solution.

Everything stays on ``device``: the projectors take and return ``wp.array``\\ s, and the vector
algebra runs as small Warp kernels (:mod:`kernels.iterative`) with dot products accumulated in
float64.  Units: the volume in the projections' units per mm (line integrals of 1/mm give 1/mm).
"""

from __future__ import annotations

import numbers
from typing import Callable, NamedTuple, Optional

import numpy as np

from .device import init_warp, resolve_device, to_host
from .geometry import VolumeGrid
from .operator import MATCHED_METHODS, Projector
from .projectors import _check_geometry, _check_grid, _device_float32, _is_warp_array, _ray_sampling

__all__ = ["sirt", "cgls", "fista_tv", "tv_denoise", "IterativeResult", "PROJECTORS"]

#: The matched pairs the solvers take: exact intersection lengths of the voxel-constant volume, or
#: the trilinear interpolant sampled on planes of each ray's dominant axis (cbct.forward_project)
PROJECTORS = MATCHED_METHODS

# threads of the float64 dot product (its partial sums are added on the host)
_DOT_THREADS = 1 << 14

Callback = Optional[Callable[[int, np.ndarray, float], None]]


class IterativeResult(NamedTuple):
    """What :func:`sirt` and :func:`cgls` return (unpacks as ``volume, residual_norms``)."""

    #: (nz, ny, nx) float32, numpy (or ``wp.array`` with ``return_device=True``)
    volume: object
    #: ``||b - A x_k||_2`` for ``k = 0 .. iterations`` (projection units x mm); ``x_0`` is the start
    residual_norms: np.ndarray


class _Algebra:
    """The flat-array operations of both methods on one Warp device."""

    def __init__(self, device: str):
        self.wp = init_warp()
        from kernels import iterative

        self.K = iterative
        self.device = device
        self.wp.load_module(iterative, device=device)
        self.partials = self.wp.zeros(_DOT_THREADS, dtype=self.wp.float64, device=device)

    def launch(self, kernel, n: int, *inputs):
        self.wp.launch(kernel, dim=n, inputs=list(inputs), device=self.device)

    def dot(self, a, b) -> float:
        n = a.shape[0]
        self.launch(self.K.dot_partials, _DOT_THREADS, a, b, n, self.partials)
        return float(self.partials.numpy().sum())


def _check_inputs(projections, geometry, grid, iterations, device, callback):
    geometry = _check_geometry(geometry)
    grid = _check_grid(grid)
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 0:
        raise ValueError(f"iterations: expected a non-negative integer, got {iterations!r}")
    if callback is not None and not callable(callback):
        raise ValueError(f"callback: expected a callable callback(k, volume, residual_norm) or None, got {callback!r}")
    device = resolve_device(device)
    shape = (geometry.n_views, *geometry.shape)
    b = _device_float32("projections", projections, shape, "(n_views, nv, nu) matching the geometry", device)
    return geometry, grid, int(iterations), device, b


def _start(x0, grid: VolumeGrid, device: str):
    wp = init_warp()
    if x0 is None:
        return wp.zeros(grid.shape, dtype=wp.float32, device=device)
    x = _device_float32("x0", x0, grid.shape, "(nz, ny, nx) matching the grid", device)
    return wp.clone(x)  # never update the caller's array in place


def _number(name: str, value, expected: str) -> float:
    """A real number (Python or numpy; not a bool or text) as float, else a ``ValueError``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name}: expected {expected}, got {value!r}")
    return float(value)


def _bound(name: str, value, default: float) -> float:
    """``lower`` / ``upper``: None (``default``, an infinity) or a number within float32's range
    (the volume is float32); ``-inf`` for ``lower`` and ``+inf`` for ``upper`` mean no bound."""
    if value is None:
        return default
    x = _number(name, value, "a number or None")
    if np.isnan(x):
        raise ValueError(f"{name}: expected a number or None, got NaN")
    if x != default and abs(x) > float(np.finfo(np.float32).max):
        raise ValueError(f"{name}: expected a number within float32's range (|x| <= 3.4e38) or None, got {value!r}")
    return x


def _box(lower, upper) -> tuple[float, float]:
    """``lower`` / ``upper`` (:func:`_bound`) as the float32-range limits the kernels clip to."""
    lo, hi = _bound("lower", lower, -np.inf), _bound("upper", upper, np.inf)
    if lo > hi:
        raise ValueError(f"lower, upper: expected lower <= upper, got {lo} > {hi}")
    f32 = np.finfo(np.float32)
    return float(max(lo, -f32.max)), float(min(hi, f32.max))


def _check_finite(alg, name: str, given, flat) -> None:
    """A ``wp.array`` input (``given``; numpy input is checked on the host) must hold finite
    values: the float64 sum of squares of ``flat``, its device copy, is finite exactly when
    every float32 value is."""
    if _is_warp_array(given) and not np.isfinite(alg.dot(flat, flat)):
        raise ValueError(f"{name}: contains non-finite values (NaN or Inf)")


def _snapshot(x, device: str) -> np.ndarray:
    """The volume for a callback: its own numpy copy (on the CPU ``numpy()`` is a view of the
    array the next iterations overwrite)."""
    return x.numpy().copy() if device == "cpu" else x.numpy()


def _check_projector(projector, n_steps, grid: VolumeGrid) -> tuple[str, int | None]:
    if projector not in PROJECTORS:
        raise ValueError(f"projector: expected one of {', '.join(repr(p) for p in PROJECTORS)}, got {projector!r}")
    if projector == "siddon":
        if n_steps is not None:
            raise ValueError("n_steps: only meaningful with projector='joseph'")
        return projector, None
    return projector, _ray_sampling("joseph", n_steps, None, grid)[0]


def _operands(A, projections, grid, projector, n_steps, device):
    """The two call forms as one: ``(A, projections)`` with ``A`` a :class:`cbct.Projector` (which
    fixes geometry, grid, method, ``n_steps`` and device), or ``(projections, geometry, grid)``.
    Returns ``(projections, geometry, grid, projector, n_steps, device, operator or None)``."""
    if isinstance(A, Projector):
        for name, value in (("grid", grid), ("projector", projector), ("n_steps", n_steps), ("device", device)):
            if value is not None:
                raise ValueError(f"{name}: not with a cbct.Projector, which fixes the geometry, grid, method, "
                                 "n_steps and device")
        return projections, A.geometry, A.grid, A.method, A.n_steps, A.device, A
    if grid is None:
        raise ValueError("grid: expected a cbct.VolumeGrid with (projections, geometry, grid), or call with a "
                         "cbct.Projector: (A, projections)")
    return A, projections, grid, "siddon" if projector is None else projector, n_steps, device, None


def _setup(projections, b, x0, geometry, grid, device, projector="siddon", n_steps=None, operator=None):
    """The vector algebra, the start ``x`` (checked finite, like ``b``), the operators ``A``
    (forward projection by ``projector``) and ``A^T`` (its matched backprojection) on
    ``device``, both taking and returning ``wp.array`` objects, and the :class:`Projector`."""
    alg = _Algebra(device)
    x = _start(x0, grid, device)
    _check_finite(alg, "projections", projections, b.flatten())
    _check_finite(alg, "x0", x0, x.flatten())
    pair = operator if operator is not None else Projector(geometry, grid, method=projector, n_steps=n_steps,
                                                           device=device)

    def A(vol):
        return pair(vol, return_device=True)

    def At(proj):
        return pair.adjoint(proj, return_device=True)

    return alg, x, A, At, pair


def _finish(x, residual_norms, return_device: bool) -> IterativeResult:
    return IterativeResult(x if return_device else to_host(x), np.asarray(residual_norms, dtype=np.float64))


# the solvers' keyword lists are written out in each (not **kwargs) so that help() and editors
# show them; the shared handling is _operands / _check_inputs / _setup
def sirt(
    A,
    projections,
    grid: VolumeGrid | None = None,
    *,
    iterations: int = 100,
    relaxation: float = 1.0,
    subsets: int = 1,
    x0=None,
    lower: float | None = None,
    upper: float | None = None,
    projector: str | None = None,
    n_steps: int | None = None,
    device=None,
    callback: Callback = None,
    progress=None,
    return_device: bool = False,
) -> IterativeResult:
    """SIRT reconstruction: ``x <- clip(x + relaxation * C A^T R (b - A x), lower, upper)``.

    Two call forms: ``sirt(A, projections, ...)`` with ``A`` a :class:`cbct.Projector` (its
    geometry, grid, method, ``n_steps`` and device; ``projector``, ``n_steps`` and ``device`` are
    then refused), or the convenience ``sirt(projections, geometry, grid, ...)``, which builds
    ``Projector(geometry, grid, method=projector, n_steps=n_steps, device=device)``.

    Parameters
    ----------
    A : cbct.Projector (or, in the convenience form, the projections)
        The matched pair ``A``, ``A^T``.
    projections : array (n_views, nv, nu) (or, in the convenience form, the geometry)
        Line integrals ``b`` (e.g. of attenuation in 1/mm, so unitless), numpy (integers or
        floats within float32's range) or float32 ``wp.array``; NaN or Inf is a ``ValueError``
        (for a ``wp.array`` too).
    grid : VolumeGrid, only in the convenience form
        The volume's voxels; the geometry holds the per-view poses (mm), as for
        :func:`cbct.forward_project`.
    iterations : int
        Number of updates (0 returns ``x0``).
    relaxation : float
        ``lambda`` in ``(0, 2)``; 1 is the classical SIRT.
    subsets : int
        Ordered subsets (OS-SIRT, TIGRE's OS-SART, RTK's SART with several projections per
        subset): every iteration updates the volume once per subset of the views,
        ``x <- clip(x + lambda C A_s^T R (b_s - A_s x))``.  View ``k`` is in subset
        ``k mod subsets`` (interleaved, so each subset spans the whole arc), the subsets in
        order.  ``C = 1 / max_s (A_s^T 1)``, the sensitivity to the subset that sees a voxel
        most, is common to all subsets, so the cycle converges on consistent data for any
        ``0 < lambda < 2`` (with each subset's own ``1 / (A_s^T 1)``, as TIGRE's OS-SART, it
        can diverge where a subset barely sees a voxel).  1 (default) is SIRT (``C`` then is
        SIRT's); ``n_views`` updates once per view.  More subsets reach a given error in fewer
        iterations; on inconsistent (noisy) data the iterates end in a cycle near a solution,
        which a relaxation below 1 narrows.  With more than one subset an iteration costs one
        more forward projection (for the residual norm).
    x0 : array (nz, ny, nx), optional
        Start (default zeros); not modified.
    lower, upper : float, optional
        Box constraints applied after every update (e.g. ``lower=0`` for attenuation, 1/mm);
        ``x0`` is clipped to them first.  Numbers within float32's range, or None (``-inf`` /
        ``+inf`` also mean no bound).
    projector : ``"siddon"`` or ``"joseph"``
        The matched pair ``A``, ``A^T``: ``forward_project(method=projector)`` and
        ``backproject(method=projector)``.  ``"siddon"`` models the volume as voxel-constant
        (exact intersection lengths); ``"joseph"`` as the trilinear interpolant of the voxels,
        sampled on ``n_steps`` planes per axis (smoother, fewer blocky artefacts on few views).
    n_steps : int, optional
        ``"joseph"``'s planes per axis (default ``2 * max(grid.shape)``).
    device : None, ``"cpu"``, ``"cuda"`` or ``"cuda:N"``
        Where everything runs (None: CUDA if present, else CPU).
    callback : callable ``callback(k, volume, residual_norm)``, optional
        Called after update ``k`` (1-based) with the volume as a numpy array (a device-to-host
        copy on CUDA: leave it out for speed) and its residual ``||b - A x_k||``.
    progress : callable ``progress(done, total)``, optional
        Called after every iteration with the iterations done and asked for (no volume copy).
    return_device : bool
        Return the volume as a ``wp.array`` on ``device``.

    Returns
    -------
    IterativeResult ``(volume, residual_norms)``: the volume (nz, ny, nx) in the projections'
    units per mm, and ``||b - A x_k||_2`` for ``k = 0 .. iterations``.
    """
    projections, geometry, grid, projector, n_steps, device, operator = _operands(A, projections, grid, projector,
                                                                                  n_steps, device)
    geometry, grid, iterations, device, b = _check_inputs(projections, geometry, grid, iterations, device, callback)
    relaxation = _number("relaxation", relaxation, "a number in (0, 2)")
    if not 0 < relaxation < 2:
        raise ValueError(f"relaxation: expected a number in (0, 2), got {relaxation!r}")
    lo32, hi32 = _box(lower, upper)
    projector, n_steps = _check_projector(projector, n_steps, grid)
    if isinstance(subsets, (bool, np.bool_)) or not isinstance(subsets, (int, np.integer)) or not (
            1 <= subsets <= geometry.n_views):
        raise ValueError(f"subsets: expected an integer from 1 to the number of views ({geometry.n_views}), "
                         f"got {subsets!r}")
    subsets = int(subsets)
    wp = init_warp()
    if subsets > 1:
        # the views reordered subset by subset, so every subset is a contiguous block of the
        # stack (A and the residual norm do not depend on the order of the views)
        order = np.concatenate([np.arange(s, geometry.n_views, subsets) for s in range(subsets)])
        geometry = geometry[order]
        b = wp.array(b.numpy()[order], dtype=wp.float32, device=device)
    if operator is not None and subsets > 1:
        operator = operator[order]
    alg, x, A, At, pair = _setup(projections, b, x0, geometry, grid, device, projector, n_steps, operator)
    xf, bf = x.flatten(), b.flatten()
    n_vox, n_pix = xf.shape[0], bf.shape[0]
    if lower is not None or upper is not None:
        alg.launch(alg.K.clip, n_vox, lo32, hi32, xf)

    # R = 1 / (A 1): inverse ray lengths through the volume; C = 1 / max_s (A_s^T 1): inverse
    # voxel sensitivities, to the views of the subset that sees the voxel most.  One C for all
    # subsets, so every subset's update is non-expansive in the same norm and their cycle
    # converges for 0 < lambda < 2; each subset's own 1 / (A_s^T 1) (TIGRE's OS-SART) can
    # diverge where a voxel is barely seen by one subset.  A ray (or voxel) shorter than 1e-6 of
    # a voxel's size counts as missing it.
    tiny = 1e-6 * float(min(grid.voxel_size_mm))
    row = A(wp.full(grid.shape, 1.0, dtype=wp.float32, device=device)).flatten()
    alg.launch(alg.K.safe_reciprocal, n_pix, tiny, row)
    per_view = n_pix // geometry.n_views
    edges = np.cumsum([0] + [len(range(s, geometry.n_views, subsets)) for s in range(subsets)]).tolist()
    blocks = []  # (first pixel, last pixel + 1, A_s, A_s^T) per subset
    col = wp.zeros(n_vox, dtype=wp.float32, device=device)
    for first, last in zip(edges[:-1], edges[1:]):
        if subsets == 1:
            A_s, At_s = A, At
        else:
            part = pair[first:last]
            A_s, At_s = (lambda v, part=part: part(v, return_device=True)), (
                lambda y, part=part: part.adjoint(y, return_device=True))
        seen = At_s(wp.full((last - first, *geometry.shape), 1.0, dtype=wp.float32, device=device)).flatten()
        alg.launch(alg.K.maximum, n_vox, seen, col)
        blocks.append((first * per_view, last * per_view, A_s, At_s))
    alg.launch(alg.K.safe_reciprocal, n_vox, tiny * tiny, col)

    def residual():
        r = A(x).flatten()
        alg.launch(alg.K.residual, n_pix, bf, r, r)  # r = b - A x
        return r, np.sqrt(max(alg.dot(r, r), 0.0))

    r, norm = residual()
    norms = [norm]
    for k in range(1, iterations + 1):
        for s, (p, q, A_s, At_s) in enumerate(blocks):
            if s == 0:
                r_s = r[p:q]  # the whole residual at this x was just computed
            else:
                r_s = A_s(x).flatten()
                alg.launch(alg.K.residual, q - p, bf[p:q], r_s, r_s)
            alg.launch(alg.K.multiply, q - p, row[p:q], r_s)
            g = At_s(r_s.reshape(((q - p) // per_view, *geometry.shape))).flatten()
            alg.launch(alg.K.weighted_update, n_vox, relaxation, col, g, lo32, hi32, xf)
        r, norm = residual()
        norms.append(norm)
        if callback is not None:
            callback(k, _snapshot(x, device), norm)
        if progress is not None:
            progress(k, iterations)
    return _finish(x, norms, return_device)


def cgls(
    A,
    projections,
    grid: VolumeGrid | None = None,
    *,
    iterations: int = 20,
    x0=None,
    tolerance: float = 0.0,
    projector: str | None = None,
    n_steps: int | None = None,
    device=None,
    callback: Callback = None,
    progress=None,
    return_device: bool = False,
) -> IterativeResult:
    """CGLS: conjugate gradients on ``A^T A x = A^T b`` (least squares, no constraints).

    Parameters
    ----------
    A, projections, grid
        ``(A, projections)`` with ``A`` a :class:`cbct.Projector`, or ``(projections, geometry,
        grid)``, as for :func:`sirt`.
    iterations : int
        Maximum number of iterations (early stopping is CGLS's regulariser: on noisy data the
        error falls, then rises again).
    x0 : array (nz, ny, nx), optional
        Start (default zeros: the iterates then tend to the minimum-norm solution); not modified.
    tolerance : float
        Stop early when ``||A^T (b - A x)|| <= tolerance * ||A^T b||`` (0: run every iteration).
    projector, n_steps
        The matched pair, as for :func:`sirt`.
    device, callback, progress, return_device
        As for :func:`sirt` (``callback(k, volume, residual_norm)`` after iteration ``k`` with
        ``||b - A x_k||``).

    Returns
    -------
    IterativeResult ``(volume, residual_norms)``; ``residual_norms`` has one entry per iteration
    run plus the start's.
    """
    projections, geometry, grid, projector, n_steps, device, operator = _operands(A, projections, grid, projector,
                                                                                  n_steps, device)
    geometry, grid, iterations, device, b = _check_inputs(projections, geometry, grid, iterations, device, callback)
    tolerance = _number("tolerance", tolerance, "a non-negative number")
    if not (np.isfinite(tolerance) and tolerance >= 0):
        raise ValueError(f"tolerance: expected a non-negative number, got {tolerance!r}")
    projector, n_steps = _check_projector(projector, n_steps, grid)
    wp = init_warp()
    alg, x, A, At, _ = _setup(projections, b, x0, geometry, grid, device, projector, n_steps, operator)
    xf, bf = x.flatten(), b.flatten()
    n_vox, n_pix = xf.shape[0], bf.shape[0]

    r = A(x).flatten()
    alg.launch(alg.K.residual, n_pix, bf, r, r)  # r = b - A x0
    s = At(r.reshape(b.shape)).flatten()  # s = A^T r
    p = wp.clone(s)
    gamma = alg.dot(s, s)
    if x0 is None:
        stop = tolerance**2 * gamma  # s = A^T b
    else:
        atb = At(b).flatten()
        stop = tolerance**2 * alg.dot(atb, atb)
    norms = [np.sqrt(max(alg.dot(r, r), 0.0))]
    for k in range(1, iterations + 1):
        if gamma <= stop or gamma == 0.0:
            break
        q = A(p.reshape(x.shape)).flatten()
        qq = alg.dot(q, q)
        if qq <= 0.0:  # p lies in the null space (no ray sees it): nothing left to fit
            break
        alpha = gamma / qq
        alg.launch(alg.K.axpy, n_vox, alpha, p, xf)
        alg.launch(alg.K.axpy, n_pix, -alpha, q, r)
        s = At(r.reshape(b.shape)).flatten()
        gamma_new = alg.dot(s, s)
        alg.launch(alg.K.xpby, n_vox, s, gamma_new / gamma, p)
        gamma = gamma_new
        norms.append(np.sqrt(max(alg.dot(r, r), 0.0)))
        if callback is not None:
            callback(k, _snapshot(x, device), norms[-1])
        if progress is not None:
            progress(k, iterations)
    return _finish(x, norms, return_device)


# -- total variation --------------------------------------------------------------------------------
class _TVProx:
    """``argmin_x 0.5 ||x - z||^2 + weight TV(x)`` over the box, by FGP on the dual field, which
    is kept between calls (a warm start: FISTA's successive points are close)."""

    def __init__(self, alg: _Algebra, grid: VolumeGrid, lower: float, upper: float):
        wp = alg.wp
        self.alg, self.grid, self.lower, self.upper = alg, grid, lower, upper
        h = np.asarray(grid.voxel_size_mm, dtype=np.float64)
        self.inv_h = wp.vec3(*(1.0 / h).astype(np.float32))
        # ||grad||^2 <= 4 sum 1/h^2 (each difference of two voxels, three axes)
        self.lipschitz = float(4.0 * np.sum(1.0 / h**2))
        self.q = wp.zeros(grid.shape, dtype=wp.vec3, device=alg.device)
        self.r = wp.zeros(grid.shape, dtype=wp.vec3, device=alg.device)

    def __call__(self, z, weight: float, iterations: int, out) -> None:
        """``out`` (nz, ny, nx) <- the TV step of ``z`` with ``weight`` (volume units x mm)."""
        wp, K, device, shape = self.alg.wp, self.alg.K, self.alg.device, self.grid.shape
        if weight <= 0.0:
            wp.launch(K.tv_primal, dim=shape, inputs=[z, self.q, 0.0, self.inv_h, self.lower, self.upper, out],
                      device=device)
            return
        wp.copy(self.r, self.q)
        step = 1.0 / (weight * self.lipschitz)
        t = 1.0
        for _ in range(iterations):
            wp.launch(K.tv_primal, dim=shape, inputs=[z, self.r, weight, self.inv_h, self.lower, self.upper, out],
                      device=device)
            t_next = (1.0 + np.sqrt(1.0 + 4.0 * t * t)) / 2.0
            wp.launch(K.tv_dual, dim=shape, inputs=[out, step, self.inv_h, (t - 1.0) / t_next, self.q, self.r],
                      device=device)
            t = t_next
        wp.launch(K.tv_primal, dim=shape, inputs=[z, self.q, weight, self.inv_h, self.lower, self.upper, out],
                  device=device)


def _count(name: str, value, minimum: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return int(value)


def _weight(value) -> float:
    w = _number("tv_weight", value, "a non-negative number")
    if not (np.isfinite(w) and w >= 0):
        raise ValueError(f"tv_weight: expected a non-negative number, got {value!r}")
    return w


def tv_denoise(volume, tv_weight: float, *, grid: VolumeGrid | None = None, iterations: int = 100,
               lower: float | None = None, upper: float | None = None, device=None, return_device: bool = False):
    """Total-variation denoising: ``argmin_x 0.5 ||x - volume||^2 + tv_weight TV(x)``,
    ``lower <= x <= upper``.

    ``TV(x)`` is the isotropic total variation, the sum over voxels of the length of the
    forward-difference gradient per mm (zero across the volume's far faces).  Solved by Beck and
    Teboulle's fast gradient projection on the dual (FGP), ``iterations`` steps from a zero dual.

    Parameters
    ----------
    volume : array (nz, ny, nx)
        numpy or float32 ``wp.array``.
    tv_weight : float
        ``w >= 0``, in volume units x mm (``TV`` is in volume units per mm, the objective in
        squared volume units); 0 returns the volume clipped to the box.
    grid : VolumeGrid, optional
        For the voxel sizes (the gradient is per mm); default 1 mm cubes.
    iterations : int
        FGP steps (the dual objective's error falls as 1/k^2).
    lower, upper : float, optional
        Box constraints (e.g. ``lower=0``).
    device, return_device
        As for :func:`sirt`.

    Returns
    -------
    ndarray (nz, ny, nx) float32 (or ``wp.array`` with ``return_device=True``), in the volume's
    units.
    """
    wp = init_warp()
    device = resolve_device(device)
    shape = tuple(volume.shape) if hasattr(volume, "shape") else np.shape(volume)
    if len(shape) != 3:
        raise ValueError(f"volume: expected a 3-D array (nz, ny, nx), got shape {tuple(shape)}")
    grid = VolumeGrid(shape) if grid is None else _check_grid(grid)
    z = _device_float32("volume", volume, grid.shape, "(nz, ny, nx) matching the grid", device)
    weight, iterations = _weight(tv_weight), _count("iterations", iterations, 0)
    lo, hi = _box(lower, upper)
    alg = _Algebra(device)
    _check_finite(alg, "volume", volume, z.flatten())
    out = wp.empty(grid.shape, dtype=wp.float32, device=device)
    _TVProx(alg, grid, lo, hi)(z, weight, iterations, out)
    return out if return_device else to_host(out)


def _norm_bound(alg: _Algebra, A, At, grid: VolumeGrid, rounds: int = 3) -> float:
    """An upper bound on ``||A||^2 = rho(A^T A)`` (the Lipschitz constant of the data term's
    gradient): ``max_j (M v)_j / v_j`` for ``M = A^T A`` and any ``v > 0`` on the voxels some ray
    sees (Collatz-Wielandt; ``M`` is non-negative), over a few power steps from ``v = 1``, each
    of which tightens it.  Zero when no ray sees any voxel."""
    wp = alg.wp
    v = wp.full(grid.shape, 1.0, dtype=wp.float32, device=alg.device)
    best = np.inf
    for _ in range(rounds):
        mv = At(A(v))
        a, b = v.numpy().ravel(), mv.numpy().ravel()
        seen = b > 0
        if not seen.any():
            return 0.0
        best = min(best, float(np.max(b[seen].astype(np.float64) / np.maximum(a[seen], 1e-30))))
        v = wp.array((b / b.max()).reshape(grid.shape), dtype=wp.float32, device=alg.device)
    return best


def fista_tv(
    A,
    projections,
    grid: VolumeGrid | None = None,
    *,
    tv_weight: float,
    iterations: int = 50,
    tv_iterations: int = 10,
    x0=None,
    lower: float | None = None,
    upper: float | None = None,
    projector: str | None = None,
    n_steps: int | None = None,
    device=None,
    callback: Callback = None,
    progress=None,
    return_device: bool = False,
) -> IterativeResult:
    """TV-regularised reconstruction: ``min_x 0.5 ||A x - b||^2 + tv_weight TV(x)``,
    ``lower <= x <= upper``, by FISTA.

    Each iteration takes a gradient step on the data term from the extrapolated point ``y``
    (step ``1 / L``, ``L`` an upper bound on ``||A||^2`` from a few power steps), then the TV
    step of weight ``tv_weight / L`` (:func:`tv_denoise`'s FGP, ``tv_iterations`` steps warm
    started from the last dual), then Beck and Teboulle's momentum.  One forward and one back
    projection per iteration (``A y`` follows from ``A x`` by the same momentum).

    Parameters
    ----------
    A, projections, grid
        ``(A, projections)`` with ``A`` a :class:`cbct.Projector`, or ``(projections, geometry,
        grid)``, as for :func:`sirt`.
    tv_weight : float
        ``w >= 0``: the data term is in squared projection units, ``TV`` (see
        :func:`tv_denoise`) in volume units per mm, so ``w`` is in (projection units)^2 x mm per
        volume unit.  Larger ``w`` flattens more; the right value depends on the noise and the
        number of views and is found by a scan (by factors of 3; ``examples/sparse_arc_iterative.py``
        uses one).  0 gives plain box-constrained least squares by FISTA.
    iterations : int
        FISTA iterations (the objective's error falls as ``1 / k^2``).
    tv_iterations : int
        FGP steps per TV step (10 is plenty with the warm start).
    x0, lower, upper, projector, n_steps, device, callback, progress, return_device
        As for :func:`sirt`.

    Returns
    -------
    IterativeResult ``(volume, residual_norms)`` with ``||b - A x_k||``.
    """
    projections, geometry, grid, projector, n_steps, device, operator = _operands(A, projections, grid, projector,
                                                                                  n_steps, device)
    geometry, grid, iterations, device, b = _check_inputs(projections, geometry, grid, iterations, device, callback)
    weight = _weight(tv_weight)
    tv_iterations = _count("tv_iterations", tv_iterations, 1)
    lo, hi = _box(lower, upper)
    projector, n_steps = _check_projector(projector, n_steps, grid)
    wp = init_warp()
    alg, x, A, At, _ = _setup(projections, b, x0, geometry, grid, device, projector, n_steps, operator)
    xf, bf = x.flatten(), b.flatten()
    n_vox, n_pix = xf.shape[0], bf.shape[0]
    if lower is not None or upper is not None:
        alg.launch(alg.K.clip, n_vox, lo, hi, xf)
    lipschitz = 1.01 * _norm_bound(alg, A, At, grid)  # 1 % against float32 rounding of the bound
    prox = _TVProx(alg, grid, lo, hi)

    ax = A(x).flatten()
    r = wp.empty_like(bf)
    alg.launch(alg.K.residual, n_pix, bf, ax, r)
    norms = [np.sqrt(max(alg.dot(r, r), 0.0))]
    if lipschitz == 0.0:  # no ray meets the volume: nothing to fit
        return _finish(x, norms + norms * iterations, return_device)
    y, ay = wp.clone(xf), wp.clone(ax)
    x_prev, ax_prev = wp.clone(xf), wp.clone(ax)
    z = wp.empty_like(xf)
    t = 1.0
    for k in range(1, iterations + 1):
        alg.launch(alg.K.residual, n_pix, bf, ay, r)  # r = b - A y
        g = At(r.reshape(b.shape)).flatten()  # minus the data term's gradient at y
        wp.copy(z, y)
        alg.launch(alg.K.axpy, n_vox, 1.0 / lipschitz, g, z)
        wp.copy(x_prev, xf)
        wp.copy(ax_prev, ax)
        prox(z.reshape(grid.shape), weight / lipschitz, tv_iterations, x)
        ax = A(x).flatten()
        t_next = (1.0 + np.sqrt(1.0 + 4.0 * t * t)) / 2.0
        beta = (t - 1.0) / t_next
        alg.launch(alg.K.extrapolate, n_vox, xf, beta, x_prev, y)
        alg.launch(alg.K.extrapolate, n_pix, ax, beta, ax_prev, ay)
        t = t_next
        alg.launch(alg.K.residual, n_pix, bf, ax, r)
        norms.append(np.sqrt(max(alg.dot(r, r), 0.0)))
        if callback is not None:
            callback(k, _snapshot(x, device), norms[-1])
        if progress is not None:
            progress(k, iterations)
    return _finish(x, norms, return_device)
