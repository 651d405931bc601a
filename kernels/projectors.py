"""Cone-beam projector kernels: ray-driven forward projection and voxel-driven backprojection.

Pure kernels: arrays and scalars in, arrays out.  All geometry is prepared by ``cbct.projectors``
and ``cbct.fdk``; the kernels only need what a thread needs.

Coordinate convention shared by the ray-driven kernels ("edge index space"): a point's
coordinates are ``(world - grid_lower_edge) / voxel_size`` per axis, so voxel ``(ix, iy, iz)``
is the unit cube ``[ix, ix+1) x [iy, iy+1) x [iz, iz+1)`` and the volume is the box
``[0, nx] x [0, ny] x [0, nz]``.  Volumes are indexed ``volume[iz, iy, ix]``.  A ray starts at
the source ``s`` and runs through the pixel centre ``p``: points ``s + a (p - s)`` for ``a >= 0``
(a half-line, so a virtual detector placed inside the object still integrates the whole line).
``voxel_mm`` converts the parametric length back to millimetres.

The voxel-driven kernel instead takes per-view 3x4 matrices that already map voxel indices
``(ix, iy, iz, 1)`` to ``(i w, j w, w)`` in detector pixel indices.
"""

import warp as wp

# Only forward launches are used; skipping the generated adjoints halves compile time.
wp.set_module_options({"enable_backward": False})

# Larger than any parametric ray coordinate that occurs; stands in for "no crossing".
BIG = wp.constant(1.0e30)


@wp.func
def _slab_interval(s: float, d: float, lo: float, hi: float) -> wp.vec2:
    """Parametric interval of ``lo <= s + a d <= hi`` (empty when first > second).

    A ray parallel to the planes is inside for ``lo <= s < hi`` (half-open, so a ray lying
    exactly on a plane between two voxel slabs belongs to exactly one of them).
    """
    if d == 0.0:
        if s >= lo and s < hi:
            return wp.vec2(-BIG, BIG)
        return wp.vec2(BIG, -BIG)
    a0 = (lo - s) / d
    a1 = (hi - s) / d
    return wp.vec2(wp.min(a0, a1), wp.max(a0, a1))


@wp.func
def _start_index(x: float, d: float, lo: int, hi: int) -> int:
    """Index of the cell the ray occupies just after the point ``x`` (moving with sign of ``d``),
    clamped to ``[lo, hi - 1]``.  At an entry face ``x`` is on a cell boundary: moving up the
    cell above it is meant, moving down the cell below it."""
    k = int(0)
    if d < 0.0:
        k = int(wp.ceil(x)) - 1
    else:
        k = int(wp.floor(x))
    return wp.clamp(k, lo, hi - 1)


@wp.func
def _next_crossing(k: int, s: float, d: float) -> float:
    """Parametric position where the ray leaves cell ``k`` along one axis.

    Always computed from the plane index (never incrementally) so that a ray traced in pieces
    (z-slabs) crosses each plane at bit-identical parameters: the pieces' weights agree exactly
    with the whole ray's.
    """
    if d > 0.0:
        return (float(k) + 1.0 - s) / d
    if d < 0.0:
        return (float(k) - s) / d
    return BIG


@wp.func
def _ray_interval(s: wp.vec3, d: wp.vec3, n: wp.vec3, z_lo: int, z_hi: int) -> wp.vec2:
    """Parametric range ``[a_min, a_max]`` of the half-line inside the box clipped to z-slab
    ``[z_lo, z_hi)``."""
    ix = _slab_interval(s[0], d[0], 0.0, n[0])
    iy = _slab_interval(s[1], d[1], 0.0, n[1])
    iz = _slab_interval(s[2], d[2], float(z_lo), float(z_hi))
    a_min = wp.max(wp.max(ix[0], iy[0]), wp.max(iz[0], 0.0))
    a_max = wp.min(wp.min(ix[1], iy[1]), iz[1])
    return wp.vec2(a_min, a_max)


@wp.struct
class RayGeometry:
    """The rays of every view, as all the ray-driven kernels take them: per view (arrays of
    ``n_views`` vec3, edge-index units) the source, the centre of pixel (0, 0) and the column and
    row steps ``u``, ``v``; and the voxel size (mm), which turns a parametric length into mm."""

    voxel_mm: wp.vec3
    source: wp.array(dtype=wp.vec3)
    pixel0: wp.array(dtype=wp.vec3)
    u: wp.array(dtype=wp.vec3)
    v: wp.array(dtype=wp.vec3)


@wp.func
def _ray(rays: RayGeometry, view: int, j: int, i: int) -> wp.vec3:
    """Direction ``p - s`` from the source to the centre of pixel (row j, column i)."""
    p = rays.pixel0[view] + float(i) * rays.u[view] + float(j) * rays.v[view]
    return p - rays.source[view]


@wp.func
def _mm_length(d: wp.vec3, voxel_mm: wp.vec3) -> float:
    return wp.length(wp.cw_mul(d, voxel_mm))


@wp.func
def _cell_after(k0: int, s: float, d: float, a: float) -> int:
    """Cell index along one axis of a ray traced from cell ``k0`` once every crossing at a
    parameter ``<= a`` has been taken: what the incremental trace of :func:`siddon_forward`
    holds there (its crossings are monotone in the plane index, so this is a prefix count),
    found from the position estimate and corrected with the same crossing function."""
    if d == 0.0:
        return k0
    step = int(1)
    k = int(wp.floor(s + a * d))
    if d < 0.0:
        step = -1
        k = int(wp.ceil(s + a * d)) - 1
    if (k - k0) * step < 0:
        k = k0
    while _next_crossing(k, s, d) <= a:
        k += step
    while k != k0 and _next_crossing(k - step, s, d) > a:
        k -= step
    return k


@wp.func
def _wanted(dz: float, direction: int) -> bool:
    """Whether a ray of z-direction ``dz`` belongs to this sweep (0: all; +1: dz >= 0; -1: dz < 0)."""
    if direction > 0:
        return dz >= 0.0
    if direction < 0:
        return dz < 0.0
    return True


@wp.kernel
def siddon_forward(
    volume: wp.array3d(dtype=float),
    rays: RayGeometry,
    view_offset: int,
    out_offset: int,
    nz: int,
    z_lo: int,
    z_hi: int,
    volume_z0: int,
    direction: int,
    first: int,
    last: int,
    accum: wp.array3d(dtype=float),
    out: wp.array3d(dtype=float),
):
    """Exact line integral of the voxel-constant volume along each ray (Siddon / Jacobs).

    Launch dim ``(n_views_chunk, nv, nu)``; geometry is read at ``view_offset + k`` and the
    result written to ``out[out_offset + k, j, i]``.  The grid has ``nz`` planes; this launch
    traces the part of each ray inside planes ``[z_lo, z_hi)``, held in ``volume`` from plane
    ``volume_z0`` on (a whole volume: ``0, nz, 0``).

    Streaming a volume in z-slabs: the sum continues from ``accum[k, j, i]`` unless ``first``
    and is stored back there unless ``last`` (then ``out`` gets the sum times the ray's length
    in mm); only rays of the sweep's ``direction`` are touched (+1: ``d_z >= 0``, -1: ``d_z <
    0``, 0: all).  Slabs visited in each ray's direction of travel give the same sequential sum,
    with the same crossings (a ray entering a slab resumes the whole trace's state there via
    :func:`_cell_after`), so the result is bit-identical to one launch over the whole volume.
    """
    k, j, i = wp.tid()
    view = view_offset + k
    s = rays.source[view]
    d = _ray(rays, view, j, i)
    if not _wanted(d[2], direction):
        return
    ny = volume.shape[1]
    nx = volume.shape[2]
    n = wp.vec3(float(nx), float(ny), float(nz))
    rng = _ray_interval(s, d, n, 0, nz)
    a = rng[0]
    a_max = rng[1]
    acc = float(0.0)
    if first == 0:
        acc = accum[k, j, i]
    if a < a_max:
        p = s + a * d
        ix = _start_index(p[0], d[0], 0, nx)
        iy = _start_index(p[1], d[1], 0, ny)
        iz = _start_index(p[2], d[2], 0, nz)
        sx = int(wp.sign(d[0]))
        sy = int(wp.sign(d[1]))
        sz = int(wp.sign(d[2]))
        inside = True
        if iz < z_lo or iz >= z_hi:
            # the ray enters the volume outside this slab: resume its trace where it enters the slab
            inside = False
            a_enter = float(0.0)
            if d[2] > 0.0 and iz < z_lo:
                a_enter = _next_crossing(z_lo - 1, s[2], d[2])
                iz = z_lo
                inside = True
            if d[2] < 0.0 and iz >= z_hi:
                a_enter = _next_crossing(z_hi, s[2], d[2])
                iz = z_hi - 1
                inside = True
            if inside:
                if a_enter >= a_max:
                    inside = False
                else:
                    ix = _cell_after(ix, s[0], d[0], a_enter)
                    iy = _cell_after(iy, s[1], d[1], a_enter)
                    a = a_enter
                    if ix < 0 or ix >= nx or iy < 0 or iy >= ny:
                        inside = False
        if inside:
            ax = _next_crossing(ix, s[0], d[0])
            ay = _next_crossing(iy, s[1], d[1])
            az = _next_crossing(iz, s[2], d[2])
            for _step in range(nx + ny + (z_hi - z_lo) + 3):
                a_next = wp.min(wp.min(ax, ay), wp.min(az, a_max))
                if a_next > a:
                    acc += volume[iz - volume_z0, iy, ix] * (a_next - a)
                if a_next >= a_max:
                    break
                a = a_next
                if ax == a_next:
                    ix += sx
                    ax = _next_crossing(ix, s[0], d[0])
                if ay == a_next:
                    iy += sy
                    ay = _next_crossing(iy, s[1], d[1])
                if az == a_next:
                    iz += sz
                    az = _next_crossing(iz, s[2], d[2])
                if ix < 0 or ix >= nx or iy < 0 or iy >= ny or iz < z_lo or iz >= z_hi:
                    break
    if last != 0:
        out[out_offset + k, j, i] = acc * _mm_length(d, rays.voxel_mm)
    else:
        accum[k, j, i] = acc


@wp.kernel
def siddon_adjoint(
    projections: wp.array3d(dtype=float),
    rays: RayGeometry,
    view_offset: int,
    z_lo: int,
    z_hi: int,
    volume: wp.array3d(dtype=float),
):
    """Transpose of :func:`siddon_forward`: scatter ``projections[k, j, i]`` times each voxel's
    intersection length into ``volume``, for the part of each ray inside z-slab
    ``[z_lo, z_hi)`` only.

    Launch dim ``(n_views_chunk, nv, nu)``, geometry read at ``view_offset + k``.  Threads of
    one launch add with atomics; concurrent launches must use disjoint z-slabs.
    """
    k, j, i = wp.tid()
    value = projections[k, j, i]
    if value == 0.0:
        return
    view = view_offset + k
    s = rays.source[view]
    d = _ray(rays, view, j, i)
    ny = volume.shape[1]
    nx = volume.shape[2]
    n = wp.vec3(float(nx), float(ny), float(volume.shape[0]))
    rng = _ray_interval(s, d, n, z_lo, z_hi)
    a = rng[0]
    a_max = rng[1]
    if a < a_max:
        scale = value * _mm_length(d, rays.voxel_mm)
        p = s + a * d
        ix = _start_index(p[0], d[0], 0, nx)
        iy = _start_index(p[1], d[1], 0, ny)
        iz = _start_index(p[2], d[2], z_lo, z_hi)
        sx = int(wp.sign(d[0]))
        sy = int(wp.sign(d[1]))
        sz = int(wp.sign(d[2]))
        # the same walk as siddon_forward's, written out on purpose: it is the hottest loop of
        # both kernels and a shared wp.func would carry the walk's state (indices, crossings) in and
        # out of every step; the adjointness tests keep the two walks identical
        ax = _next_crossing(ix, s[0], d[0])
        ay = _next_crossing(iy, s[1], d[1])
        az = _next_crossing(iz, s[2], d[2])
        for _step in range(nx + ny + (z_hi - z_lo) + 3):
            a_next = wp.min(wp.min(ax, ay), wp.min(az, a_max))
            if a_next > a:
                wp.atomic_add(volume, iz, iy, ix, scale * (a_next - a))
            if a_next >= a_max:
                break
            a = a_next
            if ax == a_next:
                ix += sx
                ax = _next_crossing(ix, s[0], d[0])
            if ay == a_next:
                iy += sy
                ay = _next_crossing(iy, s[1], d[1])
            if az == a_next:
                iz += sz
                az = _next_crossing(iz, s[2], d[2])
            if ix < 0 or ix >= nx or iy < 0 or iy >= ny or iz < z_lo or iz >= z_hi:
                break


@wp.func
def _support_interval(s: wp.vec3, d: wp.vec3, shape_xyz: wp.vec3) -> wp.vec2:
    """Parametric range of the half-line inside the trilinear interpolant's support, the
    voxel-edge box grown by half a voxel: ``[-0.5, n + 0.5]`` per axis (edge-index space)."""
    bx = _slab_interval(s[0], d[0], -0.5, shape_xyz[0] + 0.5)
    by = _slab_interval(s[1], d[1], -0.5, shape_xyz[1] + 0.5)
    bz = _slab_interval(s[2], d[2], -0.5, shape_xyz[2] + 0.5)
    return wp.vec2(wp.max(wp.max(bx[0], by[0]), wp.max(bz[0], 0.0)), wp.min(wp.min(bx[1], by[1]), bz[1]))


@wp.func
def _voxel(volume: wp.array3d(dtype=float), nz: int, volume_z0: int, z: int, y: int, x: int) -> float:
    """Voxel ``(z, y, x)`` of a grid of ``nz`` planes whose planes from ``volume_z0`` on are in
    ``volume``; zero outside the grid."""
    if z < 0 or y < 0 or x < 0 or z >= nz or y >= volume.shape[1] or x >= volume.shape[2]:
        return 0.0
    return volume[z - volume_z0, y, x]


@wp.func
def trilinear(volume: wp.array3d(dtype=float), nz: int, volume_z0: int, p: wp.vec3) -> float:
    """Trilinear interpolation at edge-index point ``p`` (voxel centres at ``k + 0.5``), zero
    outside the grid (``nz`` planes, ``volume`` holding those from ``volume_z0`` on)."""
    cx = p[0] - 0.5
    cy = p[1] - 0.5
    cz = p[2] - 0.5
    fx = wp.floor(cx)
    fy = wp.floor(cy)
    fz = wp.floor(cz)
    x0 = int(fx)
    y0 = int(fy)
    z0 = int(fz)
    tx = cx - fx
    ty = cy - fy
    tz = cz - fz
    c00 = _voxel(volume, nz, volume_z0, z0, y0, x0) * (1.0 - tx) + _voxel(volume, nz, volume_z0, z0, y0, x0 + 1) * tx
    c01 = _voxel(volume, nz, volume_z0, z0, y0 + 1, x0) * (1.0 - tx) + _voxel(volume, nz, volume_z0, z0, y0 + 1, x0 + 1) * tx
    c10 = _voxel(volume, nz, volume_z0, z0 + 1, y0, x0) * (1.0 - tx) + _voxel(volume, nz, volume_z0, z0 + 1, y0, x0 + 1) * tx
    c11 = (_voxel(volume, nz, volume_z0, z0 + 1, y0 + 1, x0) * (1.0 - tx)
           + _voxel(volume, nz, volume_z0, z0 + 1, y0 + 1, x0 + 1) * tx)
    c0 = c00 * (1.0 - ty) + c01 * ty
    c1 = c10 * (1.0 - ty) + c11 * ty
    return c0 * (1.0 - tz) + c1 * tz


# Sample-plane bounds meaning "no bound" (a whole volume, or the first / last slab).
NO_BOUND = wp.constant(1 << 30)


@wp.func
def _ray_steps(n_steps: int, step_mm: float, chord_mm: float) -> int:
    """Steps of one ray: ``n_steps``, or with ``step_mm > 0`` the fewest steps of at most
    ``step_mm`` over its chord (at least one)."""
    if step_mm > 0.0:
        return wp.max(1, int(wp.ceil(chord_mm / step_mm)))
    return n_steps


@wp.kernel
def raymarch_forward(
    volume: wp.array3d(dtype=float),
    rays: RayGeometry,
    n_steps: int,
    step_mm: float,
    view_offset: int,
    out_offset: int,
    nz: int,
    sample_lo: int,
    sample_hi: int,
    volume_z0: int,
    direction: int,
    first: int,
    last: int,
    accum: wp.array3d(dtype=float),
    out: wp.array3d(dtype=float),
):
    """Line integral of the trilinear interpolant by the midpoint rule: ``n_steps`` equal
    steps over the ray's chord through the interpolant's support box (the voxel-edge box grown
    by half a voxel: ``[-0.5, n + 0.5]`` per axis in edge-index space), one sample at the centre
    of each step.  With ``step_mm > 0`` each ray takes ``ceil(chord_mm / step_mm)`` equal steps
    instead (:func:`_ray_steps`).

    The grid has ``nz`` planes.  This launch adds the samples whose lower interpolation plane
    ``floor(z - 0.5)`` lies in ``[sample_lo, sample_hi)`` (``-NO_BOUND``/``NO_BOUND``: no
    bound); ``volume`` holds the grid planes from ``volume_z0`` on and must include every
    plane those samples read (``sample_lo .. sample_hi`` within the grid).  ``direction``,
    ``first``, ``last`` and ``accum`` stream z-slabs as in :func:`siddon_forward`: slabs
    visited in each ray's direction of travel add the samples in the order one launch over
    the whole volume does, so the result is bit-identical.
    """
    k, j, i = wp.tid()
    view = view_offset + k
    s = rays.source[view]
    d = _ray(rays, view, j, i)
    if not _wanted(d[2], direction):
        return
    # the whole grid's support (nz planes), whichever slab this launch holds
    support = _support_interval(s, d, wp.vec3(float(volume.shape[2]), float(volume.shape[1]), float(nz)))
    a_min = support[0]
    a_max = support[1]
    acc = float(0.0)
    if first == 0:
        acc = accum[k, j, i]
    step = float(0.0)
    if a_min < a_max:
        n_steps = _ray_steps(n_steps, step_mm, (a_max - a_min) * _mm_length(d, rays.voxel_mm))
        step = (a_max - a_min) / float(n_steps)
        m_first = int(0)
        m_stop = n_steps
        if d[2] != 0.0 and (sample_lo > -NO_BOUND or sample_hi < NO_BOUND):
            # samples of the slab: z - 0.5 in [sample_lo, sample_hi); a range of m, widened,
            # each sample then tested exactly as below
            m_a = float(-2.0)
            m_b = float(n_steps) + 2.0
            if sample_lo > -NO_BOUND:
                t = ((float(sample_lo) + 0.5 - s[2]) / d[2] - a_min) / step - 0.5
                if d[2] > 0.0:
                    m_a = wp.max(m_a, t)
                else:
                    m_b = wp.min(m_b, t)
            if sample_hi < NO_BOUND:
                t = ((float(sample_hi) + 0.5 - s[2]) / d[2] - a_min) / step - 0.5
                if d[2] > 0.0:
                    m_b = wp.min(m_b, t)
                else:
                    m_a = wp.max(m_a, t)
            m_a = wp.clamp(m_a, -2.0, float(n_steps) + 2.0)
            m_b = wp.clamp(m_b, -2.0, float(n_steps) + 2.0)
            m_first = wp.clamp(int(wp.floor(m_a)) - 2, 0, n_steps)
            m_stop = wp.clamp(int(wp.ceil(m_b)) + 3, 0, n_steps)
        for m in range(m_first, m_stop):
            a = a_min + (float(m) + 0.5) * step
            p = s + a * d
            plane = int(wp.floor(p[2] - 0.5))
            if plane >= sample_lo and plane < sample_hi:
                acc += trilinear(volume, nz, volume_z0, p)
    if last != 0:
        if a_min < a_max:
            acc = acc * step
        out[out_offset + k, j, i] = acc * _mm_length(d, rays.voxel_mm)
    else:
        accum[k, j, i] = acc


@wp.func
def _pixel(img: wp.array3d(dtype=float), k: int, j: int, i: int) -> float:
    if j < 0 or i < 0 or j >= img.shape[1] or i >= img.shape[2]:
        return 0.0
    return img[k, j, i]


@wp.kernel
def fdk_backproject(
    filtered: wp.array3d(dtype=float),
    matrices: wp.array2d(dtype=float),
    view_weights: wp.array(dtype=float),
    z_offset: int,
    volume_z0: int,
    volume: wp.array3d(dtype=float),
):
    """Voxel-driven FDK backprojection of a chunk of views, added into ``volume``.

    ``matrices[k]`` (12 values, row-major 3x4) maps voxel indices ``(ix, iy, iz, 1)`` to
    ``(i w, j w, w)`` with ``w`` the normalised depth of :meth:`cbct.Geometry.to_matrices`.  Each voxel adds
    ``view_weights[k] / w^2`` times the bilinearly interpolated ``filtered[k]`` at ``(j, i)``
    (pixel centres at integer indices, zero outside the detector).  Launch dim
    ``(nz_slab, ny, nx)``; voxel ``(z_offset + z, y, x)`` of the grid is updated (one thread
    owns it); it is stored at ``volume[z_offset + z - volume_z0, y, x]`` (``volume`` holds the
    grid planes from ``volume_z0`` on).  The running sum continues from the stored value, so
    chunking the views does not change the result.
    """
    z, y, x = wp.tid()
    zz = z + z_offset
    fx = float(x)
    fy = float(y)
    fz = float(zz)
    acc = volume[zz - volume_z0, y, x]
    for k in range(filtered.shape[0]):
        w = matrices[k, 8] * fx + matrices[k, 9] * fy + matrices[k, 10] * fz + matrices[k, 11]
        if w > 0.0:
            inv_w = 1.0 / w
            ci = (matrices[k, 0] * fx + matrices[k, 1] * fy + matrices[k, 2] * fz + matrices[k, 3]) * inv_w
            cj = (matrices[k, 4] * fx + matrices[k, 5] * fy + matrices[k, 6] * fz + matrices[k, 7]) * inv_w
            fi = wp.floor(ci)
            fj = wp.floor(cj)
            i0 = int(fi)
            j0 = int(fj)
            ti = ci - fi
            tj = cj - fj
            # cheap reject: the whole bilinear footprint is off the detector
            if i0 >= -1 and j0 >= -1 and i0 < filtered.shape[2] and j0 < filtered.shape[1]:
                top = _pixel(filtered, k, j0, i0) * (1.0 - ti) + _pixel(filtered, k, j0, i0 + 1) * ti
                bottom = _pixel(filtered, k, j0 + 1, i0) * (1.0 - ti) + _pixel(filtered, k, j0 + 1, i0 + 1) * ti
                acc += view_weights[k] * inv_w * inv_w * (top * (1.0 - tj) + bottom * tj)
    volume[zz - volume_z0, y, x] = acc
