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
