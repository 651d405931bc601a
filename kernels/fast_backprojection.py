"""Fast voxel-driven FDK backprojection kernels.

Each thread owns a short column of ``COLUMN`` voxels along z at one (x, y) and loops over the
views, so the per-view constants (a 3x4 matrix and a weight) are read once per column instead
of once per voxel, and the column's projection advances by one matrix column per voxel
(additions, no matrix product).  Consecutive threads take consecutive x, so volume writes are
coalesced.

Two samplers:

* ``backproject_columns_padded``: exact bilinear interpolation from a projection stack padded
  with one row/column of zeros on every side, ``(n_views, nv + 2, nu + 2)``.  The padding turns
  the four per-corner bounds checks into one test per sample (a sample more than one pixel off
  the detector contributes nothing; within one pixel the zero border gives the usual
  zero-outside bilinear value), so the inner loop has no data-dependent branches besides it.
* ``backproject_columns_texture``: the same sum with the CUDA texture unit's bilinear filter on
  a 3-D texture of the same zero-bordered stack whose depth index is the view (sampled at the
  slice centre, so views never mix) and BORDER addressing (zero outside).  The hardware stores the interpolation weights with
  8 fractional bits, so this path is approximate; the benchmark reports its error against the
  exact path.

``matrices[v]`` (12 floats, row-major 3x4) maps voxel indices ``(ix, iy, iz, 1)`` to
``(i w, j w, w)`` in pixel indices (:meth:`cbct.Geometry.to_matrices` composed with the grid's index-to-world
map), ``weights[v]`` is the per-view weight, and the kernels add ``weights[v] / w**2 * p(i, j)``
into voxel ``(z, y, x)`` for ``z`` in ``[z_start, z_stop)`` (absolute indices in the whole grid).
``volume`` holds the planes ``volume_z0, volume_z0 + 1, ...`` of the grid (``volume_z0 = 0``
for a whole volume; a slab of a larger one otherwise), so a slab reconstruction computes
exactly the numbers of the whole one.  Each voxel's running sum continues from the value in
``volume`` and is stored back: a voxel is the same sequential float32 sum over the views
however the views are chunked.  The plain one-voxel-per-thread kernel is
``kernels.projectors.fdk_backproject`` (the exact reference).
"""

import warp as wp

COLUMN = 8  # voxels per thread along z


@wp.func
def _project(matrices: wp.array2d(dtype=wp.float32), view: int, x: float, y: float, z: float) -> wp.vec3:
    """``(i w, j w, w)`` of voxel index ``(x, y, z)`` in ``view`` (row-major 3x4 matrix)."""
    return wp.vec3(
        matrices[view, 0] * x + matrices[view, 1] * y + matrices[view, 2] * z + matrices[view, 3],
        matrices[view, 4] * x + matrices[view, 5] * y + matrices[view, 6] * z + matrices[view, 7],
        matrices[view, 8] * x + matrices[view, 9] * y + matrices[view, 10] * z + matrices[view, 11],
    )


@wp.kernel
def backproject_columns_padded(
    projections: wp.array3d(dtype=wp.float32),  # (n_views, nv + 2, nu + 2), zero border
    matrices: wp.array2d(dtype=wp.float32),  # (n_views, 12)
    weights: wp.array(dtype=wp.float32),  # (n_views,)
    z_start: int,
    z_stop: int,
    volume_z0: int,  # grid plane held in volume[0]
    volume: wp.array3d(dtype=wp.float32),  # (planes, ny, nx), accumulated into
):
    kz, iy, ix = wp.tid()
    z_first = z_start + kz * COLUMN
    x = float(ix)
    y = float(iy)
    z = float(z_first)
    nu = projections.shape[2] - 2
    nv = projections.shape[1] - 2
    fu = float(nu)
    fv = float(nv)

    # continue each voxel's running sum, so that chunking the views does not change it
    acc = wp.vector(dtype=wp.float32, length=COLUMN)
    for k in range(wp.static(COLUMN)):
        if z_first + k < z_stop:
            acc[k] = volume[z_first + k - volume_z0, iy, ix]
    for view in range(matrices.shape[0]):
        p = _project(matrices, view, x, y, z)
        p0 = p[0]
        p1 = p[1]
        p2 = p[2]
        d0 = matrices[view, 2]
        d1 = matrices[view, 6]
        d2 = matrices[view, 10]
        weight = weights[view]
        for k in range(wp.static(COLUMN)):
            inv_w = 1.0 / p2
            col = p0 * inv_w
            row = p1 * inv_w
            if col > -1.0 and col < fu and row > -1.0 and row < fv:
                # +1: index into the padded stack
                c0 = wp.floor(col)
                r0 = wp.floor(row)
                fc = col - c0
                fr = row - r0
                ci = int(c0) + 1
                ri = int(r0) + 1
                top = (1.0 - fc) * projections[view, ri, ci] + fc * projections[view, ri, ci + 1]
                bottom = (1.0 - fc) * projections[view, ri + 1, ci] + fc * projections[view, ri + 1, ci + 1]
                acc[k] = acc[k] + weight * inv_w * inv_w * ((1.0 - fr) * top + fr * bottom)
            p0 = p0 + d0
            p1 = p1 + d1
            p2 = p2 + d2
    for k in range(wp.static(COLUMN)):
        if z_first + k < z_stop:
            volume[z_first + k - volume_z0, iy, ix] = acc[k]


# the texture twin of backproject_columns_padded: the same column set-up, a different sampler
# argument type (a kernel of its own, as Warp needs)
@wp.kernel
def backproject_columns_texture(
    projections: wp.Texture3D,  # the zero-bordered stack; depth = views, LINEAR, BORDER, unnormalised coords
    matrices: wp.array2d(dtype=wp.float32),
    weights: wp.array(dtype=wp.float32),
    z_start: int,
    z_stop: int,
    volume_z0: int,
    volume: wp.array3d(dtype=wp.float32),
):
    kz, iy, ix = wp.tid()
    z_first = z_start + kz * COLUMN
    x = float(ix)
    y = float(iy)
    z = float(z_first)

    # continue each voxel's running sum, so that chunking the views does not change it
    acc = wp.vector(dtype=wp.float32, length=COLUMN)
    for k in range(wp.static(COLUMN)):
        if z_first + k < z_stop:
            acc[k] = volume[z_first + k - volume_z0, iy, ix]
    for view in range(matrices.shape[0]):
        p = _project(matrices, view, x, y, z)
        p0 = p[0]
        p1 = p[1]
        p2 = p[2]
        d0 = matrices[view, 2]
        d1 = matrices[view, 6]
        d2 = matrices[view, 10]
        weight = weights[view]
        layer = float(view) + 0.5
        for k in range(wp.static(COLUMN)):
            inv_w = 1.0 / p2
            # pixel (i, j) is texel (i + 1, j + 1) of the bordered stack, centred at (i + 1.5, j + 1.5)
            value = wp.texture_sample(projections, wp.vec3(p0 * inv_w + 1.5, p1 * inv_w + 1.5, layer), dtype=float)
            acc[k] = acc[k] + weight * inv_w * inv_w * value
            p0 = p0 + d0
            p1 = p1 + d1
            p2 = p2 + d2
    for k in range(wp.static(COLUMN)):
        if z_first + k < z_stop:
            volume[z_first + k - volume_z0, iy, ix] = acc[k]


@wp.kernel
def pad_views(
    views: wp.array3d(dtype=wp.float32),  # (n_views, nv, nu)
    padded: wp.array3d(dtype=wp.float32),  # (n_views, nv + 2, nu + 2), border already zero
):
    """Copy a projection stack into the interior of a zero-bordered one."""
    k, j, i = wp.tid()
    padded[k, j + 1, i + 1] = views[k, j, i]
