"""Projection noise: a mono-energetic transmission model for simulated line integrals.

A line integral ``p`` (dimensionless: mm x 1/mm) means an expected ``i0 * exp(-p)`` photons at
its pixel, where ``i0`` is the number of photons the pixel would count without the object (the
flat field; a scalar, a per-pixel ``(nv, nu)`` map, a per-view ``(n_views, 1, 1)`` tube output,
or anything else that broadcasts to ``(n_views, nv, nu)``).  :func:`transmission_noise` draws

    counts = Poisson(i0 * exp(-p)) + Normal(0, electronic_sigma^2)        (photons)
    p_noisy = -log(max(counts, min_counts) / i0)

and :func:`expected_variance` is the first-order (delta-method) variance of ``p_noisy``,
``(i0 e^-p + sigma^2) / (i0 e^-p)^2``: the inverse of the usual statistical weights, and
accurate where ``i0 e^-p`` is large (tens of photons or more).  To the same order the noisy
line integrals are biased upwards by half that variance (``E[-log N] ~ -log E[N] + Var N /
(2 E[N]^2)``).

Photon starvation: a pixel may count no photons (or, with electronic noise, a negative
number), whose logarithm does not exist.  Counts below ``min_counts`` (default one photon) are
raised to it, so every output is finite and at most ``log(i0 / min_counts)``; such pixels are
biased low (the clamp hides how dark they were), as after a real detector's offset clamp.

Reproducibility: view ``k`` of the stack (counting from ``first_view``) draws its photons and
then its electronic noise from ``np.random.default_rng(np.random.SeedSequence(seed).spawn(
n)[k])``, i.e. ``SeedSequence(seed, spawn_key=(k,))``.  The views are drawn one at a time, so
memory stays at a few one-view buffers besides the output, and the noise of a view depends
only on ``seed``, its index and its own values: noising a stack whole, or in chunks of any size
with the matching ``first_view``, gives identical bits.
"""

from __future__ import annotations

import numbers

import numpy as np

__all__ = ["transmission_noise", "expected_variance", "NOISE_BYTES_PER_PIXEL", "DEFAULT_MIN_COUNTS"]

# transmission_noise's default floor on the counts before the logarithm: one photon
DEFAULT_MIN_COUNTS = 1.0

# Upper bound on the temporary memory transmission_noise allocates, per pixel of ONE view
# (float64 line integrals / expected counts, the int64 Poisson draw, the float64 Gaussian
# draw); the output (4 bytes per pixel of the whole stack) comes on top.
NOISE_BYTES_PER_PIXEL = 32

# numpy's Poisson sampler refuses means above about 9.2e18 ("lam value too large")
_MAX_EXPECTED_COUNTS = 1e18


def _scalar(name: str, value, *, positive: bool) -> float:
    """A finite real scalar (bools and text rejected), > 0 or >= 0."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (numbers.Real, np.integer, np.floating)):
        raise ValueError(f"{name}: expected a real number, got {value!r:.40}")
    x = float(value)
    if not np.isfinite(x) or (x <= 0 if positive else x < 0):
        raise ValueError(f"{name}: expected a finite number {'> 0' if positive else '>= 0'}, got {value!r}")
    return x


def _real_array(name: str, value, what: str) -> np.ndarray:
    if isinstance(value, np.ma.MaskedArray) and np.ma.is_masked(value):
        raise ValueError(f"{name}: is a masked array with masked values; pass plain values")
    try:
        a = value if isinstance(value, np.ndarray) else np.asarray(value)
    except Exception:
        raise ValueError(f"{name}: expected a real-valued array {what}, got {type(value).__name__}") from None
    if a.dtype.kind not in "iuf":  # bools, complex, text, objects
        raise ValueError(f"{name}: expected a real-valued array {what}, got dtype {a.dtype}")
    return a


def _i0_array(i0, shape: tuple[int, ...]) -> np.ndarray:
    """``i0`` checked (finite, > 0) and broadcast (a read-only view, no copy) to ``shape``."""
    if isinstance(i0, (bool, np.bool_)):
        raise ValueError(f"i0: expected photons per pixel (a number or an array broadcastable to {shape}), got {i0!r}")
    a = _real_array("i0", i0, f"of photons per pixel broadcastable to {shape}")
    if a.size == 0:
        raise ValueError(f"i0: is empty; expected a number or an array broadcastable to {shape}")
    if not (np.all(np.isfinite(a)) and np.all(a > 0)):
        bad = float(a[~(np.isfinite(a) & (a > 0))].flat[0])
        raise ValueError(f"i0: expected finite photon counts > 0 per pixel, got {bad!r}")
    try:
        return np.broadcast_to(a.astype(np.float64, copy=False), shape)
    except ValueError:
        raise ValueError(f"i0: shape {a.shape} does not broadcast to the line integrals' {shape} (n_views, nv, nu)") from None


def _seed(seed) -> int:
    """An int >= 0, or fresh OS entropy for None (drawn once, so every view shares it)."""
    if seed is None:
        return int(np.random.SeedSequence().entropy)
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed: expected an integer >= 0 or None, got {seed!r:.40}")
    if seed < 0:
        raise ValueError(f"seed: expected an integer >= 0 or None, got {seed}")
    return int(seed)


def transmission_noise(line_integrals, i0, *, seed, electronic_sigma=0.0, min_counts=DEFAULT_MIN_COUNTS,
                       first_view=0) -> np.ndarray:
    """Noisy line integrals from a mono-energetic transmission model (Poisson photons plus
    Gaussian electronic noise, then ``-log``); see the module docstring.

    Parameters
    ----------
    line_integrals : array ``(n_views, nv, nu)``, real and finite: noise-free line integrals
        (mm x 1/mm, dimensionless), e.g. from :func:`cbct.forward_project`.
    i0 : photons per pixel without attenuation: a number > 0, or an array of them broadcastable
        to ``line_integrals.shape`` (flat field ``(nv, nu)``, per-view output ``(n_views, 1, 1)``).
    seed : int >= 0, or None for fresh OS entropy (not reproducible).  Required, so that a
        result is reproducible only on purpose: the same seed (and ``first_view``) gives the
        same output, bit for bit.
    electronic_sigma : standard deviation of the additive Gaussian detector noise, in counts
        (photons), >= 0 (default 0: Poisson noise only).
    min_counts : counts below this (photon starvation, or negative counts from electronic
        noise) are raised to it before the logarithm, in counts, > 0 (default 1 photon): the
        output never exceeds ``log(i0 / min_counts)``.
    first_view : index of ``line_integrals[0]`` in the whole stack (default 0), for noising a
        stack chunk by chunk: chunks ``[a:b]`` passed with ``first_view=a`` give exactly the
        noise of the whole stack.  ``i0`` broadcasts against the array passed, not the stack.

    Returns
    -------
    ndarray ``(n_views, nv, nu)`` float32: ``-log(max(counts, min_counts) / i0)``.

    Views are drawn one at a time (about :data:`NOISE_BYTES_PER_PIXEL` bytes per pixel of one
    view of temporaries besides the float32 output).  Raises ``ValueError`` naming the argument
    for a wrong shape or type, non-finite values, ``i0 <= 0``, ``electronic_sigma < 0``,
    ``min_counts <= 0``, a seed that is not an integer >= 0 or None, or (naming ``i0``)
    expected counts ``i0 * exp(-p)`` beyond 1e18.
    """
    a = _real_array("line_integrals", line_integrals, "(n_views, nv, nu)")
    if a.ndim != 3:
        raise ValueError(f"line_integrals: expected a 3-D array (n_views, nv, nu), got shape {a.shape}")
    entropy = _seed(seed)
    i0b = _i0_array(i0, a.shape)
    sigma = _scalar("electronic_sigma", electronic_sigma, positive=False)
    floor = _scalar("min_counts", min_counts, positive=True)
    if isinstance(first_view, (bool, np.bool_)) or not isinstance(first_view, (int, np.integer)) or first_view < 0:
        raise ValueError(f"first_view: expected an integer >= 0 (the index of line_integrals[0] in the stack), got {first_view!r:.40}")
    first_view = int(first_view)
    out = np.empty(a.shape, dtype=np.float32)
    for k in range(a.shape[0]):  # views, not pixels: each view has its own generator
        p = np.array(a[k], dtype=np.float64)  # a copy, reused for the expected counts
        if not np.all(np.isfinite(p)):
            raise ValueError(f"line_integrals: view {k} contains non-finite values (NaN or Inf)")
        np.negative(p, out=p)
        with np.errstate(over="ignore"):
            np.exp(p, out=p)
        lam = np.multiply(p, i0b[k], out=p)
        if not lam.max() <= _MAX_EXPECTED_COUNTS:  # also catches inf
            raise ValueError(
                f"i0: the expected counts i0 * exp(-line_integrals) of view {k} reach {lam.max():.3g}, beyond the "
                f"{_MAX_EXPECTED_COUNTS:.0e} that can be drawn (smallest line integral there: {float(np.min(a[k])):.4g})"
            )
        rng = np.random.default_rng(np.random.SeedSequence(entropy, spawn_key=(first_view + k,)))
        counts = lam  # float64 buffer: the Poisson draw is stored over the expected counts
        counts[...] = rng.poisson(lam)
        if sigma > 0:
            counts += rng.normal(0.0, sigma, size=counts.shape)
        np.maximum(counts, floor, out=counts)
        np.divide(counts, i0b[k], out=counts)
        np.log(counts, out=counts)
        np.negative(counts, out=out[k], casting="same_kind")
    return out


def expected_variance(line_integrals, i0, electronic_sigma=0.0) -> np.ndarray:
    """First-order (delta-method) variance of :func:`transmission_noise`'s output.

    ``Var[p_noisy] ~ (i0 e^-p + sigma^2) / (i0 e^-p)^2`` (dimensionless, the square of the line
    integrals' units), from ``Var[counts] = i0 e^-p + sigma^2`` and ``d(-log c)/dc = -1/c``.
    Accurate where ``i0 e^-p`` is large (relative error of order ``1 / (i0 e^-p)``); it ignores
    the ``min_counts`` clamp, so it overstates the variance of photon-starved pixels.  Its
    inverse is the usual statistical weight of each line integral.

    Parameters
    ----------
    line_integrals : real, finite array of any shape (typically ``(n_views, nv, nu)``), the
        noise-free line integrals (mm x 1/mm).
    i0 : photons per pixel without attenuation, > 0: a number or an array broadcastable to
        ``line_integrals.shape``.
    electronic_sigma : Gaussian detector noise, counts, >= 0.

    Returns
    -------
    float64 array of ``line_integrals.shape`` (``inf`` where ``i0 e^-p`` underflows).
    """
    a = _real_array("line_integrals", line_integrals, "of line integrals")
    if not np.all(np.isfinite(a)):
        raise ValueError("line_integrals: contains non-finite values (NaN or Inf)")
    i0b = _i0_array(i0, a.shape)
    sigma = _scalar("electronic_sigma", electronic_sigma, positive=False)
    with np.errstate(over="ignore", under="ignore", divide="ignore"):
        inverse = 1.0 / (i0b * np.exp(-a.astype(np.float64)))  # 1 / expected counts
        return inverse + (sigma * inverse) ** 2 if sigma > 0 else inverse
