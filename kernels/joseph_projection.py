"""Joseph-type forward projection: trilinear samples on planes of each ray's dominant axis.

The integrand and its sum are those of ``kernels.projectors.raymarch_forward`` (the trilinear
interpolant of the voxels, zero outside, by the midpoint rule), but the samples lie on fixed
planes instead of at fixed fractions of each ray's chord: for the axis ``A`` along which the ray
runs fastest (largest ``|d_A|`` in edge-index units), the planes ``c_A = -0.5 + (m + 0.5) h``,
``m = 0 .. n_steps - 1``, ``h = (n_A + 1) / n_steps``, split the support ``[-0.5, n_A + 0.5]``
into ``n_steps`` equal steps, and every plane inside the ray's chord gives one sample of
weight ``h / |d_A|`` (parametric).  ``n_steps = 0`` (:data:`VOXEL_CENTRES`) puts the planes on
the voxel centres instead, ``c_A = m + 0.5``, ``m = 0 .. n_A - 1``, ``h = 1``: ASTRA's cone
forward projector's rule, closer to the line integrals of the object the voxels sample than the
equal steps over the support (whose planes drift off the centres; ``benchmarks/probe_joseph_planes.py``).  A ray that enters and leaves through the two faces normal
to ``A`` therefore gets exactly the ray-marcher's ``n_steps`` samples at the same points; a ray
clipped by the other faces gets the planes its chord crosses (fewer, at the same spacing).

Why planes: every thread of a launch samples the same plane at the same step (rays of one view
enter through the same face), so the volume can be stored with the plane axis slowest and the
in-plane axis along the detector row fastest, and neighbouring threads (neighbouring pixels of a
row) read neighbouring addresses.  ``pad_planes`` makes that copy: ``copy[c2 + 2, c1 + 2, c0 + 2]``
holds voxel ``(c0, c1, c2)`` in the ``(fast, middle, slow)`` axes of the plane axis (x planes:
``(y, z, x)``; y planes: ``(x, z, y)``; z planes: ``(x, y, z)``), with a two-voxel zero border
(one for the support's half voxel, one for float rounding at the chord's ends), so a sample
reads its eight neighbours without a bounds test or clamp, by one address computation
(:func:`load_cell` and friends: the in-plane neighbour is the next element, the next row and
plane a stride away).  The weights are exact float32
(no texture unit); the ``float16`` copy rounds each voxel to 2^-11 relative.

``quads``: the copy holds, per plane, quads of the four in-plane neighbours
(``kernels.quad_backprojection.quads_from_padded`` with planes for views), so a sample is two
wide loads (16 bytes, 8 for float16), one per plane, instead of eight scalar ones, for four
times the memory.
"""

import functools

import warp as wp

from .projectors import RayGeometry, _mm_length, _ray, _support_interval

wp.set_module_options({"enable_backward": False})

# Zero voxels around the copy on every side: the support's half voxel needs one (the interpolant
# reaches voxel -1 and n), and float rounding at the chord's ends may step a hair beyond it.
BORDER = 2
# n_steps value of the voxel-centre planes (one sample per voxel-centre plane of the ray's axis)
VOXEL_CENTRES = 0

vec8 = wp.types.vector(length=8, dtype=wp.float32)

# The cell's eight voxels in the order (plane, row, column) = (c, b, a), (c, b, a + 1),
# (c, b + 1, a), (c, b + 1, a + 1), then the same in plane c + 1.  The plane offset is 64-bit (a
# 1024^3 copy is 4 GB), the offset within a plane 32-bit (a plane's bytes, strides[0], must fit
# 32 bits: checked by the caller).
_CELL_ADDRESS = """
// indices are >= 0 (the border), so unsigned arithmetic: no sign extension in the 64-bit part
const unsigned long long plane = static_cast<unsigned int>(a.strides[0]);
const unsigned int row = static_cast<unsigned int>(a.strides[1]);
const char* p = reinterpret_cast<const char*>(a.data) + static_cast<unsigned int>(c) * plane
                + (static_cast<unsigned int>(b) * row + static_cast<unsigned int>(col) * static_cast<unsigned int>(a.strides[2]));
"""

_LOAD_CELL = _CELL_ADDRESS + """
const float* v0 = reinterpret_cast<const float*>(p);
const float* v1 = reinterpret_cast<const float*>(p + row);
const float* v2 = reinterpret_cast<const float*>(p + plane);
const float* v3 = reinterpret_cast<const float*>(p + plane + row);
#if defined(__CUDA_ARCH__)
wp::vec_t<8, wp::float32> r;
r.c[0] = __ldg(v0);
r.c[1] = __ldg(v0 + 1);
r.c[2] = __ldg(v1);
r.c[3] = __ldg(v1 + 1);
r.c[4] = __ldg(v2);
r.c[5] = __ldg(v2 + 1);
r.c[6] = __ldg(v3);
r.c[7] = __ldg(v3 + 1);
return r;
#else
wp::vec_t<8, wp::float32> r;
r.c[0] = v0[0];
r.c[1] = v0[1];
r.c[2] = v1[0];
r.c[3] = v1[1];
r.c[4] = v2[0];
r.c[5] = v2[1];
r.c[6] = v3[0];
r.c[7] = v3[1];
return r;
#endif
"""

_LOAD_CELL_HALF = _CELL_ADDRESS + """
const wp::half* v0 = reinterpret_cast<const wp::half*>(p);
const wp::half* v1 = reinterpret_cast<const wp::half*>(p + row);
const wp::half* v2 = reinterpret_cast<const wp::half*>(p + plane);
const wp::half* v3 = reinterpret_cast<const wp::half*>(p + plane + row);
wp::vec_t<8, wp::float32> r;
r.c[0] = wp::half_to_float(v0[0]);
r.c[1] = wp::half_to_float(v0[1]);
r.c[2] = wp::half_to_float(v1[0]);
r.c[3] = wp::half_to_float(v1[1]);
r.c[4] = wp::half_to_float(v2[0]);
r.c[5] = wp::half_to_float(v2[1]);
r.c[6] = wp::half_to_float(v3[0]);
r.c[7] = wp::half_to_float(v3[1]);
return r;
"""

# quads: element (c, b, a) holds voxels (b, a), (b, a + 1), (b + 1, a), (b + 1, a + 1) of plane c
_LOAD_CELL_QUADS = _CELL_ADDRESS + """
#if defined(__CUDA_ARCH__)
const float4 q0 = __ldg(reinterpret_cast<const float4*>(p));
const float4 q1 = __ldg(reinterpret_cast<const float4*>(p + plane));
const float q[8] = {q0.x, q0.y, q0.z, q0.w, q1.x, q1.y, q1.z, q1.w};
#else
const float* q0 = reinterpret_cast<const float*>(p);
const float* q1 = reinterpret_cast<const float*>(p + plane);
const float q[8] = {q0[0], q0[1], q0[2], q0[3], q1[0], q1[1], q1[2], q1[3]};
#endif
wp::vec_t<8, wp::float32> r;
for (int i = 0; i < 8; ++i) r.c[i] = q[i];
return r;
"""

_LOAD_CELL_HALF_QUADS = _CELL_ADDRESS + """
#if defined(__CUDA_ARCH__)
const uint2 r0 = __ldg(reinterpret_cast<const uint2*>(p));
const uint2 r1 = __ldg(reinterpret_cast<const uint2*>(p + plane));
const wp::uint32 words[4] = {r0.x, r0.y, r1.x, r1.y};
#else
const wp::uint32* r0 = reinterpret_cast<const wp::uint32*>(p);
const wp::uint32* r1 = reinterpret_cast<const wp::uint32*>(p + plane);
const wp::uint32 words[4] = {r0[0], r0[1], r1[0], r1[1]};
#endif
const wp::half* h = reinterpret_cast<const wp::half*>(words);
wp::vec_t<8, wp::float32> r;
for (int i = 0; i < 8; ++i) r.c[i] = wp::half_to_float(h[i]);
return r;
"""


@wp.func_native(_LOAD_CELL)
def load_cell(a: wp.array3d(dtype=wp.float32), c: int, b: int, col: int) -> vec8:
    """The eight voxels of the cell whose lowest corner is ``a[c, b, col]`` (contiguous rows)."""
    ...


@wp.func_native(_LOAD_CELL_HALF)
def load_cell_half(a: wp.array3d(dtype=wp.float16), c: int, b: int, col: int) -> vec8:
    """:func:`load_cell` of a float16 copy, as float32."""
    ...


@wp.func_native(_LOAD_CELL_QUADS)
def load_cell_quads(a: wp.array3d(dtype=wp.vec4), c: int, b: int, col: int) -> vec8:
    """The cell from quads ``a[c, b, col]`` and ``a[c + 1, b, col]``: two 16-byte loads."""
    ...


@wp.func_native(_LOAD_CELL_HALF_QUADS)
def load_cell_half_quads(a: wp.array3d(dtype=wp.vec4h), c: int, b: int, col: int) -> vec8:
    """:func:`load_cell_quads` of float16 quads (two 8-byte loads), as float32."""
    ...


@wp.struct
class PlaneWalk:
    """A ray's samples on the planes of its axis 2 (the permuted axes of a plane copy): sample
    ``m`` in ``[m_lo, m_hi]`` lies at copy cell coordinates ``e + m g`` (position - 0.5 +
    BORDER, so the cell is ``floor()``) and at edge-index point ``origin + m step``; ``weight``
    is each sample's parametric length."""

    m_lo: int
    m_hi: int
    e: wp.vec3
    g: wp.vec3
    origin: wp.vec3
    step: wp.vec3
    weight: float


@wp.func
def plane_walk(s: wp.vec3, d: wp.vec3, s0: float, s1: float, s2: float, d0: float, d1: float, d2: float, n2: int,
               a_min: float, a_max: float, n_steps: int) -> PlaneWalk:
    """The walk of the ray ``s + a d`` (``(s0, s1, s2)``, ``(d0, d1, d2)``: the same in the copy's
    axes) over the planes ``c2 = c_first + m h`` inside its chord ``[a_min, a_max]``:
    ``c_first = -0.5 + h / 2``, ``h = (n2 + 1) / n_steps``, ``m < n_steps`` for ``n_steps > 0``;
    the voxel-centre planes ``c_first = 0.5``, ``h = 1``, ``m < n2`` for ``n_steps = 0``
    (:data:`VOXEL_CENTRES`)."""
    h = 1.0
    c_first = 0.5
    n_planes = n2
    if n_steps > 0:
        h = float(n2 + 1) / float(n_steps)
        c_first = 0.5 * h - 0.5
        n_planes = n_steps
    z_a = s2 + a_min * d2
    z_b = s2 + a_max * d2
    lo = wp.min(z_a, z_b)
    hi = wp.max(z_a, z_b)
    inv = 1.0 / d2
    # sample m on plane c2 at a = (c2 - s2) / d2 = a0 + m h / d2: linear in m
    a0 = (c_first - s2) * inv
    walk = PlaneWalk()
    walk.m_lo = wp.max(0, int(wp.ceil((lo - c_first) / h)))
    walk.m_hi = wp.min(n_planes - 1, int(wp.floor((hi - c_first) / h)))
    walk.e = wp.vec3(s0 - 0.5 + float(BORDER) + a0 * d0, s1 - 0.5 + float(BORDER) + a0 * d1,
                     c_first - 0.5 + float(BORDER))
    walk.g = wp.vec3(h * inv * d0, h * inv * d1, h)
    walk.origin = s + a0 * d
    walk.step = (h * inv) * d
    walk.weight = h * wp.abs(inv)
    return walk


@wp.func
def plane_axis(d: wp.vec3, present: wp.vec3) -> int:
    """The ray's dominant axis among the copies given (``present``; ties go to the lower axis),
    or -1 when the ray runs parallel to the planes of every copy given (never an axis whose
    copy is a placeholder)."""
    # a copy that is not given scores -1: never chosen while another is
    score_x = wp.abs(d[0]) * present[0] - (1.0 - present[0])
    score_y = wp.abs(d[1]) * present[1] - (1.0 - present[1])
    score_z = wp.abs(d[2]) * present[2] - (1.0 - present[2])
    axis = 2
    best = score_z
    if score_x >= score_y and score_x >= score_z:
        axis = 0
        best = score_x
    elif score_y >= score_z:
        axis = 1
        best = score_y
    if best > 0.0:
        return axis
    return -1


@wp.func
def axis_walk(s: wp.vec3, d: wp.vec3, axis: int, shape: wp.vec3i, support: wp.vec2, n_steps: int) -> PlaneWalk:
    """:func:`plane_walk` over the planes of ``axis`` (0: x, 1: y, 2: z; :func:`plane_axis`),
    in the axis order of that axis's copy (x planes: ``(y, z, x)``; y: ``(x, z, y)``; z:
    ``(x, y, z)``), inside the chord ``support``."""
    if axis == 0:
        return plane_walk(s, d, s[1], s[2], s[0], d[1], d[2], d[0], shape[0], support[0], support[1], n_steps)
    if axis == 1:
        return plane_walk(s, d, s[0], s[2], s[1], d[0], d[2], d[1], shape[1], support[0], support[1], n_steps)
    return plane_walk(s, d, s[0], s[1], s[2], d[0], d[1], d[2], shape[2], support[0], support[1], n_steps)


@functools.cache
def joseph_kernels(half: bool = False, quads: bool = False, texture: bool = False):
    """``(pad_planes, joseph_forward)`` for float32 copies, or float16 ones with ``half``; with
    ``quads`` the forward kernel reads quad copies (``pad_planes`` still makes the scalar
    float32 copy they are built from: ``kernels.quad_backprojection.quads_from_padded`` /
    ``half_quads_from_padded`` with planes for views).

    ``texture``: the forward kernel takes the volume's 3-D texture as well (first argument) and
    takes every other sample (m - m_lo even) from the texture unit's trilinear filter, the
    others from the copy: the texture unit and the arithmetic units then share the work (the
    texture's samples carry its 8-bit weights, so the sum is approximate)."""
    value_type = wp.float16 if half else wp.float32
    pad_type = wp.float32 if quads else value_type
    copy_type = (wp.vec4h if half else wp.vec4) if quads else value_type
    cell_loader = {(False, False): load_cell, (True, False): load_cell_half, (False, True): load_cell_quads,
                   (True, True): load_cell_half_quads}[(half, quads)]

    @wp.kernel(module="unique", module_options={"enable_backward": False})
    def pad_planes(volume: wp.array3d(dtype=wp.float32), z_offset: int, axis: int, copy: wp.array3d(dtype=pad_type)):
        """Voxel ``volume[k, y, x]`` (grid plane ``z = z_offset + k``: the volume may come in
        z-slabs) into the zero-bordered plane copy of ``axis`` (0: x, 1: y, 2: z planes);
        ``copy`` must be zeroed, of shape ``(n_slow, n_mid, n_fast) + 2 BORDER``."""
        k, y, x = wp.tid()
        z = z_offset + k
        value = pad_type(volume[k, y, x])
        if axis == 0:
            copy[x + BORDER, z + BORDER, y + BORDER] = value
        elif axis == 1:
            copy[y + BORDER, z + BORDER, x + BORDER] = value
        else:
            copy[z + BORDER, y + BORDER, x + BORDER] = value

    @wp.func
    def soft_sample(copy: wp.array3d(dtype=copy_type), c: wp.vec3) -> float:
        """Trilinear value at copy cell coordinates ``c`` (position - 0.5 + BORDER)."""
        fx = wp.floor(c[0])
        fy = wp.floor(c[1])
        fz = wp.floor(c[2])
        t0 = c[0] - fx
        t1 = c[1] - fy
        t2 = c[2] - fz
        v = cell_loader(copy, int(fz), int(fy), int(fx))
        r00 = v[0] + t0 * (v[1] - v[0])
        r01 = v[2] + t0 * (v[3] - v[2])
        r10 = v[4] + t0 * (v[5] - v[4])
        r11 = v[6] + t0 * (v[7] - v[6])
        p0 = r00 + t1 * (r01 - r00)
        p1 = r10 + t1 * (r11 - r10)
        return p0 + t2 * (p1 - p0)

    @wp.func
    def march(copy: wp.array3d(dtype=copy_type), walk: PlaneWalk) -> float:
        """Parametric-weighted sum of the walk's samples."""
        acc = float(0.0)
        for m in range(walk.m_lo, walk.m_hi + 1):
            acc += soft_sample(copy, walk.e + float(m) * walk.g)
        return acc * walk.weight

    @wp.func
    def march_mixed(volume: wp.Texture3D, copy: wp.array3d(dtype=copy_type), walk: PlaneWalk) -> float:
        """:func:`march` with samples ``m_lo, m_lo + 2, ...`` from the texture (edge-index
        coordinates: its texel centres are the voxel centres) and the others from the copy."""
        acc = float(0.0)
        m = walk.m_lo
        while m < walk.m_hi:
            mf = float(m)
            acc += wp.texture_sample(volume, walk.origin + mf * walk.step, dtype=float)
            acc += soft_sample(copy, walk.e + (mf + 1.0) * walk.g)
            m += 2
        if m == walk.m_hi:
            acc += wp.texture_sample(volume, walk.origin + float(m) * walk.step, dtype=float)
        return acc * walk.weight

    @wp.kernel(module="unique", module_options={"enable_backward": False})
    def joseph_forward(
        # x planes: (nx, nz, ny) + 2 BORDER; y: (ny, nz, nx) + 2 BORDER; z: (nz, ny, nx) + 2 BORDER
        # (quads: one row and column fewer); a placeholder where an axis is not used
        copy_x: wp.array3d(dtype=copy_type),
        copy_y: wp.array3d(dtype=copy_type),
        copy_z: wp.array3d(dtype=copy_type),
        present: wp.vec3,  # 1.0 where that axis's copy is given, else 0.0
        shape: wp.vec3i,  # (nx, ny, nz)
        rays: RayGeometry,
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
        s = rays.source[view]
        d = _ray(rays, view, j, i)
        support = _support_interval(s, d, wp.vec3(float(shape[0]), float(shape[1]), float(shape[2])))
        acc = float(0.0)
        if support[0] < support[1]:
            axis = plane_axis(d, present)
            if axis >= 0:
                walk = axis_walk(s, d, axis, shape, support, n_steps)
                if axis == 0:
                    acc = march(copy_x, walk)
                elif axis == 1:
                    acc = march(copy_y, walk)
                else:
                    acc = march(copy_z, walk)
        out[out_offset + k, j, i] = acc * _mm_length(d, rays.voxel_mm)

    # a kernel of its own (not a flag of joseph_forward): Warp kernels take typed arguments, and
    # this one takes the texture too; the entry lines (ray, support, plane axis) are the same
    @wp.kernel(module="unique", module_options={"enable_backward": False})
    def joseph_forward_mixed(
        volume: wp.Texture3D,  # (nz, ny, nx), LINEAR, BORDER, unnormalised coordinates
        copy_x: wp.array3d(dtype=copy_type),
        copy_y: wp.array3d(dtype=copy_type),
        copy_z: wp.array3d(dtype=copy_type),
        present: wp.vec3,
        shape: wp.vec3i,
        rays: RayGeometry,
        n_steps: int,
        view_offset: int,
        out_offset: int,
        out: wp.array3d(dtype=float),
    ):
        """:func:`joseph_forward` with every other sample from the texture ``volume``."""
        k, j, i = wp.tid()
        view = view_offset + k
        s = rays.source[view]
        d = _ray(rays, view, j, i)
        support = _support_interval(s, d, wp.vec3(float(shape[0]), float(shape[1]), float(shape[2])))
        acc = float(0.0)
        if support[0] < support[1]:
            axis = plane_axis(d, present)
            if axis >= 0:
                walk = axis_walk(s, d, axis, shape, support, n_steps)
                if axis == 0:
                    acc = march_mixed(volume, copy_x, walk)
                elif axis == 1:
                    acc = march_mixed(volume, copy_y, walk)
                else:
                    acc = march_mixed(volume, copy_z, walk)
        out[out_offset + k, j, i] = acc * _mm_length(d, rays.voxel_mm)

    return pad_planes, joseph_forward_mixed if texture else joseph_forward


# -- the matched backprojection ---------------------------------------------------------------------
@wp.func
def scatter_row(copy: wp.array3d(dtype=wp.float32), p: int, b: int, a: int, t0: float, w: float):
    """Adds ``w`` times the weights ``(1 - t0, t0)`` to the row's two voxels ``a``, ``a + 1``."""
    wp.atomic_add(copy, p, b, a, w * (1.0 - t0))
    wp.atomic_add(copy, p, b, a + 1, w * t0)


@wp.func
def scatter_sample(copy: wp.array3d(dtype=wp.float32), c: wp.vec3, value: float):
    """Adds ``value`` times the trilinear weights at copy cell coordinates ``c`` to the cell's
    eight voxels: the transpose of ``soft_sample`` (same cell, same weights)."""
    fx = wp.floor(c[0])
    fy = wp.floor(c[1])
    fz = wp.floor(c[2])
    t0 = c[0] - fx
    t1 = c[1] - fy
    t2 = c[2] - fz
    a = int(fx)
    b = int(fy)
    p = int(fz)
    w0 = value * (1.0 - t2)
    w1 = value * t2
    scatter_row(copy, p, b, a, t0, w0 * (1.0 - t1))
    scatter_row(copy, p, b + 1, a, t0, w0 * t1)
    scatter_row(copy, p + 1, b, a, t0, w1 * (1.0 - t1))
    scatter_row(copy, p + 1, b + 1, a, t0, w1 * t1)


@wp.func
def scatter_sample_owned(copy: wp.array3d(dtype=wp.float32), c: wp.vec3, value: float, owned: wp.vec4i):
    """:func:`scatter_sample` writing only the voxels in the copy's planes ``[owned[0],
    owned[1])`` and rows ``[owned[2], owned[3])`` (a launch's share of the copy; the others are
    not touched, not even by adding zero, so launches owning disjoint shares may run at once)."""
    fx = wp.floor(c[0])
    fy = wp.floor(c[1])
    fz = wp.floor(c[2])
    t0 = c[0] - fx
    t1 = c[1] - fy
    t2 = c[2] - fz
    a = int(fx)
    b = int(fy)
    p = int(fz)
    row_b = b >= owned[2] and b < owned[3]
    row_b1 = b + 1 >= owned[2] and b + 1 < owned[3]
    if p >= owned[0] and p < owned[1]:
        w = value * (1.0 - t2)
        if row_b:
            scatter_row(copy, p, b, a, t0, w * (1.0 - t1))
        if row_b1:
            scatter_row(copy, p, b + 1, a, t0, w * t1)
    if p + 1 >= owned[0] and p + 1 < owned[1]:
        w = value * t2
        if row_b:
            scatter_row(copy, p + 1, b, a, t0, w * (1.0 - t1))
        if row_b1:
            scatter_row(copy, p + 1, b + 1, a, t0, w * t1)


@wp.func
def sample_range(e: float, g: float, low: float, high: float, m_lo: int, m_hi: int) -> wp.vec2i:
    """The samples ``m`` in ``[m_lo, m_hi]`` whose coordinate ``e + m g`` lies in
    ``[low, high]`` (an empty range is ``(m_hi + 1, m_hi)``)."""
    empty = wp.vec2i(m_hi + 1, m_hi)
    if low > high:
        return empty
    if wp.abs(g) > 1.0e-20:
        m_a = (low - e) / g
        m_b = (high - e) / g
        # in float before int: a near-zero g gives huge quotients
        first = wp.max(float(m_lo), wp.ceil(wp.min(m_a, m_b)))
        last = wp.min(float(m_hi), wp.floor(wp.max(m_a, m_b)))
        if first <= last:
            return wp.vec2i(int(first), int(last))
        return empty
    if e >= low and e <= high:
        return wp.vec2i(m_lo, m_hi)
    return empty


@wp.func
def scatter_walk(copy: wp.array3d(dtype=wp.float32), walk: PlaneWalk, value: float, axis: int, lo: int, hi: int):
    """The transpose of ``march``: ``value`` times each sample's weight spread over its cell,
    writing only the copy's z-indices ``[lo, hi)`` (its slow axis for z planes, its middle one
    for x and y planes) and walking only the samples whose cells touch them."""
    w = value * walk.weight
    e = walk.e[1]
    g = walk.g[1]
    owned = wp.vec4i(0, 1 << 30, lo, hi)
    if axis == 2:
        e = walk.e[2]
        g = walk.g[2]
        owned = wp.vec4i(lo, hi, 0, 1 << 30)
    # the cell floor(e + m g) touches [lo, hi) iff e + m g lies in [lo - 1, hi), and lies inside
    # it iff e + m g lies in [lo, hi - 1); both taken a cell wider / narrower against rounding,
    # the exact test is scatter_sample_owned's
    touching = sample_range(e, g, float(lo) - 2.0, float(hi) + 1.0, walk.m_lo, walk.m_hi)
    inside = sample_range(e, g, float(lo) + 1.0, float(hi) - 3.0, touching[0], touching[1])
    if inside[0] > inside[1]:
        inside = wp.vec2i(touching[1] + 1, touching[1])
    for m in range(touching[0], inside[0]):
        scatter_sample_owned(copy, walk.e + float(m) * walk.g, w, owned)
    for m in range(inside[0], inside[1] + 1):
        scatter_sample(copy, walk.e + float(m) * walk.g, w)
    for m in range(inside[1] + 1, touching[1] + 1):
        scatter_sample_owned(copy, walk.e + float(m) * walk.g, w, owned)


@wp.kernel
def joseph_adjoint(
    projections: wp.array3d(dtype=float),  # (views of this launch, nv, nu)
    present: wp.vec3,
    shape: wp.vec3i,  # (nx, ny, nz)
    rays: RayGeometry,
    n_steps: int,
    view_offset: int,
    z_lo: int,  # this launch writes the volume's z-slices [z_lo, z_hi) of the copies
    z_hi: int,
    copy_x: wp.array3d(dtype=wp.float32),  # zeroed accumulators shaped like joseph_forward's copies
    copy_y: wp.array3d(dtype=wp.float32),
    copy_z: wp.array3d(dtype=wp.float32),
):
    """The exact transpose of ``joseph_forward`` (float32 copies): pixel ``(j, i)`` of view
    ``view_offset + k`` spread along its ray into the plane copy of its axis (atomic adds;
    :func:`unpad_planes` then adds the copies into the volume).  Only the copies' elements of the
    volume's z-slices ``[z_lo, z_hi)`` are written, and only the samples whose cells touch them
    are taken, so launches on disjoint z-ranges may run at once on one set of copies (the
    borders, which :func:`unpad_planes` discards, are never written)."""
    k, j, i = wp.tid()
    view = view_offset + k
    s = rays.source[view]
    d = _ray(rays, view, j, i)
    support = _support_interval(s, d, wp.vec3(float(shape[0]), float(shape[1]), float(shape[2])))
    if support[0] < support[1]:
        value = projections[k, j, i] * _mm_length(d, rays.voxel_mm)
        axis = plane_axis(d, present)
        if axis >= 0:
            walk = axis_walk(s, d, axis, shape, support, n_steps)
            lo = z_lo + BORDER
            hi = z_hi + BORDER
            if axis == 0:
                scatter_walk(copy_x, walk, value, axis, lo, hi)
            elif axis == 1:
                scatter_walk(copy_y, walk, value, axis, lo, hi)
            else:
                scatter_walk(copy_z, walk, value, axis, lo, hi)


@wp.kernel
def unpad_planes(copy: wp.array3d(dtype=wp.float32), axis: int, volume: wp.array3d(dtype=wp.float32)):
    """Adds the plane copy of ``axis`` (the layout of ``pad_planes``; its border discarded: the
    forward projector reads zeros there) into ``volume[z, y, x]``."""
    z, y, x = wp.tid()
    if axis == 0:
        volume[z, y, x] += copy[x + BORDER, z + BORDER, y + BORDER]
    elif axis == 1:
        volume[z, y, x] += copy[y + BORDER, z + BORDER, x + BORDER]
    else:
        volume[z, y, x] += copy[z + BORDER, y + BORDER, x + BORDER]
