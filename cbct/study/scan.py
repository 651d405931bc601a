"""The study's scans: the nominal circular scan and its grid, the sine phantom's MTF scan, and
the phantom (its analytic model and voxel volume)."""

from __future__ import annotations

import math

import numpy as np

from ..geometry import Geometry, VolumeGrid, circular_geometry
from .config import StudyConfig

__all__ = ["detector_covering", "nominal_scan", "mtf_scan", "study_phantom", "profile_row_offset", "memory_estimate",
           "check_memory", "band_limit", "phantom_radius_mm"]


def detector_covering(grid: VolumeGrid, sid_mm: float, sdd_mm: float, pitch_mm, margin_px: int) -> tuple[int, int]:
    """Smallest detector shape ``(nv, nu)`` of the given pitch ``(du, dv)`` that sees the whole grid from every
    angle of a circular scan about z (flat detector centred on the central ray), plus a margin."""
    lo, hi = grid.bounds_mm
    radius = float(np.max(np.hypot(np.array([lo[0], hi[0]])[:, None], np.array([lo[1], hi[1]])[None, :])))
    half_height = float(max(abs(lo[2]), abs(hi[2])))
    if radius >= sid_mm:
        raise ValueError(f"size: the volume (radius {radius:.1f} mm) reaches the source (SID {sid_mm} mm)")
    half_u = sdd_mm * radius / math.sqrt(sid_mm**2 - radius**2)
    half_v = sdd_mm * half_height / (sid_mm - radius)
    nu = 2 * math.ceil(half_u / pitch_mm[0]) + 2 * margin_px
    nv = 2 * math.ceil(half_v / pitch_mm[1]) + 2 * margin_px
    return nv, nu


def study_grid(config: StudyConfig) -> VolumeGrid:
    """The reconstruction grid: ``slices`` x ``size`` x ``size`` voxels, centred on the isocentre."""
    return VolumeGrid((config.slices or config.size, config.size, config.size), config.voxel_size_mm)


def _detector_shape(config: StudyConfig, grid: VolumeGrid) -> tuple[int, int]:
    """``(nv, nu)`` of the study's detector: given, or the smallest one covering the grid."""
    if config.detector is None:
        sid = config.source_to_isocentre_mm
        sdd = sid + config.isocentre_to_detector_mm
        nv, _ = detector_covering(grid, sid, sdd, config.pixel_pitch_mm, config.detector_margin_px)
        # columns: the whole phantom across (an analytic head beyond a small grid is not truncated);
        # rows: the grid's slices (FDK filters along rows only)
        radius = phantom_radius_mm(config)
        if radius >= sid:
            raise ValueError(f"size: the volume (radius {radius:.1f} mm) reaches the source (SID {sid} mm)")
        nu = 2 * math.ceil(sdd * radius / math.sqrt(sid**2 - radius**2) / config.pixel_pitch_mm[0]) \
            + 2 * config.detector_margin_px
        return nv, nu
    return tuple(int(n) for n in config.detector)


def memory_estimate(config: StudyConfig) -> int:
    """A lower bound on the host memory (bytes) a study holds at once, computed before any
    work: three float32 copies of one case's projections (projected, noise or filtering copy,
    the filtered views), the per-view geometry (about 0.5 KiB a view: poses, matrices,
    weights) and five volumes (phantom, gold standard, the case, mask, the FDK accumulator)."""
    grid = study_grid(config)
    nv, nu = _detector_shape(config, grid)
    views = int(config.views)
    # and per case x seed about 1 KiB (its record, metrics, task entry) besides its centre slice
    tasks = len(config.selected_cases()) * int(config.seeds)
    per_task = 1024 + 4 * grid.ny * grid.nx
    return (3 * views * nu * nv * 4 + views * 512 + 5 * int(np.prod(grid.shape, dtype=np.int64)) * 4
            + tasks * per_task)


def check_memory(config: StudyConfig, available: int | None = None) -> None:
    """Refuse, in one line and before any work, a study that cannot fit the host's memory."""
    from ..limits import check_host_memory

    grid = study_grid(config)
    nv, nu = _detector_shape(config, grid)
    tasks = len(config.selected_cases()) * int(config.seeds)
    lead = "seeds" if tasks * 1024 > 3 * config.views * nu * nv * 4 else "views"
    check_host_memory(f"{lead}: {config.views} views of {nu} x {nv} pixels, a {config.size}^3 volume and "
                      f"{tasks} case x seed results", memory_estimate(config),
                      "use fewer views or seeds, a smaller detector or a smaller size", available=available)


def nominal_scan(config: StudyConfig) -> tuple[Geometry, VolumeGrid]:
    """The error-free circular scan and the reconstruction grid of a study."""
    grid = study_grid(config)
    sid = config.source_to_isocentre_mm
    sdd = sid + config.isocentre_to_detector_mm
    nv, nu = _detector_shape(config, grid)
    if config.trajectory == "circle":
        angles = np.linspace(0.0, 2 * np.pi, config.views, endpoint=False)
    else:
        angles = np.deg2rad(np.linspace(config.arc_deg[0], config.arc_deg[1], config.views))
    return circular_geometry(angles, sid, sdd, config.pixel_pitch_mm, (nv, nu)), grid


def mtf_scan(config: StudyConfig, nominal: Geometry):
    """The sine phantom, the thin slab of its grid that is reconstructed, and a detector of the
    reference pitch cropped to the rows that slab needs (filtering runs along rows only)."""
    from phantoms import sine_phantom
    from phantoms.sine import DEFAULT_MTF_FREQUENCIES

    freqs = config.mtf_frequencies or DEFAULT_MTF_FREQUENCIES
    sine = sine_phantom(frequencies_lp_per_mm=freqs, voxel_size_mm=config.mtf_voxel_size_mm)
    layout = sine.layout
    band = max(1, config.mtf_half_band)
    z0, z1 = layout.z_index - band, layout.z_index + band + 1
    y0, y1 = layout.y_index - band, layout.y_index + band + 1
    full = sine.grid
    ox, oy, oz = full.origin_mm
    dx, dy, dz = full.voxel_size_mm
    slab = VolumeGrid((z1 - z0, y1 - y0, full.nx), full.voxel_size_mm, (ox, oy + y0 * dy, oz + z0 * dz))
    sid = float(nominal.source_to_isocentre_mm[0])
    sdd = float(nominal.source_to_detector_mm[0])
    _, nu = detector_covering(slab, sid, sdd, config.pixel_pitch_mm, config.detector_margin_px)
    # rows: the slab's height, plus room for the largest position error (1.8 mm) and tilt
    half_height = 0.5 * (z1 - z0) * dz + 4.0
    lo, hi = slab.bounds_mm
    radius = float(np.max(np.abs([lo[:2], hi[:2]])))
    nv = 2 * math.ceil(sdd * half_height / (sid - radius) / config.pixel_pitch_mm[1]) + 2 * config.detector_margin_px
    angles = np.arctan2(nominal.source[:, 1], nominal.source[:, 0])
    geometry = circular_geometry(angles, sid, sdd, config.pixel_pitch_mm, (nv, nu))
    return sine, slab, (z0, y0), geometry


def profile_row_offset(grid: VolumeGrid, phantom: str = "shepp-logan") -> int:
    """Row (offset from the centre row) of the centre slice for the line profiles: for the
    Shepp-Logan phantom through its three small ellipsoids (y = -0.605 of the half-width), as in
    Fig. 5-2; for the head through its resolution insert (y = +20 mm), where the grid reaches it."""
    if phantom == "head":
        offset = int(round(20.0 / grid.voxel_size_mm[1]))
        if abs(offset) < grid.ny // 2:
            return offset
    return int(round(-0.605 * grid.ny / 2))


def phantom_radius_mm(config: StudyConfig) -> float:
    """Radius (mm) about the rotation axis of the part of the phantom the detector must see
    whole: the analytic head's (life size, beyond a small grid), else the grid's."""
    grid = study_grid(config)
    lo, hi = grid.bounds_mm
    radius = float(np.max(np.hypot(np.array([lo[0], hi[0]])[:, None], np.array([lo[1], hi[1]])[None, :])))
    if config.phantom == "head" and not config.phantom_volume:
        from phantoms import head_phantom_3d

        skull = head_phantom_3d()[0]  # the outer skull, axis-aligned: its largest in-plane semi-axis
        radius = max(radius, float(max(skull.semi_axes_mm[:2])))
    return radius


def band_limit(projections: np.ndarray, geometry: Geometry, sigma_mm: float) -> np.ndarray:
    """Projections of the phantom blurred by a 3-D Gaussian of ``sigma_mm`` (its PSF; MTF
    ``exp(-2 pi^2 sigma^2 f^2)``), from the projections of the sharp phantom, in place.

    A 3-D Gaussian blur of the object is, in each view, a 2-D Gaussian blur of its projection
    of ``sigma_mm`` times the magnification -- exact for parallel rays, and for the cone beam
    exact at the isocentre, where the magnification ``SDD/SID`` is taken (an object point at
    depth ``t`` towards the source has ``(1 + t/SID)`` times more; 5 % at the edge of a 64 mm
    field of view, 15 % at a head's skull).  Rows and columns are filtered separately (the
    Gaussian is separable); beyond the detector edges the nearest pixel is repeated.
    """
    from scipy.ndimage import gaussian_filter1d

    if sigma_mm <= 0:
        return projections
    magnification = float(np.mean(geometry.source_to_detector_mm / geometry.source_to_isocentre_mm))
    pitch = np.mean(geometry.pixel_pitch_mm, axis=0)  # (du, dv)
    for axis, p in ((2, pitch[0]), (1, pitch[1])):
        gaussian_filter1d(projections, sigma_mm * magnification / p, axis=axis, mode="nearest", output=projections,
                          truncate=4.0)
    return projections


def study_phantom(config: StudyConfig, grid: VolumeGrid, device):
    """The analytic phantom (None for a loaded volume, or for a blurred one that is ray-marched)
    and its voxel volume on ``grid`` (band-limited by ``phantom_blur_mm``, the reference that
    ``vs_phantom`` compares with and that the ray-marcher projects)."""
    phantom, volume = _unblurred_phantom(config, grid, device)
    if config.phantom_blur_mm > 0:
        from scipy.ndimage import gaussian_filter

        # a clinical head CT volume is band-limited by its scanner: the gold standard and every
        # case see the same object; analytic projections get the same blur on the detector
        sigma_voxels = [config.phantom_blur_mm / h for h in grid.voxel_size_mm[::-1]]  # (z, y, x)
        mode = "nearest" if phantom is not None else "constant"  # the head goes on beyond a small grid
        volume = gaussian_filter(volume, sigma_voxels, mode=mode).astype(np.float32)
        if config.projector != "analytic":
            phantom = None
    return phantom, volume


def _unblurred_phantom(config: StudyConfig, grid: VolumeGrid, device):
    if config.phantom_volume:
        from ..io import read_volume

        volume, vol_grid = read_volume(config.phantom_volume, grid=grid)
        if tuple(volume.shape) != grid.shape:
            raise ValueError(f"phantom_volume: {config.phantom_volume} has shape {volume.shape}, "
                             f"expected {grid.shape} for size {config.size}")
        if config.projector == "analytic":
            raise ValueError("projector: a loaded phantom volume has no analytic line integrals; use projector='raymarch'")
        return None, np.asarray(volume, dtype=np.float32)
    if config.phantom == "head":
        from phantoms import head_phantom_3d

        phantom = head_phantom_3d()
        if config.projector != "analytic":
            lo, hi = phantom.bounds_mm
            glo, ghi = grid.bounds_mm
            if np.any(lo < glo) or np.any(hi > ghi):
                raise ValueError(f"projector: the life-size head ({np.round(hi - lo).astype(int).tolist()} mm) does not fit "
                                 f"the {config.size}^3 grid of {grid.nx * grid.voxel_size_mm[0]:g} mm, so its voxels "
                                 "cannot be ray-marched whole; use projector='analytic' (exact line integrals), a "
                                 "size of at least 400 at 0.5 mm, or phantom='shepp-logan'")
    else:
        from phantoms import shepp_logan_3d

        phantom = shepp_logan_3d(fov_mm=grid.nx * grid.voxel_size_mm[0])
    return phantom, phantom.voxelize(grid, supersample=config.supersample, device=device)
