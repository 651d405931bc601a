"""FDK (Feldkamp-Davis-Kress) reconstruction for arbitrary per-view poses.

One call, :func:`fdk`, goes from projections + geometry + grid to a volume in the phantom's
attenuation units.  The steps are public too:

1. :func:`trajectory_angles` fits the rotation axis and centre to the source positions and
   measures each view's azimuth about it; :func:`view_weights` turns the angular gaps into
   per-view weights (so unevenly spaced or jittered views stay quantitative) and
   :func:`parker_weights` gives the short-scan redundancy weights.
2. :func:`filter_projections` applies the cosine pre-weighting and the ramp filter along the
   detector rows (:func:`ramp_filter_rows`).
3. :func:`fdk_backproject` is the voxel-driven backprojection with the ``1/w^2`` weight (``w``
   as in :meth:`cbct.Geometry.to_matrices`) and the per-view weights.

Scaling convention
------------------
FDK is formulated on a virtual detector through the rotation axis, perpendicular to the
direction ``e_c`` from the source to the axis (``D`` = source-to-axis distance).  For each real
pixel with ray ``r``: the projection is multiplied by the cosine ``(r.e_c)/|r|``, every detector
row is convolved with the Kak-Slaney band-limited ramp of unit pitch (``h[0] = 1/4``,
``h[odd n] = -1/(pi n)^2``, zero padded to the next power of two >= 2 nu), and the result is
divided by the local virtual pitch ``dt/di`` (mm per column, the ramp being covariant under the
projective map between real and virtual columns) and multiplied by ``(D/iso)^2 ((r.n)/(r.e_c))^2``,
which converts Feldkamp's ``(D/U)^2`` (``U`` = depth along ``e_c``) into the backprojector's
``1/w^2`` (``w`` = depth along the detector normal ``n`` over the isocentre's depth ``iso``,
:meth:`cbct.Geometry.to_matrices`).  The backprojection then sums ``weight_k q_k(i, j) / w^2`` with ``weight_k`` half the
view's angular share (``Δβ_k / 2``, full scan) or its whole share with Parker-weighted
projections (short scan).  For a detector facing the axis this is textbook FDK
(pitch ``|u| D / SDD``); tilted or rolled detectors need no rebinning.  A uniform region
reconstructs to its attenuation value.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from .device import cpu_parallel_map, cpu_workers, init_warp, resolve_device, split_range, to_device, to_host
from .geometry import Geometry, VolumeGrid
from .projectors import (
    _check_geometry,
    _check_grid,
    _device_float32,
    _host_float32,
    _is_warp_array,
    _load_kernels,
    _report,
    _view_chunks,
)

__all__ = [
    "fdk",
    "filter_projections",
    "fdk_backproject",
    "ramp_filter_rows",
    "ramp_filter_response",
    "trajectory_angles",
    "TrajectoryAngles",
    "view_weights",
    "parker_weights",
    "cosine_weights",
    "FILTERS",
]

Progress = Optional[Callable[[int, int], None]]

FILTERS = ("ram-lak", "shepp-logan", "cosine", "hamming", "hann")

# Detector pixels per view chunk in FDK (floats): the padded FFT needs several times this.
_FDK_CHUNK_PIXELS = 1 << 22

# A trajectory is a short scan when its largest angular gap is both larger than this and
# larger than _GAP_RATIO times the median gap (a full scan with jittered views is not).
_SHORT_SCAN_MIN_GAP_RAD = math.radians(10.0)
_GAP_RATIO = 4.0


# -- trajectory ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrajectoryAngles:
    """Angles of the views about the trajectory's rotation axis.

    Attributes
    ----------
    axis : (3,) unit vector, the rotation axis (oriented along the mean detector row axis ``v``).
    centre_mm : (3,) a point on the axis, in the plane of the source positions (mm).
    azimuth_rad : (n_views,) source azimuth about ``axis`` (right-hand rule), in [0, 2 pi).
    step_rad : (n_views,) each view's angular share for a full scan: half the gaps to its two
        neighbours in azimuth order, wrapping round (sums to 2 pi).
    arc_step_rad : (n_views,) the same for the arc that leaves out the largest gap (the end
        views get half their one gap; sums to ``coverage_rad``).
    largest_gap_rad : the largest angular gap between consecutive views (wrapping round).
    coverage_rad : ``2 pi - largest_gap_rad``, the arc the views span.
    arc_start_rad : azimuth of the first view of that arc (just after the largest gap).
    median_gap_rad : median gap between consecutive views.
    fan_half_angle_rad : largest angle, about the axis, between a ray to a detector corner pixel
        and the ray towards the axis (the short-scan fan half angle).
    """

    axis: np.ndarray
    centre_mm: np.ndarray
    azimuth_rad: np.ndarray
    step_rad: np.ndarray
    arc_step_rad: np.ndarray
    largest_gap_rad: float
    coverage_rad: float
    arc_start_rad: float
    median_gap_rad: float
    fan_half_angle_rad: float

    @property
    def is_short_scan(self) -> bool:
        """True when the views leave a gap that a full-scan weighting cannot bridge."""
        return bool(
            self.largest_gap_rad > _SHORT_SCAN_MIN_GAP_RAD and self.largest_gap_rad > _GAP_RATIO * self.median_gap_rad
        )

    def arc_position_rad(self) -> np.ndarray:
        """Azimuth of each view measured from :attr:`arc_start_rad` along the arc, in [0, 2 pi)."""
        return np.mod(self.azimuth_rad - self.arc_start_rad, 2 * np.pi)


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _plane_basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.eye(3)[int(np.argmin(np.abs(axis)))]
    e1 = _unit(np.cross(axis, helper))
    return e1, np.cross(axis, e1)


def _fit_axis_and_centre(geometry: Geometry, axis) -> tuple[np.ndarray, np.ndarray]:
    src = geometry.source
    n = len(src)
    mean_v = np.sum(_unit(geometry.v), axis=0)
    mean = src.mean(axis=0)
    spread = src - mean
    planar = False
    if axis is not None:
        axis = np.asarray(axis, dtype=np.float64)
        if axis.shape != (3,) or not np.all(np.isfinite(axis)) or not np.linalg.norm(axis) > 0:
            raise ValueError(f"rotation_axis: expected a non-zero finite 3-vector, got {axis!r}")
        axis = _unit(axis)
        planar = n >= 3
    elif n >= 3:
        _, sv, vt = np.linalg.svd(spread, full_matrices=False)
        if sv[1] > 1e-6 * max(sv[0], 1e-300):
            axis, planar = vt[2], True
    if axis is None:
        # sources (nearly) collinear: the detector rows of a circular scan run along the axis
        if not np.linalg.norm(mean_v) > 0:
            raise ValueError("geometry: cannot infer a rotation axis (give rotation_axis=)")
        axis = _unit(mean_v)
    if np.dot(axis, mean_v) < 0:
        axis = -axis
    centre = None
    if planar:
        e1, e2 = _plane_basis(axis)
        x, y = spread @ e1, spread @ e2
        # Kasa circle fit: x^2 + y^2 = 2 a x + 2 b y + c
        A = np.stack([2 * x, 2 * y, np.ones_like(x)], axis=1)
        sol, _, rank, _ = np.linalg.lstsq(A, x * x + y * y, rcond=None)
        if rank == 3 and np.all(np.isfinite(sol)):
            radius = np.hypot(x - sol[0], y - sol[1])
            # sources scattered rather than on a circle: the fit means nothing
            if np.std(radius) <= 0.1 * np.mean(radius):
                centre = mean + sol[0] * e1 + sol[1] * e2
    if centre is None:
        # fall back on the isocentre (the world origin, :mod:`cbct.geometry`), moved into the source plane
        centre = np.dot(mean, axis) * axis
    return axis, centre


def trajectory_angles(geometry: Geometry, *, rotation_axis=None) -> TrajectoryAngles:
    """Fit the rotation axis and centre of a trajectory and measure its views' angles.

    The axis is the normal of the best-fit plane of the source positions (or ``rotation_axis``
    if given), the centre the least-squares circle through the sources in that plane (the
    world origin, moved into that plane, when the sources are collinear, fewer than three or
    not on a circle (radii scattered by more than 10%)).  Works for any poses,
    e.g. a tilted or shifted circle, jittered robot poses or uneven angular spacing.

    Parameters
    ----------
    geometry : Geometry
    rotation_axis : (3,), optional
        The rotation axis direction, if known.

    Returns
    -------
    TrajectoryAngles
    """
    geometry = _check_geometry(geometry)
    axis, centre = _fit_axis_and_centre(geometry, rotation_axis)
    e1, e2 = _plane_basis(axis)
    rel = geometry.source - centre
    azimuth = np.mod(np.arctan2(rel @ e2, rel @ e1), 2 * np.pi)
    n = len(azimuth)
    order = np.argsort(azimuth, kind="stable")
    sorted_az = azimuth[order]
    gaps = np.diff(np.concatenate([sorted_az, [sorted_az[0] + 2 * np.pi]]))  # gaps[m]: m -> m+1
    step_sorted = 0.5 * (gaps + np.roll(gaps, 1))
    largest = int(np.argmax(gaps))
    arc_gaps = gaps.copy()
    arc_gaps[largest] = 0.0  # the arc ends at view `largest` and starts at view `largest + 1`
    arc_sorted = 0.5 * (arc_gaps + np.roll(arc_gaps, 1))
    step = np.empty(n)
    step[order] = step_sorted
    arc_step = np.empty(n)
    arc_step[order] = arc_sorted
    largest_gap = float(gaps[largest])
    if n == 1:
        largest_gap = 2 * np.pi
    return TrajectoryAngles(
        axis=axis,
        centre_mm=centre,
        azimuth_rad=azimuth,
        step_rad=step,
        arc_step_rad=arc_step,
        largest_gap_rad=largest_gap,
        coverage_rad=float(2 * np.pi - largest_gap),
        arc_start_rad=float(sorted_az[(largest + 1) % n]),
        median_gap_rad=float(np.median(gaps)),
        fan_half_angle_rad=float(np.max(np.abs(_fan_angles_at_corners(geometry, axis, centre)))),
    )


def _in_plane_frame(geometry: Geometry, axis, centre):
    """Per view, the fan-angle frame: unit ``e_c`` from the source towards the axis and
    ``e_t = axis x e_c``, both perpendicular to the axis."""
    towards = centre - geometry.source
    towards = towards - np.outer(towards @ axis, axis)
    norm = np.linalg.norm(towards, axis=1)
    bad = np.flatnonzero(~(norm > 0))
    if bad.size:
        raise ValueError(f"geometry: source of view {int(bad[0])} lies on the fitted rotation axis")
    e_c = towards / norm[:, None]
    return e_c, np.cross(axis, e_c)


def _pixel_affine(geometry: Geometry, views: slice | np.ndarray):
    """Ray directions ``r(i, j) = r0 + i u + j v`` (mm) from the source to pixel (j, i)."""
    nv, nu = geometry.shape
    pixel0 = geometry.detector[views] - (nu - 1) / 2.0 * geometry.u[views] - (nv - 1) / 2.0 * geometry.v[views]
    return pixel0 - geometry.source[views], geometry.u[views], geometry.v[views]


def _fan_angles_at_corners(geometry: Geometry, axis, centre) -> np.ndarray:
    # The fan angle is a ratio of affine functions of (i, j): its extremes are at the corners.
    e_c, e_t = _in_plane_frame(geometry, axis, centre)
    r0, u, v = _pixel_affine(geometry, slice(None))
    nv, nu = geometry.shape
    out = []
    for i, j in ((0, 0), (nu - 1, 0), (0, nv - 1), (nu - 1, nv - 1)):
        r = r0 + i * u + j * v
        out.append(np.arctan2(np.einsum("ij,ij->i", r, e_t), np.einsum("ij,ij->i", r, e_c)))
    return np.stack(out, axis=1)


def _fan_angles(geometry: Geometry, axis, centre, a: int, b: int) -> np.ndarray:
    """Fan angle of every pixel of views ``a:b`` (rad), ``(b - a, nv, nu)``."""
    g = geometry[a:b]
    e_c, e_t = _in_plane_frame(g, axis, centre)
    r0, u, v = _pixel_affine(g, slice(None))
    nv, nu = g.shape
    i = np.arange(nu, dtype=np.float64)[None, None, :]
    j = np.arange(nv, dtype=np.float64)[None, :, None]

    def affine(e):
        c0, cu, cv = (np.einsum("ij,ij->i", x, e)[:, None, None] for x in (r0, u, v))
        return c0 + cu * i + cv * j

    return np.arctan2(affine(e_t), affine(e_c))


def _resolve_short_scan(angles: TrajectoryAngles, short_scan) -> bool:
    """Decide full vs short scan; a short scan must cover 180 degrees plus the fan angle."""
    if short_scan is not None and not isinstance(short_scan, (bool, np.bool_)):
        raise ValueError(f"short_scan: expected None, True or False, got {short_scan!r}")
    short = angles.is_short_scan if short_scan is None else bool(short_scan)
    if not short:
        return False
    need = np.pi + 2 * angles.fan_half_angle_rad
    tolerance = 0.5 * angles.median_gap_rad + 1e-6
    if angles.coverage_rad + tolerance < need:
        message = (
            f"views cover {np.degrees(angles.coverage_rad):.1f} deg, less than the "
            f"{np.degrees(need):.1f} deg (180 + fan angle) a short scan needs"
        )
        if short_scan:
            raise ValueError(f"short_scan: {message}")
        warnings.warn(f"{message}; reconstructing with full-scan weights (expect artefacts)", RuntimeWarning, stacklevel=3)
        return False
    return True


def view_weights(geometry: Geometry, *, short_scan=None, rotation_axis=None, angles: TrajectoryAngles | None = None) -> np.ndarray:
    """Per-view backprojection weights from the actual angular spacing (rad).

    Full scan: half of each view's angular share (``step_rad / 2``; the weights sum to pi), the
    factor 1/2 being the redundancy of a full circle.  Short scan: each view's share of the arc
    (``arc_step_rad``); the redundancy is then removed by :func:`parker_weights`, which must
    be applied to the projections before filtering.

    Parameters
    ----------
    geometry : Geometry
    short_scan : None, True or False
        None: detect from the trajectory (:attr:`TrajectoryAngles.is_short_scan`).
    rotation_axis : (3,), optional
        Passed to :func:`trajectory_angles`.
    angles : TrajectoryAngles, optional
        Precomputed angles (skips the fit).

    Returns
    -------
    ndarray (n_views,) float64
    """
    geometry = _check_geometry(geometry)
    if angles is None:
        angles = trajectory_angles(geometry, rotation_axis=rotation_axis)
    if _resolve_short_scan(angles, short_scan):
        return angles.arc_step_rad.copy()
    return 0.5 * angles.step_rad


_view_weights_of = view_weights  # fdk_backproject's keyword argument shadows the name


def _parker(beta: np.ndarray, gamma: np.ndarray, half_scan_fan: float) -> np.ndarray:
    """Parker's weights with sin^2 transitions for a scan over ``[0, pi + 2 G]``.

    ``beta`` is the source position along the arc, ``gamma`` the fan angle measured in the same
    rotational sense (ray (beta, gamma) and (beta + pi + 2 gamma, -gamma) coincide), ``G`` the
    half fan angle used for the scan (generalised: ``(coverage - pi) / 2``).
    """
    G = half_scan_fan
    w = np.ones(np.broadcast(beta, gamma).shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        rise = beta < 2 * (G - gamma)
        w = np.where(rise, np.sin(np.pi / 4 * beta / (G - gamma)) ** 2, w)
        fall = beta > np.pi - 2 * gamma
        w = np.where(fall, np.sin(np.pi / 4 * (np.pi + 2 * G - beta) / (G + gamma)) ** 2, w)
    return np.clip(np.nan_to_num(w, nan=0.0), 0.0, 1.0)


def _parker_chunk(geometry: Geometry, angles: TrajectoryAngles, a: int, b: int) -> np.ndarray:
    beta = angles.arc_position_rad()[a:b, None, None]
    gamma = _fan_angles(geometry, angles.axis, angles.centre_mm, a, b)
    G = max(0.5 * (angles.coverage_rad - np.pi), 0.0)
    return _parker(beta, gamma, G).astype(np.float32)


def parker_weights(geometry: Geometry, *, rotation_axis=None, angles: TrajectoryAngles | None = None) -> np.ndarray:
    """Parker short-scan redundancy weights for every pixel of every view.

    Uses each view's position ``beta`` along the covered arc and each pixel's fan angle
    ``gamma`` about the fitted rotation axis; the scan's half fan angle is taken as
    ``(coverage - pi) / 2`` (Parker's weights generalised to any coverage of at least pi plus
    the fan angle).  Conjugate rays' weights sum to one; the transitions are sin^2.

    Returns
    -------
    ndarray (n_views, nv, nu) float32, in [0, 1].
    """
    geometry = _check_geometry(geometry)
    if angles is None:
        angles = trajectory_angles(geometry, rotation_axis=rotation_axis)
    return _parker_chunk(geometry, angles, 0, geometry.n_views)


# -- filtering -------------------------------------------------------------------------------------
def _canonical_filter(name) -> str:
    key = str(name).lower().replace("_", "-").replace(" ", "-")
    key = {"ramlak": "ram-lak", "ramp": "ram-lak", "shepplogan": "shepp-logan", "hanning": "hann"}.get(key, key)
    if key not in FILTERS:
        raise ValueError(f"filter: expected one of {', '.join(FILTERS)}, got {name!r}")
    return key


def _check_cutoff(cutoff) -> float:
    try:
        c = float(cutoff)
    except (TypeError, ValueError):
        raise ValueError(f"cutoff: expected a number in (0, 1], got {cutoff!r}") from None
    if not (0.0 < c <= 1.0):
        raise ValueError(f"cutoff: expected a fraction of the Nyquist frequency in (0, 1], got {cutoff!r}")
    return c


def _padded_length(nu: int) -> int:
    return 1 << max(1, int(math.ceil(math.log2(2 * nu))))


def ramp_filter_response(n_padded: int, filter: str = "ram-lak", cutoff: float = 1.0) -> np.ndarray:
    """Frequency response (``n_padded // 2 + 1`` real rfft bins) of the windowed ramp for unit
    pixel pitch.

    The ramp is the FFT of the spatial band-limited ramp of Kak & Slaney (``h[0] = 1/4``,
    ``h[odd n] = -1/(pi n)^2``, zero at even ``n``) on the zero-padded grid, so its DC value
    is right; the window is a function of ``nu = f / f_Nyquist`` and everything above
    ``cutoff`` is zeroed: Ram-Lak 1, Shepp-Logan ``sinc(nu / (2 c))``, cosine
    ``cos(pi nu / (2 c))``, Hamming ``0.54 + 0.46 cos(pi nu / c)``, Hann
    ``0.5 + 0.5 cos(pi nu / c)``.
    """
    name = _canonical_filter(filter)
    c = _check_cutoff(cutoff)
    n = int(n_padded)
    k = np.arange(n)
    k = np.where(k > n // 2, k - n, k)
    h = np.zeros(n)
    h[0] = 0.25
    odd = (k % 2) == 1
    h[odd] = -1.0 / (np.pi * k[odd]) ** 2
    response = np.fft.rfft(h).real
    nu = np.arange(n // 2 + 1) / (n // 2)
    x = nu / c
    if name == "ram-lak":
        window = np.ones_like(nu)
    elif name == "shepp-logan":
        window = np.sinc(x / 2)  # numpy sinc(t) = sin(pi t) / (pi t)
    elif name == "cosine":
        window = np.cos(np.pi * x / 2)
    elif name == "hamming":
        window = 0.54 + 0.46 * np.cos(np.pi * x)
    else:  # hann
        window = 0.5 + 0.5 * np.cos(np.pi * x)
    window = np.where(nu <= c, window, 0.0)
    return response * window


def ramp_filter_rows(rows, pixel_pitch_mm, *, filter: str = "ram-lak", cutoff: float = 1.0) -> np.ndarray:
    """Ramp-filter along the last axis: ``t * sum_m rows[..., m] h[n - m]`` (linear convolution).

    Parameters
    ----------
    rows : array (n_views, nv, nu)
        Values along detector rows.
    pixel_pitch_mm : scalar or (n_views,)
        Sample spacing ``t`` of each view's rows (mm).
    filter, cutoff
        Window and cutoff (fraction of Nyquist), see :func:`ramp_filter_response`.

    Returns
    -------
    ndarray (n_views, nv, nu) float32, in the rows' units per mm.

    Rows are zero-padded to the next power of two >= 2 nu, so the convolution is not
    circular.  Runs on the host (scipy.fft on all cores).
    """
    rows = np.asarray(rows, dtype=np.float32)
    if rows.ndim != 3:
        raise ValueError(f"rows: expected shape (n_views, nv, nu), got {rows.shape}")
    pitch = np.broadcast_to(np.asarray(pixel_pitch_mm, dtype=np.float64), (rows.shape[0],))
    if not np.all(pitch > 0):
        raise ValueError("pixel_pitch_mm: expected positive pitches")
    out = _ramp_filter(rows, filter, cutoff, cpu_workers())
    out /= pitch.astype(np.float32)[:, None, None]
    return np.ascontiguousarray(out, dtype=np.float32)


def _ramp_filter(rows: np.ndarray, filter: str, cutoff: float, workers: int) -> np.ndarray:
    """Unit-pitch ramp filter of float32 ``rows`` along the last axis (zero padded, scipy.fft
    on ``workers`` threads); returns a float32 array, not necessarily contiguous."""
    import scipy.fft

    nu = rows.shape[-1]
    n = _padded_length(nu)
    response = ramp_filter_response(n, filter, cutoff).astype(np.float32)
    spectrum = scipy.fft.rfft(rows, n=n, axis=-1, workers=workers)
    spectrum *= response
    return scipy.fft.irfft(spectrum, n=n, axis=-1, workers=workers)[..., :nu]


def _virtual_detector_factors(geometry: Geometry, axis, centre, a: int, b: int):
    """Per pixel of views ``a:b``: the FDK cosine weight and the factor that turns a ramp
    filtered with unit pitch into the filtered value the backprojector needs.

    FDK works on a virtual detector through the rotation axis, perpendicular to the direction
    ``e_c`` from the source to the axis, with coordinates ``t = D (r.e_t)/(r.e_c)`` along the
    rows and ``D`` the source-to-axis distance.  For the ray ``r`` to a real pixel:

    * cosine weight ``(r.e_c) / |r|`` (the ray's angle to the central ray);
    * the ramp is covariant under the projective map from real columns to ``t`` (the kernel
      ``1/(t - t')^2 dt'`` becomes ``(1/t'(i)) 1/(i - i')^2 di'``), so filtering along the real
      rows with unit pitch and dividing by the local virtual pitch ``dt/di`` at the output
      pixel is exact for any detector tilt (a constant ``|u| D / SDD`` for an untilted one);
    * the backprojector weights by ``1/w^2`` with ``w`` the depth along the detector normal
      over the isocentre's depth ``iso``, FDK by ``(D / U)^2`` with ``U`` the depth along
      ``e_c``; the ratio is ``(D / iso)^2 ((r.n)/(r.e_c))^2``, constant along a ray.

    For a detector facing the axis (``n = e_c``) this is the textbook FDK.
    """
    g = geometry[a:b]
    e_c, e_t = _in_plane_frame(g, axis, centre)
    D = np.einsum("ij,ij->i", centre[None, :] - g.source, e_c)
    iso = g.source_to_isocentre_mm
    bad = np.flatnonzero(~(iso > 0))
    if bad.size:
        raise ValueError(f"geometry: isocentre is not in front of the source in view {a + int(bad[0])}")
    r0, u, v = _pixel_affine(g, slice(None))
    nv, nu = g.shape
    i = np.arange(nu, dtype=np.float64)[None, None, :]
    j = np.arange(nv, dtype=np.float64)[None, :, None]

    def dot(x, y):
        return np.einsum("ij,ij->i", x, y)[:, None, None]

    def along(e):  # (r0 + i u + j v) . e as (n, nv, nu), and u . e
        return dot(r0, e) + dot(u, e) * i + dot(v, e) * j, dot(u, e)

    along_c, u_c = along(e_c)
    along_t, u_t = along(e_t)
    bad = np.flatnonzero(~(along_c.reshape(len(g), -1).min(axis=1) > 0))
    if bad.size:
        raise ValueError(f"geometry: some detector pixels of view {a + int(bad[0])} look away from the rotation axis")
    length = np.sqrt(
        dot(r0, r0) + i * i * dot(u, u) + j * j * dot(v, v) + 2 * (i * dot(r0, u) + j * dot(r0, v) + i * j * dot(u, v))
    )
    depth_n = g.source_to_detector_mm[:, None, None]  # r.n: every pixel lies in the detector plane
    cosine = along_c / length
    local_pitch = D[:, None, None] * np.abs(u_t * along_c - along_t * u_c) / along_c**2  # dt/di, mm
    scale = (D / iso)[:, None, None] ** 2 * (depth_n / along_c) ** 2 / local_pitch
    return cosine.astype(np.float32), scale.astype(np.float32)


def cosine_weights(geometry: Geometry, *, rotation_axis=None, angles: TrajectoryAngles | None = None) -> np.ndarray:
    """FDK pre-weights ``(n_views, nv, nu)`` float32: the cosine of the angle between each
    pixel's ray and the view's central ray (from the source perpendicular onto the fitted
    rotation axis), ``(r . e_c) / |r|``; for a detector facing the axis this is the usual
    ``SDD / sqrt(SDD^2 + a^2 + b^2)``."""
    geometry = _check_geometry(geometry)
    if angles is None:
        angles = trajectory_angles(geometry, rotation_axis=rotation_axis)
    return _virtual_detector_factors(geometry, angles.axis, angles.centre_mm, 0, geometry.n_views)[0]


def _filter_chunk(proj: np.ndarray, geometry: Geometry, a: int, b: int, angles: TrajectoryAngles, filter, cutoff,
                  pre_weight=None, out=None, workers=None):
    """Cosine weights, unit-pitch ramp and virtual-detector scaling of views ``a:b``
    (``proj`` holds just those views), into ``out`` (a float32 ``(b - a, nv, nu)`` array or
    view) when given; ``workers``: scipy.fft threads (default: all cores)."""
    cosine, scale = _virtual_detector_factors(geometry, angles.axis, angles.centre_mm, a, b)
    weighted = proj * cosine
    if pre_weight is not None:
        weighted *= pre_weight
    filtered = _ramp_filter(weighted, filter, cutoff, cpu_workers() if workers is None else workers)
    if out is None:
        return np.ascontiguousarray(filtered * scale, dtype=np.float32)
    np.multiply(filtered, scale, out=out)
    return out


# Pixels per piece when the host filter runs on several cores: a few views, so the per-pixel
# float64 temporaries stay in cache.
_HOST_FILTER_PIECE_PIXELS = 1 << 17


def _filter_bordered(proj: np.ndarray, geometry: Geometry, a: int, b: int, angles: TrajectoryAngles, filter,
                     cutoff, pre_weight=None, out=None) -> np.ndarray:
    """:func:`_filter_chunk` of views ``a:b`` written into the interior of a zero-bordered
    ``(b - a, nv + 2, nu + 2)`` float32 stack (the CPU column kernel's input; ``out``: one
    to write into, its border already zero), computed in pieces of a few views on all cores
    (numpy and pocketfft release the GIL)."""
    nv, nu = geometry.shape
    n = b - a
    stack = np.zeros((n, nv + 2, nu + 2), dtype=np.float32) if out is None else out
    workers = cpu_workers()
    pieces = split_range(n, max(workers, -(-n * nv * nu // _HOST_FILTER_PIECE_PIXELS)))

    def piece(part):
        s, t = part
        _filter_chunk(proj[s:t], geometry, a + s, a + t, angles, filter, cutoff,
                      None if pre_weight is None else pre_weight[s:t], out=stack[s:t, 1:-1, 1:-1], workers=1)

    cpu_parallel_map(piece, pieces, workers)
    return stack


def filter_projections(
    projections,
    geometry: Geometry,
    *,
    filter: str = "ram-lak",
    cutoff: float = 1.0,
    device=None,
    rotation_axis=None,
) -> np.ndarray:
    """Cosine pre-weighting and ramp filtering of projections, scaled for :func:`fdk_backproject`.

    Each pixel is multiplied by the cosine of its ray's angle to the central ray, each detector
    row is ramp-filtered (:func:`ramp_filter_rows`) and the result is scaled per pixel to the
    virtual detector through the rotation axis (local pitch, ``1/w^2`` conversion: see the
    module docstring), so that ``fdk_backproject(filtered, geometry, grid)`` gives attenuation
    units.  Tilted detectors are handled by the per-pixel scaling.

    Parameters
    ----------
    projections : array (n_views, nv, nu)
        Line integrals (mm x attenuation units).
    geometry : Geometry
    filter : ``"ram-lak"``, ``"shepp-logan"``, ``"cosine"``, ``"hamming"`` or ``"hann"``
    cutoff : float in (0, 1]
        Frequency cutoff as a fraction of the Nyquist frequency.
    device : None, ``"cpu"``, ``"cuda"``...
        Validated; the filter currently runs on the host (scipy.fft on all cores).
    rotation_axis : (3,), optional
        Passed to :func:`trajectory_angles`, which also fits the rotation centre.

    Returns
    -------
    ndarray (n_views, nv, nu) float32
    """
    geometry = _check_geometry(geometry)
    resolve_device(device)
    name = _canonical_filter(filter)
    c = _check_cutoff(cutoff)
    proj = _host_float32("projections", projections, (geometry.n_views, *geometry.shape), "(n_views, nv, nu) matching the geometry")
    angles = trajectory_angles(geometry, rotation_axis=rotation_axis)
    out = np.empty_like(proj)
    for a, b in _view_chunks(geometry.n_views, geometry.nv * geometry.nu, _FDK_CHUNK_PIXELS):
        out[a:b] = _filter_chunk(proj[a:b], geometry, a, b, angles, name, c)
    return out


class _DeviceFilter:
    """FDK filtering on a CUDA device (:mod:`kernels.filtering`): the same cosine weights, ramp
    and virtual-detector scaling as :func:`_filter_chunk`, written straight into the
    zero-bordered stack that the column backprojector reads."""

    def __init__(self, geometry: Geometry, angles: TrajectoryAngles, filter: str, cutoff: float, device: str):
        from kernels import filtering

        self.wp = wp = init_warp()
        self.k = filtering
        self.device = device
        self.geometry = geometry
        self.host_args = (angles, filter, cutoff)
        self.fallback = False  # set when the device path fails to compile or launch
        nv, nu = geometry.shape
        self.n = _padded_length(nu)
        half = ramp_filter_response(self.n, filter, cutoff)
        full = np.concatenate([half, half[-2:0:-1]]) / self.n  # complex-FFT bins; ifft is unnormalised
        self.response = wp.array(full.astype(np.float32)[None, :], dtype=wp.float32, device=device)
        self.filter_kernel = filtering.ramp_filter_kernel(self.n)
        e_c, e_t = _in_plane_frame(geometry, angles.axis, angles.centre_mm)
        r0, u, v = _pixel_affine(geometry, slice(None))
        D = np.einsum("ij,ij->i", angles.centre_mm[None, :] - geometry.source, e_c)
        iso = geometry.source_to_isocentre_mm
        bad = np.flatnonzero(~(iso > 0))
        if bad.size:
            raise ValueError(f"geometry: isocentre is not in front of the source in view {int(bad[0])}")
        # r . e_c is affine in (i, j): it is positive everywhere when it is at the four corners
        corners = [r0 + i * u + j * v for i in (0, nu - 1) for j in (0, nv - 1)]
        along = np.stack([np.einsum("ij,ij->i", c, e_c) for c in corners], axis=1)
        bad = np.flatnonzero(~(along.min(axis=1) > 0))
        if bad.size:
            raise ValueError(f"geometry: some detector pixels of view {int(bad[0])} look away from the rotation axis")
        K = (D / iso) ** 2 * geometry.source_to_detector_mm**2
        self.per_view = {
            "r0": r0, "u": u, "v": v, "e_c": e_c, "e_t": e_t, "scalars": np.stack([D, K], axis=1),
        }

    def _arrays(self, a: int, b: int):
        wp, dev = self.wp, self.device
        vec = {k: wp.array(np.ascontiguousarray(x[a:b], dtype=np.float32), dtype=wp.vec3, device=dev)
               for k, x in self.per_view.items() if k != "scalars"}
        vec["scalars"] = wp.array(np.ascontiguousarray(self.per_view["scalars"][a:b], dtype=np.float32),
                                  dtype=wp.vec2, device=dev)
        return vec

    def __call__(self, projections, a: int, b: int, pre_weight=None):
        """Filtered views ``a:b`` as a zero-bordered ``(b - a, nv + 2, nu + 2)`` device array.

        Should the device kernels fail to compile or launch (a Warp or driver limitation, not
        bad input), this warns once per process and row length and filters on the host instead
        (:func:`_filter_chunk`), with the same result up to float rounding."""
        if not self.fallback and (str(self.device), self.n) in _FAILED_DEVICE_FILTERS:
            self.fallback = True  # failed before in this process (Warp keeps build errors): no retry
        if not self.fallback:
            try:
                return self._on_device(projections, a, b, pre_weight)
            except ValueError:
                raise
            except Exception as exc:  # noqa: BLE001 - any compile/launch failure of the device path
                warnings.warn(f"FDK filtering on {self.device} failed ({type(exc).__name__}: {exc}); "
                              "filtering on the host instead", RuntimeWarning, stacklevel=2)
                # Warp keeps a failed build's exception on its module: the traceback would keep
                # this call's device buffers (the uploaded views, the packed rows: GBs) alive
                exc.__traceback__ = None
                _FAILED_DEVICE_FILTERS.add((str(self.device), self.n))
                self.fallback = True
        wp = self.wp
        host = projections.numpy() if _is_warp_array(projections) else np.asarray(projections, dtype=np.float32)
        angles, filter, cutoff = self.host_args
        filtered = _filter_chunk(host, self.geometry, a, b, angles, filter, cutoff, pre_weight)
        padded = np.zeros((b - a, filtered.shape[1] + 2, filtered.shape[2] + 2), dtype=np.float32)
        padded[:, 1:-1, 1:-1] = filtered
        return wp.array(padded, dtype=wp.float32, device=self.device)

    def _on_device(self, projections, a: int, b: int, pre_weight=None):
        wp, dev, k = self.wp, self.device, self.k
        nv, nu = self.geometry.shape
        n_views = b - a
        if not _is_warp_array(projections):
            projections = to_device(projections, dev)
        if pre_weight is None:
            pre = wp.zeros((0, 0, 0), dtype=wp.float32, device=dev)
        else:
            pre = wp.array(np.ascontiguousarray(pre_weight, dtype=np.float32), dtype=wp.float32, device=dev)
        p = self._arrays(a, b)
        pairs = (n_views * nv + 1) // 2
        packed = wp.empty((pairs, self.n), dtype=wp.vec2f, device=dev)
        wp.launch(k.pack_weighted_rows, dim=(pairs, self.n),
                  inputs=[projections, pre, p["r0"], p["u"], p["v"], p["e_c"], packed], device=dev)
        wp.launch_tiled(self.filter_kernel, dim=[pairs], inputs=[packed, self.response],
                        block_dim=_fft_block_dim(self.n),
                        device=dev)
        padded = wp.zeros((n_views, nv + 2, nu + 2), dtype=wp.float32, device=dev)
        wp.launch(k.unpack_scaled_rows, dim=(n_views, nv, nu),
                  inputs=[packed, p["r0"], p["u"], p["v"], p["e_c"], p["e_t"], p["scalars"], padded], device=dev)
        return padded


# (device, padded row length) pairs whose device filter failed to compile or launch in this
# process: later filters go straight to the host (one warning, no repeated GB-sized attempts)
_FAILED_DEVICE_FILTERS: set[tuple[str, int]] = set()


def _fft_block_dim(n: int) -> int:
    """Threads per block for the tile FFT of length ``n`` (a power of two): 64, but at most
    ``n / 4`` and enough that no thread holds more than 32 elements (cuFFTDx refused a
    4096-point FFT on 64 threads, 64 elements each, on an H200 with Warp 1.19;
    ``benchmarks/probe_tile_fft.py`` checks the pairs on a device)."""
    return max(1, min(64, n // 4), n // 32)


# -- backprojection --------------------------------------------------------------------------------
def _voxel_matrices(geometry: Geometry, grid: VolumeGrid) -> np.ndarray:
    """Projection matrices acting on voxel indices ``(ix, iy, iz, 1)``, ``(n_views, 12)``;
    raises ``ValueError`` if some voxel centre is not in front of the source in some view."""
    P = geometry.to_matrices()
    T = np.eye(4)
    T[:3, :3] = np.diag(grid.voxel_size_mm)
    T[:3, 3] = grid.origin_mm
    M = P @ T
    # w is affine in the voxel index: its extremes over the grid are at the corner voxels
    corners = np.array(
        [[x, y, z, 1.0] for x in (0, grid.nx - 1) for y in (0, grid.ny - 1) for z in (0, grid.nz - 1)]
    )
    w = np.einsum("nk,ck->nc", M[:, 2, :], corners)
    bad = np.flatnonzero(np.min(w, axis=1) <= 1e-6)
    if bad.size:
        raise ValueError(
            f"grid: some voxels lie behind (or on the plane of) the source in view {int(bad[0])} "
            f"({bad.size} view(s) in all); move the grid or the source"
        )
    return np.ascontiguousarray(M.reshape(len(P), 12), dtype=np.float32)


BACKPROJECTORS = ("columns", "half", "texture", "voxel")

# Blocks of work per CPU thread for the CPU column kernel: more blocks than threads, so a core
# slowed by other work does not hold the others up.
_CPU_BLOCKS_PER_WORKER = 4


def _cpu_blocks(nz: int, ny: int, column: int, workers: int) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """Split a volume into ``((z0, z1), (y0, y1))`` blocks for the CPU column kernel: z-slabs
    of whole columns (a thread owns ``column`` voxels along z), then y-ranges, about
    ``_CPU_BLOCKS_PER_WORKER`` blocks per worker (one block for one worker)."""
    target = 1 if workers <= 1 else _CPU_BLOCKS_PER_WORKER * workers
    n_columns = -(-nz // column)
    z_parts = [(a * column, min(b * column, nz)) for a, b in split_range(n_columns, target)]
    y_parts = split_range(ny, -(-target // len(z_parts)))
    return [(zr, yr) for zr in z_parts for yr in y_parts]


def _zero_negligible_z_steps(matrices: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """Matrices (``(n_views, 12)`` float32, on voxel indices) with the z-steps of ``i w`` and
    ``w`` (entries 2 and 10) set to exactly zero where, over the whole ``(nz, ny, nx)`` grid,
    they move the detector column by less than 1e-6 pixel and ``w`` by less than 1e-9 of
    itself (both far below float32 resolution).  Circular scans whose matrices carry rounding
    noise (~1e-17) then take the CPU kernel's constant-depth path."""
    m = np.array(matrices, dtype=np.float32, copy=True)
    nz, ny, nx = shape
    m64 = m.astype(np.float64)
    span = max(nz - 1, 1)
    # w is affine in the voxel index: its smallest value over the grid is at a corner
    corners = np.array([[x, y, z, 1.0] for x in (0, nx - 1) for y in (0, ny - 1) for z in (0, nz - 1)])
    w_min = (m64[:, 8:12] @ corners.T).min(axis=1)
    positive = w_min > 0
    zero_col = positive & (np.abs(m64[:, 2]) * span <= 1e-6 * w_min)
    zero_w = positive & (np.abs(m64[:, 10]) * span <= 1e-9 * w_min)
    m[zero_col, 2] = 0.0
    m[zero_w, 10] = 0.0
    return m


# The quad-stack column kernels of kernels.quad_backprojection that the library runs, internal
# name of _Backprojector -> (voxels per column, float16 quads, rows clamped into the border
# instead of tested, f16x2 row interpolation).  Benchmarks time other settings of the same
# kernel factory beside these (benchmarks/quad_variants.py; figures in benchmarks/NOTES-gpu.md).
_QUAD_KERNELS = {"quads-wide": (8, False, False, False),
                 "quads-half2": (8, True, True, True)}

# What "columns" runs on CUDA unless told otherwise (cpu_tuned=False keeps the scalar column
# kernel): float32 quads of the filtered stack, one 16-byte load per sample, exact bilinear
# weights; the fastest exact kernel in benchmarks/RESULTS.md.  (The streaming planner books the
# quad stack of each view chunk: cbct.streaming._kernel_copy_bytes.)
CUDA_COLUMNS_KERNEL = "quads-wide"
# "half": float16 quads with half2 arithmetic for the bilinear blend (8-byte loads), the fastest
# kernel in benchmarks/RESULTS.md at a relative error of about 5e-4 of the float64 reference.
HALF_KERNEL = "quads-half2"


def _resolve_kernel(kernel: str, device: str, cpu_tuned: bool | None) -> str:
    """The kernel :class:`_Backprojector` runs for a public name on ``device``."""
    if kernel == "columns" and device != "cpu" and cpu_tuned is None:
        return CUDA_COLUMNS_KERNEL
    if kernel == "half":
        return HALF_KERNEL
    return kernel


def _slab_alignment(kernel: str, device: str = "cpu", cpu_tuned: bool | None = None) -> int:
    """Multiple of which a z-slab's first plane must be for ``kernel`` on ``device`` (as
    :class:`_Backprojector` picks it) to compute the slab's voxels exactly as in the whole
    volume (the column kernels step along z from the first voxel of each column)."""
    kernel = _resolve_kernel(kernel, device, cpu_tuned)
    if kernel == "voxel":
        return 1
    if kernel in _QUAD_KERNELS:
        return _QUAD_KERNELS[kernel][0]
    if kernel == "columns" and (device == "cpu" if cpu_tuned is None else bool(cpu_tuned)):
        from kernels import cpu_backprojection

        return int(cpu_backprojection.COLUMN)
    from kernels import fast_backprojection

    return int(fast_backprojection.COLUMN)


class _Backprojector:
    """Accumulates voxel-driven backprojections of view chunks into one volume.

    ``kernel``: ``"columns"`` (default; exact bilinear, a column of voxels per thread: on the
    CPU :mod:`kernels.cpu_backprojection`, on CUDA :data:`CUDA_COLUMNS_KERNEL` of
    :mod:`kernels.quad_backprojection`, with ``cpu_tuned=False`` :mod:`kernels.fast_backprojection`),
    ``"half"`` (the quad-stack kernel on float16 quads, blended in half2 arithmetic: fastest on
    CUDA, ~5e-4 relative error),
    ``"texture"`` (the same with the texture unit's bilinear filter: on CUDA its weights have
    8 fractional bits, so it is approximate), or ``"voxel"`` (the plain one-voxel-per-thread
    reference kernel).  ``cpu_tuned=False`` runs the GPU-oriented column kernel on the CPU too
    (kept so that it stays tested on machines without a GPU).
    """

    def __init__(self, grid: VolumeGrid, device: str, kernel: str = "columns", cpu_tuned: bool | None = None,
                 z_range=None, volume=None):
        """``z_range=(z0, z1)``: accumulate only grid planes ``z0 .. z1 - 1`` (a slab; ``z0`` a
        multiple of :func:`_slab_alignment`, so the slab's voxels are bit-identical to the whole
        volume's); ``volume``: a zeroed float32 ``wp.array`` ``(z1 - z0, ny, nx)`` on ``device``
        to accumulate into (default: a new one)."""
        if kernel not in BACKPROJECTORS and kernel not in _QUAD_KERNELS:
            raise ValueError(f"backprojector: expected one of {', '.join(BACKPROJECTORS)}, got {kernel!r}")
        kernel = _resolve_kernel(kernel, device, cpu_tuned)
        self.wp = init_warp()
        self.K = _load_kernels(device)
        # the long-column kernel of kernels.cpu_backprojection: default on the CPU; on CUDA only
        # when asked (the benchmark compares it with the GPU-oriented kernel)
        self.cpu_columns = kernel == "columns" and (device == "cpu" if cpu_tuned is None else bool(cpu_tuned))
        if self.cpu_columns:
            from kernels import cpu_backprojection as cpu

            self.wp.load_module(cpu, device=device)
            self.cpu = cpu
        if kernel in _QUAD_KERNELS:
            from kernels import quad_backprojection as quad

            self.wp.load_module(quad, device=device)
            self.quad = quad
            self.quad_column, self.quad_half, clamped, self.quad_packed = _QUAD_KERNELS[kernel]
            self.quad_kernel = quad.backproject_quads_kernel(self.quad_column, self.quad_half, clamped, self.quad_packed)
        if kernel != "voxel":
            from kernels import fast_backprojection as fast

            self.wp.load_module(fast, device=device)
            self.fast = fast
        self.kernel = kernel
        self.device = device
        self.grid = grid
        z0, z1 = (0, grid.nz) if z_range is None else (int(z_range[0]), int(z_range[1]))
        align = _slab_alignment(kernel, device, cpu_tuned)
        if not (0 <= z0 < z1 <= grid.nz and z0 % align == 0):
            raise ValueError(f"z_range: expected 0 <= z0 < z1 <= {grid.nz} with z0 a multiple of {align}, got {z_range}")
        self.z0 = z0
        shape = (z1 - z0, grid.ny, grid.nx)
        if volume is None:
            volume = self.wp.zeros(shape, dtype=self.wp.float32, device=device)
        elif tuple(volume.shape) != shape:
            raise ValueError(f"volume: expected a slab of shape {shape}, got {tuple(volume.shape)}")
        self.volume = volume
        # CPU: pieces cut between the kernels' voxel columns (which start at multiples of the
        # column length in the whole grid), so the numbers do not depend on the core count
        if self.cpu_columns:
            self.blocks = ([((z0 + a, z0 + b), yr) for (a, b), yr in _cpu_blocks(z1 - z0, grid.ny, self.cpu.COLUMN,
                                                                                 cpu_workers())]
                           if device == "cpu" else [((z0, z1), (0, grid.ny))])
        else:
            self.slabs = [(z0 + a * align, min(z0 + b * align, z1)) for a, b in
                          split_range(-(-(z1 - z0) // align), cpu_workers())] if device == "cpu" else [(z0, z1)]

    def _views(self, filtered, padded: bool = False):
        """The chunk in the layout the kernel samples: plain, zero-bordered, or a texture."""
        wp, device = self.wp, self.device
        if padded:
            if self.kernel in _QUAD_KERNELS and filtered.dtype == wp.float32:
                n, nv2, nu2 = filtered.shape
                quads = wp.empty((n, nv2 - 1, nu2 - 1), dtype=wp.vec4h if self.quad_half else wp.vec4, device=device)
                make = (self.quad.packed_quads_from_padded if self.quad_packed else
                        self.quad.half_quads_from_padded if self.quad_half else self.quad.quads_from_padded)
                wp.launch(make, dim=quads.shape, inputs=[filtered, quads], device=device)
                return quads
            if self.kernel == "texture" and not isinstance(filtered, wp.Texture3D):
                return wp.Texture3D(filtered, filter_mode=wp.TextureFilterMode.LINEAR,
                                    address_mode=wp.TextureAddressMode.BORDER, normalized_coords=False, device=device)
            return filtered
        if self.kernel in ("columns", "texture") or self.kernel in _QUAD_KERNELS:
            n, nv, nu = filtered.shape
            if _is_warp_array(filtered):
                padded = wp.zeros((n, nv + 2, nu + 2), dtype=wp.float32, device=device)
                wp.launch(self.fast.pad_views, dim=filtered.shape, inputs=[filtered, padded], device=device)
            else:
                host = np.zeros((n, nv + 2, nu + 2), dtype=np.float32)
                host[:, 1:-1, 1:-1] = filtered
                padded = wp.array(host, dtype=wp.float32, device=device, copy=device != "cpu")
            return self._views(padded, padded=True)
        if not _is_warp_array(filtered):
            filtered = wp.array(np.ascontiguousarray(filtered, dtype=np.float32), dtype=wp.float32, device=device,
                                copy=device != "cpu")
        return filtered

    def add(self, filtered, matrices: np.ndarray, weights: np.ndarray, padded: bool = False) -> None:
        """Backproject one chunk; ``padded``: ``filtered`` is already a zero-bordered device stack."""
        wp, device = self.wp, self.device
        views = self._views(filtered, padded)
        if self.cpu_columns or self.kernel in _QUAD_KERNELS:
            matrices = _zero_negligible_z_steps(matrices, self.grid.shape)
        if self.kernel in _QUAD_KERNELS:
            mats = wp.array(np.ascontiguousarray(matrices, dtype=np.float32).reshape(-1, 3, 1, 4), dtype=wp.vec4,
                            device=device)
        else:
            mats = wp.array(matrices, dtype=wp.float32, device=device)
        wts = wp.array(np.asarray(weights, dtype=np.float32), dtype=wp.float32, device=device)
        _, ny, nx = self.grid.shape
        if self.cpu_columns:
            kern, column = self.cpu.backproject_columns_cpu, self.cpu.COLUMN

            def run_block(block):
                (z0, z1), (y0, y1) = block
                wp.launch(kern, dim=(-(-(z1 - z0) // column), y1 - y0, nx),
                          inputs=[views, mats, wts, z0, z1, y0, self.z0, self.volume], device=device)

            cpu_parallel_map(run_block, self.blocks)
            return
        if self.kernel in _QUAD_KERNELS:
            def run(zr):
                dim = self.quad.launch_dim(zr[1] - zr[0], ny, nx, self.quad_column)
                wp.launch(self.quad_kernel, dim=dim, inputs=[views, mats, wts, zr[0], zr[1], self.z0, self.volume],
                          device=device)
        elif self.kernel == "voxel":
            def run(zr):
                wp.launch(self.K.fdk_backproject, dim=(zr[1] - zr[0], ny, nx),
                          inputs=[views, mats, wts, zr[0], self.z0, self.volume], device=device)
        else:
            kern = self.fast.backproject_columns_padded if self.kernel == "columns" else self.fast.backproject_columns_texture
            column = self.fast.COLUMN

            def run(zr):
                columns = -(-(zr[1] - zr[0]) // column)
                wp.launch(kern, dim=(columns, ny, nx), inputs=[views, mats, wts, zr[0], zr[1], self.z0, self.volume],
                          device=device)

        if device == "cpu":
            cpu_parallel_map(run, self.slabs)
        else:
            run(self.slabs[0])

    def result(self, return_device: bool):
        return self.volume if return_device else to_host(self.volume)


def _check_view_weights(weights, n_views: int) -> np.ndarray:
    w = np.asarray(weights, dtype=np.float64)
    if w.shape == ():
        w = np.full(n_views, float(w))
    if w.shape != (n_views,):
        raise ValueError(f"view_weights: expected {n_views} per-view weights, got shape {w.shape}")
    if not np.all(np.isfinite(w)):
        raise ValueError("view_weights: contains non-finite values (NaN or Inf)")
    return w


def fdk_backproject(
    filtered,
    geometry: Geometry,
    grid: VolumeGrid,
    *,
    view_weights=None,
    device=None,
    progress: Progress = None,
    return_device: bool = False,
    backprojector: str = "columns",
):
    """Voxel-driven FDK backprojection of filtered projections.

    Each voxel centre ``x`` is projected with the view's 3x4 matrix ``P``
    (``(i w, j w, w) = P (x, 1)``, :meth:`cbct.Geometry.to_matrices`), the filtered view is sampled bilinearly at
    ``(j, i)`` (zero outside the detector) and added with weight ``view_weight / w^2``.

    Parameters
    ----------
    filtered : array (n_views, nv, nu)
        Output of :func:`filter_projections` (numpy or a float32 ``wp.array``).
    geometry, grid : Geometry, VolumeGrid
    view_weights : array (n_views,) or scalar, optional
        Per-view weights (rad).  None: :func:`view_weights` of the geometry (right for full
        scans, and for short scans whose projections were Parker-weighted before filtering).
    device : None, ``"cpu"``, ``"cuda"``...
        On the CPU the volume is split into z-slabs on all cores; views go in chunks.
    progress : callable ``progress(done_views, total_views)``, optional
    return_device : bool
        Return a ``wp.array`` on ``device``.
    backprojector : ``"columns"`` (default, exact bilinear in float32; on CUDA the float32
        quad-stack kernel), ``"half"`` (the quad-stack kernel on float16 copies of the filtered
        views, blended in half2 arithmetic: fastest on CUDA, about 5e-4 relative error, within
        a relative error of 1e-3), ``"texture"`` (CUDA texture-unit
        bilinear filtering: its interpolation weights have 8 fractional bits) or ``"voxel"``
        (the plain one-voxel-per-thread reference kernel).  All compute the same sum.

    Returns
    -------
    ndarray (nz, ny, nx) float32

    Raises ``ValueError`` when a voxel lies behind the source in some view (``w <= 0``).
    """
    geometry = _check_geometry(geometry)
    grid = _check_grid(grid)
    device = resolve_device(device)
    n_views = geometry.n_views
    shape = (n_views, *geometry.shape)
    what = "(n_views, nv, nu) matching the geometry"
    if _is_warp_array(filtered):
        filtered = _device_float32("filtered", filtered, shape, what, device)
    else:
        filtered = _host_float32("filtered", filtered, shape, what)
    weights = _view_weights_of(geometry) if view_weights is None else _check_view_weights(view_weights, n_views)
    matrices = _voxel_matrices(geometry, grid)
    bp = _Backprojector(grid, device, backprojector)
    for a, b in _view_chunks(n_views, geometry.nv * geometry.nu, _FDK_CHUNK_PIXELS):
        bp.add(filtered[a:b], matrices[a:b], weights[a:b])
        _report(progress, b, n_views)
    return bp.result(return_device)


# -- the whole algorithm ---------------------------------------------------------------------------
def _fdk_view_weights(angles: TrajectoryAngles, short: bool, angular_weights, n_views: int) -> np.ndarray:
    """The per-view backprojection weights of :func:`fdk` (see its ``angular_weights``)."""
    share = angles.arc_step_rad if short else angles.step_rad
    if isinstance(angular_weights, (bool, np.bool_)):
        if not angular_weights:
            share = np.full(n_views, share.sum() / n_views)
    else:
        share = _check_view_weights(angular_weights, n_views)
    return share if short else 0.5 * share


def fdk(
    projections,
    geometry: Geometry,
    grid: VolumeGrid,
    *,
    filter: str = "ram-lak",
    cutoff: float = 1.0,
    short_scan=None,
    angular_weights=True,
    device=None,
    progress: Progress = None,
    rotation_axis=None,
    return_device: bool = False,
    backprojector: str = "columns",
):
    """FDK reconstruction for arbitrary per-view poses, in memory: the in-memory path of
    :func:`cbct.fdk` (which takes ``memory=`` and ``out=`` too, :mod:`cbct.reconstruct`).

    Steps: fit the trajectory (:func:`trajectory_angles`); per-view angular weights from the
    actual gaps; Parker weights for short scans; cosine pre-weighting and ramp filtering along
    the detector rows (:func:`filter_projections`); voxel-driven backprojection with ``1/w^2``
    (:func:`fdk_backproject`).  Views are processed in chunks, so memory stays bounded.

    Parameters
    ----------
    projections : array (n_views, nv, nu)
        Line integrals (mm x attenuation units); numpy or a ``wp.array`` (copied to the host
        for filtering).
    geometry : Geometry
    grid : VolumeGrid
        The output voxels.  Every voxel must be in front of the source in every view.
    filter : ``"ram-lak"`` (default), ``"shepp-logan"``, ``"cosine"``, ``"hamming"``, ``"hann"``
    cutoff : float in (0, 1]
        Window cutoff as a fraction of the Nyquist frequency.
    short_scan : None, True or False
        None: detect from the angular coverage (a largest gap > 10 degrees and > 4 times the
        median gap).  A short scan must cover at least 180 degrees plus the fan angle; Parker
        weights are applied before filtering.
    angular_weights : True, False or array (n_views,)
        True: each view weighted by its actual angular share (handles uneven spacing).  False:
        equal shares (the same total).  An array: your own per-view angular shares (rad,
        before the full-scan 1/2).
    device : None, ``"cpu"``, ``"cuda"``...
    progress : callable ``progress(done_views, total_views)``, optional
    rotation_axis : (3,), optional
        Rotation axis, if the fit from the source positions should not be used.
    return_device : bool
        Return a ``wp.array`` on ``device``.
    backprojector : ``"columns"`` (default), ``"half"``, ``"texture"`` or ``"voxel"``; see
        :func:`fdk_backproject`.

    Returns
    -------
    ndarray (nz, ny, nx) float32 in the projections' attenuation units (per mm when the
    projections are in mm x 1/mm).
    """
    geometry = _check_geometry(geometry)
    grid = _check_grid(grid)
    device = resolve_device(device)
    name = _canonical_filter(filter)
    c = _check_cutoff(cutoff)
    n_views = geometry.n_views
    shape = (n_views, *geometry.shape)
    on_device = device != "cpu" and (backprojector in ("columns", "half", "texture") or backprojector in _QUAD_KERNELS)
    what = "(n_views, nv, nu) matching the geometry"
    if on_device and _is_warp_array(projections):
        proj = _device_float32("projections", projections, shape, what, device)
    else:
        proj = _host_float32("projections", projections, shape, what)
    angles = trajectory_angles(geometry, rotation_axis=rotation_axis)
    short = _resolve_short_scan(angles, short_scan)
    weights = _fdk_view_weights(angles, short, angular_weights, n_views)
    return _fdk_with_angles(proj, geometry, grid, angles, short, weights, name, c, device, on_device=on_device,
                            progress=progress, return_device=return_device, backprojector=backprojector)


def _fdk_with_angles(proj, geometry: Geometry, grid: VolumeGrid, angles: TrajectoryAngles, short: bool,
                     weights: np.ndarray, name: str, c: float, device: str, *, on_device: bool,
                     progress: Progress = None, return_device: bool = False, backprojector: str = "columns"):
    """The filtering and backprojection of :func:`fdk` with the trajectory's angles, the
    short-scan choice and the per-view weights given, so that a subset of a scan's views (and of
    their detector rows: :func:`cbct.distributed.fdk_on_cluster`) is weighted as in the whole
    scan: ``angles`` then holds the whole scan's axis, centre, coverage and fan angle and the
    subset's per-view entries (azimuths, shares)."""
    n_views = geometry.n_views
    matrices = _voxel_matrices(geometry, grid)
    bp = _Backprojector(grid, device, backprojector)
    device_filter = _DeviceFilter(geometry, angles, name, c, device) if on_device else None
    for a, b in _view_chunks(n_views, geometry.nv * geometry.nu, _FDK_CHUNK_PIXELS):
        pre = _parker_chunk(geometry, angles, a, b) if short else None
        if device_filter is not None:
            bp.add(device_filter(proj[a:b], a, b, pre), matrices[a:b], weights[a:b], padded=True)
        elif bp.cpu_columns:
            stack = _filter_bordered(proj[a:b], geometry, a, b, angles, name, c, pre)
            bp.add(bp.wp.array(stack, dtype=bp.wp.float32, device="cpu", copy=False), matrices[a:b], weights[a:b],
                   padded=True)
        else:
            bp.add(_filter_chunk(proj[a:b], geometry, a, b, angles, name, c, pre), matrices[a:b], weights[a:b])
        _report(progress, b, n_views)
    return bp.result(return_device)
