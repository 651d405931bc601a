"""Detector counts to line integrals, bad pixels, detector binning and cropping.

A real scanner gives detector *counts* ``I``, a flat (open-beam) field ``F`` and a dark field
``D``; the projectors and FDK take line integrals ``p = -log((I - D) / (F - D))`` (Beer-Lambert).
:class:`Preprocessor` holds everything one acquisition needs (flat/dark fields or an air region,
a bad-pixel mask, a crop window and a binning factor) and converts any block of views, so it
streams: :func:`preprocessed_reader` wraps a :class:`cbct.io.BlockReader` of counts into one of
line integrals, and :meth:`Preprocessor.geometry` gives the matching :class:`~cbct.Geometry`
(cropping moves the detector centre, binning multiplies the pixel pitch).

Order of operations, per view: dark subtraction and flat (or air-region I0) normalisation;
non-positive transmissions clipped (and counted); ``-log``; bad pixels replaced by linear
interpolation along their row between the nearest good pixels (along the column where the
whole row is bad); crop; bin (mean of ``bv x bu`` pixels, a trailing partial bin dropped).

Conventions: images are ``(nv, nu)`` = (rows, columns) as the projections; a region or crop
window is ``(row_start, row_stop, col_start, col_stop)``, Python half-open, in pixels of the raw
detector.
"""

from __future__ import annotations

import numpy as np

from .geometry import Geometry, _check_geometry

__all__ = ["Preprocessor", "line_integrals", "to_counts", "crop_detector", "bin_detector", "crop_geometry",
           "bin_geometry", "bad_pixel_interpolator", "preprocessed_reader", "average_field"]

#: where (I - D) is not positive the transmission is clipped to this many counts over the
#: flat's (F - D): a "half a count" floor, small but finite (-log of it is a large line integral)
DEFAULT_CLIP_COUNTS = 0.5


def _window(name: str, window, shape) -> tuple[int, int, int, int]:
    """``(r0, r1, c0, c1)`` inside ``shape = (nv, nu)`` with ``r0 < r1``, ``c0 < c1``."""
    try:
        values = [float(x) for x in window]
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected (row_start, row_stop, col_start, col_stop), got {window!r}") from None
    if len(values) != 4 or not all(x == int(x) for x in values):
        raise ValueError(f"{name}: expected 4 integers (row_start, row_stop, col_start, col_stop), got {window!r}")
    r0, r1, c0, c1 = (int(x) for x in values)
    nv, nu = shape
    if not (0 <= r0 < r1 <= nv and 0 <= c0 < c1 <= nu):
        raise ValueError(f"{name}: ({r0}, {r1}, {c0}, {c1}) is not a non-empty window of the {nv} x {nu} "
                         "(rows x columns) detector (half-open: row_start < row_stop <= rows)")
    return r0, r1, c0, c1


def _factors(name: str, factor) -> tuple[int, int]:
    f = np.atleast_1d(np.asarray(factor))
    if f.size == 1:
        f = np.repeat(f, 2)
    if f.size != 2 or not np.all(np.isfinite(f.astype(float))) or np.any(f != np.round(f)) or np.any(f < 1):
        raise ValueError(f"{name}: expected a positive integer or (rows, columns) of positive integers, got {factor!r}")
    return int(f[0]), int(f[1])


def average_field(field, name: str = "field") -> np.ndarray:
    """Mean of a stack of flat or dark frames ``(k, nv, nu)`` (or one frame ``(nv, nu)``), float64."""
    a = np.asarray(field, dtype=np.float64)
    if a.ndim == 2:
        return a
    if a.ndim != 3 or a.shape[0] < 1:
        raise ValueError(f"{name}: expected an image (nv, nu) or a stack (k, nv, nu), got shape {a.shape}")
    return a.mean(axis=0)


# -- geometry of a cropped / binned detector ------------------------------------------------------

def crop_geometry(geometry: Geometry, window) -> Geometry:
    """The geometry of the detector window ``(r0, r1, c0, c1)``: same pitch, the centre moved to
    the window's centre, shape ``(r1 - r0, c1 - c0)``."""
    g = _check_geometry(geometry)
    r0, r1, c0, c1 = _window("crop", window, g.shape)
    nv, nu = g.shape
    di = (c0 + c1 - 1) / 2.0 - (nu - 1) / 2.0  # new centre column in old pixel indices, from the old centre
    dj = (r0 + r1 - 1) / 2.0 - (nv - 1) / 2.0
    return Geometry(g.source, g.detector + di * g.u + dj * g.v, g.u, g.v, (r1 - r0, c1 - c0))


def bin_geometry(geometry: Geometry, factor) -> Geometry:
    """The geometry of ``bv x bu`` binning: pitch times the factor, ``nv // bv`` rows and
    ``nu // bu`` columns (a trailing partial bin dropped, which moves the centre)."""
    g = _check_geometry(geometry)
    bv, bu = _factors("binning", factor)
    nv, nu = g.shape
    if nv // bv < 1 or nu // bu < 1:
        raise ValueError(f"binning: {bv} x {bu} is larger than the {nv} x {nu} detector")
    used = crop_geometry(g, (0, (nv // bv) * bv, 0, (nu // bu) * bu))
    return Geometry(used.source, used.detector, bu * used.u, bv * used.v, (nv // bv, nu // bu))


def crop_detector(projections, geometry: Geometry, window):
    """``(projections[:, r0:r1, c0:c1], crop_geometry(geometry, window))``."""
    g = _check_geometry(geometry)
    p = np.asarray(projections)
    if p.shape[-2:] != g.shape:
        raise ValueError(f"projections: shape {p.shape} does not match the geometry's detector {g.shape}")
    r0, r1, c0, c1 = _window("crop", window, g.shape)
    return p[..., r0:r1, c0:c1], crop_geometry(g, window)


def _bin_block(p: np.ndarray, bv: int, bu: int) -> np.ndarray:
    nv, nu = p.shape[-2:]
    mv, mu = (nv // bv) * bv, (nu // bu) * bu
    p = p[..., :mv, :mu]
    return p.reshape(*p.shape[:-2], mv // bv, bv, mu // bu, bu).mean(axis=(-3, -1))


def bin_detector(projections, geometry: Geometry, factor):
    """``(binned projections, bin_geometry(geometry, factor))``: the mean of each ``bv x bu``
    block of pixels (line integrals average like the detector would over the larger pixel, to
    first order)."""
    g = _check_geometry(geometry)
    p = np.asarray(projections, dtype=np.float32)
    if p.shape[-2:] != g.shape:
        raise ValueError(f"projections: shape {p.shape} does not match the geometry's detector {g.shape}")
    bv, bu = _factors("binning", factor)
    return _bin_block(p, bv, bu).astype(np.float32), bin_geometry(g, factor)


# -- bad pixels ------------------------------------------------------------------------------------

def _nearest_good(good: np.ndarray, axis: int):
    """Index of the nearest good pixel before / after each pixel along ``axis`` (-1 / n: none)."""
    n = good.shape[axis]
    idx = np.arange(n).reshape([-1 if a == axis else 1 for a in range(2)])
    idx = np.broadcast_to(idx, good.shape)
    before = np.maximum.accumulate(np.where(good, idx, -1), axis=axis)
    flipped = np.flip(np.where(good, idx, n), axis=axis)
    after = np.flip(np.minimum.accumulate(flipped, axis=axis), axis=axis)
    return before, after, n


def bad_pixel_interpolator(mask):
    """A function ``fix(block)`` replacing the pixels where ``mask`` (``(nv, nu)``, True = bad) is
    set, in a ``(k, nv, nu)`` block, in place: linear interpolation along the row between the
    nearest good pixels on either side (the nearest one where only one side has any), along the
    column where the whole row is bad.  Raises ``ValueError`` if every pixel is bad."""
    bad = np.asarray(mask, dtype=bool)
    if bad.ndim != 2:
        raise ValueError(f"bad pixel mask: expected an image (nv, nu), got shape {bad.shape}")
    if bad.all():
        raise ValueError("bad pixel mask: every pixel is marked bad")
    good = ~bad
    row_has_good = good.any(axis=1)
    rows, cols = np.nonzero(bad & row_has_good[:, None])
    before, after, n = _nearest_good(good, axis=1)
    lo, hi = before[rows, cols], after[rows, cols]
    lo_c, hi_c = np.where(lo < 0, hi, lo), np.where(hi >= n, lo, hi)
    span = (hi_c - lo_c).astype(np.float64)
    w_hi = np.where(span > 0, (cols - lo_c) / np.where(span > 0, span, 1), 0.0)
    # whole rows bad: along the column between the nearest rows that have good pixels
    good_rows = np.broadcast_to(row_has_good[:, None], bad.shape)
    rrows, rcols = np.nonzero(~good_rows)
    rb, ra, rn = _nearest_good(good_rows, axis=0)
    rlo, rhi = rb[rrows, rcols], ra[rrows, rcols]
    rlo_c, rhi_c = np.where(rlo < 0, rhi, rlo), np.where(rhi >= rn, rlo, rhi)
    rspan = (rhi_c - rlo_c).astype(np.float64)
    rw_hi = np.where(rspan > 0, (rrows - rlo_c) / np.where(rspan > 0, rspan, 1), 0.0)

    def fix(block: np.ndarray) -> np.ndarray:
        if block.shape[-2:] != bad.shape:
            raise ValueError(f"bad pixel mask: shape {bad.shape} does not match the projections' {block.shape[-2:]}")
        if rows.size:
            block[:, rows, cols] = (1 - w_hi) * block[:, rows, lo_c] + w_hi * block[:, rows, hi_c]
        if rrows.size:  # rows without good pixels, from rows already complete
            block[:, rrows, rcols] = (1 - rw_hi) * block[:, rlo_c, rcols] + rw_hi * block[:, rhi_c, rcols]
        return block

    fix.n_bad = int(bad.sum())
    return fix


# -- counts <-> line integrals ----------------------------------------------------------------------

class Preprocessor:
    """Counts to line integrals for one acquisition, view block by view block.

    Parameters
    ----------
    detector_shape : (nv, nu) of the raw images.
    n_views : number of views (needed for per-view fields).
    flat, dark : flat (open beam) and dark fields: an image ``(nv, nu)``, a stack of frames to be
        averaged ``(k, nv, nu)`` (``per_view=False``), or one frame per view ``(n_views, nv, nu)``
        (``per_view=True``).  ``dark`` defaults to 0.
    per_view : the 3-D flat/dark stacks hold one frame per view instead of frames to average.
    air_region : ``(r0, r1, c0, c1)``: instead of a flat field, the unattenuated intensity I0 of
        each view is the mean of ``I - dark`` over this (object-free) window of that view.
    bad_pixels : ``(nv, nu)`` mask, True (non-zero) = bad: interpolated after the logarithm.
    crop : ``(r0, r1, c0, c1)`` window of the raw detector kept (applied before binning).
    binning : ``b`` or ``(bv, bu)``: mean of ``bv x bu`` pixels.
    clip_counts : floor for ``I - dark`` (and for the air-region I0): where it is not positive,
        the transmission uses this many counts instead; how often is counted in
        :attr:`n_clipped`.
    names : ``{"flat": "...", "dark": "...", "bad_pixels": "..."}`` used in error messages (file
        names from the config).

    Raises ``ValueError`` (one line, naming the field) where the shapes do not match the
    detector, where the flat field is not brighter than the dark field at a good pixel, or
    where neither a flat field nor an air region is given.
    """

    def __init__(self, detector_shape, n_views: int, *, flat=None, dark=None, per_view: bool = False,
                 air_region=None, bad_pixels=None, crop=None, binning=None,
                 clip_counts: float = DEFAULT_CLIP_COUNTS, names: dict | None = None, counts: bool = True):
        names = {"flat": "flat field", "dark": "dark field", "bad_pixels": "bad pixel mask", **(names or {})}
        self.detector_shape = (int(detector_shape[0]), int(detector_shape[1]))
        self.n_views = int(n_views)
        nv, nu = self.detector_shape
        self.counts = bool(counts)
        if not self.counts and (flat is not None or dark is not None or air_region is not None):
            raise ValueError("preprocessing: flat, dark and air region are for counts (counts=False: the input is line integrals)")
        if self.counts and (flat is None) == (air_region is None):
            raise ValueError("preprocessing: give either a flat field or an air region for I0 (exactly one)")
        if not (np.isfinite(clip_counts) and clip_counts > 0):
            raise ValueError(f"clip_counts: expected a positive number of counts, got {clip_counts!r}")
        self.clip_counts = float(clip_counts)
        self.per_view = bool(per_view)
        self.bad = None
        if bad_pixels is not None:
            bad = np.asarray(bad_pixels)
            if bad.ndim == 3 and bad.shape[0] == 1:
                bad = bad[0]
            if bad.shape != self.detector_shape:
                raise ValueError(f"{names['bad_pixels']}: shape {bad.shape}, expected the detector's {self.detector_shape} "
                                 "(rows, columns)")
            self.bad = bad != 0
            self._fix = bad_pixel_interpolator(self.bad)
        self.dark = self._field(dark, names["dark"]) if dark is not None else np.zeros((1, nv, nu))
        self.flat = None
        self.air_region = None
        if flat is not None:
            self.flat = self._field(flat, names["flat"])
            self.open_counts = self.flat - self.dark  # broadcast (1 | n_views, nv, nu)
            ok = self.open_counts > 0
            if self.bad is not None:
                ok |= self.bad[None]
            if not ok.all():
                k, j, i = (int(x[0]) for x in np.nonzero(~ok))
                what = f"view {k}, " if self.open_counts.shape[0] > 1 else ""
                raise ValueError(f"{names['flat']}: flat field not brighter than the dark field {names['dark']} at "
                                 f"{int((~ok).sum())} pixel(s) (first at {what}row {j}, column {i}); expected flat > dark "
                                 "wherever the pixel is not marked bad")
        elif air_region is not None:
            self.air_region = _window("air region", air_region, self.detector_shape)
        self.crop = None if crop is None else _window("crop", crop, self.detector_shape)
        cropped = self.detector_shape if self.crop is None else (self.crop[1] - self.crop[0], self.crop[3] - self.crop[2])
        self.binning = None if binning is None else _factors("binning", binning)
        if self.binning is not None and (cropped[0] // self.binning[0] < 1 or cropped[1] // self.binning[1] < 1):
            raise ValueError(f"binning: {self.binning[0]} x {self.binning[1]} is larger than the {cropped[0]} x {cropped[1]} "
                             "detector")
        self.output_shape = cropped if self.binning is None else (cropped[0] // self.binning[0],
                                                                  cropped[1] // self.binning[1])
        self.n_clipped = 0

    def _field(self, field, name: str) -> np.ndarray:
        a = np.asarray(field, dtype=np.float64)
        if a.ndim == 2:
            a = a[None]
        if a.ndim != 3 or a.shape[1:] != self.detector_shape:
            raise ValueError(f"{name}: shape {a.shape}, expected the detector's {self.detector_shape} (rows, columns) "
                             f"or a stack (k, {self.detector_shape[0]}, {self.detector_shape[1]})")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: holds NaN or Inf")
        if self.per_view:
            if a.shape[0] != self.n_views:
                raise ValueError(f"{name}: {a.shape[0]} frames, expected one per view ({self.n_views}) for per-view fields")
            return a
        return a.mean(axis=0, keepdims=True)

    def geometry(self, geometry: Geometry) -> Geometry:
        """The geometry of the output line integrals (cropped and binned like the images)."""
        g = _check_geometry(geometry)
        if g.shape != self.detector_shape:
            raise ValueError(f"geometry: detector {g.shape}, expected the raw images' {self.detector_shape}")
        if self.crop is not None:
            g = crop_geometry(g, self.crop)
        if self.binning is not None:
            g = bin_geometry(g, self.binning)
        return g

    def __call__(self, counts, start: int = 0) -> np.ndarray:
        """Line integrals ``(k, *output_shape)`` float32 of counts ``(k, nv, nu)`` of views
        ``start .. start + k - 1``.  Adds the clipped pixels to :attr:`n_clipped`."""
        c = np.asarray(counts, dtype=np.float64)
        if c.ndim == 2:
            c = c[None]
        if c.ndim != 3 or c.shape[1:] != self.detector_shape:
            raise ValueError(f"counts: shape {c.shape}, expected (views, {self.detector_shape[0]}, {self.detector_shape[1]})")
        k = c.shape[0]
        if not self.counts:
            return self._detector(c.astype(np.float32))
        if self.per_view and not (0 <= start and start + k <= self.n_views):
            raise ValueError(f"counts: views {start}..{start + k - 1} outside the {self.n_views} per-view fields")
        sel = slice(start, start + k) if self.per_view else slice(0, 1)
        signal = c - self.dark[sel]
        if self.flat is not None:
            open_counts = self.open_counts[sel]
        else:
            r0, r1, c0, c1 = self.air_region
            open_counts = np.maximum(signal[:, r0:r1, c0:c1].mean(axis=(1, 2)), self.clip_counts)[:, None, None]
        low = ~(signal > 0)
        if self.bad is not None:
            low &= ~self.bad[None]
        self.n_clipped += int(low.sum())
        with np.errstate(divide="ignore", invalid="ignore"):  # only at bad pixels, replaced below
            p = -np.log(np.maximum(signal, self.clip_counts) / open_counts)
        return self._detector(p.astype(np.float32))

    def _detector(self, p: np.ndarray) -> np.ndarray:
        """Bad pixels, crop and binning of line integrals."""
        if self.bad is not None:
            self._fix(p)
        if self.crop is not None:
            r0, r1, c0, c1 = self.crop
            p = p[:, r0:r1, c0:c1]
        if self.binning is not None:
            p = _bin_block(p, *self.binning)
        return np.ascontiguousarray(p, dtype=np.float32)


def line_integrals(counts, flat=None, dark=None, *, per_view: bool = False, air_region=None, bad_pixels=None,
                   clip_counts: float = DEFAULT_CLIP_COUNTS, stats: dict | None = None) -> np.ndarray:
    """``-log((counts - dark) / (flat - dark))`` (or over the air region's mean) of a stack
    ``(n_views, nv, nu)``, float32, bad pixels interpolated; see :class:`Preprocessor`.
    ``stats["clipped"]`` receives the number of non-positive ``counts - dark`` values clipped."""
    c = np.asarray(counts)
    if c.ndim != 3:
        raise ValueError(f"counts: expected (n_views, nv, nu), got shape {c.shape}")
    pre = Preprocessor(c.shape[1:], c.shape[0], flat=flat, dark=dark, per_view=per_view, air_region=air_region,
                       bad_pixels=bad_pixels, clip_counts=clip_counts)
    out = pre(c)
    if stats is not None:
        stats["clipped"] = pre.n_clipped
    return out


def to_counts(line_integrals_, flat, dark=0.0, *, rng=None) -> np.ndarray:
    """Simulated detector counts ``dark + Poisson((flat - dark) exp(-p))`` (``rng``: a numpy
    Generator, or None for the expected counts without noise), float64."""
    p = np.asarray(line_integrals_, dtype=np.float64)
    mean = (np.asarray(flat, dtype=np.float64) - dark) * np.exp(-p)
    counts = mean if rng is None else rng.poisson(mean).astype(np.float64)
    return counts + dark


def preprocessed_reader(reader, pre: Preprocessor):
    """A :class:`cbct.io.BlockReader` of line integrals ``(n_views, *pre.output_shape)`` that
    reads counts from ``reader`` block by block and converts them with ``pre``."""
    from .io import BlockReader

    n = reader.shape[0]
    if reader.shape[1:] != pre.detector_shape:
        raise ValueError(f"{reader.name}: images of {reader.shape[1]} x {reader.shape[2]} (rows x columns), expected "
                         f"{pre.detector_shape[0]} x {pre.detector_shape[1]}")
    if pre.per_view and n != pre.n_views:
        raise ValueError(f"{reader.name}: {n} views, expected {pre.n_views} (one per per-view flat/dark frame)")
    return BlockReader(reader.name, (n, *pre.output_shape), lambda a, b: pre(reader.read(a, b), a), reader.close)


def config_preprocessor(config):
    """The :class:`Preprocessor` a back-projector config asks for (``input file flat``,
    ``input file dark``, ``flat and dark fields``, ``air region``, ``bad pixel mask``,
    ``detector crop``, ``detector binning``; a DXchange projections file brings its own
    ``data_white``/``data_dark`` frames), or None when the projections are line integrals
    already and nothing is cropped or binned.  Errors name the config line or the file."""
    from .scanner_files import is_dxchange, read_dxchange_fields, read_field

    nv, nu = config.detector_shape
    flat = dark = None
    names = {}
    if config.flat_path is not None:
        flat = read_field(config.flat_path, "flat field")
        names["flat"] = config.flat_path
    if config.dark_path is not None:
        dark = read_field(config.dark_path, "dark field")
        names["dark"] = config.dark_path
    air = config.air_region
    if is_dxchange(config.projections_path):
        fields = read_dxchange_fields(config.projections_path)
        if fields["flat"] is not None or fields["dark"] is not None:
            if config.flat_path is not None or config.dark_path is not None or air is not None:
                given = "input file flat" if config.flat_path else "input file dark" if config.dark_path else "air region"
                raise ValueError(f"{config.where(given)}: {config.projections_path} holds its own flat and dark frames "
                                 "(/exchange/data_white, data_dark); remove this line or use a file without them")
            flat, dark = fields["flat"], fields["dark"]
            names = {"flat": f"{config.projections_path}: /exchange/data_white",
                     "dark": f"{config.projections_path}: /exchange/data_dark"}
    counts = flat is not None or air is not None
    if not counts and not (config.bad_pixel_path or config.crop or config.binning):
        return None
    bad = None
    if config.bad_pixel_path is not None:
        bad = read_field(config.bad_pixel_path, "bad pixel mask")
        names["bad_pixels"] = config.bad_pixel_path
    try:
        pre = Preprocessor((nv, nu), config.n_projections, flat=flat, dark=dark,
                           per_view=config.field_mode == "per view", air_region=air, bad_pixels=bad,
                           crop=config.crop, binning=config.binning, names=names, counts=counts)
    except ValueError as exc:
        text = str(exc)
        for key, field in (("air region", "air region"), ("detector crop", "crop"), ("detector binning", "binning")):
            if text.startswith(field + ":") and key in config.lines:
                raise ValueError(f"{config.where(key)}: {text[len(field) + 1:].strip()}") from None
        raise
    return pre
