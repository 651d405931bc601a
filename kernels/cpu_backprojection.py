"""Voxel-driven FDK backprojection tuned for Warp's CPU back end.

Warp runs a CPU launch as a loop over its threads, each a scalar function compiled by clang
for the host.  What makes that fast differs from a GPU:

* Long columns: a thread owns ``COLUMN`` = 32 voxels along z at one (x, y), so a view's set-up
  (12 matrix entries, the column's projection, its weight) is paid once per 32 samples.
* The per-voxel loop stays a loop (module option ``max_unroll=1``; Warp unrolls constant loops
  of up to 16 trips by default).  Unrolled, this kernel's body is so long that it runs at half
  the speed of the loop.  Measured on the CI kind of machine (Xeon, 2.6 GHz, Warp 1.19, one
  thread, 64 x 128^2 voxels, 180 circular views of 128^2): 8-voxel columns 1.07 s unrolled,
  0.55 s as a loop; 32-voxel columns 0.385 s (0.47 s for jittered, tilted poses, which take
  the general path).
* Constant depth along the column: when a view's matrix has ``M[0, 2] == M[2, 2] == 0``
  (``w`` and ``i w`` do not change with the z index, as for every circular scan about the z
  axis with detector rows along z), ``1/w``, the detector column, its interpolation weight and
  the ``weight / w^2`` factor are computed once per column and view; only the row moves.  No
  divide per sample, the same bilinear interpolation: the sum equals the general path's up to
  float rounding.  Other views take the general path: one divide per sample, the column's
  divides and projections computed first in a loop of their own (vectorised by the compiler:
  0.47 s instead of 0.555 s for the jittered poses above), then its samples.

Both paths sample a projection stack padded with one row/column of zeros on every side,
``(n_views, nv + 2, nu + 2)``: a sample more than one pixel off the detector is skipped, within
one pixel the zero border gives the usual zero-outside bilinear value.  Pixel coordinates get
``+1`` before truncation, which makes them positive inside the padded stack, so ``int()`` is
the floor.

``matrices[v]`` (12 floats, row-major 3x4) maps voxel indices ``(ix, iy, iz, 1)`` to
``(i w, j w, w)`` in pixel indices, ``weights[v]`` is the view weight; the kernel adds
``weights[v] / w**2 * p(i, j)`` into voxel ``(z, y, x)`` of the grid for ``z`` in
``[z_start, z_stop)`` and ``y = y_start + thread row``, stored at ``volume[z - volume_z0, y, x]``
(``volume`` holds the grid planes from ``volume_z0`` on: a slab of a larger volume gets exactly
the whole volume's numbers).  Each voxel's running sum continues from the value in ``volume``,
so chunking the views does not change the result.  The plain one-voxel-per-thread reference is
``kernels.projectors.fdk_backproject``.
"""

import warp as wp

# Only forward launches; the loop must stay a loop (see the module docstring).
wp.set_module_options({"enable_backward": False, "max_unroll": 1})

COLUMN = 32  # voxels per thread along z


# the same projective set-up as kernels.fast_backprojection and kernels.quad_backprojection,
# kept here on purpose: this kernel is shaped for Warp's CPU back end (32-voxel loop columns,
# no unrolling), those for the GPU; their results are tested against one float64 reference
@wp.kernel
def backproject_columns_cpu(
    projections: wp.array3d(dtype=wp.float32),  # (n_views, nv + 2, nu + 2), zero border
    matrices: wp.array2d(dtype=wp.float32),  # (n_views, 12)
    weights: wp.array(dtype=wp.float32),  # (n_views,)
    z_start: int,
    z_stop: int,
    y_start: int,
    volume_z0: int,  # grid plane held in volume[0]
    volume: wp.array3d(dtype=wp.float32),  # (planes, ny, nx), accumulated into
):
    kz, ky, ix = wp.tid()
    iy = y_start + ky
    z_first = z_start + kz * COLUMN
    x = float(ix)
    y = float(iy)
    z = float(z_first)
    # padded coordinates of samples that touch the detector lie in (0, n + 1)
    col_end = float(projections.shape[2] - 1)
    row_end = float(projections.shape[1] - 1)

    # continue each voxel's running sum, so that chunking the views does not change it
    acc = wp.vector(dtype=wp.float32, length=COLUMN)
    for k in range(COLUMN):
        if z_first + k < z_stop:
            acc[k] = volume[z_first + k - volume_z0, iy, ix]
    for view in range(matrices.shape[0]):
        p0 = matrices[view, 0] * x + matrices[view, 1] * y + matrices[view, 2] * z + matrices[view, 3]
        p1 = matrices[view, 4] * x + matrices[view, 5] * y + matrices[view, 6] * z + matrices[view, 7]
        p2 = matrices[view, 8] * x + matrices[view, 9] * y + matrices[view, 10] * z + matrices[view, 11]
        d0 = matrices[view, 2]
        d1 = matrices[view, 6]
        d2 = matrices[view, 10]
        weight = weights[view]
        if d0 == 0.0 and d2 == 0.0:
            # constant depth and detector column along the voxel column
            inv_w = 1.0 / p2
            col = p0 * inv_w + 1.0
            if col > 0.0 and col < col_end:
                ci = int(col)
                fc = col - float(ci)
                scale = weight * inv_w * inv_w
                left = scale * (1.0 - fc)
                right = scale * fc
                for k in range(COLUMN):
                    row = (p1 + float(k) * d1) * inv_w + 1.0
                    if row > 0.0 and row < row_end:
                        ri = int(row)
                        fr = row - float(ri)
                        top = left * projections[view, ri, ci] + right * projections[view, ri, ci + 1]
                        bottom = left * projections[view, ri + 1, ci] + right * projections[view, ri + 1, ci + 1]
                        acc[k] = acc[k] + ((1.0 - fr) * top + fr * bottom)
        else:
            # first the column's projections (a branch-free loop the compiler vectorises,
            # divides included), then the samples
            cols = wp.vector(dtype=wp.float32, length=COLUMN)
            rows = wp.vector(dtype=wp.float32, length=COLUMN)
            scales = wp.vector(dtype=wp.float32, length=COLUMN)
            for k in range(COLUMN):
                step = float(k)
                inv_w = 1.0 / (p2 + step * d2)
                cols[k] = (p0 + step * d0) * inv_w + 1.0
                rows[k] = (p1 + step * d1) * inv_w + 1.0
                scales[k] = weight * inv_w * inv_w
            for k in range(COLUMN):
                col = cols[k]
                row = rows[k]
                if col > 0.0 and col < col_end and row > 0.0 and row < row_end:
                    ci = int(col)
                    ri = int(row)
                    fc = col - float(ci)
                    fr = row - float(ri)
                    top = (1.0 - fc) * projections[view, ri, ci] + fc * projections[view, ri, ci + 1]
                    bottom = (1.0 - fc) * projections[view, ri + 1, ci] + fc * projections[view, ri + 1, ci + 1]
                    acc[k] = acc[k] + scales[k] * ((1.0 - fr) * top + fr * bottom)
    for k in range(COLUMN):
        if z_first + k < z_stop:
            volume[z_first + k - volume_z0, iy, ix] = acc[k]
