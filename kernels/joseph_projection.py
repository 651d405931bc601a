"""Joseph-type forward projection: trilinear samples on planes of each ray's dominant axis.

The integrand and its sum are those of ``kernels.projectors.raymarch_forward`` (the trilinear
interpolant of the voxels, zero outside, by the midpoint rule), but the samples lie on fixed
planes instead of at fixed fractions of each ray's chord: for the axis ``A`` along which the ray
runs fastest (largest ``|d_A|`` in edge-index units), the planes ``c_A = -0.5 + (m + 0.5) h``,
``m = 0 .. n_steps - 1``, ``h = (n_A + 1) / n_steps``, split the support ``[-0.5, n_A + 0.5]``
into ``n_steps`` equal steps, and every plane inside the ray's chord gives one sample of
weight ``h / |d_A|`` (parametric).  A ray that enters and leaves through the two faces normal
to ``A`` therefore gets exactly the ray-marcher's ``n_steps`` samples at the same points; a ray
clipped by the other faces gets the planes its chord crosses (fewer, at the same spacing).

Why planes: every thread of a launch samples the same plane at the same step (rays of one view
enter through the same face), so the volume can be stored with the plane axis slowest and the
in-plane axis along the detector row fastest, and neighbouring threads (neighbouring pixels of a
row) read neighbouring addresses.  ``pad_planes`` makes that copy: ``copy[c2 + 1, c1 + 1, c0 + 1]``
holds voxel ``(c0, c1, c2)`` in the ``(fast, middle, slow)`` axes of the plane axis (x planes:
``(y, z, x)``; y planes: ``(x, z, y)``; z planes: ``(x, y, z)``), with a one-voxel zero border,
so a sample reads its eight neighbours without a bounds test.  The weights are exact float32
(no texture unit); the ``float16`` copy rounds each voxel to 2^-11 relative.

``quads``: the copy holds, per plane, quads of the four in-plane neighbours
(``kernels.quad_backprojection.quads_from_padded`` with planes for views), so a sample is two
wide loads (16 bytes, 8 for float16), one per plane, instead of eight scalar ones, for four
times the memory.
"""

import functools

import warp as wp

from .projectors import _mm_length, _ray, _support_interval
from .quad_backprojection import halves_to_float, load_half_quad_raw, load_quad

wp.set_module_options({"enable_backward": False})


@functools.cache
def joseph_kernels(half: bool = False, quads: bool = False):
    """``(pad_planes, joseph_forward)`` for float32 copies, or float16 ones with ``half``; with
    ``quads`` the forward kernel reads quad copies (``pad_planes`` still makes the scalar
    float32 copy they are built from)."""
    value_type = wp.float16 if half else wp.float32
    pad_type = wp.float32 if quads else value_type
    copy_type = (wp.vec4h if half else wp.vec4) if quads else value_type

    @wp.kernel(module="unique", module_options={"enable_backward": False})
    def pad_planes(volume: wp.array3d(dtype=wp.float32), axis: int, copy: wp.array3d(dtype=pad_type)):
        """Voxel ``volume[z, y, x]`` into the zero-bordered plane copy of ``axis`` (0: x, 1: y, 2: z
        planes); ``copy`` must be zeroed, of shape ``(n_slow + 2, n_mid + 2, n_fast + 2)``."""
        z, y, x = wp.tid()
        value = pad_type(volume[z, y, x])
        if axis == 0:
            copy[x + 1, z + 1, y + 1] = value
        elif axis == 1:
            copy[y + 1, z + 1, x + 1] = value
        else:
            copy[z + 1, y + 1, x + 1] = value

    @wp.func
    def corner(copy: wp.array3d(dtype=copy_type), c2: int, c1: int, c0: int) -> float:
        return float(copy[c2, c1, c0])

    @wp.func
    def quad(copy: wp.array3d(dtype=copy_type), c2: int, c1: int, c0: int) -> wp.vec4:
        if wp.static(half):
            return halves_to_float(load_half_quad_raw(copy, c2, c1, c0))
        else:
            return load_quad(copy, c2, c1, c0)

    @wp.func
    def bilinear(q: wp.vec4, t0: float, t1: float) -> float:
        # q: (c1, c0), (c1, c0 + 1), (c1 + 1, c0), (c1 + 1, c0 + 1)
        near = q[0] + t0 * (q[1] - q[0])
        far = q[2] + t0 * (q[3] - q[2])
        return near + t1 * (far - near)

    @wp.func
    def lower_cell(c: float, n: int) -> int:
        # the interpolation cell's lower voxel, clamped to the support (float rounding at the
        # chord's ends can put a sample a hair outside; the zero border then weighs it ~0)
        return wp.clamp(int(wp.floor(c - 0.5)), -1, n - 1)

    @wp.func
    def trilinear_padded(copy: wp.array3d(dtype=copy_type), c0: float, c1: float, c2: float,
                         n0: int, n1: int, n2: int) -> float:
        i0 = lower_cell(c0, n0)
        i1 = lower_cell(c1, n1)
        i2 = lower_cell(c2, n2)
        t0 = c0 - 0.5 - float(i0)
        t1 = c1 - 0.5 - float(i1)
        t2 = c2 - 0.5 - float(i2)
        # stored one voxel in: voxel i at i + 1
        a = i0 + 1
        b = i1 + 1
        c = i2 + 1
        if wp.static(quads):
            p0 = bilinear(quad(copy, c, b, a), t0, t1)
            return p0 + t2 * (bilinear(quad(copy, c + 1, b, a), t0, t1) - p0)
        else:
            v000 = corner(copy, c, b, a)
            v001 = corner(copy, c, b, a + 1)
            v010 = corner(copy, c, b + 1, a)
            v011 = corner(copy, c, b + 1, a + 1)
            v100 = corner(copy, c + 1, b, a)
            v101 = corner(copy, c + 1, b, a + 1)
            v110 = corner(copy, c + 1, b + 1, a)
            v111 = corner(copy, c + 1, b + 1, a + 1)
            r00 = v000 + t0 * (v001 - v000)
            r01 = v010 + t0 * (v011 - v010)
            r10 = v100 + t0 * (v101 - v100)
            r11 = v110 + t0 * (v111 - v110)
            p0 = r00 + t1 * (r01 - r00)
            p1 = r10 + t1 * (r11 - r10)
            return p0 + t2 * (p1 - p0)

    @wp.func
    def march(copy: wp.array3d(dtype=copy_type), s0: float, s1: float, s2: float, d0: float, d1: float,
              d2: float, n0: int, n1: int, n2: int, a_min: float, a_max: float, n_steps: int) -> float:
        """Parametric-weighted sum of the samples on the planes of axis 2 inside ``[a_min, a_max]``."""
        h = float(n2 + 1) / float(n_steps)
        z_a = s2 + a_min * d2
        z_b = s2 + a_max * d2
        lo = wp.min(z_a, z_b)
        hi = wp.max(z_a, z_b)
        m_lo = wp.max(0, int(wp.ceil((lo + 0.5) / h - 0.5)))
        m_hi = wp.min(n_steps - 1, int(wp.floor((hi + 0.5) / h - 0.5)))
        inv = 1.0 / d2
        acc = float(0.0)
        for m in range(m_lo, m_hi + 1):
            c2 = -0.5 + (float(m) + 0.5) * h
            a = (c2 - s2) * inv
            acc += trilinear_padded(copy, s0 + a * d0, s1 + a * d1, c2, n0, n1, n2)
        return acc * h * wp.abs(inv)

    @wp.kernel(module="unique", module_options={"enable_backward": False})
    def joseph_forward(
        # x planes: (nx + 2, nz + 2, ny + 2); y: (ny + 2, nz + 2, nx + 2); z: (nz + 2, ny + 2, nx + 2)
        # (quads: one row and column fewer); a placeholder where an axis is not used
        copy_x: wp.array3d(dtype=copy_type),
        copy_y: wp.array3d(dtype=copy_type),
        copy_z: wp.array3d(dtype=copy_type),
        present: wp.vec3,  # 1.0 where that axis's copy is given, else 0.0
        shape: wp.vec3i,  # (nx, ny, nz)
        voxel_mm: wp.vec3,
        source: wp.array(dtype=wp.vec3),
        pixel0: wp.array(dtype=wp.vec3),
        u: wp.array(dtype=wp.vec3),
        v: wp.array(dtype=wp.vec3),
        n_steps: int,
        view_offset: int,
        out_offset: int,
        out: wp.array3d(dtype=float),
    ):
        """Line integral (mm x value) of pixel ``(j, i)`` of view ``view_offset + k``, written to
        ``out[out_offset + k, j, i]``.  The plane axis is the ray's dominant one among the copies
        given (``present``; ties go to the lower axis)."""
        k, j, i = wp.tid()
        view = view_offset + k
        s = source[view]
        d = _ray(source, pixel0, u, v, view, j, i)
        nx = shape[0]
        ny = shape[1]
        nz = shape[2]
        support = _support_interval(s, d, wp.vec3(float(nx), float(ny), float(nz)))
        acc = float(0.0)
        if support[0] < support[1]:
            # a copy that is not given scores -1: never chosen while another is
            score_x = wp.abs(d[0]) * present[0] - (1.0 - present[0])
            score_y = wp.abs(d[1]) * present[1] - (1.0 - present[1])
            score_z = wp.abs(d[2]) * present[2] - (1.0 - present[2])
            if score_x >= score_y and score_x >= score_z and d[0] != 0.0:
                acc = march(copy_x, s[1], s[2], s[0], d[1], d[2], d[0], ny, nz, nx, support[0], support[1], n_steps)
            elif score_y >= score_z and d[1] != 0.0:
                acc = march(copy_y, s[0], s[2], s[1], d[0], d[2], d[1], nx, nz, ny, support[0], support[1], n_steps)
            elif d[2] != 0.0:
                acc = march(copy_z, s[0], s[1], s[2], d[0], d[1], d[2], nx, ny, nz, support[0], support[1], n_steps)
        out[out_offset + k, j, i] = acc * _mm_length(d, voxel_mm)

    return pad_planes, joseph_forward
