"""Warp kernels for analytic phantoms: exact line integrals and supersampled voxelisation.

All kernels are pure: arrays and scalars in, arrays out.  Geometry set-up, batching and device
choice live in :mod:`phantoms`.

Primitives are described in a *local* frame in which the shape is a unit shape:

* kind 0 -- ellipsoid: the unit ball ``|q| <= 1``;
* kind 1 -- elliptic cylinder: ``q_x^2 + q_y^2 <= 1`` and ``|q_z| <= 1`` (axis along local z).

``to_local[k]`` maps a world offset from ``centres[k]`` (mm) to local coordinates:
``q = to_local (x - c)``, i.e. ``diag(1/semi_axes) R^T`` with ``R`` the primitive's rotation.

Rays run from the source ``s`` to a pixel centre ``p`` and are parametrised as
``x(t) = s + t (p - s)``, ``t`` in [0, 1]; the chord of a primitive along the ray is found in
``t`` and converted to mm by ``|p - s|``.
"""

import warp as wp

KIND_ELLIPSOID = wp.constant(0)
KIND_CYLINDER = wp.constant(1)

# A direction component counts as zero (ray parallel to a cylinder's axis or end planes) when
# it is this small relative to the whole local direction.
_PARALLEL_EPS = wp.constant(1.0e-7)


@wp.func
def ellipsoid_chord_t(q0: wp.vec3, e: wp.vec3) -> float:
    """Length in ``t`` of the part of ``q0 + t e``, ``t`` in [0, 1], inside the unit ball."""
    ee = wp.dot(e, e)
    if ee <= 0.0:
        return 0.0
    # Closest approach to the centre first: 1 - |q_c|^2 does not suffer the cancellation of
    # the textbook discriminant (q0.e)^2 - |e|^2 (|q0|^2 - 1) when the source is far away.
    tc = -wp.dot(q0, e) / ee
    qc = q0 + tc * e
    disc = 1.0 - wp.dot(qc, qc)
    if disc <= 0.0:
        return 0.0
    h = wp.sqrt(disc / ee)
    # clip relative to tc, so an unclipped chord is exactly 2 h (no (tc + h) - (tc - h) rounding)
    lo = wp.max(-h, -tc)
    hi = wp.min(h, 1.0 - tc)
    return wp.max(hi - lo, 0.0)


@wp.func
def cylinder_chord_t(q0: wp.vec3, e: wp.vec3) -> float:
    """Length in ``t`` of the part of ``q0 + t e``, ``t`` in [0, 1], inside the unit cylinder."""
    ee_all = wp.dot(e, e)
    if ee_all <= 0.0:
        return 0.0
    ez = e[2]
    axial = wp.abs(ez) > _PARALLEL_EPS * wp.sqrt(ee_all)
    # Interval bounds are kept relative to a reference t_ref on the ray near the cylinder
    # (closest approach to the axis, or the mid-plane crossing) to avoid float32 cancellation.
    t_ref = float(0.0)
    lo = float(-1.0e30)
    hi = float(1.0e30)
    ee = e[0] * e[0] + e[1] * e[1]
    if ee > _PARALLEL_EPS * _PARALLEL_EPS * ee_all:
        # radial part: infinite cylinder x^2 + y^2 <= 1
        t_ref = -(q0[0] * e[0] + q0[1] * e[1]) / ee
        cx = q0[0] + t_ref * e[0]
        cy = q0[1] + t_ref * e[1]
        disc = 1.0 - cx * cx - cy * cy
        if disc <= 0.0:
            return 0.0
        h = wp.sqrt(disc / ee)
        lo = -h
        hi = h
    else:
        if q0[0] * q0[0] + q0[1] * q0[1] > 1.0:
            return 0.0
        if axial:
            t_ref = -q0[2] / ez
    # axial part: the slab between the end planes |z| <= 1
    if axial:
        z_ref = q0[2] + t_ref * ez
        ta = (-1.0 - z_ref) / ez
        tb = (1.0 - z_ref) / ez
        lo = wp.max(lo, wp.min(ta, tb))
        hi = wp.min(hi, wp.max(ta, tb))
    else:
        if wp.abs(q0[2]) > 1.0:
            return 0.0
    lo = wp.max(lo, -t_ref)
    hi = wp.min(hi, 1.0 - t_ref)
    return wp.max(hi - lo, 0.0)


@wp.func
def primitive_contains(q: wp.vec3, kind: int) -> float:
    """1.0 if the local point ``q`` is inside the unit shape of ``kind``, else 0.0."""
    if kind == KIND_ELLIPSOID:
        if wp.dot(q, q) <= 1.0:
            return 1.0
        return 0.0
    if q[0] * q[0] + q[1] * q[1] <= 1.0 and wp.abs(q[2]) <= 1.0:
        return 1.0
    return 0.0


@wp.func
def primitive_state(q: wp.vec3, radius: float, kind: int) -> int:
    """Where a local ball of ``radius`` around ``q`` lies: 1 inside, 0 outside, -1 on the boundary."""
    if kind == KIND_ELLIPSOID:
        n = wp.length(q)
        if n + radius <= 1.0:
            return 1
        if n - radius >= 1.0:
            return 0
        return -1
    rho = wp.sqrt(q[0] * q[0] + q[1] * q[1])
    az = wp.abs(q[2])
    if rho - radius >= 1.0 or az - radius >= 1.0:
        return 0
    if rho + radius <= 1.0 and az + radius <= 1.0:
        return 1
    return -1


@wp.kernel
def primitive_line_integrals(
    sources: wp.array(dtype=wp.vec3),
    first_pixels: wp.array(dtype=wp.vec3),
    u_axes: wp.array(dtype=wp.vec3),
    v_axes: wp.array(dtype=wp.vec3),
    centres: wp.array(dtype=wp.vec3),
    to_local: wp.array(dtype=wp.mat33),
    densities: wp.array(dtype=wp.float32),
    kinds: wp.array(dtype=wp.int32),
    out: wp.array3d(dtype=wp.float32),
):
    """``out[view, row, col]`` = sum over primitives of density x chord length (mm).

    One thread per ray.  ``first_pixels[view]`` is the world centre of pixel (0, 0); pixel
    (row, col) is at ``first_pixels + col u + row v``.
    """
    view, row, col = wp.tid()
    s = sources[view]
    p = first_pixels[view] + float(col) * u_axes[view] + float(row) * v_axes[view]
    d = p - s
    length = wp.length(d)
    total = float(0.0)
    for k in range(centres.shape[0]):
        m = to_local[k]
        q0 = m @ (s - centres[k])
        e = m @ d
        chord = float(0.0)
        if kinds[k] == KIND_ELLIPSOID:
            chord = ellipsoid_chord_t(q0, e)
        else:
            chord = cylinder_chord_t(q0, e)
        total += densities[k] * chord
    out[view, row, col] = total * length


@wp.kernel
def voxelize_primitives(
    origin: wp.vec3,
    spacing: wp.vec3,
    z_offset: int,
    supersample: int,
    centres: wp.array(dtype=wp.vec3),
    to_local: wp.array(dtype=wp.mat33),
    densities: wp.array(dtype=wp.float32),
    kinds: wp.array(dtype=wp.int32),
    local_radii: wp.array(dtype=wp.float32),
    out: wp.array3d(dtype=wp.float32),
):
    """Mean density over each voxel box, by ``supersample^3`` midpoint samples where needed.

    ``origin`` is the world centre of voxel [0, 0, 0] of the whole grid, ``z_offset`` the first
    slice of this slab.  ``local_radii[k]`` bounds, in primitive ``k``'s local units, how far any
    point of a voxel is from its centre; voxels whose bound lies wholly inside or outside a
    primitive take its density (or nothing) without sampling.
    """
    iz, iy, ix = wp.tid()
    p = wp.vec3(
        origin[0] + float(ix) * spacing[0],
        origin[1] + float(iy) * spacing[1],
        origin[2] + float(iz + z_offset) * spacing[2],
    )
    inv_s = 1.0 / float(supersample)
    weight = inv_s * inv_s * inv_s
    total = float(0.0)
    for k in range(centres.shape[0]):
        m = to_local[k]
        q = m @ (p - centres[k])
        kind = kinds[k]
        state = primitive_state(q, local_radii[k], kind)
        if state == 1:
            total += densities[k]
        elif state == -1:
            # local steps between sub-samples along the world axes
            step_x = m @ wp.vec3(spacing[0] * inv_s, 0.0, 0.0)
            step_y = m @ wp.vec3(0.0, spacing[1] * inv_s, 0.0)
            step_z = m @ wp.vec3(0.0, 0.0, spacing[2] * inv_s)
            start = 0.5 * (1.0 - float(supersample))
            inside = float(0.0)
            for a in range(supersample):
                for b in range(supersample):
                    for c in range(supersample):
                        qs = (
                            q
                            + (start + float(c)) * step_x
                            + (start + float(b)) * step_y
                            + (start + float(a)) * step_z
                        )
                        inside += primitive_contains(qs, kind)
            total += densities[k] * inside * weight
    out[iz, iy, ix] = total


@wp.func
def sinc(h: float) -> float:
    """sin(h) / h, with the series near 0."""
    if wp.abs(h) < 1.0e-3:
        return 1.0 - h * h / 6.0
    return wp.sin(h) / h


# the ray arrays of primitive_line_integrals (in mm, not RayGeometry's edge-index units): each
# phantom kernel declares its typed arguments, as Warp needs
@wp.kernel
def sine_bar_line_integrals(
    sources: wp.array(dtype=wp.vec3),
    first_pixels: wp.array(dtype=wp.vec3),
    u_axes: wp.array(dtype=wp.vec3),
    v_axes: wp.array(dtype=wp.vec3),
    box_lo: wp.vec3,
    box_hi: wp.vec3,
    region_lo: wp.array(dtype=wp.float32),
    region_hi: wp.array(dtype=wp.float32),
    region_mean: wp.array(dtype=wp.float32),
    region_amplitude: wp.array(dtype=wp.float32),
    region_omega: wp.array(dtype=wp.float32),
    region_phase_x: wp.array(dtype=wp.float32),
    out: wp.array3d(dtype=wp.float32),
):
    """Line integrals (density x mm) through a box whose density varies along x only.

    Inside ``box_lo <= x <= box_hi`` the density is, in region ``k`` (``region_lo[k] <= x <
    region_hi[k]``), ``mean_k + amplitude_k cos(omega_k (x - phase_x_k))``; zero elsewhere.
    The integral over the piece of the ray with x in ``[x1, x2]`` is exact:
    ``length * (mean + amplitude cos(omega ((x1 + x2)/2 - phase_x)) sinc(omega (x2 - x1)/2))``
    with ``sinc(h) = sin(h)/h``; unlike a difference of antiderivatives divided by the x-step,
    it stays accurate for rays almost perpendicular to x.
    """
    view, row, col = wp.tid()
    s0 = sources[view]
    p = first_pixels[view] + float(col) * u_axes[view] + float(row) * v_axes[view]
    d = p - s0
    length = wp.length(d)
    # work relative to the ray's closest approach to the box centre (t = t_ref), so interval
    # lengths are differences of small numbers
    t_ref = wp.dot(0.5 * (box_lo + box_hi) - s0, d) / wp.dot(d, d)
    s = s0 + t_ref * d
    t1 = -t_ref
    t2 = 1.0 - t_ref
    # clip to the slab in y and z (x is handled region by region)
    empty = int(0)
    for axis in range(1, 3):
        if wp.abs(d[axis]) > 1.0e-12 * length:
            ta = (box_lo[axis] - s[axis]) / d[axis]
            tb = (box_hi[axis] - s[axis]) / d[axis]
            t1 = wp.max(t1, wp.min(ta, tb))
            t2 = wp.min(t2, wp.max(ta, tb))
        else:
            if s[axis] < box_lo[axis] or s[axis] > box_hi[axis]:
                empty = 1
    total = float(0.0)
    if empty == 0 and t2 > t1:
        dx = d[0]
        parallel = wp.abs(dx) <= 1.0e-12 * length
        for k in range(region_lo.shape[0]):
            lo = t1
            hi = t2
            if parallel:
                if s[0] < region_lo[k] or s[0] >= region_hi[k]:
                    hi = lo
            else:
                ta = (region_lo[k] - s[0]) / dx
                tb = (region_hi[k] - s[0]) / dx
                lo = wp.max(lo, wp.min(ta, tb))
                hi = wp.min(hi, wp.max(ta, tb))
            if hi > lo:
                x_mid = s[0] + 0.5 * (lo + hi) * dx
                half_width = 0.5 * (hi - lo) * dx
                omega = region_omega[k]
                value = region_mean[k] + region_amplitude[k] * wp.cos(
                    omega * (x_mid - region_phase_x[k])
                ) * sinc(omega * half_width)
                total += value * (hi - lo)
    out[view, row, col] = total * length
