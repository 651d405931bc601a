"""Vector algebra of the iterative reconstructions (``cbct.iterative``) on flat float32 arrays.

Volumes and projection stacks are passed flattened (``wp.array.flatten()``: a view, no copy), so
one kernel serves both.  Dot products accumulate in float64: ``dot_partials`` writes one
partial sum per thread (a grid-stride loop, so neighbouring threads read neighbouring elements
on a GPU) and the caller adds the few partials on the host.
"""

import warp as wp


@wp.kernel
def axpy(alpha: float, x: wp.array(dtype=wp.float32), y: wp.array(dtype=wp.float32)):
    """``y <- y + alpha x``."""
    i = wp.tid()
    y[i] = y[i] + alpha * x[i]


@wp.kernel
def xpby(x: wp.array(dtype=wp.float32), beta: float, y: wp.array(dtype=wp.float32)):
    """``y <- x + beta y`` (the CGLS search direction)."""
    i = wp.tid()
    y[i] = x[i] + beta * y[i]


@wp.kernel
def residual(b: wp.array(dtype=wp.float32), ax: wp.array(dtype=wp.float32), out: wp.array(dtype=wp.float32)):
    """``out <- b - A x``."""
    i = wp.tid()
    out[i] = b[i] - ax[i]


@wp.kernel
def multiply(w: wp.array(dtype=wp.float32), x: wp.array(dtype=wp.float32)):
    """``x <- w x`` elementwise."""
    i = wp.tid()
    x[i] = w[i] * x[i]


@wp.kernel
def safe_reciprocal(tiny: float, x: wp.array(dtype=wp.float32)):
    """``x <- 1 / x`` where ``x > tiny``, else 0 (rays that miss the volume, voxels no ray sees)."""
    i = wp.tid()
    if x[i] > tiny:
        x[i] = 1.0 / x[i]
    else:
        x[i] = 0.0


@wp.kernel
def maximum(x: wp.array(dtype=wp.float32), into: wp.array(dtype=wp.float32)):
    """``into <- max(into, x)`` elementwise."""
    i = wp.tid()
    into[i] = wp.max(into[i], x[i])


@wp.kernel
def weighted_update(step: float, weight: wp.array(dtype=wp.float32), g: wp.array(dtype=wp.float32),
                    lower: float, upper: float, x: wp.array(dtype=wp.float32)):
    """``x <- clip(x + step * weight * g, lower, upper)`` (the SIRT update with box constraints)."""
    i = wp.tid()
    x[i] = wp.clamp(x[i] + step * weight[i] * g[i], lower, upper)


@wp.kernel
def clip(lower: float, upper: float, x: wp.array(dtype=wp.float32)):
    i = wp.tid()
    x[i] = wp.clamp(x[i], lower, upper)


@wp.kernel
def dot_partials(a: wp.array(dtype=wp.float32), b: wp.array(dtype=wp.float32), n: int,
                 partials: wp.array(dtype=wp.float64)):
    """``partials[t] = sum over i = t, t + T, t + 2T, ... < n of a[i] b[i]`` in float64 (T threads)."""
    t = wp.tid()
    stride = partials.shape[0]
    acc = wp.float64(0.0)
    i = t
    while i < n:
        acc += wp.float64(a[i]) * wp.float64(b[i])
        i += stride
    partials[t] = acc


@wp.kernel
def extrapolate(x_new: wp.array(dtype=wp.float32), beta: float, x_old: wp.array(dtype=wp.float32),
                out: wp.array(dtype=wp.float32)):
    """``out <- x_new + beta (x_new - x_old)`` (FISTA's momentum step)."""
    i = wp.tid()
    out[i] = x_new[i] + beta * (x_new[i] - x_old[i])


# -- total variation (cbct.iterative.tv_denoise, fista_tv) -------------------------------------------
# The gradient is forward differences per mm, zero across the last voxel of each axis (Neumann);
# a dual field q holds one vec3 (x, y, z components) per voxel, its last-voxel components zero.
@wp.func
def neighbour_difference(x: wp.array3d(dtype=wp.float32), z: int, y: int, i: int, inv_h: wp.vec3) -> wp.vec3:
    """The forward-difference gradient of ``x`` at voxel ``(z, y, i)`` (per mm)."""
    nz = x.shape[0]
    ny = x.shape[1]
    nx = x.shape[2]
    centre = x[z, y, i]
    g = wp.vec3(0.0)
    if i + 1 < nx:
        g[0] = (x[z, y, i + 1] - centre) * inv_h[0]
    if y + 1 < ny:
        g[1] = (x[z, y + 1, i] - centre) * inv_h[1]
    if z + 1 < nz:
        g[2] = (x[z + 1, y, i] - centre) * inv_h[2]
    return g


@wp.kernel
def tv_primal(b: wp.array3d(dtype=wp.float32), q: wp.array3d(dtype=wp.vec3), weight: float, inv_h: wp.vec3,
              lower: float, upper: float, x: wp.array3d(dtype=wp.float32)):
    """``x <- clip(b - weight grad^T q, lower, upper)``: the primal point of the TV dual ``q``."""
    z, y, i = wp.tid()
    nz = x.shape[0]
    ny = x.shape[1]
    nx = x.shape[2]
    # grad^T q at a voxel: what flows in from the lower neighbour minus what flows out
    adjoint = float(0.0)
    if i > 0:
        adjoint += q[z, y, i - 1][0] * inv_h[0]
    if i + 1 < nx:
        adjoint -= q[z, y, i][0] * inv_h[0]
    if y > 0:
        adjoint += q[z, y - 1, i][1] * inv_h[1]
    if y + 1 < ny:
        adjoint -= q[z, y, i][1] * inv_h[1]
    if z > 0:
        adjoint += q[z - 1, y, i][2] * inv_h[2]
    if z + 1 < nz:
        adjoint -= q[z, y, i][2] * inv_h[2]
    x[z, y, i] = wp.clamp(b[z, y, i] - weight * adjoint, lower, upper)


@wp.kernel
def tv_dual(x: wp.array3d(dtype=wp.float32), step: float, inv_h: wp.vec3, momentum: float,
            q: wp.array3d(dtype=wp.vec3), r: wp.array3d(dtype=wp.vec3)):
    """One accelerated projected-gradient step on the TV dual (Beck and Teboulle's FGP):
    ``q_new = P(r + step grad x)`` with ``P`` the projection onto the unit ball per voxel, then
    ``r <- q_new + momentum (q_new - q)`` and ``q <- q_new`` (each thread its own voxel)."""
    z, y, i = wp.tid()
    candidate = r[z, y, i] + step * neighbour_difference(x, z, y, i, inv_h)
    size = wp.length(candidate)
    if size > 1.0:
        candidate = candidate / size
    r[z, y, i] = candidate + momentum * (candidate - q[z, y, i])
    q[z, y, i] = candidate
