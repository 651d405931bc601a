"""The sine-wave MTF phantom of the dissertation's chapter 5 (eq. 5.1).

One straight bar along world x, centred on the grid, whose density varies along x only and is
split into consecutive regions::

    | white DC | black DC | f1 (cycles) | f2 (cycles) | ... | fn (cycles) |

Each region is ``margin + body + margin`` long: the body holds the flat level (DC regions) or
``cycles`` whole periods of ``mean + amplitude cos(2 pi f (x - x_ref))`` with ``mean`` and
``amplitude`` taken so the sine runs between the black and the white level; the sine continues
through the margins, which are left out of the measurement so that blur across region edges does
not bias it.  ``x_ref`` is the centre of the first measured voxel, so sampled peaks fall on voxel
centres.  Region edges lie on voxel edges of the grid.

The measurement line is row ``ny // 2`` of slice ``nz // 2`` (the bar is centred on the grid); the
bar is ``bar_height_mm`` tall (y) and ``bar_depth_mm`` deep (z) so that row is far from its
faces.

The phantom is analytic: :meth:`SinePhantom.voxelize` gives exact voxel means (partial volume
included) and :meth:`SinePhantom.line_integrals` exact line integrals (piecewise closed form,
see ``kernels.phantom_kernels.sine_bar_line_integrals``), so projections need not come from
the voxel model.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from cbct.geometry import Geometry, VolumeGrid

from ._launch import project_views

__all__ = ["SineLayout", "SinePhantom", "sine_phantom", "DEFAULT_MTF_FREQUENCIES"]

DEFAULT_MTF_FREQUENCIES = (0.13, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


@dataclass(frozen=True)
class SineLayout:
    """Where :func:`cbct.metrics.mtf` measures a sine phantom (indices into its grid).

    Attributes
    ----------
    grid : the volume grid the indices refer to.
    frequencies_lp_per_mm : the pattern frequencies (line pairs per mm), one region each.
    z_index, y_index : slice and row of the measurement line (``volume[z_index, y_index, :]``).
    regions : per frequency, the measured x-index range ``(start, stop)`` (stop exclusive).
    white_range, black_range : measured x-index ranges of the flat DC regions.
    region_bounds_mm, white_bounds_mm, black_bounds_mm : full x-extent (mm) of each region,
        margins included.
    white_level, black_level : the defined flat densities.
    """

    grid: VolumeGrid
    frequencies_lp_per_mm: tuple
    z_index: int
    y_index: int
    regions: tuple
    white_range: tuple
    black_range: tuple
    region_bounds_mm: tuple
    white_bounds_mm: tuple
    black_bounds_mm: tuple
    white_level: float
    black_level: float


class SinePhantom:
    """The sine-wave bar phantom: analytic description plus its voxel volume.

    Attributes
    ----------
    volume : ``(nz, ny, nx)`` float32 exact voxel means on ``grid``.
    grid : :class:`cbct.VolumeGrid`.
    layout : :class:`SineLayout` for :func:`cbct.metrics.mtf`.

    ``volume, grid, layout = sine_phantom(...)`` unpacks it.
    """

    def __init__(self, grid, layout, box_lo, box_hi, regions):
        self.grid = grid
        self.layout = layout
        self.box_lo_mm = np.asarray(box_lo, dtype=np.float64)
        self.box_hi_mm = np.asarray(box_hi, dtype=np.float64)
        # columns: x_lo, x_hi, mean, amplitude, omega (rad/mm), x_ref (mm)
        self.regions_table = np.asarray(regions, dtype=np.float64)
        self.regions_table.setflags(write=False)
        self.volume = self.voxelize(grid)

    def __iter__(self):
        return iter((self.volume, self.grid, self.layout))

    def __repr__(self) -> str:
        return f"SinePhantom(grid={self.grid.shape}, frequencies={self.layout.frequencies_lp_per_mm})"

    # -- analytic evaluation ---------------------------------------------------------------------
    def _profile_integral(self, x_lo: np.ndarray, x_hi: np.ndarray) -> np.ndarray:
        """Integral of the x-profile over intervals ``[x_lo, x_hi]`` (mm x density), vectorised."""
        t = self.regions_table
        a = np.maximum(x_lo[:, None], t[None, :, 0])
        b = np.minimum(x_hi[:, None], t[None, :, 1])
        length = np.clip(b - a, 0.0, None)
        omega = t[None, :, 4]
        half = 0.5 * omega * length
        # sin(h)/h without dividing by zero (np.sinc is sin(pi x)/(pi x))
        sinc = np.sinc(half / np.pi)
        value = t[None, :, 2] + t[None, :, 3] * np.cos(omega * (0.5 * (a + b) - t[None, :, 5])) * sinc
        return (length * value).sum(axis=1)

    def density_at(self, points_mm) -> np.ndarray:
        """Density at world points ``(..., 3)`` (mm), float64."""
        p = np.asarray(points_mm, dtype=np.float64)
        if p.shape[-1:] != (3,):
            raise ValueError(f"points_mm: expected shape (..., 3), got {p.shape}")
        t = self.regions_table
        x = p[..., 0][..., None]
        inside_region = (x >= t[:, 0]) & (x < t[:, 1])
        value = (t[:, 2] + t[:, 3] * np.cos(t[:, 4] * (x - t[:, 5]))) * inside_region
        in_box = np.all((p[..., 1:] >= self.box_lo_mm[1:]) & (p[..., 1:] <= self.box_hi_mm[1:]), axis=-1)
        return value.sum(axis=-1) * in_box

    def voxelize(self, grid: VolumeGrid | None = None) -> np.ndarray:
        """Exact mean density over each voxel of ``grid`` (default: the phantom's own grid).

        The density is separable (x-profile times the bar's y and z indicator), so the voxel
        mean is the product of the exact x-average and the y and z overlap fractions.
        Returns ``(nz, ny, nx)`` float32.
        """
        grid = self.grid if grid is None else grid
        if not isinstance(grid, VolumeGrid):
            raise ValueError(f"grid: expected a cbct.VolumeGrid, got {type(grid).__name__}")
        xs, ys, zs = grid.axes_mm()
        dx, dy, dz = grid.voxel_size_mm
        px = self._profile_integral(xs - dx / 2, xs + dx / 2) / dx

        def fraction(c, d, lo, hi):
            return np.clip(np.minimum(c + d / 2, hi) - np.maximum(c - d / 2, lo), 0.0, None) / d

        fy = fraction(ys, dy, self.box_lo_mm[1], self.box_hi_mm[1])
        fz = fraction(zs, dz, self.box_lo_mm[2], self.box_hi_mm[2])
        # one float32 outer product: no float64 temporary of the volume's size
        yz = (fz[:, None] * fy[None, :]).astype(np.float32)
        return np.multiply(yz[:, :, None], px.astype(np.float32)[None, None, :])

    # the same signature as EllipsoidPhantom.line_integrals on purpose: both answer the Phantom
    # protocol the study and the CLI call
    def line_integrals(
        self,
        geometry: Geometry,
        *,
        device=None,
        progress: Callable[[int, int], None] | None = None,
    ) -> np.ndarray:
        """Exact line integrals ``(n_views, nv, nu)`` float32 (density x mm) of the continuous
        pattern, rays from the source to each pixel centre as :class:`cbct.Geometry` defines.

        ``device``: None (CUDA if present, else CPU), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``;
        ``progress(views_done, n_views)`` is called after each batch.
        """
        from kernels import phantom_kernels as pk

        t = self.regions_table.astype(np.float32)
        lo = self.box_lo_mm
        hi = self.box_hi_mm

        def inputs(dev):
            import warp as wp

            return [
                wp.vec3(*lo),
                wp.vec3(*hi),
                *(wp.array(np.ascontiguousarray(t[:, k]), dtype=wp.float32, device=dev) for k in range(6)),
            ]

        return project_views(geometry, pk.sine_bar_line_integrals, inputs, device=device, progress=progress)


def _positive(name, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a positive number, got {value!r}") from None
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"{name}: expected a positive number, got {value!r}")
    return v


def sine_phantom(
    grid: VolumeGrid | None = None,
    frequencies_lp_per_mm: Sequence[float] = DEFAULT_MTF_FREQUENCIES,
    voxel_size_mm: float = 0.25,
    *,
    cycles: int = 3,
    margin_mm: float = 1.5,
    dc_length_mm: float = 4.0,
    bar_height_mm: float = 16.0,
    bar_depth_mm: float = 16.0,
    black_level: float = 0.0,
    white_level: float = 1.0,
    padding_mm: float = 4.0,
) -> SinePhantom:
    """Build the sine-wave MTF phantom.

    Parameters
    ----------
    grid : the volume grid.  None: a grid of ``voxel_size_mm`` cubes centred on the isocentre,
        just large enough for the bar plus ``padding_mm`` on every side.  The bar is centred on
        the grid's centre and must fit inside it.
    frequencies_lp_per_mm : pattern frequencies (line pairs per mm); each must be at most the
        grid's Nyquist frequency ``1 / (2 dx)`` (2 lp/mm for 0.25 mm voxels).
    voxel_size_mm : voxel edge when ``grid`` is None (mm); the dissertation used 0.25 mm.
    cycles : whole periods measured in each frequency region.
    margin_mm : length at each end of every region that is not measured (mm).
    dc_length_mm : measured length of each flat (DC) region (mm).
    bar_height_mm, bar_depth_mm : the bar's extent along y and z (mm).
    black_level, white_level : the flat densities; the sines run between them.
    padding_mm : empty space around the bar when ``grid`` is None (mm).

    Returns
    -------
    SinePhantom with ``.volume`` (exact voxel means), ``.grid`` and ``.layout``.
    """
    freqs = np.atleast_1d(np.asarray(frequencies_lp_per_mm, dtype=np.float64))
    if freqs.ndim != 1 or freqs.size == 0 or not np.all(np.isfinite(freqs)) or not np.all(freqs > 0):
        raise ValueError(f"frequencies_lp_per_mm: expected a non-empty list of positive frequencies, got {frequencies_lp_per_mm!r}")
    if isinstance(cycles, bool) or not isinstance(cycles, (int, np.integer)) or cycles < 1:
        raise ValueError(f"cycles: expected a positive integer, got {cycles!r}")
    margin = float(margin_mm)
    if not (np.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin_mm: expected a non-negative number, got {margin_mm!r}")
    dc_len = _positive("dc_length_mm", dc_length_mm)
    height = _positive("bar_height_mm", bar_height_mm)
    depth = _positive("bar_depth_mm", bar_depth_mm)
    black, white = float(black_level), float(white_level)
    if not (np.isfinite(black) and np.isfinite(white) and white > black):
        raise ValueError(f"white_level: expected a finite level above black_level ({black_level!r}), got {white_level!r}")
    if white + black <= 0:
        raise ValueError("black_level, white_level: eq. 5.1 needs white + black > 0")

    if grid is None:
        dx = _positive("voxel_size_mm", voxel_size_mm)
    else:
        if not isinstance(grid, VolumeGrid):
            raise ValueError(f"grid: expected a cbct.VolumeGrid or None, got {type(grid).__name__}")
        dx = grid.voxel_size_mm[0]
    nyquist = 1.0 / (2.0 * dx)
    too_high = freqs[freqs > nyquist * (1 + 1e-9)]
    if too_high.size:
        raise ValueError(
            f"frequencies_lp_per_mm: {too_high[0]:g} lp/mm is above the grid's Nyquist frequency "
            f"{nyquist:g} lp/mm (voxel size {dx:g} mm)"
        )

    # region lengths in whole voxels: DC white, DC black, then one per frequency
    def n_vox(length_mm):
        return int(np.ceil(length_mm / dx - 1e-9))

    margin_vox = n_vox(margin) if margin > 0 else 0
    body = [n_vox(dc_len), n_vox(dc_len)] + [n_vox(cycles / f) for f in freqs]
    counts = [b + 2 * margin_vox for b in body]
    n_total = int(sum(counts))

    if grid is None:
        pad = n_vox(padding_mm) if padding_mm > 0 else 0
        nx = n_total + 2 * pad
        ny = n_vox(height) + 2 * pad
        nz = n_vox(depth) + 2 * pad
        grid = VolumeGrid((nz, ny, nx), (dx, dx, dx))
    if grid.nx < n_total:
        raise ValueError(
            f"grid: {grid.nx} voxels along x are too few for the sine pattern ({n_total} voxels of {dx:g} mm needed)"
        )
    centre = grid.centre_mm
    lo_bounds, hi_bounds = grid.bounds_mm
    for axis, size, name in ((1, height, "bar_height_mm"), (2, depth, "bar_depth_mm")):
        if centre[axis] - size / 2 < lo_bounds[axis] - 1e-9 or centre[axis] + size / 2 > hi_bounds[axis] + 1e-9:
            raise ValueError(f"{name}: the bar ({size:g} mm) does not fit in the grid along {'xyz'[axis]}")

    # first voxel of the bar so the bar is centred on the grid (edges on voxel edges)
    first = (grid.nx - n_total) // 2
    x_edge = grid.origin_mm[0] - dx / 2 + first * dx
    regions = []  # x_lo, x_hi, mean, amplitude, omega, x_ref
    ranges = []
    bounds = []
    mean, amplitude = 0.5 * (white + black), 0.5 * (white - black)
    start = first
    for k, count in enumerate(counts):
        lo_mm = x_edge + (start - first) * dx
        hi_mm = lo_mm + count * dx
        measured = (start + margin_vox, start + count - margin_vox)
        x_ref = grid.origin_mm[0] + measured[0] * dx
        if k == 0:
            regions.append((lo_mm, hi_mm, white, 0.0, 0.0, x_ref))
        elif k == 1:
            regions.append((lo_mm, hi_mm, black, 0.0, 0.0, x_ref))
        else:
            regions.append((lo_mm, hi_mm, mean, amplitude, 2 * np.pi * freqs[k - 2], x_ref))
        ranges.append(tuple(int(i) for i in measured))
        bounds.append((float(lo_mm), float(hi_mm)))
        start += count

    box_lo = (x_edge, centre[1] - height / 2, centre[2] - depth / 2)
    box_hi = (x_edge + n_total * dx, centre[1] + height / 2, centre[2] + depth / 2)
    # measurement line: the grid's centre row of its centre slice
    # (the bar is centred on the grid, so the centre row and slice pass through its middle)
    z_index = grid.nz // 2
    y_index = grid.ny // 2
    layout = SineLayout(
        grid=grid,
        frequencies_lp_per_mm=tuple(float(f) for f in freqs),
        z_index=int(z_index),
        y_index=int(y_index),
        regions=tuple(ranges[2:]),
        white_range=ranges[0],
        black_range=ranges[1],
        region_bounds_mm=tuple(bounds[2:]),
        white_bounds_mm=bounds[0],
        black_bounds_mm=bounds[1],
        white_level=white,
        black_level=black,
    )
    return SinePhantom(grid, layout, box_lo, box_hi, regions)
