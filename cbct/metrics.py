"""Image-quality metrics of the dissertation's chapter 5.

``f`` is the image under test and ``f0`` the reference ("gold standard": the error-free
reconstruction, or the phantom itself).  Volumes are ``(nz, ny, nx)``; every metric takes an
optional boolean ``mask`` (e.g. :func:`fov_mask`) selecting the voxels that count.  Images are
real-valued arrays (integers or floats) with finite values throughout; bools, complex numbers
and masked arrays with masked values are a ``ValueError`` naming the argument, as are masks of
another shape or dtype.

* :func:`correlation` -- eq. 5.2, on the centre z-slice by default;
* :func:`rms_error_eq53` -- eq. 5.3 exactly, ``(1/IJK) sqrt(sum (f - f0)^2)``;
* :func:`rms_error` -- the conventional ``sqrt(mean((f - f0)^2))``;
* :func:`relative_error_percent` -- ``100 ||f - f0|| / ||f0||``;
* :func:`mtf` -- eq. 5.1 on a sine-wave phantom, divided by the phantom's own MTF;
* :func:`line_profile` -- one row of one slice (Figs. 5-2, 5-3);
* :func:`fov_mask` -- voxels that every view of a geometry sees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import Geometry, VolumeGrid

__all__ = [
    "correlation",
    "rms_error_eq53",
    "rms_error",
    "relative_error_percent",
    "mtf",
    "MTFResult",
    "line_profile",
    "fov_mask",
]


def _array(name: str, value) -> np.ndarray:
    if isinstance(value, np.ma.MaskedArray) and np.ma.is_masked(value):
        # np.asarray would drop the mask and compare the hidden values too
        raise ValueError(f"{name}: is a masked array with masked values; pass its data and mask=~array.mask instead")
    arr = np.asarray(value)
    if arr.dtype.kind not in "iuf":  # complex would lose its imaginary part, bools are masks
        raise ValueError(f"{name}: expected a real-valued numeric array, got dtype {arr.dtype}")
    if arr.size == 0:
        raise ValueError(f"{name}: is empty")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains non-finite values (NaN or Inf)")
    return arr


def _mask(mask, shape, where: str = "") -> np.ndarray | None:
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.dtype != bool:
        raise ValueError(f"mask: expected a boolean array, got dtype {m.dtype}")
    if m.shape != tuple(shape):
        raise ValueError(f"mask: expected shape {tuple(shape)} like the images, got {m.shape}")
    if not m.any():
        raise ValueError(f"mask: selects no voxels{where}")
    return m


def _norm(d: np.ndarray) -> float:
    """Euclidean norm of a float64 vector, scaled so that huge values do not overflow."""
    scale = float(np.abs(d).max()) if d.size else 0.0
    if scale == 0.0:
        return 0.0
    return scale * float(np.sqrt(np.dot(d / scale, d / scale)))


def _pair(f, f0, mask, where: str = "") -> tuple[np.ndarray, np.ndarray]:
    """The selected values of ``f`` and ``f0`` as float64 1-D arrays."""
    a = _array("f", f)
    b = _array("f0", f0)
    if a.shape != b.shape:
        raise ValueError(f"f0: expected shape {a.shape} like f, got {b.shape}")
    m = _mask(mask, a.shape, where)
    if m is None:
        return a.astype(np.float64).ravel(), b.astype(np.float64).ravel()
    return a[m].astype(np.float64), b[m].astype(np.float64)


def correlation(f, f0, *, axis_slice=None, mask=None) -> float:
    """Correlation coefficient r of eq. 5.2 between ``f`` and ``f0``.

    ``r = sum (f - mean f)(f0 - mean f0) / sqrt(sum (f - mean f)^2 sum (f0 - mean f0)^2)``,
    1 for identical images, -1 for negated ones, unchanged by ``a f + b`` with ``a > 0``
    (unitless).  A constant ``f`` or ``f0`` over the compared voxels is a ``ValueError``.

    Parameters
    ----------
    f, f0 : images of one shape: volumes ``(nz, ny, nx)`` or single slices ``(ny, nx)``.
    axis_slice : for volumes, which z-slice: None = the centre slice ``nz // 2`` (as in the
        dissertation), an int = that slice (negative counts from the end), ``"all"`` = the
        whole volume.  Must be None for 2-D images.
    mask : optional boolean array, the shape of ``f`` (it is sliced the same way) or of the
        selected slice.
    """
    a = _array("f", f)
    b = _array("f0", f0)
    if a.shape != b.shape:
        raise ValueError(f"f0: expected shape {a.shape} like f, got {b.shape}")
    if a.ndim not in (2, 3):
        raise ValueError(f"f: expected a volume (nz, ny, nx) or a slice (ny, nx), got shape {a.shape}")
    m = None if mask is None else np.asarray(mask)
    where = ""
    if a.ndim == 3 and not (isinstance(axis_slice, str) and axis_slice == "all"):
        nz = a.shape[0]
        if axis_slice is None:
            k = nz // 2
        elif isinstance(axis_slice, (int, np.integer)) and not isinstance(axis_slice, bool):
            k = int(axis_slice)
            if not -nz <= k < nz:
                raise ValueError(f"axis_slice: expected a slice index in [{-nz}, {nz}), got {axis_slice}")
        else:
            raise ValueError(f"axis_slice: expected None, an integer slice index or 'all', got {axis_slice!r}")
        if m is not None:
            if m.shape == a.shape:
                m = m[k]
            elif m.shape != a.shape[1:]:
                raise ValueError(f"mask: expected shape {a.shape} like f or {a.shape[1:]} like its slice {k}, got {m.shape}")
        a, b = a[k], b[k]
        where = f" in slice {k}"
    elif a.ndim != 3:
        if axis_slice is not None:
            raise ValueError(f"axis_slice: only for 3-D volumes; f has shape {a.shape}")
    x, y = _pair(a, b, m, where)
    for name, values in (("f", x), ("f0", y)):
        # tested on the values: x - mean(x) of a constant x is rounding noise, not zero
        if values.min() == values.max():
            raise ValueError(f"{name}: is constant over the selected voxels; the correlation coefficient is undefined")
    x = x - x.mean()
    y = y - y.mean()
    # r does not change when x or y is scaled: scaled so that huge values do not overflow
    x /= max(float(np.abs(x).max()), np.finfo(np.float64).tiny)
    y /= max(float(np.abs(y).max()), np.finfo(np.float64).tiny)
    sxx = float(np.dot(x, x))
    syy = float(np.dot(y, y))
    if sxx == 0.0 or syy == 0.0:
        which = "f" if sxx == 0.0 else "f0"
        raise ValueError(f"{which}: is constant over the selected voxels; the correlation coefficient is undefined")
    return float(np.dot(x, y) / np.sqrt(sxx * syy))


def rms_error_eq53(f, f0, mask=None) -> float:
    """RMS error exactly as eq. 5.3: ``(1 / IJK) sqrt(sum (f - f0)^2)``.

    ``IJK`` is the number of voxels compared (those in ``mask``, if given).  Note that this is
    ``||f - f0|| / N``, not the conventional RMS (see :func:`rms_error`, which is
    ``sqrt(N)`` times larger); it is reproduced to compare with Table 5-2.  In the images'
    units (e.g. 1/mm).
    """
    a, b = _pair(f, f0, mask)
    return _norm(a - b) / a.size


def rms_error(f, f0, mask=None) -> float:
    """Conventional RMS error ``sqrt(mean((f - f0)^2))`` over all (or the masked) voxels, in
    the images' units (e.g. 1/mm)."""
    a, b = _pair(f, f0, mask)
    return _norm(a - b) / float(np.sqrt(a.size))


def relative_error_percent(f, f0, mask=None) -> float:
    """Relative error ``100 ||f - f0|| / ||f0||`` (Euclidean norms over the selected voxels), %."""
    a, b = _pair(f, f0, mask)
    norm0 = _norm(b)
    if norm0 == 0.0:
        raise ValueError("f0: is zero over the selected voxels; the relative error is undefined")
    return 100.0 * _norm(a - b) / norm0


@dataclass(frozen=True)
class MTFResult:
    """Result of :func:`mtf`.

    Attributes
    ----------
    frequencies_lp_per_mm : (n,) pattern frequencies.
    mtf : (n,) eq. 5.1 divided by the reference's eq. 5.1 when a reference was given, else
        equal to ``raw``.
    raw : (n,) eq. 5.1 of the measured volume: modulation at f over the DC modulation.
    reference_raw : (n,) eq. 5.1 of the reference volume, or None.
    dc_modulation : ``(W - B) / (W + B)`` of the measured volume's flat regions.

    ``frequencies, values = mtf(...)`` unpacks it.
    """

    frequencies_lp_per_mm: np.ndarray
    mtf: np.ndarray
    raw: np.ndarray
    reference_raw: np.ndarray | None
    dc_modulation: float

    def __iter__(self):
        return iter((self.frequencies_lp_per_mm, self.mtf))


def _mtf_profile(name: str, volume, layout, half_band: int) -> np.ndarray:
    v = _array(name, volume)
    if v.shape != tuple(layout.grid.shape):
        raise ValueError(f"{name}: expected shape {tuple(layout.grid.shape)} of the sine phantom's grid, got {v.shape}")
    z, y = layout.z_index, layout.y_index
    if z - half_band < 0 or z + half_band >= v.shape[0] or y - half_band < 0 or y + half_band >= v.shape[1]:
        raise ValueError(f"half_band: {half_band} reaches outside the volume around slice {z}, row {y}")
    band = v[z - half_band : z + half_band + 1, y - half_band : y + half_band + 1, :]
    return band.astype(np.float64).mean(axis=(0, 1))


def _eq51(name: str, profile: np.ndarray, layout) -> tuple[np.ndarray, float]:
    white = profile[slice(*layout.white_range)].mean()
    black = profile[slice(*layout.black_range)].mean()
    if not (white > black and white + black > 0):
        raise ValueError(
            f"{name}: DC regions read white {white:.4g} and black {black:.4g}; eq. 5.1 needs white > black and white + black > 0"
        )
    dc = (white - black) / (white + black)
    mod = np.empty(len(layout.regions))
    for k, (a, b) in enumerate(layout.regions):  # one region per frequency
        seg = profile[a:b]
        vmax, vmin = seg.max(), seg.min()
        mod[k] = (vmax - vmin) / (vmax + vmin) if vmax + vmin != 0 else np.inf
    if not np.all(np.isfinite(mod)):
        raise ValueError(f"{name}: a frequency region has V_max + V_min = 0; eq. 5.1 is undefined there")
    return mod / dc, float(dc)


def mtf(volume, layout, reference=None, *, half_band: int = 0) -> MTFResult:
    """MTF of eq. 5.1, measured on a sine-wave phantom volume (see :func:`phantoms.sine_phantom`).

    ``MTF(f) = [(V(f)max - V(f)min) / (V(f)max + V(f)min)] / [(V(0)max - V(0)min) / (V(0)max + V(0)min)]``
    with ``V(f)`` the measurement line across the region of frequency ``f`` and ``V(0)max``,
    ``V(0)min`` the mean of the line over the flat white and black regions.  With
    ``reference`` (the phantom's own voxel volume), the result is divided by the same quantity
    measured on it, which removes the loss due to discretisation (the dissertation, chapter 5, Methods).

    Parameters
    ----------
    volume : ``(nz, ny, nx)`` image on the phantom's grid (e.g. a reconstruction).
    layout : the phantom's :class:`phantoms.SineLayout` (or the :class:`phantoms.SinePhantom`).
    reference : optional ``(nz, ny, nx)`` phantom volume for the normalisation.
    half_band : average ``2 half_band + 1`` rows and slices around the measurement line before
        measuring (noise reduction; 0 = the single line of eq. 5.1).
    """
    layout = getattr(layout, "layout", layout)
    for attr in ("grid", "regions", "white_range", "black_range", "z_index", "y_index", "frequencies_lp_per_mm"):
        if not hasattr(layout, attr):
            raise ValueError(f"layout: expected a phantoms.SineLayout (missing {attr!r})")
    if isinstance(half_band, bool) or not isinstance(half_band, (int, np.integer)) or half_band < 0:
        raise ValueError(f"half_band: expected a non-negative integer, got {half_band!r}")
    raw, dc = _eq51("volume", _mtf_profile("volume", volume, layout, half_band), layout)
    ref = None
    values = raw
    if reference is not None:
        ref, _ = _eq51("reference", _mtf_profile("reference", reference, layout, half_band), layout)
        if np.any(ref <= 0):
            raise ValueError("reference: has zero modulation at some frequency; cannot normalise")
        values = raw / ref
    return MTFResult(np.asarray(layout.frequencies_lp_per_mm, dtype=np.float64), values, raw, ref, dc)


def line_profile(volume, *, z=None, y=None, x_range=None) -> np.ndarray:
    """One row of one slice, ``volume[z, y, x_start:x_stop]`` as float64 (Figs. 5-2, 5-3).

    Parameters
    ----------
    volume : ``(nz, ny, nx)`` volume or ``(ny, nx)`` slice.
    z : slice index (default the centre slice ``nz // 2``; must be None for a 2-D slice).
    y : row index (default the centre row ``ny // 2``).
    x_range : ``(start, stop)`` column range (default all columns).
    """
    v = _array("volume", volume)
    if v.ndim == 3:
        nz = v.shape[0]
        k = nz // 2 if z is None else z
        if not isinstance(k, (int, np.integer)) or isinstance(k, bool) or not -nz <= k < nz:
            raise ValueError(f"z: expected a slice index in [{-nz}, {nz}), got {z!r}")
        v = v[int(k)]
    elif v.ndim == 2:
        if z is not None:
            raise ValueError(f"z: only for 3-D volumes; volume has shape {v.shape}")
    else:
        raise ValueError(f"volume: expected a 3-D volume or a 2-D slice, got shape {v.shape}")
    ny, nx = v.shape
    row = ny // 2 if y is None else y
    if not isinstance(row, (int, np.integer)) or isinstance(row, bool) or not -ny <= row < ny:
        raise ValueError(f"y: expected a row index in [{-ny}, {ny}), got {y!r}")
    line = v[int(row)]
    if x_range is not None:
        try:
            a, b = x_range
        except (TypeError, ValueError):
            raise ValueError(f"x_range: expected (start, stop) column indices, got {x_range!r}") from None
        if not all(isinstance(i, (int, np.integer)) and not isinstance(i, bool) for i in (a, b)):
            raise ValueError(f"x_range: expected (start, stop) integer column indices, got {x_range!r}")
        a, b = int(a), int(b)
        if not 0 <= a < b <= nx:
            raise ValueError(f"x_range: expected 0 <= start < stop <= {nx}, got {x_range!r}")
        line = line[a:b]
    return line.astype(np.float64)


def fov_mask(grid: VolumeGrid, geometry: Geometry, *, margin_px: float = 0.0) -> np.ndarray:
    """Voxels whose centres every view sees: ``(nz, ny, nx)`` bool.

    A voxel counts when, in every view, it lies in front of the source and projects inside the
    detector (pixel index ``-0.5 + margin_px`` to ``n - 0.5 - margin_px`` along both axes).  For
    a full circular scan this is the reconstructable region (a cylinder with conical caps).

    The region one view sees is a convex pyramid, so along each x-row of the grid the voxels
    seen by all views form one interval; it is found from linear inequalities per view, with
    no loop over voxels.
    """
    if not isinstance(grid, VolumeGrid):
        raise ValueError(f"grid: expected a cbct.VolumeGrid, got {type(grid).__name__}")
    if not isinstance(geometry, Geometry):
        raise ValueError(f"geometry: expected a cbct.Geometry, got {type(geometry).__name__}")
    if isinstance(margin_px, (bool, str, bytes)) or not isinstance(margin_px, (int, float, np.integer, np.floating)):
        raise ValueError(f"margin_px: expected a non-negative number of pixels, got {margin_px!r}")
    margin = float(margin_px)
    nv, nu = geometry.shape
    if not (np.isfinite(margin) and margin >= 0 and 2 * margin < min(nu, nv)):
        raise ValueError(f"margin_px: expected a non-negative number below half the detector size, got {margin_px!r}")
    P = geometry.to_matrices()
    xs, ys, zs = grid.axes_mm()
    lo = np.full((grid.nz, grid.ny), -np.inf)
    hi = np.full((grid.nz, grid.ny), np.inf)
    i_lo, i_hi = -0.5 + margin, nu - 0.5 - margin
    j_lo, j_hi = -0.5 + margin, nv - 0.5 - margin
    for view in range(geometry.n_views):  # loop over views; each step is vectorised over (z, y)
        m = P[view]
        # each row of m gives alpha x + beta(y, z)
        alpha = m[:, 0]
        beta = m[:, 1][:, None, None] * ys[None, None, :] + m[:, 2][:, None, None] * zs[None, :, None] + m[:, 3][:, None, None]
        col, row, w = 0, 1, 2
        # constraints A x + B <= 0 (w > 0 is taken as w >= tiny)
        tiny = 1e-12 * np.abs(m[2]).max()
        constraints = (
            (alpha[col] - i_hi * alpha[w], beta[col] - i_hi * beta[w]),
            (i_lo * alpha[w] - alpha[col], i_lo * beta[w] - beta[col]),
            (alpha[row] - j_hi * alpha[w], beta[row] - j_hi * beta[w]),
            (j_lo * alpha[w] - alpha[row], j_lo * beta[w] - beta[row]),
            (-alpha[w], tiny - beta[w]),
        )
        for a_coef, b_coef in constraints:
            if a_coef > 0:
                np.minimum(hi, -b_coef / a_coef, out=hi)
            elif a_coef < 0:
                np.maximum(lo, -b_coef / a_coef, out=lo)
            else:
                # independent of x: the whole row is in or out
                out = b_coef > 0
                lo[out] = np.inf
    return (xs[None, None, :] >= lo[:, :, None]) & (xs[None, None, :] <= hi[:, :, None])
