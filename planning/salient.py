"""Salient imaging views from a prior volume (dissertation chapter 4), and a Tuy-coverage alternative.

Chapter 4 starts from a rough 3-D model of the object (a prior scan): "via gradient filtering, the
models' edge points can be detected.  Running a Hough transform on these edge points will create
clusters of the radial distance and angular orientation of the more prominent edges of the
object ... These clusters can be used to drive advantageous viewing angles"; for a cube, "each
with a viewing axis perpendicular to the face of the cube".  :func:`salient_views` with
``method="hough"`` does exactly that:

1. **Gradients**: derivative-of-Gaussian filters (``sigma_mm``) or central differences, per mm on
   the voxel grid (anisotropic voxels allowed); the gradient at an edge is the edge surface's normal.
2. **Edge points**: voxels whose gradient magnitude is at least ``edge_threshold`` times the
   largest, each weighted by magnitude x voxel volume (contrast x edge area).
3. **Hough transform** of planes ``n . x = rho``: every edge point votes with its weight for its
   own normal orientation (unsigned, a Fibonacci half-sphere of ``n_orientations`` cells) and
   distance ``rho`` (bins of ``rho_bin_mm``) -- the gradient-informed Hough transform of
   Duda & Hart's ref. [39] extended to planes.  **Clusters**: the strongest remaining cell
   absorbs every cell within ``cluster_angle_deg`` and ``cluster_rho_mm`` of it, until a
   cluster weighs less than ``min_cluster_fraction`` of the first; a cluster's normal is the
   principal axis of its votes, its weight their sum.
4. **Views tangent to the dominant edges**: an edge is sharpest in a projection whose rays
   graze it, i.e. run inside its plane.  A view with the source at ``R d`` (``d`` a unit
   direction from the isocentre, ``R`` the source distance; ``R = None`` for parallel rays)
   grazes cluster ``k`` when ``n_k . d = rho_k / R``; its tangency is
   ``t_k(d) = exp(-((n_k . d - rho_k / R) / sin(sigma))^2 / 2)`` with ``sigma = tangent_width_deg``.
   Views are chosen greedily from ``candidates`` by the gain of ``sum_k w_k (1 - exp(-c_k))``
   (``c_k`` the tangency accumulated so far: diminishing returns, so the next view serves edges
   the chosen ones miss), no two within ``min_separation_deg`` of each other as axes.  For a cube
   the best single view grazes four faces: it looks along the third face normal, the
   dissertation's choice, and the first three views are the three face normals.

``method="tuy"`` is the alternative from the literature: Tuy's data-sufficiency condition (Tuy
1983, SIAM J. Appl. Math. 43:546) -- exact cone-beam reconstruction of a point needs every plane
through it to meet the source trajectory.  Planes through sample points of the prior's support
(voxels above ``support_threshold`` of the maximum; normals on a Fibonacci half-sphere) count as
covered when a chosen source lies within ``tuy_tolerance_mm`` of them; views are chosen greedily
for the largest fraction of covered planes (a submodular coverage, within 1 - 1/e of the best
set).  It ignores the edges and spreads the sources.

Plain arrays only (no CT imports): the prior is a ``(nz, ny, nx)`` array with its voxel size and
the world position of voxel ``[0, 0, 0]`` (any object with ``voxel_size_mm`` and ``origin_mm``,
such as a ``cbct.VolumeGrid``, a mapping with those keys, or a pair), or precomputed gradient
arrays.  Units: mm; directions are unit vectors in the world frame, from the isocentre towards
the source.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

__all__ = [
    "sphere_directions",
    "EdgePoints",
    "edge_points",
    "HoughClusters",
    "hough_clusters",
    "SalientViews",
    "salient_views",
    "view_poses",
]

METHODS = ("hough", "tuy")


# ------------------------------------------------------------------ helpers


def sphere_directions(n: int, hemisphere: bool = False) -> np.ndarray:
    """``n`` nearly uniform unit vectors (Fibonacci lattice), ``(n, 3)``.

    ``hemisphere``: only directions with ``z >= 0`` (for unsigned orientations).
    """
    n = int(n)
    if n < 1:
        raise ValueError(f"n: expected a positive number of directions, got {n}")
    k = np.arange(n) + 0.5
    z = 1.0 - k / n if hemisphere else 1.0 - 2.0 * k / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = k * np.pi * (3.0 - np.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _grid_values(grid, shape):
    """``(voxel_size (dx, dy, dz), origin (x, y, z))`` from a grid-like value (module docstring)."""
    if grid is None:
        raise ValueError("grid: expected voxel_size_mm and origin_mm (a VolumeGrid, a mapping or a pair)")
    if isinstance(grid, dict):
        if "voxel_size_mm" not in grid:
            raise ValueError("grid: the mapping needs a 'voxel_size_mm' entry")
        size, origin = grid["voxel_size_mm"], grid.get("origin_mm")
    elif hasattr(grid, "voxel_size_mm"):
        size, origin = grid.voxel_size_mm, getattr(grid, "origin_mm", None)
    else:
        try:
            size, origin = grid
        except (TypeError, ValueError):
            raise ValueError("grid: expected an object with voxel_size_mm and origin_mm, a mapping or a pair "
                             f"(voxel_size_mm, origin_mm), got {type(grid).__name__}") from None
    size = np.broadcast_to(np.asarray(size, dtype=np.float64), (3,)).copy()
    if not (np.all(np.isfinite(size)) and np.all(size > 0)):
        raise ValueError(f"grid: voxel_size_mm must be positive, got {size.tolist()}")
    nz, ny, nx = shape
    if origin is None:  # centred on the isocentre
        origin = -0.5 * (np.array([nx, ny, nz]) - 1) * size
    origin = np.broadcast_to(np.asarray(origin, dtype=np.float64), (3,)).copy()
    if not np.all(np.isfinite(origin)):
        raise ValueError(f"grid: origin_mm must be finite, got {origin.tolist()}")
    return size, origin


def _unit_rows(name: str, value) -> np.ndarray:
    d = np.atleast_2d(np.asarray(value, dtype=np.float64))
    if d.ndim != 2 or d.shape[1] != 3 or d.shape[0] < 1:
        raise ValueError(f"{name}: expected directions of shape (n, 3), got {np.shape(value)}")
    norm = np.linalg.norm(d, axis=1)
    if not (np.all(np.isfinite(norm)) and np.all(norm > 0)):
        raise ValueError(f"{name}: directions must be finite and non-zero")
    return d / norm[:, None]


def _positive(name: str, value) -> float:
    v = float(value)
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"{name}: expected a positive number, got {value}")
    return v


def _fraction(name: str, value) -> float:
    v = float(value)
    if not (np.isfinite(v) and 0 < v <= 1):
        raise ValueError(f"{name}: expected a number in (0, 1], got {value}")
    return v


# ------------------------------------------------------------------ edge points


@dataclass(frozen=True, eq=False)
class EdgePoints:
    """Edge points of a volume.

    Attributes
    ----------
    positions_mm : (N, 3) -- world positions (x, y, z) of the edge voxels' centres (mm)
    normals : (N, 3) -- unit gradient directions (towards higher values)
    weights : (N,) -- gradient magnitude x voxel volume (value units x mm^2: contrast x area)
    """

    positions_mm: np.ndarray
    normals: np.ndarray
    weights: np.ndarray


def edge_points(volume=None, grid=None, *, gradients=None, sigma_mm: float | None = None,
                edge_threshold: float = 0.2) -> EdgePoints:
    """Gradient filtering and edge points (module docstring, steps 1-2).

    Parameters
    ----------
    volume : (nz, ny, nx) array, optional
        The prior.  Either it or ``gradients``.
    grid : grid-like
        Voxel size (dx, dy, dz) and world position of voxel [0, 0, 0] (mm).
    gradients : tuple of three (nz, ny, nx) arrays, optional
        ``(d/dx, d/dy, d/dz)`` per mm, instead of ``volume``.
    sigma_mm : float, optional
        Gaussian derivative scale (mm); default one voxel (largest edge); 0: central differences.
    edge_threshold : float in (0, 1]
        Edge points have at least this fraction of the largest gradient magnitude.
    """
    edge_threshold = _fraction("edge_threshold", edge_threshold)
    if (volume is None) == (gradients is None):
        raise ValueError("volume: give either the prior volume or its gradients, not both or neither")
    if gradients is not None:
        try:
            gx, gy, gz = (np.asarray(g, dtype=np.float64) for g in gradients)
        except (TypeError, ValueError):
            raise ValueError("gradients: expected three arrays (d/dx, d/dy, d/dz)") from None
        if not (gx.ndim == 3 and gx.shape == gy.shape == gz.shape):
            raise ValueError(f"gradients: expected three (nz, ny, nx) arrays of one shape, got "
                             f"{gx.shape}, {gy.shape}, {gz.shape}")
        shape = gx.shape
        size, origin = _grid_values(grid, shape)
    else:
        vol = np.asarray(volume, dtype=np.float64)
        if vol.ndim != 3 or min(vol.shape) < 3:
            raise ValueError(f"volume: expected a (nz, ny, nx) array with at least 3 voxels per axis, got {vol.shape}")
        if not np.all(np.isfinite(vol)):
            raise ValueError("volume: contains non-finite values (NaN or Inf)")
        shape = vol.shape
        size, origin = _grid_values(grid, shape)
        sigma = float(np.max(size)) if sigma_mm is None else float(sigma_mm)
        if not (np.isfinite(sigma) and sigma >= 0):
            raise ValueError(f"sigma_mm: expected a non-negative number (mm), got {sigma_mm}")
        if sigma == 0:
            gz, gy, gx = np.gradient(vol, size[2], size[1], size[0])
        else:
            s = sigma / size[::-1]  # per array axis (z, y, x), in voxels
            gx = ndimage.gaussian_filter(vol, s, order=(0, 0, 1), mode="nearest") / size[0]
            gy = ndimage.gaussian_filter(vol, s, order=(0, 1, 0), mode="nearest") / size[1]
            gz = ndimage.gaussian_filter(vol, s, order=(1, 0, 0), mode="nearest") / size[2]
    mag = np.sqrt(gx * gx + gy * gy + gz * gz)
    peak = float(mag.max()) if mag.size else 0.0
    if not peak > 0:
        raise ValueError("volume: the prior has no edges (its gradient is zero everywhere)")
    k, j, i = np.nonzero(mag >= edge_threshold * peak)
    pos = origin + np.stack([i, j, k], axis=1) * size
    g = np.stack([gx[k, j, i], gy[k, j, i], gz[k, j, i]], axis=1)
    m = mag[k, j, i]
    return EdgePoints(pos, g / m[:, None], m * float(np.prod(size)))


# ------------------------------------------------------------------ Hough transform


@dataclass(frozen=True, eq=False)
class HoughClusters:
    """Dominant planes ``n . x = rho`` of the edge points, strongest first.

    Attributes
    ----------
    normals : (K, 3) unit normals (sign: on the Hough half-sphere, z >= 0 up to the cluster's spread)
    rho_mm : (K,) signed distances from the isocentre (mm)
    weights : (K,) summed votes (value units x mm^2)
    total_weight : float -- all votes, clustered or not
    """

    normals: np.ndarray
    rho_mm: np.ndarray
    weights: np.ndarray
    total_weight: float

    @property
    def n_clusters(self) -> int:
        return int(self.weights.size)


def hough_clusters(edges: EdgePoints, *, n_orientations: int = 2000, rho_bin_mm: float | None = None,
                   cluster_angle_deg: float = 12.0, cluster_rho_mm: float | None = None,
                   min_cluster_fraction: float = 0.1, max_clusters: int = 64) -> HoughClusters:
    """Hough transform of the edge points into plane cells and their clustering (step 3).

    ``rho_bin_mm`` defaults to twice the median spacing of the edge points' coordinates (about
    two voxels); ``cluster_rho_mm`` to three bins.
    """
    n_orientations = int(n_orientations)
    if n_orientations < 10:
        raise ValueError(f"n_orientations: expected at least 10, got {n_orientations}")
    max_clusters = int(max_clusters)
    if max_clusters < 1:
        raise ValueError(f"max_clusters: expected at least 1, got {max_clusters}")
    min_cluster_fraction = _fraction("min_cluster_fraction", min_cluster_fraction)
    cos_cluster = np.cos(np.deg2rad(_positive("cluster_angle_deg", cluster_angle_deg)))
    p, n, w = edges.positions_mm, edges.normals, edges.weights
    if w.size == 0:
        raise ValueError("edges: no edge points")
    if rho_bin_mm is None:
        steps = [np.diff(np.unique(np.round(p[:, a], 9))) for a in range(3)]
        steps = [s[s > 0] for s in steps]
        rho_bin_mm = 2.0 * float(np.median(np.concatenate(steps))) if any(s.size for s in steps) else 1.0
    rho_bin = _positive("rho_bin_mm", rho_bin_mm)
    cluster_rho = 3.0 * rho_bin if cluster_rho_mm is None else _positive("cluster_rho_mm", cluster_rho_mm)

    cells = sphere_directions(n_orientations, hemisphere=True)
    dots = n @ cells.T  # nearest orientation cell, sign-free
    cell = np.argmax(np.abs(dots), axis=1)
    sign = np.sign(dots[np.arange(len(cell)), cell])
    sign[sign == 0] = 1.0
    n_signed = n * sign[:, None]
    rho = np.einsum("ij,ij->i", n_signed, p)
    rbin = np.floor(rho / rho_bin).astype(np.int64)
    key = cell.astype(np.int64) * (1 << 32) + (rbin - rbin.min())
    keys, inverse = np.unique(key, return_inverse=True)
    acc = np.bincount(inverse, weights=w)
    # vote-weighted normal scatter and rho per accumulator cell (for the cluster's refined plane)
    outer = (w[:, None, None] * n_signed[:, :, None] * n_signed[:, None, :]).reshape(-1, 9)
    scatter = np.stack([np.bincount(inverse, weights=outer[:, c], minlength=keys.size) for c in range(9)],
                       axis=1).reshape(-1, 3, 3)
    rho_sum = np.bincount(inverse, weights=w * rho)
    cell_dir = cells[keys >> 32]
    cell_rho = rho_sum / acc

    alive = np.ones(keys.size, dtype=bool)
    normals, rhos, weights = [], [], []
    first = None
    while len(weights) < max_clusters and alive.any():
        live = np.flatnonzero(alive)
        seed = live[np.argmax(acc[live])]
        c = cell_dir[live] @ cell_dir[seed]
        # same plane: orientations within the cluster angle (either sign, rho flipping with it)
        member = live[(np.abs(c) >= cos_cluster) & (np.abs(cell_rho[live] * np.sign(c) - cell_rho[seed]) <= cluster_rho)]
        flip = np.sign(cell_dir[member] @ cell_dir[seed])
        S = scatter[member].sum(axis=0)
        evals, evecs = np.linalg.eigh(S)
        normal = evecs[:, -1]
        if normal @ cell_dir[seed] < 0:
            normal = -normal
        wsum = float(acc[member].sum())
        if first is None:
            first = wsum
        elif wsum < min_cluster_fraction * first:
            break
        normals.append(normal)
        rhos.append(float((acc[member] * cell_rho[member] * flip).sum() / wsum))
        weights.append(wsum)
        alive[member] = False
    return HoughClusters(np.array(normals).reshape(-1, 3), np.array(rhos), np.array(weights), float(w.sum()))


# ------------------------------------------------------------------ view selection


@dataclass(frozen=True, eq=False)
class SalientViews:
    """Views chosen from a prior, best first.

    Attributes
    ----------
    directions : (n, 3) -- unit vectors from the isocentre towards the source
    scores : (n,) -- each view's own score: ``hough``: the fraction of the clustered edge weight it
        grazes (sum_k w_k t_k(d) / sum_k w_k); ``tuy``: the fraction of the planes it covers alone
    gains : (n,) -- the gain of the objective when the view was added (the greedy order)
    coverage : float -- objective of the whole set: ``hough``: sum_k w_k (1 - exp(-c_k)) / sum_k w_k;
        ``tuy``: fraction of the sampled planes covered
    candidate_index : (n,) int -- indices into the candidates
    method : str
    clusters : HoughClusters or None
    """

    directions: np.ndarray
    scores: np.ndarray
    gains: np.ndarray
    coverage: float
    candidate_index: np.ndarray
    method: str
    clusters: HoughClusters | None = None

    @property
    def n_views(self) -> int:
        return int(self.directions.shape[0])


def _greedy(gain_fn, n_views, candidates, min_sep_cos, state, axes):
    """Greedy selection: ``gain_fn()`` -> gain per candidate, ``state(index)`` records a choice;
    candidates within the separation of a chosen one (as axes when ``axes``) drop out."""
    chosen, gains = [], []
    allowed = np.ones(candidates.shape[0], dtype=bool)
    for _ in range(n_views):
        if not allowed.any():
            break
        g = gain_fn()
        g = np.where(allowed, g, -np.inf)
        best = int(np.argmax(g))
        chosen.append(best)
        gains.append(float(g[best]))
        state(best)
        c = candidates @ candidates[best]
        allowed &= (np.abs(c) if axes else c) < min_sep_cos
    return np.array(chosen, dtype=np.int64), np.array(gains)


def salient_views(prior_volume, grid, n_views: int, *, method: str = "hough", candidates=None,
                  source_distance_mm: float | None = None, gradients=None, sigma_mm: float | None = None,
                  edge_threshold: float = 0.2, tangent_width_deg: float = 5.0, min_separation_deg: float = 3.0,
                  n_candidates: int = 2000, hough_options: dict | None = None, support_threshold: float = 0.1,
                  n_support_points: int = 64, n_plane_normals: int = 400, tuy_tolerance_mm: float | None = None,
                  seed: int = 0) -> SalientViews:
    """Choose ``n_views`` imaging views from a prior volume (module docstring).

    Parameters
    ----------
    prior_volume : (nz, ny, nx) array or None
        The prior scan (any units); None with ``gradients`` (``method="hough"`` only).
    grid : grid-like
        ``voxel_size_mm`` (dx, dy, dz) and ``origin_mm`` (world x, y, z of voxel [0, 0, 0]).
    n_views : int
        Number of views (fewer if the candidates run out under ``min_separation_deg``).
    method : {"hough", "tuy"}
    candidates : (m, 3) array, optional
        Directions (isocentre -> source) to choose from, e.g. those both robots reach; default
        ``n_candidates`` Fibonacci directions over the whole sphere.
    source_distance_mm : float, optional
        Source to isocentre (mm).  Hough: the tangency condition for a point source
        (None: parallel rays); Tuy: required (the sources lie on the sphere of this radius).
    gradients, sigma_mm, edge_threshold : see :func:`edge_points`.
    tangent_width_deg : float
        Hough: angular width ``sigma`` of the tangency ``t_k`` (deg).
    min_separation_deg : float
        No two views closer than this (deg); for ``hough`` as axes (``d`` and ``-d`` graze the same
        edges), for ``tuy`` as directions (opposite sources meet different planes).
    hough_options : dict, optional
        Keyword arguments of :func:`hough_clusters`.
    support_threshold, n_support_points, n_plane_normals, tuy_tolerance_mm, seed :
        Tuy: the support is the voxels at or above ``support_threshold`` x the maximum, sampled at
        ``n_support_points`` points (``seed``); planes through each with ``n_plane_normals``
        normals; a plane is covered by a source within ``tuy_tolerance_mm`` of it (default
        ``R sin(90 deg / n_views)``: half the spacing of ``n_views`` sources evenly round a circle).

    Returns
    -------
    SalientViews
    """
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    n_views = int(n_views)
    if n_views < 1:
        raise ValueError(f"n_views: expected a positive number of views, got {n_views}")
    if candidates is None:
        cand = sphere_directions(n_candidates)
    else:
        cand = _unit_rows("candidates", candidates)
    min_sep_cos = np.cos(np.deg2rad(_positive("min_separation_deg", min_separation_deg)))
    R = None if source_distance_mm is None else _positive("source_distance_mm", source_distance_mm)

    if method == "hough":
        edges = edge_points(prior_volume, grid, gradients=gradients, sigma_mm=sigma_mm, edge_threshold=edge_threshold)
        clusters = hough_clusters(edges, **(hough_options or {}))
        s = np.sin(np.deg2rad(_positive("tangent_width_deg", tangent_width_deg)))
        target = np.zeros_like(clusters.rho_mm) if R is None else clusters.rho_mm / R
        # tangency of every candidate to every cluster: (m, K)
        t = np.exp(-0.5 * ((cand @ clusters.normals.T - target[None, :]) / s) ** 2)
        w = clusters.weights / clusters.weights.sum()
        covered = np.zeros(w.size)

        def gain():
            return (np.exp(-covered)[None, :] * (1.0 - np.exp(-t)) * w[None, :]).sum(axis=1)

        def add(i):
            covered[:] += t[i]

        idx, gains = _greedy(gain, n_views, cand, min_sep_cos, add, axes=True)
        scores = t[idx] @ w
        coverage = float((w * (1.0 - np.exp(-covered))).sum())
        return SalientViews(cand[idx], scores, gains, coverage, idx, method, clusters)

    # Tuy coverage
    if R is None:
        raise ValueError("source_distance_mm: required for method 'tuy' (the sources lie at this distance)")
    if prior_volume is None:
        raise ValueError("prior_volume: method 'tuy' needs the volume (its support), not gradients")
    vol = np.asarray(prior_volume, dtype=np.float64)
    if vol.ndim != 3:
        raise ValueError(f"prior_volume: expected a (nz, ny, nx) array, got {vol.shape}")
    size, origin = _grid_values(grid, vol.shape)
    peak = float(np.max(vol))
    if not peak > 0:
        raise ValueError("prior_volume: expected positive values somewhere (the object's support)")
    k, j, i = np.nonzero(vol >= _fraction("support_threshold", support_threshold) * peak)
    pts = origin + np.stack([i, j, k], axis=1) * size
    rng = np.random.default_rng(seed)
    if pts.shape[0] > n_support_points:
        pts = pts[rng.choice(pts.shape[0], int(n_support_points), replace=False)]
    normals = sphere_directions(int(n_plane_normals), hemisphere=True)
    tol = R * np.sin(np.pi / 2 / n_views) if tuy_tolerance_mm is None else _positive("tuy_tolerance_mm", tuy_tolerance_mm)
    # plane (normal a, point b) meets source R d within tol: |R a.d - a.p_b| <= tol; (planes, candidates)
    offsets = (normals @ pts.T).reshape(-1)  # plane index = a * n_points + b
    nd = R * (normals @ cand.T)  # (n_normals, m)
    npts = pts.shape[0]
    cover = np.abs(np.repeat(nd, npts, axis=0) - offsets[:, None]) <= tol  # (planes, m)
    n_planes = cover.shape[0]
    own = cover.mean(axis=0)
    hit = np.zeros(n_planes, dtype=bool)

    def gain():
        return cover[~hit].sum(axis=0) / n_planes

    def add(i):
        hit[:] |= cover[:, i]

    idx, gains = _greedy(gain, n_views, cand, min_sep_cos, add, axes=False)
    return SalientViews(cand[idx], own[idx], gains, float(hit.mean()), idx, method, None)


def view_poses(directions, source_distance_mm: float, detector_distance_mm: float, up=(0.0, 0.0, 1.0)):
    """Source positions and detector frames for views along ``directions`` (the view convention of :mod:`cbct.geometry`).

    The source sits at ``R d`` (``R = source_distance_mm``), the detector centre at
    ``-(detector_distance_mm) d`` on the far side of the isocentre (isocentre to detector), the
    detector's row axis ``v`` is ``up`` projected onto the detector plane (the world x axis
    where ``d`` is parallel to ``up``), its column axis ``u = v x d``, its normal ``u x v = d``
    (facing the source).  For ``d = (cos b, sin b, 0)`` and ``up = z`` this is
    :func:`cbct.circular_geometry`'s view at angle ``b``.

    Returns
    -------
    source_mm : (n, 3)
    detector_frames : (n, 4, 4) -- columns u, v, normal (unit) and the centre (mm)
    """
    d = _unit_rows("directions", directions)
    R = _positive("source_distance_mm", source_distance_mm)
    D = _positive("detector_distance_mm", detector_distance_mm)
    up_v = np.asarray(up, dtype=np.float64)
    if up_v.shape != (3,) or not np.linalg.norm(up_v) > 0:
        raise ValueError(f"up: expected a non-zero 3-vector, got {up}")
    up_v = up_v / np.linalg.norm(up_v)
    v = up_v[None, :] - (d @ up_v)[:, None] * d
    small = np.linalg.norm(v, axis=1) < 1e-9
    if small.any():
        alt = np.array([1.0, 0.0, 0.0]) if abs(up_v[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        v[small] = alt - (d[small] @ alt)[:, None] * d[small]
    v /= np.linalg.norm(v, axis=1)[:, None]
    u = np.cross(v, d)
    frames = np.zeros((d.shape[0], 4, 4))
    frames[:, :3, 0], frames[:, :3, 1], frames[:, :3, 2] = u, v, d
    frames[:, :3, 3] = -D * d
    frames[:, 3, 3] = 1.0
    return R * d, frames
