"""Voxel-driven FDK backprojection for CUDA from a stack of pixel quads.

The bilinear sample at detector point ``(col, row)`` needs the four pixels around it.  Here
they come in one load: ``quads[k, r, c]`` holds pixels ``(r, c), (r, c + 1), (r + 1, c),
(r + 1, c + 1)`` of view ``k`` of the zero-bordered stack ``(n_views, nv + 2, nu + 2)``
(:func:`quads_from_padded`), so a sample needs one address computation instead of four and
one 16-byte load (8 bytes for the half-precision stack) instead of four 4-byte ones.  The
interpolation is done in float32 arithmetic with exact weights, as in
:func:`kernels.fast_backprojection.backproject_columns_padded`: this is an exact path (the
texture unit's 8-bit weights are not used).  ``fast_math``: ``1 / w`` is the hardware
reciprocal (about 1 ulp), far below the 1e-3 the path must keep.

Per thread: a column of ``column`` voxels along z at one (x, y); per view the column's
projection is computed once and advanced by the matrix's z column per voxel.  When a view's
matrix has ``M[0, 2] == M[2, 2] == 0`` (the detector column and depth do not change along z,
as in every circular scan about the z axis with detector rows along z;
``cbct.fdk._zero_negligible_z_steps`` sets float noise there to exact zeros), ``1 / w``, the
column index and its weight, and ``weight / w^2`` are computed once per column and view and
only the row moves: the same sum, fewer operations.  The branch is on per-view data, the same
for every thread of a launch, so it never diverges.

Variants (:func:`backproject_quads_kernel`): ``clamped`` clamps each sample's row (and, on the
general path, column) into the zero border instead of testing it, so the column's loads carry
no branch and are all issued before the first result is used (sm_90 SASS of the float16
kernel: 22 instructions per sample instead of 26, and no per-sample branch); ``packed`` stores
the float16 quad as two column pairs and interpolates along the detector row in f16x2
arithmetic (one subtract and one FMA for both rows; 18 instructions per sample), which adds
one float16 rounding of the row-interpolated pair (about 2.4x the float16 kernel's error: on a
128^3 x 90-view problem 5.7e-4 vs 2.4e-4 of the float64 reference, on the CPU's emulation).

Threads are mapped to 32 x 8 tiles of (x, y) so a warp samples a compact patch of the detector
whatever the view direction (consecutive x alone spread over the detector when the rays run
along y).

``matrices[k, r]`` is row ``r`` of view ``k``'s 3x4 matrix acting on voxel indices
``(ix, iy, iz, 1)`` and giving ``(i w, j w, w)`` in pixel indices; ``weights[k]`` the view
weight; the kernel adds ``weights[k] / w^2 * p(i, j)`` into voxel ``(z, y, x)`` for ``z`` in
``[z_start, z_stop)``, stored at ``volume[z - volume_z0, y, x]``, continuing each voxel's
running sum (chunks of views give the numbers of one launch).
"""

import functools

import warp as wp

wp.set_module_options({"enable_backward": False})

TILE_X = 32
TILE_Y = 8

# Warp reads a vec4 element as four 4-byte loads (its vectors are 4-byte aligned); these read it
# with one 16-byte load (8-byte for vec4h) on CUDA.  Arrays from Warp's allocator start 256-byte
# aligned and a quad row is (nu + 1) quads, so every element is 16- (8-) byte aligned.
_ADDRESS = """
// the view's offset in 64 bits (a 360-view stack of 1015 x 375 quads is 2.2 GB, past int32),
// the offset within one view (a few MB) in 32 bits: cheaper, and the same in every sample
const char* p = reinterpret_cast<const char*>(a.data) + static_cast<long long>(k) * a.strides[0]
                + (r * a.strides[1] + c * a.strides[2]);
"""

_WIDE_LOAD = _ADDRESS + """
#if defined(__CUDA_ARCH__)
const float4 q = __ldg(reinterpret_cast<const float4*>(p));
return wp::vec_t<4, wp::float32>(q.x, q.y, q.z, q.w);
#else
const float* q = reinterpret_cast<const float*>(p);
return wp::vec_t<4, wp::float32>(q[0], q[1], q[2], q[3]);
#endif
"""

_RAW_LOAD_HALF = _ADDRESS + """
#if defined(__CUDA_ARCH__)
const uint2 raw = __ldg(reinterpret_cast<const uint2*>(p));
return wp::vec_t<2, wp::uint32>(raw.x, raw.y);
#else
const wp::uint32* q = reinterpret_cast<const wp::uint32*>(p);
return wp::vec_t<2, wp::uint32>(q[0], q[1]);
#endif
"""

_HALVES_TO_FLOAT = """
const wp::uint32 words[2] = {raw[0], raw[1]};
const wp::half* q = reinterpret_cast<const wp::half*>(words);
return wp::vec_t<4, wp::float32>(wp::half_to_float(q[0]), wp::half_to_float(q[1]), wp::half_to_float(q[2]),
                                 wp::half_to_float(q[3]));
"""


# Packed variant: the quad stored as two column pairs, word 0 = (p(r, c), p(r + 1, c)), word 1 =
# (p(r, c + 1), p(r + 1, c + 1)), so that the interpolation along the detector row is one
# f16x2 subtract and one f16x2 FMA for both rows at once; the result is widened to float32
# and interpolated between the rows there.  (The CPU build emulates the f16x2 rounding.)
_PACKED_LERP = """
#if defined(__CUDA_ARCH__)
unsigned int diff, pair;
asm("sub.rn.f16x2 %0, %1, %2;" : "=r"(diff) : "r"(raw[1]), "r"(raw[0]));
asm("fma.rn.f16x2 %0, %1, %2, %3;" : "=r"(pair) : "r"(fc2), "r"(diff), "r"(raw[0]));
const wp::half* h = reinterpret_cast<const wp::half*>(&pair);
const float top = wp::half_to_float(h[0]);
const float bottom = wp::half_to_float(h[1]);
#else
const wp::uint32 words[2] = {raw[0], raw[1]};
const wp::half* q = reinterpret_cast<const wp::half*>(words);
const wp::half* f = reinterpret_cast<const wp::half*>(&fc2);
const float fch = wp::half_to_float(f[0]);
float pair[2];
for (int i = 0; i < 2; ++i) {
    const float d = wp::half_to_float(wp::float_to_half(wp::half_to_float(q[2 + i]) - wp::half_to_float(q[i])));
    pair[i] = wp::half_to_float(wp::float_to_half(fmaf(fch, d, wp::half_to_float(q[i]))));
}
const float top = pair[0];
const float bottom = pair[1];
#endif
return top + fr * (bottom - top);
"""

_PACK_FRACTION = """
const wp::half h = wp::float_to_half(x);
const unsigned short bits = *reinterpret_cast<const unsigned short*>(&h);
return (wp::uint32(bits) << 16) | wp::uint32(bits);
"""


@wp.func_native(_PACKED_LERP)
def packed_lerp(raw: wp.vec2ui, fc2: wp.uint32, fr: float) -> float:
    """Bilinear value of a packed quad (see ``_PACKED_LERP``): ``fc2`` the column fraction as
    f16x2 (:func:`pack_fraction`), ``fr`` the row fraction."""
    ...


@wp.func_native(_PACK_FRACTION)
def pack_fraction(x: float) -> wp.uint32:
    """``x`` rounded to float16, in both halves of a 32-bit word (an f16x2 operand)."""
    ...


@wp.func_native(_RAW_LOAD_HALF)
def load_half_quad_raw(a: wp.array3d(dtype=wp.vec4h), k: int, r: int, c: int) -> wp.vec2ui:
    """The bits of ``a[k, r, c]`` by one 8-byte load (converted later, so that a column's loads
    are all issued before the first result is used)."""
    ...


@wp.func_native(_HALVES_TO_FLOAT)
def halves_to_float(raw: wp.vec2ui) -> wp.vec4:
    """The four float16 of :func:`load_half_quad_raw` as float32."""
    ...


@wp.func_native(_WIDE_LOAD)
def load_quad(a: wp.array3d(dtype=wp.vec4), k: int, r: int, c: int) -> wp.vec4:
    """``a[k, r, c]`` by one 16-byte load (quads, and the matrix rows as a 3-D array of vec4)."""
    ...


@wp.kernel
def quads_from_padded(
    padded: wp.array3d(dtype=wp.float32),  # (n_views, nv + 2, nu + 2), zero border
    quads: wp.array3d(dtype=wp.vec4),  # (n_views, nv + 1, nu + 1)
):
    k, r, c = wp.tid()
    quads[k, r, c] = wp.vec4(padded[k, r, c], padded[k, r, c + 1], padded[k, r + 1, c], padded[k, r + 1, c + 1])


@wp.kernel
def half_quads_from_padded(
    padded: wp.array3d(dtype=wp.float32),
    quads: wp.array3d(dtype=wp.vec4h),
):
    k, r, c = wp.tid()
    quads[k, r, c] = wp.vec4h(wp.float16(padded[k, r, c]), wp.float16(padded[k, r, c + 1]),
                              wp.float16(padded[k, r + 1, c]), wp.float16(padded[k, r + 1, c + 1]))


@wp.kernel
def packed_quads_from_padded(
    padded: wp.array3d(dtype=wp.float32),
    quads: wp.array3d(dtype=wp.vec4h),
):
    k, r, c = wp.tid()
    quads[k, r, c] = wp.vec4h(wp.float16(padded[k, r, c]), wp.float16(padded[k, r + 1, c]),
                              wp.float16(padded[k, r, c + 1]), wp.float16(padded[k, r + 1, c + 1]))


@functools.lru_cache(maxsize=None)
def backproject_quads_kernel(column: int, half: bool = False, clamped: bool = False, packed: bool = False):
    """The kernel for columns of ``column`` voxels; ``half``: the quads are ``vec4h``.  Quads and
    matrix rows are read by one wide load each (``matrices`` is a ``(n_views, 3, 1)`` array of
    vec4).  ``clamped``: sample coordinates are clamped into the
    zero border instead of tested, so a column's loads carry no branch and are all issued
    before the first is used (a row or column before the stack samples its first border line
    with weight 0, one past it the last border line with weight 1: exactly zero either way; on
    the general path only for views whose depth is positive along the whole column, else the
    tested loop runs); ``packed`` (with ``half`` and ``clamped``): the quads of
    :func:`packed_quads_from_padded`, interpolated along the detector row in f16x2 arithmetic.

    Launch with ``dim = n_columns * tiles_y * tiles_x * TILE_X * TILE_Y`` (1-D) where
    ``n_columns = ceil((z_stop - z_start) / column)``, ``tiles_x = ceil(nx / TILE_X)``,
    ``tiles_y = ceil(ny / TILE_Y)``."""
    assert not packed or (half and clamped), "packed quads need half and clamped"
    quad_type = wp.vec4h if half else wp.vec4
    # what a sample's load leaves in registers until it is interpolated: the float16 bits
    # (two words) for half quads, else four float32
    raw_words, raw_dtype = (2, wp.uint32) if half else (4, wp.float32)
    raw_type = wp.types.vector(length=raw_words, dtype=raw_dtype)

    @wp.func
    def fetch(quads: wp.array3d(dtype=quad_type), k: int, r: int, c: int):
        if wp.static(half):
            return halves_to_float(load_half_quad_raw(quads, k, r, c))
        else:
            return load_quad(quads, k, r, c)

    @wp.func
    def fetch_raw(quads: wp.array3d(dtype=quad_type), k: int, r: int, c: int):
        if wp.static(half):
            return load_half_quad_raw(quads, k, r, c)
        else:
            return fetch(quads, k, r, c)

    @wp.func
    def row_of(matrices: wp.array3d(dtype=wp.vec4), view: int, r: int):
        return load_quad(matrices, view, r, 0)

    @wp.func
    def lerp4(q: wp.vec4, fc: float, fr: float):
        top = q[0] + fc * (q[1] - q[0])
        bottom = q[2] + fc * (q[3] - q[2])
        return top + fr * (bottom - top)

    @wp.func
    def interpolate(raw: raw_type, fc: float, fr: float):
        if wp.static(packed):
            return packed_lerp(raw, pack_fraction(fc), fr)
        elif wp.static(half):
            return lerp4(halves_to_float(raw), fc, fr)
        else:
            return lerp4(raw, fc, fr)

    @wp.kernel(module="unique", module_options={"fast_math": True, "enable_backward": False})
    def backproject_quads(
        quads: wp.array3d(dtype=quad_type),  # (n_views, nv + 1, nu + 1)
        matrices: wp.array3d(dtype=wp.vec4),  # (n_views, 3, 1): rows of the 3x4 matrix
        weights: wp.array(dtype=wp.float32),  # (n_views,)
        z_start: int,
        z_stop: int,
        volume_z0: int,
        volume: wp.array3d(dtype=wp.float32),  # (planes, ny, nx), accumulated into
    ):
        tid = wp.tid()
        nx = volume.shape[2]
        ny = volume.shape[1]
        tiles_x = (nx + wp.static(TILE_X - 1)) // wp.static(TILE_X)
        tiles_y = (ny + wp.static(TILE_Y - 1)) // wp.static(TILE_Y)
        lane = tid % wp.static(TILE_X * TILE_Y)
        tile = tid // wp.static(TILE_X * TILE_Y)
        tx = tile % tiles_x
        rest = tile // tiles_x
        ty = rest % tiles_y
        kz = rest // tiles_y
        ix = tx * wp.static(TILE_X) + lane % wp.static(TILE_X)
        iy = ty * wp.static(TILE_Y) + lane // wp.static(TILE_X)
        z_first = z_start + kz * wp.static(column)
        if ix >= nx or iy >= ny or z_first >= z_stop:
            return
        x = float(ix)
        y = float(iy)
        z = float(z_first)
        # pixel coordinates + 1 index the bordered stack; a sample is kept when it lies in
        # (0, nu + 1) x (0, nv + 1) there, where int() is the floor
        cu = float(quads.shape[2])  # nu + 1
        cv = float(quads.shape[1])  # nv + 1
        last_col = quads.shape[2] - 1  # nu: its quads' second column is the right border
        last_row = quads.shape[1] - 1  # nv: its quads' second row is the bottom border

        acc = wp.vector(dtype=wp.float32, length=column)
        for k in range(wp.static(column)):
            if z_first + k < z_stop:
                acc[k] = volume[z_first + k - volume_z0, iy, ix]
        for view in range(matrices.shape[0]):
            m0 = row_of(matrices, view, 0)
            m1 = row_of(matrices, view, 1)
            m2 = row_of(matrices, view, 2)
            weight = weights[view]
            p0 = m0[0] * x + m0[1] * y + m0[2] * z + m0[3]
            p1 = m1[0] * x + m1[1] * y + m1[2] * z + m1[3]
            p2 = m2[0] * x + m2[1] * y + m2[2] * z + m2[3]
            if m0[2] == 0.0 and m2[2] == 0.0:
                # constant column and depth along z: only the row moves
                inv_w = 1.0 / p2
                cp = p0 * inv_w + 1.0
                if cp > 0.0 and cp < cu:
                    ci = int(cp)
                    fc = cp - float(ci)
                    scale = weight * inv_w * inv_w
                    rp = p1 * inv_w + 1.0
                    drp = m1[2] * inv_w
                    if wp.static(clamped):
                        # every load of the column first, then the arithmetic
                        raws = wp.matrix(dtype=raw_dtype, shape=(column, raw_words))
                        row_fractions = wp.vector(dtype=wp.float32, length=column)
                        for k in range(wp.static(column)):
                            ri = wp.min(wp.max(int(rp), 0), last_row)
                            row_fractions[k] = wp.clamp(rp - float(ri), 0.0, 1.0)
                            raws[k] = fetch_raw(quads, view, ri, ci)
                            rp = rp + drp
                        for k in range(wp.static(column)):
                            acc[k] = acc[k] + scale * interpolate(raws[k], fc, row_fractions[k])
                    else:
                        for k in range(wp.static(column)):
                            if rp > 0.0 and rp < cv:
                                ri = int(rp)
                                acc[k] = acc[k] + scale * lerp4(fetch(quads, view, ri, ci), fc, rp - float(ri))
                            rp = rp + drp
            elif wp.static(clamped) and p2 > 0.0 and p2 + float(wp.static(column - 1)) * m2[2] > 0.0:
                raws = wp.matrix(dtype=raw_dtype, shape=(column, raw_words))
                col_fractions = wp.vector(dtype=wp.float32, length=column)
                row_fractions = wp.vector(dtype=wp.float32, length=column)
                scales = wp.vector(dtype=wp.float32, length=column)
                for k in range(wp.static(column)):
                    inv_w = 1.0 / p2
                    cp = p0 * inv_w + 1.0
                    rp = p1 * inv_w + 1.0
                    ci = wp.min(wp.max(int(cp), 0), last_col)
                    ri = wp.min(wp.max(int(rp), 0), last_row)
                    col_fractions[k] = wp.clamp(cp - float(ci), 0.0, 1.0)
                    row_fractions[k] = wp.clamp(rp - float(ri), 0.0, 1.0)
                    scales[k] = weight * inv_w * inv_w
                    raws[k] = fetch_raw(quads, view, ri, ci)
                    p0 = p0 + m0[2]
                    p1 = p1 + m1[2]
                    p2 = p2 + m2[2]
                for k in range(wp.static(column)):
                    acc[k] = acc[k] + scales[k] * interpolate(raws[k], col_fractions[k], row_fractions[k])
            else:
                for k in range(wp.static(column)):
                    inv_w = 1.0 / p2
                    cp = p0 * inv_w + 1.0
                    rp = p1 * inv_w + 1.0
                    if cp > 0.0 and cp < cu and rp > 0.0 and rp < cv:
                        ci = int(cp)
                        ri = int(rp)
                        q = fetch(quads, view, ri, ci)
                        if wp.static(packed):  # stored as column pairs
                            q = wp.vec4(q[0], q[2], q[1], q[3])
                        value = lerp4(q, cp - float(ci), rp - float(ri))
                        acc[k] = acc[k] + weight * inv_w * inv_w * value
                    p0 = p0 + m0[2]
                    p1 = p1 + m1[2]
                    p2 = p2 + m2[2]
        for k in range(wp.static(column)):
            if z_first + k < z_stop:
                volume[z_first + k - volume_z0, iy, ix] = acc[k]

    return backproject_quads


def launch_dim(n_planes: int, ny: int, nx: int, column: int) -> int:
    """Threads for :func:`backproject_quads_kernel` over ``n_planes`` planes (1-D launch)."""
    columns = -(-n_planes // column)
    return columns * (-(-ny // TILE_Y)) * (-(-nx // TILE_X)) * TILE_X * TILE_Y
