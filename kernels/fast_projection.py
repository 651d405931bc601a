"""Forward projection by ray-marching with the texture unit's trilinear filter.

Same sum as ``kernels.projectors.raymarch_forward`` (midpoint rule, ``n_steps`` equal steps over
the ray's chord through the interpolant's support box, edge-index coordinates), but each sample
is one hardware-filtered fetch from a 3-D texture of the volume: texel ``(ix, iy, iz)`` is
centred at ``(ix + 0.5, iy + 0.5, iz + 0.5)``, exactly the edge-index voxel centre, and BORDER
addressing gives zero outside the volume.  On CUDA the interpolation weights have 8 fractional
bits, so the result is approximate (the benchmark reports its error against the exact kernel);
on the CPU Warp filters in software.  The texture may hold float16 texels (``to_half``): half
the bytes per fetch (whether that is faster on a card is for the benchmark to show), for a
storage rounding of up to 2^-11 relative.
"""

import warp as wp

from .projectors import RayGeometry, _mm_length, _ray, _ray_steps, _support_interval

wp.set_module_options({"enable_backward": False})


# its own kernel beside kernels.projectors.raymarch_forward (the texture argument and sampler
# differ; Warp kernels take typed arguments): the entry lines (ray, support, steps) are the same
@wp.kernel
def raymarch_forward_texture(
    volume: wp.Texture3D,  # (nz, ny, nx) data, LINEAR, BORDER, unnormalised coordinates
    shape_xyz: wp.vec3,  # (nx, ny, nz)
    rays: RayGeometry,
    n_steps: int,
    step_mm: float,
    view_offset: int,
    out_offset: int,
    out: wp.array3d(dtype=float),
):
    k, j, i = wp.tid()
    view = view_offset + k
    s = rays.source[view]
    d = _ray(rays, view, j, i)
    support = _support_interval(s, d, shape_xyz)
    a_min = support[0]
    a_max = support[1]
    acc = float(0.0)
    if a_min < a_max:
        n = _ray_steps(n_steps, step_mm, (a_max - a_min) * _mm_length(d, rays.voxel_mm))
        step = (a_max - a_min) / float(n)
        p = s + (a_min + 0.5 * step) * d
        dp = step * d
        for m in range(n):
            acc += wp.texture_sample(volume, p, dtype=float)
            p = p + dp
        acc = acc * step
    out[out_offset + k, j, i] = acc * _mm_length(d, rays.voxel_mm)


@wp.kernel
def to_half(values: wp.array3d(dtype=wp.float32), out: wp.array3d(dtype=wp.float16)):
    """``out = float16(values)`` (round to nearest), for a half-precision texture."""
    k, j, i = wp.tid()
    out[k, j, i] = wp.float16(values[k, j, i])
