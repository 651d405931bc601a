"""Cone-beam forward projection and its exact adjoint, for arbitrary per-view poses.

* :func:`forward_project` -- line integrals through a voxel volume, either exact (Siddon: the
  exact intersection length of every ray with every voxel of the voxel-constant volume), by
  trilinear ray-marching with a chosen number of steps per ray, or by the same trilinear sum on
  planes of each ray's dominant axis (Joseph).
* :func:`backproject` -- the exact transpose of ``forward_project(method="siddon")`` or of
  ``method="joseph"`` (the "matched" backprojector of iterative methods):
  ``<A x, y> == <x, A^T y>`` to rounding.

Rays are half-lines from the source through each pixel centre (pixel positions of :mod:`cbct.geometry`), so a
virtual detector placed inside the object (as :meth:`Geometry.from_matrices` does by default)
still integrates the whole line.  Values are in mm x the volume's attenuation units.

The Warp kernels are in :mod:`kernels.projectors`, :mod:`kernels.fast_projection` (texture) and
:mod:`kernels.joseph_projection`; this module prepares the geometry (in the
kernels' edge-index coordinates), picks the device, splits work into view chunks (and, for the
CPU adjoint, z-slabs), and keeps memory bounded.
"""

from __future__ import annotations

import threading
import weakref
from collections import OrderedDict
from typing import Callable, Optional

import numpy as np

from .device import cpu_parallel_map, cpu_workers, init_warp, resolve_device, split_range, to_device, to_host
from .geometry import Geometry, VolumeGrid, _check_geometry, _check_grid  # noqa: F401 (shared with fdk, streaming)
from .limits import max_ray_steps
from .frameworks import framework_arrays  # torch / CuPy / JAX arrays in, the same kind out

__all__ = ["forward_project", "backproject"]

# n_steps of the Joseph voxel-centre planes: kernels.joseph_projection.VOXEL_CENTRES (that module
# imports warp, which this one only initialises on first use)
_VOXEL_CENTRES = 0

# Upper bound on detector pixels per uploaded chunk of views (floats): 2^24 = 64 MiB.
_MAX_CHUNK_PIXELS = 1 << 24

Progress = Optional[Callable[[int, int], None]]


# -- input checking (shared with cbct.fdk) ---------------------------------------------------------
def _is_warp_array(x) -> bool:
    wp = init_warp()
    return isinstance(x, wp.array)


def _host_float32(name: str, arr, shape: tuple[int, ...], what: str) -> np.ndarray:
    """``arr`` as a C-contiguous float32 numpy array of ``shape`` with finite values."""
    if _is_warp_array(arr):
        arr = arr.numpy()
    a = np.asarray(arr)
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        got = f"{arr!r:.40}" if a.ndim == 0 else f"dtype {a.dtype}"
        raise ValueError(f"{name}: expected a real-valued array of shape {tuple(shape)} {what}, got {got}")
    if a.shape != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)} {what}, got {a.shape}")
    with np.errstate(over="ignore"):  # float64 beyond float32's range: reported below
        c = np.ascontiguousarray(a, dtype=np.float32)
    if not _all_finite(c):
        if np.all(np.isfinite(a)):
            raise ValueError(f"{name}: has values beyond float32's range (|x| <= 3.4e38), up to {np.abs(a).max():.3g}")
        raise ValueError(f"{name}: contains non-finite values (NaN or Inf)")
    return c


def _all_finite(values: np.ndarray) -> bool:
    """``np.all(np.isfinite(values))`` in pieces that stay in cache, on every core."""
    flat = values.reshape(-1)
    piece = 1 << 20
    starts = range(0, flat.size, piece)
    if len(starts) <= 1:
        return bool(np.isfinite(flat).all())
    groups = split_range(len(starts), cpu_workers())
    return all(cpu_parallel_map(
        lambda g: all(bool(np.isfinite(flat[starts[k]:starts[k] + piece]).all()) for k in range(*g)), groups))


def _device_float32(name: str, arr, shape: tuple[int, ...], what: str, device: str):
    """``arr`` as a float32 ``wp.array`` on ``device`` (numpy input is checked for finiteness;
    a ``wp.array`` already on the device is used as is)."""
    wp = init_warp()
    if _is_warp_array(arr):
        if tuple(arr.shape) != tuple(shape):
            raise ValueError(f"{name}: expected shape {tuple(shape)} {what}, got {tuple(arr.shape)}")
        if arr.dtype != wp.float32:
            raise ValueError(f"{name}: expected a float32 warp array, got dtype {arr.dtype}")
        if str(arr.device) != device or not arr.is_contiguous:
            arr = wp.clone(arr, device=device)
        return arr
    return to_device(_host_float32(name, arr, shape, what), device)


def _view_chunks(n_views: int, pixels_per_view: int, max_pixels: int = _MAX_CHUNK_PIXELS) -> list[tuple[int, int]]:
    per = max(1, int(max_pixels) // max(1, int(pixels_per_view)))
    return [(a, min(a + per, n_views)) for a in range(0, n_views, per)]


def _load_kernels(device: str):
    """The projector kernel module, compiled and loaded for ``device`` before any threaded
    launch (concurrent first launches would otherwise each compile it)."""
    wp = init_warp()
    from kernels import projectors as module

    wp.load_module(module, device=device)
    return module


def _report(progress: Progress, done: int, total: int, stage: str | None = None) -> None:
    """``progress(done, total)``; with ``stage=`` text too where the callable takes it
    (a true ``takes_stage`` attribute, as :class:`cbct.progress.ProgressBar`)."""
    if progress is None:
        return
    if stage is not None and getattr(progress, "takes_stage", False):
        progress(int(done), int(total), stage=stage)
    else:
        progress(int(done), int(total))


# -- per-geometry values, kept for the next call ----------------------------------------------------
# An iterative solver or a cbct.Projector applies the same geometry dozens of times: what only
# depends on it (and the grid, the device) is computed once.  A Geometry's arrays are read-only,
# so a live geometry's entry never goes stale; the weak reference tells a dead one's id apart.
_GEOMETRY_CACHE: "OrderedDict[tuple, tuple]" = OrderedDict()
_GEOMETRY_CACHE_ENTRIES = 32
_GEOMETRY_CACHE_LOCK = threading.Lock()


def _per_geometry(what: str, geometry: Geometry, key: tuple, compute: Callable):
    """``compute()``, or its result from an earlier call with the same ``geometry`` object and
    ``key`` (the last few kept)."""
    full = (what, id(geometry), *key)
    with _GEOMETRY_CACHE_LOCK:
        hit = _GEOMETRY_CACHE.get(full)
        if hit is not None and hit[0]() is geometry:
            _GEOMETRY_CACHE.move_to_end(full)
            return hit[1]
    value = compute()
    with _GEOMETRY_CACHE_LOCK:
        _GEOMETRY_CACHE[full] = (weakref.ref(geometry), value)
        _GEOMETRY_CACHE.move_to_end(full)
        while len(_GEOMETRY_CACHE) > _GEOMETRY_CACHE_ENTRIES:
            _GEOMETRY_CACHE.popitem(last=False)
    return value


# -- geometry in the kernels' edge-index space -----------------------------------------------------
def _edge_index_geometry(geometry: Geometry, grid: VolumeGrid, device: str):
    """The rays as the kernels take them (:class:`kernels.projectors.RayGeometry`): per-view
    source, first-pixel centre and pixel axes in edge-index coordinates, as Warp vec3 arrays on
    ``device``, and the voxel size (mm).  Kept for the next call with the same geometry, grid
    and device (the arrays are only read)."""
    return _per_geometry("edge-index", geometry, (grid, device), lambda: _compute_edge_index_geometry(geometry, grid, device))


def _compute_edge_index_geometry(geometry: Geometry, grid: VolumeGrid, device: str):
    wp = init_warp()
    lower, _ = grid.bounds_mm
    size = np.asarray(grid.voxel_size_mm, dtype=np.float64)
    nv, nu = geometry.shape
    pixel0 = geometry.detector - (nu - 1) / 2.0 * geometry.u - (nv - 1) / 2.0 * geometry.v

    def put(a):
        return wp.array(np.ascontiguousarray(a, dtype=np.float32), dtype=wp.vec3, device=device)

    from kernels.projectors import RayGeometry

    rays = RayGeometry()
    rays.source = put((geometry.source - lower) / size)
    rays.pixel0 = put((pixel0 - lower) / size)
    rays.u = put(geometry.u / size)
    rays.v = put(geometry.v / size)
    rays.voxel_mm = wp.vec3(*size.astype(np.float32))
    return rays


def _plane_axes(geometry: Geometry, grid: VolumeGrid) -> list[int]:
    """:func:`_compute_plane_axes`, kept for the next call with the same geometry and grid."""
    return list(_per_geometry("plane-axes", geometry, (grid,), lambda: tuple(_compute_plane_axes(geometry, grid))))


def _compute_plane_axes(geometry: Geometry, grid: VolumeGrid) -> list[int]:
    """The axes (0: x, 1: y, 2: z) that are the dominant one (largest direction component in
    voxel units) of some ray through the rectangle spanned by a view's pixel centres.

    A ray's direction is affine in its detector coordinates ``(p, q)`` (pixels from the centre),
    so axis ``a`` dominates where ``s d_a >= d_b`` and ``s d_a >= -d_b`` for both other axes
    ``b`` and one sign ``s``: for each axis and sign a convex polygon, the rectangle cut by four
    half-planes.  It is non-empty exactly when one of the pairwise intersections of its eight
    edge lines satisfies all eight constraints (:func:`_axis_dominates`).  The corner rays
    settle most axes first, so the exact test runs only for the others.  The result may name an
    axis that only ties on a line (one copy more than needed), never misses one a pixel needs."""
    nv, nu = geometry.shape
    size = np.asarray(grid.voxel_size_mm, dtype=np.float64)
    corners = np.array([[-1, -1], [-1, 1], [1, -1], [1, 1]], dtype=np.float64) * [(nu - 1) / 2.0, (nv - 1) / 2.0]
    rays = (geometry.detector[:, None] - geometry.source[:, None] + corners[None, :, :1] * geometry.u[:, None]
            + corners[None, :, 1:] * geometry.v[:, None]) / size
    found = set(np.unique(np.argmax(np.abs(rays), axis=-1)).tolist())
    for axis in sorted({0, 1, 2} - found):
        # ~50 MB of temporaries per chunk of views
        if any(_axis_dominates(geometry[a : a + 4096], grid, axis) for a in range(0, geometry.n_views, 4096)):
            found.add(axis)
    return sorted(found)


def _axis_dominates(geometry: Geometry, grid: VolumeGrid, axis: int) -> bool:
    """Whether ``axis`` is the dominant one of some ray of some view (see :func:`_plane_axes`)."""
    nv, nu = geometry.shape
    size = np.asarray(grid.voxel_size_mm, dtype=np.float64)
    half_u, half_v = (nu - 1) / 2.0, (nv - 1) / 2.0
    # d(p, q) = c + p alpha + q beta per view, in voxel units: coeff (n, xyz, 3)
    coeff = np.stack([(geometry.detector - geometry.source) / size, geometry.u / size, geometry.v / size], axis=-1)
    n = geometry.n_views
    # constraints g0 + g1 p + g2 q >= 0, (n, sign, 8, 3): the rectangle's four, then the four cuts
    rectangle = np.array([[half_u, 1.0, 0.0], [half_u, -1.0, 0.0], [half_v, 0.0, 1.0], [half_v, 0.0, -1.0]])
    others = [b for b in range(3) if b != axis]
    g = np.stack([np.concatenate([np.broadcast_to(rectangle, (n, 4, 3)),
                                  np.stack([sign * coeff[:, axis] + t * coeff[:, b] for b in others for t in (-1.0, 1.0)],
                                           axis=1)], axis=1) for sign in (1.0, -1.0)], axis=1)
    first, second = np.triu_indices(8, 1)
    a1, a2 = g[..., first, :], g[..., second, :]  # (n, 2, 28, 3): every pair of edge lines
    det = a1[..., 1] * a2[..., 2] - a1[..., 2] * a2[..., 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        p = (-a1[..., 0] * a2[..., 2] + a2[..., 0] * a1[..., 2]) / det
        q = (-a1[..., 1] * a2[..., 0] + a2[..., 1] * a1[..., 0]) / det
        values = g[..., None, :, 0] + g[..., None, :, 1] * p[..., None] + g[..., None, :, 2] * q[..., None]
    # rounding slack relative to the size of the terms
    scale = np.abs(g[..., 0]) + np.abs(g[..., 1]) * half_u + np.abs(g[..., 2]) * half_v  # (n, 2, 8)
    feasible = np.all(values >= -1e-9 * scale[..., None, :], axis=-1) & (np.abs(det) > 0)
    return bool(feasible.any())


# forward_project(method="joseph") samplers: (float16 values, quad copies, every other sample from the texture)
_JOSEPH_SAMPLERS = {"exact": (False, False, False), "half": (True, False, False), "quads": (False, True, False),
                    "half-quads": (True, True, False), "texture-quads": (False, True, True),
                    "texture-half-quads": (True, True, True)}


def _plane_copy_shapes(grid: VolumeGrid) -> dict:
    """Per plane axis, the shape of its zero-bordered scalar copy (quads: one row and column fewer)."""
    from kernels.joseph_projection import BORDER

    nz, ny, nx = grid.shape
    two = 2 * BORDER
    return {0: (nx + two, nz + two, ny + two), 1: (ny + two, nz + two, nx + two), 2: (nz + two, ny + two, nx + two)}


def _plane_copy_bytes(grid: VolumeGrid, axes, sampler: str = "exact") -> tuple[int, int]:
    """``(kept, building)``: bytes of the plane copies (and texture) ``method="joseph"`` keeps
    while projecting with ``sampler`` for the plane ``axes`` (:func:`_plane_axes`), and the
    temporary bytes while they are made (the quad samplers build each axis's quads from its
    float32 scalar copy, one axis at a time)."""
    half, quads, texture = _JOSEPH_SAMPLERS[sampler]
    value_bytes = 2 if half else 4
    sizes = [int(np.prod(_plane_copy_shapes(grid)[axis])) for axis in axes]
    kept = sum(sizes) * value_bytes * (4 if quads else 1) + (grid.n_voxels * value_bytes if texture else 0)
    return kept, (4 * max(sizes, default=0) if quads else 0)


def _plane_copies(slabs, grid: VolumeGrid, axes: list[int], sampler: str, device: str, vol=None):
    """The zero-bordered plane copies of :mod:`kernels.joseph_projection` for ``axes`` (a
    one-element placeholder for the others), the kernel and the ``present`` flags.

    ``slabs``: a zero-argument callable returning an iterator of ``(z_start, array)``, float32
    z-slabs of the volume on ``device`` covering it in order (the streaming projector uploads
    a few planes at a time); the texture samplers also need the whole volume as ``vol``."""
    wp = init_warp()
    from kernels import joseph_projection
    from kernels import quad_backprojection as quad

    half, quads, texture = _JOSEPH_SAMPLERS[sampler]
    pad_planes, forward = joseph_projection.joseph_kernels(half, quads, texture)
    dtype = wp.float16 if half and not quads else wp.float32  # what pad_planes writes
    copy_dtype = (wp.vec4h if half else wp.vec4) if quads else dtype
    shapes = _plane_copy_shapes(grid)
    two = 2 * joseph_projection.BORDER
    for axis in axes:
        planes, rows, columns = shapes[axis]
        if rows * columns * 16 >= 1 << 32:  # the kernels' in-plane offsets are 32-bit
            raise ValueError(f"grid: planes of {rows - two} x {columns - two} voxels are too large for method='joseph'")
    if device != "cpu":
        need = sum(_plane_copy_bytes(grid, axes, sampler))
        free = wp.get_device(device).free_memory
        if need > free:
            raise ValueError(f"method: 'joseph' with sampler={sampler!r} needs {need / 2**30:.1f} GiB of device memory "
                             f"for its plane copies, {free / 2**30:.1f} GiB are free; use sampler='half' or "
                             "method='raymarch'")

    def pad(axis_list):
        padded = {axis: wp.zeros(shapes[axis], dtype=dtype, device=device) for axis in axis_list}
        for z0, slab in slabs():
            for axis in axis_list:
                wp.launch(pad_planes, dim=tuple(slab.shape), inputs=[slab, z0, axis, padded[axis]], device=device)
        return padded

    # scalar copies in one pass over the slabs; quads one axis at a time (each built from its
    # float32 scalar copy, which is then dropped)
    made = {}
    for group in ([[axis] for axis in axes] if quads else [list(axes)]):
        for axis, copy in pad(group).items():
            if quads:
                planes, rows, columns = shapes[axis]
                padded, copy = copy, wp.empty((planes, rows - 1, columns - 1), dtype=copy_dtype, device=device)
                wp.launch(quad.half_quads_from_padded if half else quad.quads_from_padded, dim=copy.shape,
                          inputs=[padded, copy], device=device)
                del padded
            made[axis] = copy
    copies = [made[axis] if axis in made else wp.zeros((1, 1, 1), dtype=copy_dtype, device=device) for axis in range(3)]
    present = wp.vec3(*[1.0 if axis in made else 0.0 for axis in range(3)])
    if texture:
        if vol is None:
            raise ValueError(f"sampler: {sampler!r} needs the whole volume on the device")
        copies.insert(0, _volume_texture(vol, half, device))
    return forward, copies, present


def _volume_texture(vol, half: bool, device: str):
    """The volume as a 3-D texture with hardware trilinear filtering (unnormalised edge-index
    coordinates: texel centres at the voxel centres; zero outside), float16 texels with ``half``."""
    wp = init_warp()
    if half:
        from kernels import fast_projection

        texels = wp.empty(vol.shape, dtype=wp.float16, device=device)
        wp.launch(fast_projection.to_half, dim=vol.shape, inputs=[vol, texels], device=device)
        vol = texels
    return wp.Texture3D(vol, filter_mode=wp.TextureFilterMode.LINEAR, address_mode=wp.TextureAddressMode.BORDER,
                        normalized_coords=False, device=device)


# -- public API ------------------------------------------------------------------------------------
def _ray_sampling(method: str, n_steps, step_mm, grid: VolumeGrid) -> tuple[int, float]:
    """``(n_steps, step_mm)`` for the ray-marching kernels (``step_mm`` 0: ``n_steps`` steps per
    ray); checks that ``"siddon"`` gets neither, ``"joseph"`` no ``step_mm``, and not both at once."""
    if method == "siddon":
        for name, value in (("n_steps", n_steps), ("step_mm", step_mm)):
            if value is not None:
                raise ValueError(f"{name}: only meaningful with method='raymarch' or 'joseph'")
        return 0, 0.0
    if method == "joseph" and step_mm is not None:
        raise ValueError("step_mm: only meaningful with method='raymarch' (joseph takes n_steps planes per axis)")
    if step_mm is not None:
        if n_steps is not None:
            raise ValueError("n_steps, step_mm: give one of them, not both")
        if isinstance(step_mm, bool) or not isinstance(step_mm, (int, float, np.integer, np.floating)) \
                or not np.isfinite(step_mm) or step_mm <= 0:
            raise ValueError(f"step_mm: expected a positive step length in mm, got {step_mm!r}")
        # the longest chord is the grid's diagonal: its step count must stay countable (the kernel's
        # int(ceil(chord / step)) would otherwise overflow and take one step)
        diagonal = float(np.linalg.norm(np.asarray(grid.shape[::-1]) * np.asarray(grid.voxel_size_mm)))
        shortest = diagonal / max_ray_steps(grid.shape)
        if step_mm < shortest:
            raise ValueError(f"step_mm: expected at least {shortest:.3g} mm (at most {max_ray_steps(grid.shape)} steps "
                             f"over the grid's {diagonal:.4g} mm diagonal), got {step_mm!r}")
        return 1, float(step_mm)
    if n_steps is None:
        n_steps = 2 * max(grid.shape)
    if isinstance(n_steps, str) and n_steps == "voxel-centres":
        if method != "joseph":
            raise ValueError(f"n_steps: 'voxel-centres' is a rule of method='joseph', got method={method!r}")
        return _VOXEL_CENTRES, 0.0
    if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
        raise ValueError("n_steps: expected a positive integer" + (" or 'voxel-centres'" if method == "joseph" else "")
                         + f", got {n_steps!r}")
    limit = max_ray_steps(grid.shape)
    if n_steps > limit:
        raise ValueError(f"n_steps: expected at most {limit} steps per ray for a grid of {max(grid.shape)} voxels a side "
                         f"(cbct.limits.max_ray_steps: the kernels count in 32-bit integers and the time grows with "
                         f"the steps), got {n_steps}")
    return int(n_steps), 0.0


def forward_project(
    volume,
    geometry: Geometry,
    grid: VolumeGrid,
    *,
    method: str = "siddon",
    n_steps: int | None = None,
    step_mm: float | None = None,
    device=None,
    progress: Progress = None,
    return_device: bool = False,
    sampler: str = "exact",
):
    """Cone-beam line integrals of a voxel volume for every pixel of every view, in memory: the
    in-memory path of :func:`cbct.forward_project` (which takes ``memory=`` and ``out=`` too,
    :mod:`cbct.reconstruct`).

    Parameters
    ----------
    volume : array (nz, ny, nx)
        Attenuation per voxel (any units, e.g. 1/mm), on ``grid``.  A numpy array, or a float32
        ``wp.array`` (used in place when already on ``device``).
    geometry : Geometry
        Per-view source, detector and pixel axes (mm).
    grid : VolumeGrid
        Where the voxels are (shape, voxel size and origin in mm).
    method : ``"siddon"`` or ``"raymarch"``
        ``"siddon"``: exact intersection lengths of each ray with each voxel of the
        voxel-constant volume (Siddon's algorithm in Jacobs' incremental form).
        ``"raymarch"``: integral of the trilinear interpolant of the voxel values (zero outside
        the volume) by the midpoint rule with ``n_steps`` equal steps over the ray's chord
        through the interpolant's support, the voxel-edge box grown by half a voxel on every
        side; one sample at the middle of each step.
        ``"joseph"``: the same integrand and rule with the samples on planes of each ray's
        dominant axis ``A`` (largest direction component in voxel units): ``n_steps`` equal
        steps over the support along ``A``, one sample where each step's middle plane meets the
        ray (:mod:`kernels.joseph_projection`).  A ray entering and leaving through the two
        faces normal to ``A`` gets exactly ``"raymarch"``'s samples; a ray clipped by another
        face gets the planes its chord crosses.  Builds a zero-bordered copy of the volume per
        dominant axis in use (two for a circular scan about z), so it needs up to three more
        volumes of device memory (half of that with ``sampler="half"``).
    n_steps : int or ``"voxel-centres"``, optional
        Samples per ray for ``"raymarch"``, planes across the support per axis for
        ``"joseph"`` (default ``2 * max(grid.shape)``; the dissertation used 2048).  Not allowed
        with ``"siddon"``.  ``"joseph"`` also takes ``"voxel-centres"``: one plane through the
        voxel centres of the ray's axis per voxel (ASTRA's cone forward projector's rule; weight
        one voxel over ``|d_A|``), more accurate against the object the voxels sample than
        equal steps over the support, whose planes drift off the centres
        (``benchmarks/probe_joseph_planes.py``: 2.2-2.5 % closer to the analytic Shepp-Logan
        line integrals at 128^3 and 256^3 than ``n_steps = n``).
    step_mm : float, optional
        For ``"raymarch"`` instead of ``n_steps``: the longest step (mm); each ray takes
        ``ceil(chord / step_mm)`` equal steps over its chord through the support, so short
        chords take few samples (as TIGRE's and ASTRA's step-length sampling).
    device : None, ``"cpu"``, ``"cuda"`` or ``"cuda:N"``
        Where the kernels run (None: CUDA if present, else CPU).  On the CPU, view chunks run on
        all cores.  On CUDA the whole volume is resident on the GPU; projections are produced
        in chunks of views so device memory stays bounded.
    progress : callable ``progress(done_views, total_views)``, optional
        Called after each chunk of views.
    return_device : bool
        Return a ``wp.array`` on ``device`` instead of a numpy array.
    sampler : str
        How the samples are interpolated (default ``"exact"``, the only one for ``"siddon"``).
        For ``"raymarch"``: ``"exact"``, trilinear interpolation in float32 arithmetic; ``"texture"``, the
        texture unit's trilinear filter (:mod:`kernels.fast_projection`; on CUDA its weights
        have 8 fractional bits, so it is faster but approximate); ``"texture-half"`` stores the
        texture's voxels as float16 (a further 2^-11 relative rounding of each voxel).
        For ``"joseph"``: ``"exact"`` (float32 copies), ``"half"`` (float16 copies: each
        voxel rounded to 2^-11 relative, the weights still exact float32), ``"quads"`` /
        ``"half-quads"`` (the same values as quads of in-plane neighbours: one wide load per
        plane instead of four scalar ones, for four times the copies' memory);
        ``"texture-quads"`` / ``"texture-half-quads"``: every other sample from the texture
        unit's trilinear filter of the volume (float32 / float16 texels), the others from the
        quads, so the texture unit and the arithmetic units share the work (approximate: half
        the samples carry the texture's 8-bit weights on CUDA).

    Returns
    -------
    ndarray (n_views, nv, nu) float32
        Line integrals in mm x attenuation units (a ray crossing 10 mm of material of value
        0.02/mm gives 0.2).
    """
    wp = init_warp()
    geometry = _check_geometry(geometry)
    grid = _check_grid(grid)
    if method not in ("siddon", "raymarch", "joseph"):
        raise ValueError(f"method: expected 'siddon', 'raymarch' or 'joseph', got {method!r}")
    n_steps, step_mm = _ray_sampling(method, n_steps, step_mm, grid)
    samplers = {"siddon": ("exact",), "raymarch": ("exact", "texture", "texture-half"), "joseph": tuple(_JOSEPH_SAMPLERS)}
    if sampler not in samplers[method]:
        raise ValueError(f"sampler: expected one of {', '.join(repr(x) for x in samplers[method])} with "
                         f"method={method!r}, got {sampler!r}")
    device = resolve_device(device)
    K = _load_kernels(device)
    vol = _device_float32("volume", volume, grid.shape, "(nz, ny, nx) matching the grid", device)
    rays = _edge_index_geometry(geometry, grid, device)
    if method == "joseph":
        joseph, copies, present = _plane_copies(lambda: iter([(0, vol)]), grid, _plane_axes(geometry, grid), sampler,
                                                device, vol=vol)
        shape_i = wp.vec3i(grid.nx, grid.ny, grid.nz)
    elif sampler != "exact":
        from kernels import fast_projection

        wp.load_module(fast_projection, device=device)
        texture = _volume_texture(vol, sampler == "texture-half", device)
        shape_xyz = wp.vec3(float(grid.nx), float(grid.ny), float(grid.nz))
    n_views = geometry.n_views
    nv, nu = geometry.shape

    # the whole volume in one pass: no z-slab, all rays, the sum starts at 0 and goes to `out`
    no_accum = wp.zeros((1, 1, 1), dtype=wp.float32, device=device)
    whole = [grid.nz, 0, grid.nz, 0, 0, 1, 1, no_accum]
    whole_samples = [grid.nz, -K.NO_BOUND, K.NO_BOUND, 0, 0, 1, 1, no_accum]

    def launch(a: int, b: int, out, out_offset: int):
        if method == "siddon":
            args = [vol, rays, a, out_offset, *whole, out]
            wp.launch(K.siddon_forward, dim=(b - a, nv, nu), inputs=args, device=device)
        elif method == "joseph":
            args = [*copies, present, shape_i, rays, n_steps, a, out_offset, out]
            wp.launch(joseph, dim=(b - a, nv, nu), inputs=args, device=device)
        elif sampler != "exact":
            args = [texture, shape_xyz, rays, n_steps, step_mm, a, out_offset, out]
            wp.launch(fast_projection.raymarch_forward_texture, dim=(b - a, nv, nu), inputs=args, device=device)
        else:
            args = [vol, rays, n_steps, step_mm, a, out_offset, *whole_samples, out]
            wp.launch(K.raymarch_forward, dim=(b - a, nv, nu), inputs=args, device=device)

    if device == "cpu":
        out = wp.zeros((n_views, nv, nu), dtype=wp.float32, device="cpu")
        workers = cpu_workers()
        # pieces small enough that every core gets several, grouped so progress is reported
        pieces = split_range(n_views, max(1, min(n_views, 4 * workers)))
        for g in range(0, len(pieces), workers):
            group = pieces[g : g + workers]
            cpu_parallel_map(lambda ab: launch(ab[0], ab[1], out, ab[0]), group, workers)
            _report(progress, group[-1][1], n_views)
        return out if return_device else to_host(out)

    if return_device:
        out = wp.zeros((n_views, nv, nu), dtype=wp.float32, device=device)
        for a, b in _view_chunks(n_views, nv * nu):
            launch(a, b, out, a)
            _report(progress, b, n_views)
        return out
    result = np.empty((n_views, nv, nu), dtype=np.float32)
    chunks = _view_chunks(n_views, nv * nu)
    buf = wp.empty((chunks[0][1] - chunks[0][0], nv, nu), dtype=wp.float32, device=device)
    for a, b in chunks:
        launch(a, b, buf, 0)
        to_host(buf[: b - a], out=result[a:b])
        _report(progress, b, n_views)
    return result


# the keyword list written out as forward_project's (not **kwargs): the signature help() shows
@framework_arrays(0)
def backproject(
    projections,
    geometry: Geometry,
    grid: VolumeGrid,
    *,
    method: str = "siddon",
    n_steps: int | None = None,
    device=None,
    progress: Progress = None,
    return_device: bool = False,
):
    """Matched backprojection: the exact transpose of ``forward_project(method=method)``.

    Every pixel value is spread along its ray, each voxel receiving the value times the ray's
    intersection length with it (mm; ``"siddon"``) or times the weights with which the
    projector's samples read it (``"joseph"``: each sample's step length times its trilinear
    weights), so ``<forward_project(x), y> == <x, backproject(y)>`` up to float32 rounding.
    This is not a filtered (FDK) backprojection; see :func:`cbct.fdk`.

    Parameters
    ----------
    projections : array (n_views, nv, nu)
        Values per pixel (numpy, or a float32 ``wp.array``).
    geometry, grid : Geometry, VolumeGrid
        As for :func:`forward_project`.
    method : ``"siddon"`` or ``"joseph"``
        Whose transpose (``"joseph"``: of ``forward_project(method="joseph", sampler="exact")``
        with the same ``n_steps``).
    n_steps : int, optional
        ``"joseph"``: planes across the support per axis (default as for
        :func:`forward_project`).
    device : None, ``"cpu"``, ``"cuda"`` or ``"cuda:N"``
        Where the kernels run.  On CUDA rays scatter into the volume with atomics; on the CPU
        the volume is split into z-slabs, one per core, each tracing every ray's piece inside
        its slab (so concurrent launches never write the same voxel); ``"joseph"`` scatters
        into zero-bordered plane copies, on the CPU by z-slabs in the same way (so the result
        is the same bits on any number of cores).
        Views are uploaded in chunks.
    progress : callable ``progress(done_views, total_views)``, optional
        Called after each chunk of views.
    return_device : bool
        Return a ``wp.array`` on ``device`` instead of a numpy array.

    Returns
    -------
    ndarray (nz, ny, nx) float32
        In the projections' units x mm.
    """
    wp = init_warp()
    geometry = _check_geometry(geometry)
    grid = _check_grid(grid)
    if method not in ("siddon", "joseph"):
        raise ValueError(f"method: expected 'siddon' or 'joseph', got {method!r}")
    n_steps, _ = _ray_sampling(method, n_steps, None, grid)
    device = resolve_device(device)
    K = _load_kernels(device)
    n_views = geometry.n_views
    nv, nu = geometry.shape
    shape = (n_views, nv, nu)
    what = "(n_views, nv, nu) matching the geometry"
    if not _is_warp_array(projections):
        projections = _host_float32("projections", projections, shape, what)
    elif tuple(projections.shape) != shape:
        raise ValueError(f"projections: expected shape {shape} {what}, got {tuple(projections.shape)}")
    rays = _edge_index_geometry(geometry, grid, device)
    if method == "joseph":
        vol = _backproject_joseph(projections, geometry, grid, n_steps, rays, device, progress)
        return vol if return_device else to_host(vol)
    vol = wp.zeros(grid.shape, dtype=wp.float32, device=device)
    nz = grid.nz
    slabs = split_range(nz, cpu_workers()) if device == "cpu" else [(0, nz)]

    for a, b in _view_chunks(n_views, nv * nu):
        chunk = _projection_chunk(projections, a, b, (nv, nu), what, device)

        def run_slab(zr, chunk=chunk, a=a, b=b):
            args = [chunk, rays, a, zr[0], zr[1], vol]
            wp.launch(K.siddon_adjoint, dim=(b - a, nv, nu), inputs=args, device=device)

        if device == "cpu":
            cpu_parallel_map(run_slab, slabs)
        else:
            run_slab(slabs[0])
        _report(progress, b, n_views)
    return vol if return_device else to_host(vol)


def _projection_chunk(projections, a: int, b: int, shape: tuple, what: str, device: str):
    """Views ``a:b`` of a numpy or ``wp.array`` stack as a float32 ``wp.array`` on ``device``."""
    if _is_warp_array(projections):
        return _device_float32("projections", projections[a:b], (b - a, *shape), what, device)
    return to_device(projections[a:b], device)


def _backproject_joseph(projections, geometry: Geometry, grid: VolumeGrid, n_steps: int, edge_geometry, device: str,
                        progress: Progress):
    """:func:`backproject` with ``method="joseph"``: rays scatter into zero-bordered plane
    copies (:func:`kernels.joseph_projection.joseph_adjoint`), which are then added into the
    volume without their borders."""
    wp = init_warp()
    from kernels import joseph_projection

    rays = edge_geometry
    axes = _plane_axes(geometry, grid)
    shapes = _plane_copy_shapes(grid)
    copy_bytes, _ = _plane_copy_bytes(grid, axes, "exact")
    if device != "cpu":
        free = wp.get_device(device).free_memory
        if copy_bytes + 4 * grid.n_voxels > free:
            raise ValueError(f"method: 'joseph' backprojection needs {(copy_bytes + 4 * grid.n_voxels) / 2**30:.1f} GiB "
                             f"of device memory for its plane copies and the volume, {free / 2**30:.1f} GiB are free")
    present = wp.vec3(*[1.0 if axis in axes else 0.0 for axis in range(3)])
    shape_i = wp.vec3i(grid.nx, grid.ny, grid.nz)
    copies = [wp.zeros(shapes[axis] if axis in axes else (1, 1, 1), dtype=wp.float32, device=device) for axis in range(3)]
    # on the CPU one launch per core, each writing the copies' elements of its own z-slab of the
    # volume (and walking only the samples that touch it): no two write the same element, and
    # each element gets its adds in ray order whatever the number of cores
    slabs = split_range(grid.nz, cpu_workers()) if device == "cpu" else [(0, grid.nz)]
    n_views, (nv, nu) = geometry.n_views, geometry.shape
    for a, b in _view_chunks(n_views, nv * nu):
        chunk = _projection_chunk(projections, a, b, (nv, nu), "(n_views, nv, nu) matching the geometry", device)

        def run(slab, chunk=chunk, a=a, b=b):
            args = [chunk, present, shape_i, rays, n_steps, a, slab[0], slab[1], *copies]
            wp.launch(joseph_projection.joseph_adjoint, dim=(b - a, nv, nu), inputs=args, device=device)

        cpu_parallel_map(run, slabs, len(slabs))
        _report(progress, b, n_views)
    vol = wp.zeros(grid.shape, dtype=wp.float32, device=device)
    for axis in axes:
        wp.launch(joseph_projection.unpad_planes, dim=grid.shape, inputs=[copies[axis], axis, vol], device=device)
    return vol
